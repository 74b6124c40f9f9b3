//! Offline training of IG-Net (sec. 4.2 sampling, appendix A.1 hyper-parameters) on frozen
//! encoder embeddings, and the checkpoint format.
//!
//! Sampling: each batch element comes from the position data with probability `p_pos` (0.4) and
//! from the navigation data otherwise. A position sample is a random pair of posed images
//! (o1, o2): relative(p2, p1) and the absolute pose of o1 are its targets, everything else is
//! masked. A navigation sample is a uniformly drawn step t of a trajectory with its goal image:
//! all targets (action, relative pose of the goal, absolute pose of o_t, navigation distance,
//! local and global paths) are used. An "epoch" is as many samples as the data holds (navigation
//! steps + posed images), in batches of `batch_size`.

use super::losses::{losses, Ablation, Targets};
use super::model::{seeded_init, IgNet, IgNetConfig};
use super::targets::{global_steps, local_steps, nav_distance, path_targets, NavDistance, Normalizer, N_PATH};
use super::IgNetError;
use crate::geometry::{relative, Action, Pose};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// The IG-Net action index of a grid action (forward 0, turn left 1, turn right 2).
pub fn action_index(a: Action) -> Option<u32> {
    match a {
        Action::Forward => Some(0),
        Action::TurnLeft => Some(1),
        Action::TurnRight => Some(2),
        Action::Backward => None,
    }
}

pub const IGNET_ACTIONS: [Action; 3] = [Action::Forward, Action::TurnLeft, Action::TurnRight];

/// One expert trajectory: embedding rows and poses of its images (the last one is the goal) and
/// the action taken at each step but the last.
#[derive(Debug, Clone)]
pub struct NavTrajectory {
    pub emb: Vec<usize>,
    pub poses: Vec<Pose>,
    pub actions: Vec<Action>,
}

/// Everything training reads: an embedding matrix and indices into it.
#[derive(Debug, Clone)]
pub struct TrainData {
    /// Row-major (rows x dim) frozen-encoder embeddings.
    pub embeddings: Vec<f32>,
    pub dim: usize,
    /// Posed images: (embedding row, pose).
    pub positions: Vec<(usize, Pose)>,
    pub trajectories: Vec<NavTrajectory>,
}

impl TrainData {
    pub fn validate(&self) -> Result<(), IgNetError> {
        let rows = if self.dim == 0 { 0 } else { self.embeddings.len() / self.dim };
        if self.dim == 0 || self.embeddings.len() % self.dim != 0 {
            return Err(IgNetError::Data(format!("embedding matrix of {} values is not a multiple of dim {}", self.embeddings.len(), self.dim)));
        }
        if self.positions.len() < 2 {
            return Err(IgNetError::Data(format!("need at least 2 posed images, got {}", self.positions.len())));
        }
        if self.trajectories.is_empty() {
            return Err(IgNetError::Data("no navigation trajectories".into()));
        }
        for (i, t) in self.trajectories.iter().enumerate() {
            if t.poses.len() < 2 || t.emb.len() != t.poses.len() || t.actions.len() + 1 != t.poses.len() {
                return Err(IgNetError::Data(format!(
                    "trajectory {i}: {} images, {} poses and {} actions (need >= 2 images, one pose each, one action fewer)",
                    t.emb.len(),
                    t.poses.len(),
                    t.actions.len()
                )));
            }
            if let Some(a) = t.actions.iter().find(|a| action_index(**a).is_none()) {
                return Err(IgNetError::Data(format!("trajectory {i}: action '{a}' is not in IG-Net's action set (forward, turn_left, turn_right)")));
            }
        }
        let max_row = self.positions.iter().map(|p| p.0).chain(self.trajectories.iter().flat_map(|t| t.emb.iter().copied())).max();
        if let Some(m) = max_row.filter(|m| *m >= rows) {
            return Err(IgNetError::Data(format!("embedding row {m} out of range (matrix has {rows} rows)")));
        }
        Ok(())
    }

    fn all_poses(&self) -> Vec<Pose> {
        self.positions.iter().map(|p| p.1).chain(self.trajectories.iter().flat_map(|t| t.poses.iter().copied())).collect()
    }

