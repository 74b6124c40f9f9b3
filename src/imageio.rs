//! The one place an encoded image (PNG or JPEG: an HTTP body, a multipart part, a base64
//! place, a dataset or map file, a query given to the CLI) becomes pixels.
//!
//! Decoding is strict: the decoders the `image` crate wraps are lenient by design (a truncated
//! JPEG decodes with its missing part filled in grey, as browsers show it), which for a
//! localization service means a confident pose for an image it never saw. So before any pixel
//! is decoded the container is walked here, cheaply and without allocating: the JPEG marker
//! sequence up to its EOI marker, every PNG chunk with its CRC, their order and what follows the
//! end. JPEG pixels are then decoded by zune-jpeg in strict mode (bad Huffman data is an error,
//! not a grey block); PNG pixels by the `png` crate, which refuses a corrupt zlib stream.
//!
//! One defect is out of reach without decoding the entropy-coded data twice: a scan cut short
//! and then closed by an EOI marker (a forgery: a cut file has no EOI) decodes with its tail
//! zero-filled, as the decoder treats a marker inside a scan as the end of the data.
//!
//! Decompression bombs are refused before decoding: the declared pixel count against a limit,
//! the declared raw size against the compressed data (deflate cannot inflate more than ~1032:1,
//! so less data than that is a truncated or forged stream; more than twice the raw size is
//! garbage to inflate for nothing), and a PNG's compressed colour profile (`iCCP`, which the
//! decoder would inflate up to its 512 MiB allocation cap) against a small bound.

use image::ImageDecoder;
use std::io::Read;
use std::path::Path;

/// Pixel limit for images read from files (datasets, maps, CLI queries): 268 M pixels, far
/// above any camera frame or map, far below what would exhaust memory (0.8 GB as RGB8). The
/// server has its own, smaller limit (`max_pixels`).
pub const FILE_MAX_PIXELS: u64 = 1 << 28;

/// Deflate's best case is ~1032:1 (a 258-byte match in 2 bits); with the zlib header, block
/// headers and a margin for tiny streams, less compressed data than `raw / 1032 - 64` cannot
/// inflate to the declared size.
const DEFLATE_MAX_RATIO: u64 = 1032;

/// ICC profiles are kilobytes (the largest common ones a few MB); an `iCCP` chunk inflating
/// beyond this is a bomb, not a profile.
pub const ICC_MAX_BYTES: u64 = 16 << 20;

