//! `vloc train vgm`: VGM trained by imitation on a Freedoom export's offline data (the IG-Net
//! embedding cache beside the data is shared), the checkpoint of the lowest validation loss, and
//! `<stem>.losses.csv` / `<stem>.losses.png` beside it.

use crate::vgm::{self, VgmConfig, VgmTrainConfig};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct TrainVgmArgs {
    /// Freedoom export directory (vloc doom export) with offline/trajectories.csv.
    #[arg(long)]
    data: PathBuf,
    /// Checkpoint to write, e.g. models/vgm-freedoom2-map01.safetensors.
    #[arg(long)]
    out: PathBuf,
    /// Node creation threshold (cosine similarity; VGM's default 0.75, IG-Net's tuned 0.85).
    #[arg(long, default_value_t = VgmConfig::DEFAULT_TH)]
    th: f32,
    /// Maximum epochs (A.2: 250); the kept weights are those of the lowest validation loss.
    #[arg(long, default_value_t = 250)]
    epochs: usize,
    /// Trajectories per batch (A.2: 4).
    #[arg(long, default_value_t = 4)]
    batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Fraction of the trajectories held out for validation.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Stop when this many epochs in a row have not lowered the validation loss (default: run
    /// all --epochs). The checkpoint keeps the best epoch either way.
    #[arg(long)]
    patience: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Model width (VGM: 512).
    #[arg(long, default_value_t = VgmConfig::DEFAULT_WIDTH)]
    width: usize,
    /// Attention heads (must divide the width).
    #[arg(long, default_value_t = 4)]
    heads: usize,
    /// Frozen image encoder.
    #[arg(long, default_value = crate::features::DEFAULT_MODEL)]
    encoder: String,
    /// Encoder weights (default: the manifest's file under models/).
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
}

/// Writes the checkpoint whenever an epoch beats the best validation loss, and the loss curves
/// every few epochs, so a run stopped early leaves its best weights so far.
struct Log {
    pb: indicatif::ProgressBar,
    out: PathBuf,
    csv: PathBuf,
    png: PathBuf,
    title: String,
    encoder_sha256: String,
}

impl vgm::train::VgmHooks for Log {
    fn start(&mut self, total: usize) {
        self.pb.set_length(total as u64);
    }
    fn step(&mut self) {
        self.pb.inc(1);
    }
    fn epoch(&mut self, e: usize, l: &vgm::train::EpochLoss, best: bool, view: &vgm::TrainedVgm) -> Result<(), vgm::VgmError> {
        self.pb.set_message(format!("epoch {} train {:.4} val {:.4} (acc {:.3}, best epoch {})", e + 1, l.train, l.validation, l.validation_accuracy, view.record.best_epoch));
        self.pb.println(format!("epoch {}: train {:.4} validation {:.4} accuracy {:.3}{}", e + 1, l.train, l.validation, l.validation_accuracy, if best { " (best)" } else { "" }));
        if best {
            let mut rec = view.record.clone();
            rec.encoder_sha256 = Some(self.encoder_sha256.clone());
            vgm::train::save_checkpoint(&self.out, &view.varmap, &view.model.config, &rec, &view.preload, &view.preload_poses)?;
        }
        if (e + 1) % 5 == 0 {
            vgm::report::write_losses_csv(&self.csv, &view.record.history)?;
            vgm::report::plot_losses(&self.png, &view.record.history, view.record.best_epoch, &self.title)?;
        }
        Ok(())
    }
}

pub fn run_train(a: TrainVgmArgs) -> anyhow::Result<()> {
    let bad = |m: String| -> anyhow::Error { super::BadInput(m).into() };
    if a.epochs == 0 || a.batch == 0 || a.patience == Some(0) {
        return Err(bad("--epochs, --batch and --patience must be positive".into()));
    }
    if !(a.lr > 0.0 && a.lr.is_finite()) || !(a.val_fraction > 0.0 && a.val_fraction < 1.0) {
        return Err(bad(format!("--lr {} must be positive and --val-fraction {} in (0, 1)", a.lr, a.val_fraction)));
    }
    if !(a.th.is_finite() && (-1.0..=1.0).contains(&a.th)) {
        return Err(bad(format!("--th {}: expected a cosine similarity in [-1, 1]", a.th)));
    }
    if a.out.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(bad(format!("--out {}: expected a .safetensors path", a.out.display())));
    }
    let probe = VgmConfig { width: a.width, heads: a.heads, ..VgmConfig::vloc_default("check", 1, a.th) };
    probe.validate().map_err(|m| bad(format!("--width {} --heads {}: {m}", a.width, a.heads)))?;
    let (enc, data, emb) = super::train::embedded_export(&a.data, &a.encoder, a.encoder_weights.as_deref())?;
    let model_cfg = VgmConfig { width: a.width, heads: a.heads, ..VgmConfig::vloc_default(enc.name(), emb.dim(), a.th) };
    let cfg = VgmTrainConfig { epochs: a.epochs, batch_size: a.batch, lr: a.lr, seed: a.seed, val_fraction: a.val_fraction, patience: a.patience };
    let counts = vgm::train::node_counts(&data, a.th, model_cfg.max_nodes);
    let steps: usize = data.trajectories.iter().map(|t| t.actions.len()).sum();
    eprintln!(
        "th {}: {:.1} nodes per trajectory on average (max {}) for {:.1} steps",
        a.th,
        counts.iter().sum::<usize>() as f64 / counts.len().max(1) as f64,
        counts.iter().max().unwrap_or(&0),
        steps as f64 / data.trajectories.len() as f64
    );
    let (csv, png) = crate::ignet::report::loss_paths(&a.out);
    let title = format!("VGM losses: {} (th {})", a.data.display(), a.th);
    let pb = crate::util::progress(0, "vgm");
    let mut log = Log { pb, out: a.out.clone(), csv: csv.clone(), png: png.clone(), title: title.clone(), encoder_sha256: enc.weights_sha256().to_string() };
    let t1 = Instant::now();
    // The run's state goes to `<out>.resume` after every epoch; the same command continues an
    // interrupted run from it.
    let resume = crate::ignet::train::resume_path(&a.out);
    let mut trained = vgm::train_resumable(&data, &model_cfg, &cfg, &mut log, Some(&resume))?;
    log.pb.finish_and_clear();
    let secs = t1.elapsed().as_secs_f64();
    trained.record.encoder_sha256 = Some(enc.weights_sha256().to_string());
    trained.save(&a.out)?;
    vgm::report::write_losses_csv(&csv, &trained.record.history)?;
    vgm::report::plot_losses(&png, &trained.record.history, trained.record.best_epoch, &title)?;
    let r = &trained.record;
    let best = r.history[r.best_epoch - 1];
    if r.history.len() < a.epochs {
        println!("stopped after epoch {}: no lower validation loss in the last {} epochs", r.history.len(), a.patience.unwrap_or(0));
    }
    println!(
        "trained {} epochs in {:.1} s; kept epoch {} (validation loss {:.4}, accuracy {:.3}; train {:.4}); pre-load trajectory {} ({} nodes)",
        r.history.len(),
        secs,
        r.best_epoch,
        best.validation,
        best.validation_accuracy,
        best.train,
        r.preload_trajectory,
        r.max_nodes_seen
    );
    println!("wrote {}, {}, {}", a.out.display(), csv.display(), png.display());
    Ok(())
}
