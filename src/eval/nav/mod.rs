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
//!
//! The (agent, episode) work items run on `jobs` workers, each with its own `GridEnv` and its own
//! agents built from the same context (the localizer memo stays shared); the results are
//! collected in the order of one worker (agent-major, episodes in set order) and are the same
//! for any number of workers: agents seed their randomness per episode from the run seed and
//! the episode's place in the set. With a journal (`NavConfig::journal`) every finished result
//! is recorded as it comes, and an interrupted run continues from it (`journal`).


mod driver;
mod journal;
mod memo;
mod roster;
mod sampling;
mod settings;

pub use driver::*;
pub use journal::*;
pub use memo::*;
pub use roster::*;
pub use sampling::*;
pub use settings::*;

use super::episodes::EpisodeSet;
use super::prepare::PreparedEnv;
use super::EvalError;
use crate::env::GridEnv;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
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
    /// Start states per test target at distances from training targets (None: those of the
    /// paper's environment nearest in size under `--table rosano3`, else 10).
    pub trials: Option<usize>,
    /// Rosano et al.'s multi-target test without a checkpoint: this many training targets drawn
    /// uniformly (seeded) among the states, then goals at 0/1/2/4/8 steps from them. Under
    /// `--table rosano3` without targets or episodes given: the training targets of the paper's
    /// environment nearest in size (proportional to the size, as Rosano et al. Table 2).
    pub training_targets: Option<usize>,
    /// The paper table this run is (its printed rows go beside ours in the report).
    pub table: Option<crate::eval::tables::PaperTable>,
    /// The command line that made the run, for the report.
    pub command: Option<String>,
    /// Workers running episodes in parallel (at least 1; the results do not depend on it).
    pub jobs: usize,
    /// Journal directory (`<out>.partial`): finished results are recorded there, and an
    /// interrupted run with the same key continues from them. None: no journal.
    pub journal: Option<PathBuf>,
    /// Discard a journal of a run with other settings instead of refusing to start.
    pub force: bool,
    /// Stop with an error once this many results were run (the journal keeps them), as an
    /// interruption would: the resume tests' hook (`VLOC_EVAL_STOP_AFTER` in the CLI).
    pub stop_after: Option<usize>,
}

impl NavConfig {
    /// A run of `agents` with `settings`: sampled episodes, the default model, one worker per
    /// core, no journal.
    pub fn new(settings: NavSettings, agents: Vec<String>) -> Self {
        NavConfig {
            settings,
            agents,
            episodes_file: None,
            model: crate::features::DEFAULT_MODEL.into(),
            progress: false,
            targets_from: None,
            trials: None,
            training_targets: None,
            table: None,
            command: None,
            jobs: default_jobs(),
            journal: None,
            force: false,
            stop_after: None,
        }
    }
}

/// The default `--jobs`: the number of cores.
pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Throughput and localization figures of one agent over the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentTiming {
    pub agent: String,
    pub episodes: usize,
    pub steps: u64,
    /// The agent's episode wall times summed (its time on the workers).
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
    /// The run's descriptor memo (one per model, shared by every agent embedding with it), in
    /// this process: hits, and misses = forward passes.
    pub descriptor_memo: Option<MemoStats>,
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
    /// Workers the run was given (`--jobs`).
    pub jobs: usize,
    /// Set when the run continued an interrupted one: how many results it read back.
    pub resumed: Option<Resumed>,
    /// Rosano protocol: the paper's environment nearest in size to this one (its printed rows
    /// go beside ours).
    pub paper_env: Option<String>,
    /// Grid states of the environment.
    pub env_states: usize,
}

/// A run that continued an interrupted one: `results` of its `of` results were read back from
/// the journal (their wall times and memo counts are the recorded ones).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resumed {
    pub results: usize,
    pub of: usize,
}

/// sha256 of the running binary, once per process (a journal of another build is another run).
fn binary_sha256() -> String {
    static SHA: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    SHA.get_or_init(|| {
        std::env::current_exe().and_then(|p| crate::util::sha256_file(&p)).unwrap_or_else(|e| format!("unknown ({e})"))
    })
    .clone()
}

