//! Navigation metrics.
//!
//! IG-Net (sec. 5): success rate SR; SPL = (1/N) sum S_i d_i / max(d_i, p_i) with d_i the
//! Euclidean start-goal distance (the paper's choice; the geodesic variant is reported beside it)
//! and p_i the trajectory length in metres (turns add nothing); DDR = (d_0 - d_min) / d_0.
//! Rosano et al. (sec. 4): average number of steps and success = goal reached within a step threshold.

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
    /// Geodesic (shortest-path) start-goal distance in metres, when known.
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
    pub fn spl_geodesic(&self) -> Option<f64> {
        self.geodesic_distance.map(|g| spl(self.success, g, self.path_length_m))
    }
    pub fn ddr(&self) -> f64 {
        ddr(self.euclidean_distance, self.min_distance)
    }
}

/// Means over a group of episodes (one agent, one difficulty bin).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    pub episodes: usize,
    pub sr: f64,
    pub sr_stop: f64,
    pub spl: f64,
    /// Mean geodesic SPL over the episodes whose geodesic distance is known.
    pub spl_geodesic: Option<f64>,
    pub ddr: f64,
    pub mean_steps: f64,
}

pub fn aggregate(outcomes: &[&EpisodeOutcome]) -> Aggregate {
    let n = outcomes.len();
    if n == 0 {
        return Aggregate::default();
    }
    let nf = n as f64;
    let mean = |f: &dyn Fn(&EpisodeOutcome) -> f64| outcomes.iter().map(|o| f(o)).sum::<f64>() / nf;
    let geo: Vec<f64> = outcomes.iter().filter_map(|o| o.spl_geodesic()).collect();
    Aggregate {
        episodes: n,
        sr: mean(&|o| o.success as u8 as f64),
        sr_stop: mean(&|o| o.success_stop as u8 as f64),
        spl: mean(&|o| o.spl()),
        spl_geodesic: (!geo.is_empty()).then(|| geo.iter().sum::<f64>() / geo.len() as f64),
        ddr: mean(&|o| o.ddr()),
        mean_steps: mean(&|o| o.steps as f64),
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

/// Rosano et al.'s Table 3 cell: average steps over all episodes (a failed episode counts its
/// full step budget) and the success rate at a step threshold (100 in the paper).
pub fn rosano_cell(steps_to_goal: &[Option<u32>], max_steps: u32, threshold: u32) -> (f64, f64) {
    if steps_to_goal.is_empty() {
        return (0.0, 0.0);
    }
    let n = steps_to_goal.len() as f64;
    let avg = steps_to_goal.iter().map(|s| s.unwrap_or(max_steps) as f64).sum::<f64>() / n;
    let sr = steps_to_goal.iter().filter(|s| matches!(s, Some(k) if *k <= threshold)).count() as f64 / n;
    (avg, sr)
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn rosano_cells() {
        let (avg, sr) = rosano_cell(&[Some(10), Some(150), None], 5000, 100);
        assert!((avg - (10.0 + 150.0 + 5000.0) / 3.0).abs() < 1e-9);
        assert!((sr - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(rosano_cell(&[], 5000, 100), (0.0, 0.0));
    }
}
