//! The agent roster: `--agents` specs -> agents, each with the description of what it uses.

use crate::ignet::Ablation;
use crate::eval::prepare::{ensure_index, ensure_index_of, PreparedEnv};
use crate::eval::provenance::AgentDescription;
use crate::eval::EvalError;
use crate::agents::{Agent, LbAgent, LbConfig, OracleAgent, PrivilegedAgent, RandomAgent};
use crate::dataset::export::ExportDir;
use crate::geometry::Action;
use crate::localize::{Estimator, Localizer};
use crate::map::{from_export, from_export_offline, from_static_map, MapGraphOptions, NavGraph, StaticMap};
use super::memo::{LocProbe, MemoSource, ProbedSource};
use super::settings::NavSettings;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

/// How the harness drives an agent: a robot agent gets percepts only; a privileged reference
/// (the oracle) gets the true pose. The split is the type-level guarantee that no robot agent
/// reads the ground truth. `Send`: a run's workers each drive their own agents.
pub enum Driven {
    Robot(Box<dyn Agent + Send>),
    Privileged(Box<dyn PrivilegedAgent + Send>),
}

impl Driven {
    pub(super) fn declares_arrival(&self) -> bool {
        match self {
            Driven::Robot(a) => a.declares_arrival(),
            Driven::Privileged(a) => a.declares_arrival(),
        }
    }
    pub(super) fn replans(&self) -> &[crate::plan::ReplanEvent] {
        match self {
            Driven::Robot(a) => a.replans(),
            Driven::Privileged(_) => &[],
        }
    }
    /// See [`Agent::number_next_episode`] (the oracle draws no random numbers).
    pub(super) fn number_next_episode(&mut self, n: u64) {
        if let Driven::Robot(a) = self {
            a.number_next_episode(n);
        }
    }
}

/// An agent of the run: its spec (the report's row name), the agent, its one-line description,
/// its localization probe when it localizes, and the checkpoint it was loaded from (a resumed
/// run checks that it is still the same file).
pub struct NavAgent {
    pub spec: String,
    pub agent: Driven,
    pub description: AgentDescription,
    pub probe: Option<Arc<LocProbe>>,
    pub checkpoint: Option<PathBuf>,
}

impl NavAgent {
    fn robot(spec: &str, agent: impl Agent + Send + 'static, uses: &str) -> NavAgent {
        NavAgent { spec: spec.to_string(), agent: Driven::Robot(Box::new(agent)), description: describe(spec, uses, None, false), probe: None, checkpoint: None }
    }
    fn from_checkpoint(mut self, path: &std::path::Path) -> NavAgent {
        self.checkpoint = Some(path.to_path_buf());
        self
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
    pub(super) localizers: HashMap<&'static str, Arc<MemoSource>>,
    /// The index directory behind each localizer (a resumed run checks that it is unchanged).
    pub(super) index_dirs: std::collections::BTreeMap<&'static str, PathBuf>,
    true_graph: Option<Arc<NavGraph>>,
    /// VGM checkpoints loaded so far, with the `th` tuned for each (shared by the four variants).
    vgm: HashMap<PathBuf, VgmLoaded>,
    /// One memoized model per extractor name, shared by every agent of the run that embeds
    /// with it (the LB localizers, IG-Net, VGM): one forward pass per distinct image.
    encoders: HashMap<String, crate::features::Memoized>,
    pub notes: Vec<String>,
}

struct VgmLoaded {
    policy: Arc<crate::vgm::VgmPolicy>,
    encoder: Arc<dyn crate::features::FeatureExtractor>,
    tuned: Option<crate::vgm::tune::TuneResult>,
    memo: crate::vgm::agent::EmbeddingMemo,
}

impl<'a> AgentContext<'a> {
    pub fn new(export: &'a ExportDir, settings: &'a NavSettings, env: &'a PreparedEnv, model: &str, progress: bool) -> Self {
        AgentContext { export, settings, env, model: model.to_string(), progress, localizers: HashMap::new(), index_dirs: Default::default(), true_graph: None, vgm: HashMap::new(), encoders: HashMap::new(), notes: Vec::new() }
    }

