//! Offline training of VGM by imitation of the export's expert trajectories (IG-Net A.2: VGM's
//! training, at most 250 epochs, the checkpoint of the lowest validation loss).
//!
//! Each trajectory is replayed through the graph memory at the run's `th` (as the agent builds
//! it online); every step is a sample: the graph as of that step (the step's view observed),
//! the current view, the goal image (the trajectory's last) and the expert's action, scored by
//! cross-entropy. A batch is `batch_size` whole trajectories (A.2: batch size 4, VGM's episodes
//! per batch). A seeded fraction of the trajectories (default 10 %) is held out for validation;
//! after every epoch the mean validation loss is measured, and the weights of the epoch with the
//! lowest one are what the checkpoint keeps.

use super::graph::{normalized_adjacency, GraphMemory, NodeOrigin};
use super::model::{time_encoding, GraphBatch, Vgm, VgmConfig};
use super::VgmError;
use crate::ignet::train::{action_index, Adam, TrainData};
use crate::ignet::model::seeded_init;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VgmTrainConfig {
    pub epochs: usize,
    /// Trajectories per batch.
    pub batch_size: usize,
    pub lr: f64,
    pub seed: u64,
    /// Fraction of the trajectories held out for validation.
    pub val_fraction: f64,
    /// Stop when this many epochs in a row have not lowered the validation loss (None: run
    /// every epoch). The kept weights are the best epoch's either way.
    #[serde(default)]
    pub patience: Option<usize>,
}

impl VgmTrainConfig {
    /// IG-Net A.2: lr 1e-4, batch 4, at most 250 epochs; 10 % of the trajectories for validation.
    pub fn paper() -> Self {
        VgmTrainConfig { epochs: 250, batch_size: 4, lr: 1e-4, seed: 0, val_fraction: 0.1, patience: None }
    }
}

/// One epoch's mean losses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpochLoss {
    pub train: f64,
    pub validation: f64,
    /// Fraction of validation steps whose argmax action is the expert's.
    pub validation_accuracy: f64,
}

/// A step of a replayed trajectory: the graph as of it.
#[derive(Debug, Clone)]
struct Snapshot {
    nodes: usize,
    edges: usize,
    last_visit: Vec<u32>,
    step: u32,
    cur: usize,
    action: u32,
}

/// A trajectory replayed through the graph memory: node rows in creation order, edges in
/// insertion order, one snapshot per step with an action.
#[derive(Debug, Clone)]
struct Replayed {
    node_rows: Vec<usize>,
    edges: Vec<(u32, u32)>,
    goal: usize,
    snaps: Vec<Snapshot>,
}

fn replay(data: &TrainData, t: usize, th: f32, max_nodes: usize) -> Replayed {
    let tr = &data.trajectories[t];
    let mut g = GraphMemory::new(th, data.dim, max_nodes);
    let mut node_rows = Vec::new();
    let mut snaps = Vec::with_capacity(tr.actions.len());
    for (k, a) in tr.actions.iter().enumerate() {
        let row = tr.emb[k];
        let o = g.observe(&data.embeddings[row * data.dim..(row + 1) * data.dim], k as u32, NodeOrigin::Step(k as u32));
        if o.created {
            node_rows.push(row);
        }
        snaps.push(Snapshot {
            nodes: g.len(),
            edges: g.edges().len(),
            last_visit: g.last_visit().to_vec(),
            step: k as u32,
            cur: row,
            action: action_index(*a).expect("validated actions"),
        });
    }
    Replayed { node_rows, edges: g.edges().to_vec(), goal: *tr.emb.last().expect("validated"), snaps }
}

/// The node count of each trajectory replayed at `th` (how sparse the graphs are).
pub fn node_counts(data: &TrainData, th: f32, max_nodes: usize) -> Vec<usize> {
    (0..data.trajectories.len()).map(|t| replay(data, t, th, max_nodes).node_rows.len()).collect()
}

