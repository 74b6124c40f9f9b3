//! `vloc serve`: the localization baseline behind HTTP (axum).
//!
//! Handlers (`routes`) only parse requests and call the operations of `service`, which call the
//! library (`localize`, `map`, `plan`, `agents`). Feature extraction runs on dedicated threads
//! with micro-batching (`batcher`), or, when the extractor is idle, on the request's own thread
//! inside `block_in_place` (the runtime moves its other tasks elsewhere); large searches and
//! planning run on tokio's blocking pool, so the async runtime (and `/healthz`) never waits for
//! the CPU-heavy work.

pub mod batcher;
pub mod conn;
pub mod episodes;
pub mod error;
pub mod maps;
pub mod routes;
pub mod service;
pub mod store;
pub mod viewer;

pub use error::ApiError;

use crate::localize::{Estimator, Localizer};
use crate::map::NavGraph;
use anyhow::Context;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Everything `vloc serve` can be told.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub addr: SocketAddr,
    /// Place index directory (`index/NAME`).
    pub index: PathBuf,
    /// ROS static map (`static-maps/NAME/map.yaml`) for `/plan`, states and episodes.
    pub map: Option<PathBuf>,
    /// Explicit extractor weights (default: the manifest's file for the index's model).
    pub weights: Option<PathBuf>,
    /// Maximum request body in bytes (images, JSON with base64 images).
    pub body_limit: usize,
    /// Maximum decoded image size in pixels, checked from the header before decoding.
    pub max_pixels: u64,
    /// Micro-batching: at most this many images per forward pass (the images queued while the
    /// previous batch ran)...
    pub batch_max: usize,
    /// ...and, when two or more are already waiting, this much longer for the batch to fill
    /// (0 by default; a lone image is never held back, see `batcher`).
    pub batch_wait: Duration,
    /// Images that may wait for extraction before requests get 503.
    pub queue: usize,
    /// Extraction worker threads, and forward passes in flight at once (inline ones included,
    /// see `batcher`). Two by default: one batch-1
    /// forward pass keeps ~1.1 of 2 cores busy (CPU 42 ms for 38 ms wall), so a second batch in
    /// flight fills the gaps at no extra CPU per request (`vloc bench serve --embed-workers 1/2`).
    pub embed_workers: usize,
    /// The map's name in a service of several maps (`maps`): its routes are `/maps/{name}/...`
    /// and its episodes a namespace of their own in a shared store. `None`: the single map.
    pub name: Option<String>,
    /// Where episodes live between steps: `None` (or `memory`) this process, or a
    /// `redis://HOST:PORT` URL shared by replicas (`store`).
    pub episodes: Option<String>,
    /// Open episodes at most (429 beyond); with a shared store, across all replicas.
    pub max_episodes: usize,
    /// Episodes untouched this long are dropped.
    pub episode_idle: Duration,
    /// Default retrieval depth and estimator of `/localize`.
    pub k: usize,
    /// `None`: refine when the database has depth, else top1.
    pub estimator: Option<Estimator>,
    /// An evaluation report directory whose files the viewer may read (`/report/{file}`).
    pub report: Option<PathBuf>,
    /// The search answering `/plan` for a goal without a cached tree.
    pub plan_search: crate::plan::Search,
    /// Bytes of goal trees `/plan` keeps (least recently used evicted first).
    pub tree_cache_bytes: usize,
    /// Open connections at most; a new one beyond is answered 503 and closed (`conn`).
    pub max_connections: usize,
    /// A request's head must arrive within this (else the connection is closed; an idle
    /// keep-alive connection is closed after it too), and its body within this again (else 408).
    pub read_timeout: Duration,
    /// On SIGTERM/SIGINT, `/readyz` answers 503 for this long before the listener closes (the
    /// balancer's health checks take the replica out meanwhile, new requests still served);
    /// then requests in flight finish and the process exits.
    pub drain: Duration,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            addr: "127.0.0.1:8080".parse().expect("static address"),
            index: PathBuf::from(DEFAULT_INDEX),
            map: Some(PathBuf::from(DEFAULT_MAP)),
            weights: None,
            body_limit: 16 << 20,
            max_pixels: 40_000_000,
            batch_max: 8,
            batch_wait: Duration::ZERO,
            queue: 64,
            embed_workers: 2,
            name: None,
            episodes: None,
            max_episodes: 256,
            episode_idle: Duration::from_secs(600),
            k: 10,
            estimator: None,
            report: None,
            plan_search: crate::plan::Search::AStar,
            tree_cache_bytes: crate::plan::DEFAULT_TREE_CACHE_BYTES,
            max_connections: 512,
            read_timeout: Duration::from_secs(30),
            drain: Duration::from_secs(5),
        }
    }
}

