//! The multi-target row of Rosano et al.'s Table 3: Zhu et al. 2017's target-driven model,
//! trained by synchronous batched actors. We call it A2C-multi, not A3C: Zhu et al. train it
//! with asynchronous workers (A3C); on two shared cores, asynchronous threads would add lock or
//! Hogwild contention on a 3.4M-parameter model for at most two workers, while one learner
//! stepping 16 actors in lockstep batches the matrix products (one gemm per layer per update
//! instead of one per actor-step) and stays reproducible bit for bit. The model and the loss
//! are Zhu et al.'s; only the way gradients are gathered differs.
//!
//! Architecture (Rosano et al. sec. 4.2 after Zhu et al.): the features of the last 4 visited
//! states concatenated -> 512 (ReLU); the target's features replicated 4 times -> 512 through
//! the same layer (Zhu et al.'s siamese layer: the replication exists so that one layer reads
//! both); the two concatenated -> 512 -> 512 (ReLU) -> 4 action logits + 1 value. Zhu et al.'s
//! scene-specific heads are one here: one model per environment.

use super::features::{PerceptFeatures, Standardizer, StateFeatures};
use super::nn::{self, Adam, Linear, Mlp, Trace};
use super::{greedy_steps, train_loop, ActorCritic, LoopConfig, Obs, RewardSpec, RlError, TableEnv, TrainSummary};
use crate::agents::{Agent, Goal, Percept};
use crate::geometry::{Action, Pose};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

const FORMAT: &str = "vloc-rl-a2c-multi/1";
const META: &str = "vloc.rl.a2c_multi";
/// Visited states fed to the model (Zhu et al.: 4).
pub const HISTORY: usize = 4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiConfig {
    /// Width of the siamese layer (512).
    pub siamese: usize,
    /// Widths of the two layers after the fusion (512, 512).
    pub hidden: [usize; 2],
    /// Random starts per target of the optimality check (greedy rollouts with the history).
    pub check_starts: usize,
    /// Steps over the shortest path a checked rollout may take (2: one turn the wrong way).
    /// Zero demands shortest paths; the history model rarely sees the all-start history
    /// `[s, s, s, s]` of a rollout's first step (once per episode), and its greedy choice there
    /// stays a coin toss between the two turns long after the rest of the policy is optimal.
    pub check_slack: u32,
    /// Per-layer rates inversely proportional to the layer's fan-in, the siamese layer at the
    /// base rate (`--rates fan-in`). Adam moves every weight by about its rate per step, so a
    /// unit's input moves by about rate x fan-in: with one rate for all, the rate the
    /// 5,120-input siamese layer tolerates (3e-5) leaves the 512-1,024-input trunk 5-10x
    /// slower than it need be. False (one rate) in checkpoints written before the option.
    #[serde(default)]
    pub fan_in_rates: bool,
    pub train: LoopConfig,
}

impl MultiConfig {
    /// The paper's architecture with our loop settings (Zhu et al.'s t_max 5 and clip 40).
    /// The rate is 3e-5, not A2C's 7e-4: Adam moves every weight by about the rate per step, so
    /// a unit of the siamese layer, which sums 4 x 1280 inputs, moves ~fan-in times as much;
    /// at 7e-4 the policy collapsed within the first updates on a 148-state region (50 episodes
    /// in 300,000 steps), at 3e-5 it learned (docs/measurements.md).
    pub fn paper(seed: u64) -> Self {
        MultiConfig {
            siamese: 512,
            hidden: [512, 512],
            check_starts: 20,
            check_slack: 2,
            fan_in_rates: false,
            train: LoopConfig {
                envs: 16,
                t_max: 5,
                gamma: 0.99,
                entropy: 0.01,
                value_coef: 0.5,
                lr: 3e-5,
                clip: 40.0,
                max_episodes: 1_000_000,
                max_frames: 0,
                max_seconds: 0.0,
                check_every: 1000,
                reward: RewardSpec::PAPER,
                seed,
            },
        }
    }

    fn trunk_sizes(&self) -> [usize; 4] {
        [2 * self.siamese, self.hidden[0], self.hidden[1], 5]
    }
}

/// The network (weights only).
#[derive(Debug, Clone, PartialEq)]
pub struct MultiNet {
    pub siamese: Linear,
    pub trunk: Mlp,
}

impl MultiNet {
    pub fn new(dim: usize, cfg: &MultiConfig, rng: &mut ChaCha8Rng) -> Self {
        MultiNet { siamese: Linear::new(HISTORY * dim, cfg.siamese, 1.0, rng), trunk: Mlp::new(&cfg.trunk_sizes(), 0.1, rng) }
    }