/// One sample of a graph batch, read by [`batch_tensors`]: node embeddings by reference.
pub(crate) struct SampleRef<'a> {
    pub nodes: Vec<&'a [f32]>,
    pub last_visit: &'a [u32],
    pub step: u32,
    pub edges: &'a [(u32, u32)],
    pub cur: &'a [f32],
    pub goal: &'a [f32],
}

/// Build the batch tensors of `samples` (rows de-duplicated by address).
pub(crate) fn batch_tensors(samples: &[SampleRef], dim: usize, width: usize, dev: &Device) -> candle_core::Result<GraphBatch> {
    let b = samples.len();
    let n = samples.iter().map(|s| s.nodes.len()).max().unwrap_or(0).max(1);
    let mut rows: Vec<f32> = Vec::new();
    let mut index: HashMap<*const f32, u32> = HashMap::new();
    let mut row_of = |e: &[f32], rows: &mut Vec<f32>| -> u32 {
        *index.entry(e.as_ptr()).or_insert_with(|| {
            rows.extend_from_slice(e);
            (rows.len() / dim - 1) as u32
        })
    };
    let mut node_rows = vec![0u32; b * n];
    let mut cur_rows = Vec::with_capacity(b);
    let mut goal_rows = Vec::with_capacity(b);
    let mut te = vec![0f32; b * n * width];
    let mut adj = vec![0f32; b * n * n];
    let mut mask = vec![-1e9f32; b * n];
    for (i, s) in samples.iter().enumerate() {
        for (j, e) in s.nodes.iter().enumerate() {
            node_rows[i * n + j] = row_of(e, &mut rows);
            let dt = s.step.saturating_sub(s.last_visit[j]) as f32;
            time_encoding(dt, width, &mut te[(i * n + j) * width..(i * n + j + 1) * width]);
            mask[i * n + j] = 0.0;
        }
        let m = s.nodes.len();
        let a = normalized_adjacency(m, s.edges);
        for r in 0..m {
            adj[i * n * n + r * n..i * n * n + r * n + m].copy_from_slice(&a[r * m..(r + 1) * m]);
        }
        cur_rows.push(row_of(s.cur, &mut rows));
        goal_rows.push(row_of(s.goal, &mut rows));
    }
    let u = rows.len() / dim;
    Ok(GraphBatch {
        rows: Tensor::from_vec(rows, (u, dim), dev)?,
        node_rows: Tensor::from_vec(node_rows, b * n, dev)?,
        cur_rows: Tensor::from_vec(cur_rows, b, dev)?,
        goal_rows: Tensor::from_vec(goal_rows, b, dev)?,
        time_enc: Tensor::from_vec(te, (b, n, width), dev)?,
        adj: Tensor::from_vec(adj, (b, n, n), dev)?,
        mask_bias: Tensor::from_vec(mask, (b, 1, 1, n), dev)?,
        b,
        n,
    })
}

/// The unit-length embedding matrix the model reads (graph nodes are stored unit-length).
fn unit_rows(data: &TrainData) -> Vec<f32> {
    data.embeddings.chunks(data.dim).flat_map(super::graph::normalized).collect()
}

fn batch_of(reps: &[&Replayed], emb: &[f32], dim: usize, width: usize, dev: &Device) -> candle_core::Result<(GraphBatch, Tensor)> {
    let row = |r: usize| &emb[r * dim..(r + 1) * dim];
    let mut samples = Vec::new();
    let mut targets = Vec::new();
    for rp in reps {
        for s in &rp.snaps {
            samples.push(SampleRef {
                nodes: rp.node_rows[..s.nodes].iter().map(|&r| row(r)).collect(),
                last_visit: &s.last_visit,
                step: s.step,
                edges: &rp.edges[..s.edges],
                cur: row(s.cur),
                goal: row(rp.goal),
            });
            targets.push(s.action);
        }
    }
    let n = targets.len();
    Ok((batch_tensors(&samples, dim, width, dev)?, Tensor::from_vec(targets, n, dev)?))
}