/// What the README's first command builds for the embedded default map (freedoom2 MAP01).
pub use crate::dataset::layout::{DEFAULT_INDEX, DEFAULT_STATIC_MAP as DEFAULT_MAP};

/// Shared state of all handlers.
pub struct AppState {
    pub cfg: ServeConfig,
    pub localizer: Arc<Localizer>,
    pub batcher: batcher::Batcher,
    pub graph: Option<Arc<NavGraph>>,
    /// `/plan`'s planner over `graph` (searches, and goal trees for goals asked for again).
    pub planner: Option<Arc<crate::plan::SharedPlanner>>,
    pub episodes: Arc<dyn store::EpisodeStore>,
    /// Set when a shutdown began: `/readyz` fails from then on.
    pub draining: std::sync::atomic::AtomicBool,
    /// This process among replicas (`x-vloc-instance` on every response): address and pid.
    pub instance: String,
    /// Resident memory the map took to load (index, extractor, graph), measured by `load`;
    /// 0 when assembled from parts.
    memory: std::sync::atomic::AtomicU64,
    pub metrics: metrics_exporter_prometheus::PrometheusHandle,
    /// The page's map image and report directory (`viewer`).
    pub viewer: Arc<viewer::ViewerState>,
}

/// The process-wide Prometheus recorder (metrics macros report to one global recorder, so it is
/// installed once even when several servers run in one process, as in the tests).
pub fn metrics_handle() -> metrics_exporter_prometheus::PrometheusHandle {
    static HANDLE: std::sync::OnceLock<metrics_exporter_prometheus::PrometheusHandle> = std::sync::OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let buckets = [0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0];
            metrics_exporter_prometheus::PrometheusBuilder::new()
                .set_buckets(&buckets)
                .expect("non-empty buckets")
                .install_recorder()
                .expect("no other metrics recorder is installed")
        })
        .clone()
}

impl AppState {
    /// Load the index, its extractor and the map's graph (the slow part of start-up).
    pub fn load(cfg: ServeConfig) -> anyhow::Result<Arc<Self>> {
        let rss0 = crate::util::rss_mib();
        let state = Self::load_parts(cfg)?;
        let bytes = ((crate::util::rss_mib() - rss0).max(0.0) * 1048576.0) as u64;
        state.memory.store(bytes, std::sync::atomic::Ordering::Relaxed);
        metrics::gauge!("vloc_map_memory_bytes", "map" => state.cfg.name.clone().unwrap_or_else(|| "default".into())).set(bytes as f64);
        Ok(state)
    }

