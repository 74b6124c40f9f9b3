//! Posed-image sets and their importers.
//!
//! Format (kept exactly; other tools produce it): a directory with `poses.csv`, header
//! `image,x,y,z,yaw_deg`; `image` is a path relative to the directory; x, y, z in metres; yaw in
//! degrees counter-clockwise from +x with z up. Extra columns are allowed and ignored. Images are
//! PNG or JPEG of any size.
//!
//! RGB-D sets add a `depth` column (a 16-bit greyscale PNG per image, relative to the directory,
//! planar depth, 0 = unknown) and the camera file `camera.json` beside `poses.csv` (image size,
//! intrinsics, depth unit: see [`camera`]).

pub mod camera;
pub mod colmap;
pub mod export;
pub mod layout;
pub mod region;
pub mod sevenscenes;
pub mod synthetic;

use crate::geometry::Pose;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub const POSES_FILE: &str = "poses.csv";
pub const REQUIRED_COLUMNS: [&str; 5] = ["image", "x", "y", "z", "yaw_deg"];

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: missing column '{column}' in the header (expected image,x,y,z,yaw_deg; extra columns are allowed)")]
    MissingColumn { path: String, column: String },
    #[error("{path}:{line}: {message}")]
    Row { path: String, line: u64, message: String },
    #[error("{path}:{line}: field '{field}' = '{value}': expected {expected}")]
    BadField {
        path: String,
        line: u64,
        field: String,
        value: String,
        expected: String,
    },
    #[error("{path}:{line}: image '{image}' {problem}")]
    BadImage {
        path: String,
        line: u64,
        image: String,
        problem: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("{path}: field '{field}' = {value}: expected {expected}")]
    CameraField { path: String, field: String, value: String, expected: String },
    #[error("{path}: missing: a set with a depth column needs this camera file beside poses.csv (JSON: width, height, fx, fy, cx, cy or hfov_deg, depth_scale)")]
    NoCamera { path: String },
}

impl crate::util::Classify for DatasetError {
    /// A posed-image set is always the caller's input, also when it cannot be read.
    fn is_bad_input(&self) -> bool {
        match self {
            DatasetError::Io { .. }
            | DatasetError::MissingColumn { .. }
            | DatasetError::Row { .. }
            | DatasetError::BadField { .. }
            | DatasetError::BadImage { .. }
            | DatasetError::Invalid { .. }
            | DatasetError::CameraField { .. }
            | DatasetError::NoCamera { .. } => true,
        }
    }
}

impl DatasetError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DatasetError::Io { path: path.display().to_string(), source }
    }
}

/// One posed image: its path relative to the set's directory and its pose.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PosedImage {
    pub image: String,
    pub pose: Pose,
    /// 1-based line in `poses.csv` (0 for entries not read from a file).
    #[serde(skip)]
    pub line: u64,
}

/// A posed-image set rooted at a directory.
#[derive(Debug, Clone)]
pub struct PosedImageSet {
    pub root: PathBuf,
    pub entries: Vec<PosedImage>,
    /// RGB-D sets: the `depth` column and the camera file.
    pub rgbd: Option<Rgbd>,
}

/// The RGB-D part of a posed-image set.
#[derive(Debug, Clone)]
pub struct Rgbd {
    /// The depth image of each image (both relative to the set's directory), by image path.
    pub depth: HashMap<String, String>,
    /// `camera.json`; `None` when absent (a present but invalid file fails the load).
    pub camera: Option<camera::Camera>,
}

/// What `check` found, for `vloc dataset check`.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    pub root: String,
    pub images: usize,
    pub min_width: u32,
    pub max_width: u32,
    pub min_height: u32,
    pub max_height: u32,
    /// Bounding box of the positions: [min_x, min_y, min_z, max_x, max_y, max_z].
    pub bounds: [f64; 6],
    /// RGB-D sets: the camera file (every image and depth image has its size).
    pub camera: Option<camera::Camera>,
}

