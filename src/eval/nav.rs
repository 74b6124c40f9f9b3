//! The comparison run: every agent on the same saved episodes of a pre-rendered Freedoom grid
//! (`GridEnv`), under the IG-Net protocol (sec. 5: forward/turn left/turn right, success within a
//! radius of the goal regardless of heading, at most 200 steps, difficulty bins by Euclidean
//! start-goal distance) or the Rosano protocol (sec. 4: the four grid actions, success = the goal
//! state reached within 100 steps, episodes run to the goal or 5000 steps).
//!
//! Per episode x agent the run records the trajectory (true poses), the actions, the re-plans
//! with their reasons and the localization estimate behind each (against the true pose), the
//! wall time, and the outcome that `metrics` scores. An agent error ends that episode as a
//! failure with the error kept: failures are counted, never dropped.

use super::episodes::{sample_ignet, sample_rosano, Candidate, Difficulty, Episode, EpisodeSet, IgnetSampling, RosanoSampling};
use super::metrics::EpisodeOutcome;
use super::prepare::{ensure_index, PreparedEnv};
use super::EvalError;
use crate::agents::{image_fingerprint, Agent, Hypothesis, LbAgent, LbConfig, Observation, OracleAgent, PoseSource, RandomAgent};
use crate::dataset::export::ExportDir;
use crate::env::GridEnv;
use crate::env::Env;
use crate::geometry::{Action, Pose};
use crate::localize::Localizer;
use crate::map::{from_export, from_export_offline, from_static_map, MapGraphOptions, NavGraph, StateId, StaticMap};
use crate::plan::{GoalTree, ReplanReason};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// The evaluation protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    Ignet,
    Rosano,
}

impl Protocol {
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::Ignet => "ignet",
            Protocol::Rosano => "rosano",
        }
    }
    /// The protocol's action set (the agents' graphs and walkers are built with it).
    pub fn actions(self) -> &'static [Action] {
        match self {
            Protocol::Ignet => &Action::IGNET,
            Protocol::Rosano => &Action::ALL,
        }
    }
}

impl std::str::FromStr for Protocol {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        match s {
            "ignet" => Ok(Protocol::Ignet),
            "rosano" => Ok(Protocol::Rosano),
            _ => Err(EvalError::BadSettings(format!("protocol '{s}': expected ignet or rosano"))),
        }
    }
}

/// Settings of a run. `NavSettings::new` gives each protocol's paper values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NavSettings {
    pub protocol: Protocol,
    /// Step limit of an episode (IG-Net 200, Rosano 5000).
    pub max_steps: u32,
    /// IG-Net: success radius around the goal position in metres (8 m = the paper's 800 units).
    pub success_radius: f64,
    /// Rosano: success = goal state reached within this many steps (100).
    pub success_steps: u32,
    /// Episodes per difficulty bin (IG-Net, 50) or in total (Rosano, 100).
    pub episodes: usize,
    /// Episode sampling seed (IG-Net 0, Rosano 1); also seeds the random walker and LB escapes.
    pub seed: u64,
    /// IG-Net bin edges in metres (the paper's 15/40/80 m by default).
    pub bin_edges_m: [f64; 3],
}

impl NavSettings {
    pub fn new(protocol: Protocol) -> Self {
        match protocol {
            Protocol::Ignet => NavSettings {
                protocol,
                max_steps: 200,
                success_radius: 8.0,
                success_steps: 200,
                episodes: 50,
                seed: 0,
                bin_edges_m: Difficulty::PAPER_EDGES_M,
            },
            Protocol::Rosano => NavSettings {
                protocol,
                max_steps: 5000,
                success_radius: 0.5,
                success_steps: 100,
                episodes: 100,
                seed: 1,
                bin_edges_m: Difficulty::PAPER_EDGES_M,
            },
        }
    }

    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |m: String| Err(EvalError::BadSettings(m));
        if self.max_steps == 0 {
            return bad("--max-steps 0: expected at least 1".into());
        }
        if !(self.success_radius > 0.0 && self.success_radius.is_finite()) {
            return bad(format!("--success-radius {}: expected a positive number of metres", self.success_radius));
        }
        if self.episodes == 0 {
            return bad("--episodes 0: expected at least 1".into());
        }
        let e = self.bin_edges_m;
        if !(e.iter().all(|v| v.is_finite() && *v >= 0.0) && e[0] < e[1] && e[1] < e[2]) {
            return bad(format!("--bin-edges {e:?}: expected three increasing distances in metres"));
        }
        Ok(())
    }
}