    fn params_mut(&mut self) -> Vec<&mut Vec<f32>> {
        let mut v = vec![&mut self.siamese.w, &mut self.siamese.b];
        v.extend(self.trunk.params_mut());
        v
    }

    fn params(&self) -> Vec<&[f32]> {
        let mut v = vec![self.siamese.w.as_slice(), self.siamese.b.as_slice()];
        v.extend(self.trunk.params());
        v
    }

    fn zeros_like(&self) -> Self {
        MultiNet { siamese: self.siamese.zeros_like(), trunk: self.trunk.zeros_like() }
    }

    /// The siamese embedding of a target's features (replicated `HISTORY` times).
    pub fn target_embedding(&self, f: &[f32]) -> Vec<f32> {
        let x: Vec<f32> = (0..HISTORY).flat_map(|_| f.iter().copied()).collect();
        let mut y = Vec::new();
        self.siamese.forward(&x, 1, &mut y);
        nn::relu(&mut y);
        y
    }
}

/// Buffers of one forward pass, kept for the backward.
#[derive(Default)]
struct Pass {
    xh: Vec<f32>,
    xt: Vec<f32>,
    hs: Vec<f32>,
    ht: Vec<f32>,
    slot: Vec<usize>,
    z: Vec<f32>,
    trace: Trace,
}

impl Pass {
    /// Append another pass's rows (its target rows after ours, its slots shifted to them).
    fn append(&mut self, o: &Pass, w: usize) {
        let u = self.ht.len() / w;
        self.xh.extend_from_slice(&o.xh);
        self.xt.extend_from_slice(&o.xt);
        self.hs.extend_from_slice(&o.hs);
        self.ht.extend_from_slice(&o.ht);
        self.slot.extend(o.slot.iter().map(|s| s + u));
        self.z.extend_from_slice(&o.z);
        self.trace.acts.resize_with(o.trace.acts.len(), Vec::new);
        for (a, b) in self.trace.acts.iter_mut().zip(&o.trace.acts) {
            a.extend_from_slice(b);
        }
        self.trace.n += o.trace.n;
    }

    fn clear(&mut self) {
        for v in [&mut self.xh, &mut self.xt, &mut self.hs, &mut self.ht, &mut self.z] {
            v.clear();
        }
        self.slot.clear();
        self.trace.acts.iter_mut().for_each(Vec::clear);
        self.trace.n = 0;
    }
}

/// The network with its training state.
pub struct MultiTrainer {
    pub net: MultiNet,
    grad: MultiNet,
    opt: Adam,
    clip: f32,
    pass: Pass,
    /// The rollout's passes since the last update, and their observations.
    kept: Pass,
    kept_obs: Vec<Obs>,
    /// Target-branch rows computed since the last update (the weights have not changed since):
    /// target id -> its siamese output. A rollout's 16 actors share ~8 of 10 targets, which
    /// every step's forward computed again (a third of its siamese rows).
    target_rows: HashMap<u32, Vec<f32>>,
}

impl MultiTrainer {
    pub fn new(net: MultiNet, lr: f32, clip: f32) -> Self {
        let shapes: Vec<usize> = net.params().iter().map(|p| p.len()).collect();
        MultiTrainer { grad: net.zeros_like(), opt: Adam::new(lr, &shapes), net, clip, pass: Pass::default(), kept: Pass::default(), kept_obs: Vec::new(), target_rows: HashMap::new() }
    }

    /// Each layer's rate scaled by (siamese fan-in / its fan-in), weights and bias alike.
    pub fn with_fan_in_rates(mut self) -> Self {
        let base = self.net.siamese.inp as f32;
        let mut scales = vec![1.0, 1.0];
        for l in &self.net.trunk.layers {
            let s = base / l.inp as f32;
            scales.extend([s, s]);
        }
        self.opt = std::mem::replace(&mut self.opt, Adam::new(0.0, &[])).with_scales(scales);
        self
    }

