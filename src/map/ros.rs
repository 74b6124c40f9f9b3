//! ROS `map_server` static maps: the YAML description and its PGM (or PNG) image.
//!
//! Semantics follow ROS 1 `map_server/image_loader.cpp` (and Nav2's `map_io`, which copies it):
//! per pixel, average the colour channels to `v` in 0..255, `v = 255 - v` when `negate`, then
//! - `raw`: the occupancy value is `v` itself (255 reads as -1, unknown, as the int8 cast does);
//! - otherwise `occ = (255 - v) / 255`; `occ > occupied_thresh` -> 100 (occupied),
//!   `occ < free_thresh` -> 0 (free), else -1 (unknown) in `trinary` mode, or
//!   `1 + 98 * (occ - free_thresh) / (occupied_thresh - free_thresh)` in `scale` mode.
//!
//! Images with a maxval other than 255 (16-bit PGM) are scaled to 0..255 first.
//! Image row 0 is the top of the map (maximum y); `origin` is the pose of the lower-left pixel.
//! The occupancy is stored here in grid order (row 0 = bottom = minimum y), so that the cell
//! index is the `crate::geometry::GridFrame` cell: `data[row * width + col]`.

use super::MapError;
use crate::geometry::{Cell, GridFrame};
use serde_yaml_ng::Value;
use std::path::{Path, PathBuf};

/// How pixel values become occupancy (the YAML `mode` key).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapMode {
    Trinary,
    Scale,
    Raw,
}

impl std::str::FromStr for MapMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "trinary" => Ok(MapMode::Trinary),
            "scale" => Ok(MapMode::Scale),
            "raw" => Ok(MapMode::Raw),
            other => Err(format!("'{other}': expected trinary, scale or raw")),
        }
    }
}

/// The YAML parameters of a static map, as map_server reads them.
#[derive(Debug, Clone, PartialEq)]
pub struct MapMeta {
    /// The image file, resolved against the YAML's directory when relative.
    pub image: PathBuf,
    /// Metres per pixel.
    pub resolution: f64,
    /// Pose of the lower-left pixel: x, y in metres, yaw in radians.
    pub origin: [f64; 3],
    pub negate: bool,
    pub occupied_thresh: f64,
    pub free_thresh: f64,
    pub mode: MapMode,
}

/// A loaded static map: occupancy in nav_msgs/OccupancyGrid values (-1 unknown, 0 free,
/// 100 occupied, 1..99 partially occupied in `scale` mode, anything in `raw` mode).
#[derive(Debug, Clone)]
pub struct StaticMap {
    pub meta: MapMeta,
    pub width: usize,
    pub height: usize,
    /// Grid order: `data[row * width + col]`, row 0 = bottom (minimum y).
    pub data: Vec<i8>,
}

impl StaticMap {
    /// Load `map.yaml` and its image with map_server semantics. A PGM is read and thresholded
    /// in one pass through a lookup table into the occupancy grid (no intermediate grey image),
    /// after its header's size has been checked against the file.
    pub fn load(yaml: &Path) -> Result<StaticMap, MapError> {
        let text = std::fs::read_to_string(yaml).map_err(|e| MapError::io(yaml, e))?;
        let meta = parse_yaml(yaml, &text)?;
        let bytes = std::fs::read(&meta.image).map_err(|e| MapError::io(&meta.image, e))?;
        let bad = |message: String| MapError::Image { path: meta.image.display().to_string(), message };
        if bytes.starts_with(b"P5") || bytes.starts_with(b"P2") {
            let (width, height, data) = pgm_to_occupancy(&meta, &bytes).map_err(bad)?;
            return Ok(StaticMap { meta, width, height, data });
        }
        let (width, height, gray) = decode_other(&bytes).map_err(bad)?;
        Ok(Self::from_gray(meta, width, height, &gray))
    }