fn parse_f64(path: &Path, line: u64, field: &str, value: &str) -> Result<f64, DatasetError> {
    let v: f64 = value.trim().parse().map_err(|_| DatasetError::BadField {
        path: path.display().to_string(),
        line,
        field: field.to_string(),
        value: value.to_string(),
        expected: "a decimal number".to_string(),
    })?;
    if !v.is_finite() {
        return Err(DatasetError::BadField {
            path: path.display().to_string(),
            line,
            field: field.to_string(),
            value: value.to_string(),
            expected: "a finite number (no NaN or infinity)".to_string(),
        });
    }
    Ok(v)
}

impl PosedImageSet {
    /// Read `DIR/poses.csv`, validating the header and every row (not the images: see `check`).
    pub fn load(dir: &Path) -> Result<Self, DatasetError> {
        let csv_path = dir.join(POSES_FILE);
        let file = std::fs::File::open(&csv_path).map_err(|e| DatasetError::io(&csv_path, e))?;
        let mut rdr = csv::ReaderBuilder::new().has_headers(true).flexible(false).from_reader(file);
        let p = csv_path.display().to_string();
        let headers = rdr
            .headers()
            .map_err(|e| DatasetError::Row { path: p.clone(), line: 1, message: e.to_string() })?
            .clone();
        let mut idx = [0usize; 5];
        for (k, col) in REQUIRED_COLUMNS.iter().enumerate() {
            idx[k] = headers.iter().position(|h| h.trim() == *col).ok_or_else(|| {
                DatasetError::MissingColumn { path: p.clone(), column: col.to_string() }
            })?;
        }
        // RGB-D: a depth column; the camera file is read (and validated) whenever it exists.
        let depth_col = headers.iter().position(|h| h.trim() == "depth");
        let camera_path = dir.join(camera::CAMERA_FILE);
        let mut rgbd = match depth_col {
            Some(_) => Some(Rgbd { depth: HashMap::new(), camera: camera_path.is_file().then(|| camera::Camera::load(&camera_path)).transpose()? }),
            None => None,
        };
        let mut entries = Vec::new();
        for rec in rdr.records() {
            let rec = rec.map_err(|e| {
                let line = e.position().map(|pos| pos.line()).unwrap_or(0);
                DatasetError::Row { path: p.clone(), line, message: csv_message(&e) }
            })?;
            let line = rec.position().map(|pos| pos.line()).unwrap_or(0);
            let image = relative_path(&p, line, "image", &rec[idx[0]])?;
            if let (Some(c), Some(r)) = (depth_col, rgbd.as_mut()) {
                let d = relative_path(&p, line, "depth", &rec[c])?;
                r.depth.insert(image.clone(), d);
            }
            let x = parse_f64(&csv_path, line, "x", &rec[idx[1]])?;
            let y = parse_f64(&csv_path, line, "y", &rec[idx[2]])?;
            let z = parse_f64(&csv_path, line, "z", &rec[idx[3]])?;
            let yaw = parse_f64(&csv_path, line, "yaw_deg", &rec[idx[4]])?;
            entries.push(PosedImage { image, pose: Pose::from_degrees(x, y, z, yaw), line });
        }
        if entries.is_empty() {
            return Err(DatasetError::Invalid { path: p, message: "no rows: a posed-image set needs at least one image".into() });
        }
        Ok(Self { root: dir.to_path_buf(), entries, rgbd })
    }

    /// Absolute path of an entry's depth image (RGB-D sets).
    pub fn depth_path(&self, e: &PosedImage) -> Option<PathBuf> {
        Some(self.root.join(self.rgbd.as_ref()?.depth.get(&e.image)?))
    }

    /// The camera of an RGB-D set: an error naming the missing file when the set has a depth
    /// column but no `camera.json`; `None` for a set without depth.
    pub fn camera(&self) -> Result<Option<&camera::Camera>, DatasetError> {
        match &self.rgbd {
            None => Ok(None),
            Some(Rgbd { camera: Some(c), .. }) => Ok(Some(c)),
            Some(Rgbd { camera: None, .. }) => Err(DatasetError::NoCamera { path: self.root.join(camera::CAMERA_FILE).display().to_string() }),
        }
    }

