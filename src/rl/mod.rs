//! The reinforcement-learning rows of Rosano et al.'s Table 3 (sec. 4.2): A2C, one model per
//! target state, and the multi-target model of Zhu et al. 2017, trained here by synchronous
//! batched actors (A2C-multi, see `multi`), both on the grid environment as a table of state ids
//! (`env`) with frozen-encoder features by state id (`features`), their small networks written by
//! hand (`nn`).
//!
//! One training loop serves both (`train_loop`): `envs` actors step in lockstep, each for
//! `t_max` steps, then one advantage actor-critic update on the batch with n-step returns
//! (Mnih et al. 2016), bootstrapped from the value of the state reached (also when an episode is
//! cut at the step limit: a cut is not a terminal state). Episodes start at uniformly random
//! states that can reach their target; each actor draws its target per episode.

pub mod a2c;
pub mod env;
pub mod features;
pub mod multi;
pub mod nn;

pub use a2c::{A2cAgent, A2cConfig, A2cSet};
pub use env::{History, RewardSpec, TableEnv};
pub use features::{StateFeatures, Standardizer};
pub use multi::{MultiAgent, MultiConfig, MultiModel};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum RlError {
    #[error("rl data: {0}")]
    Data(String),
    #[error("bad setting: {0}")]
    Settings(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("training diverged (non-finite loss) after {episodes} episodes")]
    Diverged { episodes: u64 },
    #[error(transparent)]
    Export(#[from] crate::dataset::export::ExportError),
    #[error(transparent)]
    Embeddings(#[from] crate::ignet::IgNetError),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
    #[error("io {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

impl crate::util::Classify for RlError {
    /// Bad data, settings and checkpoints are the caller's; divergence, plotting and I/O the task's.
    fn is_bad_input(&self) -> bool {
        match self {
            RlError::Data(_) | RlError::Settings(_) | RlError::Checkpoint { .. } => true,
            RlError::Export(e) => crate::util::Classify::is_bad_input(e),
            RlError::Embeddings(e) => crate::util::Classify::is_bad_input(e),
            RlError::Features(e) => crate::util::Classify::is_bad_input(e),
            RlError::Diverged { .. } | RlError::Plot(_) | RlError::Io { .. } => false,
        }
    }
}

/// What an actor sees at a step: the last four visited states (the current one last) and its
/// target. A2C reads the current state only; the multi-target model all of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Obs {
    pub hist: History<4>,
    pub target: u32,
}

/// A model the loop can train: outputs `[4 logits, value]` per observation.
pub trait ActorCritic {
    /// Outputs `(obs.len() x 5)`.
    fn forward(&mut self, feats: &StateFeatures, obs: &[Obs], out: &mut Vec<f32>);
    /// [`Self::forward`] of one rollout step: a model may keep the activations, appended, for
    /// the next `update`, whose batch is the rollout's steps in order (the weights do not change
    /// in between, so the update need not run the same forward again).
    fn forward_rollout(&mut self, feats: &StateFeatures, obs: &[Obs], out: &mut Vec<f32>) {
        self.forward(feats, obs, out)
    }
    /// One update: forward `obs` (or take the kept rollout activations when they are of
    /// exactly these observations), ask `grad` for `dL/d(outputs)` given the outputs, backward,
    /// clip, optimizer step; the kept activations are dropped.
    fn update(&mut self, feats: &StateFeatures, obs: &[Obs], grad: &mut dyn FnMut(&[f32], &mut [f32]));
}

/// Settings of the actor-critic loop shared by both agents (stored in the checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopConfig {
    /// Actors stepping in lockstep.
    pub envs: usize,
    /// Steps per actor between updates (Zhu et al.: 5).
    pub t_max: usize,
    pub gamma: f32,
    /// Entropy regularisation weight.
    pub entropy: f32,
    pub value_coef: f32,
    pub lr: f32,
    /// Global gradient-norm clip (Zhu et al.: 40).
    pub clip: f32,
    /// Stop after this many finished episodes (Rosano et al.: 50,000 per A2C model).
    pub max_episodes: u64,
    /// Stop after this many environment steps (a compute budget; 0 = none).
    pub max_frames: u64,
    /// Stop after this many seconds of training (a wall-clock budget; 0 = none). Unlike the
    /// other budgets it makes the stopping point depend on the machine's speed and load.
    #[serde(default)]
    pub max_seconds: f64,
    /// Episodes between optimality checks (0 = never).
    pub check_every: u64,
    pub reward: RewardSpec,
    pub seed: u64,
}

/// Why a training stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The policy check passed (A2C: the greedy policy is optimal from every start).
    Optimal,
    MaxEpisodes,
    MaxFrames,
    MaxSeconds,
}