/// What a trained model carries into its checkpoint besides the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VgmTrainingRecord {
    pub train: VgmTrainConfig,
    /// Trajectory ids (rows of offline/trajectories.csv) held out for validation.
    pub validation_trajectories: Vec<usize>,
    /// Epoch (1-based) whose weights were kept: the lowest validation loss.
    pub best_epoch: usize,
    pub history: Vec<EpochLoss>,
    /// The training trajectory pre-loaded by the "loaded" variants: the one with the most nodes
    /// at the training `th`.
    pub preload_trajectory: usize,
    /// Mean and maximum node count of the training trajectories at the training `th`.
    pub mean_nodes: f64,
    pub max_nodes_seen: usize,
    pub encoder_sha256: Option<String>,
}

pub struct TrainedVgm {
    pub varmap: VarMap,
    pub model: Vgm,
    pub record: VgmTrainingRecord,
    /// (T, dim) embeddings and poses (x, y, yaw_deg) of the pre-load trajectory.
    pub preload: Vec<f32>,
    pub preload_poses: Vec<[f64; 3]>,
}

/// Reports of a running training; everything defaults to nothing.
pub trait VgmHooks {
    fn start(&mut self, _total_steps: usize) {}
    fn step(&mut self) {}
    /// After every epoch; `best` is true when this epoch's weights are the new best (the
    /// checkpoint can be written from `view`).
    fn epoch(&mut self, _epoch: usize, _loss: &EpochLoss, _best: bool, _view: &TrainedVgm) -> Result<(), VgmError> {
        Ok(())
    }
}
impl VgmHooks for () {}

fn snapshot(varmap: &VarMap) -> candle_core::Result<Vec<(String, Tensor)>> {
    let data = varmap.data().lock().expect("varmap lock");
    data.iter().map(|(n, v)| Ok((n.clone(), v.as_tensor().copy()?))).collect()
}

fn restore(varmap: &VarMap, snap: &[(String, Tensor)]) -> candle_core::Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    for (n, t) in snap {
        data[n].set(t)?;
    }
    Ok(())
}

/// Train from scratch (see the module doc).
pub fn train(data: &TrainData, model_cfg: &VgmConfig, cfg: &VgmTrainConfig, hooks: &mut dyn VgmHooks) -> Result<TrainedVgm, VgmError> {
    train_resumable(data, model_cfg, cfg, hooks, None)
}