    /// The resident memory this map took to load, in bytes (see `load`).
    pub fn memory_bytes(&self) -> u64 {
        self.memory.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn load_parts(cfg: ServeConfig) -> anyhow::Result<Arc<Self>> {
        // `?estimator=refine` needs the database depth: the refiner is attached when the index's
        // database has it (an older export only loses that estimator, unless it is the default).
        let opts = crate::localize::OpenOptions { weights: cfg.weights.clone(), k: cfg.k, estimator: cfg.estimator, ..Default::default() };
        let localizer = Localizer::open(&cfg.index, &opts)
            .with_context(|| format!("loading the place index {} (build it with `vloc index build`, or run the README's first command)", cfg.index.display()))?;
        if let Some(why) = &localizer.refine_unavailable {
            tracing::info!("estimator refine unavailable: {why}");
        }
        if let Some(r) = &localizer.refiner {
            let t = std::time::Instant::now();
            let n = r.preload().context("preparing the refine estimator's database keyframes")?;
            tracing::info!("refine: {n} database keyframes prepared in {:.1} s", t.elapsed().as_secs_f64());
        }
        let graph = match &cfg.map {
            Some(yaml) => {
                let map = crate::map::StaticMap::load(yaml)
                    .with_context(|| format!("loading the static map {}", yaml.display()))?;
                Some(crate::map::from_static_map(&map, &crate::map::MapGraphOptions::default())?)
            }
            None => None,
        };
        Self::from_parts(cfg, localizer, graph)
    }

    /// Assemble from already-loaded parts (tests, embedding in other programs). The viewer's
    /// map image is rendered from `cfg.map` (the file `graph` was built from) and its report
    /// directory opened from `cfg.report`.
    pub fn from_parts(cfg: ServeConfig, localizer: Localizer, graph: Option<NavGraph>) -> anyhow::Result<Arc<Self>> {
        let localizer = Arc::new(localizer);
        let graph = graph.map(Arc::new);
        let map = match &cfg.map {
            Some(yaml) => Some(viewer::MapView::load(yaml, graph.clone()).with_context(|| format!("rendering the static map {}", yaml.display()))?),
            None => None,
        };
        let report = match &cfg.report {
            Some(dir) => Some(viewer::ReportDir::open(dir).context("opening the report directory (--report)")?),
            None => None,
        };
        let viewer = Arc::new(viewer::ViewerState { mode: "service", map, report });
        let batcher = batcher::Batcher::start(localizer.clone() as Arc<dyn batcher::Embedder>, cfg.batch_max, cfg.batch_wait, cfg.queue, cfg.embed_workers);
        let episodes = store::open(cfg.episodes.as_deref(), cfg.name.as_deref().unwrap_or(""), cfg.max_episodes, cfg.episode_idle).context("opening the episode store (--episodes)")?;
        let planner = graph.as_ref().map(|g| crate::plan::SharedPlanner::new(g.clone(), cfg.plan_search, cfg.tree_cache_bytes));
        Ok(Arc::new(Self { localizer, batcher, graph, planner, episodes, draining: Default::default(), instance: format!("{}/{}", cfg.addr, std::process::id()), memory: Default::default(), metrics: metrics_handle(), viewer, cfg }))
    }
}

/// Process settings for a long-running server, applied before any thread starts.
///
/// glibc gives each thread that contends for the allocator its own arena (up to 8 per core), and
/// every arena keeps the peak of the tensors and images that passed through it: the server's
/// threads (tokio workers, blocking pool, embedding worker, rayon) made RSS climb with the load
/// level and settle ~17 MiB higher than with two arenas (`vloc bench serve`: 106 vs 89 MiB after
/// the 16-client soak), at no measurable CPU cost per request.
pub fn tune_process() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; M_ARENA_MAX takes a positive count.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}

/// The tokio runtime `vloc serve` (and `vloc bench serve`) runs on.
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().enable_all().build()
}

/// Bind and serve until SIGINT/SIGTERM (graceful: in-flight requests finish).
pub async fn serve(state: Arc<AppState>) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(state.cfg.addr)
        .await
        .with_context(|| format!("cannot bind {}", state.cfg.addr))?;
    tracing::info!(addr = %listener.local_addr()?, "vloc serving");
    // The address line alone: scripts and tests read the URL from it.
    eprintln!("vloc: serving on http://{}", listener.local_addr()?);
    eprintln!("vloc: episodes kept in {}", state.episodes.kind());
    let st = state.clone();
    serve_on(listener, state, async move {
        shutdown_signal().await;
        drain(&st).await;
    })
    .await
}

/// `vloc serve --maps FILE`: every map behind `/maps/{name}/...` (the default one also at the
/// root routes) until SIGINT/SIGTERM, stopped as `serve` stops.
pub async fn serve_maps(maps: Arc<maps::Maps>, addr: SocketAddr) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot bind {addr}"))?;
    let names: Vec<&str> = maps.entries.iter().map(|m| m.name.as_str()).collect();
    eprintln!("vloc: serving on http://{}", listener.local_addr()?);
    eprintln!("vloc: {} maps: {} (each at /maps/NAME/)", names.len(), names.join(", "));
    let m = maps.clone();
    serve_maps_on(listener, maps, async move {
        shutdown_signal().await;
        let drain = m.entries.iter().map(|e| e.state.cfg.drain).max().unwrap_or_default();
        for e in &m.entries {
            e.state.draining.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        eprintln!("vloc: draining: /readyz fails for {:.1} s, then requests in flight finish and the server exits", drain.as_secs_f64());
        tokio::time::sleep(drain).await;
    })
    .await
}