    /// The run's memoized model `name` with its default weights (loaded on first use).
    fn encoder(&mut self, name: &str) -> Result<crate::features::Memoized, crate::features::FeatureError> {
        if let Some(e) = self.encoders.get(name) {
            return Ok(e.clone());
        }
        let e = crate::features::Memoized::new(crate::features::load(name, None)?);
        self.encoders.insert(name.to_string(), e.clone());
        Ok(e)
    }

    /// Forward passes the run's shared models made and answers they gave from memory, over all
    /// models: (hits, forward passes).
    pub fn encoder_counts(&self) -> (u64, u64) {
        self.encoders.values().map(|e| e.counts()).fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1))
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
        // The refine estimator needs the database's depth; without it, agents asking for it are refused.
        let index = crate::index::PlaceIndex::load(&dir)?;
        let encoder = self.encoder(&index.meta.model.name)?;
        let loc = Localizer::from_parts(index, encoder.boxed(), &crate::localize::OpenOptions::default())?;
        if let Some(why) = &loc.refine_unavailable {
            self.notes.push(format!("{name} database: no refine estimator ({why})"));
        }
        let l = Arc::new(MemoSource::new(loc));
        self.localizers.insert(name, l.clone());
        self.index_dirs.insert(name, dir);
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

    /// An LB agent; `estimator` None = the best measured for our agents on its database:
    /// `refine` where the database has depth, else `consensus` (the estimators-in-the-loop runs
    /// in docs/measurements.md: highest SR and SR-stop in every bin, though no difference among
    /// them was significant).
    fn lb(&mut self, spec: &str, graph: NavGraph, base: LbConfig, db: Database, estimator: Option<Estimator>, uses: &str) -> Result<NavAgent, EvalError> {
        let probe = Arc::new(LocProbe::default());
        let memo = self.localizer(db)?;
        let estimator = estimator.unwrap_or(if memo.can_refine() { Estimator::Refine } else { Estimator::Consensus });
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
        Ok(NavAgent { spec: spec.to_string(), agent: Driven::Robot(Box::new(agent)), description: describe(spec, uses, Some(estimator), false), probe: Some(probe), checkpoint: None })
    }

    /// A VGM agent from `path`: `tuned` picks `th` on the checkpoint's validation episodes (once
    /// per checkpoint and run), `loaded` pre-loads the training trajectory's nodes.
    fn vgm(&mut self, spec: &str, path: PathBuf, tuned: bool, loaded: bool) -> Result<NavAgent, EvalError> {
        let bad = |e: anyhow::Error| EvalError::BadAgent { spec: spec.into(), message: format!("{e:#}") };
        if !self.vgm.contains_key(&path) {
            let (policy, encoder) = crate::vgm::VgmAgent::load_with(&path, |name| Ok(Arc::new(self.encoder(name)?))).map_err(bad)?;
            self.vgm.insert(path.clone(), VgmLoaded { policy, encoder, tuned: None, memo: Default::default() });
        }
        let (max_steps, radius) = (self.settings.max_steps, self.settings.success_radius);
        let export = self.export;
        let v = self.vgm.get_mut(&path).expect("inserted above");
        let train_th = v.policy.config().th;
        let th = if tuned {
            if v.tuned.is_none() {
                let r = crate::vgm::tune::tune_threshold(&v.policy, &v.encoder, export, &v.memo, &crate::vgm::tune::DEFAULT_CANDIDATES, max_steps as usize, radius).map_err(bad)?;
                self.notes.push(format!("{}: {}", path.display(), r.summary()));
                v.tuned = Some(r);
            }
            v.tuned.as_ref().expect("tuned above").chosen
        } else {
            train_th
        };
        let rec = &v.policy.record;
        let mut uses = format!("{USES_VGM}; trained at th {train_th:.2}");
        if tuned {
            let n = v.tuned.as_ref().map_or(0, |t| t.episodes);
            uses.push_str(&format!(", run at th {th:.2} chosen on {n} of the checkpoint's {} validation trajectories run as episodes (those starting outside the success radius; not the evaluation episodes)", rec.validation_trajectories.len()));
        } else {
            uses.push_str(", run at the same th");
        }
        if loaded {
            uses.push_str(&format!("; every episode starts with the nodes of training trajectory {} ({} views)", rec.preload_trajectory, v.policy.preload.len()));
        }
        uses.push_str(&format!(" (checkpoint {})", path.display()));
        let agent = crate::vgm::VgmAgent::new(spec, v.policy.clone(), v.encoder.clone(), th, loaded).with_memo(v.memo.clone());
        Ok(NavAgent::robot(spec, agent, &uses).from_checkpoint(&path))
    }
}

