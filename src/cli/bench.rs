//! `vloc bench ...`: speed benchmarks that print their figures.

use crate::features::bench::{self, BenchConfig};
use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// HNSW vs exact search latency/recall, exact scan vs memory bandwidth, build cost.
    Index(super::bench_index::BenchIndexArgs),
    /// Feature extractors at 224x224: images/s, ms/image, GFLOP/s at each batch size, next to
    /// onnxruntime (the venv's python) on the same machine in the same run.
    Features {
        /// Comma-separated model names (default: all).
        #[arg(long, value_delimiter = ',')]
        models: Option<Vec<String>>,
        /// Comma-separated batch sizes.
        #[arg(long, value_delimiter = ',', default_value = "1,8")]
        batch: Vec<usize>,
        /// Timed passes per measurement (median reported).
        #[arg(long, default_value_t = 3)]
        iters: usize,
        /// Skip the onnxruntime reference.
        #[arg(long)]
        no_reference: bool,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(c: BenchCmd) -> anyhow::Result<()> {
    match c {
        BenchCmd::Index(a) => super::bench_index::run(a),
        BenchCmd::Features { models, batch, iters, no_reference, json } => {
            let mut cfg = BenchConfig::default();
            if let Some(m) = models {
                cfg.models = m;
            }
            cfg.batches = batch;
            cfg.iters = iters;
            if no_reference {
                cfg.python = None;
            }
            let rows = bench::run(&cfg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
                return Ok(());
            }
            println!("threads: {} (rayon; onnxruntime intra-op the same)", rayon::current_num_threads());
            println!(
                "{:<19} {:>5} {:>7} {:>10} {:>9} {:>8} {:>10} {:>9} {:>7}",
                "model", "batch", "weights", "ms/img", "img/s", "GFLOP/s", "ort ms/img", "ort GF/s", "ratio"
            );
            for r in rows {
                let opt = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |v| format!("{v:.p$}"));
                println!(
                    "{:<19} {:>5} {:>7} {:>10.1} {:>9.2} {:>8.1} {:>10} {:>9} {:>7}",
                    r.model,
                    r.batch,
                    r.weights,
                    r.ms_per_image,
                    r.images_per_s,
                    r.gflop_per_s,
                    opt(r.ref_ms_per_image, 1),
                    opt(r.ref_gflop_per_s, 1),
                    opt(r.speed_ratio, 2)
                );
                if r.ref_ms_per_image.is_none() {
                    eprintln!("  {} reference: {}", r.model, r.reference);
                }
            }
            println!("ratio = vloc images/s / onnxruntime images/s (> 1: vloc faster)");
            Ok(())
        }
    }
}