    fn nav_steps(&self) -> usize {
        self.trajectories.iter().map(|t| t.actions.len()).sum()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub seed: u64,
    pub p_pos: f64,
    pub ablation: Ablation,
    /// Std of Gaussian noise added to the normalised position targets (Table 3), 0 = none.
    pub pos_noise: f64,
    pub nav_distance: NavDistance,
}

impl TrainConfig {
    /// Appendix A.1: Adam, lr 5e-5, batch 16, 100 epochs; p_pos = 0.4 (sec. 4.2).
    pub fn paper() -> Self {
        Self {
            epochs: 100,
            batch_size: 16,
            lr: 5e-5,
            seed: 0,
            p_pos: 0.4,
            ablation: Ablation::None,
            pos_noise: 0.0,
            nav_distance: NavDistance::PathLength,
        }
    }
}

/// A trained model with what is needed to use and reproduce it.
pub struct TrainedIgNet {
    pub varmap: VarMap,
    pub model: IgNet,
    pub normalizer: Normalizer,
    pub train: TrainConfig,
    /// Per epoch: mean (total, action, relative, absolute, distance, local_path, global_path).
    pub history: Vec<[f64; 7]>,
    /// sha256 of the encoder weights the training embeddings came from (recorded in the
    /// checkpoint so the agent can warn when it embeds with different weights).
    pub encoder_sha256: Option<String>,
}

pub(crate) struct Sampler<'a> {
    data: &'a TrainData,
    pub(crate) norm: Normalizer,
    cfg: &'a TrainConfig,
    dev: Device,
    /// Cumulative navigation step counts, for uniform sampling over steps.
    cum_steps: Vec<usize>,
    rng: ChaCha8Rng,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl<'a> Sampler<'a> {
    pub(crate) fn new(data: &'a TrainData, cfg: &'a TrainConfig, dev: &Device) -> candle_core::Result<Self> {
        let mut cum = Vec::with_capacity(data.trajectories.len());
        let mut acc = 0;
        for t in &data.trajectories {
            acc += t.actions.len();
            cum.push(acc);
        }
        Ok(Self {
            data,
            norm: Normalizer::fit(&data.all_poses()),
            cfg,
            dev: dev.clone(),
            cum_steps: cum,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x9e37_79b9),
        })
    }

    fn noisy(&mut self, mut v: [f64; 5]) -> [f64; 5] {
        if self.cfg.pos_noise > 0.0 {
            for x in v.iter_mut().take(3) {
                *x += self.cfg.pos_noise * gauss(&mut self.rng);
            }
        }
        v
    }