    /// Absolute path of an entry's image.
    pub fn image_path(&self, e: &PosedImage) -> PathBuf {
        self.root.join(&e.image)
    }

    /// Load and additionally verify that every image exists and is a decodable PNG/JPEG
    /// (header only: dimensions are read, pixels are not decoded).
    pub fn check(dir: &Path) -> Result<(Self, CheckReport), DatasetError> {
        let set = Self::load(dir)?;
        let csv_path = dir.join(POSES_FILE).display().to_string();
        let mut rep = CheckReport {
            root: dir.display().to_string(),
            images: set.entries.len(),
            min_width: u32::MAX,
            max_width: 0,
            min_height: u32::MAX,
            max_height: 0,
            bounds: [f64::INFINITY, f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY],
            camera: set.camera()?.cloned(),
        };
        for e in &set.entries {
            let ip = set.image_path(e);
            let bad = |problem: String| DatasetError::BadImage {
                path: csv_path.clone(),
                line: e.line,
                image: e.image.clone(),
                problem,
            };
            if !ip.is_file() {
                return Err(bad(format!("does not exist (looked for {})", ip.display())));
            }
            // The whole container is checked (truncation, CRCs), not only the header: a cut
            // image would otherwise pass here and be decoded with its missing part filled in.
            let ((w, h), _) = crate::imageio::check_image_file(&ip).map_err(|err| match err {
                crate::imageio::ImageDecodeError::Io(err) => bad(format!("cannot be opened: {err}")),
                crate::imageio::ImageDecodeError::UnsupportedFormat(f) => bad(format!("is not a decodable image: not PNG or JPEG ({f})")),
                err => bad(format!("is not a decodable image: {err}")),
            })?;
            if let Some(c) = &rep.camera {
                if (w, h) != (c.width, c.height) {
                    return Err(bad(format!("is {w}x{h}, the camera file says {}x{}", c.width, c.height)));
                }
                check_depth(&set, e, c, &csv_path)?;
            }
            rep.min_width = rep.min_width.min(w);
            rep.max_width = rep.max_width.max(w);
            rep.min_height = rep.min_height.min(h);
            rep.max_height = rep.max_height.max(h);
            let p = e.pose;
            for (k, v) in [p.x, p.y, p.z].into_iter().enumerate() {
                rep.bounds[k] = rep.bounds[k].min(v);
                rep.bounds[k + 3] = rep.bounds[k + 3].max(v);
            }
        }
        Ok((set, rep))
    }

    /// Write `DIR/poses.csv` atomically (the images are the caller's business).
    pub fn write_poses(dir: &Path, entries: &[PosedImage]) -> Result<(), DatasetError> {
        Self::write_poses_with(dir, entries, &[])
    }

    /// [`Self::write_poses`] with extra columns after the required ones (`depth` for an RGB-D
    /// set; one value per entry).
    pub fn write_poses_with(dir: &Path, entries: &[PosedImage], extra: &[(&str, Vec<String>)]) -> Result<(), DatasetError> {
        let path = dir.join(POSES_FILE);
        if let Some((name, v)) = extra.iter().find(|(_, v)| v.len() != entries.len()) {
            return Err(DatasetError::Invalid { path: path.display().to_string(), message: format!("column '{name}' has {} values for {} entries", v.len(), entries.len()) });
        }
        let mut w = csv::Writer::from_writer(Vec::new());
        w.write_record(REQUIRED_COLUMNS.iter().copied().chain(extra.iter().map(|(n, _)| *n))).expect("in-memory write");
        for (i, e) in entries.iter().enumerate() {
            if !e.pose.is_finite() {
                return Err(DatasetError::Invalid {
                    path: dir.join(POSES_FILE).display().to_string(),
                    message: format!("refusing to write a non-finite pose for '{}'", e.image),
                });
            }
            let required = [e.image.clone(), fmt_num(e.pose.x), fmt_num(e.pose.y), fmt_num(e.pose.z), fmt_num(e.pose.yaw_deg())];
            w.write_record(required.into_iter().chain(extra.iter().map(|(_, v)| v[i].clone()))).expect("in-memory write");
        }
        let bytes = w.into_inner().expect("in-memory flush");
        crate::util::write_atomic(&path, &bytes).map_err(|e| DatasetError::io(&path, e))
    }
}

