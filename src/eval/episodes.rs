//! Episode sets: generated once from a seed, saved as habitat-style JSON, replayed by every agent.
//!
//! Each episode follows habitat's `PointNav`/`ImageNav` layout (`episode_id`, `scene_id`,
//! `start_position`, `start_rotation` as a quaternion (x, y, z, w), `goals: [{position, radius}]`,
//! `info: {geodesic_distance, euclidean_distance, difficulty}`), with the goal image path and the
//! grid states added. Positions are in vloc's frame (metres, z up), not habitat's y-up frame.

use super::EvalError;
use crate::geometry::Pose;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// IG-Net's difficulty bins (sec. 5 / A.2), read in metres: ShooterGame units are centimetres,
/// so 1500 < D0 < 4000 becomes 15 < D0 < 40 m.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Difficulty {
    Easy,
    Medium,
    Hard,
}

impl Difficulty {
    pub const ALL: [Difficulty; 3] = [Difficulty::Easy, Difficulty::Medium, Difficulty::Hard];

    /// The paper's bin edges in metres: easy (15, 40), medium (40, 80), hard (80, inf).
    pub const PAPER_EDGES_M: [f64; 3] = [15.0, 40.0, 80.0];

    /// Open distance interval of the bin with other edges `[easy_lo, medium_lo, hard_lo]`
    /// (small test maps cannot hold 80 m pairs; the paper's edges are the default).
    pub fn range_in(self, edges: [f64; 3]) -> (f64, f64) {
        match self {
            Difficulty::Easy => (edges[0], edges[1]),
            Difficulty::Medium => (edges[1], edges[2]),
            Difficulty::Hard => (edges[2], f64::INFINITY),
        }
    }

    /// The bin of a start-goal Euclidean distance, `None` when it falls in no bin (<= 15 m or
    /// exactly on a boundary, as the paper's strict inequalities say).
    pub fn of_distance(d: f64) -> Option<Difficulty> {
        Self::of_distance_in(d, Self::PAPER_EDGES_M)
    }

    /// `of_distance` with other bin edges.
    pub fn of_distance_in(d: f64, edges: [f64; 3]) -> Option<Difficulty> {
        Difficulty::ALL.into_iter().find(|b| {
            let (lo, hi) = b.range_in(edges);
            d > lo && d < hi
        })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Difficulty::Easy => "easy",
            Difficulty::Medium => "medium",
            Difficulty::Hard => "hard",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    pub position: [f64; 3],
    /// Success radius in metres.
    pub radius: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    /// habitat-lab's DistanceToGoal at reset: the geodesic distance in metres from the start
    /// to the nearest state inside the success region (IG-Net protocol: within the radius of
    /// the goal position; Rosano: the goal state itself). SPL-geo divides by it.
    pub geodesic_distance: Option<f64>,
    pub euclidean_distance: f64,
    /// IG-Net bin, or absent under the Rosano protocol.
    pub difficulty: Option<Difficulty>,
    /// Rosano et al.'s multi-target test (sec. 4.2): the goal's distance in steps from the
    /// nearest training target of the learned agents (0 = a training target).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_distance: Option<u32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub episode_id: String,
    pub scene_id: String,
    pub start_position: [f64; 3],
    /// Quaternion (x, y, z, w) of the start heading about +z.
    pub start_rotation: [f64; 4],
    pub goals: Vec<Goal>,
    pub info: EpisodeInfo,
    /// Goal heading in degrees (the goal image's view direction).
    pub goal_yaw_deg: f64,
    /// Path of the goal image, relative to the episode file's directory or absolute.
    pub goal_image: Option<String>,
    pub start_state: Option<u32>,
    pub goal_state: Option<u32>,
}

/// Quaternion (x, y, z, w) of a rotation by `yaw` about +z.
pub fn yaw_to_quat(yaw: f64) -> [f64; 4] {
    let (s, c) = (yaw / 2.0).sin_cos();
    [0.0, 0.0, s, c]
}

/// Yaw about +z of a quaternion (x, y, z, w).
pub fn quat_to_yaw(q: [f64; 4]) -> f64 {
    let [x, y, z, w] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

impl Episode {
    pub fn start_pose(&self) -> Pose {
        let [x, y, z] = self.start_position;
        Pose::new(x, y, z, quat_to_yaw(self.start_rotation))
    }
    pub fn goal_pose(&self) -> Pose {
        let [x, y, z] = self.goals[0].position;
        Pose::from_degrees(x, y, z, self.goal_yaw_deg)
    }
}

/// A saved set of episodes with the settings that produced it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSet {
    pub protocol: String,
    pub seed: u64,
    pub max_steps: u32,
    pub episodes: Vec<Episode>,
    /// Per bin: candidate pairs in the bin that the oracle filter rejected.
    #[serde(default)]
    pub rejected_by_oracle: std::collections::BTreeMap<String, u64>,
    /// IG-Net bin edges in metres when not the paper's (absent = the paper's 15/40/80 m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bin_edges_m: Option<[f64; 3]>,
    /// Bins the map cannot hold at all (no pair of states that far apart), with the reason.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub impossible_bins: std::collections::BTreeMap<String, String>,
}

impl EpisodeSet {
    pub fn save(&self, path: &Path) -> Result<(), EvalError> {
        let bytes = serde_json::to_vec_pretty(self).expect("episode set serialises");
        crate::util::write_atomic(path, &bytes).map_err(|e| EvalError::Io { path: path.display().to_string(), source: e })
    }