    /// Build from an 8-bit grey image in image order (row 0 = top), already channel-averaged.
    pub fn from_gray(meta: MapMeta, width: usize, height: usize, gray: &[u8]) -> StaticMap {
        assert_eq!(gray.len(), width * height, "from_gray: one value per pixel");
        let lut = occupancy_lut(&meta, 255);
        let mut data = vec![0i8; width * height];
        for py in 0..height {
            let row = height - 1 - py;
            for (d, &g) in data[row * width..(row + 1) * width].iter_mut().zip(&gray[py * width..(py + 1) * width]) {
                *d = lut[g as usize];
            }
        }
        StaticMap { meta, width, height, data }
    }

    /// The world<->grid frame of the pixels. (Rotated origins are rejected at load time.)
    pub fn frame(&self) -> GridFrame {
        GridFrame::new(self.meta.origin[0], self.meta.origin[1], self.meta.resolution)
    }

    pub fn in_bounds(&self, c: Cell) -> bool {
        c.col >= 0 && c.row >= 0 && (c.col as usize) < self.width && (c.row as usize) < self.height
    }

    /// Occupancy of a cell, `None` off the map.
    pub fn value(&self, c: Cell) -> Option<i8> {
        self.in_bounds(c).then(|| self.data[c.row as usize * self.width + c.col as usize])
    }

    /// Free for navigation: exactly map_server's free value 0 (unknown, occupied and the
    /// partially occupied `scale` values are not entered).
    pub fn is_free(&self, c: Cell) -> bool {
        self.value(c) == Some(0)
    }

    /// World extent `[min_x, min_y, max_x, max_y]`.
    pub fn bounds(&self) -> [f64; 4] {
        let r = self.meta.resolution;
        let [ox, oy, _] = self.meta.origin;
        [ox, oy, ox + self.width as f64 * r, oy + self.height as f64 * r]
    }
}

fn occupancy(meta: &MapMeta, v: u8) -> i8 {
    let v = if meta.negate { 255 - v } else { v };
    if meta.mode == MapMode::Raw {
        return v as i8; // the int8 cast of map_server: 255 -> -1
    }
    let occ = (255.0 - v as f64) / 255.0;
    if occ > meta.occupied_thresh {
        100
    } else if occ < meta.free_thresh {
        0
    } else if meta.mode == MapMode::Trinary {
        -1
    } else {
        let ratio = (occ - meta.free_thresh) / (meta.occupied_thresh - meta.free_thresh);
        (1.0 + 98.0 * ratio) as i8
    }
}

/// The occupancy of every raw pixel value 0..=maxval: scaled to 0..255 as `parse_pgm` does,
/// then `occupancy`.
fn occupancy_lut(meta: &MapMeta, maxval: u64) -> Vec<i8> {
    (0..=maxval).map(|v| occupancy(meta, scale_to_u8(v, maxval))).collect()
}

#[inline]
fn scale_to_u8(v: u64, maxval: u64) -> u8 {
    ((v * 255 + maxval / 2) / maxval) as u8
}

fn yaml_err(path: &Path, key: &str, message: impl Into<String>) -> MapError {
    MapError::Yaml { path: path.display().to_string(), key: key.to_string(), message: message.into() }
}

fn get_f64(path: &Path, key: &str, v: &Value) -> Result<f64, MapError> {
    let x = v.as_f64().ok_or_else(|| yaml_err(path, key, format!("expected a number, got {}", show(v))))?;
    if !x.is_finite() {
        return Err(yaml_err(path, key, format!("expected a finite number, got {x}")));
    }
    Ok(x)
}

fn show(v: &Value) -> String {
    serde_yaml_ng::to_string(v).map(|s| s.trim().to_string()).unwrap_or_else(|_| format!("{v:?}"))
}

