//! `vloc train ignet`: offline IG-Net training on a Freedoom export (embeddings cached beside
//! the data), the checkpoint plus `<stem>.losses.csv` / `<stem>.losses.png` beside it; `vloc
//! train vgm` on the same data and cache (`cli::vgm`). The RL agents' `vloc train a2c` /
//! `a2c-multi` are in `cli::rl`.

use crate::ignet::{self, targets::NavDistance, Ablation, IgNetConfig, TrainConfig};
use clap::{Args, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::time::Instant;

/// Epochs between the checkpoint snapshots of a running training.
const SNAPSHOT_EVERY: usize = 5;

#[derive(Debug, Subcommand)]
pub enum TrainCmd {
    /// Train IG-Net (paper A.1: Adam, lr 5e-5, batch 16, 100 epochs, p_pos 0.4, all weights 1).
    Ignet(TrainIgnetArgs),
    /// Train VGM (IG-Net A.2: imitation of the expert trajectories, lr 1e-4, batch 4
    /// trajectories, at most 250 epochs, the checkpoint of the lowest validation loss).
    Vgm(super::vgm::TrainVgmArgs),
    /// Train A2C (Rosano et al. sec. 4.2): one model per target state, 512-128 ReLU, 50000
    /// episodes or until optimal from every start.
    A2c(super::rl::TrainRlArgs),
    /// Train Zhu et al.'s multi-target model (4-state history, siamese target branch) with
    /// synchronous batched actors: A2C-multi.
    #[command(name = "a2c-multi")]
    A2cMulti(super::rl::TrainRlArgs),
    /// Not available under this name: the multi-target model is trained synchronously (a2c-multi).
    #[command(hide = true)]
    A3c(super::rl::TrainRlArgs),
}

/// Eq. (5): path length (sum of step lengths, default) or the printed sum of squared lengths.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Eq5 {
    Length,
    Printed,
}

#[derive(Debug, Args)]
pub struct TrainIgnetArgs {
    /// Freedoom export directory (vloc doom export) with offline/trajectories.csv and offline/positions/.
    #[arg(long)]
    data: PathBuf,
    /// Checkpoint to write, e.g. models/ignet-freedoom2-map01.safetensors.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 100)]
    epochs: usize,
    /// Table 4 row: none (IG-Net), aux (no auxiliary losses), position, path-dist.
    #[arg(long, value_enum, default_value_t = Ablation::None)]
    ablate: Ablation,
    /// Table 3: std of Gaussian noise on the normalised position targets.
    #[arg(long, default_value_t = 0.0)]
    pos_noise: f64,
    #[arg(long, value_enum, default_value_t = Eq5::Length)]
    eq5: Eq5,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frozen image encoder (efficientnet-lite0, mae-vit-b16, vgg16).
    #[arg(long, default_value = crate::features::DEFAULT_MODEL)]
    encoder: String,
    /// Encoder weights (default: the manifest's file under models/).
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 5e-5)]
    lr: f64,
    /// Only embed the dataset into the cache (DIR/cache/) and stop.
    #[arg(long)]
    cache_only: bool,
    #[command(flatten)]
    size: ModelSizeArgs,
}

/// The fusion transformer's size (the paper gives none; recorded in the checkpoint).
#[derive(Debug, Clone, Args)]
pub struct ModelSizeArgs {
    /// Token width.
    #[arg(long, default_value_t = IgNetConfig::DEFAULT_WIDTH)]
    pub width: usize,
    /// Transformer blocks.
    #[arg(long, default_value_t = IgNetConfig::DEFAULT_DEPTH)]
    pub depth: usize,
    /// Attention heads (must divide the width).
    #[arg(long, default_value_t = IgNetConfig::DEFAULT_HEADS)]
    pub heads: usize,
    /// MLP hidden size / width.
    #[arg(long, default_value_t = IgNetConfig::DEFAULT_MLP_RATIO)]
    pub mlp_ratio: usize,
}

impl ModelSizeArgs {
    pub fn config(&self, encoder: &str, embed_dim: usize) -> anyhow::Result<IgNetConfig> {
        if self.width == 0 || self.depth == 0 || self.heads == 0 || self.mlp_ratio == 0 || self.width % self.heads != 0 {
            return Err(super::BadInput(format!(
                "--width {} --depth {} --heads {} --mlp-ratio {}: all positive, the width a multiple of the heads",
                self.width, self.depth, self.heads, self.mlp_ratio
            ))
            .into());
        }
        Ok(IgNetConfig { width: self.width, depth: self.depth, heads: self.heads, mlp_ratio: self.mlp_ratio, ..IgNetConfig::vloc_default(encoder, embed_dim) })
    }
}

