//! The IG-Net agent for the evaluation harness: the frozen encoder named in the checkpoint embeds
//! the goal image once per episode and the observation at every step; the fusion transformer's
//! action head picks the action (argmax, or seeded sampling as an option).
//!
//! Stop rule (the paper has none: its success is "within range of the goal", with no stop
//! action): the agent declares arrival when the navigation-distance head, denormalised to metres
//! of path, says the goal is within `stop_distance_m`. The head predicts path length, which is
//! at least the Euclidean distance, so this errs on the side of stopping inside the radius. The
//! default, 4 m, is half the IG-Net protocol's 8 m success radius: a distance error of up to 4 m
//! still stops inside it. This drives only the "success with stop" column; plain success does not
//! depend on it.

use super::train::{IgNetPolicy, IGNET_ACTIONS};
use crate::agents::{Agent, Goal, Percept};
use crate::features::{FeatureExtractor, Memoized};
use crate::geometry::Action;
use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::sync::Arc;

/// Observation embeddings kept by an agent with its own encoder: a grid env of a whole map has
/// ~8k distinct images (1280 f32 each: ~40 MB); past this the memo starts again.
const MEMO_MAX: usize = 16_384;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IgNetAgentOptions {
    /// Sample the action from the action head's softmax instead of taking its argmax.
    pub sample: bool,
    /// Seed of the sampling (reseeded per episode, so the same episode order gives the same walk).
    pub seed: u64,
    /// Declare arrival when the predicted navigation distance is at most this (metres).
    pub stop_distance_m: f64,
}

impl Default for IgNetAgentOptions {
    fn default() -> Self {
        IgNetAgentOptions { sample: false, seed: 0, stop_distance_m: 4.0 }
    }
}

pub struct IgNetAgent {
    name: String,
    policy: IgNetPolicy,
    /// The frozen encoder behind a memo of its descriptors (its own, or one shared with the
    /// other agents of a run that embed with the same model).
    encoder: Memoized,
    opts: IgNetAgentOptions,
    goal: Option<Arc<[f32]>>,
    /// The distance head's last prediction (metres), after the last `act`.
    last_distance_m: Option<f64>,
    rng: ChaCha8Rng,
    episode: u64,
}

impl IgNetAgent {
    /// Load a checkpoint written by `vloc train ignet` and the frozen encoder its config names
    /// (default weights from the model manifest).
    /// The training settings recorded in the checkpoint (ablation, noise, epochs, ...).
    pub fn train_config(&self) -> &crate::ignet::TrainConfig {
        &self.policy.train
    }

    pub fn load(checkpoint: &Path, opts: IgNetAgentOptions) -> anyhow::Result<IgNetAgent> {
        let policy = IgNetPolicy::load(checkpoint)?;
        let cfg = &policy.model.config;
        let encoder = crate::features::load(&cfg.encoder, None)
            .with_context(|| format!("loading encoder '{}' named in {}", cfg.encoder, checkpoint.display()))?;
        Self::with_encoder(checkpoint, policy, encoder, opts)
    }

    /// Build from an already loaded policy and encoder (e.g. an encoder with other weights).
    pub fn with_encoder(
        checkpoint: &Path,
        policy: IgNetPolicy,
        encoder: Box<dyn FeatureExtractor>,
        opts: IgNetAgentOptions,
    ) -> anyhow::Result<IgNetAgent> {
        Self::with_shared_encoder(checkpoint, policy, Memoized::with_capacity(encoder, MEMO_MAX), opts)
    }

    /// Build from a loaded policy and `encoder`, a memoized model shared with other agents (it
    /// must be the model the checkpoint names).
    pub fn with_shared_encoder(checkpoint: &Path, policy: IgNetPolicy, encoder: Memoized, opts: IgNetAgentOptions) -> anyhow::Result<IgNetAgent> {
        let cfg = &policy.model.config;
        if encoder.dim() != cfg.embed_dim || encoder.name() != cfg.encoder {
            anyhow::bail!(
                "{}: the checkpoint reads {}-d '{}' embeddings, the encoder is {}-d '{}'",
                checkpoint.display(),
                cfg.embed_dim,
                cfg.encoder,
                encoder.dim(),
                encoder.name()
            );
        }
        if let Some(want) = &policy.encoder_sha256 {
            if want != encoder.weights_sha256() {
                tracing::warn!(checkpoint = %checkpoint.display(), want, got = encoder.weights_sha256(), "encoder weights differ from the ones the checkpoint was trained on");
            }
        }
        if !(opts.stop_distance_m >= 0.0) {
            anyhow::bail!("stop distance {} m: expected a non-negative number of metres", opts.stop_distance_m);
        }
        let name = checkpoint.file_stem().and_then(|s| s.to_str()).filter(|s| !s.is_empty()).unwrap_or("ignet").to_string();
        Ok(IgNetAgent {
            name,
            policy,
            encoder,
            opts,
            goal: None,
            last_distance_m: None,
            rng: ChaCha8Rng::seed_from_u64(opts.seed),
            episode: 0,
        })
    }

    /// Rename the agent (the report's row label); the default is the checkpoint's file stem.
    pub fn with_name(mut self, name: &str) -> Self {
        self.name = name.to_string();
        self
    }

    /// The distance head's prediction at the last step, in metres of path.
    pub fn predicted_distance_m(&self) -> Option<f64> {
        self.last_distance_m
    }

    pub fn policy(&self) -> &IgNetPolicy {
        &self.policy
    }

    fn embed(&mut self, img: &image::RgbImage) -> anyhow::Result<Arc<[f32]>> {
        Ok(self.encoder.embed_one(img)?)
    }
}

/// Index of the largest probability (the first one on ties, so argmax is deterministic).
fn argmax(p: &[f32; 3]) -> usize {
    let mut best = 0;
    for i in 1..p.len() {
        if p[i] > p[best] {
            best = i;
        }
    }
    best
}

impl Agent for IgNetAgent {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, goal: &Goal<'_>) -> anyhow::Result<()> {
        self.goal = Some(self.embed(goal.image)?);
        self.last_distance_m = None;
        self.episode += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.opts.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        Ok(())
    }

    fn number_next_episode(&mut self, n: u64) {
        // `reset` counts up to n.
        self.episode = n.saturating_sub(1);
    }

    fn act(&mut self, percept: &Percept<'_>) -> anyhow::Result<Action> {
        let cur = self.embed(percept.image)?;
        let goal = self.goal.as_ref().context("IgNetAgent::act before reset")?;
        let out = self.policy.predict(&cur, goal)?;
        self.last_distance_m = out.distance_m;
        let k = if self.opts.sample {
            let u: f32 = self.rng.random();
            let mut acc = 0.0;
            let mut pick = out.probs.len() - 1;
            for (i, p) in out.probs.iter().enumerate() {
                acc += p;
                if u < acc {
                    pick = i;
                    break;
                }
            }
            pick
        } else {
            argmax(&out.probs)
        };
        Ok(IGNET_ACTIONS[k])
    }

    fn declares_arrival(&self) -> bool {
        self.last_distance_m.is_some_and(|d| d <= self.opts.stop_distance_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_takes_the_first_maximum() {
        assert_eq!(argmax(&[0.2, 0.5, 0.3]), 1);
        assert_eq!(argmax(&[0.4, 0.2, 0.4]), 0);
        assert_eq!(argmax(&[0.1, 0.1, 0.8]), 2);
    }
}