    pub fn load(path: &Path) -> Result<Self, EvalError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| EvalError::Io { path: p.clone(), source: e })?;
        let set: EpisodeSet = serde_json::from_slice(&bytes)
            .map_err(|e| EvalError::EpisodeFile { path: p.clone(), message: format!("not a vloc episode set: {e}") })?;
        for ep in &set.episodes {
            let bad = |m: &str| EvalError::EpisodeFile { path: p.clone(), message: format!("episode '{}': {m}", ep.episode_id) };
            if ep.goals.is_empty() {
                return Err(bad("no goals"));
            }
            let finite = ep.start_position.iter().chain(&ep.start_rotation).chain(&ep.goals[0].position).all(|v| v.is_finite());
            if !finite || !ep.goal_yaw_deg.is_finite() || !(ep.goals[0].radius > 0.0) {
                return Err(bad("non-finite position/rotation or non-positive radius"));
            }
        }
        Ok(set)
    }
}

/// A candidate start or goal: a grid state and its pose.
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    pub state: u32,
    pub pose: Pose,
}

/// Settings of IG-Net-protocol sampling.
#[derive(Debug, Clone)]
pub struct IgnetSampling {
    pub per_bin: usize,
    pub seed: u64,
    pub max_steps: u32,
    pub success_radius: f64,
    pub scene_id: String,
    /// Draws allowed per requested episode before the bin is declared impossible on this map.
    pub max_draws_per_episode: usize,
    /// Bin edges `[easy_lo, medium_lo, hard_lo]` in metres (`Difficulty::PAPER_EDGES_M`).
    pub bin_edges_m: [f64; 3],
}

#[derive(Debug, thiserror::Error)]
#[error("bin '{bin}': only {found} of {wanted} start-goal pairs found after {draws} draws ({rejected} rejected by the oracle filter); the map may be too small for this bin")]
pub struct BinTooSparse {
    pub bin: &'static str,
    pub found: usize,
    pub wanted: usize,
    pub draws: usize,
    pub rejected: u64,
}

/// Sample IG-Net-protocol episodes: uniform start/goal states, binned by Euclidean distance,
/// kept only if the oracle can complete them within the step limit (so the oracle is the
/// ceiling). `oracle` returns the oracle's steps to get within the success radius and the
/// geodesic distance in metres, or `None` when the goal is unreachable.
pub fn sample_ignet(
    candidates: &[Candidate],
    s: &IgnetSampling,
    oracle: impl Fn(&Candidate, &Candidate) -> Option<(u32, f64)>,
) -> Result<EpisodeSet, BinTooSparse> {
    sample_ignet_held_out(candidates, s, |_, _| true, oracle)
}