/// [`train`], resumable: with `resume` = Some(file), the run's state is written to the file
/// after every epoch, and a run that finds a file written for the same settings, model and data
/// continues from it (bit-identical to a run never stopped). The file is removed when the run
/// ends; one for other settings is replaced.
pub fn train_resumable(data: &TrainData, model_cfg: &VgmConfig, cfg: &VgmTrainConfig, hooks: &mut dyn VgmHooks, resume: Option<&Path>) -> Result<TrainedVgm, VgmError> {
    data.validate().map_err(|e| VgmError::Data(e.to_string()))?;
    model_cfg.validate().map_err(VgmError::Data)?;
    if model_cfg.embed_dim != data.dim {
        return Err(VgmError::Data(format!("model expects {}-d embeddings, data has {}", model_cfg.embed_dim, data.dim)));
    }
    if cfg.epochs == 0 || cfg.batch_size == 0 || !(cfg.lr > 0.0) || !(cfg.val_fraction > 0.0 && cfg.val_fraction < 1.0) {
        return Err(VgmError::Data("epochs, batch size and lr must be positive, the validation fraction in (0, 1)".into()));
    }
    if cfg.patience == Some(0) {
        return Err(VgmError::Data("patience must be at least 1 epoch".into()));
    }
    let n_traj = data.trajectories.len();
    let n_val = ((n_traj as f64 * cfg.val_fraction).round() as usize).max(1);
    if n_traj < n_val + 1 {
        return Err(VgmError::Data(format!("{n_traj} trajectories: need at least 2 (one to train on, one to validate on)")));
    }
    crate::ignet::ops::keep_freed_memory();
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut ids: Vec<usize> = (0..n_traj).collect();
    ids.shuffle(&mut rng);
    let mut val_ids = ids[..n_val].to_vec();
    val_ids.sort_unstable();
    let mut train_ids = ids[n_val..].to_vec();
    train_ids.sort_unstable();
    let (th, cap) = (model_cfg.th, model_cfg.max_nodes);
    let reps: Vec<Replayed> = (0..n_traj).map(|t| replay(data, t, th, cap)).collect();
    let counts: Vec<usize> = train_ids.iter().map(|&t| reps[t].node_rows.len()).collect();
    let preload_trajectory = train_ids[counts.iter().enumerate().max_by_key(|(i, c)| (**c, std::cmp::Reverse(*i))).map(|(i, _)| i).unwrap_or(0)];
    let emb = unit_rows(data);
    let varmap = VarMap::new();
    let model = Vgm::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), model_cfg)?;
    seeded_init(&varmap, cfg.seed, &dev)?;
    let mut opt = Adam::new(varmap.all_vars(), cfg.lr)?;
    let batches = train_ids.len().div_ceil(cfg.batch_size);
    hooks.start(batches * cfg.epochs);
    let pre = &data.trajectories[preload_trajectory];
    let mut out = TrainedVgm {
        varmap,
        model,
        record: VgmTrainingRecord {
            train: cfg.clone(),
            validation_trajectories: val_ids.clone(),
            best_epoch: 0,
            history: Vec::new(),
            preload_trajectory,
            mean_nodes: counts.iter().sum::<usize>() as f64 / counts.len().max(1) as f64,
            max_nodes_seen: counts.iter().copied().max().unwrap_or(0),
            encoder_sha256: None,
        },
        preload: pre.emb.iter().flat_map(|&r| emb[r * data.dim..(r + 1) * data.dim].to_vec()).collect(),
        preload_poses: pre.poses.iter().map(|p| [p.x, p.y, p.yaw_deg()]).collect(),
    };
    let mut best: Option<(f64, Vec<(String, Tensor)>)> = None;
    let fp = resume.map(|_| crate::ignet::train::fingerprint(data));
    if let (Some(path), Some(fp)) = (resume, &fp) {
        if let Some(r) = super::resume::load(path, &out.varmap, &mut opt, cfg, model_cfg, fp)? {
            eprintln!("resuming the training from {} after epoch {} of {}", path.display(), r.history.len(), cfg.epochs);
            rng.set_word_pos(r.stream);
            best = Some((r.history[r.best_epoch - 1].validation, r.best));
            out.record.best_epoch = r.best_epoch;
            out.record.history = r.history;
        }
    }
    let first = out.record.history.len();
    for _ in 0..first * batches {
        hooks.step();
    }
    let width = model_cfg.width;
    for epoch in first..cfg.epochs {
        if cfg.patience.is_some_and(|p| epoch >= out.record.best_epoch + p) {
            break;
        }
        let mut order = train_ids.clone();
        order.shuffle(&mut rng);
        let (mut sum, mut count) = (0.0, 0usize);
        for chunk in order.chunks(cfg.batch_size) {
            let rs: Vec<&Replayed> = chunk.iter().map(|&t| &reps[t]).collect();
            let (g, y) = batch_of(&rs, &emb, data.dim, width, &dev)?;
            let logits = out.model.forward(&g)?;
            let loss = candle_nn::loss::cross_entropy(&logits, &y)?;
            opt.step(&loss.backward()?)?;
            sum += loss.to_scalar::<f32>()? as f64 * y.dim(0)? as f64;
            count += y.dim(0)?;
            hooks.step();
        }
        let train_loss = sum / count.max(1) as f64;
        if !train_loss.is_finite() {
            return Err(VgmError::Diverged { epoch });
        }
        let (validation, validation_accuracy) = evaluate(&out.model, &reps, &val_ids, &emb, data.dim, cfg.batch_size, &dev)?;
        let loss = EpochLoss { train: train_loss, validation, validation_accuracy };
        out.record.history.push(loss);
        let is_best = best.as_ref().is_none_or(|(b, _)| validation < *b);
        if is_best {
            best = Some((validation, snapshot(&out.varmap)?));
            out.record.best_epoch = epoch + 1;
        }
        if let (Some(path), Some(fp), Some((_, snap))) = (resume, &fp, &best) {
            if epoch + 1 < cfg.epochs {
                let state = super::resume::State { varmap: &out.varmap, opt: &opt, stream: rng.get_word_pos(), best_epoch: out.record.best_epoch, best: snap, history: &out.record.history };
                super::resume::save(path, &state, cfg, model_cfg, fp)?;
            }
        }
        hooks.epoch(epoch, &loss, is_best, &out)?;
    }
    if let Some((_, snap)) = &best {
        restore(&out.varmap, snap)?;
    }
    if let Some(path) = resume {
        let _ = std::fs::remove_file(path);
    }
    Ok(out)
}

