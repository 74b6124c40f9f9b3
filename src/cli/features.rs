//! `vloc features embed` and `vloc models list`.

use crate::features::{self, FeatureExtractor};
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum FeaturesCmd {
    /// Embed images with a feature extractor and print the descriptors.
    Embed {
        /// Model name: efficientnet-lite0 (default), vgg16, mae-vit-b16.
        #[arg(long, default_value = features::DEFAULT_MODEL)]
        model: String,
        /// Weights file (.safetensors or zip .pth); default: the manifest's file under models/.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// VGG16 only: output pool5 GeM with this p (512-d) instead of fc7 (4096-d).
        #[arg(long)]
        gem: Option<f32>,
        /// MAE only: descriptor = mean of patch tokens instead of the CLS token.
        #[arg(long)]
        mean_patch: bool,
        /// Print one JSON object per image: {"image", "model", "dim", "descriptor"}.
        #[arg(long)]
        json: bool,
        /// Image files.
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum ModelsCmd {
    /// List the models: name, dim, and whether their weights are present (or the command that makes them).
    List {
        #[arg(long)]
        json: bool,
    },
}

pub fn run(c: FeaturesCmd) -> anyhow::Result<()> {
    match c {
        FeaturesCmd::Embed { model, weights, gem, mean_patch, json, images } => {
            let opts = features::Options {
                vgg_output: match gem {
                    Some(p) => features::vgg16::Output::Pool5Gem { p },
                    None => features::vgg16::Output::Fc7,
                },
                mae_pool: if mean_patch { features::mae::Pool::MeanPatch } else { features::mae::Pool::Cls },
                batch: 0,
            };
            let ex = features::load_with(&model, weights.as_deref(), &opts)?;
            let imgs = images.iter().map(|p| features::read_image(p)).collect::<Result<Vec<_>, _>>()?;
            let pb = crate::util::progress(imgs.len() as u64, "embed");
            let mut descs = Vec::with_capacity(imgs.len());
            for chunk in imgs.chunks(8) {
                descs.extend(ex.embed(chunk)?);
                pb.inc(chunk.len() as u64);
            }
            pb.finish_and_clear();
            print_descriptors(ex.as_ref(), &images, &descs, json)
        }
    }
}

fn print_descriptors(ex: &dyn FeatureExtractor, images: &[PathBuf], descs: &[Vec<f32>], json: bool) -> anyhow::Result<()> {
    for (img, d) in images.iter().zip(descs) {
        if json {
            // A struct (not json!) keeps the documented key order: image, model, dim, descriptor.
            #[derive(serde::Serialize)]
            struct Line<'a> {
                image: String,
                model: &'a str,
                dim: usize,
                descriptor: &'a [f32],
            }
            let line = Line { image: img.display().to_string(), model: ex.name(), dim: ex.dim(), descriptor: d };
            println!("{}", serde_json::to_string(&line)?);
        } else {
            let head: Vec<String> = d.iter().take(6).map(|v| format!("{v:+.4}")).collect();
            println!("{}\t{}\t{}-d\t[{} ...]", img.display(), ex.name(), ex.dim(), head.join(", "));
        }
    }
    if !json {
        eprintln!("weights sha256 {}; preprocessing: {}", ex.weights_sha256(), ex.preprocessing());
    }
    Ok(())
}

pub fn run_models(c: ModelsCmd) -> anyhow::Result<()> {
    match c {
        ModelsCmd::List { json } => {
            let st = features::models_status()?;
            if json {
                println!("{}", serde_json::to_string_pretty(&st)?);
                return Ok(());
            }
            for m in st {
                let state = if m.present { format!("present ({})", m.path) } else { format!("missing: {}", m.entry.make) };
                let default = if m.entry.name == features::DEFAULT_MODEL { " (default)" } else { "" };
                println!("{}{default}\t{}-d\t{}\t{state}", m.entry.name, m.entry.dim, m.entry.licence);
            }
            Ok(())
        }
    }
}
