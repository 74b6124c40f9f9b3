//! Navigation metrics.
//!
//! IG-Net (sec. 5): success rate SR; SPL = (1/N) sum S_i d_i / max(d_i, p_i) with d_i the
//! Euclidean start-goal distance (the paper's choice; the geodesic variant SPL-geo is reported
//! beside it, see `EpisodeOutcome::spl_geodesic`) and p_i the trajectory length in metres (turns
//! add nothing); DDR = (d_0 - d_min) / d_0.
//! Rosano et al. (sec. 4): average number of steps and success = goal reached within a step
//! threshold (see `RosanoCell` for what their average can and cannot be).
//!
//! Every rate of an `Aggregate` carries a 95 % interval (`stats`): Wilson for SR and SR-stop,
//! a seeded percentile bootstrap over episodes for SPL, SPL-geo and DDR.

use super::stats::{bootstrap_mean_ci, wilson, Interval, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, Z95};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// What one agent did in one episode, as far as the metrics need it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// The agent was within the success radius of the goal (the episode ended there).
    pub success: bool,
    /// The agent declared arrival while within the success radius ("success with stop").
    pub success_stop: bool,
    pub steps: u32,
    /// Length of the trajectory actually travelled, in metres (turns count 0).
    pub path_length_m: f64,
    /// Euclidean start-goal distance d_0 in metres.
    pub euclidean_distance: f64,
    /// Geodesic distance in metres from the start to the nearest state inside the success
    /// region at reset (habitat-lab's `info.geodesic_distance`, the d_0 of SPL-geo), when known.
    pub geodesic_distance: Option<f64>,
    /// Minimum Euclidean distance to the goal over the trajectory, start included.
    pub min_distance: f64,
}

/// SPL term of one episode: `S d / max(d, p)`; 0 for a failure. When `d` and `p` are both 0
/// (start on the goal, no motion) a success scores 1.
pub fn spl(success: bool, d: f64, p: f64) -> f64 {
    if !success {
        return 0.0;
    }
    let m = d.max(p);
    if m <= 0.0 {
        1.0
    } else {
        d / m
    }
}

/// DDR of one episode: `(d_0 - d_min) / d_0`, clamped to [0, 1]; 0 when `d_0` is 0 (nothing to
/// decrease).
pub fn ddr(d0: f64, dmin: f64) -> f64 {
    if d0 <= 0.0 {
        return 0.0;
    }
    ((d0 - dmin) / d0).clamp(0.0, 1.0)
}

impl EpisodeOutcome {
    pub fn spl(&self) -> f64 {
        spl(self.success, self.euclidean_distance, self.path_length_m)
    }
    /// SPL-geo, habitat-lab's SPL: `S d_0 / max(d_0, p)` with d_0 = `geodesic_distance` (the
    /// shortest path from the start to the nearest state inside the success region at reset)
    /// and p = `path_length_m`, the agent's path as recorded (start to the step it reached the
    /// region). A shortest path to the region scores 1, which the Euclidean SPL cannot promise
    /// on a map with walls. `None` when the episode has no geodesic distance.
    pub fn spl_geodesic(&self) -> Option<f64> {
        self.geodesic_distance.map(|g| spl(self.success, g, self.path_length_m))
    }
    pub fn ddr(&self) -> f64 {
        ddr(self.euclidean_distance, self.min_distance)
    }
}

/// Means over a group of episodes (one agent, one difficulty bin), each with its 95 % interval
/// (`None` for a group without episodes).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    pub episodes: usize,
    /// Successful episodes (the numerator of `sr`).
    pub successes: usize,
    /// Episodes successful with stop (the numerator of `sr_stop`).
    pub successes_stop: usize,
    pub sr: f64,
    /// Wilson score interval of `sr`.
    pub sr_ci: Option<Interval>,
    pub sr_stop: f64,
    /// Wilson score interval of `sr_stop`.
    pub sr_stop_ci: Option<Interval>,
    /// SPL with the Euclidean d_0 (IG-Net's Table 2).
    pub spl: f64,
    /// Percentile-bootstrap interval of `spl` over the episodes.
    pub spl_ci: Option<Interval>,
    /// Mean geodesic SPL (SPL-geo) over the episodes whose geodesic distance is known.
    pub spl_geodesic: Option<f64>,
    pub spl_geodesic_ci: Option<Interval>,
    pub ddr: f64,
    pub ddr_ci: Option<Interval>,
    pub mean_steps: f64,
}

fn mean_ci(v: &[f64]) -> (f64, Option<Interval>) {
    let m = if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    (m, bootstrap_mean_ci(v, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED))
}

