//! Small shared helpers: atomic writes, hashing, progress bars.

use indicatif::{ProgressBar, ProgressStyle};
use sha2::{Digest, Sha256};
use std::io::{self, Read, Write};
use std::path::Path;

/// Write `bytes` to `path` atomically: a temp file in the same directory, fsync, rename.
/// A crash leaves either the old file or the new one, never half of either.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    // NamedTempFile is created 0600; artifacts are meant to be shared like any written file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file().set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// Hex sha256 of a file's contents, streamed.
/// A CPU-time clock in milliseconds (NaN if unavailable).
fn clock_ms(clock: libc::clockid_t) -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let rc = unsafe { libc::clock_gettime(clock, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
}

/// This thread's CPU time in milliseconds (NaN if the clock is unavailable). Benchmarks report
/// it beside wall time: on a shared machine, wall time also counts the other jobs' slices.
pub fn thread_cpu_ms() -> f64 {
    clock_ms(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time of the whole process (all threads, user + system) in milliseconds.
pub fn process_cpu_ms() -> f64 {
    clock_ms(libc::CLOCK_PROCESS_CPUTIME_ID)
}

/// The machine's 1-, 5- and 15-minute load averages (`/proc/loadavg`; NaN where unreadable).
/// Benchmarks print them: on a shared machine they say how much of the cores a figure had.
pub fn loadavg() -> [f64; 3] {
    let mut out = [f64::NAN; 3];
    if let Ok(s) = std::fs::read_to_string("/proc/loadavg") {
        for (o, w) in out.iter_mut().zip(s.split_whitespace()) {
            *o = w.parse().unwrap_or(f64::NAN);
        }
    }
    out
}

/// The `q`-quantile (0..=1, nearest rank) of an ascending slice; NaN when empty.
pub fn percentile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
}

pub fn sha256_file(path: &Path) -> io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// Hex sha256 of bytes.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// The progress bar every long job uses (hidden when stderr is not a terminal, e.g. in CI).
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:>12} [{bar:30}] {pos}/{len} ({per_sec}, ETA {eta}) {elapsed_precise}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_whole_file() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("sub/a.json");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(sha256_file(&p).unwrap(), sha256_bytes(b"second"));
        // Only the target remains: no stray temp files.
        assert_eq!(std::fs::read_dir(p.parent().unwrap()).unwrap().count(), 1);
    }

    #[test]
    fn percentile_is_nearest_rank() {
        let v = [1.0, 2.0, 3.0, 4.0, 10.0];
        assert_eq!(percentile_sorted(&v, 0.0), 1.0);
        assert_eq!(percentile_sorted(&v, 0.5), 3.0);
        assert_eq!(percentile_sorted(&v, 0.99), 10.0);
        assert_eq!(percentile_sorted(&v, 0.75), 4.0);
        assert!(percentile_sorted(&[], 0.5).is_nan());
    }
}

/// Why an encoded image was refused.
#[derive(Debug, thiserror::Error)]
pub enum ImageDecodeError {
    #[error("empty image body")]
    Empty,
    #[error("not a PNG or JPEG image ({0})")]
    UnsupportedFormat(String),
    #[error("image is {width}x{height} = {pixels} pixels, over the limit of {limit} pixels")]
    TooLarge { width: u32, height: u32, pixels: u64, limit: u64 },
    #[error("undecodable image: {0}")]
    Undecodable(String),
}

/// Decode a PNG or JPEG from memory into RGB8, checking the pixel count from the header
/// *before* decoding, so a small file that declares a huge image costs nothing.
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> Result<image::RgbImage, ImageDecodeError> {
    if bytes.is_empty() {
        return Err(ImageDecodeError::Empty);
    }
    let fmt = image::guess_format(bytes).map_err(|e| ImageDecodeError::UnsupportedFormat(e.to_string()))?;
    if !matches!(fmt, image::ImageFormat::Png | image::ImageFormat::Jpeg) {
        return Err(ImageDecodeError::UnsupportedFormat(format!("{fmt:?}")));
    }
    let reader = || image::ImageReader::with_format(std::io::Cursor::new(bytes), fmt);
    let (width, height) = reader().into_dimensions().map_err(|e| ImageDecodeError::Undecodable(e.to_string()))?;
    let pixels = width as u64 * height as u64;
    if pixels > max_pixels {
        return Err(ImageDecodeError::TooLarge { width, height, pixels, limit: max_pixels });
    }
    if pixels == 0 {
        return Err(ImageDecodeError::Undecodable("zero-sized image".into()));
    }
    let mut r = reader();
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    r.limits(limits);
    let img = r.decode().map_err(|e| ImageDecodeError::Undecodable(e.to_string()))?;
    Ok(img.to_rgb8())
}

#[cfg(test)]
mod decode_tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        image::RgbImage::from_pixel(w, h, image::Rgb([1, 2, 3])).write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn decodes_and_refuses_by_reason() {
        let img = decode_image(&png(5, 4), 100).unwrap();
        assert_eq!(img.dimensions(), (5, 4));
        assert!(matches!(decode_image(&[], 100), Err(ImageDecodeError::Empty)));
        assert!(matches!(decode_image(b"hello world", 100), Err(ImageDecodeError::UnsupportedFormat(_))));
        assert!(matches!(decode_image(&png(20, 10), 100), Err(ImageDecodeError::TooLarge { pixels: 200, .. })));
        let mut truncated = png(64, 64);
        truncated.truncate(truncated.len() / 2);
        assert!(matches!(decode_image(&truncated, 1 << 20), Err(ImageDecodeError::Undecodable(_))));
        // A GIF is a real image but not an accepted format.
        let mut gif = std::io::Cursor::new(Vec::new());
        image::RgbImage::new(2, 2).write_to(&mut gif, image::ImageFormat::Png).unwrap();
        assert!(decode_image(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", 100).is_err());
    }
}
