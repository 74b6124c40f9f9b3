//! Pose refinement after retrieval: direct alignment of the query with its top-k database
//! images, using the database's depth (an RGB-D posed-image set: a `depth` column in
//! `poses.csv` and the set's own `camera.json`, see [`crate::dataset::camera`]).
//!
//! Retrieval can only answer with a database pose, and on Freedoom MAP01 the median nearest
//! database image of the same heading is ~5 m from a query. Here each retrieved image is warped
//! into the query with its depth and a hypothesised relative pose, and the pose that makes the
//! warp agree best with the query is the answer: a pose that is *not* a database pose.
//!
//! Motion model (what the estimator assumes of a set):
//! - a **planar camera with a fixed pitch and roll**: query and database cameras differ by a
//!   translation on the floor (dx, dy), a rotation about the vertical (dyaw) and an eye-height
//!   difference (dz), nothing else. Both optical axes are horizontal, i.e. the pitch and roll
//!   are zero (a camera tilted the same way everywhere, as a robot's, breaks the model too:
//!   its image rows are then not level). A set that violates this (a hand-held camera: 7-Scenes)
//!   is still refined, but a pitch or roll difference between the query and its database image
//!   is a warp the model cannot express: the correlation of the true pose drops, a wrong
//!   hypothesis can outscore it, and the error grows with the tilt (measured on the synthetic
//!   room, docs/localization.md); the estimate is still a pose, its score says how well it fits;
//! - pinhole intrinsics shared by every image of the set (`camera.json`: fx, fy, cx, cy);
//!   planar depth (along the optical axis), 0 = unknown;
//! - a database pixel (u, v) with depth Z is the point `ahead = Z, left = -(u - cx) Z / fx` in
//!   the database camera's floor frame, at image height `(v - cy) Z / fy`; the query camera
//!   sits at `relative(query, db) = (dx ahead, dy left, dyaw, dz)`, so the point lands at
//!   `u' = cx - fx left' / ahead'`, `v' = cy + ((v - cy) Z + fy dz) / ahead'`, where
//!   (ahead', left') is the offset rotated by -dyaw. Without dz the vertical focal length
//!   cancels; pixel (i, j) has its centre at (i + 0.5, j + 0.5).
//!
//! Cost: zero-mean normalised cross-correlation (NCC) between the database pixels and the query
//! sampled (bilinearly) at their warped positions, both images first *locally* normalised
//! (5x5 mean and standard deviation removed per pyramid level). Doom's light diminishing darkens
//! a surface with distance, so the same wall seen from 1 m and from 4 m differs by a smooth
//! gain; the local normalisation removes it. Score = NCC x sqrt(share of the points that land
//! inside the query), so a hypothesis cannot win by pushing most points out of view.
//!
//! Search, per candidate (coarse to fine, [`search`]): an exhaustive grid over (dx, dy, dyaw, dz)
//! at 1/8 resolution for a wide basin, scored on a cylindrical resampling of the query where a
//! yaw is a column shift ([`cylinder`]); the best few grid cells refined by a pattern search
//! (coordinate steps, halved when no step improves) at 1/8 and 1/4, the best of them at 1/2
//! resolution if the candidate's 1/4 score is within `prune` of the best candidate's. A
//! candidate whose 1/4 score reaches `stop` ends the search: the ones ranked after it are not
//! aligned. The candidate with the best final score gives the pose; its score (clamped to
//! [0, 1]) is the confidence.

mod cylinder;
mod pyramid;
mod kernels;
mod search;

pub use pyramid::{Depth, Grey, Intrinsics, Keyframe, QueryPyramid};
pub use cylinder::Cylinder;
pub use search::StageCpu;

