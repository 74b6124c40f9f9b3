//! COLMAP text-model import (`cameras.txt`, `images.txt`) into a posed-image set.
//!
//! `images.txt` holds two lines per image: `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` and
//! then the 2-D points (that second line may be empty, so blank lines are not skipped blindly).
//! The pose is world-to-camera: `X_cam = R X_world + t`; the camera centre is `C = -R^T t`.
//! Camera axes: x right, y down, z forward. The yaw is that of the forward axis projected on
//! the ground plane, the plane orthogonal to the chosen up axis of the reconstruction.

use super::{DatasetError, PosedImage, PosedImageSet};
use crate::geometry::Pose;
use std::collections::HashMap;
use std::path::Path;

/// Which world axis of the reconstruction points up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum UpAxis {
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

impl UpAxis {
    /// A right-handed frame (e1, e2, up) of unit world axes: output x = e1, y = e2, z = up.
    fn frame(self) -> ([f64; 3], [f64; 3], [f64; 3]) {
        const X: [f64; 3] = [1.0, 0.0, 0.0];
        const Y: [f64; 3] = [0.0, 1.0, 0.0];
        const Z: [f64; 3] = [0.0, 0.0, 1.0];
        let neg = |v: [f64; 3]| [-v[0], -v[1], -v[2]];
        match self {
            UpAxis::PosZ => (X, Y, Z),
            UpAxis::PosX => (Y, Z, X),
            UpAxis::PosY => (Z, X, Y),
            // Swapping e1 and e2 flips the handedness back for a negative up axis.
            UpAxis::NegZ => (Y, X, neg(Z)),
            UpAxis::NegX => (Z, Y, neg(X)),
            UpAxis::NegY => (X, Z, neg(Y)),
        }
    }
}

/// One registered image of a COLMAP model.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    pub id: u64,
    /// World-to-camera rotation as a unit quaternion (w, x, y, z).
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u64,
    pub name: String,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Rotation matrix (row-major) of a quaternion (w, x, y, z), normalised first.
pub fn quat_to_rot(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

impl ColmapImage {
    /// Camera centre in world coordinates, `C = -R^T t`, and the forward (camera +z) axis in
    /// world coordinates, `R^T e_z` (the third row of R).
    pub fn centre_and_forward(&self) -> ([f64; 3], [f64; 3]) {
        let r = quat_to_rot(self.qvec);
        let t = self.tvec;
        let c = [
            -(r[0][0] * t[0] + r[1][0] * t[1] + r[2][0] * t[2]),
            -(r[0][1] * t[0] + r[1][1] * t[1] + r[2][1] * t[2]),
            -(r[0][2] * t[0] + r[1][2] * t[1] + r[2][2] * t[2]),
        ];
        (c, r[2])
    }

    /// The pose in the vloc convention for a given up axis; `None` when the camera looks
    /// straight up or down (no yaw is defined).
    pub fn pose(&self, up: UpAxis) -> Option<Pose> {
        let (c, f) = self.centre_and_forward();
        let (e1, e2, u) = up.frame();
        let (fx, fy) = (dot(f, e1), dot(f, e2));
        if fx.hypot(fy) < 1e-9 {
            return None;
        }
        Some(Pose::new(dot(c, e1), dot(c, e2), dot(c, u), fy.atan2(fx)))
    }
}

fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))
}

/// Camera ids defined in `cameras.txt` (`CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`).
pub fn read_cameras(path: &Path) -> Result<HashMap<u64, String>, DatasetError> {
    let text = read_text(path)?;
    let mut cams = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        let bad = |message: String| DatasetError::Row { path: path.display().to_string(), line: i as u64 + 1, message };
        if f.len() < 4 {
            return Err(bad(format!("expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {} fields", f.len())));
        }
        let id: u64 = f[0].parse().map_err(|_| bad(format!("CAMERA_ID '{}' is not an integer", f[0])))?;
        cams.insert(id, f[1].to_string());
    }
    Ok(cams)
}

