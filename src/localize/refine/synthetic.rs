//! A synthetic textured box room rendered by ray casting with any pinhole intrinsics: the
//! RGB-D views the tests and the synthetic benchmark set are made of.

use super::pyramid::{Depth, Intrinsics};
use crate::geometry::Pose;
use image::RgbImage;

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
            let xr = (i as f64 + 0.5 - intr.cx) / intr.fx;
            let yd = (j as f64 + 0.5 - intr.cy) / intr.fy;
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
