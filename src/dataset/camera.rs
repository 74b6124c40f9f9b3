//! The camera file of an RGB-D posed-image set: `camera.json` beside `poses.csv`.
//!
//! The set, not the tool that made it, says how to read its depth: image size, pinhole
//! intrinsics and the depth unit.
//!
//! ```json
//! {"width": 640, "height": 480, "fx": 585, "fy": 585, "cx": 319.5, "cy": 239.5, "depth_scale": 0.001}
//! ```
//!
//! - `width`, `height`: the size of every image and depth image of the set (pixels);
//! - `fx`, `fy`, `cx`, `cy`: pinhole intrinsics in pixels, pixel centres at integer coordinates
//!   (OpenCV's and ROS `CameraInfo`'s convention: the centre of a 640-pixel row is 319.5); or
//!   instead `hfov_deg`, the horizontal field of view, for square pixels and a centred
//!   principal point;
//! - `depth_scale`: metres per unit of the 16-bit depth PNGs (0.001 = millimetres); depth is
//!   planar (along the optical axis, as Kinect, ViZDoom and most RGB-D sensors give it), and 0
//!   means unknown.

use super::DatasetError;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const CAMERA_FILE: &str = "camera.json";

/// A validated camera file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Metres per depth unit.
    pub depth_scale: f64,
}

/// The file as written; every key optional here so that a missing one gets its own message.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    width: Option<u64>,
    height: Option<u64>,
    fx: Option<f64>,
    fy: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    hfov_deg: Option<f64>,
    depth_scale: Option<f64>,
}