    fn run(&mut self, feats: &StateFeatures, obs: &[Obs]) {
        let p = &mut self.pass;
        let (d, w) = (feats.dim, self.net.siamese.out);
        p.xh.clear();
        p.xt.clear();
        p.slot.clear();
        let mut targets: Vec<u32> = Vec::new();
        for o in obs {
            for &s in &o.hist.states {
                p.xh.extend_from_slice(feats.row(s));
            }
            // Actors share targets: the target branch runs once per distinct target.
            let u = match targets.iter().position(|&t| t == o.target) {
                Some(u) => u,
                None => {
                    targets.push(o.target);
                    for _ in 0..HISTORY {
                        p.xt.extend_from_slice(feats.row(o.target));
                    }
                    targets.len() - 1
                }
            };
            p.slot.push(u);
        }
        debug_assert_eq!(p.xh.len(), obs.len() * HISTORY * d);
        self.net.siamese.forward(&p.xh, obs.len(), &mut p.hs);
        nn::relu(&mut p.hs);
        // Only the targets not yet computed since the last update go through the layer.
        let fresh: Vec<usize> = (0..targets.len()).filter(|&u| !self.target_rows.contains_key(&targets[u])).collect();
        if !fresh.is_empty() {
            let x: Vec<f32> = fresh.iter().flat_map(|&u| p.xt[u * HISTORY * d..(u + 1) * HISTORY * d].iter().copied()).collect();
            let mut y = Vec::new();
            self.net.siamese.forward(&x, fresh.len(), &mut y);
            nn::relu(&mut y);
            for (i, &u) in fresh.iter().enumerate() {
                self.target_rows.insert(targets[u], y[i * w..(i + 1) * w].to_vec());
            }
        }
        p.ht.clear();
        for t in &targets {
            p.ht.extend_from_slice(&self.target_rows[t]);
        }
        p.z.clear();
        for (i, &u) in p.slot.iter().enumerate() {
            p.z.extend_from_slice(&p.hs[i * w..(i + 1) * w]);
            p.z.extend_from_slice(&p.ht[u * w..(u + 1) * w]);
        }
        self.net.trunk.forward(&p.z, obs.len(), &mut p.trace);
    }
}

impl MultiTrainer {
    /// The gradient of `sum(d * outputs)` of the last `run`, into `self.grad` (zeroed first):
    /// the trunk, then the two siamese branches (the target branch once per distinct target,
    /// its gradient summed over the samples that share it).
    fn backward(&mut self, d: &[f32]) {
        for g in self.grad.params_mut() {
            g.fill(0.0);
        }
        let p = &self.pass;
        let n = p.slot.len();
        let w = self.net.siamese.out;
        let mut dz = Vec::new();
        self.net.trunk.backward(&p.trace, d, &mut self.grad.trunk, Some(&mut dz));
        let u = p.ht.len() / w;
        let mut dhs = vec![0f32; n * w];
        let mut dht = vec![0f32; u * w];
        for (i, &s) in p.slot.iter().enumerate() {
            dhs[i * w..(i + 1) * w].copy_from_slice(&dz[i * 2 * w..i * 2 * w + w]);
            for (a, b) in dht[s * w..(s + 1) * w].iter_mut().zip(&dz[i * 2 * w + w..(i + 1) * 2 * w]) {
                *a += b;
            }
        }
        nn::relu_backward(&p.hs, &mut dhs);
        nn::relu_backward(&p.ht, &mut dht);
        self.net.siamese.backward(&p.xh, &dhs, n, &mut self.grad.siamese, None);
        self.net.siamese.backward(&p.xt, &dht, u, &mut self.grad.siamese, None);
    }
}

impl ActorCritic for MultiTrainer {
    fn forward(&mut self, feats: &StateFeatures, obs: &[Obs], out: &mut Vec<f32>) {
        self.run(feats, obs);
        out.clear();
        out.extend_from_slice(self.pass.trace.output());
    }

    fn forward_rollout(&mut self, feats: &StateFeatures, obs: &[Obs], out: &mut Vec<f32>) {
        self.forward(feats, obs, out);
        self.kept.append(&self.pass, self.net.siamese.out);
        self.kept_obs.extend_from_slice(obs);
    }

    fn update(&mut self, feats: &StateFeatures, obs: &[Obs], grad: &mut dyn FnMut(&[f32], &mut [f32])) {
        // The rollout's kept activations are this batch's forward (same weights, same rows, the
        // same kernel per row): about a quarter of an update's arithmetic saved.
        if self.kept_obs == obs {
            std::mem::swap(&mut self.pass, &mut self.kept);
        } else {
            self.run(feats, obs);
        }
        self.kept.clear();
        self.kept_obs.clear();
        // The step below changes the weights.
        self.target_rows.clear();
        let mut d = vec![0f32; obs.len() * 5];
        grad(self.pass.trace.output(), &mut d);
        self.backward(&d);
        nn::clip_global_norm(&mut self.grad.params_mut(), self.clip);
        let gs: Vec<&[f32]> = self.grad.params();
        self.opt.step(self.net.params_mut(), &gs);
    }
}

