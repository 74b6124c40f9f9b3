//! A2C, the single-target row of Rosano et al.'s Table 3 (sec. 4.2): two fully connected layers
//! (512, 128, ReLU) over the current state's features, an output of 4 action logits and 1 value;
//! one model per target state, trained for 50,000 episodes or until its greedy policy is optimal
//! from every start state, whichever comes first (the summary of each model says which).
//!
//! Where the paper is silent (our choices, recorded in the checkpoint): n-step advantage
//! actor-critic with 16 synchronous actors x 5 steps per update (Zhu et al.'s t_max), discount
//! 0.99, entropy weight 0.01, value weight 0.5, Adam at 7e-4, gradient-norm clip 40. The paper
//! updates "at the end of each episode"; with episodes of up to 5000 steps that is one update per
//! several thousand steps early on, and the n-step form is the A2C of Mnih et al. it cites.

use super::features::{PerceptFeatures, Standardizer, StateFeatures};
use super::nn::{self, Adam, Mlp, Trace};
use super::{greedy_steps, train_loop, ActorCritic, LoopConfig, Obs, RewardSpec, RlError, TableEnv, TrainSummary};
use crate::agents::{Agent, Goal, Percept};
use crate::geometry::{Action, Pose};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

const FORMAT: &str = "vloc-rl-a2c/1";
const META: &str = "vloc.rl.a2c";

/// Hidden sizes and the loop's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct A2cConfig {
    pub hidden: [usize; 2],
    pub train: LoopConfig,
}

impl A2cConfig {
    /// The paper's architecture and episode budget with our loop settings (module doc).
    pub fn paper(seed: u64) -> Self {
        A2cConfig {
            hidden: [512, 128],
            train: LoopConfig {
                envs: 16,
                t_max: 5,
                gamma: 0.99,
                entropy: 0.01,
                value_coef: 0.5,
                lr: 7e-4,
                clip: 40.0,
                max_episodes: 50_000,
                max_frames: 0,
                max_seconds: 0.0,
                check_every: 500,
                reward: RewardSpec::PAPER,
                seed,
            },
        }
    }

    fn sizes(&self, dim: usize) -> [usize; 4] {
        [dim, self.hidden[0], self.hidden[1], 5]
    }
}

/// The network with its training state.
pub struct A2cNet {
    pub mlp: Mlp,
    grad: Mlp,
    opt: Adam,
    clip: f32,
    trace: Trace,
    x: Vec<f32>,
}

impl A2cNet {
    pub fn new(dim: usize, cfg: &A2cConfig, rng: &mut ChaCha8Rng) -> Self {
        // The output layer starts small: a near-uniform policy and a value near 0.
        Self::from_mlp(Mlp::new(&cfg.sizes(dim), 0.1, rng), cfg.train.lr, cfg.train.clip)
    }

    pub fn from_mlp(mlp: Mlp, lr: f32, clip: f32) -> Self {
        let shapes: Vec<usize> = mlp.params().iter().map(|p| p.len()).collect();
        A2cNet { grad: mlp.zeros_like(), opt: Adam::new(lr, &shapes), mlp, clip, trace: Trace::default(), x: Vec::new() }
    }

    fn inputs(&mut self, feats: &StateFeatures, obs: &[Obs]) {
        self.x.clear();
        for o in obs {
            self.x.extend_from_slice(feats.row(o.hist.current()));
        }
    }
}

impl ActorCritic for A2cNet {
    fn forward(&mut self, feats: &StateFeatures, obs: &[Obs], out: &mut Vec<f32>) {
        self.inputs(feats, obs);
        self.mlp.forward(&self.x, obs.len(), &mut self.trace);
        out.clear();
        out.extend_from_slice(self.trace.output());
    }

    fn update(&mut self, feats: &StateFeatures, obs: &[Obs], grad: &mut dyn FnMut(&[f32], &mut [f32])) {
        self.inputs(feats, obs);
        self.mlp.forward(&self.x, obs.len(), &mut self.trace);
        let mut d = vec![0f32; obs.len() * 5];
        grad(self.trace.output(), &mut d);
        for p in self.grad.params_mut() {
            p.fill(0.0);
        }
        self.mlp.backward(&self.trace, &d, &mut self.grad, None);
        nn::clip_global_norm(&mut self.grad.params_mut(), self.clip);
        let gs: Vec<&[f32]> = self.grad.params();
        self.opt.step(self.mlp.params_mut(), &gs);
    }
}

