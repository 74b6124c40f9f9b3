//! Localization by retrieval: query image -> top-k database matches -> pose estimate.
//!
//! Three estimators:
//! - `top1`: the pose of the most similar database image (Rosano et al.'s localization baseline);
//! - `consensus`: the top-k poses are grouped by proximity (position and heading: views of the
//!   same spot facing away from each other share nothing), the group with the largest
//!   similarity mass wins, and its similarity-weighted mean position and circular-mean yaw are
//!   the estimate. One wrong but very similar image (perceptual aliasing: two identical
//!   corridors) then loses against several agreeing ones; on the maps measured it does not beat
//!   top1's median, so it is never the default;
//! - `refine`: direct 3-DOF alignment of the query with each of its top-k images using the
//!   database depth (`refine.rs`): the answer is a pose computed from the images, not a
//!   database pose. Needs the query image and a database exported with depth.
//!
//! The default ([`Estimator::best_for`]): `refine` when the database has depth, else `top1`.
//!
//! Confidence score (both estimators, in [0, 1]): the best similarity inside the chosen group
//! times the share of the top-k similarity mass that supports it. A clear, unambiguous match
//! scores near its similarity; aliased or diffuse retrievals score low.

pub mod eval;
pub mod refine;

use crate::features::{FeatureError, FeatureExtractor};
use crate::geometry::{circular_mean, Pose};
use crate::index::{IndexError, PlaceIndex, SearchMode};
use image::RgbImage;
use serde::Serialize;
use std::str::FromStr;

#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    #[error(transparent)]
    Index(#[from] IndexError),
    #[error(transparent)]
    Feature(#[from] FeatureError),
    #[error("invalid parameter {name} = {value}: expected {expected}")]
    Param { name: String, value: String, expected: String },
    #[error(transparent)]
    Refine(#[from] refine::RefineError),
    #[error("estimator refine needs the query image and a refiner (a database with depth); this call had {what}")]
    NeedsImage { what: String },
    #[error("{extractor} returned {actual} descriptors for {expected} images")]
    BatchSize { extractor: String, expected: usize, actual: usize },
}

impl crate::util::Classify for LocalizeError {
    /// Input problems (files, parameters, model choice) rather than machine failures; the CLI
    /// maps them to exit code 2.
    fn is_bad_input(&self) -> bool {
        use crate::util::Classify as C;
        match self {
            LocalizeError::Index(e) => C::is_bad_input(e),
            LocalizeError::Feature(e) => C::is_bad_input(e),
            LocalizeError::BatchSize { .. } => false,
            LocalizeError::Param { .. } | LocalizeError::NeedsImage { .. } => true,
            LocalizeError::Refine(e) => C::is_bad_input(e),
        }
    }
}

impl crate::util::Classify for refine::RefineError {
    fn is_bad_input(&self) -> bool {
        refine::RefineError::is_bad_input(self)
    }
}
/// How a pose is derived from the ranked matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Estimator {
    /// Pose of the nearest image (Rosano et al.).
    Top1,
    /// Largest similarity-mass cluster of the top-k, weighted mean.
    Consensus,
    /// Direct alignment of the query with its top-k images using the database depth.
    Refine,
}

impl Estimator {
    /// The default estimator of a localizer: `refine` when it has a refiner (the database has
    /// depth), else `top1`. Measured on every map we have (all 7,976 grid views of freedoom2
    /// MAP01 against its 1 image/m2 database: median 0.32 m refine, 3.66 m top1, 4.12 m
    /// consensus; a held-out Freedoom map: 2.6 m top1, 3.3 m consensus), consensus never beats
    /// top1 on the median, so it is available but never the default.
    pub fn best_for(has_refiner: bool) -> Estimator {
        if has_refiner {
            Estimator::Refine
        } else {
            Estimator::Top1
        }
    }

    /// The retrieval-only estimators (a pose from the matches alone, see [`estimate`]).
    pub const ALL: [Estimator; 2] = [Estimator::Top1, Estimator::Consensus];
    pub fn as_str(&self) -> &'static str {
        match self {
            Estimator::Top1 => "top1",
            Estimator::Consensus => "consensus",
            Estimator::Refine => "refine",
        }
    }
}

