//! Episode sampling for a run: the oracle's reachability, the held-out rule against the
//! training trajectories, saved episode sets resolved to grid states.

use crate::eval::episodes::{sample_ignet_held_out, sample_rosano, Candidate, Episode, EpisodeSet, IgnetSampling, RosanoSampling};
use crate::eval::provenance::{OverlapBin, TrainingOverlap};
use crate::eval::EvalError;
use crate::dataset::export::ExportDir;
use crate::geometry::Pose;
use crate::map::{NavGraph, StateId};
use crate::plan::GoalTree;
use super::settings::{NavSettings, Protocol};
use std::collections::HashMap;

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
pub(super) fn resolve(ep: &Episode, export: &ExportDir, file: &str) -> Result<(usize, usize), EvalError> {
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

/// Rosano et al.'s test distances of multi-target methods (sec. 4.2): goals 0, 1, 2, 4 and 8
/// steps from the training targets.
pub const TARGET_DISTANCES: [u32; 5] = [0, 1, 2, 4, 8];

/// Rosano et al.'s training targets without a trained model (sec. 4.2: "a number of targets
/// proportional to the environment size, following a uniform distribution"): `n` distinct
/// states of the export drawn uniformly, seeded (a stream of its own, apart from the test
/// sampler's).
pub fn sample_training_targets(export: &ExportDir, n: usize, seed: u64) -> Result<Vec<u32>, EvalError> {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let states = export.states.len();
    if n == 0 || n > states {
        return Err(EvalError::BadSettings(format!("--targets {n}: expected 1 to {states} (the states of {})", export.root.display())));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7461_7267_6574_7321);
    let mut all: Vec<u32> = (0..states as u32).collect();
    all.shuffle(&mut rng);
    all.truncate(n);
    Ok(all)
}

/// Rosano et al.'s multi-target test set (sec. 4.2, Table 2): for every distance and training
/// target, a test target drawn uniformly among the states exactly that many steps from it (in
/// the transition graph: a turn is a step), and `trials` start states drawn uniformly among the
/// states that can reach it. A training target with no state at some distance is skipped there
/// (counted in `rejected_by_oracle` under `d<k>: no state at that distance`).
pub fn sample_target_distances(
    export: &ExportDir,
    graph: &NavGraph,
    training: &[u32],
    trials: usize,
    settings: &NavSettings,
    scene_id: &str,
) -> Result<EpisodeSet, EvalError> {
    use rand::{Rng, SeedableRng};
    let table = crate::rl::TableEnv::from_export(export);
    let n = table.len() as u32;
    if let Some(&t) = training.iter().find(|&&t| t >= n) {
        return Err(EvalError::BadSettings(format!("training target {t} is not a state of {} (0..{})", export.root.display(), n - 1)));
    }
    if trials == 0 {
        return Err(EvalError::BadSettings("--trials 0: expected at least 1".into()));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed);
    let cand = |s: u32| Candidate { state: s, pose: export.states[s as usize].pose };
    let mut episodes = Vec::new();
    let mut skipped = std::collections::BTreeMap::new();
    let from: Vec<Vec<u32>> = training.iter().map(|&t| table.steps_from(t)).collect();
    for &d in &TARGET_DISTANCES {
        for (i, &t) in training.iter().enumerate() {
            // Exactly d steps from this training target, and no closer to another one.
            let at: Vec<u32> = (0..n).filter(|&s| from[i][s as usize] == d && from.iter().all(|f| f[s as usize] >= d)).collect();
            if at.is_empty() {
                *skipped.entry(format!("d{d}: no state at that distance")).or_insert(0u64) += 1;
                continue;
            }
            let goal = at[rng.random_range(0..at.len())];
            let starts = table.starts_for(goal);
            if starts.is_empty() {
                *skipped.entry(format!("d{d}: goal unreachable")).or_insert(0u64) += 1;
                continue;
            }
            let tree = GoalTree::build(graph, goal)?;
            for k in 0..trials {
                let s = starts[rng.random_range(0..starts.len())];
                let geo = tree.path_from(graph, s).map(|p| p.length_m).unwrap_or(f64::NAN);
                episodes.push(crate::eval::episodes::rosano_episode(
                    format!("d{d}-t{t}-{k:02}"),
                    scene_id,
                    &cand(s),
                    &cand(goal),
                    geo,
                    export.meta.cell_m / 2.0,
                    settings.max_steps,
                    d,
                ));
            }
        }
    }
    if episodes.is_empty() {
        return Err(EvalError::BadSettings(format!("no test targets at distances {TARGET_DISTANCES:?} from the training targets {training:?}")));
    }
    let images = export.grid_images().map_err(|e| EvalError::BadEnv(e.to_string()))?;
    let grid = std::fs::canonicalize(export.root.join("grid")).unwrap_or_else(|_| export.root.join("grid"));
    for ep in &mut episodes {
        if let Some(g) = ep.goal_state {
            ep.goal_image = Some(grid.join(&images[g as usize]).display().to_string());
        }
    }
    Ok(EpisodeSet { protocol: "rosano".into(), seed: settings.seed, max_steps: settings.max_steps, episodes, rejected_by_oracle: skipped, bin_edges_m: None, impossible_bins: Default::default() })
}
