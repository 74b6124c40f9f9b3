//! Drawing PNG figures (plotters, bitmap backend): the one font registration and the one
//! render-and-encode step that every plot of vloc goes through (evaluation reports, training
//! curves). Ground floor: it knows nothing of what is drawn.
//!
//! Text needs a TrueType font: `VLOC_FONT`, else [`DEFAULT_FONT`] (Debian's fonts-dejavu-core),
//! loaded once at run time.

use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

pub const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

#[derive(Debug, Clone, thiserror::Error)]
#[error("plot {path}: {message}")]
pub struct PlotError {
    pub path: String,
    pub message: String,
}

impl crate::util::Classify for PlotError {
    /// A missing font or a failed encode is the machine's, not the input's.
    fn is_bad_input(&self) -> bool {
        false
    }
}

/// Register the plot font once (plotters' ab_glyph backend keeps `'static` font bytes).
pub fn ensure_font() -> Result<(), PlotError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let path = std::env::var_os("VLOC_FONT").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(DEFAULT_FONT));
        let bytes = std::fs::read(&path).map_err(|e| {
            format!("cannot read the plot font {}: {e} (install fonts-dejavu-core, or set VLOC_FONT to a .ttf file)", path.display())
        })?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{}: not a TrueType/OpenType font", path.display()))
    })
    .clone()
    .map_err(|message| PlotError { path: "font".into(), message })
}

/// Draw a `w` x `h` figure on white with `f`, encode it as PNG and write it to `path`
/// atomically (the font is registered first).
pub fn render_png(path: &Path, (w, h): (u32, u32), f: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<(), String>) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError { path: path.display().to_string(), message: e.to_string() };
    ensure_font()?;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        f(root.clone()).map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).expect("buffer size matches");
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png).map_err(|e| err(&e))?;
    crate::util::write_atomic(path, png.get_ref()).map_err(|e| err(&format!("cannot write: {e}")))
}