impl std::fmt::Display for Estimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Estimator {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "top1" => Ok(Estimator::Top1),
            "consensus" => Ok(Estimator::Consensus),
            "refine" => Ok(Estimator::Refine),
            _ => Err(format!("unknown estimator '{s}': expected top1, consensus or refine")),
        }
    }
}

/// One retrieved database image.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Match {
    /// Row in the index.
    pub id: usize,
    pub image: String,
    pub similarity: f32,
    pub pose: Pose,
}

/// The estimate for one query.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseEstimate {
    pub pose: Pose,
    /// Confidence in [0, 1] (see the module docs).
    pub score: f64,
    pub estimator: Estimator,
    /// Matches supporting the estimate (the chosen cluster; 1 for top1).
    pub support: usize,
    /// All top-k matches, best first.
    pub matches: Vec<Match>,
}

impl PoseEstimate {
    /// The wire form used by `vloc localize --json` (and the service): positions in metres,
    /// yaw in degrees.
    pub fn to_json(&self, image: &str) -> serde_json::Value {
        let matches: Vec<serde_json::Value> = self
            .matches
            .iter()
            .map(|m| {
                serde_json::json!({
                    "image": m.image, "similarity": m.similarity,
                    "x": m.pose.x, "y": m.pose.y, "z": m.pose.z, "yaw_deg": m.pose.yaw_deg(),
                })
            })
            .collect();
        serde_json::json!({
            "image": image, "x": self.pose.x, "y": self.pose.y, "z": self.pose.z,
            "yaw_deg": self.pose.yaw_deg(), "score": self.score, "matches": matches,
        })
    }
}

/// Tuning of the consensus estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ConsensusParams {
    /// Matches within this planar distance (m) of a cluster's seed belong to it. About the
    /// spacing at which two views still see the same scene; Freedoom grid cells are 1 m.
    pub radius_m: f64,
    /// ... and whose yaw differs from the seed's by at most this (radians). Without it a
    /// cluster mixes headings and the circular mean lands between them.
    pub yaw_tolerance: f64,
}

impl Default for ConsensusParams {
    fn default() -> Self {
        Self { radius_m: 1.5, yaw_tolerance: 45f64.to_radians() }
    }
}

/// Weight of a match in the similarity mass: similarities below zero carry no evidence.
fn weight(s: f32) -> f64 {
    (s as f64).max(0.0)
}

