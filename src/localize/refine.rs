//! Pose refinement after retrieval: direct 3-DOF alignment of the query with its top-k
//! database images, using the database depth (`loc/depth/*.png`, written by `vloc doom export`).
//!
//! Retrieval can only answer with a database pose, and on Freedoom MAP01 the median nearest
//! database image of the same heading is ~5 m from a query. Here each retrieved image is warped
//! into the query with its depth and a hypothesised relative pose, and the pose that makes the
//! warp agree best with the query is the answer: a pose that is *not* a database pose.
//!
//! Model (Doom: the camera has a fixed eye height, no pitch or roll, so 3 DOF):
//! - pinhole, square pixels, focal `f = (w / 2) / tan(hfov / 2)`, principal point at the image
//!   centre; pixel (i, j) has its centre at (i + 0.5, j + 0.5);
//! - a database pixel (u, v) with planar depth Z (along the optical axis) is the point
//!   `ahead = Z, left = -(u - cx) Z / f` in the database camera's floor frame, at image height
//!   `(v - cy) Z / f`; the query camera sits at `relative(query, db) = (dx ahead, dy left, dyaw)`,
//!   so the point lands at `u' = cx - f left' / ahead'`, `v' = cy + (v - cy) Z / ahead'`, where
//!   (ahead', left') is the offset rotated by -dyaw. The vertical focal length cancels: only the
//!   horizontal field of view matters;
//! - z (eye height) is the database image's: 3-DOF alignment estimates (x, y, yaw) only.
//!
//! Cost: zero-mean normalised cross-correlation (NCC) between the database pixels and the query
//! sampled (bilinearly) at their warped positions, both images first *locally* normalised
//! (5x5 mean and standard deviation removed per pyramid level). Doom's light diminishing darkens
//! a surface with distance, so the same wall seen from 1 m and from 4 m differs by a smooth
//! gain; the local normalisation removes it. Score = NCC x sqrt(share of the points that land
//! inside the query), so a hypothesis cannot win by pushing most points out of view.
//!
//! Search, per candidate (coarse to fine): an exhaustive grid over (dx, dy, dyaw, dz) at 1/8
//! resolution (28x28) for a wide basin, scored on a cylindrical resampling of the query where a
//! yaw is a column shift ([`Cylinder`]); the best few grid cells refined by a pattern search
//! (coordinate steps, halved when no step improves) at 1/8 and 1/4, the best of them at 1/2
//! resolution if the candidate's 1/4 score is within `prune` of the best candidate's. The
//! candidate with the best final score gives the pose; its score (clamped to [0, 1]) is the
//! confidence.

use super::Match;
use crate::geometry::{compose, relative, Pose, RelativePose};
use image::RgbImage;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    #[error("{path}: no depth column in the database's poses.csv: this export predates depth images; re-export with `vloc doom export` (it writes loc/depth/*.png) and rebuild the index, or use --estimator top1|consensus")]
    NoDepth { path: String },
    #[error("{path}: the database has no entry for index image '{image}' (is the index built from this directory? pass --database DIR)")]
    MissingEntry { path: String, image: String },
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("the index records no database directory: pass --database DIR (the posed-image set it was built from)")]
    NoDatabase,
    #[error("{path}: depth image is {actual}, expected 16-bit greyscale {expected} (millimetres)")]
    DepthFormat { path: String, expected: String, actual: String },
    #[error("query image is {actual}, expected {expected} (the database's image size: the camera model must match)")]
    QuerySize { expected: String, actual: String },
    #[error("invalid refinement parameter {name} = {value}: expected {expected}")]
    Param { name: String, value: String, expected: String },
}

impl RefineError {
    pub fn is_bad_input(&self) -> bool {
        true
    }
}

/// Pinhole intrinsics at one resolution (pixel centres at i + 0.5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Intrinsics {
    pub width: usize,
    pub height: usize,
    pub f: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the centre, horizontal field of view `hfov` (radians).
    pub fn from_hfov(width: usize, height: usize, hfov: f64) -> Self {
        Self { width, height, f: 0.5 * width as f64 / (0.5 * hfov).tan(), cx: 0.5 * width as f64, cy: 0.5 * height as f64 }
    }

    /// The intrinsics after `levels` 2x2 box downsamplings (continuous coordinates halve).
    pub fn level(&self, levels: u32) -> Self {
        let s = 0.5f64.powi(levels as i32);
        Self { width: self.width >> levels, height: self.height >> levels, f: self.f * s, cx: self.cx * s, cy: self.cy * s }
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
            max_points: [2500, 1200, 300],
            min_overlap: 0.15,
            expand: 3,
            expand_images: 3,
            expand_radius_m: 2.5,
            expand_yaw: 40f64.to_radians(),
            prune: 0.1,
        }
    }
}

impl RefineParams {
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
        if !(0.0..1.0).contains(&self.min_overlap) {
            return bad("min_overlap", self.min_overlap.to_string(), "in [0, 1)");
        }
        Ok(())
    }
}

/// Pyramid levels used (0 = full resolution): alignment stops at 1/2 resolution, where one
/// pixel is ~0.6 deg of yaw, well inside the accuracy asked for.
const LEVELS: [u32; 3] = [1, 2, 3];
const COARSE: usize = 2; // index into LEVELS of the grid-search level (1/8)
/// Window radius of the local normalisation and its floor on the standard deviation (grey
/// levels, 0..255): flat regions stay near zero instead of amplifying JPEG noise.
const NORM_RADIUS: usize = 2;
const NORM_EPS: f32 = 4.0;
/// Points behind or this close to the query camera (m) are not visible.
const NEAR_M: f64 = 0.05;

/// A greyscale image (row-major).
#[derive(Debug, Clone)]
pub struct Grey {
    pub w: usize,
    pub h: usize,
    pub v: Vec<f32>,
}