use super::Match;
use crate::dataset::{DatasetError, PosedImageSet};
use crate::geometry::Pose;
use image::RgbImage;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    #[error("{path}: no depth column in poses.csv: the refine estimator needs an RGB-D posed-image set (a depth column and camera.json beside poses.csv); a Freedoom export that predates depth images: re-export with `vloc doom export` (it writes loc/depth/*.png) and rebuild the index, or use --estimator top1|consensus")]
    NoDepth { path: String },
    #[error("{path}: the database has no entry for index image '{image}' (is the index built from this directory? pass --database DIR)")]
    MissingEntry { path: String, image: String },
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("the index records no database directory: pass --database DIR (the posed-image set it was built from)")]
    NoDatabase,
    #[error("{path}: depth image is {actual}, expected 16-bit greyscale {expected}")]
    DepthFormat { path: String, expected: String, actual: String },
    #[error("query image is {actual}, expected {expected} (the database's image size: the camera model must match)")]
    QuerySize { expected: String, actual: String },
    #[error("invalid refinement parameter {name} = {value}: expected {expected}")]
    Param { name: String, value: String, expected: String },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

impl RefineError {
    pub fn is_bad_input(&self) -> bool {
        true
    }
}

/// Tuning of the refinement (defaults measured on MAP01; see docs/localization.md).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefineParams {
    /// Retrieved images aligned per query (the first `candidates` of the top-k).
    pub candidates: usize,
    /// Coarse grid half-width in metres (dx and dy) and its step.
    pub grid_m: f64,
    pub grid_step_m: f64,
    /// Coarse grid half-width in yaw (radians) and its step.
    pub grid_yaw: f64,
    pub grid_yaw_step: f64,
    /// Coarse grid half-width and step of the eye-height difference (m): stairs and lifts put
    /// the query on another floor height than its database image.
    pub grid_dz_m: f64,
    pub grid_dz_step_m: f64,
    /// Best coarse cells re-scored at 1/4 resolution before choosing the seeds.
    pub rescore: usize,
    /// Grid cells refined further per candidate.
    pub seeds: usize,
    /// Points kept per pyramid level (1/2, 1/4, 1/8 resolution).
    pub max_points: [usize; 3],
    /// A hypothesis needs at least this share of the points inside the query.
    pub min_overlap: f64,
    /// Verification: the best `expand` distinct hypotheses are re-aligned (no grid) against
    /// up to `expand_images` database images near them (within `expand_radius_m` and
    /// `expand_yaw`) that retrieval did not return; the best score wins.
    pub expand: usize,
    pub expand_images: usize,
    pub expand_radius_m: f64,
    pub expand_yaw: f64,
    /// Early rejection: a candidate (or verification image) whose best 1/4-resolution score is
    /// more than `prune` below the best one so far is not searched at 1/2 resolution (infinite =
    /// every candidate is).
    pub prune: f64,
    /// Early exit: once a candidate's best 1/4-resolution score reaches `stop`, the candidates
    /// ranked after it are not aligned (infinite = every candidate is). A score that high is a
    /// match the later candidates rarely beat: on MAP01 the median error moved by < 1 cm at 0.6
    /// while the mean CPU time fell by a fifth (docs/measurements.md).
    pub stop: f64,
    /// The vector kernels where the CPU has them, AVX-512 or else AVX2 (false: the portable
    /// ones, the speed before the vector kernels; the results agree up to rounding).
    pub simd: bool,
}

impl Default for RefineParams {
    fn default() -> Self {
        Self {
            candidates: 10,
            grid_m: 3.0,
            grid_step_m: 0.5,
            grid_yaw: 45f64.to_radians(),
            grid_yaw_step: 5f64.to_radians(),
            grid_dz_m: 0.6,
            grid_dz_step_m: 0.6,
            rescore: 24,
            seeds: 3,
            // 150 coarse points: the grid's cost is linear in them, and its best cells are
            // re-scored with 1,200 (300 measured the same median error within 1 cm).
            max_points: [2500, 1200, 150],
            min_overlap: 0.15,
            expand: 3,
            expand_images: 3,
            expand_radius_m: 2.5,
            expand_yaw: 40f64.to_radians(),
            prune: 0.1,
            stop: 0.6,
            simd: true,
        }
    }
}