/// Parse map_server's YAML. Required: image, resolution, origin, negate, occupied_thresh,
/// free_thresh (as in map_server); optional: mode (default trinary). Other keys are ignored.
pub fn parse_yaml(path: &Path, text: &str) -> Result<MapMeta, MapError> {
    let doc: Value = serde_yaml_ng::from_str(text)
        .map_err(|e| MapError::Yaml { path: path.display().to_string(), key: "-".into(), message: format!("not valid YAML: {e}") })?;
    let map = doc
        .as_mapping()
        .ok_or_else(|| yaml_err(path, "-", "expected a mapping of keys (image, resolution, origin, ...)"))?;
    let get = |key: &str| -> Result<&Value, MapError> {
        map.get(key).ok_or_else(|| yaml_err(path, key, "missing required key"))
    };
    let image = get("image")?
        .as_str()
        .ok_or_else(|| yaml_err(path, "image", "expected a file name"))?;
    if image.is_empty() {
        return Err(yaml_err(path, "image", "empty file name"));
    }
    let image = {
        let p = PathBuf::from(image);
        if p.is_absolute() {
            p
        } else {
            path.parent().unwrap_or(Path::new(".")).join(p)
        }
    };
    let resolution = get_f64(path, "resolution", get("resolution")?)?;
    if resolution <= 0.0 {
        return Err(yaml_err(path, "resolution", format!("expected > 0 metres per pixel, got {resolution}")));
    }
    let origin_v = get("origin")?;
    let seq = origin_v
        .as_sequence()
        .filter(|s| s.len() == 3)
        .ok_or_else(|| yaml_err(path, "origin", format!("expected [x, y, yaw], got {}", show(origin_v))))?;
    let mut origin = [0.0; 3];
    for (o, v) in origin.iter_mut().zip(seq) {
        *o = get_f64(path, "origin", v)?;
    }
    if origin[2].abs() > 1e-9 {
        // map_server accepts a yaw but costmaps ignore it; planning on a silently unrotated
        // grid would be wrong, so say so.
        return Err(yaml_err(path, "origin", format!("yaw {} rad: rotated maps are not supported (expected 0)", origin[2])));
    }
    let negate_v = get("negate")?;
    let negate = match negate_v {
        Value::Bool(b) => *b,
        Value::Number(n) if n.as_i64() == Some(0) => false,
        Value::Number(n) if n.as_i64() == Some(1) => true,
        other => return Err(yaml_err(path, "negate", format!("expected 0, 1, true or false, got {}", show(other)))),
    };
    let occupied_thresh = get_f64(path, "occupied_thresh", get("occupied_thresh")?)?;
    let free_thresh = get_f64(path, "free_thresh", get("free_thresh")?)?;
    for (k, t) in [("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)] {
        if !(0.0..=1.0).contains(&t) {
            return Err(yaml_err(path, k, format!("expected a probability in [0, 1], got {t}")));
        }
    }
    if free_thresh > occupied_thresh {
        return Err(yaml_err(path, "free_thresh", format!("{free_thresh} exceeds occupied_thresh {occupied_thresh}")));
    }
    let mode = match map.get("mode") {
        None => MapMode::Trinary,
        Some(v) => v
            .as_str()
            .ok_or_else(|| yaml_err(path, "mode", "expected trinary, scale or raw"))?
            .parse()
            .map_err(|e: String| yaml_err(path, "mode", e))?,
    };
    Ok(MapMeta { image, resolution, origin, negate, occupied_thresh, free_thresh, mode })
}

/// Read the map image as channel-averaged 8-bit grey in image order (row 0 = top).
/// PGM (P5 binary, P2 ASCII; 8 or 16 bit) is parsed here; PNG goes through `image`.
pub fn read_image(path: &Path) -> Result<(usize, usize, Vec<u8>), MapError> {
    let bytes = std::fs::read(path).map_err(|e| MapError::io(path, e))?;
    let r = if bytes.starts_with(b"P5") || bytes.starts_with(b"P2") { parse_pgm(&bytes) } else { decode_other(&bytes) };
    r.map_err(|message| MapError::Image { path: path.display().to_string(), message })
}

/// A PNG (or JPEG) as channel-averaged grey: map_server averages the colour channels (not a
/// weighted luma) and ignores alpha. An 8-bit grey image is used as decoded.
fn decode_other(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let img = crate::imageio::decode_image_dynamic(bytes, crate::imageio::FILE_MAX_PIXELS)
        .map_err(|e| format!("not a PGM (P5/P2) and not a readable PNG/JPEG: {e}"))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if let image::DynamicImage::ImageLuma8(g) = img {
        return Ok((w, h, g.into_raw()));
    }
    let rgb = img.to_rgb8();
    let gray = rgb.pixels().map(|p| ((p[0] as u16 + p[1] as u16 + p[2] as u16) / 3) as u8).collect();
    Ok((w, h, gray))
}

/// A parsed PGM header: where the raster starts and what it must hold.
struct PgmHeader {
    binary: bool,
    width: usize,
    height: usize,
    maxval: u64,
    /// Byte offset of the raster.
    raster: usize,
}

/// Parse and check a PGM header against the file's length, before anything is allocated: a
/// binary raster must hold width x height samples, an ASCII one at least one digit and one
/// separator per pixel (so a 20-byte file claiming 100000 x 100000 pixels is refused at once).
fn pgm_header(bytes: &[u8]) -> Result<PgmHeader, String> {
    let binary = match bytes.get(..2) {
        Some(b"P5") => true,
        Some(b"P2") => false,
        _ => return Err("not a PGM: expected magic P5 or P2".into()),
    };
    let mut pos = 2;
    // Header tokens are separated by whitespace; '#' starts a comment to the end of the line.
    let mut token = |what: &str| -> Result<u64, String> {
        loop {
            match bytes.get(pos) {
                Some(b) if b.is_ascii_whitespace() => pos += 1,
                Some(b'#') => {
                    while bytes.get(pos).is_some_and(|&b| b != b'\n') {
                        pos += 1;
                    }
                }
                Some(_) => break,
                None => return Err(format!("truncated header: missing {what}")),
            }
        }
        let start = pos;
        while bytes.get(pos).is_some_and(|b| b.is_ascii_digit()) {
            pos += 1;
        }
        std::str::from_utf8(&bytes[start..pos])
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| format!("bad {what} in the header at byte {start}: expected a positive integer"))
    };
    let width = token("width")?;
    let height = token("height")?;
    let maxval = token("maxval")?;
    if width == 0 || height == 0 {
        return Err(format!("empty image {width}x{height}"));
    }
    if maxval == 0 || maxval > 65535 {
        return Err(format!("maxval {maxval}: expected 1..=65535"));
    }
    let n = width.checked_mul(height).filter(|&n| n <= usize::MAX as u64 / 2).ok_or_else(|| format!("image size {width}x{height} overflows"))?;
    let (width, height, n) = (width as usize, height as usize, n as usize);
    if binary {
        // Exactly one whitespace byte separates maxval from the raster.
        if !bytes.get(pos).is_some_and(|b| b.is_ascii_whitespace()) {
            return Err("expected one whitespace byte after maxval".into());
        }
        pos += 1;
        let bps = if maxval < 256 { 1 } else { 2 };
        let have = bytes.len() - pos;
        if have < n * bps {
            return Err(format!("truncated raster: {width}x{height} at {bps} byte(s) per pixel needs {} bytes, found {have}", n * bps));
        }
    } else if bytes.len() - pos < 2 * n - 1 {
        return Err(format!(
            "truncated raster: {width}x{height} ASCII pixels need at least {} bytes, found {}",
            2 * n - 1,
            bytes.len() - pos
        ));
    }
    Ok(PgmHeader { binary, width, height, maxval, raster: pos })
}

