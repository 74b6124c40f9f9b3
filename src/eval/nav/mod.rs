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


mod driver;
mod memo;
mod roster;
mod sampling;
mod settings;

pub use driver::*;
pub use memo::*;
pub use roster::*;
pub use sampling::*;
pub use settings::*;

use super::episodes::EpisodeSet;
use super::prepare::PreparedEnv;
use super::EvalError;
use crate::env::GridEnv;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Instant;

/// What a run needs beyond the prepared environment.
#[derive(Debug, Clone)]
pub struct NavConfig {
    pub settings: NavSettings,
    pub agents: Vec<String>,
    /// Replay this episode set instead of sampling one.
    pub episodes_file: Option<PathBuf>,
    pub model: String,
    pub progress: bool,
    /// Rosano et al.'s multi-target test: sample the goals at 0/1/2/4/8 steps from the
    /// training targets of this A2C or A2C-multi checkpoint (Rosano protocol only).
    pub targets_from: Option<PathBuf>,
    /// Start states per test target with `targets_from` (Rosano et al. Table 2: 10 on RBE).
    pub trials: usize,
    /// Rosano et al.'s multi-target test without a checkpoint: this many training targets drawn
    /// uniformly (seeded) among the states, then goals at 0/1/2/4/8 steps from them.
    pub training_targets: Option<usize>,
    /// The paper table this run is (its printed rows go beside ours in the report).
    pub table: Option<crate::eval::tables::PaperTable>,
    /// The command line that made the run, for the report.
    pub command: Option<String>,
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
    pub table: Option<crate::eval::tables::PaperTable>,
    pub command: Option<String>,
    /// The working directory's git HEAD when the run started (None outside a checkout).
    pub git_head: Option<String>,
    /// Wall time of the whole run (sampling and every agent), seconds.
    pub wall_s: f64,
}

/// One line per agent with a graph memory (VGM): how many nodes its episodes made and how much
/// of the map they cover (distinct cells holding a node the episode made, against the export's
/// walkable cells), so a report says whether the graphs are sparse.
fn graph_notes(agents: &[String], results: &[EpisodeResult], export: &crate::dataset::export::ExportDir) -> Vec<String> {
    let cell = export.meta.grid.resolution;
    let total = export.meta.counts.cells.max(1);
    agents
        .iter()
        .filter_map(|a| {
            let gs: Vec<&GraphRecord> = results.iter().filter(|r| &r.agent == a).filter_map(|r| r.graph.as_ref()).collect();
            if gs.is_empty() {
                return None;
            }
            let n = gs.len() as f64;
            let made: Vec<usize> = gs.iter().map(|g| g.loaded.iter().filter(|l| !**l).count()).collect();
            let loaded = gs.iter().map(|g| g.loaded.iter().filter(|l| **l).count()).max().unwrap_or(0);
            let cells: Vec<usize> = gs.iter().map(|g| g.episode_cells(cell)).collect();
            let mean_cells = cells.iter().sum::<usize>() as f64 / n;
            let steps = results.iter().filter(|r| &r.agent == a && r.graph.is_some()).map(|r| r.actions.len()).sum::<usize>() as f64 / n;
            Some(format!(
                "{a}: graph memory (th {:.2}) of {:.1} nodes per episode made by its views (max {}, over {:.0} steps on average){}; they sit in {:.1} distinct {cell} m cells per episode, {:.1} % of the map's {total} walkable cells",
                gs[0].th,
                made.iter().sum::<usize>() as f64 / n,
                made.iter().max().unwrap_or(&0),
                steps,
                if loaded > 0 { format!(", plus {loaded} pre-loaded") } else { String::new() },
                mean_cells,
                100.0 * mean_cells / total as f64
            ))
        })
        .collect()
}

/// Run every agent of `cfg` on the same episodes of the prepared environment.
pub fn run(env: &PreparedEnv, cfg: &NavConfig) -> Result<NavRun, EvalError> {
    let started = Instant::now();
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
    let git_head = crate::util::git_head();
    // Read once: the sampler's held-out rule and the report's overlap counts both use it.
    let coverage = TrainingCoverage::of(&export)?;
    let (set, source, excluded) = match loaded {
        Some((set, f)) => (set, f, None),
        None => match &cfg.targets_from {
            None if cfg.training_targets.is_some() => {
                let n = cfg.training_targets.expect("matched");
                if settings.protocol != Protocol::Rosano {
                    return Err(EvalError::BadSettings("--targets: the test at distances from training targets is Rosano et al.'s (--protocol rosano)".into()));
                }
                let g = cx.true_graph()?;
                let ids = sample_training_targets(&export, n, settings.seed)?;
                let set = sample_target_distances(&export, &g, &ids, cfg.trials, &settings, &env.scene_id)?;
                (set, format!("sampled at distances {TARGET_DISTANCES:?} from {n} training targets drawn uniformly among the states (seed {}): {ids:?}", settings.seed), None)
            }
            Some(ck) => {
                if settings.protocol != Protocol::Rosano {
                    return Err(EvalError::BadSettings("--targets-from: the test at distances from training targets is Rosano et al.'s (--protocol rosano)".into()));
                }
                let targets = crate::rl::training_targets(ck).map_err(|e| EvalError::BadSettings(format!("--targets-from: {e}")))?;
                for (s, p) in &targets {
                    let here = export.states.get(*s as usize).map(|g| g.pose);
                    let same = here.is_some_and(|h| (h.x - p[0]).abs() < 1e-6 && (h.y - p[1]).abs() < 1e-6 && crate::geometry::wrap_degrees(h.yaw_deg() - p[2]).abs() < 1e-6);
                    if !same {
                        return Err(EvalError::BadSettings(format!(
                            "--targets-from {}: training target {s} at ({:.2}, {:.2}, {:.0} deg) is not that state of {}: the checkpoint was trained on another environment",
                            ck.display(),
                            p[0],
                            p[1],
                            p[2],
                            export.root.display()
                        )));
                    }
                }
                let ids: Vec<u32> = targets.iter().map(|t| t.0).collect();
                let g = cx.true_graph()?;
                let set = sample_target_distances(&export, &g, &ids, cfg.trials, &settings, &env.scene_id)?;
                (set, format!("sampled at distances {TARGET_DISTANCES:?} from the training targets of {} (seed {})", ck.display(), settings.seed), None)
            }
            None => {
                let g = cx.true_graph()?;
                let (set, excluded) = sample_episodes(&export, &g, &settings, &env.scene_id, coverage.as_ref())?;
                (set, format!("sampled (seed {})", settings.seed), Some(excluded))
            }
        },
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
    notes.extend(graph_notes(&cfg.agents, &results, &export));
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
        table: cfg.table,
        command: cfg.command.clone(),
        git_head,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
