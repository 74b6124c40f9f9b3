//! `vloc bench ...`: speed benchmarks that print their figures.

use crate::features::bench::{self, BenchConfig};
use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Loopback load test of POST /localize at several client counts, beside the bare forward pass.
    Serve {
        #[arg(long, default_value = crate::server::DEFAULT_INDEX)]
        index: std::path::PathBuf,
        /// Posed-image set whose images are sent (the first 32).
        #[arg(long, default_value = "data/freedoom2-map01/grid")]
        queries: std::path::PathBuf,
        /// Comma-separated concurrent client counts.
        #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
        clients: Vec<usize>,
        /// Requests per level.
        #[arg(long, default_value_t = 200)]
        requests: usize,
        /// Time limit per level, seconds.
        #[arg(long, default_value_t = 120)]
        seconds: u64,
        #[arg(long)]
        json: bool,
    },
    /// HNSW vs exact search latency/recall, exact scan vs memory bandwidth, build cost.
    Index(super::bench_index::BenchIndexArgs),
    /// IG-Net training step: ms per phase (batch, forward, backward, optimizer) at batch 16.
    Ignet(super::bench_ignet::BenchIgnetArgs),
    /// Planner: cold Dijkstra at 10k/100k/1M states, goal trees, re-plans through a cached tree.
    Plan(super::bench_plan::BenchPlanArgs),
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
        BenchCmd::Serve { index, queries, clients, requests, seconds, json } => bench_serve(index, queries, clients, requests, seconds, json),
        BenchCmd::Index(a) => super::bench_index::run(a),
        BenchCmd::Plan(a) => super::bench_plan::run(a),
        BenchCmd::Ignet(a) => super::bench_ignet::run(a),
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

fn bench_serve(index: std::path::PathBuf, queries: std::path::PathBuf, clients: Vec<usize>, requests: usize, seconds: u64, json: bool) -> anyhow::Result<()> {
    let set = crate::dataset::PosedImageSet::load(&queries)?;
    let images: Vec<Vec<u8>> = set
        .entries
        .iter()
        .take(32)
        .map(|e| std::fs::read(set.image_path(e)).map_err(|err| anyhow::anyhow!("{}: {err}", set.image_path(e).display())))
        .collect::<Result<_, _>>()?;
    let cfg = crate::server::ServeConfig { index, map: None, ..Default::default() };
    let state = crate::server::AppState::load(cfg)?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let rep = rt.block_on(crate::server::bench::run(state, images, &clients, requests, std::time::Duration::from_secs(seconds)))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
        return Ok(());
    }
    println!("bare forward pass (1 image): {:.1} ms", rep.forward_ms);
    println!("{:>7} {:>8} {:>6} {:>9} {:>9} {:>9} {:>12} {:>11}", "clients", "requests", "errors", "p50 ms", "p99 ms", "req/s", "p50/forward", "RSS MiB");
    for r in &rep.rows {
        println!(
            "{:>7} {:>8} {:>6} {:>9.1} {:>9.1} {:>9.2} {:>12.2} {:>5.0}->{:<5.0}",
            r.clients, r.requests, r.errors, r.p50_ms, r.p99_ms, r.throughput_rps, r.p50_ms / rep.forward_ms, r.rss_before_mib, r.rss_after_mib
        );
    }
    Ok(())
}