impl Grey {
    pub fn from_rgb(im: &RgbImage) -> Self {
        let v = im.pixels().map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32).collect();
        Self { w: im.width() as usize, h: im.height() as usize, v }
    }

    /// 2x2 box average (odd trailing row/column dropped).
    pub fn down2(&self) -> Self {
        let (w, h) = (self.w / 2, self.h / 2);
        let mut v = Vec::with_capacity(w * h);
        for y in 0..h {
            let (r0, r1) = (&self.v[2 * y * self.w..], &self.v[(2 * y + 1) * self.w..]);
            for x in 0..w {
                v.push(0.25 * (r0[2 * x] + r0[2 * x + 1] + r1[2 * x] + r1[2 * x + 1]));
            }
        }
        Self { w, h, v }
    }

    /// Local normalisation: (I - mean) / (std + eps) over a (2r+1)^2 window clipped at the
    /// border (integral images: O(1) per pixel). Returns the normalised image and the local std.
    pub fn normalized(&self, r: usize, eps: f32) -> (Self, Vec<f32>) {
        let (w, h) = (self.w, self.h);
        let mut s1 = vec![0f64; (w + 1) * (h + 1)];
        let mut s2 = vec![0f64; (w + 1) * (h + 1)];
        for y in 0..h {
            let (mut a, mut b) = (0f64, 0f64);
            for x in 0..w {
                let p = self.v[y * w + x] as f64;
                a += p;
                b += p * p;
                s1[(y + 1) * (w + 1) + x + 1] = s1[y * (w + 1) + x + 1] + a;
                s2[(y + 1) * (w + 1) + x + 1] = s2[y * (w + 1) + x + 1] + b;
            }
        }
        let mut out = Vec::with_capacity(w * h);
        let mut sd = Vec::with_capacity(w * h);
        for y in 0..h {
            let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
            for x in 0..w {
                let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
                let n = ((y1 - y0) * (x1 - x0)) as f64;
                let box_sum = |s: &[f64]| s[y1 * (w + 1) + x1] - s[y0 * (w + 1) + x1] - s[y1 * (w + 1) + x0] + s[y0 * (w + 1) + x0];
                let m = box_sum(&s1) / n;
                let var = (box_sum(&s2) / n - m * m).max(0.0);
                let s = var.sqrt() as f32;
                out.push((self.v[y * w + x] - m as f32) / (s + eps));
                sd.push(s);
            }
        }
        (Self { w, h, v: out }, sd)
    }

    /// Bilinear sample at continuous image coordinates (pixel centres at i + 0.5); `None`
    /// outside the pixel-centre hull.
    #[inline]
    pub fn sample(&self, u: f64, v: f64) -> Option<f32> {
        let (x, y) = (u - 0.5, v - 0.5);
        if !(x >= 0.0 && y >= 0.0 && x <= (self.w - 1) as f64 && y <= (self.h - 1) as f64) {
            return None;
        }
        let (x0, y0) = ((x as usize).min(self.w - 2), (y as usize).min(self.h - 2));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let i = y0 * self.w + x0;
        let (a, b, c, d) = (self.v[i], self.v[i + 1], self.v[i + self.w], self.v[i + self.w + 1]);
        Some(a + fx * (b - a) + fy * (c - a) + fx * fy * (a - b - c + d))
    }
}

/// Depth in metres along the optical axis; 0 = unknown.
#[derive(Debug, Clone)]
pub struct Depth {
    pub w: usize,
    pub h: usize,
    pub m: Vec<f32>,
}

impl Depth {
    /// A 16-bit greyscale PNG in millimetres (the export's format).
    pub fn load_png(path: &Path) -> Result<Self, RefineError> {
        let img = image::ImageReader::open(path)
            .and_then(|r| r.with_guessed_format())
            .map_err(|e| RefineError::Read { path: path.display().to_string(), message: e.to_string() })?
            .decode()
            .map_err(|e| RefineError::Read { path: path.display().to_string(), message: e.to_string() })?;
        let (w, h) = (img.width() as usize, img.height() as usize);
        match img {
            image::DynamicImage::ImageLuma16(b) => Ok(Self { w, h, m: b.into_raw().into_iter().map(|mm| mm as f32 / 1000.0).collect() }),
            other => Err(RefineError::DepthFormat {
                path: path.display().to_string(),
                expected: "Luma16".into(),
                actual: format!("{:?} {w}x{h}", other.color()),
            }),
        }
    }

    /// 2x2 downsampling keeping the *nearest* valid depth: at a silhouette the intensity edge
    /// moves with the foreground, so the foreground depth is the one to warp it with.
    pub fn down2(&self) -> Self {
        let (w, h) = (self.w / 2, self.h / 2);
        let mut m = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let q = [
                    self.m[2 * y * self.w + 2 * x],
                    self.m[2 * y * self.w + 2 * x + 1],
                    self.m[(2 * y + 1) * self.w + 2 * x],
                    self.m[(2 * y + 1) * self.w + 2 * x + 1],
                ];
                m.push(q.iter().copied().filter(|d| *d > 0.0).fold(0f32, |a, d| if a == 0.0 || d < a { d } else { a }));
            }
        }
        Self { w, h, m }
    }
}

/// One database pixel back-projected into its camera's floor frame.
#[derive(Debug, Clone, Copy)]
struct Point {
    ahead: f32,
    left: f32,
    /// (v - cy) * Z: the image row offset times depth (v' = cy + hz / ahead').
    hz: f32,
    val: f32,
}

/// A database image prepared for alignment: points per level.
pub struct Keyframe {
    levels: Vec<Vec<Point>>,
}

/// A query prepared for alignment: normalised images per level.
pub struct QueryPyramid {
    levels: Vec<Grey>,
}

/// A map with a 2x2 downsampling (its own rule: box average for grey, nearest depth for depth).
trait Down2: Clone {
    fn down2(&self) -> Self;
}

impl Down2 for Grey {
    fn down2(&self) -> Self {
        Grey::down2(self)
    }
}

impl Down2 for Depth {
    fn down2(&self) -> Self {
        Depth::down2(self)
    }
}

/// The maps at the [`LEVELS`] (each level half the previous one's size).
fn pyramid<T: Down2>(base: &T) -> Vec<T> {
    let mut cur = base.clone();
    let mut out = Vec::new();
    for l in 1..=*LEVELS.last().expect("levels") {
        cur = cur.down2();
        if LEVELS.contains(&l) {
            out.push(cur.clone());
        }
    }
    out
}

impl QueryPyramid {
    pub fn new(im: &RgbImage) -> Self {
        Self { levels: pyramid(&Grey::from_rgb(im)).iter().map(|g| g.normalized(NORM_RADIUS, NORM_EPS).0).collect() }
    }
}

impl Keyframe {
    /// `depth` must have the image's size. Points: pixels with a known depth and local texture
    /// (std above the normalisation floor), thinned to `max_points` per level by a fixed stride.
    pub fn new(im: &RgbImage, depth: &Depth, intr: &Intrinsics, max_points: &[usize; 3]) -> Self {
        let grey = pyramid(&Grey::from_rgb(im));
        let depths = pyramid(depth);
        let levels = LEVELS
            .iter()
            .enumerate()
            .map(|(i, &l)| {
                let k = intr.level(l);
                let (n, sd) = grey[i].normalized(NORM_RADIUS, NORM_EPS);
                let dm = &depths[i];
                let mut pts = Vec::new();
                for y in 1..n.h.saturating_sub(1) {
                    for x in 1..n.w.saturating_sub(1) {
                        let z = dm.m[y * dm.w + x];
                        if z <= 0.0 || sd[y * n.w + x] < NORM_EPS {
                            continue;
                        }
                        let (u, v) = (x as f64 + 0.5, y as f64 + 0.5);
                        let z = z as f64;
                        pts.push(Point { ahead: z as f32, left: (-(u - k.cx) * z / k.f) as f32, hz: ((v - k.cy) * z) as f32, val: n.v[y * n.w + x] });
                    }
                }
                let cap = max_points[i];
                if pts.len() > cap {
                    let stride = pts.len() as f64 / cap as f64;
                    pts = (0..cap).map(|j| pts[(j as f64 * stride) as usize]).collect();
                }
                pts
            })
            .collect();
        Self { levels }
    }