    /// Build one batch: (current rows, goal rows, targets as flat vectors).
    pub(crate) fn batch(&mut self, b: usize) -> candle_core::Result<(Tensor, Tensor, Targets)> {
        let dev = &self.dev.clone();
        let d = self.data.dim;
        let (mut cur, mut goal) = (Vec::with_capacity(b * d), Vec::with_capacity(b * d));
        let (mut rel, mut abs, mut dist, mut lp, mut gp, mut act, mut mask) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let row = |r: usize| &self.data.embeddings[r * d..(r + 1) * d];
        for _ in 0..b {
            if self.rng.random::<f64>() < self.cfg.p_pos {
                let n = self.data.positions.len();
                let (i, j) = (self.rng.random_range(0..n), self.rng.random_range(0..n));
                let (r1, p1) = self.data.positions[i];
                let (r2, p2) = self.data.positions[j];
                cur.extend_from_slice(row(r1));
                goal.extend_from_slice(row(r2));
                let r = self.noisy(self.norm.relative(&relative(&p2, &p1)));
                let a = self.noisy(self.norm.absolute(&p1));
                rel.extend(r);
                abs.extend(a);
                dist.push(0.0);
                lp.extend([0.0; N_PATH * 5]);
                gp.extend([0.0; N_PATH * 5]);
                act.push(0u32);
                mask.push(0f32);
            } else {
                let k = self.rng.random_range(0..*self.cum_steps.last().expect("validated: trajectories"));
                let ti = self.cum_steps.partition_point(|&c| c <= k);
                let tr = &self.data.trajectories[ti];
                let t = k - if ti == 0 { 0 } else { self.cum_steps[ti - 1] };
                // Paper's indexing: steps 0..=T carry actions, o_{T+1} is the goal image.
                let big_t = tr.actions.len() - 1;
                let g = tr.poses.len() - 1;
                cur.extend_from_slice(row(tr.emb[t]));
                goal.extend_from_slice(row(tr.emb[g]));
                let r = self.noisy(self.norm.relative(&relative(&tr.poses[g], &tr.poses[t])));
                let a = self.noisy(self.norm.absolute(&tr.poses[t]));
                rel.extend(r);
                abs.extend(a);
                dist.push(self.norm.distance(nav_distance(&tr.poses, t, g, self.cfg.nav_distance)));
                for (steps, out) in [(local_steps(t, big_t), &mut lp), (global_steps(t, big_t), &mut gp)] {
                    for p in &path_targets(&tr.poses, t, steps) {
                        let v = self.noisy(self.norm.relative(p));
                        out.extend(v);
                    }
                }
                act.push(action_index(tr.actions[t]).expect("validated action set"));
                mask.push(1f32);
            }
        }
        let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
        let targets = Targets {
            relative: Tensor::from_vec(f(rel), (b, 5), dev)?,
            absolute: Tensor::from_vec(f(abs), (b, 5), dev)?,
            distance: Tensor::from_vec(f(dist), b, dev)?,
            local_path: Tensor::from_vec(f(lp), (b, N_PATH, 5), dev)?,
            global_path: Tensor::from_vec(f(gp), (b, N_PATH, 5), dev)?,
            action: Tensor::from_vec(act, b, dev)?,
            nav_mask: Tensor::from_vec(mask, b, dev)?,
        };
        Ok((Tensor::from_vec(cur, (b, d), dev)?, Tensor::from_vec(goal, (b, d), dev)?, targets))
    }
}

/// Adam as in A.1: candle's `AdamW` update without weight decay (default betas 0.9 / 0.999,
/// eps 1e-8), fused into one pass per parameter.
///
/// candle's `AdamW::step` runs ~12 tensor ops per parameter, each allocating and streaming the
/// whole tensor (4M parameters: ~200 MB of memory traffic per step, the optimizer was a quarter
/// of the step). This applies the same f32 operations in the same order to each element in
/// place (so results are bit-identical to candle's; a test checks it), reading the parameter,
/// gradient and moments once.
pub(crate) struct Adam {
    vars: Vec<(candle_core::Var, AdamMoments)>,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step_t: i32,
}

struct AdamMoments {
    m: std::sync::Mutex<Vec<f32>>,
    v: std::sync::Mutex<Vec<f32>>,
}

/// One fused update; f32 constants as candle's `affine` casts them (`T::from_f64`).
struct AdamUpdate<'a> {
    mom: &'a AdamMoments,
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    scale_m: f32,
    scale_v: f32,
    eps: f32,
    lr: f32,
}