/// A path field of `poses.csv`: non-empty, relative, inside the set's directory.
fn relative_path(path: &str, line: u64, field: &str, value: &str) -> Result<String, DatasetError> {
    let v = value.trim();
    let bad = |expected: &str| DatasetError::BadField { path: path.into(), line, field: field.into(), value: v.into(), expected: expected.into() };
    if v.is_empty() {
        return Err(bad("a path relative to the dataset directory"));
    }
    if Path::new(v).is_absolute() || v.split(['/', '\\']).any(|c| c == "..") {
        return Err(bad("a path relative to the dataset directory, inside it"));
    }
    Ok(v.to_string())
}

/// An entry's depth image: exists, a 16-bit greyscale PNG of the camera's size (header only).
fn check_depth(set: &PosedImageSet, e: &PosedImage, c: &camera::Camera, csv_path: &str) -> Result<(), DatasetError> {
    let dp = set.depth_path(e).expect("every row of a set with a depth column has one");
    let bad = |problem: String| DatasetError::BadImage { path: csv_path.into(), line: e.line, image: e.image.clone(), problem };
    if !dp.is_file() {
        return Err(bad(format!("has no depth image (looked for {})", dp.display())));
    }
    let bytes = std::fs::read(&dp).map_err(|err| bad(format!("depth {}: cannot be opened: {err}", dp.display())))?;
    if image::guess_format(&bytes).ok() != Some(image::ImageFormat::Png) {
        return Err(bad(format!("depth {}: not a PNG", dp.display())));
    }
    let dec = crate::imageio::read_image_header(&bytes, crate::imageio::FILE_MAX_PIXELS)
        .map_err(|err| bad(format!("depth {}: not a decodable PNG: {err}", dp.display())))?;
    if dec.color_type() != image::ColorType::L16 {
        return Err(bad(format!("depth {}: {:?}, expected 16-bit greyscale (L16)", dp.display(), dec.color_type())));
    }
    let (w, h) = dec.dimensions();
    if (w, h) != (c.width, c.height) {
        return Err(bad(format!("depth {}: {w}x{h}, the camera file says {}x{}", dp.display(), c.width, c.height)));
    }
    Ok(())
}

/// Shortest text that parses back to the same f64 (Rust's `Display` is round-trip exact).
fn fmt_num(v: f64) -> String {
    format!("{v}")
}