/// Parse `images.txt`: pose lines and their (possibly empty) points lines, in pairs.
pub fn read_images(path: &Path) -> Result<Vec<ColmapImage>, DatasetError> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    let mut expect_points = false;
    for (i, raw) in text.lines().enumerate() {
        let line_no = i as u64 + 1;
        if raw.starts_with('#') {
            continue;
        }
        if expect_points {
            // The POINTS2D line of the previous image: may be empty; its content is not needed.
            expect_points = false;
            continue;
        }
        let line = raw.trim();
        if line.is_empty() {
            continue; // trailing blank lines between records are harmless
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        let p = path.display().to_string();
        if f.len() < 10 {
            return Err(DatasetError::Row {
                path: p,
                line: line_no,
                message: format!("expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {} fields", f.len()),
            });
        }
        let num = |k: usize, field: &str| -> Result<f64, DatasetError> {
            let v: f64 = f[k].parse().map_err(|_| DatasetError::BadField {
                path: p.clone(),
                line: line_no,
                field: field.to_string(),
                value: f[k].to_string(),
                expected: "a finite number".to_string(),
            })?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(DatasetError::BadField {
                    path: p.clone(),
                    line: line_no,
                    field: field.to_string(),
                    value: f[k].to_string(),
                    expected: "a finite number".to_string(),
                })
            }
        };
        let int = |k: usize, field: &str| -> Result<u64, DatasetError> {
            f[k].parse().map_err(|_| DatasetError::BadField {
                path: p.clone(),
                line: line_no,
                field: field.to_string(),
                value: f[k].to_string(),
                expected: "a non-negative integer".to_string(),
            })
        };
        let qvec = [num(1, "QW")?, num(2, "QX")?, num(3, "QY")?, num(4, "QZ")?];
        if qvec.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return Err(DatasetError::BadField {
                path: p,
                line: line_no,
                field: "QW..QZ".into(),
                value: "0 0 0 0".into(),
                expected: "a non-zero quaternion".into(),
            });
        }
        out.push(ColmapImage {
            id: int(0, "IMAGE_ID")?,
            qvec,
            tvec: [num(5, "TX")?, num(6, "TY")?, num(7, "TZ")?],
            camera_id: int(8, "CAMERA_ID")?,
            // Names may contain spaces: everything after CAMERA_ID.
            name: f[9..].join(" "),
        });
        expect_points = true;
    }
    Ok(out)
}

/// Summary of an import.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ImportReport {
    pub images: usize,
    pub skipped_vertical: usize,
    pub out: String,
}