/// Mean cross-entropy and argmax accuracy over the steps of trajectories `ids`.
fn evaluate(model: &Vgm, reps: &[Replayed], ids: &[usize], emb: &[f32], dim: usize, batch: usize, dev: &Device) -> Result<(f64, f64), VgmError> {
    let (mut sum, mut hits, mut count) = (0.0, 0usize, 0usize);
    for chunk in ids.chunks(batch) {
        let rs: Vec<&Replayed> = chunk.iter().map(|&t| &reps[t]).collect();
        let (g, y) = batch_of(&rs, emb, dim, model.config.width, dev)?;
        let logits = model.forward(&g)?;
        let n = y.dim(0)?;
        sum += candle_nn::loss::cross_entropy(&logits, &y)?.to_scalar::<f32>()? as f64 * n as f64;
        let pred: Vec<u32> = logits.argmax(1)?.to_vec1()?;
        let truth: Vec<u32> = y.to_vec1()?;
        hits += pred.iter().zip(&truth).filter(|(a, b)| a == b).count();
        count += n;
    }
    Ok((sum / count.max(1) as f64, hits as f64 / count.max(1) as f64))
}

pub(super) const META_CONFIG: &str = "vloc.vgm.config";
pub(super) const META_RECORD: &str = "vloc.vgm.training";
pub(super) const META_PRELOAD_POSES: &str = "vloc.vgm.preload_poses";
pub(super) const PRELOAD_TENSOR: &str = "preload.embeddings";

impl TrainedVgm {
    /// Safetensors: the weights, the pre-load trajectory's embeddings, and the config, training
    /// record and pre-load poses as header metadata (written atomically).
    pub fn save(&self, path: &Path) -> Result<(), VgmError> {
        save_checkpoint(path, &self.varmap, &self.model.config, &self.record, &self.preload, &self.preload_poses)
    }
}