/// Pose from ranked `matches` (best first). `None` only when there are no matches.
/// `Refine` needs the query image: it is answered by [`Localizer::estimate_matches`]; here
/// it gives its retrieval prior, the top1 pose (the pose refinement starts from).
///
/// Consensus clustering: every match seeds a candidate cluster of the matches within
/// `radius_m` (planar) and `yaw_tolerance` of it; the cluster with the largest similarity mass wins (ties: the
/// earlier, i.e. more similar, seed). This is O(k^2), trivial for k <= 100.
pub fn estimate(matches: &[Match], estimator: Estimator, params: &ConsensusParams) -> Option<(Pose, f64, usize)> {
    let best = matches.first()?;
    let total: f64 = matches.iter().map(|m| weight(m.similarity)).sum();
    let share = |mass: f64| if total > 0.0 { (mass / total).clamp(0.0, 1.0) } else { 0.0 };
    let members = |seed: &Pose| -> Vec<&Match> {
        matches
            .iter()
            .filter(|m| m.pose.planar_distance(seed) <= params.radius_m && m.pose.yaw_error(seed) <= params.yaw_tolerance)
            .collect()
    };
    match estimator {
        Estimator::Top1 | Estimator::Refine => {
            let support: f64 = members(&best.pose).iter().map(|m| weight(m.similarity)).sum();
            Some((best.pose, weight(best.similarity).min(1.0) * share(support), 1))
        }
        Estimator::Consensus => {
            let mut chosen: Vec<&Match> = Vec::new();
            let mut chosen_mass = f64::NEG_INFINITY;
            for seed in matches {
                let c = members(&seed.pose);
                let mass: f64 = c.iter().map(|m| weight(m.similarity)).sum();
                if mass > chosen_mass + 1e-12 {
                    chosen_mass = mass;
                    chosen = c;
                }
            }
            let w: Vec<f64> = chosen.iter().map(|m| weight(m.similarity)).collect();
            let wsum: f64 = w.iter().sum();
            // All weights zero (every similarity <= 0): fall back to an unweighted mean.
            let w: Vec<f64> = if wsum > 0.0 { w } else { vec![1.0; chosen.len()] };
            let wsum: f64 = w.iter().sum();
            let mean = |f: fn(&Pose) -> f64| chosen.iter().zip(&w).map(|(m, wi)| wi * f(&m.pose)).sum::<f64>() / wsum;
            let yaws: Vec<f64> = chosen.iter().map(|m| m.pose.yaw).collect();
            // Opposite headings of equal weight have no mean: keep the best member's yaw.
            let yaw = circular_mean(&yaws, &w).unwrap_or(chosen[0].pose.yaw);
            let pose = Pose::new(mean(|p| p.x), mean(|p| p.y), mean(|p| p.z), yaw);
            let top = chosen.iter().map(|m| weight(m.similarity)).fold(0.0, f64::max).min(1.0);
            Some((pose, top * share(chosen_mass.max(0.0)), chosen.len()))
        }
    }
}

/// The refine estimator's answer: the refined pose, or (no candidate aligned) the top1 pose
/// with score 0 and support 0; plus the refinement details when there are any.
pub fn refine_or_prior(r: &refine::Refiner, image: &RgbImage, matches: &[Match]) -> Result<(Pose, f64, usize, Option<refine::Refined>), LocalizeError> {
    let first = matches.first().ok_or(LocalizeError::Index(IndexError::Empty))?.pose;
    Ok(match r.refine(image, matches)? {
        Some(x) => (x.pose, x.score, x.support, Some(x)),
        None => (first, 0.0, 0, None),
    })
}

/// Whether [`Localizer::open`] attaches the refine estimator (it needs the database's depth).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Refinement {
    /// Attach it when the database has depth; without depth (or without a readable database)
    /// only the chosen estimator being `refine` is an error (the reason is kept in
    /// [`Localizer::refine_unavailable`]).
    #[default]
    IfDepth,
    /// Always attach it: a database without depth is an error naming the fix.
    Required,
    /// Never (retrieval estimators only; nothing of the database is read).
    Off,
}

/// Everything that makes a localizer out of an index directory: the one way the CLI, the
/// service, the evaluations and the agents open one.
#[derive(Debug, Clone)]
pub struct OpenOptions {
    /// Weights file of the index's model (default: its manifest entry; checked by sha256).
    pub weights: Option<std::path::PathBuf>,
    /// Matches retrieved per query.
    pub k: usize,
    pub search: crate::index::SearchKind,
    /// HNSW candidate list size (default: the index's `ef_search`).
    pub ef: Option<usize>,
    /// `None`: the best available ([`Estimator::best_for`]).
    pub estimator: Option<Estimator>,
    pub consensus: ConsensusParams,
    pub refinement: Refinement,
    /// The database with depth (default: the directory the index records it was built from).
    pub database: Option<std::path::PathBuf>,
    pub refine: refine::RefineParams,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions {
            weights: None,
            k: 10,
            search: crate::index::SearchKind::Auto,
            ef: None,
            estimator: None,
            consensus: ConsensusParams::default(),
            refinement: Refinement::IfDepth,
            database: None,
            refine: refine::RefineParams::default(),
        }
    }
}