/// `sample_ignet` with a held-out rule: a drawn pair of the right bin is kept only when
/// `held_out(start, goal)` (e.g. not on one training trajectory), before the oracle filter.
/// Refused pairs do not count as the oracle's rejections.
pub fn sample_ignet_held_out(
    candidates: &[Candidate],
    s: &IgnetSampling,
    held_out: impl Fn(&Candidate, &Candidate) -> bool,
    oracle: impl Fn(&Candidate, &Candidate) -> Option<(u32, f64)>,
) -> Result<EpisodeSet, BinTooSparse> {
    let mut rng = ChaCha8Rng::seed_from_u64(s.seed);
    let mut episodes = Vec::new();
    let mut rejected = std::collections::BTreeMap::new();
    let mut impossible = std::collections::BTreeMap::new();
    let dmax = max_planar_distance(candidates);
    for bin in Difficulty::ALL {
        let (lo, _) = bin.range_in(s.bin_edges_m);
        if dmax <= lo {
            // Not rare but impossible: skipped (reported), unlike a bin that is merely sparse.
            impossible.insert(bin.as_str().to_string(), format!("no two states are more than {lo} m apart (the largest distance is {dmax:.1} m)"));
            continue;
        }
        let mut found = 0usize;
        let mut rej = 0u64;
        let mut draws = 0usize;
        let budget = s.max_draws_per_episode.max(1) * s.per_bin.max(1);
        while found < s.per_bin {
            if draws >= budget || candidates.len() < 2 {
                return Err(BinTooSparse { bin: bin.as_str(), found, wanted: s.per_bin, draws, rejected: rej });
            }
            draws += 1;
            let a = &candidates[rng.random_range(0..candidates.len())];
            let b = &candidates[rng.random_range(0..candidates.len())];
            let d = a.pose.planar_distance(&b.pose);
            if Difficulty::of_distance_in(d, s.bin_edges_m) != Some(bin) || !held_out(a, b) {
                continue;
            }
            match oracle(a, b) {
                Some((steps, geo)) if steps <= s.max_steps => {
                    episodes.push(make_episode(format!("{}-{found:03}", bin.as_str()), s, a, b, d, Some(geo), Some(bin)));
                    found += 1;
                }
                _ => rej += 1,
            }
        }
        rejected.insert(bin.as_str().to_string(), rej);
    }
    if episodes.is_empty() {
        return Err(BinTooSparse { bin: "all", found: 0, wanted: s.per_bin, draws: 0, rejected: 0 });
    }
    let bin_edges_m = (s.bin_edges_m != Difficulty::PAPER_EDGES_M).then_some(s.bin_edges_m);
    Ok(EpisodeSet {
        protocol: "ignet".into(),
        seed: s.seed,
        max_steps: s.max_steps,
        episodes,
        rejected_by_oracle: rejected,
        bin_edges_m,
        impossible_bins: impossible,
    })
}

/// The largest planar distance between two candidates (over distinct positions).
fn max_planar_distance(c: &[Candidate]) -> f64 {
    let mut pts: Vec<(f64, f64)> = c.iter().map(|c| (c.pose.x, c.pose.y)).collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    pts.dedup();
    let mut best = 0.0f64;
    for (i, a) in pts.iter().enumerate() {
        for b in &pts[i + 1..] {
            best = best.max((a.0 - b.0).hypot(a.1 - b.1));
        }
    }
    best
}

/// Settings of Rosano-protocol sampling.
#[derive(Debug, Clone)]
pub struct RosanoSampling {
    pub episodes: usize,
    pub seed: u64,
    pub max_steps: u32,
    pub scene_id: String,
    /// Goal radius written to the episode file (the protocol itself needs the goal state).
    pub goal_radius: f64,
    /// Draws allowed per requested episode before the map is declared unusable.
    pub max_draws_per_episode: usize,
}

/// Sample Rosano-protocol episodes: uniform start and goal grid states (distinct), kept when
/// the goal state is reachable from the start (`geodesic` returns the shortest-path length in
/// metres, `None` when unreachable). Unreachable draws are counted under "unreachable".
pub fn sample_rosano(
    candidates: &[Candidate],
    s: &RosanoSampling,
    geodesic: impl Fn(&Candidate, &Candidate) -> Option<f64>,
) -> Result<EpisodeSet, BinTooSparse> {
    let mut rng = ChaCha8Rng::seed_from_u64(s.seed);
    let mut episodes = Vec::with_capacity(s.episodes);
    let (mut draws, mut rej) = (0usize, 0u64);
    let budget = s.max_draws_per_episode.max(1) * s.episodes.max(1);
    let settings = IgnetSampling {
        per_bin: s.episodes,
        seed: s.seed,
        max_steps: s.max_steps,
        success_radius: s.goal_radius,
        scene_id: s.scene_id.clone(),
        max_draws_per_episode: s.max_draws_per_episode,
        bin_edges_m: Difficulty::PAPER_EDGES_M,
    };
    while episodes.len() < s.episodes {
        if draws >= budget || candidates.len() < 2 {
            return Err(BinTooSparse { bin: "all", found: episodes.len(), wanted: s.episodes, draws, rejected: rej });
        }
        draws += 1;
        let a = &candidates[rng.random_range(0..candidates.len())];
        let b = &candidates[rng.random_range(0..candidates.len())];
        if a.state == b.state {
            continue;
        }
        match geodesic(a, b) {
            Some(g) => {
                let d = a.pose.planar_distance(&b.pose);
                episodes.push(make_episode(format!("rosano-{:03}", episodes.len()), &settings, a, b, d, Some(g), None));
            }
            None => rej += 1,
        }
    }
    let rejected = std::collections::BTreeMap::from([("unreachable".to_string(), rej)]);
    Ok(EpisodeSet { protocol: "rosano".into(), seed: s.seed, max_steps: s.max_steps, episodes, rejected_by_oracle: rejected, bin_edges_m: None, impossible_bins: Default::default() })
}

