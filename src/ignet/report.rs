//! Loss curves beside a checkpoint: `<stem>.losses.csv` (one row per epoch, the mean of each
//! term over the epoch) and `<stem>.losses.png` (one line per term, log-scale y), both written
//! atomically. The checkpoint's stem prefixes them because several checkpoints share `models/`
//! (IG-Net and its ablations): plain `losses.csv` files would overwrite each other.

use super::IgNetError;
use std::path::{Path, PathBuf};

use super::losses::LossRow;

pub const LOSSES_HEADER: &str = "epoch,total,action,relative,absolute,distance,local_path,global_path";
const TERMS: [&str; 7] = LossRow::NAMES;
/// The font the plot's text is drawn with (read at run time: Debian's `fonts-dejavu-core`).
pub use crate::plot::DEFAULT_FONT as FONT;

/// The training run's report as it goes ([`super::train::TrainHooks`]): a progress bar with an
/// ETA (a line per epoch instead when there is no terminal), and every `snapshot_every` epochs
/// a checkpoint with its losses.csv and losses.png (atomic; the checkpoint's config says how
/// many epochs it holds), so a run stopped early leaves its last complete epochs usable.
pub struct TrainLog {
    pb: indicatif::ProgressBar,
    checkpoint: PathBuf,
    csv: PathBuf,
    png: PathBuf,
    title: String,
    encoder_sha256: String,
    snapshot_every: usize,
    epochs: usize,
    /// Epochs this process ran (fewer than the run's when it resumed an interrupted one).
    pub ran: usize,
}

impl TrainLog {
    pub fn new(checkpoint: &Path, title: &str, encoder_sha256: &str, snapshot_every: usize) -> Self {
        let (csv, png) = loss_paths(checkpoint);
        let pb = indicatif::ProgressBar::new(0);
        pb.set_style(
            indicatif::ProgressStyle::with_template("{msg} [{bar:30}] step {pos}/{len} ({per_sec}, ETA {eta}) {elapsed_precise}")
                .expect("static template")
                .progress_chars("=> "),
        );
        TrainLog { pb, checkpoint: checkpoint.to_path_buf(), csv, png, title: title.into(), encoder_sha256: encoder_sha256.into(), snapshot_every, epochs: 0, ran: 0 }
    }

    pub fn finish(&self) {
        self.pb.finish_and_clear();
    }
}

impl super::train::TrainHooks for TrainLog {
    fn start(&mut self, total_steps: usize) {
        self.pb.set_length(total_steps as u64);
    }

    fn step(&mut self) {
        self.pb.inc(1);
    }

    fn epoch(&mut self, e: usize, m: &LossRow, view: &super::train::EpochView) -> Result<(), IgNetError> {
        self.epochs = view.train.epochs;
        self.ran += 1;
        let epochs = self.epochs;
        self.pb.set_message(format!("epoch {}/{epochs} loss {:.4} (action {:.4})", (e + 2).min(epochs), m.total, m.action));
        let line = format!(
            "epoch {:3}: total {:.4} action {:.4} relative {:.4} absolute {:.4} distance {:.4} local {:.4} global {:.4}",
            e + 1,
            m.total,
            m.action,
            m.relative,
            m.absolute,
            m.distance,
            m.local_path,
            m.global_path
        );
        // Without a terminal (a background run) the bar is hidden: print the line instead.
        if self.pb.is_hidden() {
            eprintln!("{line}");
        } else {
            self.pb.println(line);
        }
        if self.snapshot_every > 0 && (e + 1) % self.snapshot_every == 0 && e + 1 < epochs {
            let done = super::train::TrainConfig { epochs: e + 1, ..view.train.clone() };
            super::train::save_checkpoint(&self.checkpoint, view.varmap, view.config, view.normalizer, &done, Some(&self.encoder_sha256))?;
            write_losses_csv(&self.csv, view.history)?;
            plot_losses(&self.png, view.history, &self.title)?;
        }
        Ok(())
    }
}

/// `<stem>.losses.csv` and `<stem>.losses.png` beside the checkpoint `<dir>/<stem>.safetensors`.
pub fn loss_paths(checkpoint: &Path) -> (PathBuf, PathBuf) {
    let dir = checkpoint.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let stem = checkpoint.file_stem().and_then(|s| s.to_str()).unwrap_or("ignet");
    (dir.join(format!("{stem}.losses.csv")), dir.join(format!("{stem}.losses.png")))
}

/// The CSV text of a loss history (epochs numbered from 1).
pub fn losses_csv(history: &[LossRow]) -> String {
    let mut s = String::from(LOSSES_HEADER);
    s.push('\n');
    for (e, row) in history.iter().enumerate() {
        s.push_str(&(e + 1).to_string());
        for v in row.values() {
            s.push(',');
            s.push_str(&format!("{v:.6}"));
        }
        s.push('\n');
    }
    s
}

pub fn write_losses_csv(path: &Path, history: &[LossRow]) -> Result<(), IgNetError> {
    crate::util::write_atomic(path, losses_csv(history).as_bytes())
        .map_err(|e| IgNetError::Checkpoint { path: path.display().to_string(), message: format!("cannot write: {e}") })
}

/// Draw the loss curves (log y; non-positive values, e.g. terms an ablation does not train on
/// position-only epochs, are clamped to the plot's floor) and write the PNG atomically.
pub fn plot_losses(path: &Path, history: &[LossRow], title: &str) -> Result<(), IgNetError> {
    use plotters::style::{Color, Palette, Palette99};
    let curves: Vec<crate::plot::Curve<'_>> = TERMS
        .iter()
        .enumerate()
        .map(|(k, name)| crate::plot::Curve { name, color: Palette99::pick(k).to_rgba(), width: if k == 0 { 3 } else { 2 }, values: history.iter().map(|r| r.values()[k]).collect() })
        .collect();
    crate::plot::loss_chart(path, title, "mean loss per epoch", &curves, None).map_err(|e| IgNetError::Checkpoint { path: e.path, message: e.message })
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
        let s = losses_csv(&[LossRow::from_values([1.0, 0.5, 0.1, 0.1, 0.1, 0.1, 0.1]), LossRow::from_values([0.9; 7])]);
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
        let h: Vec<LossRow> = (0..5).map(|e| LossRow::from_values([10.0 / (e + 1) as f64, 1.0, 0.5, 0.2, 0.0, 2.0, 3.0])).collect();
        plot_losses(&p, &h, "test").unwrap();
        let img = image::open(&p).unwrap();
        assert_eq!((img.width(), img.height()), (1000, 620));
    }
}