    /// Points at each level (1/2, 1/4, 1/8 resolution).
    pub fn point_counts(&self) -> Vec<usize> {
        self.levels.iter().map(|l| l.len()).collect()
    }
}

/// A hypothesis: the query relative to the database camera, (dx ahead, dy left, dyaw, dz up).
type Hyp = [f64; 4];

/// Score of one hypothesis `(dx, dy, dyaw, dz)` (the query in the database camera's frame) at
/// pyramid index `li`: NCC x sqrt(overlap), `None` below the minimum overlap.
fn score(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for (checked above).
        return unsafe { score_avx2(kf, q, k, li, h, min_overlap) };
    }
    score_impl(kf, q, k, li, h, min_overlap)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn score_avx2(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    score_impl(kf, q, k, li, h, min_overlap)
}

/// The hot loop of the fine levels, in f32 (sums of <= a few thousand products of locally
/// normalised values: f32 keeps ~6 digits, the moments are finished in f64).
#[inline(always)]
fn score_impl(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    let pts = &kf.levels[li];
    let img = &q.levels[li];
    let (w, hh) = (img.w, img.h);
    if pts.is_empty() || w < 2 || hh < 2 {
        return None;
    }
    let (s, c) = (h[2].sin() as f32, h[2].cos() as f32);
    let (dx, dy) = (h[0] as f32, h[1] as f32);
    // A query eye higher by dz sees every point dz lower: v' = cy + (hz + f dz) / ahead'.
    let fdz = (k.f * h[3]) as f32;
    let f = k.f as f32;
    // Continuous coordinates minus the pixel-centre offset: sample at (x, y) with pixel i at i.
    let (cxo, cyo) = ((k.cx - 0.5) as f32, (k.cy - 0.5) as f32);
    let (xmax, ymax) = ((w - 1) as f32, (hh - 1) as f32);
    let v = &img.v[..w * hh];
    let (mut n, mut sa, mut sb, mut sab, mut saa, mut sbb) = (0u32, 0f32, 0f32, 0f32, 0f32, 0f32);
    for p in pts {
        let (ox, oy) = (p.ahead - dx, p.left - dy);
        let ahead = c * ox + s * oy;
        let left = -s * ox + c * oy;
        let inv = 1.0 / ahead;
        let x = cxo - f * left * inv;
        let y = cyo + (p.hz + fdz) * inv;
        // Inside the pixel-centre hull and in front of the camera (NaN fails too).
        if !(ahead >= NEAR_M as f32 && x >= 0.0 && y >= 0.0 && x <= xmax && y <= ymax) {
            continue;
        }
        let (x0, y0) = ((x as usize).min(w - 2), (y as usize).min(hh - 2));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let i = y0 * w + x0;
        let (p00, p01, p10, p11) = (v[i], v[i + 1], v[i + w], v[i + w + 1]);
        let top = p00 + fx * (p01 - p00);
        let bot = p10 + fx * (p11 - p10);
        let b = top + fy * (bot - top);
        let a = p.val;
        n += 1;
        sa += a;
        sb += b;
        sab += a * b;
        saa += a * a;
        sbb += b * b;
    }
    if n < 8 || (n as f64) < min_overlap * pts.len() as f64 {
        return None;
    }
    let nf = n as f64;
    let (sa, sb, sab, saa, sbb) = (sa as f64, sb as f64, sab as f64, saa as f64, sbb as f64);
    let cov = sab - sa * sb / nf;
    let va = saa - sa * sa / nf;
    let vb = sbb - sb * sb / nf;
    if va <= 1e-6 || vb <= 1e-6 {
        return None;
    }
    Some(cov / (va * vb).sqrt() * (nf / pts.len() as f64).sqrt())
}

/// Pattern search from `start` over the pyramid indices `levels` (coarse first): coordinate
/// steps of half the grid step (scaled with the level), halved when no step improves, down to
/// a quarter of the level's first step. Returns (hypothesis, score at the last level, evaluations).
fn local_search(kf: &Keyframe, q: &QueryPyramid, ks: &[Intrinsics], p: &RefineParams, start: Hyp, levels: &[usize]) -> (Hyp, f64, usize) {
    let mut h = start;
    let mut cur = f64::NEG_INFINITY;
    let mut evals = 0;
    for &li in levels {
        let scale = 0.5f64.powi((COARSE - li) as i32);
        let mut step = [0.5 * p.grid_step_m * scale, 0.5 * p.grid_step_m * scale, 0.5 * p.grid_yaw_step * scale, 0.5 * p.grid_dz_step_m * scale];
        let min_step = step[0] / 4.0;
        evals += 1;
        cur = score(kf, q, &ks[li], li, h, p.min_overlap).unwrap_or(f64::NEG_INFINITY);
        let mut iters = 0;
        while step[0] >= min_step && iters < 60 {
            iters += 1;
            let mut best_move = (cur, h);
            for d in 0..4 {
                for sign in [-1.0, 1.0] {
                    let mut t = h;
                    t[d] += sign * step[d];
                    evals += 1;
                    if let Some(s) = score(kf, q, &ks[li], li, t, p.min_overlap) {
                        if s > best_move.0 + 1e-9 {
                            best_move = (s, t);
                        }
                    }
                }
            }
            if best_move.1 != h {
                (cur, h) = best_move;
            } else {
                for s in step.iter_mut() {
                    *s *= 0.5;
                }
            }
        }
    }
    (h, cur, evals)
}

/// Re-align from `start` (a hypothesis relative to this keyframe) without the grid: the
/// pattern search at 1/4 and 1/2 resolution. Used to check a hypothesis against database
/// images near it that retrieval did not return.
pub fn align_from(kf: &Keyframe, q: &QueryPyramid, intr: &Intrinsics, p: &RefineParams, start: RelativePose) -> Option<Alignment> {
    let ks: Vec<Intrinsics> = LEVELS.iter().map(|&l| intr.level(l)).collect();
    let (h, s, evals) = local_search(kf, q, &ks, p, [start.dx, start.dy, start.dyaw, start.dz], &[1, 0]);
    s.is_finite().then(|| Alignment { rel: rel_of_hyp(h), score: s, evaluations: evals })
}

fn rel_of_hyp(h: Hyp) -> RelativePose {
    RelativePose { dx: h[0], dy: h[1], dz: h[3], dyaw: crate::geometry::wrap_angle(h[2]) }
}

/// Result of aligning the query with one database image.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alignment {
    /// The query relative to the database image (`relative(query, db)`; dz = eye-height difference).
    pub rel: RelativePose,
    /// Final score at 1/2 resolution (NCC x sqrt(overlap)), in [-1, 1].
    pub score: f64,
    /// Hypotheses evaluated.
    pub evaluations: usize,
}