/// Why an encoded image was refused.
#[derive(Debug, thiserror::Error)]
pub enum ImageDecodeError {
    #[error("empty image body")]
    Empty,
    #[error("not a PNG or JPEG image ({0})")]
    UnsupportedFormat(String),
    #[error("image is {width}x{height} = {pixels} pixels, over the limit of {limit} pixels")]
    TooLarge { width: u32, height: u32, pixels: u64, limit: u64 },
    /// A defect of the container or the compressed data, found by the checks of this module or
    /// by the strict decoder: truncation, a bad CRC, bad Huffman data, trailing bytes.
    #[error("corrupt {format}: {defect}")]
    Corrupt { format: &'static str, defect: String },
    #[error("undecodable image: {0}")]
    Undecodable(String),
    /// A file that could not be read (only from [`read_image_file`]; the caller names the path).
    #[error("cannot read: {0}")]
    Io(#[from] std::io::Error),
}

impl crate::util::Classify for ImageDecodeError {
    fn is_bad_input(&self) -> bool {
        match self {
            ImageDecodeError::Empty
            | ImageDecodeError::UnsupportedFormat(_)
            | ImageDecodeError::TooLarge { .. }
            | ImageDecodeError::Corrupt { .. }
            | ImageDecodeError::Undecodable(_)
            | ImageDecodeError::Io(_) => true,
        }
    }
}

fn jpeg_err(defect: String) -> ImageDecodeError {
    ImageDecodeError::Corrupt { format: "JPEG", defect }
}

fn png_err(defect: String) -> ImageDecodeError {
    ImageDecodeError::Corrupt { format: "PNG", defect }
}

/// Walk a JPEG's markers from SOI to EOI: every segment's declared length must fit in the
/// data, a frame header (SOF) must come before the first scan, each scan's entropy-coded data
/// must end at a marker, and the EOI marker must be there. Bytes after EOI are allowed: the
/// Multi-Picture Format (phone cameras) and "motion photos" store more data there, and no
/// decoder reads them.
pub fn check_jpeg(b: &[u8], max_pixels: u64) -> Result<(), ImageDecodeError> {
    let n = b.len();
    if n < 2 || b[0] != 0xFF || b[1] != 0xD8 {
        return Err(jpeg_err("no SOI marker at the start".into()));
    }
    let premature = |what: &str| jpeg_err(format!("premature end of data {what} (the file ends at byte {n} with no EOI marker: truncated?)"));
    let (mut i, mut frame, mut scans) = (2usize, false, 0usize);
    loop {
        if i >= n {
            return Err(premature("between segments"));
        }
        if b[i] != 0xFF {
            return Err(jpeg_err(format!("expected a marker at byte {i}, found 0x{:02X}", b[i])));
        }
        while i < n && b[i] == 0xFF {
            i += 1;
        }
        if i >= n {
            return Err(premature("inside a marker"));
        }
        let m = b[i];
        i += 1;
        match m {
            0xD9 => {
                if scans == 0 {
                    return Err(jpeg_err("EOI marker before any scan: no image data".into()));
                }
                return Ok(());
            }
            0xD8 => return Err(jpeg_err(format!("a second SOI marker at byte {}", i - 2))),
            0x00 => return Err(jpeg_err(format!("a stuffed 0xFF00 outside scan data at byte {}", i - 2))),
            // Standalone markers (TEM, RSTn) carry no length.
            0x01 | 0xD0..=0xD7 => continue,
            _ => {
                if i + 2 > n {
                    return Err(premature(&format!("in the length of marker 0x{m:02X}")));
                }
                let len = u16::from_be_bytes([b[i], b[i + 1]]) as usize;
                if len < 2 {
                    return Err(jpeg_err(format!("marker 0x{m:02X} at byte {} declares a length of {len} (at least 2)", i - 2)));
                }
                if i + len > n {
                    return Err(premature(&format!("in the segment of marker 0x{m:02X} at byte {} ({len} bytes declared, {} left)", i - 2, n - i)));
                }
                // SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC).
                if (0xC0..=0xCF).contains(&m) && !matches!(m, 0xC4 | 0xC8 | 0xCC) {
                    frame = true;
                    // Precision (1 byte), height, width: the size is refused here, first.
                    if len >= 7 {
                        let height = u16::from_be_bytes([b[i + 3], b[i + 4]]) as u32;
                        let width = u16::from_be_bytes([b[i + 5], b[i + 6]]) as u32;
                        too_large(width, height, max_pixels)?;
                    }
                }
                i += len;
                if m == 0xDA {
                    if !frame {
                        return Err(jpeg_err("a scan (SOS) before any frame header (SOF)".into()));
                    }
                    scans += 1;
                    // Entropy-coded data runs to the next marker: 0xFF followed by anything but
                    // a stuffed 0x00, a restart marker or more fill bytes.
                    loop {
                        let Some(off) = b[i..].iter().position(|&x| x == 0xFF) else {
                            return Err(premature(&format!("inside the entropy-coded data of scan {scans}")));
                        };
                        let j = i + off;
                        if j + 1 >= n {
                            return Err(premature(&format!("inside the entropy-coded data of scan {scans}")));
                        }
                        match b[j + 1] {
                            0x00 | 0xD0..=0xD7 => i = j + 2,
                            0xFF => i = j + 1,
                            _ => {
                                i = j;
                                break;
                            }
                        }
                    }
                }
            }
        }
    }
}

fn too_large(width: u32, height: u32, limit: u64) -> Result<(), ImageDecodeError> {
    let pixels = width as u64 * height as u64;
    if pixels > limit {
        return Err(ImageDecodeError::TooLarge { width, height, pixels, limit });
    }
    Ok(())
}

/// What a PNG's IHDR declares.
#[derive(Debug, Clone, Copy)]
struct Ihdr {
    width: u32,
    height: u32,
    bits_per_pixel: u64,
    interlaced: bool,
}

impl Ihdr {
    fn parse(d: &[u8]) -> Result<Self, ImageDecodeError> {
        if d.len() != 13 {
            return Err(png_err(format!("IHDR chunk of {} bytes (expected 13)", d.len())));
        }
        let width = u32::from_be_bytes([d[0], d[1], d[2], d[3]]);
        let height = u32::from_be_bytes([d[4], d[5], d[6], d[7]]);
        let (depth, colour, interlace) = (d[8], d[9], d[12]);
        let channels = match colour {
            0 => 1,
            2 => 3,
            3 => 1,
            4 => 2,
            6 => 4,
            c => return Err(png_err(format!("IHDR colour type {c} (expected 0, 2, 3, 4 or 6)"))),
        };
        let depth_ok = match colour {
            0 => matches!(depth, 1 | 2 | 4 | 8 | 16),
            3 => matches!(depth, 1 | 2 | 4 | 8),
            _ => matches!(depth, 8 | 16),
        };
        if !depth_ok {
            return Err(png_err(format!("IHDR bit depth {depth} is not allowed with colour type {colour}")));
        }
        if interlace > 1 {
            return Err(png_err(format!("IHDR interlace method {interlace} (expected 0 or 1)")));
        }
        Ok(Self { width, height, bits_per_pixel: channels * depth as u64, interlaced: interlace == 1 })
    }

    /// Bytes of the inflated image data: per row, one filter byte and the packed pixels; for
    /// Adam7, the same over the seven passes' sub-images.
    fn raw_bytes(&self) -> u64 {
        let (w, h) = (self.width as u64, self.height as u64);
        let rows = |pw: u64, ph: u64| if pw == 0 || ph == 0 { 0 } else { ph * (1 + (pw * self.bits_per_pixel).div_ceil(8)) };
        if !self.interlaced {
            return rows(w, h);
        }
        const PASSES: [(u64, u64, u64, u64); 7] = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2)];
        PASSES
            .iter()
            .map(|&(x0, y0, dx, dy)| rows(w.saturating_sub(x0).div_ceil(dx), h.saturating_sub(y0).div_ceil(dy)))
            .sum()
    }
}