/// The optimality check: greedy rollouts (with the 4-state history) from `starts` random states
/// per target, each arriving within `slack` steps of the fewest possible. Returns the fraction
/// that did.
pub fn optimal_fraction(env: &TableEnv, t: &mut MultiTrainer, feats: &StateFeatures, targets: &[u32], starts: usize, slack: u32, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut ok, mut all) = (0usize, 0usize);
    let mut out = Vec::new();
    for &target in targets {
        let best = env.steps_to(target);
        let cand: Vec<u32> = env.starts_for(target);
        for _ in 0..starts.min(cand.len()) {
            let s = cand[rng.random_range(0..cand.len())];
            let b = best[s as usize];
            let steps = greedy_steps(env, s, target, b + slack, &mut |o| {
                t.forward(feats, std::slice::from_ref(o), &mut out);
                nn::argmax(&out[..4])
            });
            ok += usize::from(steps.is_some());
            all += 1;
        }
    }
    ok as f64 / all.max(1) as f64
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct MultiMeta {
    format: String,
    config: MultiConfig,
    encoder: String,
    encoder_sha256: String,
    dim: usize,
    data: String,
    /// (state id, [x, y, yaw_deg]) of the training targets.
    targets: Vec<(u32, [f64; 3])>,
    summary: TrainSummary,
    /// The last optimality check's fraction of optimal greedy rollouts.
    optimal_fraction: f64,
    /// The runs this one continued (`--init`), oldest first.
    #[serde(default)]
    earlier: Vec<TrainSummary>,
}

/// A trained multi-target model and what it needs at test time.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiModel {
    pub config: MultiConfig,
    pub encoder: String,
    pub encoder_sha256: String,
    pub standardizer: Standardizer,
    pub data: String,
    pub targets: Vec<(u32, [f64; 3])>,
    pub summary: TrainSummary,
    pub optimal_fraction: f64,
    /// The training runs this model continued from (`vloc train a2c-multi --init`), oldest
    /// first; `summary` is this run's alone.
    pub earlier: Vec<TrainSummary>,
    pub net: MultiNet,
}

/// Train one model on all `targets` of the environment; `tick` gets the finished episodes.
pub fn train(env: &TableEnv, feats: &StateFeatures, targets: &[(u32, Pose)], cfg: &MultiConfig, data: &str, tick: &mut dyn FnMut(u64)) -> Result<MultiModel, RlError> {
    train_from(None, env, feats, targets, cfg, data, tick)
}

/// [`train`], starting from `init`'s weights when given (a continued run: the same widths,
/// features, standardisation and training targets, checked; the optimiser's moments start
/// afresh). The result lists `init`'s runs in `earlier`.
pub fn train_from(init: Option<&MultiModel>, env: &TableEnv, feats: &StateFeatures, targets: &[(u32, Pose)], cfg: &MultiConfig, data: &str, tick: &mut dyn FnMut(u64)) -> Result<MultiModel, RlError> {
    if cfg.siamese == 0 || cfg.hidden.contains(&0) {
        return Err(RlError::Settings(format!("layer widths {} {:?}: expected positive", cfg.siamese, cfg.hidden)));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.train.seed);
    let ids: Vec<u32> = targets.iter().map(|t| t.0).collect();
    let (net, earlier) = match init {
        None => (MultiNet::new(feats.dim, cfg, &mut rng), Vec::new()),
        Some(m) => {
            let theirs: Vec<u32> = m.targets.iter().map(|t| t.0).collect();
            let why = if (m.config.siamese, m.config.hidden) != (cfg.siamese, cfg.hidden) {
                Some(format!("layer widths {} {:?}, these settings {} {:?}", m.config.siamese, m.config.hidden, cfg.siamese, cfg.hidden))
            } else if m.dim() != feats.dim || m.encoder != feats.encoder {
                Some(format!("{}-d {} features, these {}-d {}", m.dim(), m.encoder, feats.dim, feats.encoder))
            } else if theirs != ids {
                Some(format!("training targets {theirs:?}, these {ids:?}"))
            } else if m.standardizer != feats.standardizer {
                Some("another feature standardisation (another environment's states)".to_string())
            } else {
                None
            };
            if let Some(why) = why {
                return Err(RlError::Settings(format!("--init: the checkpoint has {why}")));
            }
            let mut earlier = m.earlier.clone();
            earlier.push(m.summary.clone());
            (m.net.clone(), earlier)
        }
    };
    let mut t = MultiTrainer::new(net, cfg.train.lr, cfg.train.clip);
    if cfg.fan_in_rates {
        t = t.with_fan_in_rates();
    }
    let mut last = 0.0;
    let check_seed = cfg.train.seed ^ 0xC0FFEE;
    let summary = train_loop(env, feats, &ids, &mut t, &cfg.train, &mut |m: &mut MultiTrainer| {
        last = optimal_fraction(env, m, feats, &ids, cfg.check_starts, cfg.check_slack, check_seed);
        last >= 1.0
    }, tick)?;
    if cfg.train.check_every == 0 || summary.stop != super::StopReason::Optimal {
        last = optimal_fraction(env, &mut t, feats, &ids, cfg.check_starts, cfg.check_slack, check_seed);
    }
    Ok(MultiModel {
        config: cfg.clone(),
        encoder: feats.encoder.clone(),
        encoder_sha256: feats.encoder_sha256.clone(),
        standardizer: feats.standardizer.clone(),
        data: data.to_string(),
        targets: targets.iter().map(|(s, p)| (*s, [p.x, p.y, p.yaw_deg()])).collect(),
        summary,
        optimal_fraction: last,
        earlier,
        net: t.net,
    })
}