/// Visit the `n` raw samples of a checked PGM in image order, with their index.
fn pgm_samples(h: &PgmHeader, bytes: &[u8], mut f: impl FnMut(usize, u64)) -> Result<(), String> {
    let n = h.width * h.height;
    let raster = &bytes[h.raster..];
    if h.binary {
        if h.maxval < 256 {
            for (i, &v) in raster[..n].iter().enumerate() {
                f(i, v as u64);
            }
        } else {
            for (i, p) in raster[..2 * n].chunks_exact(2).enumerate() {
                f(i, u16::from_be_bytes([p[0], p[1]]) as u64);
            }
        }
        return Ok(());
    }
    let text = std::str::from_utf8(raster).map_err(|_| "P2 raster is not ASCII")?;
    let mut count = 0;
    for (i, tok) in text.split_ascii_whitespace().take(n).enumerate() {
        let v: u64 = tok.parse().map_err(|_| format!("pixel {i}: '{tok}' is not an integer"))?;
        f(i, v);
        count += 1;
    }
    if count < n {
        return Err(format!("truncated raster: expected {n} pixels, found {count}"));
    }
    Ok(())
}

/// Read a PGM straight into occupancy in grid order (row 0 = bottom): one pass, one table
/// lookup per pixel.
fn pgm_to_occupancy(meta: &MapMeta, bytes: &[u8]) -> Result<(usize, usize, Vec<i8>), String> {
    let h = pgm_header(bytes)?;
    let (w, ht, maxval) = (h.width, h.height, h.maxval);
    let lut = occupancy_lut(meta, maxval);
    let mut data = vec![0i8; w * ht];
    let mut bad = None;
    pgm_samples(&h, bytes, |i, v| {
        if v > maxval {
            bad.get_or_insert(format!("pixel {i} = {v} exceeds maxval {maxval}"));
            return;
        }
        let (py, px) = (i / w, i % w);
        data[(ht - 1 - py) * w + px] = lut[v as usize];
    })?;
    match bad {
        Some(e) => Err(e),
        None => Ok((w, ht, data)),
    }
}

