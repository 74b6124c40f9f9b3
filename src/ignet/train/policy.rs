//! A loaded checkpoint, ready to act.

use super::TrainConfig;
use super::checkpoint::{META_CONFIG, META_ENCODER_SHA, META_NORMALIZER, META_TRAIN};
use crate::ignet::model::{IgNet, IgNetConfig};
use crate::ignet::targets::{NavDistance, Normalizer};
use crate::ignet::IgNetError;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;

/// A loaded checkpoint, ready to act.
pub struct IgNetPolicy {
    pub model: IgNet,
    pub normalizer: Normalizer,
    pub train: TrainConfig,
    /// sha256 of the encoder weights used for the training embeddings, when recorded.
    pub encoder_sha256: Option<String>,
}

/// What the policy reads from its heads for one (current, goal) pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyOutput {
    /// Softmax of the action head: forward, turn left, turn right.
    pub probs: [f32; 3],
    /// The navigation-distance head, denormalised to metres of path; `None` when the checkpoint
    /// was trained on eq. (5) as printed (a sum of squared step lengths has no metre scale).
    pub distance_m: Option<f64>,
}

impl IgNetPolicy {
    pub fn load(path: &Path) -> Result<Self, IgNetError> {
        let p = path.display().to_string();
        let bad = |message: String| IgNetError::Checkpoint { path: p.clone(), message };
        let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let meta = header.metadata().as_ref().ok_or_else(|| bad("no vloc IG-Net metadata in the header".into()))?;
        let get = |k: &str| meta.get(k).ok_or_else(|| bad(format!("header metadata lacks '{k}'")));
        let config: IgNetConfig = serde_json::from_str(get(META_CONFIG)?).map_err(|e| bad(format!("{META_CONFIG}: {e}")))?;
        let normalizer: Normalizer = serde_json::from_str(get(META_NORMALIZER)?).map_err(|e| bad(format!("{META_NORMALIZER}: {e}")))?;
        let train: TrainConfig = serde_json::from_str(get(META_TRAIN)?).map_err(|e| bad(format!("{META_TRAIN}: {e}")))?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let model = IgNet::new(vb, &config).map_err(|e| bad(format!("weights do not match the config: {e}")))?;
        let encoder_sha256 = meta.get(META_ENCODER_SHA).cloned();
        Ok(Self { model, normalizer, train, encoder_sha256 })
    }

    /// Action probabilities and the predicted navigation distance for one (current, goal) pair.
    pub fn predict(&self, current: &[f32], goal: &[f32]) -> Result<PolicyOutput, IgNetError> {
        let d = self.model.config.embed_dim;
        if current.len() != d || goal.len() != d {
            return Err(IgNetError::Data(format!("expected {d}-d embeddings, got {} and {}", current.len(), goal.len())));
        }
        let c = Tensor::from_slice(current, (1, d), &Device::Cpu)?;
        let g = Tensor::from_slice(goal, (1, d), &Device::Cpu)?;
        let out = self.model.forward(&c, &g)?;
        let p: Vec<f32> = candle_nn::ops::softmax_last_dim(&out.action)?.squeeze(0)?.to_vec1()?;
        let dist = out.distance.squeeze(0)?.to_scalar::<f32>()? as f64;
        let distance_m = match self.train.nav_distance {
            NavDistance::PathLength => Some(self.normalizer.distance_to_metres(dist)),
            NavDistance::AsPrinted => None,
        };
        Ok(PolicyOutput { probs: [p[0], p[1], p[2]], distance_m })
    }

    /// Action probabilities (forward, turn left, turn right) for one (current, goal) pair.
    pub fn action_probs(&self, current: &[f32], goal: &[f32]) -> Result<[f32; 3], IgNetError> {
        Ok(self.predict(current, goal)?.probs)
    }
}
