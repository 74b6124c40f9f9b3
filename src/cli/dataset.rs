//! `vloc dataset ...`: validate posed-image sets, import COLMAP models.

use crate::dataset::{colmap, PosedImageSet};
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum DatasetCmd {
    /// Validate a posed-image set (poses.csv + images) and print its summary.
    Check {
        /// The dataset directory (holds poses.csv).
        dir: PathBuf,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Import a COLMAP text model (cameras.txt, images.txt) into a posed-image set.
    ImportColmap {
        /// Directory with cameras.txt and images.txt.
        sparse_dir: PathBuf,
        /// Directory the image names in images.txt are relative to.
        #[arg(long)]
        images: PathBuf,
        /// Output directory (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Which world axis of the reconstruction points up.
        #[arg(long, value_enum, default_value = "z", allow_hyphen_values = true)]
        up: colmap::UpAxis,
    },
}

pub fn run(c: DatasetCmd) -> anyhow::Result<()> {
    match c {
        DatasetCmd::Check { dir, json } => {
            let (_, rep) = PosedImageSet::check(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                let b = rep.bounds;
                println!("{}: {} posed images, OK", rep.root, rep.images);
                println!("  image sizes: {}..{} x {}..{}", rep.min_width, rep.max_width, rep.min_height, rep.max_height);
                println!(
                    "  positions: x {:.2}..{:.2} m, y {:.2}..{:.2} m, z {:.2}..{:.2} m",
                    b[0], b[3], b[1], b[4], b[2], b[5]
                );
            }
            Ok(())
        }
        DatasetCmd::ImportColmap { sparse_dir, images, out, up } => {
            let rep = colmap::import(&sparse_dir, &images, &out, up)?;
            println!(
                "imported {} images into {} ({} skipped: camera along the up axis)",
                rep.images, rep.out, rep.skipped_vertical
            );
            Ok(())
        }
    }
}