pub fn aggregate(outcomes: &[&EpisodeOutcome]) -> Aggregate {
    let n = outcomes.len();
    if n == 0 {
        return Aggregate::default();
    }
    let successes = outcomes.iter().filter(|o| o.success).count();
    let successes_stop = outcomes.iter().filter(|o| o.success_stop).count();
    let (spl, spl_ci) = mean_ci(&outcomes.iter().map(|o| o.spl()).collect::<Vec<_>>());
    let geo: Vec<f64> = outcomes.iter().filter_map(|o| o.spl_geodesic()).collect();
    let (spl_geo, spl_geo_ci) = mean_ci(&geo);
    let (ddr, ddr_ci) = mean_ci(&outcomes.iter().map(|o| o.ddr()).collect::<Vec<_>>());
    Aggregate {
        episodes: n,
        successes,
        successes_stop,
        sr: successes as f64 / n as f64,
        sr_ci: wilson(successes, n, Z95),
        sr_stop: successes_stop as f64 / n as f64,
        sr_stop_ci: wilson(successes_stop, n, Z95),
        spl,
        spl_ci,
        spl_geodesic: (!geo.is_empty()).then_some(spl_geo),
        spl_geodesic_ci: spl_geo_ci,
        ddr,
        ddr_ci,
        mean_steps: outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / n as f64,
    }
}

/// Aggregate per (agent, bin) key, keeping the keys sorted.
pub fn aggregate_by<'a, K: Ord + Clone>(
    rows: impl IntoIterator<Item = (K, &'a EpisodeOutcome)>,
) -> BTreeMap<K, Aggregate> {
    let mut groups: BTreeMap<K, Vec<&EpisodeOutcome>> = BTreeMap::new();
    for (k, o) in rows {
        groups.entry(k).or_default().push(o);
    }
    groups.into_iter().map(|(k, v)| (k, aggregate(&v))).collect()
}

/// Rosano et al.'s Table 3 figures of one agent, under names that say what they are.
///
/// The paper (sec. 4.4, Table 3) reports "the average number of steps required to reach the
/// target" with the success rate at 100 steps in parentheses, "averaging over all episodes";
/// its training episodes end at 5000 steps. Its test budget is not stated, and several of its
/// averages are above 5000 (RW on kitchen.02: 5912.9, 6056; on RBE: 5672.7 to 7549.9), so the
/// paper's average is neither a mean with failures counted as 5000 steps (`capped_mean_steps`
/// at a 5000 budget is at most 5000) nor a mean over the successes at 100 steps (at most 100).
/// It can be a mean over all test episodes run until the target is reached (no cap, or a cap
/// well above 5000), or a mean over the episodes that reached the target within some larger
/// budget with the others left out; the text does not say which. So no column here is the
/// paper's exactly: `mean_steps_reached` is the second reading at this run's budget, and equals
/// the first when every episode reaches the goal; `capped_mean_steps` is a lower bound of the
/// first at this budget.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RosanoCell {
    pub episodes: usize,
    /// The run's step budget (5000 by default).
    pub budget: u32,
    /// The success threshold in steps (100 in the paper).
    pub threshold: u32,
    /// Episodes that reached the goal within `threshold` steps (the paper's successes).
    pub successes: usize,
    /// `successes / episodes`.
    pub sr: f64,
    /// Wilson score interval of `sr`.
    pub sr_ci: Option<Interval>,
    /// Mean steps of the successes (each at most `threshold`).
    pub mean_steps_successes: Option<f64>,
    /// Episodes that reached the goal within the budget.
    pub reached: usize,
    /// Mean steps to the goal over the episodes that reached it within the budget.
    pub mean_steps_reached: Option<f64>,
    /// Mean over all episodes with a failure (the goal not reached within the budget) counted
    /// as `budget` steps.
    pub capped_mean_steps: f64,
}

/// Rosano's Table 3 figures from each episode's step at which the goal was first reached
/// (`None`: not within `budget` steps).
pub fn rosano_cell(steps_to_goal: &[Option<u32>], budget: u32, threshold: u32) -> RosanoCell {
    let n = steps_to_goal.len();
    let reached: Vec<f64> = steps_to_goal.iter().flatten().map(|&s| s as f64).collect();
    let succ: Vec<f64> = reached.iter().copied().filter(|s| *s <= threshold as f64).collect();
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    RosanoCell {
        episodes: n,
        budget,
        threshold,
        successes: succ.len(),
        sr: if n == 0 { 0.0 } else { succ.len() as f64 / n as f64 },
        sr_ci: wilson(succ.len(), n, Z95),
        mean_steps_successes: mean(&succ),
        reached: reached.len(),
        mean_steps_reached: mean(&reached),
        capped_mean_steps: if n == 0 {
            0.0
        } else {
            steps_to_goal.iter().map(|s| s.unwrap_or(budget) as f64).sum::<f64>() / n as f64
        },
    }
}

