//! Import of 7-Scenes sequences (Shotton et al., CVPR 2013) into an RGB-D posed-image set.
//!
//! A scene directory holds `seq-XX/` folders of frames, each three files:
//! `frame-NNNNNN.color.png` (8-bit RGB), `frame-NNNNNN.depth.png` (16-bit, millimetres, 65535 =
//! invalid) and `frame-NNNNNN.pose.txt` (a 4x4 camera-to-world matrix, camera axes x right,
//! y down, z forward), and the splits `TrainSplit.txt` / `TestSplit.txt` (lines `sequence1`,
//! ... naming `seq-01`, ...). The dataset gives the intrinsics as focal length (585, 585) and
//! principal point (320, 240); its colour and depth cameras are not registered to each other,
//! and the depth is used here as if it were (a few pixels of misalignment at 1 m).
//!
//! The output is a posed-image set with a `depth` column and `camera.json`: the colour images
//! (hard-linked where possible), the depth rewritten with 0 for unknown (the set's convention),
//! and `pitch_deg` / `roll_deg` columns saying how far each camera is from level, which the
//! refine estimator assumes (see `localize::refine`): a hand-held sequence is not level.

use super::camera::Camera;
use super::{DatasetError, PosedImage, PosedImageSet};
use crate::geometry::Pose;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Which sequences to import.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    /// The sequences of `TrainSplit.txt`.
    Train,
    /// The sequences of `TestSplit.txt`.
    Test,
    /// Every `seq-*` directory.
    All,
}

/// The world's up direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Up {
    /// The mean of the cameras' up axes (hand-held cameras are held roughly upright).
    Auto,
    #[value(name = "x")]
    PosX,
    #[value(name = "y")]
    PosY,
    #[value(name = "z")]
    PosZ,
    #[value(name = "-x")]
    NegX,
    #[value(name = "-y")]
    NegY,
    #[value(name = "-z")]
    NegZ,
}

#[derive(Debug, Clone)]
pub struct ImportOptions {
    pub split: Split,
    /// Explicit sequence directories (`seq-01`, ...) instead of a split.
    pub sequences: Option<Vec<String>>,
    /// Keep every n-th frame of each sequence.
    pub every: usize,
    pub up: Up,
    /// Pinhole intrinsics (pixels, pixel centres at integers).
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self { split: Split::All, sequences: None, every: 1, up: Up::Auto, fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0 }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ImportReport {
    pub out: String,
    pub sequences: Vec<String>,
    pub frames: usize,
    /// Frames whose camera looks along the up axis (no yaw).
    pub skipped_vertical: usize,
    pub camera: Camera,
    /// The world up axis used, in the source frame.
    pub up: [f64; 3],
    /// |pitch| and |roll| of the cameras (degrees): median and maximum.
    pub pitch_deg_median: f64,
    pub pitch_deg_max: f64,
    pub roll_deg_median: f64,
    pub roll_deg_max: f64,
}

/// A camera-to-world pose: rotation (row-major; columns = camera axes in the world) and centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraToWorld {
    pub r: [[f64; 3]; 3],
    pub c: [f64; 3],
}

impl CameraToWorld {
    /// Column `k` of the rotation: camera axis k (x right, y down, z forward) in the world.
    pub fn axis(&self, k: usize) -> [f64; 3] {
        [self.r[0][k], self.r[1][k], self.r[2][k]]
    }
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn normalized(a: [f64; 3]) -> Option<[f64; 3]> {
    let n = dot(a, a).sqrt();
    (n > 1e-9).then(|| a.map(|v| v / n))
}

/// Parse a `frame-NNNNNN.pose.txt`: 4 rows of 4 numbers, the last row (0, 0, 0, 1), a rotation.
pub fn parse_pose(text: &str, path: &Path) -> Result<CameraToWorld, DatasetError> {
    let p = path.display().to_string();
    let rows: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    if rows.len() != 4 {
        return Err(DatasetError::Invalid { path: p, message: format!("{} non-empty lines, expected 4 rows of a 4x4 camera-to-world matrix", rows.len()) });
    }
    let mut m = [[0f64; 4]; 4];
    for (i, row) in rows.iter().enumerate() {
        let f: Vec<&str> = row.split_whitespace().collect();
        if f.len() != 4 {
            return Err(DatasetError::Row { path: p, line: i as u64 + 1, message: format!("{} numbers, expected 4", f.len()) });
        }
        for (j, v) in f.iter().enumerate() {
            m[i][j] = v.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| DatasetError::Row { path: p.clone(), line: i as u64 + 1, message: format!("'{v}' is not a finite number") })?;
        }
    }
    if m[3].iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > 1e-6) {
        return Err(DatasetError::Row { path: p, line: 4, message: format!("{:?}, expected 0 0 0 1", m[3]) });
    }
    let r = [[m[0][0], m[0][1], m[0][2]], [m[1][0], m[1][1], m[1][2]], [m[2][0], m[2][1], m[2][2]]];
    let t = CameraToWorld { r, c: [m[0][3], m[1][3], m[2][3]] };
    let (x, y, z) = (t.axis(0), t.axis(1), t.axis(2));
    let err = [dot(x, x) - 1.0, dot(y, y) - 1.0, dot(z, z) - 1.0, dot(x, y), dot(y, z), dot(x, z)].iter().fold(0f64, |a, e| a.max(e.abs()));
    if err > 1e-3 || dot(cross(x, y), z) < 0.0 {
        return Err(DatasetError::Invalid { path: p, message: format!("the upper-left 3x3 block is not a rotation (orthonormality error {err:.1e})") });
    }
    Ok(t)
}

