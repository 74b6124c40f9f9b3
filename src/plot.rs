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

/// One line of a [`loss_chart`]: a value per epoch.
pub struct Curve<'a> {
    pub name: &'a str,
    pub color: RGBAColor,
    pub width: u32,
    pub values: Vec<f64>,
}

/// A point of a [`loss_chart`] drawn as a ring with its own legend entry (e.g. the kept epoch).
pub struct Mark {
    pub epoch: usize,
    pub value: f64,
    pub label: String,
}

/// Training curves, epochs 1.. on x and a log y (values that are not positive, e.g. terms an
/// ablation does not train, are clamped to the plot's floor), legend upper right; one figure
/// for every training run of vloc.
pub fn loss_chart(path: &Path, title: &str, y_desc: &str, curves: &[Curve<'_>], mark: Option<Mark>) -> Result<(), PlotError> {
    render_png(path, (1000, 620), |root| {
        let positive = curves.iter().flat_map(|c| c.values.iter().copied()).filter(|v| v.is_finite() && *v > 0.0);
        let lo = positive.clone().fold(f64::INFINITY, f64::min);
        let hi = positive.fold(0.0, f64::max);
        let (lo, hi) = if lo.is_finite() && hi > 0.0 { (lo / 1.5, hi * 1.5) } else { (1e-3, 10.0) };
        let epochs = curves.iter().map(|c| c.values.len()).max().unwrap_or(0).max(2) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(1f64..epochs, (lo..hi).log_scale())
            .map_err(|e| e.to_string())?;
        chart.configure_mesh().x_desc("epoch").y_desc(y_desc).label_style(("sans-serif", 14)).draw().map_err(|e| e.to_string())?;
        for c in curves {
            let pts: Vec<(f64, f64)> = c.values.iter().enumerate().map(|(e, v)| ((e + 1) as f64, v.max(lo))).collect();
            let color = c.color;
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(c.width)))
                .map_err(|e| e.to_string())?
                .label(c.name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3)));
        }
        if let Some(m) = mark {
            chart
                .draw_series([Circle::new((m.epoch as f64, m.value.max(lo)), 6, BLACK.stroke_width(2))])
                .map_err(|e| e.to_string())?
                .label(m.label)
                .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| e.to_string())?;
        Ok(())
    })
}