/// A pose source that remembers its answer (the ranked hypotheses, estimate first) per image
/// fingerprint. `GridEnv` shows one image per state, so a revisited state (or the same state seen
/// by another agent) costs no forward pass; the results are identical to calling the inner source
/// every time. It keeps the hypotheses, not only the estimate: the LB's Markov belief weighs all
/// of the top-k at each re-plan, and its goal is the set of the goal image's hypotheses.
pub struct MemoSource<P> {
    inner: P,
    cache: Mutex<HashMap<u64, Arc<[Hypothesis]>>>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl<P: PoseSource> MemoSource<P> {
    pub fn new(inner: P) -> Self {
        MemoSource { inner, cache: Mutex::new(HashMap::new()), hits: AtomicU64::new(0), misses: AtomicU64::new(0) }
    }
    /// The hypotheses (estimate first) and whether they came from the memo.
    pub fn hypotheses_memo(&self, image: &RgbImage) -> anyhow::Result<(Arc<[Hypothesis]>, bool)> {
        let key = image_fingerprint(image);
        if let Some(h) = self.cache.lock().expect("memo").get(&key) {
            self.hits.fetch_add(1, Ordering::Relaxed);
            return Ok((h.clone(), true));
        }
        // Errors are not memoized: the next call tries again.
        let h: Arc<[Hypothesis]> = self.inner.hypotheses(image)?.into();
        if h.is_empty() {
            anyhow::bail!("the localizer returned no pose hypothesis");
        }
        self.cache.lock().expect("memo").insert(key, h.clone());
        self.misses.fetch_add(1, Ordering::Relaxed);
        Ok((h, false))
    }
    /// The estimate and whether it came from the memo.
    pub fn localize_memo(&self, image: &RgbImage) -> anyhow::Result<(Pose, bool)> {
        let (h, hit) = self.hypotheses_memo(image)?;
        Ok((h[0].pose, hit))
    }
    pub fn stats(&self) -> MemoStats {
        MemoStats::new(self.hits.load(Ordering::Relaxed), self.misses.load(Ordering::Relaxed))
    }
}

impl<P: PoseSource> PoseSource for MemoSource<P> {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        Ok(self.localize_memo(image)?.0)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        Ok(self.hypotheses_memo(image)?.0.to_vec())
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MemoStats {
    pub hits: u64,
    /// Calls that ran the localizer (one forward pass each).
    pub misses: u64,
    pub hit_rate: f64,
}

impl MemoStats {
    pub fn new(hits: u64, misses: u64) -> Self {
        let n = hits + misses;
        MemoStats { hits, misses, hit_rate: if n == 0 { 0.0 } else { hits as f64 / n as f64 } }
    }
}

/// What an agent's localizer answered during the current step (drained by the runner), with
/// per-agent memo counters.
#[derive(Default)]
pub struct LocProbe {
    log: Mutex<Vec<Pose>>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl LocProbe {
    fn drain(&self) -> Vec<Pose> {
        std::mem::take(&mut *self.log.lock().expect("probe"))
    }
    pub fn stats(&self) -> MemoStats {
        MemoStats::new(self.hits.load(Ordering::Relaxed), self.misses.load(Ordering::Relaxed))
    }
}

/// The LB agents' pose source: the shared memoized localizer, recording every answer.
struct ProbedSource {
    memo: Arc<MemoSource<Localizer>>,
    probe: Arc<LocProbe>,
}

impl ProbedSource {
    fn record(&self, h: Arc<[Hypothesis]>, hit: bool) -> Arc<[Hypothesis]> {
        let c = if hit { &self.probe.hits } else { &self.probe.misses };
        c.fetch_add(1, Ordering::Relaxed);
        // The estimate (the first hypothesis) is what the report scores against the true pose.
        self.probe.log.lock().expect("probe").push(h[0].pose);
        h
    }
}

impl PoseSource for ProbedSource {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        let (h, hit) = self.memo.hypotheses_memo(image)?;
        Ok(self.record(h, hit)[0].pose)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        let (h, hit) = self.memo.hypotheses_memo(image)?;
        Ok(self.record(h, hit).to_vec())
    }
}

/// An agent of the run: its spec (the report's row name), the agent, and its localization probe
/// when it localizes.
pub struct NavAgent {
    pub spec: String,
    pub agent: Box<dyn Agent>,
    pub probe: Option<Arc<LocProbe>>,
}

impl NavAgent {
    fn plain(spec: &str, agent: impl Agent + 'static) -> NavAgent {
        NavAgent { spec: spec.to_string(), agent: Box::new(agent), probe: None }
    }
}

/// The resources agents are built from, loaded on first use (a run of `oracle,random` needs
/// neither the index nor the feature extractor).
pub struct AgentContext<'a> {
    pub export: &'a ExportDir,
    pub settings: &'a NavSettings,
    env: &'a PreparedEnv,
    model: String,
    progress: bool,
    localizer: Option<Arc<MemoSource<Localizer>>>,
    true_graph: Option<Arc<NavGraph>>,
    pub notes: Vec<String>,
}

impl<'a> AgentContext<'a> {
    pub fn new(export: &'a ExportDir, settings: &'a NavSettings, env: &'a PreparedEnv, model: &str, progress: bool) -> Self {
        AgentContext { export, settings, env, model: model.to_string(), progress, localizer: None, true_graph: None, notes: Vec::new() }
    }