impl StopReason {
    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::Optimal => "optimal",
            StopReason::MaxEpisodes => "max-episodes",
            StopReason::MaxFrames => "max-frames",
            StopReason::MaxSeconds => "max-seconds",
        }
    }
}

/// One point of the training curves (a window of finished episodes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub episodes: u64,
    pub frames: u64,
    pub mean_return: f64,
    pub mean_length: f64,
    pub success: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
}

/// The outcome of a training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub episodes: u64,
    pub frames: u64,
    pub updates: u64,
    pub stop: StopReason,
    pub seconds: f64,
    pub curve: Vec<CurvePoint>,
}

/// Finished episodes per curve point.
const CURVE_WINDOW: u64 = 100;

struct Actor {
    obs: Obs,
    steps: u32,
    ret: f32,
}

fn draw_start(rng: &mut ChaCha8Rng, targets: &[u32], starts: &[Vec<u32>]) -> Obs {
    let t = rng.random_range(0..targets.len());
    let s = starts[t][rng.random_range(0..starts[t].len())];
    Obs { hist: History::start(s), target: targets[t] }
}

/// Train `model` toward `targets` (uniformly drawn per episode) until a stop rule fires.
/// `check(model)` is the optimality check, run every `cfg.check_every` episodes; `tick(episodes)`
/// reports progress.
pub fn train_loop<M: ActorCritic>(
    env: &TableEnv,
    feats: &StateFeatures,
    targets: &[u32],
    model: &mut M,
    cfg: &LoopConfig,
    check: &mut dyn FnMut(&mut M) -> bool,
    tick: &mut dyn FnMut(u64),
) -> Result<TrainSummary, RlError> {
    validate_loop(cfg)?;
    if targets.is_empty() {
        return Err(RlError::Settings("no training targets".into()));
    }
    let mut starts = Vec::new();
    for &t in targets {
        if t as usize >= env.len() {
            return Err(RlError::Settings(format!("target state {t}: expected 0..{}", env.len() - 1)));
        }
        let s = env.starts_for(t);
        if s.is_empty() {
            return Err(RlError::Settings(format!("target state {t}: no other state can reach it")));
        }
        starts.push(s);
    }
    if feats.states() != env.len() {
        return Err(RlError::Data(format!("{} feature rows for {} states", feats.states(), env.len())));
    }
    let t0 = std::time::Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut actors: Vec<Actor> = (0..cfg.envs).map(|_| Actor { obs: draw_start(&mut rng, targets, &starts), steps: 0, ret: 0.0 }).collect();
    let (n, tm) = (cfg.envs, cfg.t_max);
    let mut out = Vec::new();
    let mut batch: Vec<Obs> = Vec::with_capacity(n * tm);
    let mut actions = vec![0usize; n * tm];
    let mut rewards = vec![0f32; n * tm];
    // Per sample: 0 = goes on, 1 = arrived (terminal), 2 = cut at the step limit (bootstrap).
    let mut ends = vec![0u8; n * tm];
    let mut cut_next: Vec<(usize, Obs)> = Vec::new();
    let (mut episodes, mut frames, mut updates) = (0u64, 0u64, 0u64);
    let mut window = (0u64, 0f64, 0f64, 0u64);
    let mut losses = (0f64, 0f64, 0f64, 0u64);
    let mut curve = Vec::new();
    let mut logp = [0f32; 4];
    let mut next_check = cfg.check_every;
    let stop = loop {
        batch.clear();
        cut_next.clear();
        for t in 0..tm {
            let now: Vec<Obs> = actors.iter().map(|a| a.obs).collect();
            model.forward_rollout(feats, &now, &mut out);
            for (e, a) in actors.iter_mut().enumerate() {
                let k = t * n + e;
                nn::log_softmax(&out[e * 5..e * 5 + 4], &mut logp);
                let act = nn::sample(&logp, &mut rng);
                let tr = env.step(a.obs.hist.current(), act, a.obs.target, &cfg.reward);
                batch.push(a.obs);
                actions[k] = act;
                rewards[k] = tr.reward;
                a.steps += 1;
                a.ret += tr.reward;
                frames += 1;
                let mut next = a.obs;
                next.hist.push(tr.state);
                ends[k] = if tr.arrived {
                    1
                } else if a.steps >= cfg.reward.max_steps {
                    cut_next.push((k, next));
                    2
                } else {
                    0
                };
                if ends[k] != 0 {
                    episodes += 1;
                    window.0 += 1;
                    window.1 += a.ret as f64;
                    window.2 += a.steps as f64;
                    window.3 += u64::from(tr.arrived);
                    *a = Actor { obs: draw_start(&mut rng, targets, &starts), steps: 0, ret: 0.0 };
                } else {
                    a.obs = next;
                }
            }
        }
        // Bootstrap values: each actor's current state, then the states where episodes were cut.
        let mut boot_obs: Vec<Obs> = actors.iter().map(|a| a.obs).collect();
        boot_obs.extend(cut_next.iter().map(|(_, o)| *o));
        model.forward(feats, &boot_obs, &mut out);
        let boot: Vec<f32> = (0..boot_obs.len()).map(|i| out[i * 5 + 4]).collect();
        let mut returns = vec![0f32; n * tm];
        for e in 0..n {
            // An actor whose last step ended its episode bootstraps nothing from its new start.
            let mut r = boot[e];
            for t in (0..tm).rev() {
                let k = t * n + e;
                r = match ends[k] {
                    1 => rewards[k],
                    2 => {
                        let i = cut_next.iter().position(|&(j, _)| j == k).expect("cut recorded");
                        rewards[k] + cfg.gamma * boot[n + i]
                    }
                    _ => rewards[k] + cfg.gamma * r,
                };
                returns[k] = r;
            }
        }
        let scale = 1.0 / batch.len() as f32;
        let (mut pl, mut vl, mut en) = (0f64, 0f64, 0f64);
        model.update(feats, &batch, &mut |o: &[f32], d: &mut [f32]| {
            for k in 0..actions.len() {
                let (p, v, h) = nn::a2c_loss(&o[k * 5..k * 5 + 5], actions[k], returns[k], cfg.entropy, cfg.value_coef, scale, &mut d[k * 5..k * 5 + 5]);
                pl += p as f64;
                vl += v as f64;
                en += h as f64;
            }
        });
        updates += 1;
        let m = batch.len() as f64;
        if !(pl.is_finite() && vl.is_finite()) {
            return Err(RlError::Diverged { episodes });
        }
        losses.0 += pl / m;
        losses.1 += vl / m;
        losses.2 += en / m;
        losses.3 += 1;
        let out_of_time = cfg.max_seconds > 0.0 && t0.elapsed().as_secs_f64() >= cfg.max_seconds;
        if window.0 >= CURVE_WINDOW || ((out_of_time || stop_now(cfg, episodes, frames)) && window.0 > 0) {
            // The last, partial window too: a run of fewer than 100 episodes still has a curve.
            curve.push(curve_point(episodes, frames, window, losses));
            window = (0, 0.0, 0.0, 0);
            losses = (0.0, 0.0, 0.0, 0);
        }
        tick(episodes);
        if cfg.check_every > 0 && episodes >= next_check {
            next_check = episodes + cfg.check_every;
            if check(model) {
                break StopReason::Optimal;
            }
        }
        if episodes >= cfg.max_episodes {
            break StopReason::MaxEpisodes;
        }
        if cfg.max_frames > 0 && frames >= cfg.max_frames {
            break StopReason::MaxFrames;
        }
        if out_of_time {
            break StopReason::MaxSeconds;
        }
    };
    if stop == StopReason::Optimal && window.0 > 0 {
        curve.push(curve_point(episodes, frames, window, losses));
    }
    Ok(TrainSummary { episodes, frames, updates, stop, seconds: t0.elapsed().as_secs_f64(), curve })
}

