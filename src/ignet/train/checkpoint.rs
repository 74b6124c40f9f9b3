//! The checkpoint format: safetensors weights with the model config, target normaliser,
//! training settings and encoder sha256 in the header metadata.

use super::{TrainConfig, TrainedIgNet};
use crate::ignet::model::IgNetConfig;
use crate::ignet::targets::Normalizer;
use crate::ignet::IgNetError;
use candle_nn::VarMap;
use std::collections::HashMap;
use std::path::Path;

pub(super) const META_CONFIG: &str = "vloc.ignet.config";
pub(super) const META_NORMALIZER: &str = "vloc.ignet.normalizer";
pub(super) const META_TRAIN: &str = "vloc.ignet.train";
pub(super) const META_ENCODER_SHA: &str = "vloc.ignet.encoder_sha256";

impl TrainedIgNet {
    /// Save the weights as safetensors with the model config, normaliser and training settings
    /// in the header metadata (written to a temp file, then renamed).
    pub fn save(&self, path: &Path) -> Result<(), IgNetError> {
        save_checkpoint(path, &self.varmap, &self.model.config, &self.normalizer, &self.train, self.encoder_sha256.as_deref())
    }
}

/// Write a checkpoint from its parts (also used for the snapshots taken during training).
pub fn save_checkpoint(
    path: &Path,
    varmap: &VarMap,
    config: &IgNetConfig,
    normalizer: &Normalizer,
    train: &TrainConfig,
    encoder_sha256: Option<&str>,
) -> Result<(), IgNetError> {
    {
        let data = varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for n in names {
            let t = data[n].as_tensor();
            let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
            buffers.push((n.clone(), t.dims().to_vec(), v.iter().flat_map(|x| x.to_le_bytes()).collect()));
        }
        let views: Vec<(String, safetensors::tensor::TensorView)> = buffers
            .iter()
            .map(|(n, s, b)| (n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).expect("consistent view")))
            .collect();
        let mut meta = HashMap::new();
        meta.insert(META_CONFIG.to_string(), serde_json::to_string(config).expect("json"));
        meta.insert(META_NORMALIZER.to_string(), serde_json::to_string(normalizer).expect("json"));
        meta.insert(META_TRAIN.to_string(), serde_json::to_string(train).expect("json"));
        if let Some(sha) = encoder_sha256 {
            meta.insert(META_ENCODER_SHA.to_string(), sha.to_string());
        }
        let bytes = crate::util::safetensors_bytes(views, Some(meta)).map_err(|e| IgNetError::Checkpoint { path: path.display().to_string(), message: e.to_string() })?;
        crate::util::write_atomic(path, &bytes).map_err(|e| IgNetError::Checkpoint { path: path.display().to_string(), message: e.to_string() })
    }
}