const USES_LB: &str = "Rosano et al.'s LB as printed: the nearest neighbour's pose (top-1) in the export's localization database (loc/), Dijkstra on the graph of the static map, re-plan every 5 steps, after a blocked move or on a loop";
const USES_LB_MARKOV: &str = "our LB: the printed LB plus a Markov belief over the graph states, the goal image's top-10 as goal candidates, an arrival checked against the goal image with its own camera, edges learned blocked, random escapes; static map + loc/ database";
const USES_LB_OFFLINE: &str = "the printed LB given only IG-Net's training data: graph of the offline trajectories and position samples, database of those same images and poses (no static map, no loc/)";
const USES_LB_MARKOV_OFFLINE: &str = "lb-markov given only IG-Net's training data (offline graph and offline database, no static map, no loc/)";
const USES_IGNET: &str = "IG-Net trained offline on the export's expert trajectories and position samples (offline/), with the auxiliary losses; sees only its views and the goal image";
const USES_IGNET_NOAUX: &str = "IG-Net without the auxiliary losses (action loss only), same data";

/// The IG-Net agent kinds: the rows of the paper's Tables 2-4, each with the training settings
/// its checkpoint must record (ablation, position-target noise) and its description.
const IGNET_KINDS: [(&str, Ablation, f64, &str); 7] = [
    ("ignet", Ablation::None, 0.0, USES_IGNET),
    ("ignet-noaux", Ablation::Aux, 0.0, USES_IGNET_NOAUX),
    ("ignet-nopos", Ablation::Position, 0.0, "IG-Net without the position losses (relative and absolute pose; Table 4), same data"),
    ("ignet-nopathdist", Ablation::PathDist, 0.0, "IG-Net without the path and distance losses (Table 4), same data"),
    ("ignet-noise0.1", Ablation::None, 0.1, "IG-Net trained with Gaussian noise of std 0.1 on the normalised position targets (Table 3), same data"),
    ("ignet-noise0.2", Ablation::None, 0.2, "IG-Net trained with Gaussian noise of std 0.2 on the normalised position targets (Table 3), same data"),
    ("ignet-noise0.4", Ablation::None, 0.4, "IG-Net trained with Gaussian noise of std 0.4 on the normalised position targets (Table 3), same data"),
];

/// The printed LB's description, or, with another estimator than its top-1, the one change
/// named first: such a row is not the LB as printed.
fn printed_with(uses: &str, estimator: Option<Estimator>) -> String {
    const PRINTED: &str = "Rosano et al.'s LB as printed: the nearest neighbour's pose (top-1)";
    match estimator {
        Some(Estimator::Top1) | None => uses.to_string(),
        Some(e) => match uses.strip_prefix(PRINTED) {
            Some(rest) => format!("Rosano et al.'s LB with one change, so not as printed: the {} estimator's pose in place of the nearest neighbour's (top-1){rest}", e.as_str()),
            None => format!("{uses}; with the {} estimator's pose in place of the printed nearest neighbour's (top-1), so not as printed", e.as_str()),
        },
    }
}

fn ignet_kind(kind: &str) -> Option<(&'static str, Ablation, f64, &'static str)> {
    IGNET_KINDS.iter().copied().find(|k| k.0 == kind)
}