    /// The memoized Lite0 (or `--model`) localizer over the export's `loc/` index, shared by
    /// every LB agent of the run.
    pub fn localizer(&mut self) -> Result<Arc<MemoSource<Localizer>>, EvalError> {
        if let Some(l) = &self.localizer {
            return Ok(l.clone());
        }
        let (dir, user) = self.env.index.clone().ok_or_else(|| EvalError::BadEnv(format!("{}: no index location", self.env.spec)))?;
        ensure_index(self.export, &dir, &self.model, user, self.progress, &mut self.notes)?;
        let index = crate::index::PlaceIndex::load(&dir)?;
        let extractor = crate::features::load(&self.model, None)?;
        let l = Arc::new(MemoSource::new(Localizer::new(index, extractor)?));
        self.localizer = Some(l.clone());
        Ok(l)
    }

    /// The export's true transition graph with the protocol's actions (state ids = the
    /// export's): the oracle plans on it and the episode sampler measures with it.
    pub fn true_graph(&mut self) -> Result<Arc<NavGraph>, EvalError> {
        if let Some(g) = &self.true_graph {
            return Ok(g.clone());
        }
        let g = Arc::new(from_export(self.export, self.settings.protocol.actions())?);
        self.true_graph = Some(g.clone());
        Ok(g)
    }

    /// The LB graph from the export's ROS static map (the LB of Rosano et al. with a map).
    fn static_map_graph(&self) -> Result<NavGraph, EvalError> {
        let yaml = self.export.root.join("static-map").join("map.yaml");
        let map = StaticMap::load(&yaml)?;
        let opts = MapGraphOptions {
            headings: self.export.meta.headings,
            backward: self.settings.protocol.actions().contains(&Action::Backward),
            ..MapGraphOptions::default()
        };
        Ok(from_static_map(&map, &opts)?)
    }

