//! MRPT occupancy grid maps (`mrpt::maps::COccupancyGridMap2D` as MRPT serialises it: a
//! `.gridmap` file, usually gzipped) converted to ROS map_server files, so that the real
//! laser-SLAM maps MRPT ships (Debian's `mrpt-common`, e.g. the 2006 Malaga campus map) can be
//! planned on.
//!
//! The stream: the class name (a length byte with bit 7 set, then the name), a version byte
//! (2..=6 here: they share the layout used), the bits per cell (8 or 16), `size_x`, `size_y`
//! (u32 LE), `x_min, x_max, y_min, y_max, resolution` (f32 LE), then `size_x * size_y` log-odds
//! cells (i8, or i16 LE), row 0 at `y_min`; option fields follow and are not needed. A cell's
//! value is the log-odds of being *free* in units of 1/16: MRPT's own image export
//! (`getAsImage`) writes the grey `(u8)(255 * p)` with `p = 1 / (1 + exp(-l / 16))`, white =
//! free, which is exactly what map_server reads with `negate: 0`.

use super::MapError;
use std::io::Read;
use std::path::Path;

const CLASS: &[u8] = b"COccupancyGridMap2D";

/// An MRPT grid: log-odds cells (widened to i16), row 0 = minimum y.
#[derive(Debug, Clone)]
pub struct MrptGrid {
    pub width: usize,
    pub height: usize,
    pub x_min: f32,
    pub y_min: f32,
    pub resolution: f32,
    pub bits: u8,
    pub cells: Vec<i16>,
}

fn bad(path: &Path, message: impl Into<String>) -> MapError {
    MapError::Mrpt { path: path.display().to_string(), message: message.into() }
}

/// Read a `.gridmap` or `.gridmap.gz`. The header's size is checked before the cells are read
/// (read incrementally, so a truncated or lying file costs no more than its contents).
pub fn read_gridmap(path: &Path) -> Result<MrptGrid, MapError> {
    let file = std::fs::File::open(path).map_err(|e| MapError::io(path, e))?;
    let mut head = [0u8; 2];
    let mut r = std::io::BufReader::new(file);
    {
        use std::io::BufRead;
        let buf = r.fill_buf().map_err(|e| MapError::io(path, e))?;
        head[..buf.len().min(2)].copy_from_slice(&buf[..buf.len().min(2)]);
    }
    let mut reader: Box<dyn Read> = if head == [0x1f, 0x8b] { Box::new(flate2::read::GzDecoder::new(r)) } else { Box::new(r) };
    let io = |e: std::io::Error| bad(path, format!("cannot read: {e}"));
    let byte = |reader: &mut Box<dyn Read>| -> Result<u8, MapError> {
        let mut b = [0u8; 1];
        reader.read_exact(&mut b).map_err(io)?;
        Ok(b[0])
    };
    let len = byte(&mut reader)?;
    if len & 0x80 == 0 || (len & 0x7f) as usize != CLASS.len() {
        return Err(bad(path, "expected a serialised COccupancyGridMap2D (MRPT .gridmap)"));
    }
    let mut name = vec![0u8; CLASS.len()];
    reader.read_exact(&mut name).map_err(io)?;
    if name != CLASS {
        return Err(bad(path, format!("class '{}': expected COccupancyGridMap2D", String::from_utf8_lossy(&name))));
    }
    let version = byte(&mut reader)?;
    if !(2..=6).contains(&version) {
        return Err(bad(path, format!("serialisation version {version}: expected 2..=6")));
    }
    let bits = byte(&mut reader)?;
    if bits != 8 && bits != 16 {
        return Err(bad(path, format!("{bits} bits per cell: expected 8 or 16")));
    }
    let mut h = [0u8; 28];
    reader.read_exact(&mut h).map_err(io)?;
    let u = |i: usize| u32::from_le_bytes(h[i..i + 4].try_into().expect("4 bytes"));
    let f = |i: usize| f32::from_le_bytes(h[i..i + 4].try_into().expect("4 bytes"));
    let (width, height) = (u(0) as usize, u(4) as usize);
    let (x_min, y_min, resolution) = (f(8), f(16), f(24));
    if width == 0 || height == 0 || !(resolution > 0.0 && resolution.is_finite()) || !x_min.is_finite() || !y_min.is_finite() {
        return Err(bad(path, format!("header: {width} x {height} cells at {resolution} m, origin ({x_min}, {y_min}): expected a non-empty grid with finite values")));
    }
    let n = width.checked_mul(height).filter(|&n| n <= 1 << 31).ok_or_else(|| bad(path, format!("{width} x {height} cells: more than 2^31")))?;
    let want = n * (bits as usize / 8);
    let mut raw = Vec::new();
    reader.take(want as u64).read_to_end(&mut raw).map_err(io)?;
    if raw.len() < want {
        return Err(bad(path, format!("truncated: {width} x {height} cells at {bits} bits need {want} bytes, found {}", raw.len())));
    }
    let cells = if bits == 8 {
        raw.iter().map(|&b| b as i8 as i16).collect()
    } else {
        raw.chunks_exact(2).map(|p| i16::from_le_bytes([p[0], p[1]])).collect()
    };
    Ok(MrptGrid { width, height, x_min, y_min, resolution, bits, cells })
}