/// One point of the training curve: the means over a window of episodes (count, return,
/// length, successes) and over its updates (policy loss, value loss, entropy, count).
fn curve_point(episodes: u64, frames: u64, window: (u64, f64, f64, u64), losses: (f64, f64, f64, u64)) -> CurvePoint {
    let w = window.0 as f64;
    let u = losses.3.max(1) as f64;
    CurvePoint {
        episodes,
        frames,
        mean_return: window.1 / w,
        mean_length: window.2 / w,
        success: window.3 as f64 / w,
        policy_loss: losses.0 / u,
        value_loss: losses.1 / u,
        entropy: losses.2 / u,
    }
}

/// True when the episode or step budget is spent (the loop stops after this update).
fn stop_now(c: &LoopConfig, episodes: u64, frames: u64) -> bool {
    episodes >= c.max_episodes || (c.max_frames > 0 && frames >= c.max_frames)
}

fn validate_loop(c: &LoopConfig) -> Result<(), RlError> {
    let bad = |m: String| Err(RlError::Settings(m));
    if c.envs == 0 || c.t_max == 0 {
        return bad(format!("envs {} and t_max {}: expected at least 1", c.envs, c.t_max));
    }
    if !(c.gamma > 0.0 && c.gamma <= 1.0) {
        return bad(format!("gamma {}: expected in (0, 1]", c.gamma));
    }
    if !(c.lr > 0.0 && c.lr.is_finite()) || !(c.entropy >= 0.0) || !(c.value_coef >= 0.0) || !(c.clip > 0.0) {
        return bad(format!("lr {} entropy {} value_coef {} clip {}: expected a positive rate and clip, non-negative weights", c.lr, c.entropy, c.value_coef, c.clip));
    }
    if !(c.max_seconds >= 0.0 && c.max_seconds.is_finite()) {
        return bad(format!("time budget {} s: expected a finite number of seconds, 0 for none", c.max_seconds));
    }
    if c.max_episodes == 0 {
        return bad("max episodes 0: expected at least 1".into());
    }
    if c.reward.max_steps == 0 {
        return bad("episode step limit 0: expected at least 1".into());
    }
    Ok(())
}