/// A right-handed world frame (e1, e2, up) for an up direction: e1 is the world axis most
/// orthogonal to up, made orthogonal to it.
fn frame(up: [f64; 3]) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let axes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let a = *axes.iter().min_by(|a, b| dot(**a, up).abs().total_cmp(&dot(**b, up).abs())).expect("three axes");
    let d = dot(a, up);
    let e1 = normalized([a[0] - d * up[0], a[1] - d * up[1], a[2] - d * up[2]]).expect("an axis not along up");
    (e1, cross(up, e1), up)
}

/// The vloc pose of a camera (position in the (e1, e2, up) frame, yaw of its forward axis on
/// the ground plane) and its pitch and roll (radians: asin of forward . up and right . up);
/// `None` when it looks along the up axis.
pub fn planar_pose(t: &CameraToWorld, up: [f64; 3]) -> Option<(Pose, f64, f64)> {
    let (e1, e2, u) = frame(up);
    let f = t.axis(2);
    let (fx, fy) = (dot(f, e1), dot(f, e2));
    if fx.hypot(fy) < 1e-6 {
        return None;
    }
    let pitch = dot(f, u).clamp(-1.0, 1.0).asin();
    let roll = dot(t.axis(0), u).clamp(-1.0, 1.0).asin();
    Some((Pose::new(dot(t.c, e1), dot(t.c, e2), dot(t.c, u), fy.atan2(fx)), pitch, roll))
}

fn up_vector(up: Up, poses: &[CameraToWorld]) -> Option<[f64; 3]> {
    Some(match up {
        Up::PosX => [1.0, 0.0, 0.0],
        Up::PosY => [0.0, 1.0, 0.0],
        Up::PosZ => [0.0, 0.0, 1.0],
        Up::NegX => [-1.0, 0.0, 0.0],
        Up::NegY => [0.0, -1.0, 0.0],
        Up::NegZ => [0.0, 0.0, -1.0],
        // Camera up = -y (y points down in the image).
        Up::Auto => normalized(poses.iter().fold([0.0; 3], |acc, t| {
            let y = t.axis(1);
            [acc[0] - y[0], acc[1] - y[1], acc[2] - y[2]]
        }))?,
    })
}

/// The sequence directories to import (sorted).
fn sequences(scene: &Path, o: &ImportOptions) -> Result<Vec<String>, DatasetError> {
    if let Some(s) = &o.sequences {
        return Ok(s.clone());
    }
    let file = match o.split {
        Split::All => {
            let mut seqs: Vec<String> = std::fs::read_dir(scene)
                .map_err(|e| DatasetError::io(scene, e))?
                .filter_map(|e| e.ok())
                .filter(|e| e.path().is_dir())
                .filter_map(|e| e.file_name().to_str().map(str::to_string))
                .filter(|n| n.starts_with("seq-"))
                .collect();
            seqs.sort();
            return Ok(seqs);
        }
        Split::Train => "TrainSplit.txt",
        Split::Test => "TestSplit.txt",
    };
    let path = scene.join(file);
    let text = std::fs::read_to_string(&path).map_err(|e| DatasetError::io(&path, e))?;
    let mut out = Vec::new();
    for (i, l) in text.lines().enumerate() {
        let l = l.trim();
        if l.is_empty() {
            continue;
        }
        let n: u32 = l.strip_prefix("sequence").and_then(|n| n.parse().ok()).ok_or_else(|| DatasetError::Row { path: path.display().to_string(), line: i as u64 + 1, message: format!("'{l}': expected sequenceN") })?;
        out.push(format!("seq-{n:02}"));
    }
    Ok(out)
}

/// The frame numbers of a sequence directory (from its `frame-NNNNNN.pose.txt` files), sorted.
fn frames(dir: &Path) -> Result<Vec<String>, DatasetError> {
    let mut out: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| DatasetError::io(dir, e))?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.strip_suffix(".pose.txt")).map(str::to_string))
        .filter(|n| n.starts_with("frame-"))
        .collect();
    out.sort();
    Ok(out)
}