impl Camera {
    /// Square pixels, principal point at the image centre, horizontal field of view in degrees.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64, depth_scale: f64) -> Self {
        let f = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        Self { width, height, fx: f, fy: f, cx: 0.5 * width as f64 - 0.5, cy: 0.5 * height as f64 - 0.5, depth_scale }
    }

    /// The horizontal field of view in degrees (both sides of the principal point).
    pub fn hfov_deg(&self) -> f64 {
        let cx = self.cx + 0.5;
        ((cx / self.fx).atan() + ((self.width as f64 - cx) / self.fx).atan()).to_degrees()
    }

    /// Read and validate `path` (a `camera.json`).
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        Self::parse(&text, path)
    }

    /// Parse and validate camera-file text; errors name `path` and the field.
    pub fn parse(text: &str, path: &Path) -> Result<Self, DatasetError> {
        let p = path.display().to_string();
        let f: CameraFile = serde_json::from_str(text).map_err(|e| DatasetError::Invalid { path: p.clone(), message: format!("{e} (expected a JSON object with width, height, fx, fy, cx, cy or hfov_deg, depth_scale)") })?;
        let bad = |field: &str, value: String, expected: &str| DatasetError::CameraField { path: p.clone(), field: field.into(), value, expected: expected.into() };
        let size = |name: &str, v: Option<u64>| -> Result<u32, DatasetError> {
            match v {
                Some(v) if (2..=65_535).contains(&v) => Ok(v as u32),
                Some(v) => Err(bad(name, v.to_string(), "an image size in pixels, 2..65535")),
                None => Err(bad(name, "missing".into(), "an image size in pixels")),
            }
        };
        let (width, height) = (size("width", f.width)?, size("height", f.height)?);
        let positive = |name: &str, v: f64| if v.is_finite() && v > 0.0 { Ok(v) } else { Err(bad(name, v.to_string(), "a positive finite number")) };
        let depth_scale = positive("depth_scale", f.depth_scale.ok_or_else(|| bad("depth_scale", "missing".into(), "metres per depth unit (0.001 for millimetres)"))?)?;
        let explicit = [f.fx, f.fy, f.cx, f.cy];
        let cam = match (f.hfov_deg, explicit) {
            (Some(_), e) if e.iter().any(Option::is_some) => {
                return Err(bad("hfov_deg", "given with fx/fy/cx/cy".into(), "either hfov_deg or all of fx, fy, cx, cy, not both"));
            }
            (Some(h), _) => {
                if !(h.is_finite() && h > 1.0 && h < 179.0) {
                    return Err(bad("hfov_deg", h.to_string(), "degrees in (1, 179)"));
                }
                Camera::from_hfov(width, height, h, depth_scale)
            }
            (None, [Some(fx), Some(fy), Some(cx), Some(cy)]) => {
                let (fx, fy) = (positive("fx", fx)?, positive("fy", fy)?);
                if !(cx.is_finite() && (-0.5..=width as f64 - 0.5).contains(&cx)) {
                    return Err(bad("cx", cx.to_string(), &format!("a column in [-0.5, {}] (pixel centres at integers)", width as f64 - 0.5)));
                }
                if !(cy.is_finite() && (-0.5..=height as f64 - 0.5).contains(&cy)) {
                    return Err(bad("cy", cy.to_string(), &format!("a row in [-0.5, {}] (pixel centres at integers)", height as f64 - 0.5)));
                }
                Camera { width, height, fx, fy, cx, cy, depth_scale }
            }
            (None, e) => {
                let names = ["fx", "fy", "cx", "cy"];
                let missing: Vec<&str> = names.iter().zip(e).filter(|(_, v)| v.is_none()).map(|(n, _)| *n).collect();
                return Err(bad(missing[0], "missing".into(), "fx, fy, cx, cy in pixels (or hfov_deg instead of all four)"));
            }
        };
        Ok(cam)
    }

    /// Write `DIR/camera.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<(), DatasetError> {
        let path = dir.join(CAMERA_FILE);
        let mut text = serde_json::to_string_pretty(self).expect("camera serialises");
        text.push('\n');
        crate::util::write_atomic(&path, text.as_bytes()).map_err(|e| DatasetError::io(&path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Camera, String> {
        Camera::parse(s, Path::new("set/camera.json")).map_err(|e| e.to_string())
    }

    #[test]
    fn explicit_and_hfov_forms() {
        let c = parse(r#"{"width": 640, "height": 480, "fx": 585, "fy": 580, "cx": 320, "cy": 240, "depth_scale": 0.001}"#).unwrap();
        assert_eq!((c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.depth_scale), (640, 480, 585.0, 580.0, 320.0, 240.0, 0.001));
        let h = parse(r#"{"width": 224, "height": 224, "hfov_deg": 73.74, "depth_scale": 0.001}"#).unwrap();
        assert!((h.fx - 149.3).abs() < 0.1 && h.fx == h.fy && h.cx == 111.5 && h.cy == 111.5, "{h:?}");
        assert!((h.hfov_deg() - 73.74).abs() < 1e-9);
        // Written and read back: the same camera.
        let d = tempfile::tempdir().unwrap();
        c.write(d.path()).unwrap();
        assert_eq!(Camera::load(&d.path().join(CAMERA_FILE)).unwrap(), c);
    }

    #[test]
    fn errors_name_the_file_and_field() {
        let e = parse(r#"{"width": 640, "height": 480, "fx": 585, "fy": 585, "cx": 320, "depth_scale": 0.001}"#).unwrap_err();
        assert!(e.contains("set/camera.json") && e.contains("'cy'") && e.contains("missing"), "{e}");
        let e = parse(r#"{"width": 640, "height": 480, "hfov_deg": 60, "fx": 585, "depth_scale": 0.001}"#).unwrap_err();
        assert!(e.contains("either hfov_deg"), "{e}");
        let e = parse(r#"{"width": 640, "height": 480, "hfov_deg": 200, "depth_scale": 0.001}"#).unwrap_err();
        assert!(e.contains("'hfov_deg'") && e.contains("200"), "{e}");
        let e = parse(r#"{"width": 640, "height": 480, "hfov_deg": 60}"#).unwrap_err();
        assert!(e.contains("'depth_scale'") && e.contains("millimetres"), "{e}");
        let e = parse(r#"{"width": 640, "height": 480, "hfov_deg": 60, "depth_scale": -1}"#).unwrap_err();
        assert!(e.contains("'depth_scale'") && e.contains("-1"), "{e}");
        let e = parse(r#"{"width": 0, "height": 480, "hfov_deg": 60, "depth_scale": 0.001}"#).unwrap_err();
        assert!(e.contains("'width'"), "{e}");
        let e = parse(r#"{"width": 640, "height": 480, "fx": 585, "fy": 585, "cx": 900, "cy": 240, "depth_scale": 0.001}"#).unwrap_err();
        assert!(e.contains("'cx'") && e.contains("900"), "{e}");
        let e = parse(r#"{"width": 640, "height": 480, "hfov_deg": 60, "depth_scale": 0.001, "focal": 3}"#).unwrap_err();
        assert!(e.contains("set/camera.json") && e.contains("focal"), "{e}");
        let e = parse("not json").unwrap_err();
        assert!(e.contains("set/camera.json"), "{e}");
    }
}