/// The query at the coarse level resampled on a cylinder around the camera: column = bearing
/// (uniform steps of `yaw_step / sub`), row = `s = (v - cy) cos(bearing)` (pixel units). A point
/// at floor range rho, bearing theta and `hz` (as [`Point`]) lands at bearing `theta - dyaw` and
/// `s = hz / rho` whatever the yaw, so a yaw hypothesis is a whole-column shift: the coarse grid
/// projects each point once per translation and reads the same bilinear weights for all its
/// yaws (contiguous memory: one plane per column phase). Cells outside the query image are NaN.
pub struct Cylinder {
    /// Column phases: plane r holds columns r, r + sub, r + 2 sub, ... (`pw` each), row-major.
    planes: Vec<Vec<f32>>,
    sub: usize,
    pw: usize,
    cols: usize,
    rows: usize,
    /// Bearing of column 0 and the column step (radians); s of row 0 and 1 / the row step (px).
    phi0: f64,
    dphi: f64,
    s0: f64,
    inv_ds: f64,
    /// The grid's yaw steps each side (dyaw = k yaw_step, k in -ny..=ny).
    ny: usize,
    /// cos of the half field of view: a point at range rho is at least rho cos(hfov/2) ahead when in view.
    cos_half_fov: f64,
}

impl Cylinder {
    /// For the coarse level `k` of `q` and the grid's yaw step and half-width.
    pub fn new(q: &QueryPyramid, k: &Intrinsics, p: &RefineParams) -> Self {
        let img = &q.levels[COARSE];
        // Cells at least twice as fine as the image's pixels (1/f rad at the centre, 1 px
        // vertically) so that resampling barely smooths it: `sub` columns per yaw step. Only
        // the build (~10^4 samples per query) pays for the resolution, not the grid.
        let sub = ((CYL_OVERSAMPLE * p.grid_yaw_step * k.f).ceil() as usize).max(1);
        let dphi = p.grid_yaw_step / sub as f64;
        let ny = (p.grid_yaw / p.grid_yaw_step).round() as usize;
        let half_fov = (k.cx / k.f).atan();
        // A visible point's bearing is within half_fov + grid_yaw; its columns reach ny steps further.
        let reach = half_fov + 2.0 * ny as f64 * p.grid_yaw_step + 2.0 * dphi;
        // + 8: the coarse grid reads its yaws in whole 8-lane vectors.
        let pw = ((2.0 * reach / p.grid_yaw_step).ceil() as usize) + 2 + 8;
        let cols = pw * sub;
        let phi0 = -0.5 * (cols - 1) as f64 * dphi;
        let ds = 1.0 / CYL_OVERSAMPLE;
        let rows = (img.h as f64 / ds).ceil() as usize + 1;
        let s0 = -(0.5 * img.h as f64);
        let mut planes = vec![vec![f32::NAN; pw * rows]; sub];
        for x in 0..cols {
            let phi = phi0 + x as f64 * dphi;
            if phi.abs() >= half_fov + dphi {
                continue;
            }
            let (sn, cs) = phi.sin_cos();
            let u = k.cx - k.f * sn / cs;
            for y in 0..rows {
                let v = k.cy + (s0 + y as f64 * ds) / cs;
                if let Some(b) = img.sample(u, v) {
                    planes[x % sub][y * pw + x / sub] = b;
                }
            }
        }
        Self { planes, sub, pw, cols, rows, phi0, dphi, s0, inv_ds: CYL_OVERSAMPLE, ny, cos_half_fov: half_fov.cos() }
    }
}

/// Cylinder cells per image pixel (each direction).
const CYL_OVERSAMPLE: f64 = 2.0;

/// atan2 with |error| < 1e-5 rad (the coarse grid's columns are ~2 deg wide): a minimax
/// polynomial on [0, 1] and the octant symmetries.
#[inline]
fn fast_atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let (mn, mx) = if ax < ay { (ax, ay) } else { (ay, ax) };
    if mx == 0.0 {
        return 0.0;
    }
    let a = mn / mx;
    let s = a * a;
    // atan(a) / a as a polynomial in a^2, least squares on [0, 1] (max error 4.9e-6 rad).
    let mut r = a * (0.999_980_07 + s * (-0.332_694_42 + s * (0.194_019_86 + s * (-0.117_695_17 + s * (0.054_082_715 - 0.012_299_74 * s)))));
    if ay > ax {
        r = std::f32::consts::FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = std::f32::consts::PI - r;
    }
    if y < 0.0 {
        -r
    } else {
        r
    }
}

