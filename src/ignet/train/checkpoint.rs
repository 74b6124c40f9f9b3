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
        let mut tensors = crate::util::F32Tensors::new();
        tensors.push_varmap(varmap)?;
        let mut meta = HashMap::new();
        meta.insert(META_CONFIG.to_string(), serde_json::to_string(config).expect("json"));
        meta.insert(META_NORMALIZER.to_string(), serde_json::to_string(normalizer).expect("json"));
        meta.insert(META_TRAIN.to_string(), serde_json::to_string(train).expect("json"));
        if let Some(sha) = encoder_sha256 {
            meta.insert(META_ENCODER_SHA.to_string(), sha.to_string());
        }
        let bytes = tensors.to_bytes(meta).map_err(|message| IgNetError::Checkpoint { path: path.display().to_string(), message })?;
        crate::util::write_atomic(path, &bytes).map_err(|e| IgNetError::Checkpoint { path: path.display().to_string(), message: e.to_string() })
    }
}
