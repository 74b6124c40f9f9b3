//! Loss curves beside a VGM checkpoint: `<stem>.losses.csv` (`epoch,train,validation,
//! validation_accuracy`) and `<stem>.losses.png` (training and validation loss per epoch, the
//! kept epoch marked), both written atomically.

use super::train::EpochLoss;
use super::VgmError;
use std::path::Path;

pub const LOSSES_HEADER: &str = "epoch,train,validation,validation_accuracy";

pub fn losses_csv(history: &[EpochLoss]) -> String {
    let mut s = String::from(LOSSES_HEADER);
    s.push('\n');
    for (e, r) in history.iter().enumerate() {
        s.push_str(&format!("{},{:.6},{:.6},{:.6}\n", e + 1, r.train, r.validation, r.validation_accuracy));
    }
    s
}

pub fn write_losses_csv(path: &Path, history: &[EpochLoss]) -> Result<(), VgmError> {
    crate::util::write_atomic(path, losses_csv(history).as_bytes()).map_err(|e| VgmError::Checkpoint { path: path.display().to_string(), message: format!("cannot write: {e}") })
}

/// Training and validation loss per epoch (log y), the kept (lowest-validation) epoch marked.
pub fn plot_losses(path: &Path, history: &[EpochLoss], best_epoch: usize, title: &str) -> Result<(), VgmError> {
    use plotters::prelude::*;
    crate::plot::render_png(path, (1000, 620), |root| {
        let vals = history.iter().flat_map(|r| [r.train, r.validation]).filter(|v| v.is_finite() && *v > 0.0);
        let lo = vals.clone().fold(f64::INFINITY, f64::min);
        let hi = vals.fold(0.0, f64::max);
        let (lo, hi) = if lo.is_finite() && hi > 0.0 { (lo / 1.3, hi * 1.3) } else { (1e-2, 10.0) };
        let epochs = history.len().max(2) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(1f64..epochs, (lo..hi).log_scale())
            .map_err(|e| e.to_string())?;
        chart.configure_mesh().x_desc("epoch").y_desc("mean cross-entropy").label_style(("sans-serif", 14)).draw().map_err(|e| e.to_string())?;
        let series: [(&str, RGBColor, fn(&EpochLoss) -> f64); 2] = [("train", RGBColor(31, 119, 180), |r| r.train), ("validation", RGBColor(214, 39, 40), |r| r.validation)];
        for (name, color, f) in series {
            let pts: Vec<(f64, f64)> = history.iter().enumerate().map(|(e, r)| ((e + 1) as f64, f(r).max(lo))).collect();
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                .map_err(|e| e.to_string())?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3)));
        }
        if let Some(b) = history.get(best_epoch.wrapping_sub(1)) {
            chart
                .draw_series([Circle::new((best_epoch as f64, b.validation.max(lo)), 6, BLACK.stroke_width(2))])
                .map_err(|e| e.to_string())?
                .label(format!("kept: epoch {best_epoch}"))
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
    .map_err(|e| VgmError::Checkpoint { path: e.path, message: e.message })
}