/// The greedy action of every state under one model.
fn greedy_table(mlp: &Mlp, feats: &StateFeatures) -> Vec<usize> {
    let mut t = Trace::default();
    let n = feats.states();
    mlp.forward(&feats.data, n, &mut t);
    (0..n).map(|s| nn::argmax(&t.output()[s * 5..s * 5 + 4])).collect()
}

/// True when the greedy policy reaches `target` in the fewest possible steps from every state
/// that can reach it.
pub fn is_optimal(env: &TableEnv, mlp: &Mlp, feats: &StateFeatures, target: u32) -> bool {
    let table = greedy_table(mlp, feats);
    let best = env.steps_to(target);
    (0..env.len() as u32).filter(|&s| best[s as usize] != u32::MAX).all(|s| {
        let d = best[s as usize];
        greedy_steps(env, s, target, d, &mut |o| table[o.hist.current() as usize]) == Some(d)
    })
}

/// One trained target: its state (the environment's id), pose, and how its training went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct A2cTarget {
    pub state: u32,
    /// (x, y, yaw_deg) of the target state.
    pub pose: [f64; 3],
    pub summary: TrainSummary,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct A2cMeta {
    format: String,
    config: A2cConfig,
    encoder: String,
    encoder_sha256: String,
    dim: usize,
    /// The environment the models were trained in (an export directory).
    data: String,
    targets: Vec<A2cTarget>,
}

/// The A2C models of one environment (one per target) and what they need at test time.
#[derive(Debug, Clone, PartialEq)]
pub struct A2cSet {
    pub config: A2cConfig,
    pub encoder: String,
    pub encoder_sha256: String,
    pub standardizer: Standardizer,
    pub data: String,
    pub targets: Vec<A2cTarget>,
    pub models: Vec<Mlp>,
}

/// Train one A2C model per target (`targets`: state id and pose), one after the other; `tick`
/// gets (target index, finished episodes of that target).
pub fn train(env: &TableEnv, feats: &StateFeatures, targets: &[(u32, Pose)], cfg: &A2cConfig, data: &str, tick: &mut dyn FnMut(usize, u64)) -> Result<A2cSet, RlError> {
    if targets.is_empty() {
        return Err(RlError::Settings("no training targets".into()));
    }
    if cfg.hidden.contains(&0) {
        return Err(RlError::Settings(format!("hidden sizes {:?}: expected positive", cfg.hidden)));
    }
    let mut out = A2cSet {
        config: cfg.clone(),
        encoder: feats.encoder.clone(),
        encoder_sha256: feats.encoder_sha256.clone(),
        standardizer: feats.standardizer.clone(),
        data: data.to_string(),
        targets: Vec::new(),
        models: Vec::new(),
    };
    for (i, &(t, pose)) in targets.iter().enumerate() {
        // One seed stream per target: a model does not depend on the targets trained before it.
        let seed = cfg.train.seed ^ (t as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut net = A2cNet::new(feats.dim, cfg, &mut rng);
        let lc = LoopConfig { seed, ..cfg.train.clone() };
        let summary = train_loop(env, feats, &[t], &mut net, &lc, &mut |m: &mut A2cNet| is_optimal(env, &m.mlp, feats, t), &mut |e| tick(i, e))?;
        out.targets.push(A2cTarget { state: t, pose: [pose.x, pose.y, pose.yaw_deg()], summary });
        out.models.push(net.mlp);
    }
    Ok(out)
}

fn ck(path: &Path, message: impl Into<String>) -> RlError {
    RlError::Checkpoint { path: path.display().to_string(), message: message.into() }
}

impl A2cSet {
    pub fn dim(&self) -> usize {
        self.standardizer.dim()
    }

    /// Write the models as safetensors (`model.{i}.layer.{l}.weight|bias`, `norm.mean|std`) with
    /// the settings, encoder and targets in the header metadata; atomically.
    pub fn save(&self, path: &Path) -> Result<(), RlError> {
        let mut t = Vec::new();
        t.push(("norm.mean".to_string(), vec![self.dim()], self.standardizer.mean.iter().flat_map(|x| x.to_le_bytes()).collect()));
        t.push(("norm.std".to_string(), vec![self.dim()], self.standardizer.std.iter().flat_map(|x| x.to_le_bytes()).collect()));
        for (i, m) in self.models.iter().enumerate() {
            nn::mlp_tensors(&format!("model.{i}"), m, &mut t);
        }
        let meta = A2cMeta {
            format: FORMAT.into(),
            config: self.config.clone(),
            encoder: self.encoder.clone(),
            encoder_sha256: self.encoder_sha256.clone(),
            dim: self.dim(),
            data: self.data.clone(),
            targets: self.targets.clone(),
        };
        let bytes = nn::serialize(&t, HashMap::from([(META.to_string(), serde_json::to_string(&meta).expect("json"))])).map_err(|m| ck(path, m))?;
        crate::util::write_atomic(path, &bytes).map_err(|e| ck(path, format!("cannot write: {e}")))
    }

    pub fn load(path: &Path) -> Result<Self, RlError> {
        let bytes = std::fs::read(path).map_err(|e| ck(path, format!("cannot read: {e}")))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| ck(path, format!("not a safetensors file: {e}")))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| ck(path, e.to_string()))?;
        let raw = header.metadata().as_ref().and_then(|m| m.get(META)).ok_or_else(|| ck(path, format!("no '{META}' metadata: not an A2C checkpoint (vloc train a2c)")))?;
        let meta: A2cMeta = serde_json::from_str(raw).map_err(|e| ck(path, format!("metadata '{META}': {e}")))?;
        if meta.format != FORMAT {
            return Err(ck(path, format!("format '{}', expected '{FORMAT}'", meta.format)));
        }
        let dim = meta.dim;
        let standardizer = Standardizer { mean: nn::read_f32(&st, "norm.mean", &[dim]).map_err(|m| ck(path, m))?, std: nn::read_f32(&st, "norm.std", &[dim]).map_err(|m| ck(path, m))? };
        let sizes = meta.config.sizes(dim);
        let models = (0..meta.targets.len()).map(|i| nn::read_mlp(&st, &format!("model.{i}"), &sizes).map_err(|m| ck(path, m))).collect::<Result<Vec<_>, _>>()?;
        Ok(A2cSet { config: meta.config, encoder: meta.encoder, encoder_sha256: meta.encoder_sha256, standardizer, data: meta.data, targets: meta.targets, models })
    }

    /// The model trained for the target state at `pose` (same position and heading).
    pub fn model_for(&self, pose: &Pose) -> Option<usize> {
        self.targets.iter().position(|t| {
            let p = Pose::from_degrees(t.pose[0], t.pose[1], pose.z, t.pose[2]);
            p.planar_distance(pose) < 1e-6 && crate::geometry::angle_diff(p.yaw, pose.yaw).abs() < 1e-6
        })
    }
}