/// Everything the results of a run depend on, as a journal's key: the binary, the export and the
/// indexes (by the sha256 of their meta.json, which holds their files' hashes), the model, the
/// protocol settings, the episode set (by the sha256 of its episodes.json), the agents and their
/// checkpoints (by sha256). A run's worker count is not in it: it does not change the results.
fn run_key(env: &PreparedEnv, cfg: &NavConfig, settings: &NavSettings, source: &str, set_json: &[u8], cx: &AgentContext, agents: &[NavAgent]) -> Result<serde_json::Value, EvalError> {
    let sha = |p: &Path| crate::util::sha256_file(p).map_err(|e| EvalError::io(p, e));
    let mut index = serde_json::Map::new();
    for (name, dir) in &cx.index_dirs {
        index.insert(name.to_string(), serde_json::json!({ "dir": dir.display().to_string(), "meta_sha256": sha(&dir.join("meta.json"))? }));
    }
    let mut checkpoints = serde_json::Map::new();
    for a in agents {
        if let Some(p) = &a.checkpoint {
            checkpoints.insert(a.spec.clone(), serde_json::json!({ "path": p.display().to_string(), "sha256": sha(p)? }));
        }
    }
    Ok(serde_json::json!({
        "format": JOURNAL_FORMAT,
        "vloc": { "version": env!("CARGO_PKG_VERSION"), "binary_sha256": binary_sha256() },
        "env": env.spec,
        "export": { "dir": env.export_dir.display().to_string(), "meta_sha256": sha(&env.export_dir.join("meta.json"))? },
        "index": index,
        "model": cfg.model,
        "settings": settings,
        "episodes": { "source": source, "sha256": crate::util::sha256_bytes(set_json) },
        "agents": cfg.agents,
        "checkpoints": checkpoints,
    }))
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
    let grid = GridEnv::open(&env.export_dir).map_err(|e| EvalError::BadEnv(format!("{}: {e}", env.spec)))?;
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
    let crew = cfg.agents.iter().map(|s| build_agent(s, &mut cx)).collect::<Result<Vec<_>, _>>()?;
    let t0 = Instant::now();
    let git_head = crate::util::git_head();
    // Read once: the sampler's held-out rule and the report's overlap counts both use it.
    let coverage = TrainingCoverage::of(&export)?;
    // Rosano et al.'s environment nearest in size: the targets and trials a table run takes
    // from it, the printed rows the report sets beside ours.
    let paper_env = (settings.protocol == Protocol::Rosano).then(|| crate::eval::tables::rosano_env_nearest(export.states.len()));
    let rosano_table = cfg.table == Some(crate::eval::tables::PaperTable::Rosano3);
    let training_targets = match (cfg.training_targets, paper_env) {
        (None, Some(e)) if rosano_table && cfg.targets_from.is_none() && loaded.is_none() => Some(e.targets),
        (n, _) => n,
    };
    let trials = match (cfg.trials, paper_env) {
        (Some(t), _) => t,
        (None, Some(e)) if rosano_table => e.trials,
        (None, _) => 10,
    };
    let (set, source, excluded) = match loaded {
        Some((set, f)) => (set, f, None),
        None => match &cfg.targets_from {
            None if training_targets.is_some() => {
                let n = training_targets.expect("matched");
                if settings.protocol != Protocol::Rosano {
                    return Err(EvalError::BadSettings("--targets: the test at distances from training targets is Rosano et al.'s (--protocol rosano)".into()));
                }
                let g = cx.true_graph()?;
                let ids = sample_training_targets(&export, n, settings.seed)?;
                let set = sample_target_distances(&export, &g, &ids, trials, &settings, &env.scene_id)?;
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
                let set = sample_target_distances(&export, &g, &ids, trials, &settings, &env.scene_id)?;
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
    let (n_eps, total) = (set.episodes.len(), set.episodes.len() * cfg.agents.len());
    // Result slots in the report's order: agent-major, episodes in set order.
    let mut slots: Vec<Option<(EpisodeResult, Option<MemoStats>)>> = (0..total).map(|_| None).collect();
    let mut journal = None;
    let mut resumed = None;
    if let Some(dir) = &cfg.journal {
        let set_json = serde_json::to_vec_pretty(&set).expect("episode set serialises");
        let key = run_key(env, cfg, &settings, &source, &set_json, &cx, &crew)?;
        let ids: Vec<&str> = set.episodes.iter().map(|e| e.episode_id.as_str()).collect();
        let (j, done) = Journal::open(dir, &key, &set_json, &cfg.agents, &ids, cfg.force)?;
        if !done.is_empty() {
            if cfg.progress {
                eprintln!("resuming: {} of {total} results already done (journal {})", done.len(), dir.display());
            }
            resumed = Some(Resumed { results: done.len(), of: total });
        }
        for f in done {
            slots[f.agent * n_eps + f.episode] = Some((f.result, f.memo));
        }
        journal = Some(j);
    }
    let todo: Vec<usize> = (0..total).filter(|&i| slots[i].is_none()).collect();
    let workers = cfg.jobs.max(1).min(todo.len()).max(1);
    // One crew of agents and one GridEnv per worker (the environments share the export and the
    // decoded images).
    let mut crews = vec![crew];
    while crews.len() < workers {
        crews.push(cfg.agents.iter().map(|s| build_agent(s, &mut cx)).collect::<Result<Vec<_>, _>>()?);
    }
    let mut grids = vec![grid];
    while grids.len() < workers {
        grids.push(grids[0].worker());
    }
    // Each worker's matmuls get their share of the threads (RAYON_NUM_THREADS, default the
    // cores), so workers x matmul threads stay within them; one worker keeps the global pool.
    let threads = (rayon::current_num_threads() / workers).max(1);
    let pools = if workers > 1 {
        (0..workers)
            .map(|w| rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(move |i| format!("eval-{w}-{i}")).build().map(Some))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| EvalError::Io { path: "the workers' thread pools".into(), source: std::io::Error::other(e) })?
    } else {
        vec![None]
    };
    let pb = crate::util::progress(total as u64, "episodes");
    if !cfg.progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    pb.inc((total - todo.len()) as u64);
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let (tx, rx) = std::sync::mpsc::channel::<(usize, EpisodeResult, Option<MemoStats>)>();
    let ran = std::thread::scope(|scope| -> Result<(), EvalError> {
        for ((crew, grid), pool) in crews.iter_mut().zip(grids.iter_mut()).zip(&pools) {
            let tx = tx.clone();
            let (todo, next, stop, set, resolved, settings) = (&todo, &next, &stop, &set, &resolved, &settings);
            scope.spawn(move || {
                let mut work = move || {
                    while !stop.load(Ordering::Relaxed) {
                        let Some(&i) = todo.get(next.fetch_add(1, Ordering::Relaxed)) else { break };
                        let (a, e) = (i / n_eps, i % n_eps);
                        let agent = &mut crew[a];
                        agent.agent.number_next_episode(e as u64 + 1);
                        let before = agent.probe.as_ref().map(|p| p.stats());
                        let (s, g) = resolved[e];
                        let r = run_episode(grid, agent, &set.episodes[e], s, g, settings);
                        let after = agent.probe.as_ref().map(|p| p.stats());
                        let memo = before.zip(after).map(|(b, x)| MemoStats::new(x.hits - b.hits, x.misses - b.misses));
                        if tx.send((i, r, memo)).is_err() {
                            break;
                        }
                    }
                };
                match pool {
                    Some(p) => p.install(work),
                    None => work(),
                }
            });
        }
        drop(tx);
        let mut count = 0;
        for (i, r, memo) in rx {
            let stopping = cfg.stop_after.is_some_and(|k| count + 1 >= k);
            if stopping {
                // Workers finish the episode they are on; those results are not kept.
                stop.store(true, Ordering::Relaxed);
            }
            let kept = journal.as_mut().map_or(Ok(()), |j| j.append(i / n_eps, i % n_eps, memo, &r));
            if let Err(e) = kept {
                stop.store(true, Ordering::Relaxed);
                return Err(e);
            }
            pb.set_message(r.agent.clone());
            pb.inc(1);
            slots[i] = Some((r, memo));
            count += 1;
            if stopping {
                let resume = match &cfg.journal {
                    Some(d) => format!("the same command resumes from {}", d.display()),
                    None => "no journal was kept".into(),
                };
                return Err(EvalError::Stopped { results: count, resume });
            }
        }
        Ok(())
    });
    pb.finish_and_clear();
    ran?;
    let mut results = Vec::with_capacity(total);
    let mut memos = Vec::with_capacity(total);
    for (i, slot) in slots.into_iter().enumerate() {
        let (r, m) = slot.ok_or_else(|| EvalError::Io { path: "the run's workers".into(), source: std::io::Error::other(format!("result {i} of {total} missing (a worker ended early)")) })?;
        results.push(r);
        memos.push(m);
    }
    let agents = crews.swap_remove(0);
    let timing: Vec<AgentTiming> = agents
        .iter()
        .enumerate()
        .map(|(a, ag)| {
            let (rs, ms) = (&results[a * n_eps..(a + 1) * n_eps], &memos[a * n_eps..(a + 1) * n_eps]);
            let wall_s = rs.iter().map(|r| r.wall_ms).sum::<f64>() / 1e3;
            let memo = ag.probe.as_ref().map(|_| {
                let (h, m) = ms.iter().flatten().fold((0, 0), |(h, m), s| (h + s.hits, m + s.misses));
                MemoStats::new(h, m)
            });
            AgentTiming {
                agent: ag.spec.clone(),
                episodes: n_eps,
                steps: rs.iter().map(|r| r.actions.len() as u64).sum(),
                wall_s,
                episodes_per_s: n_eps as f64 / wall_s.max(1e-9),
                memo,
            }
        })
        .collect();
    // The shared memo over all localizing agents: their counts summed (a resumed run's recorded
    // ones included).
    let memo = (!cx.localizers.is_empty()).then(|| {
        let (h, m) = timing.iter().filter_map(|t| t.memo).fold((0, 0), |(h, m), s| (h + s.hits, m + s.misses));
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
        descriptor_memo: {
            let (h, m) = cx.encoder_counts();
            (h + m > 0).then(|| MemoStats::new(h, m))
        },
        sampling_s,
        notes,
        descriptions,
        overlap,
        table: cfg.table,
        command: cfg.command.clone(),
        git_head,
        wall_s: started.elapsed().as_secs_f64(),
        jobs: cfg.jobs.max(1),
        resumed,
        paper_env: paper_env.map(|e| e.name.to_string()),
        env_states: export.states.len(),
    })
}