/// Walk a PNG's chunks from the signature to IEND: each chunk fits in the data and its CRC
/// matches, IHDR comes first and is valid, there is image data, nothing follows IEND, the
/// amount of image data is possible for the declared size, and a colour profile inflates to a
/// sane size.
pub fn check_png(b: &[u8], max_pixels: u64) -> Result<(), ImageDecodeError> {
    const SIGNATURE: &[u8; 8] = b"\x89PNG\r\n\x1a\n";
    let n = b.len();
    if !b.starts_with(SIGNATURE) {
        return Err(png_err("no PNG signature at the start".into()));
    }
    let premature = |what: String| png_err(format!("premature end of data {what} (the file ends at byte {n} with no IEND chunk: truncated?)"));
    let (mut i, mut ihdr, mut idat) = (8usize, None::<Ihdr>, 0u64);
    loop {
        if i == n {
            return Err(premature("after the last chunk".into()));
        }
        if i + 8 > n {
            return Err(premature(format!("in a chunk header at byte {i}")));
        }
        let len = u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as u64;
        let kind = &b[i + 4..i + 8];
        let name = String::from_utf8_lossy(kind).into_owned();
        if !kind.iter().all(u8::is_ascii_alphabetic) {
            return Err(png_err(format!("chunk at byte {i} has a type that is not four letters ({kind:02X?})")));
        }
        if len > (1 << 31) - 1 {
            return Err(png_err(format!("chunk {name} at byte {i} declares {len} bytes (at most 2^31 - 1)")));
        }
        let end = i as u64 + 12 + len;
        if end > n as u64 {
            return Err(premature(format!("in chunk {name} at byte {i} ({len} bytes declared, {} left)", n - i - 8)));
        }
        let end = end as usize;
        let data = &b[i + 8..end - 4];
        let stored = u32::from_be_bytes([b[end - 4], b[end - 3], b[end - 2], b[end - 1]]);
        let mut crc = flate2::Crc::new();
        crc.update(kind);
        crc.update(data);
        if crc.sum() != stored {
            return Err(png_err(format!("bad CRC in chunk {name} at byte {i} (stored {stored:08x}, computed {:08x})", crc.sum())));
        }
        match (kind, ihdr) {
            (b"IHDR", None) => {
                let h = Ihdr::parse(data)?;
                // The size is refused first, before the rest of the file is walked.
                too_large(h.width, h.height, max_pixels)?;
                ihdr = Some(h);
            }
            (_, None) => return Err(png_err(format!("the first chunk is {name}, expected IHDR"))),
            (b"IHDR", Some(_)) => return Err(png_err(format!("a second IHDR chunk at byte {i}"))),
            (b"IDAT", _) => idat += len,
            (b"iCCP", _) => check_iccp(data, i)?,
            (b"IEND", Some(h)) => {
                if end != n {
                    return Err(png_err(format!("{} bytes of trailing data after the IEND chunk (at byte {end})", n - end)));
                }
                if idat == 0 {
                    return Err(png_err("no image data (IDAT chunk)".into()));
                }
                let raw = h.raw_bytes();
                if raw / DEFLATE_MAX_RATIO > idat + 64 {
                    return Err(png_err(format!(
                        "{idat} bytes of image data cannot inflate to the {raw} bytes the header declares ({}x{}): truncated, or a decompression bomb",
                        h.width, h.height
                    )));
                }
                // Deflate expands incompressible data by at most 5 bytes per 65535 (stored
                // blocks) or 1/8 (a naive encoder's fixed Huffman codes, 9 bits for some
                // literals); twice the raw size is beyond any encoder.
                if idat > 2 * raw + 4096 {
                    return Err(png_err(format!("{idat} bytes of image data, far more than the {raw} bytes the header declares ({}x{}) can need", h.width, h.height)));
                }
                return Ok(());
            }
            _ => {}
        }
        i = end;
    }
}