/// Why a failed episode failed, from what the harness recorded (the agent never sees it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FailureKind {
    /// The episode ended with an error.
    Error,
    /// Half or more of its steps were moves the environment refused: the agent kept pushing
    /// into a wall.
    AtWall,
    /// Its last steps (the last half, at most 1000, at least 20) visited at most
    /// [`CYCLE_STATES`] distinct poses: the agent went round a short cycle.
    Cycle,
    /// It reached the goal, after the success threshold (Rosano protocol).
    ReachedLate,
    /// It kept moving over more of the map without reaching the goal.
    Other,
}

/// Distinct poses of the last steps at or under which a failure counts as a cycle.
pub const CYCLE_STATES: usize = 8;

impl FailureKind {
    pub const ALL: [FailureKind; 5] = [FailureKind::Error, FailureKind::AtWall, FailureKind::Cycle, FailureKind::ReachedLate, FailureKind::Other];
    pub fn as_str(self) -> &'static str {
        match self {
            FailureKind::Error => "error",
            FailureKind::AtWall => "at a wall (>= half the moves refused)",
            FailureKind::Cycle => "in a cycle (<= 8 poses in its last steps)",
            FailureKind::ReachedLate => "reached after the threshold",
            FailureKind::Other => "other (kept moving)",
        }
    }
}