/// Import a COLMAP text model: write `OUT/poses.csv` and copy the images into `OUT`.
/// The output is built in a temporary directory beside `OUT` and renamed into place, so a
/// failed import leaves nothing behind. `OUT` must not exist yet.
pub fn import(sparse_dir: &Path, images_dir: &Path, out: &Path, up: UpAxis) -> Result<ImportReport, DatasetError> {
    if out.exists() {
        return Err(DatasetError::Invalid {
            path: out.display().to_string(),
            message: "already exists: choose a new output directory".into(),
        });
    }
    let cams = read_cameras(&sparse_dir.join("cameras.txt"))?;
    let images_txt = sparse_dir.join("images.txt");
    let images = read_images(&images_txt)?;
    if images.is_empty() {
        return Err(DatasetError::Invalid { path: images_txt.display().to_string(), message: "no registered images".into() });
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
    let tmp = tempfile::Builder::new().prefix(".vloc-import-").tempdir_in(parent).map_err(|e| DatasetError::io(parent, e))?;
    let mut entries = Vec::with_capacity(images.len());
    let mut skipped = 0;
    for im in &images {
        if !cams.contains_key(&im.camera_id) {
            return Err(DatasetError::Invalid {
                path: images_txt.display().to_string(),
                message: format!("image {} '{}' uses camera {} which cameras.txt does not define", im.id, im.name, im.camera_id),
            });
        }
        let Some(pose) = im.pose(up) else {
            tracing::warn!(image = %im.name, "camera looks along the up axis: no yaw, skipped");
            skipped += 1;
            continue;
        };
        let src = images_dir.join(&im.name);
        if !src.is_file() {
            return Err(DatasetError::Invalid {
                path: images_txt.display().to_string(),
                message: format!("image '{}' not found in {} (looked for {})", im.name, images_dir.display(), src.display()),
            });
        }
        let dst = tmp.path().join(&im.name);
        if let Some(d) = dst.parent() {
            std::fs::create_dir_all(d).map_err(|e| DatasetError::io(d, e))?;
        }
        if std::fs::hard_link(&src, &dst).is_err() {
            std::fs::copy(&src, &dst).map_err(|e| DatasetError::io(&src, e))?;
        }
        entries.push(PosedImage { image: im.name.clone(), pose, line: 0 });
    }
    PosedImageSet::write_poses(tmp.path(), &entries)?;
    let tmp_path = tmp.keep();
    std::fs::rename(&tmp_path, out).map_err(|e| {
        let _ = std::fs::remove_dir_all(&tmp_path);
        DatasetError::io(out, e)
    })?;
    Ok(ImportReport { images: entries.len(), skipped_vertical: skipped, out: out.display().to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_1_SQRT_2;

    /// Two hand-made cameras in a z-up world.
    /// Camera 1 at C = (1, 2, 1.5) looking along +x (yaw 0): camera z = world x,
    /// camera x (right) = world -y, camera y (down) = world -z. R rows = camera axes in world:
    /// R = [[0,-1,0],[0,0,-1],[1,0,0]], t = -R C.
    /// Camera 2 at C = (-3, 0.5, 1.5) looking along +y (yaw 90): rows [[1,0,0],[0,0,-1],[0,1,0]].
    fn two_camera_model(dir: &Path) {
        std::fs::write(dir.join("cameras.txt"), "# Camera list\n1 PINHOLE 64 48 50 50 32 24\n").unwrap();
        // Quaternions of those rotations (w, x, y, z), computed by hand:
        // R1: trace = 0 -> w = 0.5, x = (R21 - R12)/(4w) = (0 - -1)/2 = 0.5, y = (R02 - R20)/2 = (0-1)/2 = -0.5,
        //     z = (R10 - R01)/2 = (0 - -1)/2 = 0.5.
        // R2: trace = 1 -> w = sqrt(2)/2, x = (R21 - R12)/(4w) = (1 - -1)/(2 sqrt 2) = sqrt(2)/2, y = 0, z = 0.
        // t = -R C: t1 = -(R1 C1) = -(-2, -1.5, 1) = (2, 1.5, -1); t2 = -(R2 C2) = -(-3, -1.5, 0.5) = (3, 1.5, -0.5).
        let s = FRAC_1_SQRT_2;
        let text = format!(
            "# Image list\n1 0.5 0.5 -0.5 0.5 2 1.5 -1 1 a.png\n10.0 20.0 -1\n2 {s} {s} 0 0 3 1.5 -0.5 1 sub/b.png\n\n"
        );
        std::fs::write(dir.join("images.txt"), text).unwrap();
    }

    #[test]
    fn hand_made_two_camera_model() {
        let d = tempfile::tempdir().unwrap();
        two_camera_model(d.path());
        let ims = read_images(&d.path().join("images.txt")).unwrap();
        assert_eq!(ims.len(), 2);
        assert_eq!(ims[1].name, "sub/b.png");
        let p1 = ims[0].pose(UpAxis::PosZ).unwrap();
        assert!((p1.x - 1.0).abs() < 1e-12 && (p1.y - 2.0).abs() < 1e-12 && (p1.z - 1.5).abs() < 1e-12, "{p1}");
        assert!(p1.yaw_deg().abs() < 1e-9, "{p1}");
        let p2 = ims[1].pose(UpAxis::PosZ).unwrap();
        assert!((p2.x + 3.0).abs() < 1e-12 && (p2.y - 0.5).abs() < 1e-12 && (p2.z - 1.5).abs() < 1e-12, "{p2}");
        assert!((p2.yaw_deg() - 90.0).abs() < 1e-9, "{p2}");
        // Same world seen with a y-up convention: the frame is (z, x, y).
        let q = ims[0].pose(UpAxis::PosY).unwrap();
        assert!((q.x - 1.5).abs() < 1e-12 && (q.y - 1.0).abs() < 1e-12 && (q.z - 2.0).abs() < 1e-12, "{q}");
    }

    #[test]
    fn import_writes_a_valid_set_and_fails_cleanly() {
        let d = tempfile::tempdir().unwrap();
        let sparse = d.path().join("sparse");
        let imgs = d.path().join("images");
        std::fs::create_dir_all(&sparse).unwrap();
        std::fs::create_dir_all(imgs.join("sub")).unwrap();
        two_camera_model(&sparse);
        image::RgbImage::new(8, 6).save(imgs.join("a.png")).unwrap();
        // The second image is missing: the import fails and leaves no output behind.
        let out = d.path().join("out");
        let e = import(&sparse, &imgs, &out, UpAxis::PosZ).unwrap_err().to_string();
        assert!(e.contains("sub/b.png") && e.contains("not found"), "{e}");
        assert!(!out.exists());
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 2, "no temp dirs left behind");
        image::RgbImage::new(8, 6).save(imgs.join("sub/b.png")).unwrap();
        let rep = import(&sparse, &imgs, &out, UpAxis::PosZ).unwrap();
        assert_eq!(rep.images, 2);
        let (set, _) = PosedImageSet::check(&out).unwrap();
        assert!((set.entries[1].pose.yaw_deg() - 90.0).abs() < 1e-9);
        assert!(import(&sparse, &imgs, &out, UpAxis::PosZ).unwrap_err().to_string().contains("already exists"));
    }

    #[test]
    fn malformed_images_txt() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("images.txt"), "1 0.5 0.5 x 0.5 2 1.5 -1 1 a.png\n\n").unwrap();
        let e = read_images(&d.path().join("images.txt")).unwrap_err().to_string();
        assert!(e.contains(":1") && e.contains("QY"), "{e}");
    }
}
