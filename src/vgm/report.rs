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
    use plotters::style::{Color, RGBColor};
    let curve = |name, color: RGBColor, f: fn(&EpochLoss) -> f64| crate::plot::Curve { name, color: color.to_rgba(), width: 2, values: history.iter().map(f).collect() };
    let curves = [curve("train", RGBColor(31, 119, 180), |r| r.train), curve("validation", RGBColor(214, 39, 40), |r| r.validation)];
    let mark = history.get(best_epoch.wrapping_sub(1)).map(|b| crate::plot::Mark { epoch: best_epoch, value: b.validation, label: format!("kept: epoch {best_epoch}") });
    crate::plot::loss_chart(path, title, "mean cross-entropy", &curves, mark).map_err(|e| VgmError::Checkpoint { path: e.path, message: e.message })
}