impl MrptGrid {
    /// The grey level MRPT's image export gives a cell: `(u8)(255 * p(free))`, computed in the
    /// same precisions (the probability in double, rounded to float, times 255 in float).
    pub fn grey(l: i16) -> u8 {
        let p = (1.0 / (1.0 + (-(l as f64) * (1.0 / 16.0)).exp())) as f32;
        (p * 255.0) as u8
    }

    /// The map as a binary PGM (P5, 8 bit), row 0 = the top (maximum y).
    pub fn to_pgm(&self) -> Vec<u8> {
        let header = format!("P5\n# converted from an MRPT COccupancyGridMap2D\n{} {}\n255\n", self.width, self.height);
        let mut out = Vec::with_capacity(header.len() + self.width * self.height);
        out.extend_from_slice(header.as_bytes());
        let lut: Vec<u8> = if self.bits == 8 { (-128..128).map(|l| Self::grey(l as i16)).collect() } else { Vec::new() };
        for row in (0..self.height).rev() {
            out.extend(self.cells[row * self.width..(row + 1) * self.width].iter().map(|&l| if self.bits == 8 { lut[(l + 128) as usize] } else { Self::grey(l) }));
        }
        out
    }

    /// The map_server YAML for `image` (trinary, the usual thresholds).
    pub fn yaml(&self, image: &str) -> String {
        format!(
            "image: {image}\nresolution: {}\norigin: [{}, {}, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n",
            self.resolution, self.x_min, self.y_min
        )
    }

    /// Write `map.yaml` and `map.pgm` into `dir` (created if needed), each atomically.
    pub fn write_ros(&self, dir: &Path) -> Result<std::path::PathBuf, MapError> {
        std::fs::create_dir_all(dir).map_err(|e| MapError::io(dir, e))?;
        let pgm = dir.join("map.pgm");
        crate::util::write_atomic(&pgm, &self.to_pgm()).map_err(|e| MapError::io(&pgm, e))?;
        let yaml = dir.join("map.yaml");
        crate::util::write_atomic(&yaml, self.yaml("map.pgm").as_bytes()).map_err(|e| MapError::io(&yaml, e))?;
        Ok(yaml)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn stream(w: u32, h: u32, cells: &[i8]) -> Vec<u8> {
        let mut b = vec![0x80 | CLASS.len() as u8];
        b.extend_from_slice(CLASS);
        b.extend([3u8, 8]);
        b.extend(w.to_le_bytes());
        b.extend(h.to_le_bytes());
        for v in [-1.0f32, 1.0, 2.0, 4.0, 0.5] {
            b.extend(v.to_le_bytes());
        }
        b.extend(cells.iter().map(|&c| c as u8));
        b
    }

    #[test]
    fn reads_plain_and_gzipped_and_flips_rows() {
        let d = tempfile::tempdir().unwrap();
        let s = stream(2, 2, &[100, -100, 0, 30]);
        let g = read_gridmap(&write(d.path(), "a.gridmap", &s)).unwrap();
        assert_eq!((g.width, g.height, g.resolution, g.x_min, g.y_min), (2, 2, 0.5, -1.0, 2.0));
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        std::io::Write::write_all(&mut gz, &s).unwrap();
        let g2 = read_gridmap(&write(d.path(), "a.gridmap.gz", &gz.finish().unwrap())).unwrap();
        assert_eq!(g2.cells, g.cells);
        // Unknown (0) is p = 0.5 -> 127; free log-odds 100 -> 254; occupied -> 0.
        assert_eq!((MrptGrid::grey(0), MrptGrid::grey(100), MrptGrid::grey(-100)), (127, 254, 0));
        let pgm = g.to_pgm();
        let (w, h, grey) = crate::map::ros::parse_pgm(&pgm).unwrap();
        assert_eq!((w, h), (2, 2));
        // PGM row 0 is the top: cells (0,1), (1,1) first.
        assert_eq!(grey, vec![127, MrptGrid::grey(30), 254, 0]);
        let yaml = g.write_ros(&d.path().join("ros")).unwrap();
        let m = crate::map::StaticMap::load(&yaml).unwrap();
        assert_eq!(m.meta.origin, [-1.0, 2.0, 0.0]);
        assert_eq!(m.meta.resolution, 0.5);
        assert_eq!(m.data, vec![0, 100, -1, 0]); // row 0: free, occupied; row 1: unknown, free (l = 30)
    }

    #[test]
    fn malformed_streams_are_named() {
        let d = tempfile::tempdir().unwrap();
        let s = stream(2, 2, &[1, 2, 3, 4]);
        let cut = read_gridmap(&write(d.path(), "cut", &s[..s.len() - 1])).unwrap_err().to_string();
        assert!(cut.contains("truncated") && cut.contains("cut"), "{cut}");
        let mut other = s.clone();
        other[1] = b'X';
        assert!(read_gridmap(&write(d.path(), "o", &other)).unwrap_err().to_string().contains("expected COccupancyGridMap2D"));
        let huge = stream(100_000, 100_000, &[]);
        assert!(read_gridmap(&write(d.path(), "h", &huge)).unwrap_err().to_string().contains("more than 2^31"));
        let mut v = s.clone();
        v[1 + CLASS.len()] = 9;
        assert!(read_gridmap(&write(d.path(), "v", &v)).unwrap_err().to_string().contains("version 9"));
        assert!(read_gridmap(&write(d.path(), "e", b"")).is_err());
    }
}