fn ck(path: &Path, message: impl Into<String>) -> RlError {
    RlError::Checkpoint { path: path.display().to_string(), message: message.into() }
}

impl MultiModel {
    pub fn dim(&self) -> usize {
        self.standardizer.dim()
    }

    pub fn save(&self, path: &Path) -> Result<(), RlError> {
        let b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let s = &self.net.siamese;
        let mut t = vec![
            ("norm.mean".to_string(), vec![self.dim()], b(&self.standardizer.mean)),
            ("norm.std".to_string(), vec![self.dim()], b(&self.standardizer.std)),
            ("siamese.weight".to_string(), vec![s.out, s.inp], b(&s.w)),
            ("siamese.bias".to_string(), vec![s.out], b(&s.b)),
        ];
        nn::mlp_tensors("trunk", &self.net.trunk, &mut t);
        let meta = MultiMeta {
            format: FORMAT.into(),
            config: self.config.clone(),
            encoder: self.encoder.clone(),
            encoder_sha256: self.encoder_sha256.clone(),
            dim: self.dim(),
            data: self.data.clone(),
            targets: self.targets.clone(),
            summary: self.summary.clone(),
            optimal_fraction: self.optimal_fraction,
            earlier: self.earlier.clone(),
        };
        let bytes = nn::serialize(&t, HashMap::from([(META.to_string(), serde_json::to_string(&meta).expect("json"))])).map_err(|m| ck(path, m))?;
        crate::util::write_atomic(path, &bytes).map_err(|e| ck(path, format!("cannot write: {e}")))
    }

    pub fn load(path: &Path) -> Result<Self, RlError> {
        let bytes = std::fs::read(path).map_err(|e| ck(path, format!("cannot read: {e}")))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| ck(path, format!("not a safetensors file: {e}")))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| ck(path, e.to_string()))?;
        let raw = header.metadata().as_ref().and_then(|m| m.get(META)).ok_or_else(|| ck(path, format!("no '{META}' metadata: not an A2C-multi checkpoint (vloc train a2c-multi)")))?;
        let meta: MultiMeta = serde_json::from_str(raw).map_err(|e| ck(path, format!("metadata '{META}': {e}")))?;
        if meta.format != FORMAT {
            return Err(ck(path, format!("format '{}', expected '{FORMAT}'", meta.format)));
        }
        let dim = meta.dim;
        let r = |name: &str, shape: &[usize]| nn::read_f32(&st, name, shape).map_err(|m| ck(path, m));
        let standardizer = Standardizer { mean: r("norm.mean", &[dim])?, std: r("norm.std", &[dim])? };
        let (w, inp) = (meta.config.siamese, HISTORY * dim);
        let siamese = Linear { inp, out: w, w: r("siamese.weight", &[w, inp])?, b: r("siamese.bias", &[w])? };
        let trunk = nn::read_mlp(&st, "trunk", &meta.config.trunk_sizes()).map_err(|m| ck(path, m))?;
        Ok(MultiModel {
            config: meta.config,
            encoder: meta.encoder,
            encoder_sha256: meta.encoder_sha256,
            standardizer,
            data: meta.data,
            targets: meta.targets,
            summary: meta.summary,
            optimal_fraction: meta.optimal_fraction,
            earlier: meta.earlier,
            net: MultiNet { siamese, trunk },
        })
    }
}

/// The A2C-multi agent: the target is the goal image (its features through the siamese layer,
/// once per episode); each step it appends the view's features to its 4-state history and
/// samples the action from the policy (seeded per episode).
pub struct MultiAgent {
    name: String,
    model: MultiModel,
    feats: PerceptFeatures,
    target: Option<Vec<f32>>,
    hist: Vec<Arc<Vec<f32>>>,
    greedy: bool,
    seed: u64,
    episode: u64,
    rng: ChaCha8Rng,
    trace: Trace,
}

