//! Images and pyramids: the camera model at each level, greyscale and depth maps, the query's
//! normalised pyramid and a database image's back-projected points.

use super::{RefineError, LEVELS, NORM_EPS, NORM_RADIUS};
use image::RgbImage;
use serde::Serialize;
use std::path::Path;

/// Pinhole intrinsics at one resolution, in continuous image coordinates (pixel (i, j) covers
/// [i, i + 1) x [j, j + 1), its centre at (i + 0.5, j + 0.5)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Intrinsics {
    pub width: usize,
    pub height: usize,
    /// Horizontal and vertical focal lengths (pixels).
    pub fx: f64,
    pub fy: f64,
    /// Principal point (continuous coordinates).
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the centre, horizontal field of view `hfov` (radians).
    pub fn from_hfov(width: usize, height: usize, hfov: f64) -> Self {
        let f = 0.5 * width as f64 / (0.5 * hfov).tan();
        Self { width, height, fx: f, fy: f, cx: 0.5 * width as f64, cy: 0.5 * height as f64 }
    }

    /// A posed-image set's camera file. `camera.json` gives the principal point with pixel
    /// centres at integer coordinates (OpenCV's convention): half a pixel is added here.
    pub fn from_camera(c: &crate::dataset::camera::Camera) -> Self {
        Self { width: c.width as usize, height: c.height as usize, fx: c.fx, fy: c.fy, cx: c.cx + 0.5, cy: c.cy + 0.5 }
    }

    /// The intrinsics after `levels` 2x2 box downsamplings (continuous coordinates halve).
    pub fn level(&self, levels: u32) -> Self {
        let s = 0.5f64.powi(levels as i32);
        Self { width: self.width >> levels, height: self.height >> levels, fx: self.fx * s, fy: self.fy * s, cx: self.cx * s, cy: self.cy * s }
    }

    /// The larger of the two half fields of view (radians): the bearing of the image column
    /// farthest from the principal point.
    pub fn max_half_fov(&self) -> f64 {
        (self.cx.max(self.width as f64 - self.cx) / self.fx).atan()
    }
}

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
    /// A 16-bit greyscale PNG; `scale` = metres per unit (the set's `camera.json`
    /// `depth_scale`; 0.001 for millimetres); 0 = unknown.
    pub fn load_png(path: &Path, scale: f64) -> Result<Self, RefineError> {
        let read = |e: String| RefineError::Read { path: path.display().to_string(), message: e };
        let img = crate::imageio::read_image_file_dynamic(path).map_err(|e| read(e.to_string()))?;
        let (w, h) = (img.width() as usize, img.height() as usize);
        match img {
            image::DynamicImage::ImageLuma16(b) => Ok(Self { w, h, m: b.into_raw().into_iter().map(|u| (u as f64 * scale) as f32).collect() }),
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

/// A query prepared for alignment: normalised images per level.
pub struct QueryPyramid {
    pub(super) levels: Vec<Grey>,
}

impl QueryPyramid {
    pub fn new(im: &RgbImage) -> Self {
        Self { levels: pyramid(&Grey::from_rgb(im)).iter().map(|g| g.normalized(NORM_RADIUS, NORM_EPS).0).collect() }
    }
}

/// One database pixel back-projected into its camera's floor frame.
#[derive(Debug, Clone, Copy)]
pub(super) struct Point {
    pub ahead: f32,
    pub left: f32,
    /// (v - cy) * Z: the image row offset times depth (v' = cy + hz / ahead').
    pub hz: f32,
    pub val: f32,
}

/// A level's points as a structure of arrays (the SIMD kernels load 16 of a field at once).
#[derive(Debug, Clone, Default)]
pub(super) struct Points {
    pub ahead: Vec<f32>,
    pub left: Vec<f32>,
    pub hz: Vec<f32>,
    pub val: Vec<f32>,
}

impl Points {
    fn from_points(pts: &[Point]) -> Self {
        Self {
            ahead: pts.iter().map(|p| p.ahead).collect(),
            left: pts.iter().map(|p| p.left).collect(),
            hz: pts.iter().map(|p| p.hz).collect(),
            val: pts.iter().map(|p| p.val).collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.val.len()
    }

    pub fn is_empty(&self) -> bool {
        self.val.is_empty()
    }

    pub fn get(&self, i: usize) -> Point {
        Point { ahead: self.ahead[i], left: self.left[i], hz: self.hz[i], val: self.val[i] }
    }
}

/// A database image prepared for alignment: points per level.
pub struct Keyframe {
    pub(super) levels: Vec<Points>,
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
                        pts.push(Point { ahead: z as f32, left: (-(u - k.cx) * z / k.fx) as f32, hz: ((v - k.cy) * z) as f32, val: n.v[y * n.w + x] });
                    }
                }
                let cap = max_points[i];
                if pts.len() > cap {
                    let stride = pts.len() as f64 / cap as f64;
                    pts = (0..cap).map(|j| pts[(j as f64 * stride) as usize]).collect();
                }
                Points::from_points(&pts)
            })
            .collect();
        Self { levels }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_levels_halve_continuous_coordinates() {
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        assert!((k.fx - 112.0 / 0.75).abs() < 0.05, "{}", k.fx);
        let k2 = k.level(2);
        assert_eq!((k2.width, k2.height), (56, 56));
        assert!((k2.fx - k.fx / 4.0).abs() < 1e-12 && (k2.cx - 28.0).abs() < 1e-12);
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
}