/// A Rosano-protocol episode from `a` to `b` (`geo`: the shortest path in metres), tagged with
/// the goal's distance from the training targets.
pub fn rosano_episode(id: String, scene_id: &str, a: &Candidate, b: &Candidate, geo: f64, goal_radius: f64, max_steps: u32, target_distance: u32) -> Episode {
    let s = IgnetSampling {
        per_bin: 1,
        seed: 0,
        max_steps,
        success_radius: goal_radius,
        scene_id: scene_id.to_string(),
        max_draws_per_episode: 1,
        bin_edges_m: Difficulty::PAPER_EDGES_M,
    };
    let mut e = make_episode(id, &s, a, b, a.pose.planar_distance(&b.pose), Some(geo), None);
    e.info.target_distance = Some(target_distance);
    e
}

fn make_episode(
    id: String,
    s: &IgnetSampling,
    a: &Candidate,
    b: &Candidate,
    d: f64,
    geo: Option<f64>,
    bin: Option<Difficulty>,
) -> Episode {
    Episode {
        episode_id: id,
        scene_id: s.scene_id.clone(),
        start_position: [a.pose.x, a.pose.y, a.pose.z],
        start_rotation: yaw_to_quat(a.pose.yaw),
        goals: vec![Goal { position: [b.pose.x, b.pose.y, b.pose.z], radius: s.success_radius }],
        info: EpisodeInfo { geodesic_distance: geo, euclidean_distance: d, difficulty: bin, target_distance: None },
        goal_yaw_deg: b.pose.yaw_deg(),
        goal_image: None,
        start_state: Some(a.state),
        goal_state: Some(b.state),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line_of_states(n: u32) -> Vec<Candidate> {
        (0..n).map(|i| Candidate { state: i, pose: Pose::new(i as f64, 0.0, 0.0, 0.0) }).collect()
    }

    fn settings(seed: u64) -> IgnetSampling {
        IgnetSampling {
            per_bin: 5,
            seed,
            max_steps: 200,
            success_radius: 8.0,
            scene_id: "test".into(),
            max_draws_per_episode: 2000,
            bin_edges_m: Difficulty::PAPER_EDGES_M,
        }
    }

    #[test]
    fn bins_follow_the_paper_in_metres() {
        assert_eq!(Difficulty::of_distance(15.0), None);
        assert_eq!(Difficulty::of_distance(15.1), Some(Difficulty::Easy));
        assert_eq!(Difficulty::of_distance(40.0), None);
        assert_eq!(Difficulty::of_distance(79.9), Some(Difficulty::Medium));
        assert_eq!(Difficulty::of_distance(500.0), Some(Difficulty::Hard));
    }

    #[test]
    fn quaternion_round_trip() {
        for deg in [-179.0f64, -90.0, 0.0, 45.0, 180.0] {
            let y = deg.to_radians();
            assert!(crate::geometry::angle_diff(quat_to_yaw(yaw_to_quat(y)), y).abs() < 1e-12);
        }
    }

    #[test]
    fn sampling_is_seeded_filtered_and_saved() {
        let c = line_of_states(200);
        // The oracle walks the line: steps = distance, geodesic = distance; reject > 150 steps.
        let oracle = |a: &Candidate, b: &Candidate| {
            let d = a.pose.planar_distance(&b.pose);
            Some((d as u32, d))
        };
        let mut s = settings(7);
        s.max_steps = 150;
        let a = sample_ignet(&c, &s, oracle).unwrap();
        let b = sample_ignet(&c, &s, oracle).unwrap();
        assert_eq!(a, b, "same seed, same set");
        assert_eq!(a.episodes.len(), 15);
        assert!(a.episodes.iter().all(|e| e.info.euclidean_distance <= 150.0));
        assert!(a.rejected_by_oracle["hard"] > 0, "hard pairs beyond 150 m must be rejected");
        let other = sample_ignet(&c, &settings(8), oracle).unwrap();
        assert_ne!(a.episodes, other.episodes);
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("episodes.json");
        a.save(&p).unwrap();
        assert_eq!(EpisodeSet::load(&p).unwrap(), a);
        std::fs::write(&p, b"{\"episodes\": 3}").unwrap();
        assert!(EpisodeSet::load(&p).unwrap_err().to_string().contains("not a vloc episode set"));
    }

    #[test]
    fn custom_bin_edges_and_rosano_sampling() {
        assert_eq!(Difficulty::of_distance_in(3.0, [2.0, 4.0, 6.0]), Some(Difficulty::Easy));
        assert_eq!(Difficulty::of_distance_in(7.0, [2.0, 4.0, 6.0]), Some(Difficulty::Hard));
        let c = line_of_states(12);
        let mut s = settings(3);
        s.bin_edges_m = [2.0, 4.0, 6.0];
        let set = sample_ignet(&c, &s, |a, b| Some((1, a.pose.planar_distance(&b.pose)))).unwrap();
        assert_eq!(set.bin_edges_m, Some([2.0, 4.0, 6.0]));
        assert!(set.episodes.iter().all(|e| e.info.euclidean_distance > 2.0));
        let r = RosanoSampling { episodes: 20, seed: 1, max_steps: 5000, scene_id: "t".into(), goal_radius: 0.5, max_draws_per_episode: 100 };
        // Only forward along the line is reachable: half of the distinct pairs are rejected.
        let reach = |a: &Candidate, b: &Candidate| (b.state > a.state).then(|| (b.state - a.state) as f64);
        let x = sample_rosano(&c, &r, reach).unwrap();
        assert_eq!(x, sample_rosano(&c, &r, reach).unwrap(), "seeded");
        assert_eq!(x.episodes.len(), 20);
        assert!(x.episodes.iter().all(|e| e.goal_state > e.start_state && e.info.difficulty.is_none()));
        assert!(x.rejected_by_oracle["unreachable"] > 0);
    }

    #[test]
    fn the_held_out_rule_refuses_pairs_before_the_oracle() {
        let c = line_of_states(12);
        let mut s = settings(3);
        s.bin_edges_m = [2.0, 4.0, 6.0];
        // A "training trajectory" covers states 0..9: no episode may have both ends on it.
        let on_training = |a: &Candidate, b: &Candidate| a.state < 9 && b.state < 9;
        let set = sample_ignet_held_out(&c, &s, |a, b| !on_training(a, b), |a, b| Some((1, a.pose.planar_distance(&b.pose)))).unwrap();
        assert!(set.episodes.iter().all(|e| !(e.start_state.unwrap() < 9 && e.goal_state.unwrap() < 9)));
        // The unfiltered sampler does draw such pairs with this seed, so the rule did something.
        let all = sample_ignet(&c, &s, |a, b| Some((1, a.pose.planar_distance(&b.pose)))).unwrap();
        assert!(all.episodes.iter().any(|e| e.start_state.unwrap() < 9 && e.goal_state.unwrap() < 9));
        // Refusals are not the oracle's rejections.
        assert!(set.rejected_by_oracle.values().all(|&v| v == 0));
    }

    #[test]
    fn too_small_a_map_is_a_clear_error() {
        // No pair beyond 29 m: medium and hard are impossible (skipped and reported).
        let c = line_of_states(30);
        let set = sample_ignet(&c, &settings(1), |a, b| Some((1, a.pose.planar_distance(&b.pose)))).unwrap();
        assert_eq!(set.episodes.len(), 5);
        assert!(set.impossible_bins["medium"].contains("29.0 m") && set.impossible_bins.contains_key("hard"));
        // A bin that exists but that the oracle filter empties is an error, not a skip.
        let e = sample_ignet(&c, &settings(1), |a, b| {
            let d = a.pose.planar_distance(&b.pose);
            (d <= 15.0).then_some((1, d))
        })
        .unwrap_err();
        assert_eq!(e.bin, "easy");
        assert!(e.to_string().contains("too small"));
        // Nothing in any bin.
        assert!(sample_ignet(&line_of_states(10), &settings(1), |_, _| Some((1, 1.0))).is_err());
    }
}