impl RefineParams {
    /// Named configurations (`vloc bench refine --configs`): `default`; `baseline`, the search
    /// as it was before the changes measured in docs/localization.md (portable kernels, 300
    /// coarse points, every candidate aligned); `exhaustive`, that search with the vector kernels.
    pub fn preset(name: &str) -> Result<Self, RefineError> {
        match name {
            "default" => Ok(Self::default()),
            "baseline" => Ok(Self { simd: false, ..Self::exhaustive() }),
            "exhaustive" => Ok(Self::exhaustive()),
            _ => Err(RefineError::Param { name: "preset".into(), value: name.into(), expected: "default, baseline or exhaustive".into() }),
        }
    }

    /// The search before the early exit and the smaller coarse level (docs/measurements.md):
    /// 300 points at 1/8 resolution, every candidate aligned.
    fn exhaustive() -> Self {
        Self { max_points: [2500, 1200, 300], stop: f64::INFINITY, ..Self::default() }
    }

    pub fn validate(&self) -> Result<(), RefineError> {
        let bad = |name: &str, value: String, expected: &str| Err(RefineError::Param { name: name.into(), value, expected: expected.into() });
        if self.candidates == 0 {
            return bad("candidates", "0".into(), "at least 1");
        }
        if !(self.grid_step_m > 0.0 && self.grid_m >= 0.0 && self.grid_yaw >= 0.0 && self.grid_yaw_step > 0.0) {
            return bad("grid", format!("{} m / {} m, {} / {} rad", self.grid_m, self.grid_step_m, self.grid_yaw, self.grid_yaw_step), "half-widths >= 0 and steps > 0");
        }
        if !(self.grid_dz_m >= 0.0 && self.grid_dz_step_m > 0.0) {
            return bad("grid_dz", format!("{} / {} m", self.grid_dz_m, self.grid_dz_step_m), "half-width >= 0 and step > 0");
        }
        if self.seeds == 0 || self.rescore < self.seeds || self.max_points.contains(&0) {
            return bad("seeds/max_points", format!("{} / {:?}", self.seeds, self.max_points), "at least 1");
        }
        if !(self.prune >= 0.0) {
            return bad("prune", self.prune.to_string(), ">= 0 (infinity: no pruning)");
        }
        if !(self.stop > 0.0) {
            return bad("stop", self.stop.to_string(), "> 0 (infinity: every candidate aligned)");
        }
        if !(0.0..1.0).contains(&self.min_overlap) {
            return bad("min_overlap", self.min_overlap.to_string(), "in [0, 1)");
        }
        Ok(())
    }
}

/// Pyramid levels used (0 = full resolution): alignment stops at 1/2 resolution, where one
/// pixel is ~0.6 deg of yaw on a 224-pixel Freedoom view, well inside the accuracy asked for.
const LEVELS: [u32; 3] = [1, 2, 3];
const COARSE: usize = 2; // index into LEVELS of the grid-search level (1/8)
/// Window radius of the local normalisation and its floor on the standard deviation (grey
/// levels, 0..255): flat regions stay near zero instead of amplifying JPEG noise.
const NORM_RADIUS: usize = 2;
const NORM_EPS: f32 = 4.0;
/// Points behind or this close to the query camera (m) are not visible.
const NEAR_M: f64 = 0.05;

/// The refined estimate for one query.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Refined {
    pub pose: Pose,
    /// max(0, best alignment score), in [0, 1].
    pub score: f64,
    /// Rank (in the matches) of the retrieved image whose hypothesis gave the pose (the pose
    /// itself may come from a verification neighbour of it).
    pub candidate: usize,
    /// Candidates whose refined pose agrees with the chosen one within 0.5 m and 10 deg.
    pub support: usize,
    /// Per aligned candidate: (rank, refined pose, score); failed alignments are absent.
    pub alignments: Vec<(usize, Pose, f64)>,
    /// Where the refinement's CPU time went.
    pub cpu: StageCpu,
}

