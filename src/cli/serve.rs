//! `vloc serve`: the HTTP service.

use crate::localize::Estimator;
use crate::server::{AppState, ServeConfig, DEFAULT_INDEX, DEFAULT_MAP};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Place index directory.
    #[arg(long, default_value = DEFAULT_INDEX)]
    pub index: PathBuf,
    /// ROS static map for /plan and episodes (`none` to serve localization only).
    #[arg(long, default_value = DEFAULT_MAP)]
    pub map: String,
    /// Several maps in one service: a TOML file of `[[map]]` tables (`name`, `index`, optional
    /// `map`) and an optional `default = NAME` (also served at the root routes); each map is
    /// served at `/maps/{name}/...`, `GET /maps` lists them. Replaces --index and --map.
    #[arg(long, conflicts_with_all = ["index", "map"])]
    pub maps: Option<PathBuf>,
    /// Address to bind (loopback by default).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Extractor weights (default: the manifest's file for the index's model).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Matches retrieved per query (default of /localize's `k`).
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Default estimator of /localize: refine when the index's database has depth, else top1.
    #[arg(long, value_enum)]
    pub estimator: Option<Estimator>,
    /// Maximum request body in MiB.
    #[arg(long, default_value_t = 16)]
    pub body_limit_mib: usize,
    /// Maximum image size in megapixels (checked before decoding).
    #[arg(long, default_value_t = 40.0)]
    pub max_megapixels: f64,
    /// Micro-batching: images per forward pass at most.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Micro-batching: extra wait for a batch to fill, in milliseconds, applied only when two or
    /// more images are already waiting (a lone image is dispatched at once).
    #[arg(long, default_value_t = 0)]
    pub batch_wait_ms: u64,
    /// Images that may wait for extraction before requests get 503.
    #[arg(long, default_value_t = 64)]
    pub queue: usize,
    /// Extraction worker threads: batches in flight at once.
    #[arg(long, default_value_t = 2)]
    pub embed_workers: usize,
    /// Where episodes live between steps: `memory` (this process) or `redis://HOST:PORT[/DB]`,
    /// shared by every replica pointed at it (any replica then serves any step, and a restart
    /// loses nothing).
    #[arg(long, default_value = "memory")]
    pub episodes: String,
    /// Open episodes at most (429 beyond); with Redis, across all replicas.
    #[arg(long, default_value_t = 256)]
    pub max_episodes: usize,
    /// Seconds after which an untouched episode is dropped.
    #[arg(long, default_value_t = 600)]
    pub episode_idle_s: u64,
    /// An evaluation report directory (`vloc eval nav --out DIR`) whose episodes the viewer at `/`
    /// may play (its files are served read-only at `/report/{file}`).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// The search answering /plan for a goal without a cached goal tree.
    #[arg(long, value_enum, default_value = "astar")]
    pub plan_search: crate::plan::Search,
    /// MiB of goal trees /plan keeps for goals asked for again (a tree takes 9 bytes per state).
    #[arg(long, default_value_t = 512)]
    pub tree_cache_mib: usize,
    /// Open connections at most; a new one beyond is answered 503 and closed.
    #[arg(long, default_value_t = 512)]
    pub max_connections: usize,
    /// Seconds a request's head may take to arrive (an idle keep-alive connection is closed
    /// after as long), and its body again (else 408).
    #[arg(long, default_value_t = 30.0)]
    pub read_timeout_s: f64,
    /// Seconds /readyz fails after SIGTERM before the listener closes (for a balancer's health
    /// checks to notice; requests keep being served meanwhile); then requests in flight finish.
    #[arg(long, default_value_t = 5.0)]
    pub drain_s: f64,
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    if !(a.read_timeout_s > 0.0 && a.read_timeout_s.is_finite()) {
        return Err(super::BadInput(format!("--read-timeout-s {}: expected a positive number of seconds", a.read_timeout_s)).into());
    }
    if !(a.drain_s >= 0.0 && a.drain_s.is_finite()) {
        return Err(super::BadInput(format!("--drain-s {}: expected a non-negative number of seconds", a.drain_s)).into());
    }
    if a.episodes != "memory" && !a.episodes.starts_with("redis://") && !a.episodes.starts_with("unix://") && !a.episodes.starts_with("redis+unix://") {
        return Err(super::BadInput(format!("--episodes {}: expected `memory` or a redis://HOST:PORT URL", a.episodes)).into());
    }
    if a.max_connections == 0 {
        return Err(super::BadInput("--max-connections 0: expected at least 1".into()).into());
    }
    if !(a.max_megapixels > 0.0) {
        return Err(super::BadInput(format!("--max-megapixels {}: expected a positive number", a.max_megapixels)).into());
    }
    let cfg = ServeConfig {
        name: None,
        addr: a.addr,
        index: a.index,
        map: (a.map != "none").then(|| PathBuf::from(&a.map)),
        weights: a.weights,
        body_limit: a.body_limit_mib << 20,
        max_pixels: (a.max_megapixels * 1e6) as u64,
        batch_max: a.batch,
        batch_wait: Duration::from_millis(a.batch_wait_ms),
        queue: a.queue,
        embed_workers: a.embed_workers,
        episodes: (a.episodes != "memory").then_some(a.episodes),
        max_episodes: a.max_episodes,
        episode_idle: Duration::from_secs(a.episode_idle_s),
        k: a.k,
        estimator: a.estimator,
        report: a.report,
        plan_search: a.plan_search,
        tree_cache_bytes: a.tree_cache_mib << 20,
        max_connections: a.max_connections,
        read_timeout: Duration::from_secs_f64(a.read_timeout_s),
        drain: Duration::from_secs_f64(a.drain_s),
    };
    if let Some(r) = &cfg.report {
        if !r.is_dir() {
            return Err(super::BadInput(format!("--report {}: not a directory (expected a `vloc eval nav --out` report)", r.display())).into());
        }
    }
    crate::server::tune_process();
    if let Some(file) = &a.maps {
        let file = crate::server::maps::MapsFile::load(file)?;
        let maps = crate::server::maps::Maps::load(&cfg, &file)?;
        let rt = crate::server::runtime()?;
        return rt.block_on(crate::server::serve_maps(maps, cfg.addr));
    }
    let state = AppState::load(cfg)?;
    let rt = crate::server::runtime()?;
    rt.block_on(crate::server::serve(state))
}
