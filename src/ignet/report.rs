//! Loss curves beside a checkpoint: `<stem>.losses.csv` (one row per epoch, the mean of each
//! term over the epoch) and `<stem>.losses.png` (one line per term, log-scale y), both written
//! atomically. The checkpoint's stem prefixes them because several checkpoints share `models/`
//! (IG-Net and its ablations): plain `losses.csv` files would overwrite each other.

use super::IgNetError;
use std::path::{Path, PathBuf};

pub const LOSSES_HEADER: &str = "epoch,total,action,relative,absolute,distance,local_path,global_path";
const TERMS: [&str; 7] = ["total", "action", "relative", "absolute", "distance", "local_path", "global_path"];
/// The font the plot's text is drawn with (read at run time: Debian's `fonts-dejavu-core`).
pub use crate::plot::DEFAULT_FONT as FONT;

/// `<stem>.losses.csv` and `<stem>.losses.png` beside the checkpoint `<dir>/<stem>.safetensors`.
pub fn loss_paths(checkpoint: &Path) -> (PathBuf, PathBuf) {
    let dir = checkpoint.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let stem = checkpoint.file_stem().and_then(|s| s.to_str()).unwrap_or("ignet");
    (dir.join(format!("{stem}.losses.csv")), dir.join(format!("{stem}.losses.png")))
}

/// The CSV text of a loss history (epochs numbered from 1).
pub fn losses_csv(history: &[[f64; 7]]) -> String {
    let mut s = String::from(LOSSES_HEADER);
    s.push('\n');
    for (e, row) in history.iter().enumerate() {
        s.push_str(&(e + 1).to_string());
        for v in row {
            s.push(',');
            s.push_str(&format!("{v:.6}"));
        }
        s.push('\n');
    }
    s
}

pub fn write_losses_csv(path: &Path, history: &[[f64; 7]]) -> Result<(), IgNetError> {
    crate::util::write_atomic(path, losses_csv(history).as_bytes())
        .map_err(|e| IgNetError::Checkpoint { path: path.display().to_string(), message: format!("cannot write: {e}") })
}

/// Draw the loss curves (log y; non-positive values, e.g. terms an ablation does not train on
/// position-only epochs, are clamped to the plot's floor) and write the PNG atomically.
pub fn plot_losses(path: &Path, history: &[[f64; 7]], title: &str) -> Result<(), IgNetError> {
    use plotters::prelude::*;
    let bad = |message: String| IgNetError::Checkpoint { path: path.display().to_string(), message };
    crate::plot::render_png(path, (1000, 620), |root| {
        let positive = history.iter().flatten().copied().filter(|v| v.is_finite() && *v > 0.0);
        let lo = positive.clone().fold(f64::INFINITY, f64::min);
        let hi = positive.fold(0.0, f64::max);
        let (lo, hi) = if lo.is_finite() && hi > 0.0 { (lo / 1.5, hi * 1.5) } else { (1e-3, 1.0) };
        let epochs = history.len().max(2) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(1f64..epochs, (lo..hi).log_scale())
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc("mean loss per epoch")
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| e.to_string())?;
        for (k, name) in TERMS.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            let pts: Vec<(f64, f64)> = history.iter().enumerate().map(|(e, r)| ((e + 1) as f64, r[k].max(lo))).collect();
            let style = if k == 0 { color.stroke_width(3) } else { color.stroke_width(2) };
            chart
                .draw_series(LineSeries::new(pts, style))
                .map_err(|e| e.to_string())?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3)));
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
    .map_err(|e| bad(e.message))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_are_named_after_the_checkpoint() {
        let (c, p) = loss_paths(Path::new("models/ignet-x.safetensors"));
        assert_eq!(c, Path::new("models/ignet-x.losses.csv"));
        assert_eq!(p, Path::new("models/ignet-x.losses.png"));
    }

    #[test]
    fn csv_layout() {
        let s = losses_csv(&[[1.0, 0.5, 0.1, 0.1, 0.1, 0.1, 0.1], [0.9; 7]]);
        let lines: Vec<&str> = s.lines().collect();
        assert_eq!(lines[0], LOSSES_HEADER);
        assert_eq!(lines.len(), 3);
        assert!(lines[1].starts_with("1,1.000000,0.500000,"));
        assert_eq!(lines[2].split(',').count(), 8);
    }

    #[test]
    fn png_is_written() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("losses.png");
        let h: Vec<[f64; 7]> = (0..5).map(|e| [10.0 / (e + 1) as f64, 1.0, 0.5, 0.2, 0.0, 2.0, 3.0]).collect();
        plot_losses(&p, &h, "test").unwrap();
        let img = image::open(&p).unwrap();
        assert_eq!((img.width(), img.height()), (1000, 620));
    }
}