/// The A2C agent: at reset it picks the model of the episode's target state (the Rosano protocol
/// gives the target state; A2C is single-target, so a target it was not trained for is an error,
/// the paper's "-"), then samples each action from that model's policy given the current view's
/// features (seeded per episode).
pub struct A2cAgent {
    name: String,
    set: A2cSet,
    feats: PerceptFeatures,
    current: Option<usize>,
    greedy: bool,
    seed: u64,
    episode: u64,
    rng: ChaCha8Rng,
    trace: Trace,
}

/// The message of an episode whose target has no A2C model (the report's "-").
pub const NO_MODEL: &str = "no A2C model for this target";

impl A2cAgent {
    pub fn load(path: &Path, seed: u64, greedy: bool) -> anyhow::Result<Self> {
        let set = A2cSet::load(path)?;
        let enc = crate::features::load(&set.encoder, None)?;
        Self::with_encoder(set, enc, seed, greedy)
    }

    pub fn with_encoder(set: A2cSet, enc: Box<dyn crate::features::FeatureExtractor>, seed: u64, greedy: bool) -> anyhow::Result<Self> {
        let feats = PerceptFeatures::new(enc, set.standardizer.clone(), &set.encoder)?;
        if feats.encoder_sha256() != set.encoder_sha256 {
            tracing::warn!(want = %set.encoder_sha256, got = feats.encoder_sha256(), "encoder weights differ from the ones the A2C models were trained on");
        }
        Ok(A2cAgent { name: "a2c".into(), set, feats, current: None, greedy, seed, episode: 0, rng: ChaCha8Rng::seed_from_u64(seed), trace: Trace::default() })
    }

    pub fn with_name(mut self, name: &str) -> Self {
        self.name = name.to_string();
        self
    }

    pub fn set(&self) -> &A2cSet {
        &self.set
    }
}

