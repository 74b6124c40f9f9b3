//! A synthetic RGB-D posed-image set: a textured box room rendered by ray casting with any
//! pinhole camera (`vloc dataset synthesize`). It checks the RGB-D path (the set's own
//! `camera.json`, depth in its unit) on intrinsics other than Freedoom's, and what the refine
//! estimator does when queries break its level-camera assumption (`--query-pitch-deg`).
//!
//! The room spans [0, 8] x [0, 6] m, floor z = 0, ceiling z = 3, with two square pillars
//! (occlusions and parallax: a bare box's walls alias, a shift along a wall looking much like a
//! turn); the eye is 1.3 m above a pose's z. Every surface has a smooth non-periodic pattern,
//! and brightness falls with distance (a stand-in for Doom's light diminishing).

use super::camera::Camera;
use super::{DatasetError, PosedImage, PosedImageSet};
use crate::geometry::Pose;
use image::{ImageBuffer, Luma, RgbImage};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::path::Path;

/// Eye height above a pose's z (m).
pub const EYE_M: f64 = 1.3;
/// The room's extent: x in [0, ROOM.0], y in [0, ROOM.1], z in [0, ROOM.2] (m).
pub const ROOM: (f64, f64, f64) = (8.0, 6.0, 3.0);
/// Floor-to-ceiling pillars: [x0, x1, y0, y1] (m).
pub const PILLARS: [[f64; 4]; 2] = [[0.8, 1.2, 4.5, 4.9], [2.8, 3.2, 1.3, 1.7]];
/// Poses nearer a pillar than this (m) are not used by [`write_set`].
const PILLAR_CLEARANCE_M: f64 = 0.3;

/// Distance (m) on the floor from (x, y) to the nearest pillar (0 inside one).
pub fn pillar_distance(x: f64, y: f64) -> f64 {
    PILLARS.iter().map(|b| (b[0] - x).max(x - b[1]).max(0.0).hypot((b[2] - y).max(y - b[3]).max(0.0))).fold(f64::INFINITY, f64::min)
}

