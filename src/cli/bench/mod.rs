//! `vloc bench ...`: speed benchmarks that print their figures.

use crate::bench::features::{self as bench, BenchConfig};
use clap::Subcommand;

mod ignet;
mod index;
mod plan;
mod soak;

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
        /// Requests of a final soak at the highest client count, for the RSS check (0: none).
        #[arg(long, default_value_t = 1000)]
        soak_requests: usize,
        /// Extraction worker threads of the server under test.
        #[arg(long, default_value_t = 2)]
        embed_workers: usize,
        /// (bare forward, single request) pairs taken in turn for the single-client ratio (0: none).
        #[arg(long, default_value_t = 60)]
        pairs: usize,
        /// Load servers already running instead of an in-process one: `NAME=HOST:PORT` (or
        /// `HOST:PORT`), repeated, e.g. `--target direct=127.0.0.1:8081 --target
        /// balancer=127.0.0.1:8080`; each gets the same levels, printed side by side (no soak,
        /// no bare forward pass: the servers are not in this process).
        #[arg(long)]
        target: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Episode steps with the episodes in Redis next to the in-process store: p50/p99 per step,
    /// the store's share, memory per live episode (needs a running redis-server).
    Episodes {
        /// The Redis to compare with (a scratch one: the bench creates and deletes episodes).
        #[arg(long, default_value = "redis://127.0.0.1:6379")]
        redis: String,
        #[arg(long, default_value = crate::server::DEFAULT_INDEX)]
        index: std::path::PathBuf,
        #[arg(long, default_value = crate::server::DEFAULT_MAP)]
        map: std::path::PathBuf,
        /// The export whose grid images and transitions are the environment.
        #[arg(long, default_value = "data/freedoom2-map01")]
        export: std::path::PathBuf,
        /// Episodes driven in round-robin order.
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        /// Steps per episode.
        #[arg(long, default_value_t = 40)]
        steps: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// Mixed traffic (localize, plan, episodes) against a child `vloc serve` for a bounded time,
    /// with a fault every interval (bad inputs, a slow-client storm, a full episode table):
    /// answers by class, p50/p99 per route, server RSS; exits 1 on a 5xx outside the injected
    /// saturation, RSS growth of 5 % or more, or a fault answered otherwise than expected.
    Soak(soak::BenchSoakArgs),
    /// HNSW vs exact search latency/recall, exact scan vs memory bandwidth, build cost.
    Index(index::BenchIndexArgs),
    /// IG-Net training step: ms per phase (batch, forward, backward, optimizer) at batch 16.
    Ignet(ignet::BenchIgnetArgs),
    /// Planner: cold Dijkstra at 10k/100k/1M states, goal trees, re-plans through a cached tree.
    Plan(plan::BenchPlanArgs),
    /// Refine estimator: CPU ms per query (p50/p90, one thread) and accuracy of each configuration, same queries, one run.
    Refine(crate::bench::refine::BenchRefineArgs),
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
        BenchCmd::Serve { index, queries, clients, requests, seconds, soak_requests, pairs, embed_workers, target, json } => {
            let cfg = crate::bench::serve::LoadConfig { clients, requests, limit: std::time::Duration::from_secs(seconds), soak_requests, pairs };
            if !target.is_empty() {
                return bench_remote(&target, queries, &cfg, json);
            }
            bench_serve(index, queries, embed_workers, &cfg, json)
        }
        BenchCmd::Episodes { redis, index, map, export, episodes, steps, seed, json } => {
            let cfg = crate::bench::episodes::EpisodesBenchConfig { index, map, export, redis, episodes, steps, seed };
            crate::server::tune_process();
            let rep = crate::bench::episodes::run(&cfg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
                return Ok(());
            }
            println!("{} episodes x {} steps on a map of {} states (round-robin; every step a real localization-and-plan step)", cfg.episodes, cfg.steps, rep.map_states);
            println!(
                "{:>7} {:>6} {:>8} {:>8} {:>8} {:>10} {:>10} {:>10} {:>6} {:>9} {:>7} {:>11} {:>12}",
                "store", "steps", "p50 ms", "p90 ms", "p99 ms", "store p50", "store p99", "encode p50", "trips", "bytes out", "reused", "RSS MiB/ep", "stored bytes"
            );
            for r in &rep.rows {
                println!(
                    "{:>7} {:>6} {:>8.3} {:>8.3} {:>8.2} {:>10.3} {:>10.3} {:>10.3} {:>6.2} {:>9.0} {:>6.0}% {:>11} {:>12}",
                    r.store,
                    r.steps,
                    r.p50_ms,
                    r.p90_ms,
                    r.p99_ms,
                    r.store_p50_ms,
                    r.store_p99_ms,
                    r.encode_p50_ms,
                    r.round_trips_per_step,
                    r.bytes_out_per_step,
                    100.0 * r.reused_share,
                    r.rss_mib_per_episode.map_or("-".into(), |m| format!("{m:.3}")),
                    r.stored_bytes.map_or("-".into(), |b| b.to_string())
                );
            }
            let ok = if rep.target_ok { "met" } else { "NOT met" };
            println!(
                "Redis adds {:.3} ms to the p50 step, {:.3} ms to the p99 (store share {:.3} ms; median per-step difference {:.3} ms) (target <= {} ms at the p50): {ok}; same actions in both stores: {}",
                rep.added_p50_ms, rep.added_p99_ms, rep.added_store_p50_ms, rep.added_paired_p50_ms, crate::bench::episodes::TARGET_ADDED_P50_MS, rep.same_actions
            );
            println!(
                "floor, the same Redis without the agent: PING p50 {:.3} / p99 {:.3} ms; SET of a step's bytes p50 {:.3} / p99 {:.3} ms",
                rep.ping_p50_ms, rep.ping_p99_ms, rep.write_p50_ms, rep.write_p99_ms
            );
            println!("load average (1 min): {:.2}", rep.loadavg);
            Ok(())
        }
        BenchCmd::Soak(a) => soak::run(a),
        BenchCmd::Index(a) => index::run(a),
        BenchCmd::Plan(a) => plan::run(a),
        BenchCmd::Ignet(a) => ignet::run(a),
        BenchCmd::Refine(a) => crate::bench::refine::run(a),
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
                if r.ref_ms_per_image.is_none() && !no_reference {
                    eprintln!("  {} reference: {}", r.model, r.reference);
                }
            }
            println!("ratio = vloc images/s / onnxruntime images/s (> 1: vloc faster)");
            Ok(())
        }
    }
}

