//! The memoizing pose source shared by every localizing agent of a run, and the probe that
//! records each agent's localization estimates.

use crate::agents::{hypotheses_of, image_fingerprint, Hypothesis, PoseSource};
use crate::geometry::Pose;
use crate::localize::{Estimator, Localizer, Match, PoseEstimate};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// The localizer of a run, memoized per image fingerprint: it keeps the ranked matches of each
/// image (one search), from which every agent's estimator makes its pose. `GridEnv` shows one
/// image per state, so a revisited state, or the same state seen by another agent, costs
/// nothing; the answers are identical to calling the localizer every time. The localizer's
/// extractor is the run's descriptor memo ([`crate::features::Memoized`]), so a view another
/// agent already embedded costs no forward pass either.
pub struct MemoSource {
    localizer: Localizer,
    cache: Mutex<HashMap<u64, Arc<[Match]>>>,
    /// Refined estimates (the costly estimator) by image fingerprint.
    refined: Mutex<HashMap<u64, PoseEstimate>>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl MemoSource {
    pub fn new(localizer: Localizer) -> Self {
        MemoSource {
            localizer,
            cache: Mutex::new(HashMap::new()),
            refined: Mutex::new(HashMap::new()),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }
    /// The `refine` estimator is available (the database has depth).
    pub fn can_refine(&self) -> bool {
        self.localizer.refiner.is_some()
    }
    /// The ranked matches of `image` and whether they came from the memo.
    pub fn matches_memo(&self, image: &RgbImage) -> anyhow::Result<(Arc<[Match]>, bool)> {
        let key = image_fingerprint(image);
        if let Some(m) = self.cache.lock().expect("memo").get(&key) {
            self.hits.fetch_add(1, Ordering::Relaxed);
            return Ok((m.clone(), true));
        }
        // Errors are not memoized: the next call tries again.
        let d = self.descriptor(image)?;
        let m: Arc<[Match]> = self.localizer.matches(&d, self.localizer.k, self.localizer.mode)?.into();
        if m.is_empty() {
            anyhow::bail!("the localizer returned no match");
        }
        self.cache.lock().expect("memo").insert(key, m.clone());
        self.misses.fetch_add(1, Ordering::Relaxed);
        Ok((m, false))
    }
    /// The descriptor of `image` (memoized by the localizer's extractor when it is the run's
    /// descriptor memo).
    pub fn descriptor(&self, image: &RgbImage) -> anyhow::Result<Vec<f32>> {
        Ok(self.localizer.embed(std::slice::from_ref(image))?.remove(0))
    }
    /// The estimate of `estimator` from memoized matches (refined estimates memoized too).
    pub fn estimate(&self, image: &RgbImage, estimator: Estimator) -> anyhow::Result<(PoseEstimate, bool)> {
        let (m, hit) = self.matches_memo(image)?;
        if estimator != Estimator::Refine {
            return Ok((self.localizer.estimate_matches(Some(image), m.to_vec(), estimator)?, hit));
        }
        let key = image_fingerprint(image);
        if let Some(e) = self.refined.lock().expect("memo").get(&key) {
            return Ok((e.clone(), hit));
        }
        let e = self.localizer.estimate_matches(Some(image), m.to_vec(), estimator)?;
        self.refined.lock().expect("memo").insert(key, e.clone());
        Ok((e, hit))
    }
    pub fn stats(&self) -> MemoStats {
        MemoStats::new(self.hits.load(Ordering::Relaxed), self.misses.load(Ordering::Relaxed))
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MemoStats {
    pub hits: u64,
    /// Calls that ran the localizer (one forward pass each).
    pub misses: u64,
    pub hit_rate: f64,
}

impl MemoStats {
    pub fn new(hits: u64, misses: u64) -> Self {
        let n = hits + misses;
        MemoStats { hits, misses, hit_rate: if n == 0 { 0.0 } else { hits as f64 / n as f64 } }
    }
}

/// What an agent's localizer answered during the current step (drained by the runner), with
/// per-agent memo counters. The harness reads it to score the estimates; the agent never does.
#[derive(Default)]
pub struct LocProbe {
    log: Mutex<Vec<Pose>>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl LocProbe {
    pub(super) fn drain(&self) -> Vec<Pose> {
        std::mem::take(&mut *self.log.lock().expect("probe"))
    }
    pub fn stats(&self) -> MemoStats {
        MemoStats::new(self.hits.load(Ordering::Relaxed), self.misses.load(Ordering::Relaxed))
    }
}

/// A localizing agent's pose source: the run's memoized localizer with the agent's estimator,
/// recording every answer for the report.
pub(super) struct ProbedSource {
    pub(super) memo: Arc<MemoSource>,
    pub(super) estimator: Estimator,
    pub(super) probe: Arc<LocProbe>,
}

impl ProbedSource {
    fn answer(&self, image: &RgbImage) -> anyhow::Result<PoseEstimate> {
        let (e, hit) = self.memo.estimate(image, self.estimator)?;
        let c = if hit { &self.probe.hits } else { &self.probe.misses };
        c.fetch_add(1, Ordering::Relaxed);
        // The estimate is what the report scores against the true pose.
        self.probe.log.lock().expect("probe").push(e.pose);
        Ok(e)
    }
}

impl PoseSource for ProbedSource {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        Ok(self.answer(image)?.pose)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        Ok(hypotheses_of(&self.answer(image)?))
    }
    fn view_similarity(&self, a: &RgbImage, b: &RgbImage) -> anyhow::Result<Option<f64>> {
        Ok(Some(crate::agents::cosine(&self.memo.descriptor(a)?, &self.memo.descriptor(b)?)))
    }
}