/// Scores of the whole coarse grid (dx, dy over the translation grid, every grid yaw, every
/// dz) at the coarse level, via the cylinder: the same score as [`score`] (NCC x sqrt(overlap),
/// `min_overlap`) up to the cylinder's resampling. Pushes (score, hypothesis) of the valid cells.
fn coarse_grid(kf: &Keyframe, cyl: &Cylinder, k: &Intrinsics, p: &RefineParams, out: &mut Vec<(f64, Hyp)>) -> usize {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for (checked above).
        return unsafe { coarse_grid_avx2(kf, cyl, k, p, out) };
    }
    coarse_grid_impl(kf, cyl, k, p, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn coarse_grid_avx2(kf: &Keyframe, cyl: &Cylinder, k: &Intrinsics, p: &RefineParams, out: &mut Vec<(f64, Hyp)>) -> usize {
    coarse_grid_impl(kf, cyl, k, p, out)
}

/// The coarse grid's body (compiled twice: baseline and AVX2 + FMA, where the loop over the
/// grid yaws vectorises).
#[inline(always)]
fn coarse_grid_impl(kf: &Keyframe, cyl: &Cylinder, k: &Intrinsics, p: &RefineParams, out: &mut Vec<(f64, Hyp)>) -> usize {
    let pts = &kf.levels[COARSE];
    let nt = (p.grid_m / p.grid_step_m).round() as i64;
    let nz = (p.grid_dz_m / p.grid_dz_step_m).round() as i64;
    let ny = cyl.ny;
    let nyaw = 2 * ny + 1;
    let total = pts.len();
    if total == 0 {
        return 0;
    }
    let mut evals = 0;
    let near = (NEAR_M / cyl.cos_half_fov) as f32;
    let inv_dphi = (1.0 / cyl.dphi) as f32;
    let (phi0, s0, f, inv_ds) = (cyl.phi0 as f32, cyl.s0 as f32, k.f as f32, cyl.inv_ds as f32);
    let (xmax, ymax) = ((cyl.cols - 1) as f32, (cyl.rows - 1) as f32);
    let span = (ny * cyl.sub) as f32;
    // The reads run to the last padding lane: npad - 1 - ny steps above the point's column.
    let span_hi = ((nyaw.div_ceil(8) * 8 - 1 - ny) * cyl.sub) as f32;
    // Per point: (column X, 1 / rho) at the current translation; invalid points have rho = 0.
    let mut proj: Vec<(f32, f32)> = vec![(0.0, 0.0); total];
    // Accumulators per yaw (struct of arrays, padded to whole 8-lane vectors; the cylinder
    // planes are wide enough for the padding lanes, whose sums are ignored): n, sa, saa, sb, sab, sbb.
    let npad = nyaw.div_ceil(8) * 8;
    let mut acc = vec![vec![0f32; npad]; 6];
    for ix in -nt..=nt {
        for iy in -nt..=nt {
            let (dx, dy) = ((ix as f64 * p.grid_step_m) as f32, (iy as f64 * p.grid_step_m) as f32);
            for (pp, pt) in proj.iter_mut().zip(pts) {
                let (ox, oy) = (pt.ahead - dx, pt.left - dy);
                let rho = (ox * ox + oy * oy).sqrt();
                let x = (fast_atan2(oy, ox) - phi0) * inv_dphi;
                // Every yaw's columns (x - k sub, k in -ny..=ny, the padding lanes, and the next
                // column) must exist: a point outside them is out of view at every grid yaw.
                *pp = if rho >= near && x >= span && x + span_hi + 1.0 < xmax { (x, 1.0 / rho) } else { (0.0, 0.0) };
            }
            for iz in -nz..=nz {
                let fdz = f * (iz as f64 * p.grid_dz_step_m) as f32;
                for a in acc.iter_mut() {
                    a.fill(0.0);
                }
                for (&(x, inv), pt) in proj.iter().zip(pts) {
                    if inv == 0.0 {
                        continue;
                    }
                    let yf = ((pt.hz + fdz) * inv - s0) * inv_ds;
                    if !(yf >= 0.0 && yf < ymax - 1e-3) {
                        continue;
                    }
                    // Both are >= 0 here: truncation is the floor.
                    let (xi, yi) = (x as usize, yf as usize);
                    let (fx, fy) = (x - xi as f32, yf - yi as f32);
                    // Column for yaw k (k = ny - j): xi - k sub = (xi - ny sub) + j sub.
                    let c0 = xi - ny * cyl.sub;
                    let c1 = c0 + 1;
                    let (pa, ia) = (&cyl.planes[c0 % cyl.sub], c0 / cyl.sub);
                    let (pb, ib) = (&cyl.planes[c1 % cyl.sub], c1 / cyl.sub);
                    let (r0, r1) = (yi * cyl.pw, (yi + 1) * cyl.pw);
                    let (a00, a10) = (&pa[r0 + ia..r0 + ia + npad], &pa[r1 + ia..r1 + ia + npad]);
                    let (b01, b11) = (&pb[r0 + ib..r0 + ib + npad], &pb[r1 + ib..r1 + ib + npad]);
                    let (w00, w01, w10, w11) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy);
                    let (a, aa) = (pt.val, pt.val * pt.val);
                    let [an, asa, asaa, asb, asab, asbb] = &mut acc[..] else { unreachable!("six accumulators") };
                    let (an, asa, asaa) = (&mut an[..npad], &mut asa[..npad], &mut asaa[..npad]);
                    let (asb, asab, asbb) = (&mut asb[..npad], &mut asab[..npad], &mut asbb[..npad]);
                    for j in 0..npad {
                        let b = w00 * a00[j] + w01 * b01[j] + w10 * a10[j] + w11 * b11[j];
                        // NaN (a corner outside the query) = this yaw does not see the point.
                        let valid = b == b;
                        let v = if valid { 1.0 } else { 0.0 };
                        let b = if valid { b } else { 0.0 };
                        an[j] += v;
                        asa[j] += v * a;
                        asaa[j] += v * aa;
                        asb[j] += b;
                        asab[j] += a * b;
                        asbb[j] += b * b;
                    }
                }
                for j in 0..nyaw {
                    evals += 1;
                    let a = [acc[0][j], acc[1][j], acc[2][j], acc[3][j], acc[4][j], acc[5][j]];
                    let n = a[0] as f64;
                    if n < 8.0 || n < p.min_overlap * total as f64 {
                        continue;
                    }
                    let (sa, saa, sb, sab, sbb) = (a[1] as f64, a[2] as f64, a[3] as f64, a[4] as f64, a[5] as f64);
                    let cov = sab - sa * sb / n;
                    let va = saa - sa * sa / n;
                    let vb = sbb - sb * sb / n;
                    if va <= 1e-9 || vb <= 1e-9 {
                        continue;
                    }
                    let kyaw = ny as i64 - j as i64;
                    let h = [dx as f64, dy as f64, kyaw as f64 * p.grid_yaw_step, iz as f64 * p.grid_dz_step_m];
                    out.push((cov / (va * vb).sqrt() * (n / total as f64).sqrt(), h));
                }
            }
        }
    }
    evals
}

/// Align a query with one keyframe: coarse grid, then pattern search down the pyramid.
/// `None` when no hypothesis keeps enough of the database points in view.
pub fn align(kf: &Keyframe, q: &QueryPyramid, intr: &Intrinsics, p: &RefineParams) -> Option<Alignment> {
    let cyl = Cylinder::new(q, &intr.level(LEVELS[COARSE]), p);
    align_cyl(kf, q, &cyl, intr, p)
}

/// [`align`] with the query's cylinder built once (it depends on the query and the grid only).
pub fn align_cyl(kf: &Keyframe, q: &QueryPyramid, cyl: &Cylinder, intr: &Intrinsics, p: &RefineParams) -> Option<Alignment> {
    let ks: Vec<Intrinsics> = LEVELS.iter().map(|&l| intr.level(l)).collect();
    let (h, _, e1) = coarse_align(kf, q, cyl, &ks, p)?;
    let (h, s, e0) = local_search(kf, q, &ks, p, h, &[0]);
    s.is_finite().then(|| Alignment { rel: rel_of_hyp(h), score: s, evaluations: e1 + e0 })
}

/// The alignment down to 1/4 resolution: coarse grid, re-scoring, pattern search of each seed
/// at 1/8 and 1/4. Returns the best seed's (hypothesis, 1/4-resolution score, evaluations);
/// the 1/2-resolution search (the most expensive: 2,500 points) is left to the caller, which
/// runs it for the best seed only and only for candidates that can still win.
fn coarse_align(kf: &Keyframe, q: &QueryPyramid, cyl: &Cylinder, ks: &[Intrinsics], p: &RefineParams) -> Option<(Hyp, f64, usize)> {
    let mut grid: Vec<(f64, Hyp)> = Vec::new();
    let mut evals = coarse_grid(kf, cyl, &ks[COARSE], p, &mut grid);
    if grid.is_empty() {
        return None;
    }
    // Only the best `rescore` cells matter: partial selection, then those sorted.
    let keep = p.rescore.min(grid.len());
    if keep < grid.len() {
        grid.select_nth_unstable_by(keep - 1, |a, b| b.0.total_cmp(&a.0));
        grid.truncate(keep);
    }
    grid.sort_by(|a, b| b.0.total_cmp(&a.0));
    // The coarse level alone is a poor judge between nearby cells: the best `rescore` cells
    // are re-scored at 1/4 resolution and the seeds taken in that order, skipping neighbours.
    let mut top: Vec<(f64, Hyp)> = grid
        .iter()
        .map(|&(_, h)| {
            evals += 1;
            (score(kf, q, &ks[COARSE - 1], COARSE - 1, h, p.min_overlap).unwrap_or(f64::NEG_INFINITY), h)
        })
        .collect();
    top.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut seeds: Vec<Hyp> = Vec::new();
    for (_, h) in &top {
        if seeds.len() >= p.seeds {
            break;
        }
        let near = seeds.iter().any(|s| {
            (s[0] - h[0]).abs() <= p.grid_step_m * 1.01 && (s[1] - h[1]).abs() <= p.grid_step_m * 1.01 && (s[2] - h[2]).abs() <= p.grid_yaw_step * 1.01
        });
        if !near {
            seeds.push(*h);
        }
    }
    let mut best: Option<(Hyp, f64)> = None;
    for seed in seeds {
        let (h, cur, n) = local_search(kf, q, ks, p, seed, &[2, 1]);
        evals += n;
        if cur.is_finite() && best.is_none_or(|b| cur > b.1) {
            best = Some((h, cur));
        }
    }
    let (h, s) = best?;
    Some((h, s, evals))
}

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
}