    fn lb(&mut self, spec: &str, graph: NavGraph, base: LbConfig) -> Result<NavAgent, EvalError> {
        let probe = Arc::new(LocProbe::default());
        let source = ProbedSource { memo: self.localizer()?, probe: probe.clone() };
        // The LB's escape moves draw from their own stream: with the walker's seed an LB without
        // a plan would replay the random walker's moves exactly (correlated rows).
        let tag = u64::from_str_radix(&crate::util::sha256_bytes(spec.as_bytes())[..16], 16).expect("sha256 is hex");
        let seed = self.settings.seed ^ tag;
        // Rosano et al.'s protocol samples target states, and their LB plans to the target
        // state; IG-Net's gives the goal as an image only.
        let goal_from_pose = self.settings.protocol == Protocol::Rosano;
        // IG-Net's episode ends when the agent declares arrival within the success radius, so
        // an episode that goes on says "not within that radius"; Rosano's ends at the goal state.
        let arrival_radius_m = match self.settings.protocol {
            Protocol::Ignet => self.settings.success_radius,
            Protocol::Rosano => 0.0,
        };
        let cfg = LbConfig { actions: self.settings.protocol.actions().to_vec(), seed, goal_from_pose, arrival_radius_m, ..base };
        Ok(NavAgent { spec: spec.to_string(), agent: Box::new(LbAgent::new(Arc::new(graph), source, cfg)), probe: Some(probe) })
    }
}

fn no_argument(spec: &str, arg: Option<&str>) -> Result<(), EvalError> {
    match arg {
        Some(a) => Err(EvalError::BadAgent { spec: spec.into(), message: format!("takes no argument (got '{a}')") }),
        None => Ok(()),
    }
}

/// The one place agent specs are parsed: `KIND` or `KIND:ARG`. Adding an agent kind is one arm.
pub fn build_agent(spec: &str, cx: &mut AgentContext) -> Result<NavAgent, EvalError> {
    let (kind, arg) = match spec.split_once(':') {
        Some((k, a)) => (k, Some(a)),
        None => (spec, None),
    };
    match kind {
        "lb" => {
            no_argument(spec, arg)?;
            let g = cx.static_map_graph()?;
            cx.lb(spec, g, LbConfig::default())
        }
        // The LB as printed: the nearest neighbour's pose at each re-plan, no belief.
        "lb-rosano" => {
            no_argument(spec, arg)?;
            let g = cx.static_map_graph()?;
            cx.lb(spec, g, LbConfig::rosano())
        }
        "lb-offline" => {
            no_argument(spec, arg)?;
            let g = from_export_offline(cx.export)?;
            cx.lb(spec, g, LbConfig::default())
        }
        // IG-Net from a checkpoint (`vloc train ignet`): `ignet:PATH`, or `ignet` / `ignet-noaux`
        // = models/ignet[-noaux]-<scene>.safetensors (the README's training commands).
        "ignet" | "ignet-noaux" => {
            let path = match arg {
                Some(p) => std::path::PathBuf::from(p),
                None => std::path::PathBuf::from(format!("models/{kind}-{}.safetensors", cx.env.scene_id)),
            };
            if !path.is_file() {
                let ablate = if kind == "ignet-noaux" { " --ablate aux" } else { "" };
                return Err(EvalError::BadAgent {
                    spec: spec.into(),
                    message: format!(
                        "no IG-Net checkpoint at {}: train it with `vloc train ignet --data {}{ablate} --out {}`",
                        path.display(),
                        cx.export.root.display(),
                        path.display()
                    ),
                });
            }
            let agent = crate::ignet::IgNetAgent::load(&path, crate::ignet::IgNetAgentOptions::default())
                .map_err(|e| EvalError::BadAgent { spec: spec.into(), message: format!("{e:#}") })?
                .with_name(spec);
            Ok(NavAgent::plain(spec, agent))
        }
        "oracle" => no_argument(spec, arg).and_then(|_| Ok(NavAgent::plain(spec, OracleAgent::new(cx.true_graph()?)))),
        "random" => no_argument(spec, arg).map(|_| NavAgent::plain(spec, RandomAgent::new(cx.settings.protocol.actions(), cx.settings.seed))),
        _ => Err(EvalError::BadAgent { spec: spec.into(), message: "unknown agent kind: expected lb, lb-rosano, lb-offline, oracle, random, ignet[:PATH] or ignet-noaux[:PATH]".into() }),
    }
}

/// Split a comma-separated `--agents` list, refusing empty entries and duplicates.
pub fn parse_agent_list(s: &str) -> Result<Vec<String>, EvalError> {
    let specs: Vec<String> = s.split(',').map(|x| x.trim().to_string()).collect();
    if specs.iter().any(|x| x.is_empty()) {
        return Err(EvalError::BadAgent { spec: s.into(), message: "empty entry in the comma-separated list".into() });
    }
    for (i, a) in specs.iter().enumerate() {
        if specs[..i].contains(a) {
            return Err(EvalError::BadAgent { spec: a.clone(), message: "listed twice".into() });
        }
    }
    Ok(specs)
}

/// The oracle's walk from `start` toward `goal` on the true graph: steps until within `radius`
/// (planar) of the goal and the geodesic start-goal distance in metres, `None` if unreachable.
fn oracle_walk(graph: &NavGraph, tree: &GoalTree, start: StateId, goal: &Pose, radius: f64) -> Option<(u32, f64)> {
    let plan = tree.path_from(graph, start).ok()?;
    let steps = plan.states.iter().position(|&s| graph.state(s).pose.planar_distance(goal) <= radius)?;
    Some((steps as u32, plan.length_m))
}

/// Sample the protocol's episodes on the export (goal images = the goal states' grid renders).
pub fn sample_episodes(export: &ExportDir, graph: &NavGraph, settings: &NavSettings, scene_id: &str) -> Result<EpisodeSet, EvalError> {
    let candidates: Vec<Candidate> = export.states.iter().map(|s| Candidate { state: s.id as u32, pose: s.pose }).collect();
    let mut set = match settings.protocol {
        Protocol::Ignet => {
            let s = IgnetSampling {
                per_bin: settings.episodes,
                seed: settings.seed,
                max_steps: settings.max_steps,
                success_radius: settings.success_radius,
                scene_id: scene_id.to_string(),
                max_draws_per_episode: 2000,
                bin_edges_m: settings.bin_edges_m,
            };
            sample_ignet(&candidates, &s, |a, b| {
                let tree = GoalTree::build(graph, b.state).ok()?;
                oracle_walk(graph, &tree, a.state, &b.pose, settings.success_radius)
            })?
        }
        Protocol::Rosano => {
            let s = RosanoSampling {
                episodes: settings.episodes,
                seed: settings.seed,
                max_steps: settings.max_steps,
                scene_id: scene_id.to_string(),
                goal_radius: export.meta.cell_m / 2.0,
                max_draws_per_episode: 1000,
            };
            sample_rosano(&candidates, &s, |a, b| {
                let tree = GoalTree::build(graph, b.state).ok()?;
                tree.path_from(graph, a.state).ok().map(|p| p.length_m)
            })?
        }
    };
    let images = export.grid_images().map_err(|e| EvalError::BadEnv(e.to_string()))?;
    let grid = std::fs::canonicalize(export.root.join("grid")).unwrap_or_else(|_| export.root.join("grid"));
    for ep in &mut set.episodes {
        if let Some(g) = ep.goal_state {
            ep.goal_image = Some(grid.join(&images[g as usize]).display().to_string());
        }
    }
    Ok(set)
}

/// The (start, goal) grid states of an episode on this export, checking a replayed file.
fn resolve(ep: &Episode, export: &ExportDir, file: &str) -> Result<(usize, usize), EvalError> {
    let bad = |m: String| EvalError::EpisodeFile { path: file.into(), message: format!("episode '{}': {m}", ep.episode_id) };
    let state = |pose: Pose, given: Option<u32>, what: &str| -> Result<usize, EvalError> {
        let s = export
            .state_of_pose(&pose)
            .ok_or_else(|| bad(format!("{what} {pose} is not on an exported grid state of {}", export.root.display())))?;
        match given {
            Some(g) if g as usize != s => Err(bad(format!("{what}_state {g} does not match its position (state {s})"))),
            _ => Ok(s),
        }
    };
    Ok((state(ep.start_pose(), ep.start_state, "start")?, state(ep.goal_pose(), ep.goal_state, "goal")?))
}

/// One re-plan as recorded: the step, the reason, the localizer's estimate and the true pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplanRecord {
    pub step: usize,
    pub reason: String,
    /// (x, y, yaw_deg) of the estimate, when the re-plan localized.
    pub estimate: Option<[f64; 3]>,
    /// (x, y, yaw_deg) of the true pose.
    pub truth: [f64; 3],
    pub error_m: Option<f64>,
    pub yaw_error_deg: Option<f64>,
}