/// Greedy rollouts of a policy over `obs -> outputs`, from `start` toward `target`: the steps to
/// arrive, or `None` within `limit` steps.
pub fn greedy_steps(env: &TableEnv, start: u32, target: u32, limit: u32, policy: &mut dyn FnMut(&Obs) -> usize) -> Option<u32> {
    let mut obs = Obs { hist: History::start(start), target };
    if start == target {
        return Some(0);
    }
    for k in 1..=limit {
        let a = policy(&obs);
        let tr = env.step(obs.hist.current(), a, target, &RewardSpec::PAPER);
        if tr.arrived {
            return Some(k);
        }
        obs.hist.push(tr.state);
    }
    None
}

/// The training curves as CSV and PNG beside a checkpoint (`<stem>.curve.csv`, `<stem>.curve.png`):
/// one series per trained model (A2C: one per target).
pub fn write_curves(checkpoint: &std::path::Path, title: &str, series: &[(String, Vec<CurvePoint>)]) -> Result<(std::path::PathBuf, std::path::PathBuf), RlError> {
    let stem = checkpoint.file_stem().and_then(|s| s.to_str()).unwrap_or("rl");
    let dir = checkpoint.parent().unwrap_or(std::path::Path::new("."));
    let csv = dir.join(format!("{stem}.curve.csv"));
    let png = dir.join(format!("{stem}.curve.png"));
    let mut text = String::from("model,episodes,frames,mean_return,mean_length,success,policy_loss,value_loss,entropy\n");
    for (name, pts) in series {
        for p in pts {
            text.push_str(&format!(
                "{name},{},{},{:.4},{:.2},{:.4},{:.5},{:.5},{:.5}\n",
                p.episodes, p.frames, p.mean_return, p.mean_length, p.success, p.policy_loss, p.value_loss, p.entropy
            ));
        }
    }
    crate::util::write_atomic(&csv, text.as_bytes()).map_err(|e| RlError::Io { path: csv.display().to_string(), source: e })?;
    plot_curves(&png, title, series)?;
    Ok((csv, png))
}