/// Parse a PGM (netpbm P5 or P2) into 8-bit grey, scaling maxval to 255.
pub fn parse_pgm(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let h = pgm_header(bytes)?;
    let maxval = h.maxval;
    let mut out = vec![0u8; h.width * h.height];
    let mut bad = None;
    pgm_samples(&h, bytes, |i, v| {
        if v > maxval {
            bad.get_or_insert(format!("pixel {i} = {v} exceeds maxval {maxval}"));
            return;
        }
        out[i] = scale_to_u8(v, maxval);
    })?;
    match bad {
        Some(e) => Err(e),
        None => Ok((h.width, h.height, out)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(mode: MapMode, negate: bool) -> MapMeta {
        MapMeta {
            image: "m.pgm".into(),
            resolution: 0.5,
            origin: [-1.0, 2.0, 0.0],
            negate,
            occupied_thresh: 0.65,
            free_thresh: 0.196,
            mode,
        }
    }

    #[test]
    fn trinary_values_of_the_export() {
        let m = meta(MapMode::Trinary, false);
        assert_eq!(occupancy(&m, 254), 0);
        assert_eq!(occupancy(&m, 0), 100);
        assert_eq!(occupancy(&m, 205), -1);
        let n = meta(MapMode::Trinary, true);
        assert_eq!(occupancy(&n, 254), 100);
        assert_eq!(occupancy(&n, 0), 0);
    }

    #[test]
    fn scale_and_raw() {
        let s = meta(MapMode::Scale, false);
        // occ = 0.4 lies between the thresholds: 1 + 98 * (0.4 - 0.196) / (0.65 - 0.196) = 45.0..
        let v = 255 - (0.4f64 * 255.0).round() as u8;
        let expect = 1.0 + 98.0 * ((255.0 - v as f64) / 255.0 - 0.196) / (0.65 - 0.196);
        assert_eq!(occupancy(&s, v), expect as i8);
        let r = meta(MapMode::Raw, false);
        assert_eq!(occupancy(&r, 100), 100);
        assert_eq!(occupancy(&r, 255), -1);
        assert_eq!(occupancy(&r, 0), 0);
    }

    #[test]
    fn pgm_p5_p2_and_16_bit() {
        let p5 = b"P5\n# comment\n3 2\n255\n\x00\x01\x02\x03\x04\xfe";
        assert_eq!(parse_pgm(p5).unwrap(), (3, 2, vec![0, 1, 2, 3, 4, 254]));
        let p2 = b"P2 3 2 # c\n 15\n0 15 7\n1 2 3\n";
        assert_eq!(parse_pgm(p2).unwrap().2, vec![0, 255, 119, 17, 34, 51]);
        let p16 = b"P5 2 1 65535 \xff\xff\x00\x00";
        assert_eq!(parse_pgm(p16).unwrap().2, vec![255, 0]);
        assert!(parse_pgm(b"P6 1 1 255 abc").unwrap_err().contains("magic"));
        assert!(parse_pgm(b"P5 3 2 255 \x00\x00").unwrap_err().contains("truncated raster"));
        assert!(parse_pgm(b"P5 3").unwrap_err().contains("height"));
        assert!(parse_pgm(b"P2 2 1 10 3 11").unwrap_err().contains("exceeds maxval"));
        assert!(parse_pgm(b"P5 0 2 255 ").unwrap_err().contains("empty"));
        // A 20-byte file claiming 100000 x 100000 pixels: refused from the header, nothing allocated.
        let huge = b"P5 100000 100000 255\n";
        let e = parse_pgm(&huge[..]).unwrap_err();
        assert!(e.contains("truncated raster") && e.contains("10000000000 bytes"), "{e}");
        assert!(parse_pgm(b"P2 100000 100000 255 0 0").unwrap_err().contains("truncated raster"));
        assert!(parse_pgm(b"P5 4294967296 4294967296 255 ").unwrap_err().contains("overflows"));
    }

    #[test]
    fn image_row_zero_is_the_top() {
        // 2x2 image: top row (max y) free/occupied, bottom row occupied/free.
        let m = StaticMap::from_gray(meta(MapMode::Trinary, false), 2, 2, &[254, 0, 0, 254]);
        assert!(m.is_free(Cell { col: 0, row: 1 }));
        assert!(!m.is_free(Cell { col: 1, row: 1 }));
        assert!(m.is_free(Cell { col: 1, row: 0 }));
        assert!(!m.is_free(Cell { col: 0, row: 0 }));
        assert_eq!(m.value(Cell { col: 2, row: 0 }), None);
        // The lower-left pixel's lower-left corner is the origin.
        assert_eq!(m.frame().world_to_cell(-1.0 + 0.01, 2.0 + 0.01), Cell { col: 0, row: 0 });
        assert_eq!(m.bounds(), [-1.0, 2.0, 0.0, 3.0]);
    }

    #[test]
    fn yaml_keys_and_errors() {
        let p = Path::new("/maps/a/map.yaml");
        let ok = "image: map.pgm\nresolution: 0.05\norigin: [-10.0, -5.5, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
        let m = parse_yaml(p, ok).unwrap();
        assert_eq!(m.image, PathBuf::from("/maps/a/map.pgm"));
        assert_eq!(m.origin, [-10.0, -5.5, 0.0]);
        assert_eq!(m.mode, MapMode::Trinary);
        assert!(!m.negate);
        let m = parse_yaml(p, &format!("{ok}mode: scale\n")).unwrap();
        assert_eq!(m.mode, MapMode::Scale);
        let cases = [
            (ok.replace("resolution: 0.05", "resolutoin: 0.05"), "resolution", "missing"),
            (ok.replace("0.05", "fine"), "resolution", "expected a number"),
            (ok.replace("0.05", "-1"), "resolution", "> 0"),
            (ok.replace("[-10.0, -5.5, 0.0]", "[1, 2]"), "origin", "[x, y, yaw]"),
            (ok.replace("[-10.0, -5.5, 0.0]", "[1, 2, 0.5]"), "origin", "rotated"),
            (ok.replace("negate: 0", "negate: 2"), "negate", "expected 0, 1"),
            (ok.replace("0.65", "1.5"), "occupied_thresh", "[0, 1]"),
            (ok.replace("0.196", "-0.1"), "free_thresh", "[0, 1]"),
            (ok.replace("0.65", "-0.65"), "occupied_thresh", "[0, 1]"),
            (ok.replace("0.05", ".nan"), "resolution", "finite"),
            (ok.replace("0.05", ".inf"), "resolution", "finite"),
            (format!("{ok}mode: fancy\n"), "mode", "trinary, scale or raw"),
            (ok.replace("image: map.pgm\n", ""), "image", "missing"),
        ];
        for (text, key, msg) in cases {
            let e = parse_yaml(p, &text).unwrap_err().to_string();
            assert!(e.contains(&format!("'{key}'")) && e.contains(msg), "{key}: {e}");
        }
        assert!(parse_yaml(p, "[1, 2").unwrap_err().to_string().contains("not valid YAML"));
    }
}