/// The view from `pose` (eye `EYE_M` above its z) with the camera pitched up by `pitch` and
/// rolled clockwise by `roll` (radians; 0, 0 = a level camera), through `cam`: the image and its
/// planar depth in metres (along the optical axis, row-major, 0 where the ray leaves the room).
pub fn render(pose: &Pose, pitch: f64, roll: f64, cam: &Camera) -> (RgbImage, Vec<f32>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut img = RgbImage::new(w as u32, h as u32);
    let mut depth = vec![0f32; w * h];
    let (sy, cy) = pose.yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sr, cr) = roll.sin_cos();
    // Camera axes in the world: forward, right, up (right x forward), then the roll about forward.
    let fwd = [cy * cp, sy * cp, sp];
    let right0 = [sy, -cy, 0.0];
    let up0 = [right0[1] * fwd[2] - right0[2] * fwd[1], right0[2] * fwd[0] - right0[0] * fwd[2], right0[0] * fwd[1] - right0[1] * fwd[0]];
    let right: [f64; 3] = std::array::from_fn(|k| cr * right0[k] - sr * up0[k]);
    let up: [f64; 3] = std::array::from_fn(|k| sr * right0[k] + cr * up0[k]);
    let eye = [pose.x, pose.y, pose.z + EYE_M];
    // Smooth waves of metres for the wide basin, and value noise (0.4, 0.15 and 0.05 m cells)
    // for detail at every scale that no shift along a wall repeats (sums of a few sines are
    // nearly periodic, and a wall seen from 1 m needs texture at centimetres).
    let tex = |a: f64, b: f64, k: f64| -> f64 {
        let noise = |cell: f64, seed: f64| value_noise(a / cell, b / cell, (seed + k) as u64) - 0.5;
        0.5 + 0.12 * (1.7 * a + k).sin() * (1.3 * b).cos() + 0.07 * (3.1 * a - 2.3 * b + 2.0 * k).sin() + 0.05 * ((0.9 * a + 0.4 * b + k).sin() * 5.0).tanh()
            + 0.14 * noise(0.4, 0.0) + 0.12 * noise(0.15, 100.0) + 0.1 * noise(0.05, 200.0)
    };
    for j in 0..h {
        for i in 0..w {
            // The ray through pixel (i, j) with planar depth 1 (pixel centres at integers).
            let xr = (i as f64 - cam.cx) / cam.fx;
            let yd = (j as f64 - cam.cy) / cam.fy;
            let d: [f64; 3] = std::array::from_fn(|k| fwd[k] + xr * right[k] - yd * up[k]);
            let mut best = (f64::INFINITY, 0.0);
            // Walls x = 0 / 8 and y = 0 / 6, floor and ceiling: the nearest hit inside its face.
            for (axis, plane, k) in [(0, 0.0, 0.0), (0, ROOM.0, ROOM.0), (1, 0.0, 1.0), (1, ROOM.1, 1.0 + ROOM.1), (2, 0.0, 3.0), (2, ROOM.2, 4.0)] {
                if d[axis].abs() < 1e-12 {
                    continue;
                }
                let t = (plane - eye[axis]) / d[axis];
                if !(t > 1e-6 && t < best.0) {
                    continue;
                }
                let p: [f64; 3] = std::array::from_fn(|a| eye[a] + t * d[a]);
                let inside = [ROOM.0, ROOM.1, ROOM.2].iter().enumerate().all(|(a, &m)| a == axis || (0.0..=m).contains(&p[a]));
                if inside {
                    // The pattern's coordinates on the face: the two other axes.
                    let (u, v) = match axis {
                        0 => (p[1], p[2]),
                        1 => (p[0], p[2]),
                        _ => (p[0], p[1]),
                    };
                    best = (t, tex(u, v, k));
                }
            }
            // The pillars' side faces (x = x0 / x1, y = y0 / y1), floor to ceiling.
            for (n, b) in PILLARS.iter().enumerate() {
                for (axis, plane, lo, hi) in [(0, b[0], b[2], b[3]), (0, b[1], b[2], b[3]), (1, b[2], b[0], b[1]), (1, b[3], b[0], b[1])] {
                    if d[axis].abs() < 1e-12 {
                        continue;
                    }
                    let t = (plane - eye[axis]) / d[axis];
                    if !(t > 1e-6 && t < best.0) {
                        continue;
                    }
                    let (along, z) = (eye[1 - axis] + t * d[1 - axis], eye[2] + t * d[2]);
                    if (lo..=hi).contains(&along) && (0.0..=ROOM.2).contains(&z) {
                        best = (t, tex(3.0 * along, 3.0 * z, 10.0 + 2.0 * n as f64 + axis as f64));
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
    (img, depth)
}

/// Value noise in [0, 1]: a hashed value per integer lattice point, blended with smoothstep
/// weights; `seed` picks an independent pattern.
fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let lattice = |i: f64, j: f64| -> f64 {
        // SplitMix64 of the lattice point and the seed.
        let mut z = (i as i64 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (j as i64 as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let top = lattice(x0, y0) + sx * (lattice(x0 + 1.0, y0) - lattice(x0, y0));
    let bot = lattice(x0, y0 + 1.0) + sx * (lattice(x0 + 1.0, y0 + 1.0) - lattice(x0, y0 + 1.0));
    top + sy * (bot - top)
}

/// What `vloc dataset synthesize` writes.
#[derive(Debug, Clone)]
pub struct SynthSpec {
    pub camera: Camera,
    /// Database positions on a grid of this spacing (m) inside the room, 1 m from the walls.
    pub spacing_m: f64,
    /// Database headings per position (evenly spaced from 0).
    pub headings: u32,
    /// Query views at seeded random poses (1 m from the walls, any yaw).
    pub queries: usize,
    pub seed: u64,
    /// The queries' camera pitch and roll (degrees; the database is level).
    pub query_pitch_deg: f64,
    pub query_roll_deg: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SynthReport {
    pub database: String,
    pub database_images: usize,
    pub queries: String,
    pub query_images: usize,
    pub camera: Camera,
}

/// Write `OUT/db` (an RGB-D posed-image set: images, 16-bit depth PNGs, `camera.json`) and
/// `OUT/queries` (a posed-image set with the ground truth). Built in a temporary directory
/// beside `OUT` and renamed into place; `OUT` must not exist.
pub fn write_set(out: &Path, spec: &SynthSpec) -> Result<SynthReport, DatasetError> {
    if out.exists() {
        return Err(DatasetError::Invalid { path: out.display().to_string(), message: "already exists: choose a new output directory".into() });
    }
    if !(spec.spacing_m >= 0.1 && spec.spacing_m.is_finite()) || spec.headings == 0 {
        return Err(DatasetError::Invalid { path: out.display().to_string(), message: format!("spacing {} m, {} headings: expected >= 0.1 m and >= 1", spec.spacing_m, spec.headings) });
    }
    if !(spec.query_pitch_deg.abs() < 80.0 && spec.query_roll_deg.abs() < 80.0) {
        return Err(DatasetError::Invalid { path: out.display().to_string(), message: format!("query pitch {} / roll {} deg: expected |angle| < 80", spec.query_pitch_deg, spec.query_roll_deg) });
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
    let tmp = tempfile::Builder::new().prefix(".vloc-synth-").tempdir_in(parent).map_err(|e| DatasetError::io(parent, e))?;
    let (db, qd) = (tmp.path().join("db"), tmp.path().join("queries"));
    let mut poses = Vec::new();
    let n = |extent: f64| ((extent - 2.0) / spec.spacing_m).floor() as usize;
    for ix in 0..=n(ROOM.0) {
        for iy in 0..=n(ROOM.1) {
            let (x, y) = (1.0 + ix as f64 * spec.spacing_m, 1.0 + iy as f64 * spec.spacing_m);
            if pillar_distance(x, y) < PILLAR_CLEARANCE_M {
                continue;
            }
            for k in 0..spec.headings {
                poses.push(Pose::from_degrees(x, y, 0.0, 360.0 * k as f64 / spec.headings as f64));
            }
        }
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(spec.seed);
    let mut queries = Vec::with_capacity(spec.queries);
    while queries.len() < spec.queries {
        let (x, y, yaw) = (rng.random_range(1.0..ROOM.0 - 1.0), rng.random_range(1.0..ROOM.1 - 1.0), rng.random_range(-180.0..180.0));
        if pillar_distance(x, y) >= PILLAR_CLEARANCE_M {
            queries.push(Pose::from_degrees(x, y, 0.0, yaw));
        }
    }
    let save = |dir: &Path, name: &str, img: &RgbImage| -> Result<(), DatasetError> {
        let p = dir.join(name);
        std::fs::create_dir_all(p.parent().expect("a file in a directory")).map_err(|e| DatasetError::io(dir, e))?;
        img.save(&p).map_err(|e| DatasetError::Invalid { path: p.display().to_string(), message: e.to_string() })
    };
    let mut entries = Vec::new();
    let mut depths = Vec::new();
    for (i, p) in poses.iter().enumerate() {
        let (img, d) = render(p, 0.0, 0.0, &spec.camera);
        let (name, dname) = (format!("images/{i:05}.png"), format!("depth/{i:05}.png"));
        save(&db, &name, &img)?;
        let units: Vec<u16> = d.iter().map(|m| (*m as f64 / spec.camera.depth_scale).round().clamp(0.0, 65_535.0) as u16).collect();
        let dp = db.join(&dname);
        std::fs::create_dir_all(dp.parent().expect("a file in a directory")).map_err(|e| DatasetError::io(&db, e))?;
        ImageBuffer::<Luma<u16>, _>::from_raw(spec.camera.width, spec.camera.height, units)
            .expect("one depth per pixel")
            .save(&dp)
            .map_err(|e| DatasetError::Invalid { path: dp.display().to_string(), message: e.to_string() })?;
        entries.push(PosedImage { image: name, pose: *p, line: 0 });
        depths.push(dname);
    }
    PosedImageSet::write_poses_with(&db, &entries, &[("depth", depths)])?;
    spec.camera.write(&db)?;
    let (pitch, roll) = (spec.query_pitch_deg.to_radians(), spec.query_roll_deg.to_radians());
    let mut qentries = Vec::new();
    for (i, p) in queries.iter().enumerate() {
        let (img, _) = render(p, pitch, roll, &spec.camera);
        let name = format!("images/{i:05}.png");
        save(&qd, &name, &img)?;
        qentries.push(PosedImage { image: name, pose: *p, line: 0 });
    }
    PosedImageSet::write_poses(&qd, &qentries)?;
    let tmp_path = tmp.keep();
    std::fs::rename(&tmp_path, out).map_err(|e| {
        let _ = std::fs::remove_dir_all(&tmp_path);
        DatasetError::io(out, e)
    })?;
    Ok(SynthReport {
        database: out.join("db").display().to_string(),
        database_images: entries.len(),
        queries: out.join("queries").display().to_string(),
        query_images: qentries.len(),
        camera: spec.camera.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_is_planar_and_walls_are_where_they_should_be() {
        // Facing +x from (2, 3): the wall x = 8 is 6 m ahead; planar depth is 6 in every
        // column that sees that wall (not the ray length).
        let cam = Camera::from_hfov(64, 48, 60.0, 0.001);
        let (_, d) = render(&Pose::from_degrees(2.0, 3.0, 0.0, 0.0), 0.0, 0.0, &cam);
        let row = 24;
        for col in [10, 32, 54] {
            assert!((d[row * 64 + col] - 6.0).abs() < 1e-4, "col {col}: {}", d[row * 64 + col]);
        }
        // Pitched up, the centre ray reaches the ceiling's height sooner along the wall:
        // the same wall is hit farther up, its planar depth 6 / cos(pitch).
        let (_, dp) = render(&Pose::from_degrees(2.0, 3.0, 0.0, 0.0), 10f64.to_radians(), 0.0, &cam);
        let c = dp[24 * 64 + 32] as f64;
        assert!((c - 6.0 / 10f64.to_radians().cos()).abs() < 0.05, "{c}");
    }

    #[test]
    fn writes_an_rgbd_set_with_its_camera() {
        let d = tempfile::tempdir().unwrap();
        let cam = Camera { width: 40, height: 30, fx: 33.0, fy: 32.0, cx: 20.5, cy: 14.0, depth_scale: 0.001 };
        let spec = SynthSpec { camera: cam.clone(), spacing_m: 3.0, headings: 2, queries: 3, seed: 1, query_pitch_deg: 0.0, query_roll_deg: 0.0 };
        let out = d.path().join("syn");
        let rep = write_set(&out, &spec).unwrap();
        // 3 x 2 positions (x 1, 4, 7; y 1, 4) x 2 headings; none near a pillar.
        assert_eq!((rep.database_images, rep.query_images), (12, 3));
        assert!(pillar_distance(1.0, 4.0) > 0.3 && pillar_distance(3.0, 1.5) == 0.0);
        let (set, check) = PosedImageSet::check(&out.join("db")).unwrap();
        assert_eq!(check.camera.as_ref(), Some(&cam));
        assert!(set.depth_path(&set.entries[0]).unwrap().is_file());
        PosedImageSet::check(&out.join("queries")).unwrap();
        assert!(write_set(&out, &spec).unwrap_err().to_string().contains("already exists"));
    }
}