impl OpenOptions {
    fn validate(&self) -> Result<(), LocalizeError> {
        let bad = |name: &str, value: f64, expected: &str| LocalizeError::Param { name: name.into(), value: value.to_string(), expected: expected.into() };
        let c = &self.consensus;
        if !(c.radius_m > 0.0 && c.radius_m.is_finite()) {
            return Err(bad("radius", c.radius_m, "a positive number of metres"));
        }
        if !(c.yaw_tolerance > 0.0 && c.yaw_tolerance <= std::f64::consts::PI) {
            return Err(bad("yaw_tolerance", c.yaw_tolerance.to_degrees(), "degrees in (0, 180]"));
        }
        Ok(())
    }
}

/// A place index plus the extractor that made it.
pub struct Localizer {
    pub index: PlaceIndex,
    extractor: Box<dyn FeatureExtractor>,
    pub k: usize,
    pub estimator: Estimator,
    pub consensus: ConsensusParams,
    pub mode: SearchMode,
    /// Present when the database has depth (see [`Localizer::with_refiner`]).
    pub refiner: Option<refine::Refiner>,
    /// Why [`Localizer::open`] attached no refiner, when it tried.
    pub refine_unavailable: Option<String>,
}

impl Localizer {
    /// Pair an index with an extractor, refusing a model mismatch.
    pub fn new(index: PlaceIndex, extractor: Box<dyn FeatureExtractor>) -> Result<Self, LocalizeError> {
        index.check_model(extractor.as_ref())?;
        if index.auto_scans() {
            // Encode now rather than on the first query (a server's first request).
            index.scan8_codes();
        }
        Ok(Self {
            index,
            extractor,
            k: 10,
            estimator: Estimator::best_for(false),
            consensus: ConsensusParams::default(),
            mode: SearchMode::Auto,
            refiner: None,
            refine_unavailable: None,
        })
    }

    /// Open the index at `dir` with its model's extractor, configured by `o`.
    pub fn open(dir: &std::path::Path, o: &OpenOptions) -> Result<Self, LocalizeError> {
        let index = PlaceIndex::load(dir)?;
        let extractor = crate::features::load(&index.meta.model.name, o.weights.as_deref())?;
        Self::from_parts(index, extractor, o)
    }

    /// [`Localizer::open`] for an index and extractor already in memory.
    pub fn from_parts(index: PlaceIndex, extractor: Box<dyn FeatureExtractor>, o: &OpenOptions) -> Result<Self, LocalizeError> {
        o.validate()?;
        let mut loc = Self::new(index, extractor)?.with_k(o.k)?;
        loc.mode = o.search.mode(o.k, o.ef, &loc.index);
        loc.consensus = o.consensus;
        match o.refinement {
            Refinement::Off => {}
            Refinement::Required => loc = loc.open_refiner(o.database.as_deref(), o.refine.clone())?,
            Refinement::IfDepth => match refine::Refiner::open(&loc.index, o.database.as_deref(), o.refine.clone()) {
                Ok(r) => loc = loc.with_refiner(r),
                Err(e) if o.estimator == Some(Estimator::Refine) => return Err(e.into()),
                // No depth, or no database beside the index (e.g. an index copied alone): the
                // retrieval estimators still work. A database that is there but broken is an error.
                Err(e @ (refine::RefineError::NoDepth { .. } | refine::RefineError::NoDatabase | refine::RefineError::Read { .. })) => {
                    loc.refine_unavailable = Some(e.to_string())
                }
                Err(e) => return Err(e.into()),
            },
        }
        loc.estimator = o.estimator.unwrap_or(Estimator::best_for(loc.refiner.is_some()));
        if loc.estimator == Estimator::Refine && loc.refiner.is_none() {
            return Err(LocalizeError::NeedsImage { what: "no refiner (opened with refinement off)".into() });
        }
        Ok(loc)
    }

    pub fn with_k(mut self, k: usize) -> Result<Self, LocalizeError> {
        if k == 0 {
            return Err(LocalizeError::Param { name: "k".into(), value: "0".into(), expected: "at least 1".into() });
        }
        self.k = k;
        Ok(self)
    }

    /// Attach a refiner (enables `Estimator::Refine`).
    pub fn with_refiner(mut self, r: refine::Refiner) -> Self {
        self.refiner = Some(r);
        self
    }