fn color(i: usize) -> plotters::style::RGBColor {
    const C: [(u8, u8, u8); 8] = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75), (227, 119, 194), (127, 127, 127)];
    let (r, g, b) = C[i % C.len()];
    plotters::style::RGBColor(r, g, b)
}

fn plot_curves(path: &std::path::Path, title: &str, series: &[(String, Vec<CurvePoint>)]) -> Result<(), RlError> {
    use plotters::prelude::*;
    let xmax = series.iter().flat_map(|(_, p)| p.iter().map(|q| q.episodes)).max().unwrap_or(1).max(1) as f64;
    let (rmin, rmax) = series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.mean_return))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    let (rmin, rmax) = if rmin.is_finite() { (rmin.min(0.0), rmax.max(20.0)) } else { (-10.0, 20.0) };
    let lmax = series.iter().flat_map(|(_, p)| p.iter().map(|q| q.mean_length)).fold(1.0f64, f64::max);
    crate::plot::render_png(path, (1100, 500), |root| {
        let e = |e: &dyn std::fmt::Display| e.to_string();
        let (left, right) = root.split_horizontally(550);
        let mut c = ChartBuilder::on(&left)
            .caption(format!("{title}: mean return"), ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..xmax, rmin..rmax)
            .map_err(|x| e(&x))?;
        c.configure_mesh().x_desc("episodes").draw().map_err(|x| e(&x))?;
        for (i, (_, p)) in series.iter().enumerate() {
            c.draw_series(LineSeries::new(p.iter().map(|q| (q.episodes as f64, q.mean_return)), &color(i))).map_err(|x| e(&x))?;
        }
        let mut c = ChartBuilder::on(&right)
            .caption("mean episode length (steps, log)", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..xmax, (1.0..lmax * 1.2).log_scale())
            .map_err(|x| e(&x))?;
        c.configure_mesh().x_desc("episodes").draw().map_err(|x| e(&x))?;
        for (i, (_, p)) in series.iter().enumerate() {
            c.draw_series(LineSeries::new(p.iter().map(|q| (q.episodes as f64, q.mean_length.max(1.0))), &color(i))).map_err(|x| e(&x))?;
        }
        Ok(())
    })?;
    Ok(())
}

/// The training targets (state id, [x, y, yaw_deg]) of an A2C or A2C-multi checkpoint.
pub fn training_targets(path: &std::path::Path) -> Result<Vec<(u32, [f64; 3])>, RlError> {
    match A2cSet::load(path) {
        Ok(s) => Ok(s.targets.iter().map(|t| (t.state, t.pose)).collect()),
        Err(a) => match MultiModel::load(path) {
            Ok(m) => Ok(m.targets),
            Err(m) => Err(RlError::Checkpoint { path: path.display().to_string(), message: format!("neither an A2C nor an A2C-multi checkpoint ({a}; {m})") }),
        },
    }
}
