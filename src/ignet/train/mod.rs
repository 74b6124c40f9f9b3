//! Offline training of IG-Net (sec. 4.2 sampling, appendix A.1 hyper-parameters) on frozen
//! encoder embeddings. The room: `sampler` (the batches), `adam` (the fused optimizer),
//! `checkpoint` (the safetensors format), `policy` (a loaded checkpoint acting), `synthetic`
//! (generated data for tests and benchmarks).
//!
//! Sampling: each batch element comes from the position data with probability `p_pos` (0.4) and
//! from the navigation data otherwise. A position sample is a random pair of posed images
//! (o1, o2): relative(p2, p1) and the absolute pose of o1 are its targets, everything else is
//! masked. A navigation sample is a uniformly drawn step t of a trajectory with its goal image:
//! all targets (action, relative pose of the goal, absolute pose of o_t, navigation distance,
//! local and global paths) are used. An "epoch" is as many samples as the data holds (navigation
//! steps + posed images), in batches of `batch_size`.

mod adam;
mod checkpoint;
mod fused;
mod policy;
mod resume;
mod sampler;
mod synthetic;

pub(crate) use adam::Adam;
pub(crate) use fused::FusedStep;
pub use checkpoint::save_checkpoint;
pub use policy::{IgNetPolicy, PolicyOutput};
pub use resume::resume_path;
pub(crate) use resume::{fingerprint, push_weights_and_moments, read_f32, read_meta, read_weights_and_moments};
pub(crate) use sampler::Sampler;
pub use synthetic::synthetic_data;

use super::losses::{Ablation, LossRow};
use super::model::{seeded_init, IgNet, IgNetConfig};
use super::targets::{NavDistance, Normalizer};
use super::IgNetError;
use crate::geometry::{Action, Pose};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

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

    pub(super) fn all_poses(&self) -> Vec<Pose> {
        self.positions.iter().map(|p| p.1).chain(self.trajectories.iter().flat_map(|t| t.poses.iter().copied())).collect()
    }

    pub(super) fn nav_steps(&self) -> usize {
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
    /// Per epoch: the mean of each loss term.
    pub history: Vec<LossRow>,
    /// sha256 of the encoder weights the training embeddings came from (recorded in the
    /// checkpoint so the agent can warn when it embeds with different weights).
    pub encoder_sha256: Option<String>,
}

/// What a training run reports as it goes: progress, logs, snapshots. Every method does
/// nothing by default; `()` reports nothing.
pub trait TrainHooks {
    /// Before the first step, with the run's total optimizer steps.
    fn start(&mut self, _total_steps: usize) {}
    /// After every optimizer step.
    fn step(&mut self) {}
    /// After every epoch (0-based), with its mean losses and the model so far (to save
    /// snapshots, so that a long run stopped early still leaves its last complete epochs).
    fn epoch(&mut self, _epoch: usize, _means: &LossRow, _view: &EpochView) -> Result<(), IgNetError> {
        Ok(())
    }
}

impl TrainHooks for () {}

/// Optimizer steps per epoch: as many samples as the data holds (navigation steps + posed images).
pub fn steps_per_epoch(data: &TrainData, batch_size: usize) -> usize {
    (data.nav_steps() + data.positions.len()).div_ceil(batch_size.max(1))
}

/// What [`TrainHooks::epoch`] sees after each epoch: the weights so far and what a checkpoint needs.
pub struct EpochView<'a> {
    pub varmap: &'a VarMap,
    pub config: &'a IgNetConfig,
    pub normalizer: &'a Normalizer,
    pub train: &'a TrainConfig,
    /// Epoch means so far, this epoch's last.
    pub history: &'a [LossRow],
}

/// Train from scratch, reporting to `hooks`.
pub fn train(data: &TrainData, model_cfg: &IgNetConfig, cfg: &TrainConfig, hooks: &mut dyn TrainHooks) -> Result<TrainedIgNet, IgNetError> {
    train_resumable(data, model_cfg, cfg, hooks, None)
}