    /// Open the refiner for this index's database (`database` or the directory the index
    /// records) and attach it; a database without depth is an error naming the fix.
    pub fn open_refiner(self, database: Option<&std::path::Path>, params: refine::RefineParams) -> Result<Self, LocalizeError> {
        let r = refine::Refiner::open(&self.index, database, params)?;
        Ok(self.with_refiner(r))
    }

    pub fn extractor(&self) -> &dyn FeatureExtractor {
        self.extractor.as_ref()
    }

    /// Embed a batch of images (one descriptor each).
    pub fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, LocalizeError> {
        let d = self.extractor.embed(images)?;
        if d.len() != images.len() {
            return Err(LocalizeError::BatchSize { extractor: self.extractor.name().into(), expected: images.len(), actual: d.len() });
        }
        Ok(d)
    }

    /// Ranked matches for a descriptor with an explicit search mode.
    pub fn matches(&self, descriptor: &[f32], k: usize, mode: SearchMode) -> Result<Vec<Match>, LocalizeError> {
        let hits = self.index.search(descriptor, k, mode)?;
        let entries = self.index.entries();
        Ok(hits
            .into_iter()
            .map(|h| Match { id: h.id, image: entries[h.id].image.clone(), similarity: h.similarity, pose: entries[h.id].pose })
            .collect())
    }

    /// Estimate from a descriptor with the configured k, estimator and search mode. The
    /// refine estimator needs the image: use [`Localizer::localize_images`] or
    /// [`Localizer::estimate_matches`].
    pub fn localize_descriptor(&self, descriptor: &[f32]) -> Result<PoseEstimate, LocalizeError> {
        if self.estimator == Estimator::Refine {
            return Err(LocalizeError::NeedsImage { what: "a descriptor only".into() });
        }
        let matches = self.matches(descriptor, self.k, self.mode)?;
        self.estimate_matches(None, matches, self.estimator)
    }

    /// The one estimate function behind the CLI, the service and the evaluation: the pose of
    /// `estimator` from ranked `matches` (and, for `refine`, the query image). A refinement
    /// that aligns no candidate falls back to the top1 pose with score 0 and support 0.
    pub fn estimate_matches(&self, image: Option<&RgbImage>, matches: Vec<Match>, estimator: Estimator) -> Result<PoseEstimate, LocalizeError> {
        if estimator == Estimator::Refine {
            let (Some(img), Some(r)) = (image, self.refiner.as_ref()) else {
                let what = if image.is_none() { "no query image" } else { "no refiner: the localizer was opened without a database with depth" };
                return Err(LocalizeError::NeedsImage { what: what.into() });
            };
            let (pose, score, support, _) = refine_or_prior(r, img, &matches)?;
            return Ok(PoseEstimate { pose, score, estimator, support, matches });
        }
        let (pose, score, support) = estimate(&matches, estimator, &self.consensus).ok_or(LocalizeError::Index(IndexError::Empty))?;
        Ok(PoseEstimate { pose, score, estimator, support, matches })
    }

