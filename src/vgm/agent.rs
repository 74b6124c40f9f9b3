//! The VGM agents of the evaluation: the frozen encoder embeds the goal image once per episode
//! and the view at every step; the view is observed by the graph memory (a new node or a
//! localization, see `graph`), and the network picks the argmax action over the graph, the view
//! and the goal. The "loaded" variants start every episode with the nodes of one training
//! trajectory (IG-Net sec. 5.1), replayed through the memory at the agent's `th`, all visited at
//! step 0, the agent not yet localized among them.
//!
//! No stop: VGM's action set in IG-Net's setting has 3 actions (A.2), so the agent never declares
//! arrival (its SR-stop is 0 by construction; SR is "within range", as the paper scores it).

use super::graph::{GraphMemory, NodeOrigin};
use super::policy::VgmPolicy;
use crate::agents::{image_fingerprint, Agent, Goal, MemoryGraph, Percept};
use crate::features::FeatureExtractor;
use crate::geometry::Action;
use crate::ignet::train::IGNET_ACTIONS;
use anyhow::Context;
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Embeddings by image fingerprint, shared by the agents of one checkpoint (the four variants
/// and the tuning see the same grid views).
pub type EmbeddingMemo = Arc<Mutex<HashMap<u64, Vec<f32>>>>;

const MEMO_MAX: usize = 16_384;

pub struct VgmAgent {
    name: String,
    policy: Arc<VgmPolicy>,
    encoder: Arc<dyn FeatureExtractor>,
    th: f32,
    loaded: bool,
    memo: EmbeddingMemo,
    graph: GraphMemory,
    goal: Option<Vec<f32>>,
    step: u32,
}

impl VgmAgent {
    /// Load a `vloc train vgm` checkpoint and the frozen encoder its config names.
    pub fn load(checkpoint: &Path) -> anyhow::Result<(Arc<VgmPolicy>, Arc<dyn FeatureExtractor>)> {
        Self::load_with(checkpoint, |name| Ok(Arc::from(crate::features::load(name, None)?)))
    }

    /// Load a checkpoint with the encoder `encoder(name)` gives for the model its config names
    /// (e.g. a memoized model shared with the other agents of a run), checked against it.
    pub fn load_with(checkpoint: &Path, encoder: impl FnOnce(&str) -> anyhow::Result<Arc<dyn FeatureExtractor>>) -> anyhow::Result<(Arc<VgmPolicy>, Arc<dyn FeatureExtractor>)> {
        let policy = VgmPolicy::load(checkpoint)?;
        let cfg = policy.config();
        let encoder = encoder(&cfg.encoder).with_context(|| format!("loading encoder '{}' named in {}", cfg.encoder, checkpoint.display()))?;
        if encoder.dim() != cfg.embed_dim || encoder.name() != cfg.encoder {
            anyhow::bail!("{}: the checkpoint reads {}-d '{}' embeddings, the encoder is {}-d '{}'", checkpoint.display(), cfg.embed_dim, cfg.encoder, encoder.dim(), encoder.name());
        }
        if let Some(want) = &policy.record.encoder_sha256 {
            if want != encoder.weights_sha256() {
                tracing::warn!(checkpoint = %checkpoint.display(), want, got = encoder.weights_sha256(), "encoder weights differ from the ones the checkpoint was trained on");
            }
        }
        Ok((Arc::new(policy), encoder))
    }

    /// An agent over a loaded policy at node threshold `th`, pre-loading the training
    /// trajectory's nodes when `loaded`.
    pub fn new(name: &str, policy: Arc<VgmPolicy>, encoder: Arc<dyn FeatureExtractor>, th: f32, loaded: bool) -> Self {
        let (dim, cap) = (policy.config().embed_dim, policy.config().max_nodes);
        VgmAgent { name: name.into(), policy, encoder, th, loaded, memo: EmbeddingMemo::default(), graph: GraphMemory::new(th, dim, cap), goal: None, step: 0 }
    }

    /// Share an embedding memo with other agents of the same encoder.
    pub fn with_memo(mut self, memo: EmbeddingMemo) -> Self {
        self.memo = memo;
        self
    }

    pub fn threshold(&self) -> f32 {
        self.th
    }

    pub fn graph(&self) -> &GraphMemory {
        &self.graph
    }

    fn embed(&mut self, img: &image::RgbImage) -> anyhow::Result<Vec<f32>> {
        let key = image_fingerprint(img);
        if let Some(e) = self.memo.lock().expect("memo lock").get(&key) {
            return Ok(e.clone());
        }
        let e = self.encoder.embed(std::slice::from_ref(img))?.pop().context("encoder returned no embedding")?;
        let e = super::graph::normalized(&e);
        let mut memo = self.memo.lock().expect("memo lock");
        if memo.len() >= MEMO_MAX {
            memo.clear();
        }
        memo.insert(key, e.clone());
        Ok(e)
    }

    /// A fresh graph for an episode: empty, or the pre-load trajectory's nodes.
    fn fresh_graph(&self) -> GraphMemory {
        let cfg = self.policy.config();
        let mut g = GraphMemory::new(self.th, cfg.embed_dim, cfg.max_nodes);
        if self.loaded {
            for (i, e) in self.policy.preload.iter().enumerate() {
                g.observe(e, 0, NodeOrigin::Loaded(i as u32));
            }
            g.set_visit_times(0);
            g.clear_current();
        }
        g
    }
}

fn argmax(p: &[f32]) -> usize {
    let mut best = 0;
    for i in 1..p.len() {
        if p[i] > p[best] {
            best = i;
        }
    }
    best
}

impl Agent for VgmAgent {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, goal: &Goal<'_>) -> anyhow::Result<()> {
        self.goal = Some(self.embed(goal.image)?);
        self.graph = self.fresh_graph();
        self.step = 0;
        Ok(())
    }

    fn act(&mut self, percept: &Percept<'_>) -> anyhow::Result<Action> {
        let cur = self.embed(percept.image)?;
        let goal = self.goal.clone().context("VgmAgent::act before reset")?;
        self.graph.observe(&cur, self.step, NodeOrigin::Step(self.step));
        let p = self.policy.action_probs(&self.graph, self.step, &cur, &goal)?;
        self.step += 1;
        Ok(IGNET_ACTIONS[argmax(&p)])
    }

    fn memory_graph(&self) -> Option<MemoryGraph> {
        let origins = self.graph.origins().to_vec();
        let loaded_poses = if self.loaded { self.policy.preload_poses.clone() } else { Vec::new() };
        Some(MemoryGraph { th: self.th, nodes: origins, edges: self.graph.edges().to_vec(), loaded_poses })
    }
}