/// An `iCCP` chunk (name, NUL, method 0, zlib data) must inflate to at most [`ICC_MAX_BYTES`].
fn check_iccp(data: &[u8], at: usize) -> Result<(), ImageDecodeError> {
    let Some(nul) = data.iter().position(|&x| x == 0) else {
        return Err(png_err(format!("iCCP chunk at byte {at} has no profile name terminator")));
    };
    let z = data.get(nul + 2..).unwrap_or(&[]);
    let mut sink = std::io::sink();
    let inflated = std::io::copy(&mut flate2::read::ZlibDecoder::new(z).take(ICC_MAX_BYTES + 1), &mut sink)
        .map_err(|e| png_err(format!("iCCP chunk at byte {at}: corrupt zlib data ({e})")))?;
    if inflated > ICC_MAX_BYTES {
        return Err(png_err(format!("iCCP chunk at byte {at} inflates to over {ICC_MAX_BYTES} bytes: a decompression bomb, not a colour profile")));
    }
    Ok(())
}

enum Inner<'a> {
    Png(Box<dyn image::ImageDecoder + 'a>),
    Jpeg(zune_jpeg::JpegDecoder<zune_core::bytestream::ZCursor<&'a [u8]>>),
}

/// A PNG or JPEG whose container has been checked and whose header has been read (once) and
/// checked against the pixel limit; the pixels are decoded by [`ImageHeader::decode`]. Lets a
/// caller decide where to decode (the server decodes small images inline, large ones on the
/// blocking pool) without parsing the header twice.
pub struct ImageHeader<'a> {
    inner: Inner<'a>,
    width: u32,
    height: u32,
}

impl std::fmt::Debug for ImageHeader<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ImageHeader").field("width", &self.width).field("height", &self.height).finish_non_exhaustive()
    }
}

/// Check the container of a PNG or JPEG in memory and read its header, refusing it before any
/// pixel is decoded if it is empty, of another format, corrupt or truncated, zero-sized or over
/// `max_pixels` (so a small file that declares a huge image costs nothing).
pub fn read_image_header(bytes: &[u8], max_pixels: u64) -> Result<ImageHeader<'_>, ImageDecodeError> {
    if bytes.is_empty() {
        return Err(ImageDecodeError::Empty);
    }
    let fmt = image::guess_format(bytes).map_err(|e| ImageDecodeError::UnsupportedFormat(e.to_string()))?;
    let (inner, (width, height)) = match fmt {
        image::ImageFormat::Png => {
            check_png(bytes, max_pixels)?;
            let d = image::ImageReader::with_format(std::io::Cursor::new(bytes), fmt)
                .into_decoder()
                .map_err(|e| ImageDecodeError::Undecodable(e.to_string()))?;
            let dims = image::ImageDecoder::dimensions(&d);
            (Inner::Png(Box::new(d)), dims)
        }
        image::ImageFormat::Jpeg => {
            check_jpeg(bytes, max_pixels)?;
            // Strict: bad Huffman data, a marker inside a scan or a premature end is an error
            // (the `image` crate's wrapper turns strict mode off). No decoder-side size limit:
            // the pixel limit below applies first.
            let opts = zune_core::options::DecoderOptions::default().set_strict_mode(true).set_max_width(usize::MAX).set_max_height(usize::MAX);
            let mut d = zune_jpeg::JpegDecoder::new_with_options(zune_core::bytestream::ZCursor::new(bytes), opts);
            d.decode_headers().map_err(|e| jpeg_err(e.to_string()))?;
            let (w, h) = d.dimensions().ok_or_else(|| jpeg_err("no frame dimensions".into()))?;
            (Inner::Jpeg(d), (w as u32, h as u32))
        }
        other => return Err(ImageDecodeError::UnsupportedFormat(format!("{other:?}"))),
    };
    too_large(width, height, max_pixels)?;
    if width == 0 || height == 0 {
        return Err(ImageDecodeError::Undecodable("zero-sized image".into()));
    }
    Ok(ImageHeader { inner, width, height })
}