fn csv_message(e: &csv::Error) -> String {
    match e.kind() {
        csv::ErrorKind::UnequalLengths { expected_len, len, .. } => {
            format!("row has {len} fields, the header has {expected_len}")
        }
        _ => e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, csv: &str) {
        std::fs::write(dir.join(POSES_FILE), csv).unwrap();
    }

    #[test]
    fn round_trip_with_extra_columns() {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), "image,extra,x,y,z,yaw_deg\na.png,foo,1.5,-2,0.25,90\nsub/b.jpg,bar,0,0,0,-179.5\n");
        let s = PosedImageSet::load(d.path()).unwrap();
        assert_eq!(s.entries.len(), 2);
        assert_eq!(s.entries[1].image, "sub/b.jpg");
        assert!((s.entries[0].pose.yaw_deg() - 90.0).abs() < 1e-12);
        assert_eq!(s.entries[1].line, 3);
        let out = tempfile::tempdir().unwrap();
        PosedImageSet::write_poses(out.path(), &s.entries).unwrap();
        let back = PosedImageSet::load(out.path()).unwrap();
        for (a, b) in s.entries.iter().zip(&back.entries) {
            assert_eq!(a.image, b.image);
            assert!(a.pose.distance(&b.pose) < 1e-12 && a.pose.yaw_error(&b.pose) < 1e-12);
        }
    }

    #[test]
    fn errors_name_file_line_and_field() {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), "image,x,y,z,yaw_deg\na.png,1,2,3,4\nb.png,1,oops,3,4\n");
        let e = PosedImageSet::load(d.path()).unwrap_err().to_string();
        assert!(e.contains("poses.csv:3") && e.contains("'y'") && e.contains("oops"), "{e}");

        write(d.path(), "image,x,y,z,yaw_deg\na.png,1,NaN,3,4\n");
        let e = PosedImageSet::load(d.path()).unwrap_err().to_string();
        assert!(e.contains(":2") && e.contains("finite"), "{e}");

        write(d.path(), "image,x,y,z,yaw_deg\na.png,1,2,3\n");
        let e = PosedImageSet::load(d.path()).unwrap_err().to_string();
        assert!(e.contains(":2") && e.contains("4 fields"), "{e}");

        write(d.path(), "image,x,y,yaw_deg\na.png,1,2,3\n");
        let e = PosedImageSet::load(d.path()).unwrap_err().to_string();
        assert!(e.contains("missing column 'z'"), "{e}");

        write(d.path(), "image,x,y,z,yaw_deg\n../escape.png,1,2,3,4\n");
        assert!(PosedImageSet::load(d.path()).unwrap_err().to_string().contains("inside it"));

        write(d.path(), "image,x,y,z,yaw_deg\n");
        assert!(PosedImageSet::load(d.path()).unwrap_err().to_string().contains("no rows"));
    }

    #[test]
    fn check_finds_missing_and_bad_images() {
        let d = tempfile::tempdir().unwrap();
        image::RgbImage::new(4, 3).save(d.path().join("a.png")).unwrap();
        std::fs::write(d.path().join("c.png"), b"not an image").unwrap();
        write(d.path(), "image,x,y,z,yaw_deg\na.png,1,2,3,4\n");
        let (_, rep) = PosedImageSet::check(d.path()).unwrap();
        assert_eq!((rep.images, rep.min_width, rep.max_height), (1, 4, 3));
        write(d.path(), "image,x,y,z,yaw_deg\na.png,1,2,3,4\nmissing.png,1,2,3,4\n");
        let e = PosedImageSet::check(d.path()).unwrap_err().to_string();
        assert!(e.contains(":3") && e.contains("missing.png") && e.contains("does not exist"), "{e}");
        write(d.path(), "image,x,y,z,yaw_deg\nc.png,1,2,3,4\n");
        let e = PosedImageSet::check(d.path()).unwrap_err().to_string();
        assert!(e.contains("c.png") && e.contains("not a decodable image"), "{e}");
        // A cut image is found by the check, though its header alone reads fine.
        let whole = std::fs::read(d.path().join("a.png")).unwrap();
        std::fs::write(d.path().join("cut.png"), &whole[..whole.len() - 20]).unwrap();
        write(d.path(), "image,x,y,z,yaw_deg\ncut.png,1,2,3,4\n");
        let e = PosedImageSet::check(d.path()).unwrap_err().to_string();
        assert!(e.contains("cut.png") && e.contains("corrupt PNG: premature end"), "{e}");
        // A real image of another format is refused by name.
        image::GrayImage::new(2, 2).save_with_format(d.path().join("d.png"), image::ImageFormat::Png).unwrap();
        let mut gif = Vec::new();
        gif.extend_from_slice(b"GIF89a\x02\x00\x02\x00\x00\x00\x00;");
        std::fs::write(d.path().join("e.png"), gif).unwrap();
        write(d.path(), "image,x,y,z,yaw_deg\nd.png,1,2,3,4\ne.png,1,2,3,4\n");
        let e = PosedImageSet::check(d.path()).unwrap_err().to_string();
        assert!(e.contains(":3") && e.contains("e.png") && e.contains("not PNG or JPEG"), "{e}");
    }
}