/// The kind of a failed episode (None when it succeeded); `trajectory` holds the true poses
/// from the start (one more than the steps), of which the first `steps + 1` are the episode's.
pub fn failure_kind(succeeded: bool, error: bool, steps: u32, blocked: u32, reached: bool, trajectory: &[[f64; 3]]) -> Option<FailureKind> {
    if succeeded {
        return None;
    }
    if error {
        return Some(FailureKind::Error);
    }
    if steps > 0 && 2 * blocked as u64 >= steps as u64 {
        return Some(FailureKind::AtWall);
    }
    let poses = &trajectory[..trajectory.len().min(steps as usize + 1)];
    let window = (poses.len() / 2).min(1000);
    if window >= 20 {
        let key = |p: &[f64; 3]| ((p[0] * 100.0).round() as i64, (p[1] * 100.0).round() as i64, crate::geometry::wrap_degrees(p[2]).round() as i64);
        let distinct: std::collections::HashSet<_> = poses[poses.len() - window..].iter().map(key).collect();
        if distinct.len() <= CYCLE_STATES {
            return Some(FailureKind::Cycle);
        }
    }
    Some(if reached { FailureKind::ReachedLate } else { FailureKind::Other })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failures_are_told_apart_by_what_the_harness_recorded() {
        let still = vec![[1.0, 2.0, 90.0]; 101];
        // 100 steps, all refused: at a wall; success wins over everything.
        assert_eq!(failure_kind(false, false, 100, 100, false, &still), Some(FailureKind::AtWall));
        assert_eq!(failure_kind(true, false, 100, 100, false, &still), None);
        assert_eq!(failure_kind(false, true, 100, 0, false, &still), Some(FailureKind::Error));
        // Back and forth between two cells, none refused: a cycle.
        let osc: Vec<[f64; 3]> = (0..101).map(|i| [(i % 2) as f64, 0.0, 0.0]).collect();
        assert_eq!(failure_kind(false, false, 100, 0, false, &osc), Some(FailureKind::Cycle));
        // A straight walk of 100 cells: not a cycle; reached late or other.
        let walk: Vec<[f64; 3]> = (0..101).map(|i| [i as f64, 0.0, 0.0]).collect();
        assert_eq!(failure_kind(false, false, 100, 10, false, &walk), Some(FailureKind::Other));
        assert_eq!(failure_kind(false, false, 100, 10, true, &walk), Some(FailureKind::ReachedLate));
        // Poses recorded past the episode's steps are not its own: the walk then the cycle.
        let mut both = walk.clone();
        both.extend(osc.iter().map(|p| [p[0] + 200.0, p[1], p[2]]));
        assert_eq!(failure_kind(false, false, 100, 0, false, &both), Some(FailureKind::Other));
        // Too short to call a cycle.
        assert_eq!(failure_kind(false, false, 10, 0, false, &osc[..11]), Some(FailureKind::Other));
    }

    fn ep(success: bool, d: f64, p: f64, dmin: f64) -> EpisodeOutcome {
        EpisodeOutcome {
            success,
            success_stop: false,
            steps: 10,
            path_length_m: p,
            euclidean_distance: d,
            geodesic_distance: Some(d * 1.5),
            min_distance: dmin,
        }
    }

    #[test]
    fn spl_hand_cases() {
        // p < d (Euclidean d, but the agent got within the radius early): capped at 1.
        assert_eq!(spl(true, 20.0, 14.0), 1.0);
        assert!((spl(true, 20.0, 40.0) - 0.5).abs() < 1e-12);
        assert_eq!(spl(false, 20.0, 20.0), 0.0);
        assert_eq!(spl(true, 0.0, 0.0), 1.0);
        assert_eq!(spl(false, 0.0, 0.0), 0.0);
        assert!((ep(true, 10.0, 30.0, 1.0).spl_geodesic().unwrap() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn ddr_hand_cases() {
        assert!((ddr(40.0, 10.0) - 0.75).abs() < 1e-12);
        // Never got closer than the start.
        assert_eq!(ddr(40.0, 40.0), 0.0);
        assert_eq!(ddr(0.0, 0.0), 0.0);
        assert_eq!(ddr(10.0, 0.0), 1.0);
    }

    #[test]
    fn aggregate_means_and_no_nan() {
        let a = ep(true, 20.0, 40.0, 2.0);
        let b = ep(false, 20.0, 60.0, 20.0);
        let g = aggregate(&[&a, &b]);
        assert_eq!(g.episodes, 2);
        assert!((g.sr - 0.5).abs() < 1e-12);
        assert!((g.spl - 0.25).abs() < 1e-12);
        assert!((g.ddr - 0.45).abs() < 1e-12);
        assert_eq!(g.mean_steps, 10.0);
        let empty = aggregate(&[]);
        assert!(!empty.sr.is_nan() && empty.episodes == 0);
        let by = aggregate_by([("lb", &a), ("random", &b), ("lb", &b)]);
        assert_eq!(by["lb"].episodes, 2);
        assert_eq!(by["random"].sr, 0.0);
    }

    #[test]
    fn aggregate_intervals() {
        let a = ep(true, 20.0, 40.0, 2.0);
        let b = ep(false, 20.0, 60.0, 20.0);
        let rows: Vec<&EpisodeOutcome> = std::iter::repeat_n(&a, 8).chain(std::iter::repeat_n(&b, 2)).collect();
        let g = aggregate(&rows);
        assert_eq!((g.successes, g.episodes), (8, 10));
        let w = g.sr_ci.unwrap();
        assert!((w.lo - 0.4902).abs() < 1e-3 && (w.hi - 0.9433).abs() < 1e-3, "Wilson 8/10: {w:?}");
        assert_eq!(g.sr_stop_ci.unwrap().lo, 0.0);
        // SPL is 0.5 on 8 episodes and 0 on 2: the bootstrap interval brackets 0.4 inside [0, 0.5].
        let s = g.spl_ci.unwrap();
        assert!(s.lo < 0.4 && 0.4 < s.hi && s.lo >= 0.0 && s.hi <= 0.5, "{s:?}");
        assert!(g.spl_geodesic_ci.is_some() && g.ddr_ci.is_some());
        assert_eq!(aggregate(&rows), g, "deterministic");
        assert_eq!(aggregate(&[]).sr_ci, None);
    }

    #[test]
    fn rosano_cells() {
        let c = rosano_cell(&[Some(10), Some(150), None, Some(90)], 5000, 100);
        assert!((c.capped_mean_steps - (10.0 + 150.0 + 5000.0 + 90.0) / 4.0).abs() < 1e-9);
        assert_eq!((c.successes, c.reached, c.episodes), (2, 3, 4));
        assert!((c.sr - 0.5).abs() < 1e-12);
        assert_eq!(c.mean_steps_successes, Some(50.0));
        assert!((c.mean_steps_reached.unwrap() - 250.0 / 3.0).abs() < 1e-9);
        let w = c.sr_ci.unwrap();
        assert!(w.lo < 0.5 && w.hi > 0.5);
        let e = rosano_cell(&[], 5000, 100);
        assert_eq!((e.capped_mean_steps, e.sr, e.mean_steps_reached, e.sr_ci), (0.0, 0.0, None, None));
        // No episode reached: the capped mean is the budget, the reached mean does not exist.
        let f = rosano_cell(&[None, None], 5000, 100);
        assert_eq!((f.capped_mean_steps, f.mean_steps_reached, f.successes), (5000.0, None, 0));
    }
}