impl candle_core::InplaceOp2 for AdamUpdate<'_> {
    fn name(&self) -> &'static str {
        "ignet-adam"
    }

    fn cpu_fwd(
        &self,
        s1: &mut candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        use candle_core::CpuStorage as S;
        let (S::F32(theta), S::F32(g)) = (s1, s2) else { candle_core::bail!("ignet-adam: f32 parameters only") };
        let (Some((t0, t1)), Some((g0, g1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            candle_core::bail!("ignet-adam: contiguous parameter and gradient expected")
        };
        let (theta, g) = (&mut theta[t0..t1], &g[g0..g1]);
        let mut m = self.mom.m.lock().expect("adam moments");
        let mut v = self.mom.v.lock().expect("adam moments");
        if theta.len() != g.len() || m.len() != g.len() {
            candle_core::bail!("ignet-adam: {} parameters, {} gradients, {} moments", theta.len(), g.len(), m.len());
        }
        let c = super::ops::AdamConsts {
            beta1: self.beta1,
            one_minus_beta1: self.one_minus_beta1,
            beta2: self.beta2,
            one_minus_beta2: self.one_minus_beta2,
            scale_m: self.scale_m,
            scale_v: self.scale_v,
            eps: self.eps,
            lr: self.lr,
        };
        super::ops::adam_update(theta, g, &mut m, &mut v, c);
        Ok(())
    }
}

impl Adam {
    pub(crate) fn new(vars: Vec<candle_core::Var>, lr: f64) -> candle_core::Result<Self> {
        let d = candle_nn::ParamsAdamW::default();
        let vars = vars
            .into_iter()
            .filter(|v| v.dtype() == DType::F32)
            .map(|v| {
                let n = v.elem_count();
                (v, AdamMoments { m: std::sync::Mutex::new(vec![0.0; n]), v: std::sync::Mutex::new(vec![0.0; n]) })
            })
            .collect();
        Ok(Self { vars, lr, beta1: d.beta1, beta2: d.beta2, eps: d.eps, step_t: 0 })
    }

    pub(crate) fn step(&mut self, grads: &candle_core::backprop::GradStore) -> candle_core::Result<()> {
        self.step_t += 1;
        let scale_m = 1f64 / (1f64 - self.beta1.powi(self.step_t));
        let scale_v = 1f64 / (1f64 - self.beta2.powi(self.step_t));
        for (var, mom) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                let g = g.contiguous()?;
                let op = AdamUpdate {
                    mom,
                    beta1: self.beta1 as f32,
                    one_minus_beta1: (1.0 - self.beta1) as f32,
                    beta2: self.beta2 as f32,
                    one_minus_beta2: (1.0 - self.beta2) as f32,
                    scale_m: scale_m as f32,
                    scale_v: scale_v as f32,
                    eps: self.eps as f32,
                    lr: self.lr as f32,
                };
                var.as_tensor().inplace_op2(&g, &op)?;
            }
        }
        Ok(())
    }
}

/// Synthetic data for tests and benchmarks: embeddings are a fixed random projection of the
/// pose (so that position is recoverable from the embedding); `n_traj` trajectories walk east,
/// turn left once and walk on; `n_pos` posed images on a small grid.
pub fn synthetic_data(dim: usize, n_traj: usize, n_pos: usize, seed: u64) -> TrainData {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let proj: Vec<f32> = (0..dim * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut embeddings = Vec::new();
    let mut push = |p: &Pose| {
        let f = [p.x as f32 / 10.0, p.y as f32 / 10.0, p.yaw.cos() as f32, p.yaw.sin() as f32];
        let row = embeddings.len() / dim;
        for i in 0..dim {
            embeddings.push((0..4).map(|k| proj[i * 4 + k] * f[k]).sum());
        }
        row
    };
    let mut positions = Vec::new();
    for i in 0..n_pos {
        let p = Pose::new((i % 8) as f64, (i / 8) as f64, 0.0, (i % 4) as f64 * std::f64::consts::FRAC_PI_2);
        positions.push((push(&p), p));
    }
    let mut trajectories = Vec::new();
    for s in 0..n_traj {
        let mut poses = vec![Pose::new(0.0, s as f64, 0.0, 0.0)];
        let mut actions = Vec::new();
        for k in 0..(3 + s % 6) {
            let last = *poses.last().expect("non-empty");
            if k == 2 {
                actions.push(Action::TurnLeft);
                poses.push(Pose::new(last.x, last.y, 0.0, std::f64::consts::FRAC_PI_2));
            } else {
                actions.push(Action::Forward);
                let (s, c) = last.yaw.sin_cos();
                poses.push(Pose::new(last.x + c, last.y + s, 0.0, last.yaw));
            }
        }
        let emb = poses.iter().map(&mut push).collect();
        trajectories.push(NavTrajectory { emb, poses, actions });
    }
    TrainData { embeddings, dim, positions, trajectories }
}

/// Train from scratch. `on_epoch(epoch, means)` is called after each epoch (progress, logging).
pub fn train(
    data: &TrainData,
    model_cfg: &IgNetConfig,
    cfg: &TrainConfig,
    on_epoch: impl FnMut(usize, &[f64; 7]),
) -> Result<TrainedIgNet, IgNetError> {
    train_with_progress(data, model_cfg, cfg, on_epoch, &indicatif::ProgressBar::hidden())
}

/// Optimizer steps per epoch: as many samples as the data holds (navigation steps + posed images).
pub fn steps_per_epoch(data: &TrainData, batch_size: usize) -> usize {
    (data.nav_steps() + data.positions.len()).div_ceil(batch_size.max(1))
}

/// [`train`], advancing `pb` by one per optimizer step (its length is set to the step count).
pub fn train_with_progress(
    data: &TrainData,
    model_cfg: &IgNetConfig,
    cfg: &TrainConfig,
    mut on_epoch: impl FnMut(usize, &[f64; 7]),
    pb: &indicatif::ProgressBar,
) -> Result<TrainedIgNet, IgNetError> {
    train_with_snapshots(data, model_cfg, cfg, |e, m, _| {
        on_epoch(e, m);
        Ok(())
    }, pb)
}

/// What a snapshot callback sees after each epoch: the weights so far and what a checkpoint needs.
pub struct EpochView<'a> {
    pub varmap: &'a VarMap,
    pub config: &'a IgNetConfig,
    pub normalizer: &'a Normalizer,
    pub train: &'a TrainConfig,
    /// Epoch means so far, this epoch's last.
    pub history: &'a [[f64; 7]],
}