/// Everything recorded of one agent on one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub episode_id: String,
    pub agent: String,
    pub difficulty: Option<Difficulty>,
    pub outcome: EpisodeOutcome,
    /// Steps of the protocol's episode (to arrival, or all executed).
    pub episode_steps: u32,
    /// First step at which the agent was at the goal (IG-Net: within the radius; Rosano: the goal state).
    pub reached_step: Option<u32>,
    /// First step after which the agent declared arrival.
    pub stop_step: Option<u32>,
    pub replans: Vec<ReplanRecord>,
    /// Planar error of the goal image's localization (LB agents).
    pub goal_loc_error_m: Option<f64>,
    /// True poses (x, y, yaw_deg) from the start, one per executed step (the run may continue
    /// past `episode_steps` until the agent declares arrival, for success-with-stop).
    pub trajectory: Vec<[f64; 3]>,
    pub actions: Vec<Action>,
    pub blocked: u32,
    pub error: Option<String>,
    pub wall_ms: f64,
}

impl EpisodeResult {
    /// Re-plans inside the protocol's episode.
    pub fn episode_replans(&self) -> impl Iterator<Item = &ReplanRecord> {
        self.replans.iter().filter(move |r| r.step <= self.episode_steps as usize)
    }
    pub fn replan_count(&self) -> usize {
        self.episode_replans().count()
    }
    pub fn loop_count(&self) -> usize {
        self.episode_replans().filter(|r| r.reason == ReplanReason::Loop.as_str()).count()
    }
    /// Mean planar localization error over the episode's re-plans (None without localizations).
    pub fn mean_loc_error_m(&self) -> Option<f64> {
        let e: Vec<f64> = self.episode_replans().filter_map(|r| r.error_m).collect();
        (!e.is_empty()).then(|| e.iter().sum::<f64>() / e.len() as f64)
    }
}