pub fn run(c: TrainCmd) -> anyhow::Result<()> {
    match c {
        TrainCmd::Ignet(a) => run_ignet(a),
        TrainCmd::Vgm(a) => super::vgm::run_train(a),
        TrainCmd::A2c(a) => super::rl::run_a2c(a),
        TrainCmd::A2cMulti(a) => super::rl::run_multi(a),
        TrainCmd::A3c(_) => Err(super::BadInput(
            "vloc trains Zhu et al.'s multi-target model with synchronous actors, not asynchronous workers, so it is named A2C-multi: `vloc train a2c-multi` (README: the RL rows)".into(),
        )
        .into()),
    }
}

fn run_ignet(a: TrainIgnetArgs) -> anyhow::Result<()> {
    let bad = |m: String| -> anyhow::Error { super::BadInput(m).into() };
    if a.epochs == 0 || a.batch == 0 {
        return Err(bad("--epochs and --batch must be positive".into()));
    }
    if !(a.lr > 0.0 && a.lr.is_finite()) || !(a.pos_noise >= 0.0 && a.pos_noise.is_finite()) {
        return Err(bad(format!("--lr {} must be positive and --pos-noise {} non-negative", a.lr, a.pos_noise)));
    }
    if a.out.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(bad(format!("--out {}: expected a .safetensors path", a.out.display())));
    }
    a.size.config("check", 1)?;
    let (enc, data, emb) = embedded_export(&a.data, &a.encoder, a.encoder_weights.as_deref())?;
    if a.cache_only {
        return Ok(());
    }
    let cfg = TrainConfig {
        epochs: a.epochs,
        batch_size: a.batch,
        lr: a.lr,
        seed: a.seed,
        ablation: a.ablate,
        pos_noise: a.pos_noise,
        nav_distance: match a.eq5 {
            Eq5::Length => NavDistance::PathLength,
            Eq5::Printed => NavDistance::AsPrinted,
        },
        ..TrainConfig::paper()
    };
    let model_cfg = a.size.config(enc.name(), emb.dim())?;
    let steps = ignet::train::steps_per_epoch(&data, cfg.batch_size);
    let t1 = Instant::now();
    let (csv_path, png_path) = ignet::report::loss_paths(&a.out);
    let title = format!("IG-Net losses: {} (ablate {:?})", a.data.display(), a.ablate);
    let mut log = ignet::report::TrainLog::new(&a.out, &title, enc.weights_sha256(), SNAPSHOT_EVERY);
    // Resumable: the run's state after every epoch goes to `<out>.resume`; the same command
    // after an interruption continues from it (same weights as a run never stopped).
    let resume = ignet::train::resume_path(&a.out);
    let mut trained = ignet::train::train_resumable(&data, &model_cfg, &cfg, &mut log, Some(&resume))?;
    log.finish();
    let secs = t1.elapsed().as_secs_f64();
    trained.encoder_sha256 = Some(enc.weights_sha256().to_string());
    trained.save(&a.out)?;
    ignet::report::write_losses_csv(&csv_path, &trained.history)?;
    ignet::report::plot_losses(&png_path, &trained.history, &title)?;
    let last = trained.history.last().copied().unwrap_or_default();
    // A resumed run times only the epochs it ran itself.
    let here = if log.ran < cfg.epochs { format!(", the last {} of them in this run", log.ran) } else { String::new() };
    println!(
        "trained {} epochs x {} steps (batch {}){here} in {:.1} s ({:.2} ms/step); final total {:.4} action {:.4}",
        cfg.epochs,
        steps,
        cfg.batch_size,
        secs,
        secs * 1e3 / (steps * log.ran.max(1)) as f64,
        last.total,
        last.action
    );
    println!("wrote {}, {}, {}", a.out.display(), csv_path.display(), png_path.display());
    Ok(())
}

/// An export's offline data and its embeddings under the encoder (read from the embedding cache,
/// or computed and cached), with a line saying which: what every offline training starts from.
pub(super) fn embedded_export(
    data: &std::path::Path,
    encoder: &str,
    weights: Option<&std::path::Path>,
) -> anyhow::Result<(Box<dyn crate::features::FeatureExtractor>, ignet::train::TrainData, ignet::cache::Embeddings)> {
    let t0 = Instant::now();
    let enc = crate::features::load(encoder, weights)?;
    let (d, emb) = ignet::data::load_export(data, enc.as_ref(), true)?;
    eprintln!(
        "{} images embedded by {} ({}-d) {} {} in {:.1} s; {} trajectories, {} posed images",
        emb.key.images.len(),
        enc.name(),
        emb.dim(),
        if emb.from_cache { "read from" } else { "and cached in" },
        emb.path.display(),
        t0.elapsed().as_secs_f64(),
        d.trajectories.len(),
        d.positions.len()
    );
    Ok((enc, d, emb))
}