impl MultiAgent {
    pub fn load(path: &Path, seed: u64, greedy: bool) -> anyhow::Result<Self> {
        let model = MultiModel::load(path)?;
        let enc = crate::features::load(&model.encoder, None)?;
        Self::with_encoder(model, enc, seed, greedy)
    }

    pub fn with_encoder(model: MultiModel, enc: Box<dyn crate::features::FeatureExtractor>, seed: u64, greedy: bool) -> anyhow::Result<Self> {
        let feats = PerceptFeatures::new(enc, model.standardizer.clone(), &model.encoder)?;
        if feats.encoder_sha256() != model.encoder_sha256 {
            tracing::warn!(want = %model.encoder_sha256, got = feats.encoder_sha256(), "encoder weights differ from the ones the model was trained on");
        }
        Ok(MultiAgent { name: "a2c-multi".into(), model, feats, target: None, hist: Vec::new(), greedy, seed, episode: 0, rng: ChaCha8Rng::seed_from_u64(seed), trace: Trace::default() })
    }

    pub fn with_name(mut self, name: &str) -> Self {
        self.name = name.to_string();
        self
    }

    pub fn model(&self) -> &MultiModel {
        &self.model
    }
}

impl Agent for MultiAgent {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, goal: &Goal<'_>) -> anyhow::Result<()> {
        self.episode += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let g = self.feats.of(goal.image)?;
        self.target = Some(self.model.net.target_embedding(&g));
        self.hist.clear();
        Ok(())
    }

    fn number_next_episode(&mut self, n: u64) {
        // `reset` counts up to n.
        self.episode = n.saturating_sub(1);
    }

    fn act(&mut self, percept: &Percept<'_>) -> anyhow::Result<Action> {
        let ht = self.target.as_ref().ok_or_else(|| anyhow::anyhow!("MultiAgent::act before reset"))?;
        let f = self.feats.of(percept.image)?;
        if self.hist.is_empty() {
            self.hist = vec![f; HISTORY];
        } else {
            self.hist.remove(0);
            self.hist.push(f);
        }
        let x: Vec<f32> = self.hist.iter().flat_map(|v| v.iter().copied()).collect();
        let mut hs = Vec::new();
        self.model.net.siamese.forward(&x, 1, &mut hs);
        nn::relu(&mut hs);
        hs.extend_from_slice(ht);
        self.model.net.trunk.forward(&hs, 1, &mut self.trace);
        let mut logp = [0f32; 4];
        nn::log_softmax(&self.trace.output()[..4], &mut logp);
        let a = if self.greedy { nn::argmax(&logp) } else { nn::sample(&logp, &mut self.rng) };
        Ok(Action::ALL[a])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rl::features::synthetic;

    fn small(seed: u64) -> MultiConfig {
        let mut c = MultiConfig::paper(seed);
        c.siamese = 64;
        c.hidden = [64, 64];
        // 48-d inputs: the small rate of the 5,120-d model would only slow the test down.
        c.train.lr = 7e-4;
        c.train.max_episodes = 150_000;
        c.train.check_every = 200;
        c.train.reward.max_steps = 200;
        c.check_starts = 12;
        c
    }

    /// Features of a 3-cell corridor (5-d), the small configuration and a net drawn from it: the
    /// gradient tests' fixture.
    fn corridor_net() -> (StateFeatures, MultiConfig, MultiNet) {
        let env = TableEnv::corridor(3);
        let feats = synthetic(env.len(), 5, 2);
        let cfg = small(1);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let net = MultiNet::new(5, &cfg, &mut rng);
        (feats, cfg, net)
    }

    #[test]
    fn the_backward_through_the_siamese_branches_matches_finite_differences() {
        let (feats, _, net) = corridor_net();
        let mut h = crate::rl::History::start(0);
        h.push(4);
        let obs = [Obs { hist: h, target: 8 }, Obs { hist: crate::rl::History::start(3), target: 8 }, Obs { hist: h, target: 1 }];
        // A linear functional of the outputs: its gradient through the net is what update() applies.
        let c: Vec<f32> = (0..15).map(|i| ((i * 7) % 5) as f32 * 0.1 - 0.2).collect();
        let f = |net: &MultiNet| -> f64 {
            let mut t = MultiTrainer::new(net.clone(), 1e-3, 1e9);
            let mut out = Vec::new();
            t.forward(&feats, &obs, &mut out);
            out.iter().zip(&c).map(|(a, b)| (*a * *b) as f64).sum()
        };
        let mut t = MultiTrainer::new(net.clone(), 1e-3, 1e9);
        t.run(&feats, &obs);
        t.backward(&c);
        let g = &t.grad;
        let eps = 1e-3;
        let mut worst = 0.0f64;
        for j in (0..net.siamese.w.len()).step_by(7) {
            let mut a = net.clone();
            a.siamese.w[j] += eps;
            let up = f(&a);
            a.siamese.w[j] -= 2.0 * eps;
            let fd = (up - f(&a)) / (2.0 * eps as f64);
            worst = worst.max((fd - g.siamese.w[j] as f64).abs() / (1e-2 + fd.abs()));
        }
        for j in (0..net.trunk.layers[0].w.len()).step_by(5) {
            let mut a = net.clone();
            a.trunk.layers[0].w[j] += eps;
            let up = f(&a);
            a.trunk.layers[0].w[j] -= 2.0 * eps;
            let fd = (up - f(&a)) / (2.0 * eps as f64);
            worst = worst.max((fd - g.trunk.layers[0].w[j] as f64).abs() / (1e-2 + fd.abs()));
        }
        assert!(worst < 2e-2, "gradient off by {worst}");
    }

    #[test]
    fn an_update_from_the_kept_rollout_and_target_rows_equals_one_that_runs_the_forward_again() {
        let env = TableEnv::corridor(4);
        let feats = synthetic(env.len(), 6, 5);
        let cfg = small(3);
        let net = MultiNet::new(6, &cfg, &mut ChaCha8Rng::seed_from_u64(9));
        let h = |a: u32, b: u32| {
            let mut h = crate::rl::History::start(a);
            h.push(b);
            h
        };
        // Two rollout steps of three actors sharing two targets, then the update on all six.
        let s1 = [Obs { hist: h(0, 1), target: 9 }, Obs { hist: h(4, 5), target: 3 }, Obs { hist: h(7, 7), target: 9 }];
        let s2 = [Obs { hist: h(1, 2), target: 9 }, Obs { hist: h(5, 6), target: 3 }, Obs { hist: h(7, 8), target: 9 }];
        let batch: Vec<Obs> = s1.iter().chain(&s2).copied().collect();
        let d: Vec<f32> = (0..30).map(|i| ((i * 7) % 5) as f32 * 0.1 - 0.2).collect();
        let mut grad = |_o: &[f32], g: &mut [f32]| g.copy_from_slice(&d);
        let mut out = Vec::new();
        let mut kept = MultiTrainer::new(net.clone(), 1e-3, 40.0);
        kept.forward_rollout(&feats, &s1, &mut out);
        kept.forward_rollout(&feats, &s2, &mut out);
        // A bootstrap forward between the rollout and the update is not part of the batch.
        kept.forward(&feats, &s1[..1], &mut out);
        assert_eq!(kept.kept_obs, batch);
        // The two targets' siamese rows were computed once for the three forwards.
        assert_eq!(kept.target_rows.len(), 2);
        kept.update(&feats, &batch, &mut grad);
        assert!(kept.kept_obs.is_empty() && kept.kept.slot.is_empty());
        assert!(kept.target_rows.is_empty(), "the update's weight change drops the target rows");
        let mut again = MultiTrainer::new(net.clone(), 1e-3, 40.0);
        again.update(&feats, &batch, &mut grad);
        let diff = |a: &MultiNet, b: &MultiNet| a.params().iter().zip(b.params()).flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs())).fold(0f32, f32::max);
        // The same arithmetic up to the forward kernel's grouping of rows (~1 ulp).
        assert!(diff(&kept.net, &again.net) < 1e-6, "kept vs recomputed: {}", diff(&kept.net, &again.net));
        assert!(diff(&kept.net, &net) > 1e-4, "the update moved the weights");
        // Kept activations of other observations are not used.
        let mut other = MultiTrainer::new(net.clone(), 1e-3, 40.0);
        other.forward_rollout(&feats, &s2, &mut out);
        other.update(&feats, &batch, &mut grad);
        assert!(diff(&other.net, &again.net) < 1e-6);
    }

    #[test]
    fn a_run_continues_from_a_checkpoint_of_the_same_setting_only() {
        let env = TableEnv::corridor(4);
        let feats = synthetic(env.len(), 6, 5);
        let mut cfg = small(3);
        cfg.train.max_frames = 16 * 5 * 4;
        cfg.train.check_every = 0;
        let targets = [(3u32, Pose::from_degrees(1.5, 0.5, 0.0, 0.0)), (9u32, Pose::from_degrees(2.5, 0.5, 0.0, 90.0))];
        let first = train(&env, &feats, &targets, &cfg, "corridor", &mut |_| {}).unwrap();
        let next = train_from(Some(&first), &env, &feats, &targets, &cfg, "corridor", &mut |_| {}).unwrap();
        assert_eq!(next.earlier, vec![first.summary.clone()]);
        assert_ne!(next.net, first.net, "trained on");
        // Four updates from the first run's weights stay near them; a fresh start does not.
        let d = |a: &MultiNet, b: &MultiNet| a.siamese.w.iter().zip(&b.siamese.w).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(d(&next.net, &first.net) < 0.05, "{}", d(&next.net, &first.net));
        let d2 = tempfile::tempdir().unwrap();
        let p = d2.path().join("next.safetensors");
        next.save(&p).unwrap();
        assert_eq!(MultiModel::load(&p).unwrap().earlier, next.earlier);
        let other = [targets[0], (5u32, Pose::from_degrees(1.5, 0.5, 0.0, 90.0))];
        let e = train_from(Some(&first), &env, &feats, &other, &cfg, "corridor", &mut |_| {}).unwrap_err().to_string();
        assert!(e.contains("training targets [3, 9], these [3, 5]"), "{e}");
        let mut wide = cfg.clone();
        wide.siamese = 32;
        let e = train_from(Some(&first), &env, &feats, &targets, &wide, "corridor", &mut |_| {}).unwrap_err().to_string();
        assert!(e.contains("layer widths 64"), "{e}");
    }

    #[test]
    fn fan_in_rates_step_each_layer_by_the_siamese_fan_in_over_its_own() {
        let (feats, cfg, net) = corridor_net();
        let obs = [Obs { hist: crate::rl::History::start(0), target: 8 }, Obs { hist: crate::rl::History::start(3), target: 1 }];
        let c: Vec<f32> = (0..10).map(|i| ((i * 7) % 5) as f32 * 0.1 - 0.2).collect();
        // Adam's first step moves every weight with a non-zero gradient by its rate (m/sqrt(v) =
        // +-1), so the largest move per layer is the layer's rate.
        let moved = |fan_in: bool| -> Vec<f32> {
            let mut t = MultiTrainer::new(net.clone(), 1e-3, 1e9);
            if fan_in {
                t = t.with_fan_in_rates();
            }
            t.update(&feats, &obs, &mut |_o: &[f32], d: &mut [f32]| d.copy_from_slice(&c));
            let before = net.params();
            let after = t.net.params();
            before.iter().zip(&after).step_by(2).map(|(b, a)| b.iter().zip(a.iter()).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)).collect()
        };
        let (one, fan) = (moved(false), moved(true));
        let fan_ins = [HISTORY * 5, 2 * cfg.siamese, cfg.hidden[0], cfg.hidden[1]];
        for (i, (&o, &f)) in one.iter().zip(&fan).enumerate() {
            assert!((o - 1e-3).abs() < 1e-5, "layer {i}: one rate moved {o}");
            let want = 1e-3 * (HISTORY * 5) as f32 / fan_ins[i] as f32;
            assert!((f - want).abs() < 1e-2 * want, "layer {i}: moved {f}, want {want}");
        }
        // The choice is recorded with the checkpoint's hyperparameters; older ones had one rate.
        let mut c = cfg.clone();
        c.fan_in_rates = true;
        let back: MultiConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert!(back.fan_in_rates);
        let mut old = serde_json::to_value(&cfg).unwrap();
        old.as_object_mut().unwrap().remove("fan_in_rates");
        assert!(!serde_json::from_value::<MultiConfig>(old).unwrap().fan_in_rates);
    }

    #[test]
    fn a_corridor_with_two_targets_is_solved_and_the_checkpoint_round_trips() {
        let env = TableEnv::corridor(5);
        let feats = synthetic(env.len(), 12, 3);
        let cfg = small(7);
        let targets = [(16u32, Pose::from_degrees(4.5, 0.5, 0.0, 0.0)), (2u32, Pose::from_degrees(0.5, 0.5, 0.0, 180.0))];
        let t0 = std::time::Instant::now();
        let m = train(&env, &feats, &targets, &cfg, "corridor", &mut |_| {}).unwrap();
        assert_eq!(m.summary.stop, crate::rl::StopReason::Optimal, "{:?} optimal {}", m.summary.stop, m.optimal_fraction);
        assert!(t0.elapsed().as_secs() < 90);
        let again = train(&env, &feats, &targets, &cfg, "corridor", &mut |_| {}).unwrap();
        assert_eq!(again.net, m.net, "seeded");
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("multi.safetensors");
        m.save(&p).unwrap();
        let back = MultiModel::load(&p).unwrap();
        assert_eq!((&back.net, &back.standardizer, &back.config), (&m.net, &m.standardizer, &m.config));
        assert_eq!(back.targets.iter().map(|t| t.0).collect::<Vec<_>>(), vec![16, 2]);
        assert!(crate::rl::A2cSet::load(&p).unwrap_err().to_string().contains("not an A2C checkpoint"));
    }
}
