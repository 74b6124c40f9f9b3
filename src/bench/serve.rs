//! `vloc bench serve`: a bounded loopback load test of `POST /localize`.
//!
//! The real server is started in-process on 127.0.0.1 (an ephemeral port); `clients` concurrent
//! keep-alive HTTP/1.1 connections send a fixed number of requests in total, each a real image.
//! Beside it: the bare forward pass (the extractor on one image, no HTTP, measured before and
//! after the load levels), the server's own per-stage timings (parsed from each response's
//! `timing_ms`), the process CPU time per request (robust to other jobs on shared cores), and the
//! process RSS sampled through every level and a final soak run. Traffic never leaves the loopback
//! interface, and every level stops after its request count or its time limit, whichever comes
//! first.

use crate::server::AppState;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};

/// The service's latency, throughput and memory targets.
pub const TARGET_P50_OVER_FORWARD: f64 = 1.15;
pub const TARGET_SCALING: f64 = 1.5;
/// RSS growth allowed over the second half of the soak (MiB): "flat".
pub const TARGET_RSS_GROWTH_MIB: f64 = 2.0;

/// Medians of the server-reported stage timings (ms) over one level.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stages {
    pub decode: f64,
    pub queue: f64,
    pub forward: f64,
    pub search: f64,
    /// Server-side total (decode to response object).
    pub total: f64,
    /// Mean batch size the requests were embedded in.
    pub batch_size: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadRow {
    pub clients: usize,
    pub requests: usize,
    pub errors: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub throughput_rps: f64,
    pub seconds: f64,
    /// Process CPU time (all threads, the in-process client included) per answered request.
    pub cpu_ms_per_request: f64,
    /// Minor page faults per answered request (memory the allocator returned and takes back).
    pub faults_per_request: f64,
    pub stages: Stages,
    /// RSS sampled every ~100 ms through the level (first sample at its start, last at its end).
    pub rss_mib: Vec<f64>,
}

impl LoadRow {
    pub fn rss_start(&self) -> f64 {
        self.rss_mib.first().copied().unwrap_or(f64::NAN)
    }
    pub fn rss_mid(&self) -> f64 {
        self.rss_mib.get(self.rss_mib.len() / 2).copied().unwrap_or(f64::NAN)
    }
    pub fn rss_end(&self) -> f64 {
        self.rss_mib.last().copied().unwrap_or(f64::NAN)
    }
}

/// The bare extractor (no HTTP, no queue) on the bench's images.
#[derive(Debug, Clone, Serialize)]
pub struct Forward {
    /// Median wall time of one image (batch 1), over the samples before and after the levels.
    pub ms: f64,
    /// The medians before and after the load levels (a drift shows other load on the machine).
    pub ms_before: f64,
    pub ms_after: f64,
    /// Process CPU time of one batch-1 forward pass.
    pub cpu_ms: f64,
    /// Minor page faults per batch-1 forward pass.
    pub faults: f64,
    /// Wall time per image of a batch of `batch` images (what batching can buy under load).
    pub batch: usize,
    pub batch_ms_per_image: f64,
}