fn xyd(p: &Pose) -> [f64; 3] {
    [p.x, p.y, p.yaw_deg()]
}

struct Drive {
    reached: Option<u32>,
    stop: Option<u32>,
    stop_at_goal: bool,
}

/// Run one agent on one episode (the loop of both protocols).
fn drive(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings, r: &mut EpisodeResult, d: &mut Drive) -> anyhow::Result<()> {
    let goal_step = env.reset_state(goal)?;
    let goal_pose = goal_step.pose;
    let goal_xy = Pose::new(ep.goals[0].position[0], ep.goals[0].position[1], 0.0, 0.0);
    let radius = ep.goals[0].radius;
    if let Some(p) = &a.probe {
        p.drain();
    }
    a.agent.reset(&Observation { image: &goal_step.observation, pose: Some(goal_pose) })?;
    if let Some(p) = &a.probe {
        r.goal_loc_error_m = p.drain().last().map(|e| e.planar_distance(&goal_pose));
    }
    env.reset_state(start)?;
    let mut pose = env.true_pose();
    r.trajectory.push(xyd(&pose));
    let at_goal = |env: &GridEnv, pose: &Pose| match st.protocol {
        Protocol::Ignet => pose.planar_distance(&goal_xy) <= radius,
        Protocol::Rosano => env.state() == goal,
    };
    if at_goal(env, &pose) {
        d.reached = Some(0);
        return Ok(());
    }
    let (mut ok, mut seen) = (true, 0usize);
    for t in 0..st.max_steps {
        let action = a.agent.act(&Observation { image: env.observation(), pose: Some(pose) }, ok)?;
        let events = a.agent.replans();
        if events.len() > seen {
            let est = a.probe.as_ref().map(|p| p.drain()).unwrap_or_default();
            for (i, e) in events[seen..].iter().enumerate() {
                let estimate = est.get(i);
                r.replans.push(ReplanRecord {
                    step: e.step,
                    reason: e.reason.as_str().to_string(),
                    estimate: estimate.map(xyd),
                    truth: xyd(&pose),
                    error_m: estimate.map(|p| p.planar_distance(&pose)),
                    yaw_error_deg: estimate.map(|p| p.yaw_error(&pose).to_degrees()),
                });
            }
            seen = events.len();
        } else if let Some(p) = &a.probe {
            p.drain();
        }
        let (p, blocked) = env.step_state(action)?;
        pose = p;
        ok = !blocked;
        r.blocked += u32::from(blocked);
        r.actions.push(action);
        r.trajectory.push(xyd(&pose));
        let n = t + 1;
        let here = at_goal(env, &pose);
        if d.reached.is_none() && here {
            d.reached = Some(n);
        }
        if d.stop.is_none() && a.agent.declares_arrival() {
            d.stop = Some(n);
            d.stop_at_goal = here;
        }
        // IG-Net: the paper's episode ends on arrival; the run goes on until the agent also
        // declares arrival (success with stop). Rosano: the episode ends at the goal state.
        let done = match st.protocol {
            Protocol::Ignet => d.reached.is_some() && d.stop.is_some(),
            Protocol::Rosano => d.reached.is_some(),
        };
        if done {
            break;
        }
    }
    Ok(())
}