/// Refines retrieval results against a database with depth.
pub struct Refiner {
    root: PathBuf,
    /// Per index entry: (image, depth) paths relative to `root`.
    files: Vec<(String, String)>,
    /// Per index entry: its pose (for the verification neighbours).
    poses: Vec<Pose>,
    intr: Intrinsics,
    pub params: RefineParams,
    cache: Mutex<HashMap<usize, Arc<Keyframe>>>,
    cache_cap: usize,
}

/// Keyframes kept in memory (~65 KB each with the default point caps).
pub const DEFAULT_CACHE: usize = 2048;

impl Refiner {
    /// `database`: the posed-image set the index was built from (default: the one the index
    /// records). Its poses.csv must have a `depth` column (the export writes it); the
    /// horizontal field of view comes from the export's `meta.json` beside it (`image.hfov_deg`).
    pub fn open(index: &crate::index::PlaceIndex, database: Option<&Path>, params: RefineParams) -> Result<Self, RefineError> {
        params.validate()?;
        let root = match database {
            Some(d) => d.to_path_buf(),
            None => PathBuf::from(&index.meta.dataset.as_ref().ok_or(RefineError::NoDatabase)?.path),
        };
        let poses = root.join(crate::dataset::POSES_FILE);
        let text = std::fs::read_to_string(&poses).map_err(|e| RefineError::Read { path: poses.display().to_string(), message: e.to_string() })?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split(',').map(str::trim).collect();
        let col = |name: &str| header.iter().position(|h| *h == name);
        let ci = col("image").ok_or_else(|| RefineError::Read { path: poses.display().to_string(), message: "no image column".into() })?;
        let cd = col("depth").ok_or_else(|| RefineError::NoDepth { path: poses.display().to_string() })?;
        let mut depth_of: HashMap<&str, &str> = HashMap::new();
        for l in lines.filter(|l| !l.trim().is_empty()) {
            let f: Vec<&str> = l.split(',').collect();
            if let (Some(i), Some(d)) = (f.get(ci), f.get(cd)) {
                depth_of.insert(i.trim(), d.trim());
            }
        }
        let files = index
            .entries()
            .iter()
            .map(|e| match depth_of.get(e.image.as_str()) {
                Some(d) if !d.is_empty() => Ok((e.image.clone(), d.to_string())),
                _ => Err(RefineError::MissingEntry { path: poses.display().to_string(), image: e.image.clone() }),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta_path = root.parent().map(|p| p.join("meta.json")).unwrap_or_else(|| PathBuf::from("meta.json"));
        let meta: serde_json::Value = std::fs::read_to_string(&meta_path)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .ok_or_else(|| RefineError::Read { path: meta_path.display().to_string(), message: "cannot read the export's meta.json (needed for image.width/height/hfov_deg)".into() })?;
        let im = &meta["image"];
        let (w, h, hfov) = (im["width"].as_u64(), im["height"].as_u64(), im["hfov_deg"].as_f64());
        let (Some(w), Some(h), Some(hfov)) = (w, h, hfov) else {
            return Err(RefineError::Read { path: meta_path.display().to_string(), message: "image.width, image.height, image.hfov_deg expected".into() });
        };
        if !(hfov > 1.0 && hfov < 179.0) || w < 16 || h < 16 {
            return Err(RefineError::Read { path: meta_path.display().to_string(), message: format!("image {w}x{h}, hfov {hfov} deg: expected >= 16 px and 1..179 deg") });
        }
        let poses = index.entries().iter().map(|e| e.pose).collect();
        Ok(Self::with_files(root, files, poses, Intrinsics::from_hfov(w as usize, h as usize, hfov.to_radians()), params))
    }

    /// A refiner over explicit files (tests, other datasets): `files[i]` = (image, depth PNG)
    /// relative to `root` and `poses[i]` its pose, for index entry i.
    pub fn with_files(root: PathBuf, files: Vec<(String, String)>, poses: Vec<Pose>, intr: Intrinsics, params: RefineParams) -> Self {
        assert_eq!(files.len(), poses.len(), "one pose per database file");
        Self { root, files, poses, intr, params, cache: Mutex::new(HashMap::new()), cache_cap: DEFAULT_CACHE }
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
        let d = Depth::load_png(&dp)?;
        let want = (self.intr.width, self.intr.height);
        if (im.width() as usize, im.height() as usize) != want || (d.w, d.h) != want {
            return Err(RefineError::DepthFormat {
                path: dp.display().to_string(),
                expected: format!("{}x{} (as meta.json)", want.0, want.1),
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

    /// Refine: align the query with each of the first `params.candidates` matches, keep the best.
    /// `Ok(None)` when no candidate could be aligned (no hypothesis kept enough overlap).
    pub fn refine(&self, query: &RgbImage, matches: &[Match]) -> Result<Option<Refined>, RefineError> {
        if (query.width() as usize, query.height() as usize) != (self.intr.width, self.intr.height) {
            return Err(RefineError::QuerySize { expected: format!("{}x{}", self.intr.width, self.intr.height), actual: format!("{}x{}", query.width(), query.height()) });
        }
        let q = QueryPyramid::new(query);
        let p = &self.params;
        let cyl = Cylinder::new(&q, &self.intr.level(LEVELS[COARSE]), p);
        let ks: Vec<Intrinsics> = LEVELS.iter().map(|&l| self.intr.level(l)).collect();
        let mut alignments = Vec::new();
        let mut used: Vec<usize> = Vec::new();
        // Phase 1, every candidate down to 1/4 resolution.
        let mut coarse = Vec::new();
        for (rank, m) in matches.iter().take(p.candidates).enumerate() {
            let kf = self.keyframe(m.id)?;
            used.push(m.id);
            if let Some((h, s1, _)) = coarse_align(&kf, &q, &cyl, &ks, p) {
                coarse.push((rank, m.pose, kf, h, s1));
            }
        }
        // Phase 2, at 1/2 resolution only the candidates whose 1/4-resolution score is within
        // `prune` of the best: the final score is the 1/2-resolution one, and a candidate that far
        // behind at 1/4 does not overtake (the 1/2-resolution search only moves the pose by a few cm).
        let best1 = coarse.iter().map(|c| c.4).fold(f64::NEG_INFINITY, f64::max);
        let mut best1_all = best1;
        for (rank, db, kf, h, s1) in &coarse {
            if *s1 < best1 - p.prune {
                continue;
            }
            let (h, s, _) = local_search(kf, &q, &ks, p, *h, &[0]);
            if s.is_finite() {
                alignments.push((*rank, compose(db, &rel_of_hyp(h)), s));
            }
        }
        // Verification: the best distinct hypotheses, re-aligned from database images near
        // them. A true pose is seen by its neighbours too, and the nearest one warps with the
        // least distortion; an aliased one finds no support.
        let mut order: Vec<usize> = (0..alignments.len()).collect();
        order.sort_by(|&a, &b| alignments[b].2.total_cmp(&alignments[a].2));
        let mut hyps: Vec<(usize, Pose)> = Vec::new();
        for i in order {
            let (rank, pose, _) = alignments[i];
            if hyps.len() >= p.expand {
                break;
            }
            if hyps.iter().all(|(_, h)| h.planar_distance(&pose) > 1.0 || h.yaw_error(&pose) > 20f64.to_radians()) {
                hyps.push((rank, pose));
            }
        }
        for (rank, h) in hyps {
            let mut near: Vec<(f64, usize)> = self
                .poses
                .iter()
                .enumerate()
                .filter(|(id, dp)| !used.contains(id) && dp.planar_distance(&h) <= p.expand_radius_m && dp.yaw_error(&h) <= p.expand_yaw)
                // 1 rad of heading counts as 2 m: a view facing the same way shares more.
                .map(|(id, dp)| (dp.planar_distance(&h) + 2.0 * dp.yaw_error(&h), id))
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            for &(_, id) in near.iter().take(p.expand_images) {
                used.push(id);
                let kf = self.keyframe(id)?;
                let db = self.poses[id];
                let r = relative(&h, &db);
                let (h1, s1, _) = local_search(&kf, &q, &ks, p, [r.dx, r.dy, r.dyaw, r.dz], &[1]);
                // The same pruning rule, against the best 1/4-resolution score seen so far.
                if !s1.is_finite() || s1 < best1_all - p.prune {
                    continue;
                }
                best1_all = best1_all.max(s1);
                let (h0, s0, _) = local_search(&kf, &q, &ks, p, h1, &[0]);
                if s0.is_finite() {
                    alignments.push((rank, compose(&db, &rel_of_hyp(h0)), s0));
                }
            }
        }
        Ok(choose(alignments))
    }
}

/// The best-scoring alignment, with its support.
pub fn choose(alignments: Vec<(usize, Pose, f64)>) -> Option<Refined> {
    let &(candidate, pose, s) = alignments.iter().max_by(|a, b| a.2.total_cmp(&b.2))?;
    let support = alignments.iter().filter(|(_, p, _)| p.planar_distance(&pose) <= 0.5 && p.yaw_error(&pose) <= 10f64.to_radians()).count();
    Some(Refined { pose, score: s.clamp(0.0, 1.0), candidate, support, alignments })
}

/// The query's pose relative to a database pose, as the refinement parameterises it.
pub fn rel_of(query: &Pose, db: &Pose) -> RelativePose {
    relative(query, db)
}

/// A synthetic textured box room for tests and checks: renders the view (RGB) and its planar
/// depth (m) from a camera at `pose` (eye at `pose.z + 1.3` m), with the model above. The room spans
/// [0, 8] x [0, 6] m, floor z = 0, ceiling z = 3; every surface has a smooth non-periodic
/// pattern, and brightness falls with distance (a stand-in for Doom's light diminishing).
pub fn synthetic_room_view(pose: &Pose, intr: &Intrinsics) -> (RgbImage, Depth) {
    let (w, h) = (intr.width, intr.height);
    let mut img = RgbImage::new(w as u32, h as u32);
    let mut depth = vec![0f32; w * h];
    let (s, c) = pose.yaw.sin_cos();
    let eye = pose.z + 1.3;
    let tex = |a: f64, b: f64, k: f64| -> f64 {
        0.5 + 0.18 * (1.7 * a + k).sin() * (1.3 * b).cos() + 0.12 * (3.1 * a - 2.3 * b + 2.0 * k).sin() + 0.1 * ((0.9 * a + 0.4 * b + k).sin() * 5.0).tanh() + 0.06 * ((5.3 * a).sin() * (4.7 * b + k).sin())
    };
    for j in 0..h {
        for i in 0..w {
            // Camera ray with planar depth 1: (right, down, forward).
            let xr = (i as f64 + 0.5 - intr.cx) / intr.f;
            let yd = (j as f64 + 0.5 - intr.cy) / intr.f;
            // World direction: forward (c, s), right (s, -c), up = -down.
            let dx = c + xr * s;
            let dy = s - xr * c;
            let dz = -yd;
            let mut best = (f64::INFINITY, 0.0);
            let mut consider = |t: f64, v: f64| {
                if t > 1e-6 && t < best.0 {
                    best = (t, v);
                }
            };
            for (plane, d, o) in [(0.0, dx, pose.x), (8.0, dx, pose.x)] {
                if d.abs() > 1e-12 {
                    let t = (plane - o) / d;
                    let (py, pz) = (pose.y + t * dy, eye + t * dz);
                    if (0.0..=6.0).contains(&py) && (0.0..=3.0).contains(&pz) {
                        consider(t, tex(py, pz, plane));
                    }
                }
            }
            for (plane, d, o) in [(0.0, dy, pose.y), (6.0, dy, pose.y)] {
                if d.abs() > 1e-12 {
                    let t = (plane - o) / d;
                    let (px, pz) = (pose.x + t * dx, eye + t * dz);
                    if (0.0..=8.0).contains(&px) && (0.0..=3.0).contains(&pz) {
                        consider(t, tex(px, pz, 1.0 + plane));
                    }
                }
            }
            for (plane, k) in [(0.0, 3.0), (3.0, 4.0)] {
                if dz.abs() > 1e-12 {
                    let t = (plane - eye) / dz;
                    let (px, py) = (pose.x + t * dx, pose.y + t * dy);
                    if (0.0..=8.0).contains(&px) && (0.0..=6.0).contains(&py) {
                        consider(t, tex(px, py, k));
                    }
                }
            }
            let (t, v) = best;
            if t.is_finite() {
                let light = 1.0 / (1.0 + 0.08 * t);
                let g = (255.0 * v * light).clamp(0.0, 255.0) as u8;
                img.put_pixel(i as u32, j as u32, image::Rgb([g, g, g]));
                depth[j * w + i] = t as f32;
            }
        }
    }
    (img, Depth { w, h, m: depth })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_levels_halve_continuous_coordinates() {
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        assert!((k.f - 112.0 / 0.75).abs() < 0.05, "{}", k.f);
        let k2 = k.level(2);
        assert_eq!((k2.width, k2.height), (56, 56));
        assert!((k2.f - k.f / 4.0).abs() < 1e-12 && (k2.cx - 28.0).abs() < 1e-12);
    }

    #[test]
    fn local_normalisation_removes_gain_and_offset() {
        // The same pattern under a different gain and offset normalises to (nearly) the same image.
        let w = 16;
        let base: Vec<f32> = (0..w * w).map(|i| (((i % w) as f32 * 0.9).sin() + ((i / w) as f32 * 0.7).cos()) * 40.0 + 100.0).collect();
        let g1 = Grey { w, h: w, v: base.clone() };
        let g2 = Grey { w, h: w, v: base.iter().map(|x| 0.5 * x + 30.0).collect() };
        let (n1, _) = g1.normalized(2, 1e-3);
        let (n2, _) = g2.normalized(2, 1e-3);
        let max = n1.v.iter().zip(&n2.v).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(max < 1e-3, "{max}");
        // Zero mean over an interior window's centre neighbourhood is not guaranteed per pixel,
        // but a constant image normalises to exactly zero.
        let (n3, sd) = Grey { w, h: w, v: vec![7.0; w * w] }.normalized(2, 4.0);
        assert!(n3.v.iter().all(|v| v.abs() < 1e-6) && sd.iter().all(|s| *s < 1e-3));
    }

    #[test]
    fn bilinear_sampling_interpolates_between_pixel_centres() {
        let g = Grey { w: 2, h: 2, v: vec![0.0, 10.0, 20.0, 30.0] };
        assert_eq!(g.sample(0.5, 0.5), Some(0.0));
        assert_eq!(g.sample(1.5, 1.5), Some(30.0));
        assert!((g.sample(1.0, 1.0).unwrap() - 15.0).abs() < 1e-6);
        assert!((g.sample(1.0, 0.5).unwrap() - 5.0).abs() < 1e-6);
        assert_eq!(g.sample(0.4, 1.0), None);
        assert_eq!(g.sample(1.0, 1.6), None);
    }

    #[test]
    fn depth_downsampling_keeps_the_nearest_valid_depth() {
        let d = Depth { w: 2, h: 2, m: vec![0.0, 3.0, 2.0, 5.0] };
        assert_eq!(d.down2().m, vec![2.0]);
        assert_eq!(Depth { w: 2, h: 2, m: vec![0.0; 4] }.down2().m, vec![0.0]);
    }

    #[test]
    fn the_true_pose_scores_best_and_ncc_is_one_for_itself() {
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        let db = Pose::from_degrees(2.0, 3.0, 0.0, 0.0);
        let (im, d) = synthetic_room_view(&db, &k);
        let kf = Keyframe::new(&im, &d, &k, &RefineParams::default().max_points);
        let q = QueryPyramid::new(&im);
        let s0 = score(&kf, &q, &k.level(1), 0, [0.0, 0.0, 0.0, 0.0], 0.3).unwrap();
        assert!(s0 > 0.97, "{s0}");
        for h in [[0.3, 0.0, 0.0, 0.0], [0.0, 0.3, 0.0, 0.0], [0.0, 0.0, 0.05, 0.0], [0.0, 0.0, 0.0, 0.2]] {
            let s = score(&kf, &q, &k.level(1), 0, h, 0.3).unwrap();
            assert!(s < s0 - 0.05, "{h:?}: {s} vs {s0}");
        }
    }

    #[test]
    fn fast_atan2_matches_std_in_every_quadrant() {
        for i in 0..2000 {
            let t = -3.14 + i as f32 * 0.00314;
            for r in [0.01f32, 1.0, 37.0] {
                let (y, x) = (r * t.sin(), r * t.cos());
                let e = (fast_atan2(y, x) - y.atan2(x)).abs();
                assert!(e < 2e-5, "{t} {r}: {e}");
            }
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }

    #[test]
    fn cylinder_coarse_grid_agrees_with_the_direct_score() {
        // The cylinder resamples the coarse query; its grid scores must track the direct warp's
        // on every cell (the seeds are then re-scored exactly) and peak at the same hypothesis.
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        let db = Pose::from_degrees(2.0, 3.0, 0.0, 10.0);
        let truth = Pose::from_degrees(3.0, 3.5, 0.0, 30.0);
        let (im, d) = synthetic_room_view(&db, &k);
        let (qi, _) = synthetic_room_view(&truth, &k);
        let p = RefineParams::default();
        let kf = Keyframe::new(&im, &d, &k, &p.max_points);
        let q = QueryPyramid::new(&qi);
        let kc = k.level(LEVELS[COARSE]);
        let cyl = Cylinder::new(&q, &kc, &p);
        let mut grid = Vec::new();
        let evals = coarse_grid(&kf, &cyl, &kc, &p, &mut grid);
        assert_eq!(evals, 3 * 13 * 13 * 19);
        assert!(grid.len() > evals / 4, "{} valid cells", grid.len());
        let mut worst = 0f64;
        let mut matched = 0;
        for (s, h) in &grid {
            if let Some(e) = score(&kf, &q, &kc, COARSE, *h, p.min_overlap) {
                worst = worst.max((s - e).abs());
                matched += 1;
            }
        }
        assert!(matched > grid.len() * 9 / 10, "{matched} of {}", grid.len());
        assert!(worst < 0.15, "max |cylinder - direct| = {worst}");
        let best = grid.iter().max_by(|a, b| a.0.total_cmp(&b.0)).unwrap().1;
        let direct = grid.iter().filter_map(|(_, h)| Some((score(&kf, &q, &kc, COARSE, *h, p.min_overlap)?, *h))).max_by(|a, b| a.0.total_cmp(&b.0)).unwrap().1;
        assert_eq!(best, direct, "the cylinder and the direct warp peak at the same cell");
        let r = relative(&truth, &db);
        assert!((best[0] - r.dx).abs() <= 0.5 && (best[1] - r.dy).abs() <= 0.5 && (best[2] - r.dyaw).abs() <= 5.1f64.to_radians(), "{best:?} vs {r:?}");
    }

    #[test]
    fn choose_takes_the_best_score_and_counts_agreeing_candidates() {
        let a = vec![
            (0, Pose::from_degrees(0.0, 0.0, 0.0, 0.0), 0.5),
            (1, Pose::from_degrees(5.0, 0.0, 0.0, 0.0), 0.8),
            (2, Pose::from_degrees(5.3, 0.0, 0.0, 5.0), 0.6),
        ];
        let r = choose(a).unwrap();
        assert_eq!((r.candidate, r.support), (1, 2));
        assert!((r.score - 0.8).abs() < 1e-12);
        assert!(choose(vec![]).is_none());
    }
}

/// Diagnostics for error analysis: the score of hypothesis `rel` against database entry `id`
/// at pyramid index `li` (0 = 1/2 resolution), and the full alignment.
pub fn debug_candidate(r: &Refiner, query: &RgbImage, id: usize, rel: RelativePose) -> Result<(Vec<Option<f64>>, Option<Alignment>), RefineError> {
    let q = QueryPyramid::new(query);
    let kf = r.keyframe(id)?;
    let s = (0..LEVELS.len()).map(|li| score(&kf, &q, &r.intr.level(LEVELS[li]), li, [rel.dx, rel.dy, rel.dyaw, rel.dz], r.params.min_overlap)).collect();
    Ok((s, align(&kf, &q, &r.intr, &r.params)))
}