/// Bare forward passes and single-client requests taken in turn (one, then the other), so both
/// see the same load on a shared machine: the fair reference for the single-client ratio.
#[derive(Debug, Clone, Serialize)]
pub struct Paired {
    pub pairs: usize,
    pub forward_p50_ms: f64,
    pub request_p50_ms: f64,
    /// The server-reported stages of those requests (medians).
    pub stages: Stages,
    /// Median over the pairs of request / forward.
    pub ratio_p50: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Targets {
    /// p50 at 1 client over the bare forward (the `paired` figures when measured).
    pub p50_over_forward: f64,
    pub p50_ok: bool,
    pub scaling: f64,
    pub scaling_clients: usize,
    pub scaling_ok: bool,
    pub errors: usize,
    pub errors_ok: bool,
    /// RSS growth over the second half of the soak (MiB).
    pub rss_growth_mib: f64,
    pub rss_ok: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub forward: Forward,
    pub rows: Vec<LoadRow>,
    pub paired: Option<Paired>,
    /// The long run at the highest client count for the RSS check (absent with `soak = 0`).
    pub soak: Option<LoadRow>,
    pub targets: Targets,
    /// `/proc/loadavg` (1-minute) at the start and the end of the run.
    pub loadavg_start: f64,
    pub loadavg_end: f64,
    /// Threads of the process while serving (tokio, blocking pool, embed worker, rayon, candle).
    pub threads: usize,
}

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    pub clients: Vec<usize>,
    /// Requests per level.
    pub requests: usize,
    /// Time limit per level.
    pub limit: Duration,
    /// Requests of the final soak at the highest client count (0: none).
    pub soak_requests: usize,
    /// (bare forward, request) pairs for the single-client ratio (0: none).
    pub pairs: usize,
}

/// Resident set size of this process in MiB (Linux `/proc/self/status`).
pub fn rss_mib() -> f64 {
    crate::util::rss_mib()
}

/// Minor page faults of the whole process so far (`getrusage`).
fn minor_faults() -> f64 {
    // SAFETY: getrusage fills one rusage struct through a valid pointer.
    unsafe {
        let mut u: libc::rusage = std::mem::zeroed();
        if libc::getrusage(libc::RUSAGE_SELF, &mut u) != 0 {
            return f64::NAN;
        }
        u.ru_minflt as f64
    }
}

pub(crate) use crate::util::quantile_sorted as percentile;

/// The median of the finite values (a failed request's time is not a time).
fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    crate::util::median(&v)
}

/// A keep-alive client connection (TCP_NODELAY, as HTTP clients set it).
pub(crate) async fn connect(addr: std::net::SocketAddr) -> std::io::Result<BufReader<tokio::net::TcpStream>> {
    let s = tokio::net::TcpStream::connect(addr).await?;
    s.set_nodelay(true)?;
    Ok(BufReader::new(s))
}

/// What a response said: its status, and whether the server closes the connection after it
/// (`Connection: close`: the next request needs a new connection).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Answer {
    pub status: u16,
    pub close: bool,
}

/// Read one response (status line, headers, a `Content-Length` body into `buf`).
pub(crate) async fn read_response<R: tokio::io::AsyncBufRead + Unpin>(stream: &mut R, buf: &mut Vec<u8>) -> std::io::Result<Answer> {
    let mut line = String::new();
    if stream.read_line(&mut line).await? == 0 {
        return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "connection closed before an answer"));
    }
    let status: u16 = line.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let (mut len, mut close) = (0usize, false);
    loop {
        line.clear();
        if stream.read_line(&mut line).await? == 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "connection closed"));
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            if k.eq_ignore_ascii_case("content-length") {
                len = v.trim().parse().unwrap_or(0);
            } else if k.eq_ignore_ascii_case("connection") {
                close = v.trim().eq_ignore_ascii_case("close");
            }
        }
    }
    buf.resize(len, 0);
    stream.read_exact(buf).await?;
    Ok(Answer { status, close })
}

/// One request on a keep-alive connection: `method path` with `body` of type `ct` (none when
/// empty); the answer, its body in `buf`.
pub(crate) async fn request(stream: &mut BufReader<tokio::net::TcpStream>, method: &str, path: &str, ct: &str, body: &[u8], buf: &mut Vec<u8>) -> std::io::Result<Answer> {
    // Head and body in one write, as HTTP clients do (Python's http.client joins them for this
    // reason): two writes make the body wait for the server's delayed ACK of the head (Nagle).
    let typed = if ct.is_empty() { String::new() } else { format!("Content-Type: {ct}\r\n") };
    let mut msg = format!("{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{typed}Content-Length: {}\r\n\r\n", body.len()).into_bytes();
    msg.extend_from_slice(body);
    stream.get_mut().write_all(&msg).await?;
    read_response(stream, buf).await
}