/// The `vloc train ignet` flags of an ablation and a noise level ("" for the defaults).
fn ignet_train_flags(ablation: Ablation, noise: f64) -> String {
    let mut f = String::new();
    let a = match ablation {
        Ablation::None => None,
        Ablation::Aux => Some("aux"),
        Ablation::Position => Some("position"),
        Ablation::PathDist => Some("path-dist"),
    };
    if let Some(a) = a {
        f.push_str(&format!(" --ablate {a}"));
    }
    if noise != 0.0 {
        f.push_str(&format!(" --pos-noise {noise}"));
    }
    f
}
const USES_VGM: &str = "VGM (Kwon et al. 2021): a graph of visual nodes built from its own views (a new node when the view's cosine to every node is below th), graph convolutions and attention of the view and the goal image over it, trained by imitation of the export's expert trajectories (offline/); no stop action";
const USES_A2C: &str = "Rosano et al.'s A2C: one policy per training target state over the current view's EfficientNet-Lite0 features (the paper: ResNet-50), trained in the grid environment; picks the model of the given target state, none for other targets";
const USES_A2C_MULTI: &str = "Zhu et al.'s multi-target model (last 4 views + goal image, siamese layer) trained by synchronous actors (A2C-multi, Rosano et al.'s A3C row) in the grid environment on the training targets; sees only its views and the goal image";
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
    // the printed LB's top-1 and, for ours (None), the best measured on the database.
    let estimator = |default: Option<Estimator>| -> Result<Option<Estimator>, EvalError> {
        match arg {
            None => Ok(default),
            Some(a) => a.parse::<Estimator>().map(Some).map_err(|_| EvalError::BadAgent { spec: spec.into(), message: format!("estimator '{a}': expected top1, consensus or refine") }),
        }
    };
    match kind {
        "lb" => {
            let e = estimator(Some(Estimator::Top1))?;
            let g = cx.static_map_graph()?;
            cx.lb(spec, g, LbConfig::printed(), Database::Loc, e, &printed_with(USES_LB, e))
        }
        "lb-markov" => {
            let e = estimator(None)?;
            let g = cx.static_map_graph()?;
            cx.lb(spec, g, LbConfig::markov(), Database::Loc, e, USES_LB_MARKOV)
        }
        "lb-offline" => {
            let e = estimator(Some(Estimator::Top1))?;
            let g = from_export_offline(cx.export)?;
            cx.lb(spec, g, LbConfig::printed(), Database::Offline, e, &printed_with(USES_LB_OFFLINE, e))
        }
        "lb-markov-offline" => {
            let e = estimator(None)?;
            let g = from_export_offline(cx.export)?;
            cx.lb(spec, g, LbConfig::markov(), Database::Offline, e, USES_LB_MARKOV_OFFLINE)
        }
        "lb-rosano" => Err(EvalError::BadAgent { spec: spec.into(), message: "no longer an agent: `lb` is now Rosano et al.'s LB as printed, and `lb-markov` the LB with our additions".into() }),
        // IG-Net from a checkpoint (`vloc train ignet`): `KIND:PATH`, or
        // models/KIND-<scene>.safetensors (the README's training commands). The kind names what
        // the checkpoint was trained with, and the checkpoint's recorded settings must say so.
        k if ignet_kind(k).is_some() => {
            let (_, ablation, noise, uses) = ignet_kind(k).expect("matched");
            let flags = ignet_train_flags(ablation, noise);
            let path = match arg {
                Some(p) => std::path::PathBuf::from(p),
                None => std::path::PathBuf::from(format!("models/{kind}-{}.safetensors", cx.env.scene_id)),
            };
            if !path.is_file() {
                return Err(EvalError::BadAgent {
                    spec: spec.into(),
                    message: format!("no IG-Net checkpoint at {}: train it with `vloc train ignet --data {}{flags} --out {}`", path.display(), cx.export.root.display(), path.display()),
                });
            }
            let agent = crate::ignet::IgNetPolicy::load(&path)
                .map_err(anyhow::Error::from)
                .and_then(|p| {
                    let encoder = cx.encoder(&p.model.config.encoder)?;
                    crate::ignet::IgNetAgent::with_shared_encoder(&path, p, encoder, crate::ignet::IgNetAgentOptions::default())
                })
                .map_err(|e| EvalError::BadAgent { spec: spec.into(), message: format!("{e:#}") })?
                .with_name(spec);
            let t = agent.train_config().clone();
            if t.ablation != ablation || (t.pos_noise - noise).abs() > 1e-9 {
                return Err(EvalError::BadAgent {
                    spec: spec.into(),
                    message: format!(
                        "checkpoint {} was trained with{}, but {kind} is {}: use the agent kind of those settings, or a checkpoint trained with{}",
                        path.display(),
                        match ignet_train_flags(t.ablation, t.pos_noise) {
                            f if f.is_empty() => " the defaults".to_string(),
                            f => f,
                        },
                        uses.split(',').next().unwrap_or(uses),
                        if flags.is_empty() { " the defaults".to_string() } else { flags.clone() }
                    ),
                });
            }
            Ok(NavAgent::robot(spec, agent, &format!("{uses} (checkpoint {}, {} epochs)", path.display(), t.epochs)).from_checkpoint(&path))
        }
        // VGM from a `vloc train vgm` checkpoint: `KIND:PATH`, or models/vgm-<scene>.safetensors
        // for all four variants (they differ in th and pre-loading, not in weights).
        "vgm" | "vgm-tuned" | "vgm-loaded" | "vgm-tuned-loaded" => {
            let path = match arg {
                Some(p) => PathBuf::from(p),
                None => PathBuf::from(format!("models/vgm-{}.safetensors", cx.env.scene_id)),
            };
            if !path.is_file() {
                return Err(EvalError::BadAgent {
                    spec: spec.into(),
                    message: format!("no VGM checkpoint at {}: train it with `vloc train vgm --data {} --out {}`", path.display(), cx.export.root.display(), path.display()),
                });
            }
            cx.vgm(spec, path, kind.contains("tuned"), kind.ends_with("loaded"))
        }
        // The RL agents from their checkpoints (`vloc train a2c|a2c-multi`): `KIND:PATH`, or
        // models/KIND-<scene>.safetensors.
        "a2c" | "a2c-multi" => {
            let path = match arg {
                Some(p) => PathBuf::from(p),
                None => PathBuf::from(format!("models/{kind}-{}.safetensors", cx.env.scene_id)),
            };
            if !path.is_file() {
                return Err(EvalError::BadAgent {
                    spec: spec.into(),
                    message: format!("no checkpoint at {}: train it with `vloc train {kind} --data {} --out {}`", path.display(), cx.export.root.display(), path.display()),
                });
            }
            // Their own sampling stream, as the LB's escapes (uncorrelated with the walker's).
            let tag = u64::from_str_radix(&crate::util::sha256_bytes(spec.as_bytes())[..16], 16).expect("sha256 is hex");
            let seed = cx.settings.seed ^ tag;
            let bad = |e: anyhow::Error| EvalError::BadAgent { spec: spec.into(), message: format!("{e:#}") };
            if kind == "a2c" {
                let agent = crate::rl::A2cAgent::load(&path, seed, false).map_err(bad)?.with_name(spec);
                Ok(NavAgent::robot(spec, agent, &format!("{USES_A2C} (checkpoint {})", path.display())).from_checkpoint(&path))
            } else {
                let agent = crate::rl::MultiAgent::load(&path, seed, false).map_err(bad)?.with_name(spec);
                Ok(NavAgent::robot(spec, agent, &format!("{USES_A2C_MULTI} (checkpoint {})", path.display())).from_checkpoint(&path))
            }
        }
        "a3c" => Err(EvalError::BadAgent {
            spec: spec.into(),
            message: "vloc trains Zhu et al.'s multi-target model with synchronous actors, not asynchronous workers: the agent is a2c-multi[:PATH]".into(),
        }),
        "oracle" => {
            no_argument(spec, arg)?;
            let agent = OracleAgent::new(cx.true_graph()?);
            Ok(NavAgent { spec: spec.into(), agent: Driven::Privileged(Box::new(agent)), description: describe(spec, USES_ORACLE, None, true), probe: None, checkpoint: None })
        }
        "random" => no_argument(spec, arg).map(|_| NavAgent::robot(spec, RandomAgent::new(cx.settings.protocol.actions(), cx.settings.seed), USES_RANDOM)),
        _ => Err(EvalError::BadAgent {
            spec: spec.into(),
            message: "unknown agent kind: expected lb, lb-markov, lb-offline, lb-markov-offline, oracle, random, ignet[:PATH], ignet-noaux[:PATH], vgm[:PATH], vgm-tuned[:PATH], vgm-loaded[:PATH], vgm-tuned-loaded[:PATH], a2c[:PATH] or a2c-multi[:PATH]".into(),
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
