//! Resumable VGM training: after every epoch the whole state of the run (weights, Adam's moments
//! and step count, where the shuffling stream stands, the best epoch's weights, the loss
//! history) goes to `<out>.resume`, written atomically; a run started again with the same data
//! and settings continues from it and ends with bit-identical weights. The same layout as
//! IG-Net's resume file (`ignet::train::resume`), plus the best weights as `b.NAME`.

use super::model::VgmConfig;
use super::train::{EpochLoss, VgmTrainConfig};
use super::VgmError;
use crate::ignet::train::Adam;
use candle_core::Tensor;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

const META: &str = "vloc.vgm.resume";

#[derive(Serialize, Deserialize)]
struct Meta {
    /// What the state is valid for: settings, model and data.
    train: VgmTrainConfig,
    model: VgmConfig,
    data: String,
    epochs_done: usize,
    adam_step: i32,
    /// The shuffling stream's position (u128 as text).
    stream: String,
    best_epoch: usize,
    /// Epoch means (train, validation, accuracy) as f64 bit patterns, so that every value
    /// comes back exactly.
    history: Vec<[u64; 3]>,
}

/// The state of a run after `history.len()` epochs.
pub(super) struct State<'a> {
    pub varmap: &'a VarMap,
    pub opt: &'a Adam,
    pub stream: u128,
    pub best_epoch: usize,
    /// The best epoch's weights (name, tensor), as `train` keeps them.
    pub best: &'a [(String, Tensor)],
    pub history: &'a [EpochLoss],
}

/// What a resume file gives back (the weights and moments are restored in place).
pub(super) struct Restored {
    pub stream: u128,
    pub best_epoch: usize,
    pub best: Vec<(String, Tensor)>,
    pub history: Vec<EpochLoss>,
}

fn err(path: &Path, message: impl ToString) -> VgmError {
    VgmError::Checkpoint { path: path.display().to_string(), message: message.to_string() }
}

pub(super) fn save(path: &Path, s: &State, cfg: &VgmTrainConfig, model: &VgmConfig, data_fp: &str) -> Result<(), VgmError> {
    let mut tensors = crate::util::F32Tensors::new();
    let adam_step = crate::ignet::train::push_weights_and_moments(&mut tensors, s.varmap, s.opt)?;
    for (n, t) in s.best {
        tensors.push(format!("b.{n}"), t.dims().to_vec(), &t.flatten_all()?.to_vec1::<f32>()?);
    }
    let meta = Meta {
        train: cfg.clone(),
        model: model.clone(),
        data: data_fp.to_string(),
        epochs_done: s.history.len(),
        adam_step,
        stream: s.stream.to_string(),
        best_epoch: s.best_epoch,
        history: s.history.iter().map(|l| [l.train.to_bits(), l.validation.to_bits(), l.validation_accuracy.to_bits()]).collect(),
    };
    let meta = HashMap::from([(META.to_string(), serde_json::to_string(&meta).expect("json"))]);
    let bytes = tensors.to_bytes(meta).map_err(|e| err(path, e))?;
    crate::util::write_atomic(path, &bytes).map_err(|e| err(path, e))
}

/// Restore a run's state from `path` when it was written for these settings, model and data;
/// None when there is nothing (valid) to resume: no file, or one for other settings (the run
/// then starts at epoch 1 and replaces it).
pub(super) fn load(path: &Path, varmap: &VarMap, opt: &mut Adam, cfg: &VgmTrainConfig, model: &VgmConfig, data_fp: &str) -> Result<Option<Restored>, VgmError> {
    let Some((bytes, meta)) = crate::ignet::train::read_meta::<Meta>(path, META).map_err(|e| err(path, e))? else {
        return Ok(None);
    };
    let done = meta.history.len();
    if meta.train != *cfg || meta.model != *model || meta.data != data_fp || meta.epochs_done != done || done >= cfg.epochs || meta.best_epoch == 0 || meta.best_epoch > done {
        return Ok(None);
    }
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(path, e))?;
    crate::ignet::train::read_weights_and_moments(&st, varmap, opt, meta.adam_step).map_err(|e| err(path, e))?;
    let mut best = Vec::new();
    {
        let data = varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for n in names {
            let var = &data[n];
            let w = crate::ignet::train::read_f32(&st, &format!("b.{n}")).map_err(|e| err(path, e))?;
            if w.len() != var.elem_count() {
                return Err(err(path, format!("b.{n}: {} values for a parameter of {}", w.len(), var.elem_count())));
            }
            best.push((n.clone(), Tensor::from_vec(w, var.shape(), &candle_core::Device::Cpu)?));
        }
    }
    let stream = meta.stream.parse::<u128>().map_err(|e| err(path, format!("stream position: {e}")))?;
    let history = meta.history.iter().map(|h| EpochLoss { train: f64::from_bits(h[0]), validation: f64::from_bits(h[1]), validation_accuracy: f64::from_bits(h[2]) }).collect();
    Ok(Some(Restored { stream, best_epoch: meta.best_epoch, best, history }))
}