    /// Embed and localize a batch of images.
    pub fn localize_images(&self, images: &[RgbImage]) -> Result<Vec<PoseEstimate>, LocalizeError> {
        self.embed(images)?
            .iter()
            .zip(images)
            .map(|(d, im)| {
                let matches = self.matches(d, self.k, self.mode)?;
                self.estimate_matches(Some(im), matches, self.estimator)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(id: usize, s: f32, x: f64, y: f64, yaw_deg: f64) -> Match {
        Match { id, image: format!("{id}.png"), similarity: s, pose: Pose::from_degrees(x, y, 0.0, yaw_deg) }
    }

    #[test]
    fn top1_is_the_best_match() {
        let ms = [m(0, 0.9, 10.0, 0.0, 90.0), m(1, 0.8, 0.0, 0.0, 0.0), m(2, 0.8, 0.5, 0.0, 0.0)];
        let (p, score, support) = estimate(&ms, Estimator::Top1, &ConsensusParams::default()).unwrap();
        assert_eq!((p.x, p.y), (10.0, 0.0));
        assert_eq!(support, 1);
        // Only its own mass supports it: 0.9 * 0.9 / 2.5.
        assert!((score - 0.9 * 0.9 / 2.5).abs() < 1e-6, "{score}");
    }

    #[test]
    fn consensus_prefers_agreeing_matches_and_weights_the_mean() {
        let ms = [m(0, 0.9, 10.0, 0.0, 90.0), m(1, 0.8, 0.0, 0.0, 0.0), m(2, 0.4, 1.0, 0.0, 0.0)];
        let (p, score, support) = estimate(&ms, Estimator::Consensus, &ConsensusParams::default()).unwrap();
        assert_eq!(support, 2);
        assert!((p.x - 0.4 / 1.2).abs() < 1e-12, "{}", p.x);
        assert!(p.y.abs() < 1e-12 && p.yaw.abs() < 1e-12);
        assert!((score - 0.8 * 1.2 / 2.1).abs() < 1e-6, "{score}");
    }

    #[test]
    fn consensus_yaw_averages_across_the_wrap() {
        // 170 and -170 deg: the mean is 180, not 0.
        let ms = [m(0, 0.5, 0.0, 0.0, 170.0), m(1, 0.5, 0.2, 0.0, -170.0)];
        let (p, _, _) = estimate(&ms, Estimator::Consensus, &ConsensusParams::default()).unwrap();
        assert!((p.yaw_deg().abs() - 180.0).abs() < 1e-9, "{}", p.yaw_deg());
        // Weighted: 3:1 towards 170 -> between 170 and 180.
        let ms = [m(0, 0.75, 0.0, 0.0, 170.0), m(1, 0.25, 0.2, 0.0, -170.0)];
        let (p, _, _) = estimate(&ms, Estimator::Consensus, &ConsensusParams::default()).unwrap();
        assert!(p.yaw_deg() > 170.0 && p.yaw_deg() < 176.0, "{}", p.yaw_deg());
    }

    #[test]
    fn consensus_opposite_yaws_fall_back_to_the_best_member() {
        // With the yaw gate off, two opposite headings have no circular mean.
        let p_all = ConsensusParams { yaw_tolerance: std::f64::consts::PI, ..Default::default() };
        let ms = [m(0, 0.5, 0.0, 0.0, 90.0), m(1, 0.5, 0.0, 0.0, -90.0)];
        let (p, _, support) = estimate(&ms, Estimator::Consensus, &p_all).unwrap();
        assert!((p.yaw_deg() - 90.0).abs() < 1e-9);
        assert_eq!(support, 2);
    }

    #[test]
    fn consensus_does_not_mix_headings() {
        // Same spot, two views facing away: the heavier heading wins alone.
        let ms = [m(0, 0.6, 0.0, 0.0, 0.0), m(1, 0.5, 0.2, 0.0, 180.0), m(2, 0.5, 0.0, 0.2, 170.0)];
        let (p, _, support) = estimate(&ms, Estimator::Consensus, &ConsensusParams::default()).unwrap();
        assert_eq!(support, 2);
        assert!((p.yaw_deg().abs() - 175.0).abs() < 1e-6, "{}", p.yaw_deg());
        assert!((p.x - 0.1).abs() < 1e-12 && (p.y - 0.1).abs() < 1e-12);
    }

    #[test]
    fn no_matches_no_estimate() {
        assert!(estimate(&[], Estimator::Consensus, &ConsensusParams::default()).is_none());
    }

    #[test]
    fn localizer_can_be_shared_across_threads() {
        // The service holds one Localizer behind an Arc and queries it from worker threads.
        fn shareable<T: Send + Sync>() {}
        shareable::<Localizer>();
        shareable::<PlaceIndex>();
    }

    #[test]
    fn estimator_parses() {
        assert_eq!("top1".parse::<Estimator>().unwrap(), Estimator::Top1);
        assert!("mean".parse::<Estimator>().is_err());
    }
}