/// One keep-alive connection: send `POST /localize` with `body`; the status and the body.
async fn one_request(stream: &mut BufReader<tokio::net::TcpStream>, body: &[u8], ct: &str, buf: &mut Vec<u8>) -> std::io::Result<u16> {
    request(stream, "POST", "/localize", ct, body, buf).await.map(|a| a.status)
}

/// The `timing_ms` object of a `/localize` response.
#[derive(serde::Deserialize)]
struct TimingOnly {
    timing_ms: TimingIn,
}

#[derive(serde::Deserialize)]
struct TimingIn {
    decode: f64,
    queue: f64,
    forward: f64,
    search: f64,
    total: f64,
    batch_size: usize,
}

pub(crate) fn content_type(bytes: &[u8]) -> &'static str {
    if bytes.starts_with(b"\x89PNG") {
        "image/png"
    } else {
        "image/jpeg"
    }
}

fn stages(timings: &[TimingIn]) -> Stages {
    let col = |f: fn(&TimingIn) -> f64| median(timings.iter().map(f).collect());
    Stages {
        decode: col(|t| t.decode),
        queue: col(|t| t.queue),
        forward: col(|t| t.forward),
        search: col(|t| t.search),
        total: col(|t| t.total),
        batch_size: timings.iter().map(|t| t.batch_size as f64).sum::<f64>() / timings.len().max(1) as f64,
    }
}

/// One load level: `clients` connections share `requests` requests (or stop at `limit`).
async fn level(addr: std::net::SocketAddr, images: Arc<Vec<Vec<u8>>>, clients: usize, requests: usize, limit: Duration) -> anyhow::Result<LoadRow> {
    let next = Arc::new(AtomicUsize::new(0));
    let deadline = Instant::now() + limit;
    // RSS sampler: every 100 ms until the level ends.
    let running = Arc::new(AtomicBool::new(true));
    let samples = Arc::new(Mutex::new(vec![rss_mib()]));
    let sampler = {
        let (running, samples) = (running.clone(), samples.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(100));
            tick.tick().await;
            while running.load(Ordering::Relaxed) {
                tick.tick().await;
                samples.lock().expect("rss samples").push(rss_mib());
            }
        })
    };
    let cpu0 = crate::util::process_cpu_ms();
    let faults0 = minor_faults();
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..clients.max(1) {
        let (next, images) = (next.clone(), images.clone());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut timings = Vec::new();
            let mut errors = 0usize;
            let mut buf = Vec::new();
            let mut conn = match connect(addr).await {
                Ok(s) => s,
                Err(_) => return (lat, timings, 1),
            };
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= requests || Instant::now() > deadline {
                    break;
                }
                let body = &images[i % images.len()];
                let s = Instant::now();
                match one_request(&mut conn, body, content_type(body), &mut buf).await {
                    Ok(200) => {
                        lat.push(s.elapsed().as_secs_f64() * 1e3);
                        match serde_json::from_slice::<TimingOnly>(&buf) {
                            Ok(t) => timings.push(t.timing_ms),
                            Err(_) => errors += 1,
                        }
                    }
                    Ok(_) => errors += 1,
                    Err(_) => {
                        errors += 1;
                        match connect(addr).await {
                            Ok(s) => conn = s,
                            Err(_) => break,
                        }
                    }
                }
            }
            (lat, timings, errors)
        }));
    }
    let mut lat = Vec::new();
    let mut timings = Vec::new();
    let mut errors = 0;
    for t in tasks {
        let (l, tm, e) = t.await?;
        lat.extend(l);
        timings.extend(tm);
        errors += e;
    }
    let secs = t0.elapsed().as_secs_f64();
    let cpu = crate::util::process_cpu_ms() - cpu0;
    let faults = minor_faults() - faults0;
    running.store(false, Ordering::Relaxed);
    sampler.await?;
    let mut rss = std::mem::take(&mut *samples.lock().expect("rss samples"));
    rss.push(rss_mib());
    lat.sort_by(f64::total_cmp);
    let stages = stages(&timings);
    Ok(LoadRow {
        clients,
        requests: lat.len() + errors,
        errors,
        p50_ms: percentile(&lat, 0.5),
        p99_ms: percentile(&lat, 0.99),
        throughput_rps: lat.len() as f64 / secs,
        seconds: secs,
        cpu_ms_per_request: cpu / lat.len().max(1) as f64,
        faults_per_request: faults / lat.len().max(1) as f64,
        stages,
        rss_mib: rss,
    })
}