/// Write a checkpoint from its parts (the training run writes one at every new best epoch).
pub fn save_checkpoint(path: &Path, varmap: &VarMap, config: &VgmConfig, record: &VgmTrainingRecord, preload: &[f32], preload_poses: &[[f64; 3]]) -> Result<(), VgmError> {
    {
        let bad = |m: String| VgmError::Checkpoint { path: path.display().to_string(), message: m };
        let mut tensors = crate::util::F32Tensors::new();
        tensors.push_varmap(varmap)?;
        let dim = config.embed_dim;
        tensors.push(PRELOAD_TENSOR, vec![preload.len() / dim, dim], preload);
        let mut meta = HashMap::new();
        meta.insert(META_CONFIG.to_string(), serde_json::to_string(config).expect("json"));
        meta.insert(META_RECORD.to_string(), serde_json::to_string(record).expect("json"));
        meta.insert(META_PRELOAD_POSES.to_string(), serde_json::to_string(preload_poses).expect("json"));
        let bytes = tensors.to_bytes(meta).map_err(bad)?;
        crate::util::write_atomic(path, &bytes).map_err(|e| bad(format!("cannot write: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Action, Pose};
    use crate::ignet::train::NavTrajectory;
    use crate::vgm::policy::VgmPolicy;
    use rand::Rng;

    /// A 3 x 3 grid of cells with 4 headings (36 states), each state's view a random 16-d
    /// embedding; forward moves one cell unless it would leave the grid.
    struct Tiny {
        emb: Vec<f32>,
    }

    const DIM: usize = 16;
    fn id(c: i32, r: i32, h: i32) -> usize {
        ((r * 3 + c) * 4 + h) as usize
    }
    fn parts(s: usize) -> (i32, i32, i32) {
        let s = s as i32;
        ((s / 4) % 3, s / 12, s % 4)
    }
    fn next(s: usize, a: Action) -> usize {
        let (c, r, h) = parts(s);
        match a {
            Action::TurnLeft => id(c, r, (h + 1) % 4),
            Action::TurnRight => id(c, r, (h + 3) % 4),
            _ => {
                let (dc, dr) = [(1, 0), (0, 1), (-1, 0), (0, -1)][h as usize];
                let (nc, nr) = (c + dc, r + dr);
                if (0..3).contains(&nc) && (0..3).contains(&nr) {
                    id(nc, nr, h)
                } else {
                    s
                }
            }
        }
    }
    /// The expert: a shortest action sequence from `s` to state `g` (breadth-first).
    fn expert(s: usize, g: usize) -> Vec<Action> {
        let acts = crate::ignet::train::IGNET_ACTIONS;
        let mut prev: Vec<Option<(usize, Action)>> = vec![None; 36];
        let mut queue = std::collections::VecDeque::from([s]);
        let mut seen = vec![false; 36];
        seen[s] = true;
        while let Some(x) = queue.pop_front() {
            for a in acts {
                let y = next(x, a);
                if !seen[y] {
                    seen[y] = true;
                    prev[y] = Some((x, a));
                    queue.push_back(y);
                }
            }
        }
        let mut out = Vec::new();
        let mut y = g;
        while y != s {
            let (x, a) = prev[y].expect("grid is connected");
            out.push(a);
            y = x;
        }
        out.reverse();
        out
    }
    fn pose(s: usize) -> Pose {
        let (c, r, h) = parts(s);
        Pose::new(c as f64, r as f64, 0.0, h as f64 * std::f64::consts::FRAC_PI_2)
    }

    impl Tiny {
        fn new(seed: u64) -> Self {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            Tiny { emb: (0..36 * DIM).map(|_| rng.random_range(-1.0f32..1.0)).collect() }
        }
        fn data(&self, goals: &[usize], per_goal: usize, seed: u64) -> TrainData {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut trajectories = Vec::new();
            for &g in goals {
                for _ in 0..per_goal {
                    let s = loop {
                        let s = rng.random_range(0..36);
                        if parts(s).0 != parts(g).0 || parts(s).1 != parts(g).1 {
                            break s;
                        }
                    };
                    let actions = expert(s, g);
                    let mut states = vec![s];
                    for a in &actions {
                        states.push(next(*states.last().unwrap(), *a));
                    }
                    trajectories.push(NavTrajectory { emb: states.clone(), poses: states.iter().map(|&x| pose(x)).collect(), actions });
                }
            }
            TrainData { embeddings: self.emb.clone(), dim: DIM, positions: vec![(0, pose(0)), (1, pose(1))], trajectories }
        }
        fn row(&self, s: usize) -> Vec<f32> {
            crate::vgm::graph::normalized(&self.emb[s * DIM..(s + 1) * DIM])
        }
    }

    /// VGM learns the tiny environment: trained on expert trajectories to 3 goal states, the
    /// loaded checkpoint reaches the goal cell from at least 80 % of all start states with its
    /// graph memory built online, and the validation loss falls.
    #[test]
    fn a_tiny_environment_is_learned() {
        let env = Tiny::new(3);
        let goals = [id(2, 2, 0), id(0, 2, 1), id(2, 0, 3)];
        let data = env.data(&goals, 24, 5);
        let cfg = VgmTrainConfig { epochs: 60, lr: 3e-3, seed: 1, ..VgmTrainConfig::paper() };
        let trained = train(&data, &VgmConfig::tiny(DIM, 0.9), &cfg, &mut ()).unwrap();
        let h = &trained.record.history;
        assert!(h[trained.record.best_epoch - 1].validation < 0.5 * h[0].validation, "{h:?}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("vgm.safetensors");
        trained.save(&p).unwrap();
        let policy = VgmPolicy::load(&p).unwrap();
        // The record survives the round trip (floats through JSON to within rounding).
        let (a, b) = (&policy.record, &trained.record);
        assert_eq!((a.best_epoch, &a.validation_trajectories, a.preload_trajectory, a.history.len()), (b.best_epoch, &b.validation_trajectories, b.preload_trajectory, b.history.len()));
        assert_eq!(policy.preload.len(), data.trajectories[b.preload_trajectory].emb.len());
        let (mut ok, mut total) = (0, 0);
        for &g in &goals {
            for s in 0..36 {
                if parts(s).0 == parts(g).0 && parts(s).1 == parts(g).1 {
                    continue;
                }
                let mut mem = GraphMemory::new(0.9, DIM, 64);
                let mut x = s;
                for t in 0..12u32 {
                    let cur = env.row(x);
                    mem.observe(&cur, t, NodeOrigin::Step(t));
                    let probs = policy.action_probs(&mem, t, &cur, &env.row(g)).unwrap();
                    let k = (0..3).max_by(|a, b| probs[*a].partial_cmp(&probs[*b]).unwrap()).unwrap();
                    x = next(x, crate::ignet::train::IGNET_ACTIONS[k]);
                    if parts(x).0 == parts(g).0 && parts(x).1 == parts(g).1 {
                        ok += 1;
                        break;
                    }
                }
                total += 1;
            }
        }
        assert!(ok as f64 >= 0.8 * total as f64, "reached {ok} of {total}");
        // A corrupt checkpoint is refused with its path.
        std::fs::write(&p, b"garbage").unwrap();
        let e = VgmPolicy::load(&p).err().unwrap().to_string();
        assert!(e.contains("vgm.safetensors"), "{e}");
    }

    fn weights(v: &VarMap) -> Vec<(String, Vec<u32>)> {
        let d = v.data().lock().unwrap();
        let mut w: Vec<_> = d.iter().map(|(n, x)| (n.clone(), x.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|f| f.to_bits()).collect())).collect();
        w.sort();
        w
    }

    /// A run stopped after some epochs (a hook failing, as an interrupted process would leave
    /// it) and started again ends with the same history and the same kept weights, bit for bit,
    /// as one never stopped; a resume file for other settings is not used.
    #[test]
    fn a_stopped_run_resumes_to_the_same_weights() {
        struct StopAt(usize);
        impl VgmHooks for StopAt {
            fn epoch(&mut self, e: usize, _: &EpochLoss, _: bool, _: &TrainedVgm) -> Result<(), VgmError> {
                if e + 1 == self.0 {
                    return Err(VgmError::Data("stopped".into()));
                }
                Ok(())
            }
        }
        let env = Tiny::new(3);
        let data = env.data(&[id(2, 2, 0), id(0, 2, 1)], 6, 5);
        let cfg = VgmTrainConfig { epochs: 6, lr: 3e-3, seed: 1, ..VgmTrainConfig::paper() };
        let model = VgmConfig::tiny(DIM, 0.9);
        let straight = train(&data, &model, &cfg, &mut ()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let rp = crate::ignet::train::resume_path(&dir.path().join("vgm.safetensors"));
        assert!(train_resumable(&data, &model, &cfg, &mut StopAt(4), Some(&rp)).is_err());
        assert!(rp.is_file(), "the state after epoch 4 is kept");
        let resumed = train_resumable(&data, &model, &cfg, &mut (), Some(&rp)).unwrap();
        assert_eq!(resumed.record.history, straight.record.history);
        assert_eq!(resumed.record.best_epoch, straight.record.best_epoch);
        assert_eq!(weights(&resumed.varmap), weights(&straight.varmap));
        assert!(!rp.exists(), "removed at the end");
        // Other settings: the file is not resumed from (the run starts at epoch 1).
        assert!(train_resumable(&data, &model, &cfg, &mut StopAt(2), Some(&rp)).is_err());
        let other = VgmTrainConfig { seed: 9, ..cfg.clone() };
        let fresh = train_resumable(&data, &model, &other, &mut (), Some(&rp)).unwrap();
        assert_eq!(fresh.record.history, train(&data, &model, &other, &mut ()).unwrap().record.history);
    }

    /// With a patience of P epochs the run stops P epochs after its best one (its history is
    /// the start of the full run's) and keeps the best epoch's weights; without one every epoch
    /// runs.
    #[test]
    fn patience_stops_after_epochs_without_a_better_validation_loss() {
        let env = Tiny::new(3);
        let data = env.data(&[id(2, 2, 0), id(0, 2, 1)], 6, 5);
        let model = VgmConfig::tiny(DIM, 0.9);
        // A learning rate high enough that the validation loss turns up within the run.
        let full_cfg = VgmTrainConfig { epochs: 40, lr: 3e-2, seed: 1, ..VgmTrainConfig::paper() };
        let full = train(&data, &model, &full_cfg, &mut ()).unwrap();
        assert_eq!(full.record.history.len(), 40);
        let p = 3;
        let cfg = VgmTrainConfig { patience: Some(p), ..full_cfg.clone() };
        let early = train(&data, &model, &cfg, &mut ()).unwrap();
        let (h, b) = (&early.record.history, early.record.best_epoch);
        assert!(h.len() < 40, "the full run's validation loss never rose for {p} epochs: {:?}", full.record.history);
        assert_eq!(h.len(), b + p, "stopped {p} epochs after the best one");
        assert_eq!(h[..], full.record.history[..h.len()]);
        assert!(h[..b - 1].iter().chain(&h[b..]).all(|l| l.validation >= h[b - 1].validation));
        // The kept weights are the best epoch's: a run of exactly that many epochs ends there.
        let upto = train(&data, &model, &VgmTrainConfig { epochs: b, ..full_cfg.clone() }, &mut ()).unwrap();
        assert_eq!(weights(&early.varmap), weights(&upto.varmap));
        let e = train(&data, &model, &VgmTrainConfig { patience: Some(0), ..full_cfg }, &mut ()).err().unwrap().to_string();
        assert!(e.contains("patience"), "{e}");
    }

    #[test]
    fn bad_settings_are_refused() {
        let env = Tiny::new(1);
        let data = env.data(&[id(2, 2, 0)], 4, 1);
        let e = train(&data, &VgmConfig::tiny(8, 0.9), &VgmTrainConfig::paper(), &mut ()).err().unwrap().to_string();
        assert!(e.contains("8-d"), "{e}");
        let e = train(&data, &VgmConfig { th: 1.5, ..VgmConfig::tiny(DIM, 0.9) }, &VgmTrainConfig::paper(), &mut ()).err().unwrap().to_string();
        assert!(e.contains("th 1.5"), "{e}");
    }
}