/// Refines retrieval results against a database with depth.
pub struct Refiner {
    root: PathBuf,
    /// Per index entry: (image, depth) paths relative to `root`.
    files: Vec<(String, String)>,
    /// Per index entry: its pose (for the verification neighbours).
    poses: Vec<Pose>,
    intr: Intrinsics,
    /// Metres per depth-PNG unit.
    depth_scale: f64,
    pub params: RefineParams,
    cache: Mutex<HashMap<usize, Arc<Keyframe>>>,
    cache_cap: usize,
}

/// Keyframes kept in memory (~65 KB each with the default point caps).
pub const DEFAULT_CACHE: usize = 2048;

impl Refiner {
    /// `database`: the posed-image set the index was built from (default: the one the index
    /// records). It must be an RGB-D set: a `depth` column in poses.csv and its camera file,
    /// whose intrinsics and depth unit are the ones used.
    pub fn open(index: &crate::index::PlaceIndex, database: Option<&Path>, params: RefineParams) -> Result<Self, RefineError> {
        params.validate()?;
        let root = match database {
            Some(d) => d.to_path_buf(),
            None => PathBuf::from(&index.meta.dataset.as_ref().ok_or(RefineError::NoDatabase)?.path),
        };
        let set = PosedImageSet::load(&root)?;
        let poses_csv = root.join(crate::dataset::POSES_FILE).display().to_string();
        let Some(rgbd) = &set.rgbd else {
            return Err(RefineError::NoDepth { path: poses_csv });
        };
        let cam = set.camera()?.expect("an RGB-D set has a camera or an error").clone();
        let files = index
            .entries()
            .iter()
            .map(|e| match rgbd.depth.get(&e.image) {
                Some(d) => Ok((e.image.clone(), d.clone())),
                None => Err(RefineError::MissingEntry { path: poses_csv.clone(), image: e.image.clone() }),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let poses = index.entries().iter().map(|e| e.pose).collect();
        Ok(Self::with_files(root, files, poses, Intrinsics::from_camera(&cam), cam.depth_scale, params))
    }

    /// A refiner over explicit files (tests, other datasets): `files[i]` = (image, depth PNG)
    /// relative to `root` and `poses[i]` its pose, for index entry i; `depth_scale` metres per
    /// depth unit.
    pub fn with_files(root: PathBuf, files: Vec<(String, String)>, poses: Vec<Pose>, intr: Intrinsics, depth_scale: f64, params: RefineParams) -> Self {
        assert_eq!(files.len(), poses.len(), "one pose per database file");
        Self { root, files, poses, intr, depth_scale, params, cache: Mutex::new(HashMap::new()), cache_cap: DEFAULT_CACHE }
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intr
    }

    /// Set the keyframe cache size (0 = no cache).
    pub fn with_cache(mut self, entries: usize) -> Self {
        self.cache_cap = entries;
        self
    }

    /// The prepared database image `id` (decoded and cached).
    pub fn keyframe(&self, id: usize) -> Result<Arc<Keyframe>, RefineError> {
        if let Some(k) = self.cache.lock().expect("keyframe cache").get(&id) {
            return Ok(k.clone());
        }
        let (img, dep) = self.files.get(id).ok_or_else(|| RefineError::Param { name: "id".into(), value: id.to_string(), expected: format!("< {}", self.files.len()) })?;
        let ip = self.root.join(img);
        let im = crate::index::load_rgb(&ip).map_err(|e| RefineError::Read { path: ip.display().to_string(), message: e.to_string() })?;
        let dp = self.root.join(dep);
        let d = Depth::load_png(&dp, self.depth_scale)?;
        let want = (self.intr.width, self.intr.height);
        if (im.width() as usize, im.height() as usize) != want || (d.w, d.h) != want {
            return Err(RefineError::DepthFormat {
                path: dp.display().to_string(),
                expected: format!("{}x{} (the camera file's size)", want.0, want.1),
                actual: format!("image {}x{}, depth {}x{}", im.width(), im.height(), d.w, d.h),
            });
        }
        let kf = Arc::new(Keyframe::new(&im, &d, &self.intr, &self.params.max_points));
        if self.cache_cap > 0 {
            let mut c = self.cache.lock().expect("keyframe cache");
            if c.len() >= self.cache_cap {
                // Simple bound: drop everything (queries of one place reuse a small working set).
                c.clear();
            }
            c.insert(id, kf.clone());
        }
        Ok(kf)
    }

    /// Prepare every keyframe now, when they all fit in the cache (in parallel): a server's
    /// memory is then what it holds after loading, rather than growing by ~65 KB for each
    /// database image its queries happen to reach until the whole database is cached (+70 MiB
    /// in the first minute of the soak on MAP01's 1,994 images), and no query pays for a
    /// keyframe's decoding. The keyframes prepared: 0 when the database exceeds the cache.
    pub fn preload(&self) -> Result<usize, RefineError> {
        use rayon::prelude::*;
        if self.cache_cap == 0 || self.files.len() > self.cache_cap {
            return Ok(0);
        }
        (0..self.files.len()).into_par_iter().try_for_each(|id| self.keyframe(id).map(drop))?;
        Ok(self.files.len())
    }

    /// Refine: align the query with each of the first `params.candidates` matches, keep the best.
    /// `Ok(None)` when no candidate could be aligned (no hypothesis kept enough overlap).
    pub fn refine(&self, query: &RgbImage, matches: &[Match]) -> Result<Option<Refined>, RefineError> {
        if (query.width() as usize, query.height() as usize) != (self.intr.width, self.intr.height) {
            return Err(RefineError::QuerySize { expected: format!("{}x{}", self.intr.width, self.intr.height), actual: format!("{}x{}", query.width(), query.height()) });
        }
        search::refine_query(self, query, matches)
    }
}

/// The best-scoring alignment, with its support.
pub fn choose(alignments: Vec<(usize, Pose, f64)>, cpu: StageCpu) -> Option<Refined> {
    let &(candidate, pose, s) = alignments.iter().max_by(|a, b| a.2.total_cmp(&b.2))?;
    let support = alignments.iter().filter(|(_, p, _)| p.planar_distance(&pose) <= 0.5 && p.yaw_error(&pose) <= 10f64.to_radians()).count();
    Some(Refined { pose, score: s.clamp(0.0, 1.0), candidate, support, alignments, cpu })
}

/// The synthetic room's view through `k` (level camera) with its depth, for the unit tests.
#[cfg(test)]
pub(crate) fn test_view(pose: &Pose, k: &Intrinsics) -> (RgbImage, Depth) {
    let cam = crate::dataset::camera::Camera { width: k.width as u32, height: k.height as u32, fx: k.fx, fy: k.fy, cx: k.cx - 0.5, cy: k.cy - 0.5, depth_scale: 0.001 };
    let (img, m) = crate::dataset::synthetic::render(pose, 0.0, 0.0, &cam);
    (img, Depth { w: k.width, h: k.height, m })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choose_takes_the_best_score_and_counts_agreeing_candidates() {
        let a = vec![
            (0, Pose::from_degrees(0.0, 0.0, 0.0, 0.0), 0.5),
            (1, Pose::from_degrees(5.0, 0.0, 0.0, 0.0), 0.8),
            (2, Pose::from_degrees(5.3, 0.0, 0.0, 5.0), 0.6),
        ];
        let r = choose(a, StageCpu::default()).unwrap();
        assert_eq!((r.candidate, r.support), (1, 2));
        assert!((r.score - 0.8).abs() < 1e-12);
        assert!(choose(vec![], StageCpu::default()).is_none());
    }
}