/// Bare forward passes of one image: (wall ms of each, process CPU ms per pass).
fn bare_forward(state: &AppState, img: &image::RgbImage, n: usize) -> anyhow::Result<(Vec<f64>, f64, f64)> {
    let loc = &state.localizer;
    loc.embed(std::slice::from_ref(img))?;
    let cpu0 = crate::util::process_cpu_ms();
    let f0 = minor_faults();
    let t = (0..n)
        .map(|_| {
            let s = Instant::now();
            loc.embed(std::slice::from_ref(img)).map(|_| s.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((t, (crate::util::process_cpu_ms() - cpu0) / n as f64, (minor_faults() - f0) / n as f64))
}

/// `n` rounds of one bare forward pass then one request on a keep-alive connection.
async fn paired(addr: std::net::SocketAddr, state: Arc<AppState>, images: Arc<Vec<Vec<u8>>>, n: usize) -> anyhow::Result<Paired> {
    let mut conn = connect(addr).await?;
    let mut buf = Vec::new();
    let (mut fwd, mut req, mut ratio, mut timings) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        let body = &images[i % images.len()];
        let img = crate::util::decode_image(body, u64::MAX)?;
        let st = state.clone();
        let f = tokio::task::spawn_blocking(move || -> anyhow::Result<f64> {
            let s = Instant::now();
            st.localizer.embed(std::slice::from_ref(&img))?;
            Ok(s.elapsed().as_secs_f64() * 1e3)
        })
        .await??;
        let s = Instant::now();
        let status = one_request(&mut conn, body, content_type(body), &mut buf).await?;
        anyhow::ensure!(status == 200, "paired request {i}: HTTP {status}");
        let r = s.elapsed().as_secs_f64() * 1e3;
        timings.push(serde_json::from_slice::<TimingOnly>(&buf)?.timing_ms);
        fwd.push(f);
        req.push(r);
        ratio.push(r / f);
    }
    Ok(Paired { pairs: n, forward_p50_ms: median(fwd), request_p50_ms: median(req), stages: stages(&timings), ratio_p50: median(ratio) })
}

/// The load levels against servers already running elsewhere (a replica, or the balancer in
/// front of replicas), each target in turn with the same images: `(name, rows)` per target.
/// The RSS columns are this client's, not the servers'.
pub async fn run_remote(targets: &[(String, std::net::SocketAddr)], images: Vec<Vec<u8>>, cfg: &LoadConfig) -> anyhow::Result<Vec<(String, Vec<LoadRow>)>> {
    anyhow::ensure!(!images.is_empty(), "no query images");
    let images = Arc::new(images);
    let mut out = Vec::new();
    for (name, addr) in targets {
        connect(*addr).await.map_err(|e| anyhow::anyhow!("--target {name} ({addr}): cannot connect: {e}"))?;
        let mut rows = Vec::new();
        for &c in &cfg.clients {
            rows.push(level(*addr, images.clone(), c, cfg.requests, cfg.limit).await?);
        }
        out.push((name.clone(), rows));
    }
    Ok(out)
}

/// Run the load levels against a server on `state`. `images` are encoded JPEG/PNG bodies.
pub async fn run(state: Arc<AppState>, images: Vec<Vec<u8>>, cfg: &LoadConfig) -> anyhow::Result<LoadReport> {
    anyhow::ensure!(!images.is_empty(), "no query images");
    anyhow::ensure!(!cfg.clients.is_empty(), "no client counts");
    let loadavg_start = crate::util::loadavg()[0];
    let img = crate::util::decode_image(&images[0], u64::MAX)?;
    const BARE: usize = 9;
    const BATCH: usize = 8;
    let (st, im) = (state.clone(), img.clone());
    let (before, cpu_ms, faults, batch_ms_per_image) = tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
        let (t, cpu, faults) = bare_forward(&st, &im, BARE)?;
        let batch: Vec<image::RgbImage> = vec![im; BATCH];
        st.localizer.embed(&batch)?;
        let s = Instant::now();
        st.localizer.embed(&batch)?;
        Ok((t, cpu, faults, s.elapsed().as_secs_f64() * 1e3 / BATCH as f64))
    })
    .await??;

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(crate::server::serve_on(listener, state.clone(), async move {
        let _ = stop_rx.await;
    }));
    let images = Arc::new(images);
    let mut rows = Vec::new();
    let mut threads = 0;
    for &c in &cfg.clients {
        rows.push(level(addr, images.clone(), c, cfg.requests, cfg.limit).await?);
        threads = threads.max(crate::util::proc_status_kib("Threads:").unwrap_or(0.0) as usize);
    }
    let paired = if cfg.pairs > 0 { Some(paired(addr, state.clone(), images.clone(), cfg.pairs).await?) } else { None };
    let max_clients = cfg.clients.iter().copied().max().unwrap_or(1);
    let soak = if cfg.soak_requests > 0 {
        Some(level(addr, images.clone(), max_clients, cfg.soak_requests, cfg.limit.max(Duration::from_secs(cfg.soak_requests as u64))).await?)
    } else {
        None
    };
    let _ = stop_tx.send(());
    server.await??;
    let (st, im) = (state.clone(), img);
    let (after, _, _) = tokio::task::spawn_blocking(move || bare_forward(&st, &im, BARE)).await??;

    let ms_before = median(before.clone());
    let ms_after = median(after.clone());
    let forward = Forward { ms: median([before, after].concat()), ms_before, ms_after, cpu_ms, faults, batch: BATCH, batch_ms_per_image };
    let one = rows.iter().find(|r| r.clients == 1);
    let top = rows.iter().find(|r| r.clients == 16).or_else(|| rows.iter().max_by_key(|r| r.clients));
    let p50_over_forward = match &paired {
        Some(p) => p.request_p50_ms / p.forward_p50_ms,
        None => one.map_or(f64::NAN, |r| r.p50_ms / forward.ms),
    };
    let scaling = match (one, top) {
        (Some(a), Some(b)) => b.throughput_rps / a.throughput_rps,
        _ => f64::NAN,
    };
    let errors = rows.iter().chain(soak.iter()).map(|r| r.errors).sum();
    let rss_growth_mib = soak.as_ref().map_or(f64::NAN, |s| {
        let half = &s.rss_mib[s.rss_mib.len() / 2..];
        half.iter().copied().fold(f64::NAN, f64::max) - half[0]
    });
    let targets = Targets {
        p50_over_forward,
        p50_ok: p50_over_forward <= TARGET_P50_OVER_FORWARD,
        scaling,
        scaling_clients: top.map_or(0, |r| r.clients),
        scaling_ok: scaling >= TARGET_SCALING,
        errors,
        errors_ok: errors == 0,
        rss_growth_mib,
        rss_ok: rss_growth_mib <= TARGET_RSS_GROWTH_MIB,
    };
    Ok(LoadReport { forward, rows, paired, soak, targets, loadavg_start, loadavg_end: crate::util::loadavg()[0], threads })
}