/// [`train_with_progress`] whose per-epoch callback also sees the model (to save snapshots, so
/// that a long run stopped early still leaves its last complete epochs on disk).
pub fn train_with_snapshots(
    data: &TrainData,
    model_cfg: &IgNetConfig,
    cfg: &TrainConfig,
    mut on_epoch: impl FnMut(usize, &[f64; 7], &EpochView) -> Result<(), IgNetError>,
    pb: &indicatif::ProgressBar,
) -> Result<TrainedIgNet, IgNetError> {
    data.validate()?;
    if model_cfg.embed_dim != data.dim {
        return Err(IgNetError::Data(format!("model expects {}-d embeddings, data has {}", model_cfg.embed_dim, data.dim)));
    }
    if cfg.batch_size == 0 || cfg.epochs == 0 || !(0.0..=1.0).contains(&cfg.p_pos) {
        return Err(IgNetError::Data("batch size and epochs must be positive, p_pos in [0, 1]".into()));
    }
    super::ops::keep_freed_memory();
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let model = IgNet::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), model_cfg)?;
    seeded_init(&varmap, cfg.seed, &dev)?;
    // Adam as in A.1 = AdamW without weight decay.
    let mut opt = Adam::new(varmap.all_vars(), cfg.lr)?;
    let mut sampler = Sampler::new(data, cfg, &dev)?;
    let batches = steps_per_epoch(data, cfg.batch_size);
    pb.set_length((batches * cfg.epochs) as u64);
    let mut history = Vec::with_capacity(cfg.epochs);
    for epoch in 0..cfg.epochs {
        let mut sums = [0.0; 7];
        for _ in 0..batches {
            let (cur, goal, t) = sampler.batch(cfg.batch_size)?;
            let out = model.forward(&cur, &goal)?;
            let l = losses(&out, &t, cfg.ablation)?;
            opt.step(&l.total.backward()?)?;
            for (s, v) in sums.iter_mut().zip(l.values()?) {
                *s += v;
            }
            pb.inc(1);
        }
        let means = sums.map(|s| s / batches as f64);
        if !means[0].is_finite() {
            return Err(IgNetError::Diverged { epoch });
        }
        history.push(means);
        let view = EpochView { varmap: &varmap, config: &model.config, normalizer: &sampler.norm, train: cfg, history: &history };
        on_epoch(epoch, &means, &view)?;
    }
    Ok(TrainedIgNet { varmap, model, normalizer: sampler.norm, train: cfg.clone(), history, encoder_sha256: None })
}