/// [`serve_maps`] on an already-bound listener until `shutdown` resolves.
pub async fn serve_maps_on(
    listener: tokio::net::TcpListener,
    maps: Arc<maps::Maps>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let first = maps.entries.first().map(|e| e.state.clone()).context("no map to serve")?;
    let sweepers: Vec<_> = maps.entries.iter().map(|e| episodes::spawn_sweeper(e.state.clone())).collect();
    let upkeep = spawn_metrics_upkeep(first.metrics.clone());
    let limits = conn::ConnLimits { max_connections: first.cfg.max_connections.max(1), read_timeout: first.cfg.read_timeout };
    let app = routes::maps_router(maps);
    let r = conn::serve_connections(listener, app, limits, shutdown).await;
    sweepers.iter().for_each(|s| s.abort());
    upkeep.abort();
    r.context("server error")
}

/// The first half of a graceful stop: fail `/readyz` and keep serving for `cfg.drain`, so the
/// balancer stops sending before the listener closes. (The second half, letting requests in
/// flight finish, is `conn::serve_connections`'s.)
pub async fn drain(state: &AppState) {
    state.draining.store(true, std::sync::atomic::Ordering::SeqCst);
    eprintln!("vloc: draining: /readyz fails for {:.1} s, then requests in flight finish and the server exits", state.cfg.drain.as_secs_f64());
    tokio::time::sleep(state.cfg.drain).await;
}

/// `vloc report serve`: the viewer over a report directory until SIGINT/SIGTERM.
pub async fn serve_report(cfg: viewer::ReportServeConfig) -> anyhow::Result<()> {
    let v = viewer::report_state(&cfg)?;
    let listener = tokio::net::TcpListener::bind(cfg.addr).await.with_context(|| format!("cannot bind {}", cfg.addr))?;
    eprintln!("vloc: serving the report {} on http://{}", cfg.dir.display(), listener.local_addr()?);
    if v.map.is_none() {
        eprintln!("vloc: no static map (the report's export has none): pass --map static-maps/NAME/map.yaml to draw one");
    }
    viewer::serve_report_on(listener, v, shutdown_signal()).await
}

/// Serve on an already-bound listener until `shutdown` resolves.
pub async fn serve_on(
    listener: tokio::net::TcpListener,
    state: Arc<AppState>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let sweeper = episodes::spawn_sweeper(state.clone());
    let upkeep = spawn_metrics_upkeep(state.metrics.clone());
    let limits = conn::ConnLimits { max_connections: state.cfg.max_connections.max(1), read_timeout: state.cfg.read_timeout };
    let app = routes::router(state);
    let r = conn::serve_connections(listener, app, limits, shutdown).await;
    sweeper.abort();
    upkeep.abort();
    r.context("server error")
}

/// The Prometheus recorder keeps every histogram sample until it is drained, which `/metrics`
/// does only when scraped; `install_recorder` leaves the periodic drain to the caller. Without
/// it an unscraped server grows by ~60 bytes per request (seven samples) for ever. The same
/// tick gives the allocator's free pages back (`release_free_memory`).
fn spawn_metrics_upkeep(handle: metrics_exporter_prometheus::PrometheusHandle) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            handle.run_upkeep();
            let _ = tokio::task::spawn_blocking(release_free_memory).await;
        }
    })
}

/// Return the allocator's wholly free pages to the kernel. glibc gives memory back only from
/// the top of a heap, so what a peak took and freed in the middle stays resident for ever: the
/// buffers and tasks of a slow-client storm's 500 connections kept ~10 MiB after they were
/// closed, and the peak of 16 concurrent requests' tensors as much again (`vloc bench soak`:
/// +6 % of RSS in 2.5 minutes, all of it freed memory). `malloc_trim` releases the free pages
/// inside the heaps too (glibc >= 2.8), walking the free lists with each arena locked in turn:
/// 0.7 ms on an idle server, 4-20 ms (once 46) of wall time under 16 clients on 2 vCPU at load
/// 10, once every 5 s.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim takes no pointer; it only returns free pages to the kernel.
    unsafe {
        let t = std::time::Instant::now();
        libc::malloc_trim(0);
        tracing::debug!(ms = t.elapsed().as_secs_f64() * 1e3, rss_mib = crate::util::rss_mib(), "free memory returned to the kernel");
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutting down");
}