/// Run one agent on one episode and score it.
pub fn run_episode(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings) -> EpisodeResult {
    let t0 = Instant::now();
    let mut r = EpisodeResult {
        episode_id: ep.episode_id.clone(),
        agent: a.spec.clone(),
        difficulty: ep.info.difficulty,
        outcome: EpisodeOutcome {
            success: false,
            success_stop: false,
            steps: 0,
            path_length_m: 0.0,
            euclidean_distance: ep.info.euclidean_distance,
            geodesic_distance: ep.info.geodesic_distance,
            min_distance: ep.info.euclidean_distance,
        },
        episode_steps: 0,
        reached_step: None,
        stop_step: None,
        replans: Vec::new(),
        goal_loc_error_m: None,
        trajectory: Vec::new(),
        actions: Vec::new(),
        blocked: 0,
        error: None,
        wall_ms: 0.0,
    };
    let mut d = Drive { reached: None, stop: None, stop_at_goal: false };
    if let Err(e) = drive(env, a, ep, start, goal, st, &mut r, &mut d) {
        r.error = Some(format!("{e:#}"));
    }
    let executed = r.actions.len() as u32;
    let end = d.reached.unwrap_or(executed);
    let goal_xy = Pose::new(ep.goals[0].position[0], ep.goals[0].position[1], 0.0, 0.0);
    let prefix = &r.trajectory[..r.trajectory.len().min(end as usize + 1)];
    let pose = |p: &[f64; 3]| Pose::new(p[0], p[1], 0.0, 0.0);
    r.outcome.path_length_m = prefix.windows(2).map(|w| pose(&w[0]).planar_distance(&pose(&w[1]))).sum();
    r.outcome.min_distance = prefix.iter().map(|p| pose(p).planar_distance(&goal_xy)).fold(ep.info.euclidean_distance, f64::min);
    r.outcome.steps = end;
    r.outcome.success = match st.protocol {
        Protocol::Ignet => d.reached.is_some(),
        Protocol::Rosano => d.reached.is_some_and(|s| s <= st.success_steps),
    };
    r.outcome.success_stop = d.stop_at_goal && d.stop.is_some_and(|s| s <= st.max_steps) && r.outcome.success;
    r.episode_steps = end;
    r.reached_step = d.reached;
    r.stop_step = d.stop;
    r.wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    r
}

/// What a run needs beyond the prepared environment.
#[derive(Debug, Clone)]
pub struct NavConfig {
    pub settings: NavSettings,
    pub agents: Vec<String>,
    /// Replay this episode set instead of sampling one.
    pub episodes_file: Option<PathBuf>,
    pub model: String,
    pub progress: bool,
}

/// Throughput and localization figures of one agent over the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentTiming {
    pub agent: String,
    pub episodes: usize,
    pub steps: u64,
    pub wall_s: f64,
    pub episodes_per_s: f64,
    /// Localizer calls answered by the memo / run (None for agents that do not localize).
    pub memo: Option<MemoStats>,
}

/// A finished run: the episode set, every episode x agent result (agent-major, episodes in set
/// order) and the figures of the run.
#[derive(Debug, Clone, Serialize)]
pub struct NavRun {
    pub settings: NavSettings,
    pub env_spec: String,
    pub export_dir: String,
    pub index_dir: Option<String>,
    /// "sampled (seed S)" or the replayed file.
    pub episodes_source: String,
    pub set: EpisodeSet,
    pub agents: Vec<String>,
    pub results: Vec<EpisodeResult>,
    pub timing: Vec<AgentTiming>,
    /// The shared localizer memo over all LB agents.
    pub memo: Option<MemoStats>,
    pub sampling_s: f64,
    pub notes: Vec<String>,
    /// One line per agent: what it uses (map, database, data, ground truth).
    pub descriptions: Vec<super::provenance::AgentDescription>,
    /// How much of the episodes the learned agents' training data holds (IG-Net protocol).
    pub overlap: Option<super::provenance::TrainingOverlap>,
}