const META_CONFIG: &str = "vloc.ignet.config";
const META_NORMALIZER: &str = "vloc.ignet.normalizer";
const META_TRAIN: &str = "vloc.ignet.train";
const META_ENCODER_SHA: &str = "vloc.ignet.encoder_sha256";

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
        let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| IgNetError::Checkpoint { path: path.display().to_string(), message: e.to_string() })?;
        crate::util::write_atomic(path, &bytes).map_err(|e| IgNetError::Checkpoint { path: path.display().to_string(), message: e.to_string() })
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    fn synthetic(dim: usize) -> TrainData {
        synthetic_data(dim, 6, 40, 3)
    }

    #[test]
    fn short_training_lowers_every_term_and_round_trips() {
        let data = synthetic(16);
        let cfg = TrainConfig { epochs: 30, lr: 3e-3, seed: 5, ..TrainConfig::paper() };
        let trained = train(&data, &IgNetConfig::tiny(16), &cfg, |_, _| {}).unwrap();
        let first = trained.history[0];
        let last = trained.history.last().unwrap();
        for k in 0..7 {
            assert!(last[k] < first[k], "term {k} did not decrease: {} -> {}", first[k], last[k]);
        }
        // Determinism under the seed.
        let again = train(&data, &IgNetConfig::tiny(16), &TrainConfig { epochs: 2, ..cfg.clone() }, |_, _| {}).unwrap();
        let again2 = train(&data, &IgNetConfig::tiny(16), &TrainConfig { epochs: 2, ..cfg.clone() }, |_, _| {}).unwrap();
        assert_eq!(again.history, again2.history);
        // Checkpoint round trip: same action probabilities.
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("ignet.safetensors");
        trained.save(&p).unwrap();
        let policy = IgNetPolicy::load(&p).unwrap();
        let row = |r: usize| &data.embeddings[r * 16..(r + 1) * 16];
        let probs = policy.action_probs(row(0), row(5)).unwrap();
        let c = Tensor::from_slice(row(0), (1, 16), &Device::Cpu).unwrap();
        let g = Tensor::from_slice(row(5), (1, 16), &Device::Cpu).unwrap();
        let direct: Vec<f32> = candle_nn::ops::softmax_last_dim(&trained.model.forward(&c, &g).unwrap().action)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec1()
            .unwrap();
        for (a, b) in probs.iter().zip(&direct) {
            assert!((a - b).abs() < 1e-6);
        }
        assert_eq!(policy.train, cfg);
        std::fs::write(&p, b"garbage").unwrap();
        assert!(IgNetPolicy::load(&p).is_err());
    }

    /// The fused Adam gives bit-identical parameters to candle's AdamW (weight decay 0) over
    /// several steps of real gradients.
    #[test]
    fn fused_adam_matches_candle_adamw_bit_for_bit() {
        use candle_nn::Optimizer;
        let data = synthetic(16);
        let cfg = TrainConfig { lr: 1e-3, ..TrainConfig::paper() };
        let dev = Device::Cpu;
        let run = |fused: bool| -> Vec<Vec<f32>> {
            let vm = VarMap::new();
            let model = IgNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &IgNetConfig::tiny(16)).unwrap();
            seeded_init(&vm, 1, &dev).unwrap();
            let mut sampler = Sampler::new(&data, &cfg, &dev).unwrap();
            let mut ours = Adam::new(vm.all_vars(), cfg.lr).unwrap();
            let params = candle_nn::ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() };
            let mut theirs = candle_nn::AdamW::new(vm.all_vars(), params).unwrap();
            for _ in 0..5 {
                let (c, g, t) = sampler.batch(8).unwrap();
                let l = losses(&model.forward(&c, &g).unwrap(), &t, Ablation::None).unwrap();
                let grads = l.total.backward().unwrap();
                if fused {
                    ours.step(&grads).unwrap();
                } else {
                    theirs.step(&grads).unwrap();
                }
            }
            let data = vm.data().lock().unwrap();
            let mut names: Vec<&String> = data.keys().collect();
            names.sort();
            names.iter().map(|n| data[*n].as_tensor().flatten_all().unwrap().to_vec1().unwrap()).collect()
        };
        let (a, b) = (run(true), run(false));
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            let xb: Vec<u32> = x.iter().map(|v| v.to_bits()).collect();
            let yb: Vec<u32> = y.iter().map(|v| v.to_bits()).collect();
            assert_eq!(xb, yb);
        }
    }

    #[test]
    fn bad_data_is_refused() {
        let mut data = synthetic(8);
        data.trajectories[0].actions[0] = Action::Backward;
        let e = train(&data, &IgNetConfig::tiny(8), &TrainConfig::paper(), |_, _| {}).err().unwrap().to_string();
        assert!(e.contains("backward"), "{e}");
        let data = synthetic(8);
        let e = train(&data, &IgNetConfig::tiny(16), &TrainConfig::paper(), |_, _| {}).err().unwrap().to_string();
        assert!(e.contains("16-d"), "{e}");
    }
}