/// `vloc bench serve --target ...`: the load levels against running servers, side by side.
fn bench_remote(targets: &[String], queries: std::path::PathBuf, load: &crate::bench::serve::LoadConfig, json: bool) -> anyhow::Result<()> {
    let mut parsed = Vec::new();
    for t in targets {
        let (name, addr) = match t.split_once('=') {
            Some((n, a)) => (n.to_string(), a),
            None => (t.clone(), t.as_str()),
        };
        let addr: std::net::SocketAddr = addr.parse().map_err(|_| crate::cli::BadInput(format!("--target {t}: expected NAME=HOST:PORT or HOST:PORT (an IP address and a port)")))?;
        parsed.push((name, addr));
    }
    let images = query_images(&queries)?;
    let rt = crate::server::runtime()?;
    let load0 = crate::util::loadavg()[0];
    let rep = rt.block_on(crate::bench::serve::run_remote(&parsed, images, load))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
        return Ok(());
    }
    println!("{:>10} {:>7} {:>8} {:>6} {:>8} {:>8} {:>8} | {:>6} {:>7} {:>6} {:>6}", "target", "clients", "requests", "errors", "p50 ms", "p99 ms", "req/s", "decode", "forward", "search", "batch");
    for (name, rows) in &rep {
        for r in rows {
            let s = &r.stages;
            println!(
                "{:>10} {:>7} {:>8} {:>6} {:>8.1} {:>8.1} {:>8.2} | {:>6.2} {:>7.1} {:>6.2} {:>5.2}",
                name, r.clients, r.requests, r.errors, r.p50_ms, r.p99_ms, r.throughput_rps, s.decode, s.forward, s.search, s.batch_size
            );
        }
    }
    println!("(stage columns: the serving replica's own medians in ms; load average (1 min) {load0:.2} at the start, {:.2} at the end)", crate::util::loadavg()[0]);
    Ok(())
}

/// The first 32 images of the query set, as the encoded bytes a client sends.
fn query_images(queries: &std::path::Path) -> anyhow::Result<Vec<Vec<u8>>> {
    let set = crate::dataset::PosedImageSet::load(queries)?;
    set.entries
        .iter()
        .take(32)
        .map(|e| std::fs::read(set.image_path(e)).map_err(|err| anyhow::anyhow!("{}: {err}", set.image_path(e).display())))
        .collect()
}

