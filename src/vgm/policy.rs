//! A loaded VGM checkpoint, ready to act on a graph memory.

use super::graph::GraphMemory;
use super::model::{Vgm, VgmConfig};
use super::train::{batch_tensors, SampleRef, VgmTrainingRecord, META_CONFIG, META_PRELOAD_POSES, META_RECORD, PRELOAD_TENSOR};
use super::VgmError;
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use std::path::Path;

pub struct VgmPolicy {
    pub model: Vgm,
    pub record: VgmTrainingRecord,
    /// Unit-length embeddings (one per step, goal last) and poses (x, y, yaw_deg) of the
    /// training trajectory the "loaded" variants pre-load.
    pub preload: Vec<Vec<f32>>,
    pub preload_poses: Vec<[f64; 3]>,
}

impl VgmPolicy {
    pub fn load(path: &Path) -> Result<Self, VgmError> {
        let p = path.display().to_string();
        let bad = |message: String| VgmError::Checkpoint { path: p.clone(), message };
        let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let meta = header.metadata().as_ref().ok_or_else(|| bad("no vloc VGM metadata in the header (is it a `vloc train vgm` checkpoint?)".into()))?;
        let get = |k: &str| meta.get(k).ok_or_else(|| bad(format!("header metadata lacks '{k}' (is it a `vloc train vgm` checkpoint?)")));
        let config: VgmConfig = serde_json::from_str(get(META_CONFIG)?).map_err(|e| bad(format!("{META_CONFIG}: {e}")))?;
        config.validate().map_err(|e| bad(format!("{META_CONFIG}: {e}")))?;
        let record: VgmTrainingRecord = serde_json::from_str(get(META_RECORD)?).map_err(|e| bad(format!("{META_RECORD}: {e}")))?;
        let preload_poses: Vec<[f64; 3]> = serde_json::from_str(get(META_PRELOAD_POSES)?).map_err(|e| bad(format!("{META_PRELOAD_POSES}: {e}")))?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
        let pre = tensors.get(PRELOAD_TENSOR).ok_or_else(|| bad(format!("no '{PRELOAD_TENSOR}' tensor")))?;
        let (rows, dim) = pre.dims2().map_err(|e| bad(format!("{PRELOAD_TENSOR}: {e}")))?;
        if dim != config.embed_dim || rows != preload_poses.len() {
            return Err(bad(format!("{PRELOAD_TENSOR}: {rows} x {dim}, expected {} x {}", preload_poses.len(), config.embed_dim)));
        }
        let preload: Vec<Vec<f32>> = pre.to_vec2()?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let model = Vgm::new(vb, &config).map_err(|e| bad(format!("weights do not match the config: {e}")))?;
        Ok(VgmPolicy { model, record, preload, preload_poses })
    }

    pub fn config(&self) -> &VgmConfig {
        &self.model.config
    }

    /// Action probabilities (forward, turn left, turn right) given the graph as of `step` (the
    /// current view already observed) and the unit-length current and goal embeddings.
    pub fn action_probs(&self, graph: &GraphMemory, step: u32, cur: &[f32], goal: &[f32]) -> Result<Vec<f32>, VgmError> {
        let d = self.model.config.embed_dim;
        if cur.len() != d || goal.len() != d || graph.dim() != d {
            return Err(VgmError::Data(format!("expected {d}-d embeddings, got {}, {} and a {}-d graph", cur.len(), goal.len(), graph.dim())));
        }
        let s = SampleRef {
            nodes: (0..graph.len()).map(|i| graph.node_embedding(i)).collect(),
            last_visit: graph.last_visit(),
            step,
            edges: graph.edges(),
            cur,
            goal,
        };
        let b = batch_tensors(std::slice::from_ref(&s), d, self.model.config.width, &Device::Cpu)?;
        let logits = self.model.forward(&b)?;
        Ok(candle_nn::ops::softmax_last_dim(&logits)?.squeeze(0)?.to_vec1()?)
    }
}