/// Import the sequences of `scene` into the RGB-D posed-image set `out` (which must not exist;
/// built in a temporary directory beside it and renamed into place).
pub fn import(scene: &Path, out: &Path, o: &ImportOptions) -> Result<ImportReport, DatasetError> {
    if out.exists() {
        return Err(DatasetError::Invalid { path: out.display().to_string(), message: "already exists: choose a new output directory".into() });
    }
    if o.every == 0 {
        return Err(DatasetError::Invalid { path: scene.display().to_string(), message: "--every 0: expected at least 1".into() });
    }
    let seqs = sequences(scene, o)?;
    if seqs.is_empty() {
        return Err(DatasetError::Invalid { path: scene.display().to_string(), message: "no sequences (seq-XX directories) to import".into() });
    }
    // Every selected frame's files and pose, checked before anything is written.
    let mut picked: Vec<(String, String, CameraToWorld)> = Vec::new();
    for s in &seqs {
        let dir = scene.join(s);
        let names = frames(&dir)?;
        if names.is_empty() {
            return Err(DatasetError::Invalid { path: dir.display().to_string(), message: "no frame-NNNNNN.pose.txt files".into() });
        }
        for n in names.iter().step_by(o.every) {
            let pp = dir.join(format!("{n}.pose.txt"));
            let text = std::fs::read_to_string(&pp).map_err(|e| DatasetError::io(&pp, e))?;
            picked.push((s.clone(), n.clone(), parse_pose(&text, &pp)?));
        }
    }
    let first = scene.join(&picked[0].0).join(format!("{}.color.png", picked[0].1));
    let (w, h) = image::image_dimensions(&first).map_err(|e| DatasetError::Invalid { path: first.display().to_string(), message: e.to_string() })?;
    let camera = Camera::parse(&serde_json::json!({"width": w, "height": h, "fx": o.fx, "fy": o.fy, "cx": o.cx, "cy": o.cy, "depth_scale": 0.001}).to_string(), Path::new("--fx/--fy/--cx/--cy"))?;
    let poses: Vec<CameraToWorld> = picked.iter().map(|p| p.2).collect();
    let up = up_vector(o.up, &poses).ok_or_else(|| DatasetError::Invalid { path: scene.display().to_string(), message: "the cameras' up axes cancel out: pass --up".into() })?;

    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
    let tmp = tempfile::Builder::new().prefix(".vloc-import-").tempdir_in(parent).map_err(|e| DatasetError::io(parent, e))?;
    let (mut entries, mut depth, mut pitch_col, mut roll_col) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut pitches, mut rolls) = (Vec::new(), Vec::new());
    let mut skipped = 0;
    for (seq, name, t) in &picked {
        let Some((pose, pitch, roll)) = planar_pose(t, up) else {
            skipped += 1;
            continue;
        };
        let src: PathBuf = scene.join(seq);
        let (color, dep) = (format!("{seq}/{name}.color.png"), format!("{seq}/{name}.depth.png"));
        std::fs::create_dir_all(tmp.path().join(seq)).map_err(|e| DatasetError::io(tmp.path(), e))?;
        let (cs, cd) = (src.join(format!("{name}.color.png")), tmp.path().join(&color));
        let dims = image::image_dimensions(&cs).map_err(|e| DatasetError::Invalid { path: cs.display().to_string(), message: e.to_string() })?;
        if dims != (w, h) {
            return Err(DatasetError::Invalid { path: cs.display().to_string(), message: format!("{}x{}, the first frame is {w}x{h}", dims.0, dims.1) });
        }
        if std::fs::hard_link(&cs, &cd).is_err() {
            std::fs::copy(&cs, &cd).map_err(|e| DatasetError::io(&cs, e))?;
        }
        rewrite_depth(&src.join(format!("{name}.depth.png")), &tmp.path().join(&dep), (w, h))?;
        entries.push(PosedImage { image: color, pose, line: 0 });
        depth.push(dep);
        pitch_col.push(format!("{:.3}", pitch.to_degrees()));
        roll_col.push(format!("{:.3}", roll.to_degrees()));
        pitches.push(pitch.to_degrees().abs());
        rolls.push(roll.to_degrees().abs());
    }
    if entries.is_empty() {
        return Err(DatasetError::Invalid { path: scene.display().to_string(), message: "every frame looks along the up axis: pass --up".into() });
    }
    PosedImageSet::write_poses_with(tmp.path(), &entries, &[("depth", depth), ("pitch_deg", pitch_col), ("roll_deg", roll_col)])?;
    camera.write(tmp.path())?;
    let tmp_path = tmp.keep();
    std::fs::rename(&tmp_path, out).map_err(|e| {
        let _ = std::fs::remove_dir_all(&tmp_path);
        DatasetError::io(out, e)
    })?;
    let stat = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], *v.last().expect("non-empty"))
    };
    let ((pm, px), (rm, rx)) = (stat(&mut pitches), stat(&mut rolls));
    Ok(ImportReport {
        out: out.display().to_string(),
        sequences: seqs,
        frames: entries.len(),
        skipped_vertical: skipped,
        camera,
        up,
        pitch_deg_median: pm,
        pitch_deg_max: px,
        roll_deg_median: rm,
        roll_deg_max: rx,
    })
}