/// Run every agent of `cfg` on the same episodes of the prepared environment.
pub fn run(env: &PreparedEnv, cfg: &NavConfig) -> Result<NavRun, EvalError> {
    let mut settings = cfg.settings.clone();
    settings.validate()?;
    let mut grid = GridEnv::open(&env.export_dir).map_err(|e| EvalError::BadEnv(format!("{}: {e}", env.spec)))?;
    let export = grid.export().clone();
    // A replayed set brings its own protocol settings (the file is the protocol's record).
    let loaded = match &cfg.episodes_file {
        Some(f) => {
            let set = EpisodeSet::load(f)?;
            if set.protocol != settings.protocol.as_str() {
                return Err(EvalError::EpisodeFile {
                    path: f.display().to_string(),
                    message: format!("protocol '{}', but --protocol {}", set.protocol, settings.protocol.as_str()),
                });
            }
            settings.max_steps = set.max_steps;
            settings.seed = set.seed;
            if let Some(e) = set.bin_edges_m {
                settings.bin_edges_m = e;
            }
            if let Some(r) = set.episodes.first().map(|e| e.goals[0].radius) {
                if settings.protocol == Protocol::Ignet {
                    settings.success_radius = r;
                }
            }
            Some((set, f.display().to_string()))
        }
        None => None,
    };
    // Agents first: a bad spec fails before any sampling.
    let mut cx = AgentContext::new(&export, &settings, env, &cfg.model, cfg.progress);
    let mut agents = cfg.agents.iter().map(|s| build_agent(s, &mut cx)).collect::<Result<Vec<_>, _>>()?;
    let t0 = Instant::now();
    let (set, source) = match loaded {
        Some(x) => x,
        None => {
            let g = cx.true_graph()?;
            (sample_episodes(&export, &g, &settings, &env.scene_id)?, format!("sampled (seed {})", settings.seed))
        }
    };
    let resolved = set.episodes.iter().map(|e| resolve(e, &export, &source)).collect::<Result<Vec<_>, _>>()?;
    let sampling_s = t0.elapsed().as_secs_f64();
    let pb = crate::util::progress((set.episodes.len() * agents.len()) as u64, "episodes");
    if !cfg.progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut results = Vec::with_capacity(set.episodes.len() * agents.len());
    let mut timing = Vec::new();
    for a in agents.iter_mut() {
        pb.set_message(a.spec.clone());
        let t = Instant::now();
        let first = results.len();
        for (ep, &(s, g)) in set.episodes.iter().zip(&resolved) {
            results.push(run_episode(&mut grid, a, ep, s, g, &settings));
            pb.inc(1);
        }
        let wall_s = t.elapsed().as_secs_f64();
        let steps = results[first..].iter().map(|r| r.actions.len() as u64).sum();
        timing.push(AgentTiming {
            agent: a.spec.clone(),
            episodes: set.episodes.len(),
            steps,
            wall_s,
            episodes_per_s: set.episodes.len() as f64 / wall_s.max(1e-9),
            memo: a.probe.as_ref().map(|p| p.stats()),
        });
    }
    pb.finish_and_clear();
    let memo = cx.localizer.as_ref().map(|m| m.stats());
    let mut notes = env.notes.clone();
    notes.extend(cx.notes.drain(..));
    Ok(NavRun {
        settings: settings.clone(),
        env_spec: env.spec.clone(),
        export_dir: env.export_dir.display().to_string(),
        index_dir: cx.localizer.as_ref().and(env.index.as_ref()).map(|(d, _)| d.display().to_string()),
        episodes_source: source,
        set,
        agents: cfg.agents.clone(),
        results,
        timing,
        memo,
        sampling_s,
        notes,
        descriptions: Vec::new(),
        overlap: None,
    })
}
