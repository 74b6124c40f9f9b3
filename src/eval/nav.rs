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

use super::episodes::{sample_ignet_held_out, sample_rosano, Candidate, Difficulty, Episode, EpisodeSet, IgnetSampling, RosanoSampling};
use super::metrics::EpisodeOutcome;
use super::prepare::{ensure_index, ensure_index_of, PreparedEnv};
use super::provenance::{AgentDescription, OverlapBin, TrainingOverlap};
use super::EvalError;
use crate::agents::{hypotheses_of, image_fingerprint, Agent, Goal, Hypothesis, LbAgent, LbConfig, OracleAgent, Percept, PoseSource, PrivilegedAgent, RandomAgent};
use crate::dataset::export::ExportDir;
use crate::env::GridEnv;
use crate::env::Env;
use crate::geometry::{Action, Pose};
use crate::localize::{Estimator, Localizer, Match, PoseEstimate};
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

/// The localizer of a run, memoized per image fingerprint: it keeps the ranked matches of each
/// image (one forward pass and one search), from which every agent's estimator makes its pose.
/// `GridEnv` shows one image per state, so a revisited state, or the same state seen by another
/// agent, costs nothing; the answers are identical to calling the localizer every time.
pub struct MemoSource {
    localizer: Localizer,
    cache: Mutex<HashMap<u64, Arc<[Match]>>>,
    /// Descriptors by image fingerprint (views compared with the goal image).
    descriptors: Mutex<HashMap<u64, Arc<[f32]>>>,
    /// Refined estimates (the costly estimator) by image fingerprint.
    refined: Mutex<HashMap<u64, PoseEstimate>>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl MemoSource {
    pub fn new(localizer: Localizer) -> Self {
        MemoSource {
            localizer,
            cache: Mutex::new(HashMap::new()),
            descriptors: Mutex::new(HashMap::new()),
            refined: Mutex::new(HashMap::new()),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }
    /// The `refine` estimator is available (the database has depth).
    pub fn can_refine(&self) -> bool {
        self.localizer.refiner.is_some()
    }
    /// The ranked matches of `image` and whether they came from the memo.
    pub fn matches_memo(&self, image: &RgbImage) -> anyhow::Result<(Arc<[Match]>, bool)> {
        let key = image_fingerprint(image);
        if let Some(m) = self.cache.lock().expect("memo").get(&key) {
            self.hits.fetch_add(1, Ordering::Relaxed);
            return Ok((m.clone(), true));
        }
        // Errors are not memoized: the next call tries again.
        let d = self.descriptor(image)?;
        let m: Arc<[Match]> = self.localizer.matches(&d, self.localizer.k, self.localizer.mode)?.into();
        if m.is_empty() {
            anyhow::bail!("the localizer returned no match");
        }
        self.cache.lock().expect("memo").insert(key, m.clone());
        self.misses.fetch_add(1, Ordering::Relaxed);
        Ok((m, false))
    }
    /// The descriptor of `image` (memoized).
    pub fn descriptor(&self, image: &RgbImage) -> anyhow::Result<Arc<[f32]>> {
        let key = image_fingerprint(image);
        if let Some(d) = self.descriptors.lock().expect("memo").get(&key) {
            return Ok(d.clone());
        }
        let d: Arc<[f32]> = self.localizer.embed(std::slice::from_ref(image))?.remove(0).into();
        self.descriptors.lock().expect("memo").insert(key, d.clone());
        Ok(d)
    }
    /// The estimate of `estimator` from memoized matches (refined estimates memoized too).
    pub fn estimate(&self, image: &RgbImage, estimator: Estimator) -> anyhow::Result<(PoseEstimate, bool)> {
        let (m, hit) = self.matches_memo(image)?;
        if estimator != Estimator::Refine {
            return Ok((self.localizer.estimate_matches(Some(image), m.to_vec(), estimator)?, hit));
        }
        let key = image_fingerprint(image);
        if let Some(e) = self.refined.lock().expect("memo").get(&key) {
            return Ok((e.clone(), hit));
        }
        let e = self.localizer.estimate_matches(Some(image), m.to_vec(), estimator)?;
        self.refined.lock().expect("memo").insert(key, e.clone());
        Ok((e, hit))
    }
    pub fn stats(&self) -> MemoStats {
        MemoStats::new(self.hits.load(Ordering::Relaxed), self.misses.load(Ordering::Relaxed))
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
/// per-agent memo counters. The harness reads it to score the estimates; the agent never does.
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

/// A localizing agent's pose source: the run's memoized localizer with the agent's estimator,
/// recording every answer for the report.
struct ProbedSource {
    memo: Arc<MemoSource>,
    estimator: Estimator,
    probe: Arc<LocProbe>,
}

impl ProbedSource {
    fn answer(&self, image: &RgbImage) -> anyhow::Result<PoseEstimate> {
        let (e, hit) = self.memo.estimate(image, self.estimator)?;
        let c = if hit { &self.probe.hits } else { &self.probe.misses };
        c.fetch_add(1, Ordering::Relaxed);
        // The estimate is what the report scores against the true pose.
        self.probe.log.lock().expect("probe").push(e.pose);
        Ok(e)
    }
}

impl PoseSource for ProbedSource {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        Ok(self.answer(image)?.pose)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        Ok(hypotheses_of(&self.answer(image)?))
    }
    fn view_similarity(&self, a: &RgbImage, b: &RgbImage) -> anyhow::Result<Option<f64>> {
        Ok(Some(crate::agents::cosine(&self.memo.descriptor(a)?, &self.memo.descriptor(b)?)))
    }
}

/// How the harness drives an agent: a robot agent gets percepts only; a privileged reference
/// (the oracle) gets the true pose. The split is the type-level guarantee that no robot agent
/// reads the ground truth.
pub enum Driven {
    Robot(Box<dyn Agent>),
    Privileged(Box<dyn PrivilegedAgent>),
}

impl Driven {
    fn declares_arrival(&self) -> bool {
        match self {
            Driven::Robot(a) => a.declares_arrival(),
            Driven::Privileged(a) => a.declares_arrival(),
        }
    }
    fn replans(&self) -> &[crate::plan::ReplanEvent] {
        match self {
            Driven::Robot(a) => a.replans(),
            Driven::Privileged(_) => &[],
        }
    }
}

/// An agent of the run: its spec (the report's row name), the agent, its one-line description,
/// and its localization probe when it localizes.
pub struct NavAgent {
    pub spec: String,
    pub agent: Driven,
    pub description: AgentDescription,
    pub probe: Option<Arc<LocProbe>>,
}

impl NavAgent {
    fn robot(spec: &str, agent: impl Agent + 'static, uses: &str) -> NavAgent {
        NavAgent { spec: spec.to_string(), agent: Driven::Robot(Box::new(agent)), description: describe(spec, uses, None, false), probe: None }
    }
}

fn describe(spec: &str, uses: &str, estimator: Option<Estimator>, privileged: bool) -> AgentDescription {
    AgentDescription { agent: spec.to_string(), uses: uses.to_string(), estimator: estimator.map(|e| e.as_str().to_string()), privileged }
}

/// Which localization database an LB agent localizes against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Database {
    /// The export's `loc/` set (random walks at 1 image/m2).
    Loc,
    /// IG-Net's training data only: the offline position samples and trajectory frames.
    Offline,
}

/// The resources agents are built from, loaded on first use (a run of `oracle,random` needs
/// neither the index nor the feature extractor).
pub struct AgentContext<'a> {
    pub export: &'a ExportDir,
    pub settings: &'a NavSettings,
    env: &'a PreparedEnv,
    model: String,
    progress: bool,
    localizers: HashMap<&'static str, Arc<MemoSource>>,
    true_graph: Option<Arc<NavGraph>>,
    pub notes: Vec<String>,
}

impl<'a> AgentContext<'a> {
    pub fn new(export: &'a ExportDir, settings: &'a NavSettings, env: &'a PreparedEnv, model: &str, progress: bool) -> Self {
        AgentContext { export, settings, env, model: model.to_string(), progress, localizers: HashMap::new(), true_graph: None, notes: Vec::new() }
    }