impl ImageHeader<'_> {
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    pub fn pixels(&self) -> u64 {
        self.width as u64 * self.height as u64
    }

    /// The colour type the pixels decode to (before any conversion).
    pub fn color_type(&self) -> image::ColorType {
        match &self.inner {
            Inner::Png(d) => d.color_type(),
            Inner::Jpeg(d) => match d.input_colorspace() {
                Some(zune_core::colorspace::ColorSpace::Luma) => image::ColorType::L8,
                _ => image::ColorType::Rgb8,
            },
        }
    }

    /// Decode the pixels into RGB8 (no copy when the image is RGB8 already, as JPEG photos
    /// and RGB PNGs are).
    pub fn decode(self) -> Result<image::RgbImage, ImageDecodeError> {
        Ok(self.decode_dynamic()?.into_rgb8())
    }

    /// Decode the pixels in their own colour type (a 16-bit depth PNG stays `Luma16`; a JPEG
    /// is `Luma8` when grey, `Rgb8` otherwise). The limits are the header's own dimensions and
    /// the default allocation cap.
    pub fn decode_dynamic(self) -> Result<image::DynamicImage, ImageDecodeError> {
        let (w, h) = (self.width, self.height);
        match self.inner {
            Inner::Png(mut decoder) => {
                let undecodable = |e: image::ImageError| match e {
                    image::ImageError::Decoding(d) => png_err(d.to_string()),
                    e => ImageDecodeError::Undecodable(e.to_string()),
                };
                let mut limits = image::Limits::default();
                limits.max_image_width = Some(w);
                limits.max_image_height = Some(h);
                limits.reserve(decoder.total_bytes()).map_err(undecodable)?;
                decoder.set_limits(limits).map_err(undecodable)?;
                image::DynamicImage::from_decoder(decoder).map_err(undecodable)
            }
            Inner::Jpeg(mut d) => {
                use zune_core::colorspace::ColorSpace;
                let grey = d.input_colorspace() == Some(ColorSpace::Luma);
                let out = if grey { ColorSpace::Luma } else { ColorSpace::RGB };
                d.set_options(d.options().jpeg_set_out_colorspace(out));
                let px = d.decode().map_err(|e| jpeg_err(e.to_string()))?;
                let got = px.len();
                let img = if grey {
                    image::GrayImage::from_raw(w, h, px).map(image::DynamicImage::ImageLuma8)
                } else {
                    image::RgbImage::from_raw(w, h, px).map(image::DynamicImage::ImageRgb8)
                };
                img.ok_or_else(|| jpeg_err(format!("the decoder returned {got} bytes for {w}x{h}")))
            }
        }
    }
}

/// Decode a PNG or JPEG from memory into RGB8: the container checked and the pixel count read
/// from the header *before* decoding ([`read_image_header`], then [`ImageHeader::decode`]).
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> Result<image::RgbImage, ImageDecodeError> {
    read_image_header(bytes, max_pixels)?.decode()
}

/// [`decode_image`] keeping the image's own colour type.
pub fn decode_image_dynamic(bytes: &[u8], max_pixels: u64) -> Result<image::DynamicImage, ImageDecodeError> {
    read_image_header(bytes, max_pixels)?.decode_dynamic()
}

/// Read and decode an image file (PNG or JPEG by content, not by extension) into RGB8 under
/// [`FILE_MAX_PIXELS`]. The error does not name the file: every caller's own error does.
pub fn read_image_file(path: &Path) -> Result<image::RgbImage, ImageDecodeError> {
    decode_image(&std::fs::read(path)?, FILE_MAX_PIXELS)
}

/// [`read_image_file`] keeping the image's own colour type (16-bit depth PNGs).
pub fn read_image_file_dynamic(path: &Path) -> Result<image::DynamicImage, ImageDecodeError> {
    decode_image_dynamic(&std::fs::read(path)?, FILE_MAX_PIXELS)
}