/// Copy a 7-Scenes depth PNG with 65535 (invalid) written as 0 (unknown); checks its size.
fn rewrite_depth(src: &Path, dst: &Path, size: (u32, u32)) -> Result<(), DatasetError> {
    let bad = |message: String| DatasetError::Invalid { path: src.display().to_string(), message };
    let img = match crate::imageio::read_image_file_dynamic(src) {
        Ok(img) => img,
        Err(crate::imageio::ImageDecodeError::Io(e)) => return Err(DatasetError::io(src, e)),
        Err(e) => return Err(bad(e.to_string())),
    };
    let image::DynamicImage::ImageLuma16(mut d) = img else {
        return Err(bad(format!("{:?}, expected a 16-bit greyscale depth PNG (millimetres)", img.color())));
    };
    if d.dimensions() != size {
        return Err(bad(format!("{}x{}, the colour frames are {}x{}", d.width(), d.height(), size.0, size.1)));
    }
    for p in d.pixels_mut() {
        if p[0] == u16::MAX {
            p[0] = 0;
        }
    }
    d.save(dst).map_err(|e| DatasetError::Invalid { path: dst.display().to_string(), message: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_text(r: [[f64; 3]; 3], c: [f64; 3]) -> String {
        (0..3).map(|i| format!("{} {} {} {}\n", r[i][0], r[i][1], r[i][2], c[i])).collect::<String>() + "0 0 0 1\n"
    }

    #[test]
    fn a_level_camera_in_a_y_down_world() {
        // KinectFusion-style world (y down): a camera at (1, -1.2, 2) looking along world +x.
        // Camera x (right) = world +z, y (down) = world +y, z (forward) = world +x.
        let r = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]];
        // Right-handed? x_cam x y_cam = (0,0,1) x (0,1,0) = (-1, 0, 0) = -z_cam: not a rotation.
        let e = parse_pose(&pose_text(r, [1.0, -1.2, 2.0]), Path::new("f.pose.txt")).unwrap_err().to_string();
        assert!(e.contains("f.pose.txt") && e.contains("rotation"), "{e}");
        // Right = world -z then: x_cam x y_cam = (0,0,-1) x (0,1,0) = (1,0,0) = z_cam.
        let r = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]];
        let t = parse_pose(&pose_text(r, [1.0, -1.2, 2.0]), Path::new("f.pose.txt")).unwrap();
        let up = up_vector(Up::Auto, &[t]).unwrap();
        assert_eq!(up, [0.0, -1.0, 0.0]);
        let (p, pitch, roll) = planar_pose(&t, up).unwrap();
        // Frame for up = -y: e1 = world x, e2 = up x e1 = world +z; height = -y = 1.2.
        assert!((p.x - 1.0).abs() < 1e-12 && (p.y - 2.0).abs() < 1e-12 && (p.z - 1.2).abs() < 1e-12, "{p}");
        assert!(p.yaw.abs() < 1e-12 && pitch.abs() < 1e-12 && roll.abs() < 1e-12);
        // Turned 90 deg left (towards e2 = world +z): forward = +z, right = +x.
        let r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let (p, _, _) = planar_pose(&parse_pose(&pose_text(r, [0.0; 3]), Path::new("g")).unwrap(), up).unwrap();
        assert!((p.yaw_deg() - 90.0).abs() < 1e-9, "{p}");
    }

    #[test]
    fn malformed_pose_files_name_the_file_and_line() {
        let e = parse_pose("1 0 0 0\n0 1 0 0\n0 0 1 0\n", Path::new("a.pose.txt")).unwrap_err().to_string();
        assert!(e.contains("a.pose.txt") && e.contains("expected 4 rows"), "{e}");
        let e = parse_pose("1 0 0 0\n0 1 0 nan\n0 0 1 0\n0 0 0 1\n", Path::new("a.pose.txt")).unwrap_err().to_string();
        assert!(e.contains("a.pose.txt:2") && e.contains("nan"), "{e}");
        let e = parse_pose("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", Path::new("a.pose.txt")).unwrap_err().to_string();
        assert!(e.contains("a.pose.txt:4") && e.contains("0 0 0 1"), "{e}");
        let e = parse_pose("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", Path::new("a.pose.txt")).unwrap_err().to_string();
        assert!(e.contains("not a rotation"), "{e}");
    }
}