impl Agent for A2cAgent {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, goal: &Goal<'_>) -> anyhow::Result<()> {
        self.episode += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        self.current = None;
        let pose = goal.state_pose.ok_or_else(|| anyhow::anyhow!("A2C needs the target state (the Rosano protocol gives it; the IG-Net protocol does not)"))?;
        match self.set.model_for(&pose) {
            Some(i) => {
                self.current = Some(i);
                Ok(())
            }
            None => anyhow::bail!("{NO_MODEL} ({pose}): A2C is single-target, trained for {} target states", self.set.targets.len()),
        }
    }

    fn number_next_episode(&mut self, n: u64) {
        // `reset` counts up to n.
        self.episode = n.saturating_sub(1);
    }

    fn act(&mut self, percept: &Percept<'_>) -> anyhow::Result<Action> {
        let i = self.current.ok_or_else(|| anyhow::anyhow!("A2cAgent::act before a successful reset"))?;
        let f = self.feats.of(percept.image)?;
        self.set.models[i].forward(&f, 1, &mut self.trace);
        let out = self.trace.output();
        let mut logp = [0f32; 4];
        nn::log_softmax(&out[..4], &mut logp);
        let a = if self.greedy { nn::argmax(&logp) } else { nn::sample(&logp, &mut self.rng) };
        Ok(Action::ALL[a])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rl::features::synthetic;

    /// The A2C update on a two-state chain, by hand. States 0 and 1 (target); from 0 forward
    /// reaches 1, every other action stays. One actor, t_max 1, gamma 0.9, from state 0. With a
    /// network whose last layer is zero the policy is uniform and V = 0, so for the sampled
    /// action a: return R = 20 if a = forward else -0.1 + 0.9 * V(0) = -0.1; advantage A = R;
    /// dL/dlogit_j = -(1[j=a] - 1/4) A + beta/4 (log 1/4 + log 4) = -(1[j=a] - 1/4) A;
    /// dL/dV = c_v (0 - R). The output bias's gradient equals exactly these numbers.
    #[test]
    fn the_update_matches_a_hand_computed_gradient_on_a_two_state_chain() {
        let env = TableEnv { next: vec![[1, 0, 0, 0], [1, 1, 1, 1]] };
        let feats = synthetic(2, 3, 1);
        let cfg = A2cConfig { hidden: [4, 3], train: LoopConfig { envs: 1, t_max: 1, gamma: 0.9, max_episodes: 1, check_every: 0, ..A2cConfig::paper(5).train } };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut net = A2cNet::new(3, &cfg, &mut rng);
        let last = net.mlp.layers.last_mut().unwrap();
        last.w.fill(0.0);
        last.b.fill(0.0);
        // Capture the gradient the loop computes: wrap the net and record dL/d(outputs).
        struct Spy(A2cNet, Vec<(Obs, Vec<f32>)>);
        impl ActorCritic for Spy {
            fn forward(&mut self, f: &StateFeatures, o: &[Obs], out: &mut Vec<f32>) {
                self.0.forward(f, o, out)
            }
            fn update(&mut self, f: &StateFeatures, o: &[Obs], g: &mut dyn FnMut(&[f32], &mut [f32])) {
                let mut out = Vec::new();
                self.0.forward(f, o, &mut out);
                let mut d = vec![0f32; o.len() * 5];
                g(&out, &mut d);
                self.1.push((o[0], d));
            }
        }
        let mut spy = Spy(net, Vec::new());
        // Run single steps until both outcomes (forward and not) have been seen.
        let mut seen = (false, false);
        for seed in 0..40u64 {
            spy.1.clear();
            let lc = LoopConfig { seed, ..cfg.train.clone() };
            train_loop(&env, &feats, &[1], &mut spy, &lc, &mut |_| false, &mut |_| {}).unwrap();
            let (o, d) = &spy.1[0];
            assert_eq!(o.hist.current(), 0, "the only start of target 1 is state 0");
            // Forward: its logit's gradient is -(3/4) 20; another action a: d[a] = +(3/4) 0.1.
            let forward = d[0] < -1.0;
            let (a, r) = if forward { (0usize, 20.0f32) } else { ((1..4).find(|&j| d[j] > 0.0).unwrap(), -0.1) };
            for j in 0..4 {
                let want = -((if j == a { 1.0 } else { 0.0 }) - 0.25) * r;
                assert!((d[j] - want).abs() < 1e-5, "logit {j}: {} vs {want}", d[j]);
            }
            assert!((d[4] - 0.5 * (0.0 - r)).abs() < 1e-5);
            if forward { seen.0 = true } else { seen.1 = true }
            if seen.0 && seen.1 {
                break;
            }
        }
        assert!(seen.0 && seen.1, "both outcomes drawn");
        // And the real update moves the forward logit up at state 0 after a forward sample.
        let mut net = spy.0;
        let before = { let mut o = Vec::new(); net.forward(&feats, &[Obs { hist: crate::rl::History::start(0), target: 1 }], &mut o); o[0] - o[1] };
        for _ in 0..200 {
            net.update(&feats, &[Obs { hist: crate::rl::History::start(0), target: 1 }], &mut |o, d| {
                nn::a2c_loss(&o[..5], 0, 20.0, 0.01, 0.5, 1.0, &mut d[..5]);
            });
        }
        let after = { let mut o = Vec::new(); net.forward(&feats, &[Obs { hist: crate::rl::History::start(0), target: 1 }], &mut o); o[0] - o[1] };
        assert!(after > before + 0.1, "forward preferred after positive-advantage updates: {before} -> {after}");
    }

    /// A time budget stops the loop with its own reason (not mistaken for the step budget), and
    /// settings stored before the budget existed still read (it defaults to none).
    #[test]
    fn a_time_budget_stops_training_and_old_settings_read_without_it() {
        let env = TableEnv::corridor(6);
        let feats = synthetic(env.len(), 16, 4);
        let mut cfg = A2cConfig::paper(9);
        cfg.hidden = [8, 8];
        cfg.train.check_every = 0;
        cfg.train.max_seconds = 0.2;
        // The step budget must not be reachable first: a fast machine runs the paper's 50,000
        // corridor episodes in well under 0.2 s.
        cfg.train.max_episodes = u64::MAX;
        let t0 = std::time::Instant::now();
        let set = train(&env, &feats, &[(20, Pose::from_degrees(5.5, 0.5, 0.0, 0.0))], &cfg, "corridor", &mut |_, _| {}).unwrap();
        let s = &set.targets[0].summary;
        assert_eq!(s.stop, crate::rl::StopReason::MaxSeconds, "{s:?}");
        assert!(s.seconds >= 0.2 && t0.elapsed().as_secs() < 30, "{s:?}");
        cfg.train.max_seconds = -1.0;
        let e = train(&env, &feats, &[(20, Pose::from_degrees(5.5, 0.5, 0.0, 0.0))], &cfg, "corridor", &mut |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("time budget -1 s"), "{e}");
        let mut old = serde_json::to_value(&A2cConfig::paper(1).train).unwrap();
        old.as_object_mut().unwrap().remove("max_seconds");
        let back: LoopConfig = serde_json::from_value(old).unwrap();
        assert_eq!(back, A2cConfig::paper(1).train);
    }

    #[test]
    fn a_corridor_is_solved_optimally_in_seconds_and_the_checkpoint_round_trips() {
        let env = TableEnv::corridor(6);
        let feats = synthetic(env.len(), 16, 4);
        let mut cfg = A2cConfig::paper(9);
        cfg.hidden = [64, 32];
        cfg.train.max_episodes = 20_000;
        cfg.train.check_every = 50;
        cfg.train.reward.max_steps = 200;
        let target = 20; // cell 5 heading 0
        let t0 = std::time::Instant::now();
        let set = train(&env, &feats, &[(target, Pose::from_degrees(5.5, 0.5, 0.0, 0.0))], &cfg, "corridor", &mut |_, _| {}).unwrap();
        let s = &set.targets[0].summary;
        assert_eq!(s.stop, crate::rl::StopReason::Optimal, "{s:?}");
        assert!(t0.elapsed().as_secs() < 60);
        assert!(is_optimal(&env, &set.models[0], &feats, target));
        // Reproducible: the same seed gives the same weights.
        let again = train(&env, &feats, &[(target, Pose::from_degrees(5.5, 0.5, 0.0, 0.0))], &cfg, "corridor", &mut |_, _| {}).unwrap();
        assert_eq!(again.models, set.models);
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a2c.safetensors");
        set.save(&p).unwrap();
        let back = A2cSet::load(&p).unwrap();
        // Weights bit for bit; the summaries' decimals pass through JSON.
        assert_eq!((&back.models, &back.standardizer, &back.config), (&set.models, &set.standardizer, &set.config));
        assert_eq!((back.targets[0].state, back.targets[0].summary.episodes), (target, s.episodes));
        assert_eq!(back.model_for(&Pose::from_degrees(5.5, 0.5, 0.0, 0.0)), Some(0));
        assert_eq!(back.model_for(&Pose::from_degrees(4.5, 0.5, 0.0, 0.0)), None);
        std::fs::write(&p, b"not a checkpoint").unwrap();
        assert!(A2cSet::load(&p).unwrap_err().to_string().contains("not a safetensors file"));
    }
}