/// Check an image file's container and read its size and colour type without decoding pixels
/// (dataset validation: every image of a set, cheaply).
pub fn check_image_file(path: &Path) -> Result<((u32, u32), image::ColorType), ImageDecodeError> {
    let bytes = std::fs::read(path)?;
    let h = read_image_header(&bytes, FILE_MAX_PIXELS)?;
    Ok((h.dimensions(), h.color_type()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{DynamicImage, ImageFormat, Luma, LumaA, Rgb, Rgba};

    fn encoded(img: DynamicImage, fmt: ImageFormat) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, fmt).unwrap();
        out.into_inner()
    }

    fn png(w: u32, h: u32) -> Vec<u8> {
        encoded(DynamicImage::ImageRgb8(image::RgbImage::from_pixel(w, h, Rgb([1, 2, 3]))), ImageFormat::Png)
    }

    /// A textured photo-like JPEG (so the scan data is long and a cut lands inside it).
    pub(crate) fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| Rgb([(x * 7 + y) as u8, (y * 13 ^ x) as u8, ((x * y) % 251) as u8]));
        encoded(DynamicImage::ImageRgb8(img), ImageFormat::Jpeg)
    }

    fn corrupt(r: Result<image::RgbImage, ImageDecodeError>) -> String {
        match r {
            Err(e @ ImageDecodeError::Corrupt { .. }) => e.to_string(),
            Err(e) => panic!("expected a corrupt-image error, got {e:?}"),
        Ok(img) => panic!("expected a corrupt-image error, got a {:?} image", img.dimensions()),
        }
    }

    #[test]
    fn decodes_and_refuses_by_reason() {
        let img = decode_image(&png(5, 4), 100).unwrap();
        assert_eq!(img.dimensions(), (5, 4));
        assert!(matches!(decode_image(&[], 100), Err(ImageDecodeError::Empty)));
        assert!(matches!(decode_image(b"hello world", 100), Err(ImageDecodeError::UnsupportedFormat(_))));
        assert!(matches!(decode_image(&png(20, 10), 100), Err(ImageDecodeError::TooLarge { pixels: 200, .. })));
        // A GIF is a real image but not an accepted format.
        assert!(matches!(decode_image(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", 100), Err(ImageDecodeError::UnsupportedFormat(_))));
    }

    /// The `image` crate's own lenient decode: the reference for the pixels of good images.
    fn lenient(bytes: &[u8]) -> image::RgbImage {
        image::load_from_memory(bytes).unwrap().into_rgb8()
    }

    #[test]
    fn good_images_give_the_same_pixels_as_the_image_crate() {
        let (w, h) = (37u32, 23u32);
        let rgb = image::RgbImage::from_fn(w, h, |x, y| Rgb([(x * 7) as u8, (y * 11) as u8, (x * y) as u8]));
        let gray = image::GrayImage::from_fn(w, h, |x, y| Luma([(x * 5 + y) as u8]));
        let good = [
            encoded(DynamicImage::ImageRgb8(rgb.clone()), ImageFormat::Jpeg),
            encoded(DynamicImage::ImageLuma8(gray.clone()), ImageFormat::Jpeg),
            encoded(DynamicImage::ImageRgb8(rgb), ImageFormat::Png),
            encoded(DynamicImage::ImageRgba8(image::RgbaImage::from_fn(w, h, |x, y| Rgba([x as u8, y as u8, 9, (x * 3) as u8]))), ImageFormat::Png),
            encoded(DynamicImage::ImageLuma8(gray), ImageFormat::Png),
            encoded(DynamicImage::ImageLumaA8(image::GrayAlphaImage::from_fn(w, h, |x, _| LumaA([x as u8, 200]))), ImageFormat::Png),
            encoded(DynamicImage::ImageRgb16(image::ImageBuffer::from_fn(w, h, |x, y| Rgb([x as u16 * 999, y as u16 * 77, 5]))), ImageFormat::Png),
            jpeg(640, 480),
        ];
        for (i, g) in good.iter().enumerate() {
            assert_eq!(decode_image(g, u64::MAX).unwrap(), lenient(g), "input {i}");
            // Every cut is refused, before or by the decoder, never filled in.
            for cut in [1, 3, 8, 12, 20, 33, 60, 120, g.len() / 3, g.len() / 2, g.len() - 2, g.len() - 1] {
                let r = decode_image(&g[..cut.min(g.len() - 1)], u64::MAX);
                assert!(r.is_err(), "input {i} cut at {cut} decoded");
            }
        }
        // The header alone reports the size and refuses as the full decode does.
        let hd = read_image_header(&good[0], 10_000).unwrap();
        assert_eq!((hd.dimensions(), hd.pixels()), ((w, h), (w * h) as u64));
        assert!(matches!(read_image_header(&good[0], 100), Err(ImageDecodeError::TooLarge { .. })));
        // A 16-bit PNG keeps its type through the dynamic decode.
        assert_eq!(decode_image_dynamic(&good[6], u64::MAX).unwrap().color(), image::ColorType::Rgb16);
        assert_eq!(decode_image_dynamic(&good[1], u64::MAX).unwrap().color(), image::ColorType::L8);
    }

    #[test]
    fn a_jpeg_cut_to_a_third_is_refused_though_the_image_crate_fills_it_in() {
        let full = jpeg(320, 240);
        let third = &full[..full.len() / 3];
        // The defect this guards against: the lenient decoder returns a whole image.
        assert!(image::load_from_memory(third).is_ok());
        let m = corrupt(decode_image(third, u64::MAX));
        assert!(m.contains("corrupt JPEG") && m.contains("premature end") && m.contains("no EOI"), "{m}");
    }

    #[test]
    fn corrupt_jpeg_scan_data_is_refused() {
        let full = jpeg(320, 240);
        // Find the start of the scan data (after the SOS segment) and overwrite the middle of it
        // with stuffed 0xFF bytes: a run of 1 bits, which is no Huffman code (the all-ones
        // code is reserved). The lenient decoder shows what it made of it; the strict one refuses.
        let sos = full.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
        let len = u16::from_be_bytes([full[sos + 2], full[sos + 3]]) as usize;
        let start = sos + 2 + len;
        let mut bad = full.clone();
        let mid = start + (full.len() - start) / 2;
        for pair in bad[mid..mid + 64].chunks_exact_mut(2) {
            pair.copy_from_slice(&[0xFF, 0x00]);
        }
        assert!(image::load_from_memory(&bad).is_ok());
        let m = corrupt(decode_image(&bad, u64::MAX));
        assert!(!m.contains("premature"), "{m}");
        // A marker that has no place in scan data.
        let mut bad = full.clone();
        bad[mid] = 0xFF;
        bad[mid + 1] = 0xC4;
        assert!(decode_image(&bad, u64::MAX).is_err());
        // Bytes after EOI are tolerated (multi-picture files keep more images there).
        let mut mpf = full.clone();
        mpf.extend_from_slice(&full);
        assert!(decode_image(&mpf, u64::MAX).is_ok());
    }

    #[test]
    fn png_defects_are_named() {
        let g = png(64, 48);
        // A flipped byte in the image data: the CRC catches it.
        let idat = g.windows(4).position(|w| w == b"IDAT").unwrap();
        let mut bad = g.clone();
        bad[idat + 6] ^= 0x55;
        let m = corrupt(decode_image(&bad, u64::MAX));
        assert!(m.contains("bad CRC in chunk IDAT"), "{m}");
        // Trailing bytes after IEND.
        let mut bad = g.clone();
        bad.extend_from_slice(b"garbage");
        let m = corrupt(decode_image(&bad, u64::MAX));
        assert!(m.contains("7 bytes of trailing data after the IEND"), "{m}");
        // Truncated: the IEND chunk is missing.
        let m = corrupt(decode_image(&g[..g.len() - 12], u64::MAX));
        assert!(m.contains("premature end") && m.contains("no IEND"), "{m}");
        // Garbage where a chunk type should be.
        let mut bad = g.clone();
        bad[12] = b'1';
        assert!(corrupt(decode_image(&bad, u64::MAX)).contains("not four letters"));
    }

    /// A PNG from raw chunks (CRCs computed), for forged headers.
    fn chunks(parts: &[(&[u8; 4], Vec<u8>)]) -> Vec<u8> {
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        for (kind, data) in parts {
            out.extend_from_slice(&(data.len() as u32).to_be_bytes());
            out.extend_from_slice(*kind);
            out.extend_from_slice(data);
            let mut c = flate2::Crc::new();
            c.update(*kind);
            c.update(data);
            out.extend_from_slice(&c.sum().to_be_bytes());
        }
        out
    }

    fn ihdr(w: u32, h: u32, depth: u8, colour: u8) -> Vec<u8> {
        let mut d = w.to_be_bytes().to_vec();
        d.extend_from_slice(&h.to_be_bytes());
        d.extend_from_slice(&[depth, colour, 0, 0, 0]);
        d
    }

    fn zlib(raw: &[u8]) -> Vec<u8> {
        use std::io::Write;
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
        z.write_all(raw).unwrap();
        z.finish().unwrap()
    }

    #[test]
    fn decompression_bombs_are_refused_before_decoding() {
        // 60000 x 60000 grey declared with a few bytes of data: refused by the ratio even with
        // no pixel limit, and by the pixel limit first when there is one.
        let bomb = chunks(&[(b"IHDR", ihdr(60_000, 60_000, 8, 0)), (b"IDAT", zlib(&[0; 1000])), (b"IEND", vec![])]);
        let m = corrupt(decode_image(&bomb, u64::MAX));
        assert!(m.contains("cannot inflate to the 3600060000 bytes"), "{m}");
        assert!(matches!(decode_image(&bomb, FILE_MAX_PIXELS), Err(ImageDecodeError::TooLarge { .. })));
        // An honest image over the limit is refused by its size.
        let big = chunks(&[(b"IHDR", ihdr(20_000, 20_000, 8, 0)), (b"IDAT", zlib(&vec![0; 20_001 * 20])), (b"IEND", vec![])]);
        assert!(matches!(decode_image(&big, 1 << 20), Err(ImageDecodeError::TooLarge { pixels: 400_000_000, .. })));
        // A real (constant) image at the best ratio deflate reaches still passes.
        let flat = chunks(&[(b"IHDR", ihdr(2000, 2000, 8, 0)), (b"IDAT", zlib(&vec![0; 2001 * 2000])), (b"IEND", vec![])]);
        assert_eq!(decode_image(&flat, u64::MAX).unwrap().dimensions(), (2000, 2000));
        // Noise at the fastest compression (deflate expands it a little) passes.
        let mut seed = 12345u32;
        let noise = image::RgbImage::from_fn(300, 200, |_, _| {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            Rgb([(seed >> 24) as u8, (seed >> 16) as u8, (seed >> 8) as u8])
        });
        let mut fast = Vec::new();
        let enc = image::codecs::png::PngEncoder::new_with_quality(&mut fast, image::codecs::png::CompressionType::Fast, image::codecs::png::FilterType::NoFilter);
        image::ImageEncoder::write_image(enc, noise.as_raw(), 300, 200, image::ExtendedColorType::Rgb8).unwrap();
        assert_eq!(decode_image(&fast, u64::MAX).unwrap(), noise);
        // Far more data than the image can need.
        let fat = chunks(&[(b"IHDR", ihdr(4, 4, 8, 0)), (b"IDAT", vec![7; 5000]), (b"IEND", vec![])]);
        // (the limit is 2 x 20 + 4096 bytes)
        assert!(corrupt(decode_image(&fat, u64::MAX)).contains("far more than the 20 bytes"), "{fat:?}");
        // A colour profile that inflates to 64 MiB.
        let mut iccp = b"bomb\0\0".to_vec();
        iccp.extend(zlib(&vec![0; 64 << 20]));
        let body = zlib(&[0; 5 * 4]);
        let icc = chunks(&[(b"IHDR", ihdr(4, 4, 8, 0)), (b"iCCP", iccp), (b"IDAT", body), (b"IEND", vec![])]);
        assert!(corrupt(decode_image(&icc, u64::MAX)).contains("iCCP chunk at byte 33 inflates to over"));
    }

    #[test]
    fn interlaced_raw_size_counts_every_pass() {
        // 1x1: only the first pass has a pixel; 8x8 grey 8-bit: passes of 1,1,2,4,8,16,32 px.
        let h = |w, hgt| Ihdr { width: w, height: hgt, bits_per_pixel: 8, interlaced: true };
        assert_eq!(h(1, 1).raw_bytes(), 2);
        assert_eq!(h(8, 8).raw_bytes(), (1 + 1) + (1 + 1) + (1 + 2) + 2 * (1 + 2) + 2 * (1 + 4) + 4 * (1 + 4) + 4 * (1 + 8));
        let p = Ihdr { width: 10, height: 3, bits_per_pixel: 1, interlaced: false };
        assert_eq!(p.raw_bytes(), 3 * (1 + 2));
    }
}