/// [`train`], resumable: with `resume` = Some(file), the run's state is written to the file
/// after every epoch, and a run that finds a file written for the same settings, model and
/// data continues from it (bit-identical to a run never stopped). The file is removed when
/// the run ends; one for other settings is replaced.
pub fn train_resumable(data: &TrainData, model_cfg: &IgNetConfig, cfg: &TrainConfig, hooks: &mut dyn TrainHooks, resume: Option<&std::path::Path>) -> Result<TrainedIgNet, IgNetError> {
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
    let fp = resume.map(|_| resume::fingerprint(data));
    let mut history = Vec::with_capacity(cfg.epochs);
    if let (Some(path), Some(fp)) = (resume, &fp) {
        if let Some(h) = resume::load(path, &varmap, &mut opt, &mut sampler, cfg, &model.config, fp)? {
            tracing::info!("resuming training from {} after epoch {}", path.display(), h.len());
            eprintln!("resuming the training from {} after epoch {} of {}", path.display(), h.len(), cfg.epochs);
            history = h;
        }
    }
    let first = history.len();
    hooks.start(batches * cfg.epochs);
    for _ in 0..first * batches {
        hooks.step();
    }
    // The hand-written step (see `fused`) works on copies of the weights and moments; they go
    // back into `varmap` and `opt` after every epoch, before the resume file and the hooks'
    // snapshots read them.
    let mut step = FusedStep::new(&varmap, &model.config, cfg.ablation, &opt)?;
    for epoch in first..cfg.epochs {
        let mut sums = LossRow::default();
        for _ in 0..batches {
            let batch = sampler.batch_raw(cfg.batch_size);
            sums = sums.add(&step.step(&batch)?);
            hooks.step();
        }
        step.write_back(&varmap, &mut opt)?;
        let means = sums.scale(1.0 / batches as f64);
        if !means.total.is_finite() {
            return Err(IgNetError::Diverged { epoch });
        }
        history.push(means);
        if let (Some(path), Some(fp)) = (resume, &fp) {
            if epoch + 1 < cfg.epochs {
                resume::save(path, &varmap, &opt, &sampler, cfg, &model.config, fp, &history)?;
            }
        }
        let view = EpochView { varmap: &varmap, config: &model.config, normalizer: &sampler.norm, train: cfg, history: &history };
        hooks.epoch(epoch, &means, &view)?;
    }
    if let Some(path) = resume {
        let _ = std::fs::remove_file(path);
    }
    Ok(TrainedIgNet { varmap, model, normalizer: sampler.norm, train: cfg.clone(), history, encoder_sha256: None })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ignet::losses::losses;
    use candle_core::Tensor;

    fn synthetic(dim: usize) -> TrainData {
        synthetic_data(dim, 6, 40, 3)
    }

    #[test]
    fn short_training_lowers_every_term_and_round_trips() {
        let data = synthetic(16);
        let cfg = TrainConfig { epochs: 30, lr: 3e-3, seed: 5, ..TrainConfig::paper() };
        let trained = train(&data, &IgNetConfig::tiny(16), &cfg, &mut ()).unwrap();
        let first = trained.history[0];
        let last = trained.history.last().unwrap();
        for (k, (l, f)) in last.values().iter().zip(first.values()).enumerate() {
            assert!(*l < f, "term {} did not decrease: {f} -> {l}", LossRow::NAMES[k]);
        }
        // Determinism under the seed.
        let again = train(&data, &IgNetConfig::tiny(16), &TrainConfig { epochs: 2, ..cfg.clone() }, &mut ()).unwrap();
        let again2 = train(&data, &IgNetConfig::tiny(16), &TrainConfig { epochs: 2, ..cfg.clone() }, &mut ()).unwrap();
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

    /// A run stopped after some epochs (a hook failing, as an interrupted process would
    /// leave it) and started again ends with the same weights, bit for bit, as one never
    /// stopped; a resume file for other settings is not used.
    #[test]
    fn a_stopped_run_resumes_to_the_same_weights() {
        struct StopAt(usize);
        impl TrainHooks for StopAt {
            fn epoch(&mut self, e: usize, _: &LossRow, _: &EpochView) -> Result<(), IgNetError> {
                if e + 1 == self.0 {
                    return Err(IgNetError::Data("stopped".into()));
                }
                Ok(())
            }
        }
        let data = synthetic(16);
        let cfg = TrainConfig { epochs: 5, lr: 3e-3, seed: 2, pos_noise: 0.1, ..TrainConfig::paper() };
        let weights = |t: &TrainedIgNet| -> Vec<(String, Vec<u32>)> {
            let d = t.varmap.data().lock().unwrap();
            let mut v: Vec<_> = d.iter().map(|(n, x)| (n.clone(), x.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|f| f.to_bits()).collect())).collect();
            v.sort();
            v
        };
        let straight = train(&data, &IgNetConfig::tiny(16), &cfg, &mut ()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let rp = resume_path(&dir.path().join("ig.safetensors"));
        assert!(train_resumable(&data, &IgNetConfig::tiny(16), &cfg, &mut StopAt(3), Some(&rp)).is_err());
        assert!(rp.is_file(), "the state after epoch 3 is kept");
        let resumed = train_resumable(&data, &IgNetConfig::tiny(16), &cfg, &mut (), Some(&rp)).unwrap();
        assert_eq!(resumed.history, straight.history);
        assert_eq!(weights(&resumed), weights(&straight));
        assert!(!rp.exists(), "removed at the end");
        // Other settings: the file is not resumed from (the run starts at epoch 1).
        assert!(train_resumable(&data, &IgNetConfig::tiny(16), &cfg, &mut StopAt(2), Some(&rp)).is_err());
        let other = TrainConfig { seed: 9, ..cfg.clone() };
        let fresh = train_resumable(&data, &IgNetConfig::tiny(16), &other, &mut (), Some(&rp)).unwrap();
        assert_eq!(fresh.history, train(&data, &IgNetConfig::tiny(16), &other, &mut ()).unwrap().history);
    }

    #[test]
    fn bad_data_is_refused() {
        let mut data = synthetic(8);
        data.trajectories[0].actions[0] = Action::Backward;
        let e = train(&data, &IgNetConfig::tiny(8), &TrainConfig::paper(), &mut ()).err().unwrap().to_string();
        assert!(e.contains("backward"), "{e}");
        let data = synthetic(8);
        let e = train(&data, &IgNetConfig::tiny(16), &TrainConfig::paper(), &mut ()).err().unwrap().to_string();
        assert!(e.contains("16-d"), "{e}");
    }
}