    /// The memoized Lite0 (or `--model`) localizer over a database, shared by every LB agent
    /// of the run that uses it: the export's `loc/` index, or the index of IG-Net's offline
    /// images (built beside it on first use, `<index>-offline`).
    fn localizer(&mut self, db: Database) -> Result<Arc<MemoSource>, EvalError> {
        let name = match db {
            Database::Loc => "loc",
            Database::Offline => "offline",
        };
        if let Some(l) = self.localizers.get(name) {
            return Ok(l.clone());
        }
        let (dir, user) = self.env.index.clone().ok_or_else(|| EvalError::BadEnv(format!("{}: no index location", self.env.spec)))?;
        let dir = match db {
            Database::Loc => {
                ensure_index(self.export, &dir, &self.model, user, self.progress, &mut self.notes)?;
                dir
            }
            Database::Offline => {
                let mut d = dir.into_os_string();
                d.push("-offline");
                let d = PathBuf::from(d);
                let set = self.export.offline_database().map_err(|e| EvalError::BadEnv(format!("{}: {e}", self.export.root.display())))?;
                ensure_index_of(&set, &d, &self.model, false, self.progress, &mut self.notes)?;
                d
            }
        };
        let index = crate::index::PlaceIndex::load(&dir)?;
        let extractor = crate::features::load(&self.model, None)?;
        let mut loc = Localizer::new(index, extractor)?;
        // The refine estimator needs the database's depth; without it, agents asking for it are refused.
        match crate::localize::refine::Refiner::open(&loc.index, None, crate::localize::refine::RefineParams::default()) {
            Ok(r) => loc = loc.with_refiner(r),
            Err(e) => self.notes.push(format!("{name} database: no refine estimator ({e})")),
        }
        let l = Arc::new(MemoSource::new(loc));
        self.localizers.insert(name, l.clone());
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

    fn lb(&mut self, spec: &str, graph: NavGraph, base: LbConfig, db: Database, estimator: Estimator, uses: &str) -> Result<NavAgent, EvalError> {
        let probe = Arc::new(LocProbe::default());
        let memo = self.localizer(db)?;
        if estimator == Estimator::Refine && !memo.can_refine() {
            return Err(EvalError::BadAgent { spec: spec.into(), message: "the refine estimator needs a localization database with depth".into() });
        }
        let source = ProbedSource { memo, estimator, probe: probe.clone() };
        // The LB's escape moves draw from their own stream: with the walker's seed an LB without
        // a plan would replay the random walker's moves exactly (correlated rows).
        let tag = u64::from_str_radix(&crate::util::sha256_bytes(spec.as_bytes())[..16], 16).expect("sha256 is hex");
        let seed = self.settings.seed ^ tag;
        let cfg = LbConfig { actions: self.settings.protocol.actions().to_vec(), seed, ..base };
        let agent = LbAgent::new(Arc::new(graph), source, cfg).with_name(spec);
        Ok(NavAgent { spec: spec.to_string(), agent: Driven::Robot(Box::new(agent)), description: describe(spec, uses, Some(estimator), false), probe: Some(probe) })
    }
}

const USES_LB: &str = "Rosano et al.'s LB as printed: the nearest neighbour's pose (top-1) in the export's localization database (loc/), Dijkstra on the graph of the static map, re-plan every 5 steps, after a blocked move or on a loop";
const USES_LB_MARKOV: &str = "our LB: the printed LB plus a Markov belief over the graph states, the goal image's top-10 as goal candidates, an arrival checked against the goal image with its own camera, edges learned blocked, random escapes; static map + loc/ database";
const USES_LB_OFFLINE: &str = "the printed LB given only IG-Net's training data: graph of the offline trajectories and position samples, database of those same images and poses (no static map, no loc/)";
const USES_LB_MARKOV_OFFLINE: &str = "lb-markov given only IG-Net's training data (offline graph and offline database, no static map, no loc/)";
const USES_IGNET: &str = "IG-Net trained offline on the export's expert trajectories and position samples (offline/), with the auxiliary losses; sees only its views and the goal image";
const USES_IGNET_NOAUX: &str = "IG-Net without the auxiliary losses, same data";
const USES_ORACLE: &str = "plans on the true transition graph from the true state at every step (ground truth: a reference, not a competitor)";
const USES_RANDOM: &str = "uniformly random actions of the protocol, seeded per episode";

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
    // The LB kinds take an estimator as their argument (`lb-markov:refine`); the defaults are
    // the printed LB's top-1 and, for ours, the consensus of the top-k.
    let estimator = |default: Estimator| -> Result<Estimator, EvalError> {
        match arg {
            None => Ok(default),
            Some(a) => a.parse::<Estimator>().map_err(|_| EvalError::BadAgent { spec: spec.into(), message: format!("estimator '{a}': expected top1, consensus or refine") }),
        }
    };
    match kind {
        "lb" => {
            let e = estimator(Estimator::Top1)?;
            let g = cx.static_map_graph()?;
            cx.lb(spec, g, LbConfig::printed(), Database::Loc, e, USES_LB)
        }
        "lb-markov" => {
            let e = estimator(Estimator::Consensus)?;
            let g = cx.static_map_graph()?;
            cx.lb(spec, g, LbConfig::markov(), Database::Loc, e, USES_LB_MARKOV)
        }
        "lb-offline" => {
            let e = estimator(Estimator::Top1)?;
            let g = from_export_offline(cx.export)?;
            cx.lb(spec, g, LbConfig::printed(), Database::Offline, e, USES_LB_OFFLINE)
        }
        "lb-markov-offline" => {
            let e = estimator(Estimator::Consensus)?;
            let g = from_export_offline(cx.export)?;
            cx.lb(spec, g, LbConfig::markov(), Database::Offline, e, USES_LB_MARKOV_OFFLINE)
        }
        "lb-rosano" => Err(EvalError::BadAgent { spec: spec.into(), message: "no longer an agent: `lb` is now Rosano et al.'s LB as printed, and `lb-markov` the LB with our additions".into() }),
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
            let uses = if kind == "ignet" { USES_IGNET } else { USES_IGNET_NOAUX };
            Ok(NavAgent::robot(spec, agent, &format!("{uses} (checkpoint {})", path.display())))
        }
        "oracle" => {
            no_argument(spec, arg)?;
            let agent = OracleAgent::new(cx.true_graph()?);
            Ok(NavAgent { spec: spec.into(), agent: Driven::Privileged(Box::new(agent)), description: describe(spec, USES_ORACLE, None, true), probe: None })
        }
        "random" => no_argument(spec, arg).map(|_| NavAgent::robot(spec, RandomAgent::new(cx.settings.protocol.actions(), cx.settings.seed), USES_RANDOM)),
        _ => Err(EvalError::BadAgent {
            spec: spec.into(),
            message: "unknown agent kind: expected lb, lb-markov, lb-offline, lb-markov-offline, oracle, random, ignet[:PATH] or ignet-noaux[:PATH]".into(),
        }),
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

/// The oracle's walk from `start` toward `goal` on the true graph: the steps until within
/// `radius` (planar) of the goal, `None` if unreachable.
fn oracle_steps(graph: &NavGraph, tree: &GoalTree, start: StateId, goal: &Pose, radius: f64) -> Option<u32> {
    let plan = tree.path_from(graph, start).ok()?;
    plan.states.iter().position(|&s| graph.state(s).pose.planar_distance(goal) <= radius).map(|s| s as u32)
}

/// habitat-lab's DistanceToGoal at reset: the geodesic distance in metres from `start` to the
/// nearest state inside the success region (planar distance to `goal` at most `radius`).
pub fn geodesic_to_region(graph: &NavGraph, start: StateId, goal: &Pose, radius: f64) -> Option<f64> {
    let cost = crate::plan::distances_from(graph, start).ok()?;
    let nearest = (0..graph.state_count())
        .filter(|&s| cost[s].is_finite() && graph.state(s as StateId).pose.planar_distance(goal) <= radius)
        .min_by(|&a, &b| cost[a].total_cmp(&cost[b]))?;
    crate::plan::shortest_path(graph, start, nearest as StateId).ok().map(|p| p.length_m)
}

/// What the learned agents' training data covers: the export's offline trajectories (their
/// states are grid states, rendered as the grid views are) and position samples (continuous
/// poses: they count for their cell only).
pub struct TrainingCoverage {
    /// Grid states on a training trajectory.
    states: std::collections::HashSet<usize>,
    /// Cells of the trajectories and of the position samples.
    cells: std::collections::HashSet<crate::geometry::Cell>,
    /// Per cell, the trajectories passing through it (sorted, deduplicated).
    cell_trajectories: HashMap<crate::geometry::Cell, Vec<u32>>,
}

impl TrainingCoverage {
    /// `None` when the export has no offline data.
    pub fn of(export: &ExportDir) -> Result<Option<Self>, EvalError> {
        if !export.root.join("offline").join("trajectories.csv").is_file() {
            return Ok(None);
        }
        let bad = |e: crate::dataset::export::ExportError| EvalError::BadEnv(format!("{}: {e}", export.root.display()));
        let mut c = TrainingCoverage { states: Default::default(), cells: Default::default(), cell_trajectories: HashMap::new() };
        for t in export.trajectories().map_err(bad)? {
            for st in &t.steps {
                c.states.insert(st.state);
                let cell = export.states[st.state].cell;
                c.cells.insert(cell);
                let v = c.cell_trajectories.entry(cell).or_default();
                if v.last() != Some(&(t.id as u32)) {
                    v.push(t.id as u32);
                }
            }
        }
        if let Ok(set) = export.positions_set() {
            let f = export.frame();
            c.cells.extend(set.entries.iter().map(|e| f.world_to_cell(e.pose.x, e.pose.y)));
        }
        Ok(Some(c))
    }