fn bench_serve(index: std::path::PathBuf, queries: std::path::PathBuf, embed_workers: usize, load: &crate::bench::serve::LoadConfig, json: bool) -> anyhow::Result<()> {
    use crate::bench::serve::{TARGET_P50_OVER_FORWARD, TARGET_RSS_GROWTH_MIB, TARGET_SCALING};
    let images = query_images(&queries)?;
    let (count, bytes) = (images.len(), images.iter().map(Vec::len).sum::<usize>() / images.len().max(1));
    // The retrieval service's figures: top1 (the default without depth). Refinement is measured
    // on its own (`vloc bench refine`); it would dominate every request here.
    let estimator = Some(crate::localize::Estimator::Top1);
    let cfg = crate::server::ServeConfig { index, map: None, embed_workers, estimator, ..Default::default() };
    crate::server::tune_process();
    let state = crate::server::AppState::load(cfg)?;
    let rt = crate::server::runtime()?;
    let rep = rt.block_on(crate::bench::serve::run(state, images, load))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
        return Ok(());
    }
    let f = &rep.forward;
    println!("queries: {} ({} images, {bytes} bytes on average)", queries.display(), count);
    println!(
        "bare forward pass, batch 1: {:.1} ms (before the load {:.1}, after {:.1}; {:.1} ms CPU, {:.0} page faults); batch {}: {:.1} ms/image",
        f.ms, f.ms_before, f.ms_after, f.cpu_ms, f.faults, f.batch, f.batch_ms_per_image
    );
    println!(
        "{:>7} {:>8} {:>6} {:>8} {:>8} {:>8} {:>7} {:>7} {:>6} | {:>6} {:>6} {:>7} {:>6} {:>5} | {:>15}",
        "clients", "requests", "errors", "p50 ms", "p99 ms", "req/s", "p50/fwd", "CPU ms", "faults", "decode", "queue", "forward", "search", "batch", "RSS start/mid/end"
    );
    for r in rep.rows.iter().chain(rep.soak.iter()) {
        let s = &r.stages;
        println!(
            "{:>7} {:>8} {:>6} {:>8.1} {:>8.1} {:>8.2} {:>7.2} {:>7.1} {:>6.0} | {:>6.2} {:>6.2} {:>7.1} {:>6.2} {:>5.2} | {:>5.0} {:>4.0} {:>4.0}",
            r.clients, r.requests, r.errors, r.p50_ms, r.p99_ms, r.throughput_rps, r.p50_ms / f.ms, r.cpu_ms_per_request, r.faults_per_request,
            s.decode, s.queue, s.forward, s.search, s.batch_size, r.rss_start(), r.rss_mid(), r.rss_end()
        );
    }
    if rep.soak.is_some() {
        println!("(last row: the soak, for the RSS check; stage columns are server-side medians in ms)");
    }
    if let Some(p) = &rep.paired {
        println!(
            "paired (bare forward, then one request; {} rounds): forward p50 {:.1} ms, request p50 {:.1} ms, request/forward p50 {:.2}",
            p.pairs, p.forward_p50_ms, p.request_p50_ms, p.ratio_p50
        );
        let s = &p.stages;
        println!(
            "  server stages of those requests (p50 ms): decode {:.2}, queue {:.2}, forward {:.1}, search {:.2}, server total {:.1}",
            s.decode, s.queue, s.forward, s.search, s.total
        );
    }
    let t = &rep.targets;
    let ok = |b: bool| if b { "met" } else { "NOT met" };
    println!("targets:");
    let how = if rep.paired.is_some() { "paired" } else { "1-client level" };
    println!("  p50 at 1 client / bare forward ({how}) = {:.2} (target <= {TARGET_P50_OVER_FORWARD}): {}", t.p50_over_forward, ok(t.p50_ok));
    println!("  throughput {} clients / 1 client = {:.2} (target >= {TARGET_SCALING}): {}", t.scaling_clients, t.scaling, ok(t.scaling_ok));
    println!("  errors = {} (target 0): {}", t.errors, ok(t.errors_ok));
    println!("  RSS growth over the soak's second half = {:.1} MiB (target <= {TARGET_RSS_GROWTH_MIB}): {}", t.rss_growth_mib, ok(t.rss_ok));
    println!("load average (1 min): {:.2} at the start, {:.2} at the end; {} threads; {embed_workers} embedding worker(s); {} cores", rep.loadavg_start, rep.loadavg_end, rep.threads, std::thread::available_parallelism().map_or(0, |n| n.get()));
    Ok(())
}
