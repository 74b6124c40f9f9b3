//! Resumable training: after every epoch the whole state of the run (weights, Adam's moments
//! and step count, where the sampler's random stream stands, the loss history) goes to one
//! safetensors file beside the checkpoint, written atomically; a run started again with the
//! same data and settings continues from it and ends with bit-identical weights.

use super::adam::Adam;
use super::sampler::Sampler;
use super::{LossRow, TrainConfig, TrainData};
use crate::ignet::model::IgNetConfig;
use crate::ignet::IgNetError;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

const META: &str = "vloc.ignet.resume";

/// The resume file of a checkpoint path: `<out>.resume`.
pub fn resume_path(out: &Path) -> PathBuf {
    let mut p = out.as_os_str().to_owned();
    p.push(".resume");
    PathBuf::from(p)
}

#[derive(Serialize, Deserialize)]
struct Meta {
    /// What the state is valid for: settings, model and data.
    train: TrainConfig,
    model: IgNetConfig,
    data: String,
    epochs_done: usize,
    adam_step: i32,
    /// The sampler's stream position (u128 as text).
    stream: String,
    /// Epoch means as f64 bit patterns (JSON text would not give every value back exactly).
    history: Vec<[u64; 7]>,
}

/// sha256 over the data a run trains on (embeddings, trajectories, posed images).
pub(crate) fn fingerprint(data: &TrainData) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(data.dim.to_le_bytes());
    for v in &data.embeddings {
        h.update(v.to_le_bytes());
    }
    h.update(format!("{:?}", data.positions).as_bytes());
    h.update(format!("{:?}", data.trajectories).as_bytes());
    hex::encode(h.finalize())
}

fn err(path: &Path, message: impl ToString) -> IgNetError {
    IgNetError::Checkpoint { path: path.display().to_string(), message: message.to_string() }
}

/// Write the run's state after `history.len()` epochs.
pub(super) fn save(path: &Path, varmap: &VarMap, opt: &Adam, sampler: &Sampler, cfg: &TrainConfig, model: &IgNetConfig, data_fp: &str, history: &[LossRow]) -> Result<(), IgNetError> {
    let mut tensors = crate::util::F32Tensors::new();
    let adam_step = push_weights_and_moments(&mut tensors, varmap, opt)?;
    let meta = Meta {
        train: cfg.clone(),
        model: model.clone(),
        data: data_fp.to_string(),
        epochs_done: history.len(),
        adam_step,
        stream: sampler.stream_pos().to_string(),
        history: history.iter().map(|r| r.values().map(f64::to_bits)).collect(),
    };
    let meta = HashMap::from([(META.to_string(), serde_json::to_string(&meta).expect("json"))]);
    let bytes = tensors.to_bytes(meta).map_err(|e| err(path, e))?;
    crate::util::write_atomic(path, &bytes).map_err(|e| err(path, e))
}

/// Every parameter of `varmap` as `w.NAME` and its Adam moments as `m.NAME` / `v.NAME` (the
/// part of a resume file every optimizer-trained model shares); returns Adam's step count.
pub(crate) fn push_weights_and_moments(tensors: &mut crate::util::F32Tensors, varmap: &VarMap, opt: &Adam) -> candle_core::Result<i32> {
    let data = varmap.data().lock().expect("varmap lock");
    let (adam_step, moments) = opt.state();
    let by_id: HashMap<_, _> = moments.into_iter().map(|(id, m, v)| (id, (m, v))).collect();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for n in names {
        let t = data[n].as_tensor();
        tensors.push(format!("w.{n}"), t.dims().to_vec(), &t.flatten_all()?.to_vec1::<f32>()?);
        if let Some((m, v)) = by_id.get(&t.id()) {
            tensors.push(format!("m.{n}"), vec![m.len()], m);
            tensors.push(format!("v.{n}"), vec![v.len()], v);
        }
    }
    Ok(adam_step)
}

/// An f32 tensor of a resume file as values (an error naming it when absent or not f32).
pub(crate) fn read_f32(st: &safetensors::SafeTensors, name: &str) -> Result<Vec<f32>, String> {
    let t = st.tensor(name).map_err(|e| format!("{name}: {e}"))?;
    if t.dtype() != safetensors::Dtype::F32 {
        return Err(format!("{name}: expected f32"));
    }
    Ok(t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Set every parameter of `varmap` from `PREFIX.NAME` (checking its size).
fn read_weights(st: &safetensors::SafeTensors, prefix: &str, varmap: &VarMap) -> Result<(), String> {
    let data = varmap.data().lock().expect("varmap lock");
    for (n, var) in data.iter() {
        let w = read_f32(st, &format!("{prefix}.{n}"))?;
        if w.len() != var.elem_count() {
            return Err(format!("{prefix}.{n}: {} values for a parameter of {}", w.len(), var.elem_count()));
        }
        let t = Tensor::from_vec(w, var.shape(), &Device::Cpu).and_then(|t| t.to_dtype(DType::F32)).map_err(|e| e.to_string())?;
        var.set(&t).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// What [`push_weights_and_moments`] wrote, back into `varmap` and `opt`.
pub(crate) fn read_weights_and_moments(st: &safetensors::SafeTensors, varmap: &VarMap, opt: &mut Adam, adam_step: i32) -> Result<(), String> {
    read_weights(st, "w", varmap)?;
    let data = varmap.data().lock().expect("varmap lock");
    let mut moments = HashMap::new();
    for (n, var) in data.iter() {
        if var.dtype() == DType::F32 {
            moments.insert(var.as_tensor().id(), (read_f32(st, &format!("m.{n}"))?, read_f32(st, &format!("v.{n}"))?));
        }
    }
    opt.restore(adam_step, |id| moments.remove(&id))
}

/// A resume file's bytes and its JSON metadata entry `key`; None when there is no file.
pub(crate) fn read_meta<T: serde::de::DeserializeOwned>(path: &Path, key: &str) -> Result<Option<(Vec<u8>, T)>, String> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e.to_string()),
    };
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| e.to_string())?;
    let text = header.metadata().as_ref().and_then(|m| m.get(key)).ok_or_else(|| format!("not a training resume file of this kind (no {key} metadata)"))?;
    let meta = serde_json::from_str(text).map_err(|e| format!("{key}: {e}"))?;
    Ok(Some((bytes, meta)))
}

/// Restore a run's state from `path` when it was written for these settings, model and data:
/// Some(history so far), or None when there is nothing (valid) to resume (a file for other
/// settings is left alone and reported by the caller's `None`).
pub(super) fn load(path: &Path, varmap: &VarMap, opt: &mut Adam, sampler: &mut Sampler, cfg: &TrainConfig, model: &IgNetConfig, data_fp: &str) -> Result<Option<Vec<LossRow>>, IgNetError> {
    let Some((bytes, meta)) = read_meta::<Meta>(path, META).map_err(|e| err(path, e))? else {
        return Ok(None);
    };
    if meta.train != *cfg || meta.model != *model || meta.data != data_fp || meta.epochs_done != meta.history.len() || meta.epochs_done >= cfg.epochs {
        return Ok(None);
    }
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(path, e))?;
    read_weights_and_moments(&st, varmap, opt, meta.adam_step).map_err(|e| err(path, e))?;
    sampler.set_stream_pos(meta.stream.parse::<u128>().map_err(|e| err(path, format!("stream position: {e}")))?);
    Ok(Some(meta.history.iter().map(|r| LossRow::from_values(r.map(f64::from_bits))).collect()))
}