    /// True when one training trajectory passes through both states' cells.
    pub fn on_one_trajectory(&self, export: &ExportDir, a: usize, b: usize) -> bool {
        let (Some(ta), Some(tb)) = (self.cell_trajectories.get(&export.states[a].cell), self.cell_trajectories.get(&export.states[b].cell)) else {
            return false;
        };
        ta.iter().any(|t| tb.binary_search(t).is_ok())
    }

    /// The per-bin overlap counts of an episode set.
    pub fn overlap(&self, export: &ExportDir, set: &EpisodeSet, resolved: &[(usize, usize)], excluded_pairs: usize, rule: &str) -> TrainingOverlap {
        let mut bins: Vec<OverlapBin> = Vec::new();
        for (ep, &(s, g)) in set.episodes.iter().zip(resolved) {
            let name = ep.info.difficulty.map_or("all", |d| d.as_str()).to_string();
            let i = match bins.iter().position(|b| b.bin == name) {
                Some(i) => i,
                None => {
                    bins.push(OverlapBin { bin: name, episodes: 0, start_states_in_training: 0, goal_states_in_training: 0, start_cells_in_training: 0, goal_cells_in_training: 0 });
                    bins.len() - 1
                }
            };
            let b = &mut bins[i];
            b.episodes += 1;
            b.start_states_in_training += usize::from(self.states.contains(&s));
            b.goal_states_in_training += usize::from(self.states.contains(&g));
            b.start_cells_in_training += usize::from(self.cells.contains(&export.states[s].cell));
            b.goal_cells_in_training += usize::from(self.cells.contains(&export.states[g].cell));
        }
        TrainingOverlap { rule: rule.to_string(), excluded_pairs, per_bin: bins }
    }
}

/// The held-out rule of IG-Net-protocol episode sets.
pub const HELD_OUT_RULE: &str = "same map, new tasks: a start-goal pair is refused when one training trajectory passes through both the start cell and the goal cell";

/// Sample the protocol's episodes on the export (goal images = the goal states' grid renders).
/// IG-Net-protocol sets are held out from the export's training trajectories
/// ([`HELD_OUT_RULE`] over `coverage`, the export's [`TrainingCoverage`]); the returned count
/// is the pairs that rule refused.
pub fn sample_episodes(
    export: &ExportDir,
    graph: &NavGraph,
    settings: &NavSettings,
    scene_id: &str,
    coverage: Option<&TrainingCoverage>,
) -> Result<(EpisodeSet, usize), EvalError> {
    let candidates: Vec<Candidate> = export.states.iter().map(|s| Candidate { state: s.id as u32, pose: s.pose }).collect();
    let excluded = std::cell::Cell::new(0usize);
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
            let held_out = |a: &Candidate, b: &Candidate| {
                let on = coverage.is_some_and(|c| c.on_one_trajectory(export, a.state as usize, b.state as usize));
                excluded.set(excluded.get() + usize::from(on));
                !on
            };
            sample_ignet_held_out(&candidates, &s, held_out, |a, b| {
                let tree = GoalTree::build(graph, b.state).ok()?;
                let steps = oracle_steps(graph, &tree, a.state, &b.pose, settings.success_radius)?;
                Some((steps, geodesic_to_region(graph, a.state, &b.pose, settings.success_radius)?))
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
    Ok((set, excluded.get()))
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
    /// The record of an episode before its first step: nothing executed, `outcome` as given.
    pub fn unstarted(episode_id: &str, agent: &str, difficulty: Option<Difficulty>, outcome: EpisodeOutcome) -> Self {
        EpisodeResult {
            episode_id: episode_id.to_string(),
            agent: agent.to_string(),
            difficulty,
            outcome,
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
        }
    }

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

/// When the harness ends an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndRule {
    /// As the protocol says (IG-Net: once the agent is within the radius and has declared
    /// arrival; Rosano: at the goal state), or at the step limit.
    Protocol,
    /// Only at the step limit: a harness that never ends an episode early. An agent must act
    /// the same under both (it is told nothing of the success test); the tests check it.
    StepLimit,
}

/// Run one agent on one episode (the loop of both protocols).
#[allow(clippy::too_many_arguments)]
fn drive(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings, end: EndRule, r: &mut EpisodeResult, d: &mut Drive) -> anyhow::Result<()> {
    let goal_step = env.reset_state(goal)?;
    let goal_pose = goal_step.pose;
    let goal_xy = Pose::new(ep.goals[0].position[0], ep.goals[0].position[1], 0.0, 0.0);
    let radius = ep.goals[0].radius;
    if let Some(p) = &a.probe {
        p.drain();
    }
    // The goal as the protocol gives it: IG-Net a goal image only; Rosano et al. a target state.
    let state_pose = (st.protocol == Protocol::Rosano).then_some(goal_pose);
    match &mut a.agent {
        Driven::Robot(agent) => agent.reset(&Goal { image: &goal_step.observation, state_pose })?,
        Driven::Privileged(agent) => agent.reset(goal_pose)?,
    }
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
        let action = match &mut a.agent {
            Driven::Robot(agent) => agent.act(&Percept { image: env.observation(), moved: ok })?,
            Driven::Privileged(agent) => agent.act(pose)?,
        };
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
        if done && end == EndRule::Protocol {
            break;
        }
    }
    Ok(())
}

/// Run one agent on one episode and score it.
pub fn run_episode(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings) -> EpisodeResult {
    run_episode_with(env, a, ep, start, goal, st, EndRule::Protocol)
}

/// `run_episode` with a chosen end rule (`EndRule::StepLimit` runs every episode to the step
/// limit; its scores then count the first arrival and the first stop as usual).
pub fn run_episode_with(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings, end: EndRule) -> EpisodeResult {
    let t0 = Instant::now();
    let outcome = EpisodeOutcome {
        success: false,
        success_stop: false,
        steps: 0,
        path_length_m: 0.0,
        euclidean_distance: ep.info.euclidean_distance,
        geodesic_distance: ep.info.geodesic_distance,
        min_distance: ep.info.euclidean_distance,
    };
    let mut r = EpisodeResult::unstarted(&ep.episode_id, &a.spec, ep.info.difficulty, outcome);
    let mut d = Drive { reached: None, stop: None, stop_at_goal: false };
    if let Err(e) = drive(env, a, ep, start, goal, st, end, &mut r, &mut d) {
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
    // Read once: the sampler's held-out rule and the report's overlap counts both use it.
    let coverage = TrainingCoverage::of(&export)?;
    let (set, source, excluded) = match loaded {
        Some((set, f)) => (set, f, None),
        None => {
            let g = cx.true_graph()?;
            let (set, excluded) = sample_episodes(&export, &g, &settings, &env.scene_id, coverage.as_ref())?;
            (set, format!("sampled (seed {})", settings.seed), Some(excluded))
        }
    };
    let resolved = set.episodes.iter().map(|e| resolve(e, &export, &source)).collect::<Result<Vec<_>, _>>()?;
    let overlap = match (settings.protocol, coverage) {
        (Protocol::Ignet, Some(c)) => {
            // A replayed file was sampled elsewhere: the refusals are not known, the overlap is.
            let rule = match excluded {
                Some(_) => HELD_OUT_RULE.to_string(),
                None => format!("replayed from {source} (the rule of the sampler that wrote it applies)"),
            };
            Some(c.overlap(&export, &set, &resolved, excluded.unwrap_or(0), &rule))
        }
        _ => None,
    };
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
    let memo = (!cx.localizers.is_empty()).then(|| {
        let (h, m) = cx.localizers.values().map(|l| l.stats()).fold((0, 0), |(h, m), s| (h + s.hits, m + s.misses));
        MemoStats::new(h, m)
    });
    let descriptions = agents.iter().map(|a| a.description.clone()).collect();
    let mut notes = env.notes.clone();
    notes.extend(cx.notes.drain(..));
    Ok(NavRun {
        settings: settings.clone(),
        env_spec: env.spec.clone(),
        export_dir: env.export_dir.display().to_string(),
        index_dir: cx.localizers.get("loc").and(env.index.as_ref()).map(|(d, _)| d.display().to_string()),
        episodes_source: source,
        set,
        agents: cfg.agents.clone(),
        results,
        timing,
        memo,
        sampling_s,
        notes,
        descriptions,
        overlap,
    })
}
