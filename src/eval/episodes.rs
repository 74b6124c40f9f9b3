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

    /// Open distance interval (metres) of the bin.
    pub fn range_m(self) -> (f64, f64) {
        match self {
            Difficulty::Easy => (15.0, 40.0),
            Difficulty::Medium => (40.0, 80.0),
            Difficulty::Hard => (80.0, f64::INFINITY),
        }
    }

    /// The bin of a start-goal Euclidean distance, `None` when it falls in no bin (<= 15 m or
    /// exactly on a boundary, as the paper's strict inequalities say).
    pub fn of_distance(d: f64) -> Option<Difficulty> {
        Difficulty::ALL.into_iter().find(|b| {
            let (lo, hi) = b.range_m();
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
    pub geodesic_distance: Option<f64>,
    pub euclidean_distance: f64,
    /// IG-Net bin, or absent under the Rosano protocol.
    pub difficulty: Option<Difficulty>,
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
    let mut rng = ChaCha8Rng::seed_from_u64(s.seed);
    let mut episodes = Vec::new();
    let mut rejected = std::collections::BTreeMap::new();
    for bin in Difficulty::ALL {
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
            if Difficulty::of_distance(d) != Some(bin) {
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
    Ok(EpisodeSet { protocol: "ignet".into(), seed: s.seed, max_steps: s.max_steps, episodes, rejected_by_oracle: rejected })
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
        info: EpisodeInfo { geodesic_distance: geo, euclidean_distance: d, difficulty: bin },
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
    fn too_small_a_map_is_a_clear_error() {
        let c = line_of_states(30); // no pair beyond 29 m: medium and hard are impossible
        let e = sample_ignet(&c, &settings(1), |a, b| Some((1, a.pose.planar_distance(&b.pose)))).unwrap_err();
        assert_eq!(e.bin, "medium");
        assert!(e.to_string().contains("too small"));
    }
}
