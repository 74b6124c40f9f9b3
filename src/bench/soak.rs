//! `vloc bench soak`: a bounded run of mixed traffic with a fault injected at every interval.
//!
//! The server is a child `vloc serve` process, not one in this process: the RSS figure has to
//! be the server's alone (`/proc/PID/status`), without the load generator's latency records,
//! buffers and the hundreds of sockets of the slow-client storm, and the soak then runs the
//! binary as it is deployed (its flags, its allocator settings). `clients` keep-alive
//! connections send a seeded mix of `POST /localize` (real query images), `POST /plan` and
//! episodes (create, steps with the view of the state the episode's actions lead to, delete).
//! Every `fault_every` one fault is injected, the kinds in turn:
//!
//! - **bad inputs**: a burst of truncated JPEGs and PNGs, a wrong content type, a body over the
//!   limit and malformed JSON, each expecting its 4xx;
//! - **slow-client storm**: more connections than the cap, each dribbling its request head a
//!   byte at a time: the ones over the cap must get 503, the others be cut at the read timeout;
//! - **full episode table**: episodes created up to the cap and held (topped up as the traffic
//!   frees slots), so creates get 429 for a while, then deleted, after which a create succeeds.
//!
//! A 5xx counts as injected saturation only when it is a 503 answered while a storm or a full
//! table is in progress (with a second's grace for answers in flight). The soak fails on any
//! other 5xx, on RSS growth of 5 % or more from the end of the warm-up to the end of the run
//! (medians over half a fault interval: no fault runs in the run's last interval),
//! on a fault answered otherwise than expected, and on a server that is not healthy at the end
//! or does not stop cleanly.

use super::serve::{connect, content_type, percentile, read_response, request, Answer};
use crate::geometry::Action;
use anyhow::Context;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt, BufReader};

/// RSS may grow less than this over the run (per cent of the RSS after the warm-up).
pub const TARGET_RSS_GROWTH_PCT: f64 = 5.0;

/// The environment the soak's episodes walk: the view at each state and where each action
/// leads from it.
pub struct SoakWorld {
    pub states: usize,
    view: Box<dyn Fn(usize) -> anyhow::Result<Vec<u8>> + Send + Sync>,
    next: Box<dyn Fn(usize, Action) -> Option<usize> + Send + Sync>,
}

impl SoakWorld {
    /// `view(state)`: the encoded image (PNG or JPEG) seen at a state; `next(state, action)`:
    /// the state it leads to, `None` where it is blocked.
    pub fn new(
        states: usize,
        view: impl Fn(usize) -> anyhow::Result<Vec<u8>> + Send + Sync + 'static,
        next: impl Fn(usize, Action) -> Option<usize> + Send + Sync + 'static,
    ) -> Self {
        Self { states, view: Box::new(view), next: Box::new(next) }
    }

    /// A Freedoom export's grid states: their views (read from disk when visited) and the
    /// engine's transitions.
    pub fn from_export(dir: &Path) -> anyhow::Result<Self> {
        let export = Arc::new(crate::dataset::export::ExportDir::open(dir)?);
        anyhow::ensure!(export.has_grid_images(), "{}: the export has no grid images (made with --no-grid-images?): the soak's episodes step with them", dir.display());
        let images = export.grid_images()?;
        let root = export.root.join("grid");
        let e = export.clone();
        Ok(Self::new(
            export.states.len(),
            move |s| {
                let p = root.join(&images[s]);
                std::fs::read(&p).map_err(|err| anyhow::anyhow!("{}: {err}", p.display()))
            },
            move |s, a| e.next(s, a),
        ))
    }
}

/// What to run and how the server under test is started.
#[derive(Debug, Clone)]
pub struct SoakConfig {
    /// The `vloc` executable run as the server (`vloc serve`).
    pub exe: PathBuf,
    /// The `vloc serve` arguments naming what it serves (`--index`, `--map`, `--estimator`,
    /// ...); the soak adds the address, the limits below and `--drain-s 0`.
    pub serve_args: Vec<String>,
    /// The measured run, after the warm-up.
    pub duration: Duration,
    /// Traffic before the run: the RSS baseline is taken at its end.
    pub warmup: Duration,
    pub clients: usize,
    pub fault_every: Duration,
    /// The server's `--max-connections`, `--max-episodes`, `--read-timeout-s` and
    /// `--body-limit-mib` (the faults are sized from them).
    pub max_connections: usize,
    pub max_episodes: usize,
    pub read_timeout: Duration,
    pub body_limit_mib: usize,
    /// Rounds of the bad-input burst (each round sends every kind of bad input once).
    pub burst_rounds: usize,
    /// How long the full episode table is held.
    pub full_hold: Duration,
    pub seed: u64,
}

impl SoakConfig {
    fn check(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.clients >= 1, "clients: expected at least 1");
        anyhow::ensure!(self.max_connections > self.clients + 1, "max connections {}: expected more than the clients ({}) + 1, so the storm has slots to take", self.max_connections, self.clients);
        anyhow::ensure!(self.max_episodes > self.clients, "max episodes {}: expected more than the clients ({}), each of which holds one episode at a time", self.max_episodes, self.clients);
        anyhow::ensure!(!self.duration.is_zero() && !self.fault_every.is_zero(), "the run and the fault interval must be longer than 0 s");
        anyhow::ensure!(self.body_limit_mib >= 1, "body limit: expected at least 1 MiB");
        Ok(())
    }
}

/// One route of the traffic (or one fault's requests).
#[derive(Debug, Clone, Serialize)]
pub struct RouteRow {
    pub route: String,
    pub requests: usize,
    /// Over every answered request (any status).
    pub p50_ms: f64,
    pub p99_ms: f64,
    /// Status code (or `transport`: no answer, the connection failed) -> count.
    pub answers: BTreeMap<String, usize>,
}

/// One injected fault and how it was answered.
#[derive(Debug, Clone, Serialize)]
pub struct FaultRow {
    pub kind: String,
    /// Start, seconds from the start of the run (after the warm-up).
    pub at_s: f64,
    pub seconds: f64,
    /// Requests (or connections, for the storm) sent.
    pub sent: usize,
    /// Status (or `cut`: a connection closed by the server with no answer, `transport`) -> count.
    pub answers: BTreeMap<String, usize>,
    pub expected: String,
    /// Answers other than the expected ones.
    pub unexpected: usize,
    pub ok: bool,
    pub note: String,
}

/// A 5xx answer.
#[derive(Debug, Clone, Serialize)]
pub struct ServerError {
    pub at_s: f64,
    pub route: String,
    pub status: u16,
    pub message: String,
    pub during_saturation: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    pub seconds: f64,
    pub warmup_s: f64,
    pub clients: usize,
    pub fault_every_s: f64,
    /// Every request of the traffic and the faults, warm-up included (a storm connection
    /// counts as one).
    pub requests: usize,
    /// `2xx`, `4xx`, `5xx`, `transport`, `cut` -> count.
    pub by_class: BTreeMap<String, usize>,
    /// Every status -> count.
    pub answers: BTreeMap<String, usize>,
    /// The traffic's routes.
    pub routes: Vec<RouteRow>,
    pub faults: Vec<FaultRow>,
    /// (fault kind, start s, end s) of the storms and full tables.
    pub saturation_windows: Vec<(String, f64, f64)>,
    pub server_errors_during_saturation: usize,
    pub server_errors_outside: usize,
    /// The 5xx answers (the first 100).
    pub server_errors: Vec<ServerError>,
    /// The server process's RSS at the end of the warm-up and at the end of the run: medians
    /// of the 1-s samples over `rss_window_s` (half a fault interval, at most 30 s).
    pub rss_window_s: f64,
    pub rss_start_mib: f64,
    pub rss_end_mib: f64,
    pub rss_max_mib: f64,
    pub rss_growth_pct: f64,
    /// (seconds from the start of the run, MiB) every second, warm-up included (negative times).
    pub rss_mib: Vec<(f64, f64)>,
    pub server_pid: u32,
    pub server_exit: String,
    pub loadavg_start: f64,
    pub loadavg_end: f64,
    /// Why the soak failed (empty: it passed).
    pub failures: Vec<String>,
    pub passed: bool,
}

/// The server under test: a child `vloc serve` on an ephemeral loopback port.
struct Child {
    child: std::process::Child,
    addr: SocketAddr,
    /// The last lines of its stderr (for the failure messages).
    log: Arc<Mutex<VecDeque<String>>>,
}

impl Child {
    fn start(cfg: &SoakConfig) -> anyhow::Result<Self> {
        let mut cmd = std::process::Command::new(&cfg.exe);
        cmd.arg("serve").args(&cfg.serve_args).args([
            "--addr".to_string(),
            "127.0.0.1:0".into(),
            "--max-connections".into(),
            cfg.max_connections.to_string(),
            "--max-episodes".into(),
            cfg.max_episodes.to_string(),
            "--read-timeout-s".into(),
            cfg.read_timeout.as_secs_f64().to_string(),
            "--body-limit-mib".into(),
            cfg.body_limit_mib.to_string(),
            "--drain-s".into(),
            "0".into(),
        ]);
        cmd.stdin(std::process::Stdio::null()).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped());
        let mut child = cmd.spawn().with_context(|| format!("starting {} serve", cfg.exe.display()))?;
        let stderr = child.stderr.take().context("the server's stderr")?;
        let log = Arc::new(Mutex::new(VecDeque::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let l = log.clone();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(a) = line.strip_prefix("vloc: serving on http://") {
                    let _ = tx.send(a.trim().to_string());
                }
                let mut l = l.lock().expect("server log");
                l.push_back(line);
                if l.len() > 100 {
                    l.pop_front();
                }
            }
        });
        let mut me = Self { child, addr: "127.0.0.1:0".parse().expect("static address"), log };
        // Loading the index, the extractor and the map takes seconds; a loaded machine more.
        let deadline = Instant::now() + Duration::from_secs(300);
        loop {
            match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(a) => {
                    me.addr = a.parse().with_context(|| format!("the server's address line: {a:?}"))?;
                    return Ok(me);
                }
                Err(_) => {
                    if let Some(st) = me.child.try_wait()? {
                        std::thread::sleep(Duration::from_millis(100));
                        anyhow::bail!("vloc serve exited ({st}) before serving:\n{}", me.tail(20));
                    }
                    if Instant::now() > deadline {
                        anyhow::bail!("vloc serve did not start serving within 300 s:\n{}", me.tail(20));
                    }
                }
            }
        }
    }

    fn tail(&self, n: usize) -> String {
        let l = self.log.lock().expect("server log");
        l.iter().skip(l.len().saturating_sub(n)).cloned().collect::<Vec<_>>().join("\n")
    }

    /// SIGTERM, then its exit status (killed after 30 s).
    fn stop(&mut self) -> String {
        // SAFETY: kill only sends a signal to our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            match self.child.try_wait() {
                Ok(Some(st)) => return st.to_string(),
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                _ => {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    return "did not stop within 30 s of SIGTERM: killed".into();
                }
            }
        }
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

#[derive(Default)]
struct Tally {
    answers: BTreeMap<String, usize>,
    lat: Vec<f64>,
}

/// Everything answered, as it is answered.
struct Rec {
    t0: Instant,
    routes: Mutex<BTreeMap<String, Tally>>,
    errors: Mutex<Vec<ServerError>>,
    /// Saturation windows open now (storm, full table).
    saturating: AtomicUsize,
    windows: Mutex<Vec<(String, f64, f64)>>,
}

impl Rec {
    fn new(t0: Instant) -> Self {
        Self { t0, routes: Default::default(), errors: Default::default(), saturating: AtomicUsize::new(0), windows: Default::default() }
    }

    fn now_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn count(&self, route: &str, key: &str, ms: Option<f64>) {
        let mut r = self.routes.lock().expect("tallies");
        let t = r.entry(route.to_string()).or_default();
        *t.answers.entry(key.to_string()).or_default() += 1;
        if let Some(ms) = ms {
            t.lat.push(ms);
        }
    }

    fn answered(&self, route: &str, a: Answer, ms: f64, body: &[u8]) {
        self.count(route, &a.status.to_string(), Some(ms));
        if a.status >= 500 {
            let message = serde_json::from_slice::<serde_json::Value>(body)
                .ok()
                .and_then(|v| v["error"]["message"].as_str().map(str::to_string))
                .unwrap_or_else(|| String::from_utf8_lossy(&body[..body.len().min(200)]).into_owned());
            let during_saturation = a.status == 503 && self.saturating.load(Ordering::SeqCst) > 0;
            self.errors.lock().expect("errors").push(ServerError { at_s: self.now_s(), route: route.to_string(), status: a.status, message, during_saturation });
        }
    }

    fn begin_saturation(&self) -> f64 {
        self.saturating.fetch_add(1, Ordering::SeqCst);
        self.now_s()
    }

    /// Closes a window a second after its fault ended (answers still in flight).
    async fn end_saturation(&self, kind: &str, start: f64) {
        tokio::time::sleep(Duration::from_secs(1)).await;
        self.saturating.fetch_sub(1, Ordering::SeqCst);
        self.windows.lock().expect("windows").push((kind.to_string(), start, self.now_s()));
    }
}

/// A keep-alive connection that reconnects when the server closes it, recording every answer.
struct Client {
    addr: SocketAddr,
    rec: Arc<Rec>,
    conn: Option<BufReader<tokio::net::TcpStream>>,
    buf: Vec<u8>,
}

impl Client {
    fn new(addr: SocketAddr, rec: Arc<Rec>) -> Self {
        Self { addr, rec, conn: None, buf: Vec::new() }
    }

    /// One request recorded under `route`; `None` when there was no answer.
    async fn call(&mut self, route: &str, method: &str, path: &str, ct: &str, body: &[u8]) -> Option<Answer> {
        let t = Instant::now();
        if self.conn.is_none() {
            match connect(self.addr).await {
                Ok(c) => self.conn = Some(c),
                Err(_) => {
                    self.rec.count(route, "transport", None);
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    return None;
                }
            }
        }
        let conn = self.conn.as_mut().expect("connected above");
        match request(conn, method, path, ct, body, &mut self.buf).await {
            Ok(a) => {
                self.rec.answered(route, a, t.elapsed().as_secs_f64() * 1e3, &self.buf);
                if a.close {
                    self.conn = None;
                }
                Some(a)
            }
            Err(_) => {
                self.rec.count(route, "transport", None);
                self.conn = None;
                None
            }
        }
    }

    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.buf).unwrap_or(serde_json::Value::Null)
    }
}

/// What the clients and the faults share.
struct Ctx {
    addr: SocketAddr,
    cfg: SoakConfig,
    rec: Arc<Rec>,
    world: SoakWorld,
    images: Vec<Vec<u8>>,
    /// The server's graph states (goals and plan ends are drawn from them).
    server_states: usize,
    /// Goals of `/plan`, few enough that their trees are cached during the warm-up.
    plan_goals: Vec<usize>,
    /// A whole JPEG and a whole PNG of a query view (the bad inputs are cut from them).
    jpeg: Vec<u8>,
    png: Vec<u8>,
}

const LOCALIZE: &str = "POST /localize";
const PLAN: &str = "POST /plan";
const CREATE: &str = "POST /episodes";
const STEP: &str = "POST /episodes/{id}/step";
const DELETE: &str = "DELETE /episodes/{id}";

/// One traffic client until `stop`: localize 50 %, plan 25 %, an episode 25 %.
async fn traffic(ctx: Arc<Ctx>, i: usize, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(ctx.cfg.seed.wrapping_mul(1000).wrapping_add(i as u64));
    let mut c = Client::new(ctx.addr, ctx.rec.clone());
    while !stop.load(Ordering::Relaxed) {
        let pick: f64 = rng.random();
        if pick < 0.5 {
            let body = &ctx.images[rng.random_range(0..ctx.images.len())];
            c.call(LOCALIZE, "POST", "/localize", content_type(body), body).await;
        } else if pick < 0.75 {
            let (from, to) = (rng.random_range(0..ctx.server_states), ctx.plan_goals[rng.random_range(0..ctx.plan_goals.len())]);
            let body = serde_json::json!({"from": {"state": from}, "to": {"state": to}}).to_string();
            c.call(PLAN, "POST", "/plan", "application/json", body.as_bytes()).await;
        } else {
            let goal = rng.random_range(0..ctx.server_states);
            let body = serde_json::json!({"goal": {"state": goal}}).to_string();
            if c.call(CREATE, "POST", "/episodes", "application/json", body.as_bytes()).await.map(|a| a.status) != Some(201) {
                continue;
            }
            let Some(id) = c.json()["id"].as_str().map(str::to_string) else { continue };
            let (mut at, mut moved) = (rng.random_range(0..ctx.world.states), true);
            for seq in 0..rng.random_range(5..=20usize) {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let view = (ctx.world.view)(at)?;
                let path = format!("/episodes/{id}/step?seq={seq}&last_action_ok={moved}");
                if c.call(STEP, "POST", &path, content_type(&view), &view).await.map(|a| a.status) != Some(200) {
                    break;
                }
                let out = c.json();
                let Ok(action) = out["action"].as_str().unwrap_or("").parse::<Action>() else { break };
                match (ctx.world.next)(at, action) {
                    Some(n) => (at, moved) = (n, true),
                    None => moved = false,
                }
                if out["arrived"].as_bool() == Some(true) {
                    break;
                }
            }
            c.call(DELETE, "DELETE", &format!("/episodes/{id}"), "", b"").await;
        }
    }
    Ok(())
}

/// A fault's answers against what it expected.
struct Outcome {
    sent: usize,
    answers: BTreeMap<String, usize>,
    unexpected: usize,
}

impl Outcome {
    fn new() -> Self {
        Self { sent: 0, answers: BTreeMap::new(), unexpected: 0 }
    }
    fn saw(&mut self, key: &str, expected: bool) {
        self.sent += 1;
        *self.answers.entry(key.to_string()).or_default() += 1;
        if !expected {
            self.unexpected += 1;
        }
    }
    fn status(&mut self, a: Option<Answer>, expected: u16) {
        match a {
            Some(a) => self.saw(&a.status.to_string(), a.status == expected),
            None => self.saw("transport", false),
        }
    }
}

/// `POST path` of `body` on a fresh connection, the body written while the answer is read (a
/// body over the limit may be answered before it is all sent).
async fn send_while_reading(ctx: &Ctx, route: &str, path: &str, ct: &str, body: Vec<u8>) -> Option<Answer> {
    let t = Instant::now();
    let Ok(s) = tokio::net::TcpStream::connect(ctx.addr).await else {
        ctx.rec.count(route, "transport", None);
        return None;
    };
    let _ = s.set_nodelay(true);
    let (r, mut w) = s.into_split();
    let head = format!("POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ct}\r\nContent-Length: {}\r\n\r\n", body.len());
    let writer = tokio::spawn(async move {
        w.write_all(head.as_bytes()).await?;
        w.write_all(&body).await?;
        Ok::<_, std::io::Error>(w)
    });
    let mut r = BufReader::new(r);
    let mut buf = Vec::new();
    let limit = ctx.cfg.read_timeout * 2 + Duration::from_secs(5);
    let a = tokio::time::timeout(limit, read_response(&mut r, &mut buf)).await;
    writer.abort();
    match a {
        Ok(Ok(a)) => {
            ctx.rec.answered(route, a, t.elapsed().as_secs_f64() * 1e3, &buf);
            Some(a)
        }
        _ => {
            ctx.rec.count(route, "transport", None);
            None
        }
    }
}

/// A burst of bad inputs, every kind `burst_rounds` times, each expecting its 4xx.
async fn bad_inputs(ctx: &Ctx) -> (Outcome, String) {
    const ROUTE: &str = "fault: bad inputs";
    let mut c = Client::new(ctx.addr, ctx.rec.clone());
    let mut o = Outcome::new();
    // An episode for the bad step (a full table would make it 429: the faults do not overlap).
    let created = c.call(ROUTE, "POST", "/episodes", "application/json", br#"{"goal": {"state": 0}}"#).await;
    let id = match created {
        Some(a) if a.status == 201 => c.json()["id"].as_str().map(str::to_string),
        _ => None,
    };
    o.status(created, 201);
    let cut_jpeg = ctx.jpeg[..ctx.jpeg.len() / 3].to_vec();
    let cut_png = ctx.png[..ctx.png.len() / 2].to_vec();
    let mut oversized = ctx.jpeg.clone();
    oversized.resize((ctx.cfg.body_limit_mib << 20) + 1, 0);
    let mut cases: Vec<(&str, String, &str, Vec<u8>, u16)> = vec![
        ("truncated JPEG", "/localize".into(), "image/jpeg", cut_jpeg.clone(), 415),
        ("truncated PNG", "/localize".into(), "image/png", cut_png, 415),
        ("wrong content type", "/localize".into(), "text/plain", ctx.jpeg.clone(), 415),
        ("bad JSON plan", "/plan".into(), "application/json", br#"{"from": {"state": 0}, "to": {"state": "#.to_vec(), 400),
        ("bad JSON episode", "/episodes".into(), "application/json", br#"{"goal": {"pose": {"x": 1e999, "#.to_vec(), 400),
    ];
    if let Some(id) = &id {
        cases.push(("truncated JPEG step", format!("/episodes/{id}/step"), "image/jpeg", cut_jpeg, 415));
    }
    let mut wrong = Vec::new();
    for _ in 0..ctx.cfg.burst_rounds.max(1) {
        for (name, path, ct, body, expected) in &cases {
            let a = c.call(ROUTE, "POST", path, ct, body).await;
            if a.map(|a| a.status) != Some(*expected) {
                wrong.push(format!("{name}: {:?}", a.map(|a| a.status)));
            }
            o.status(a, *expected);
        }
        let a = send_while_reading(ctx, ROUTE, "/localize", "image/jpeg", oversized.clone()).await;
        if a.map(|a| a.status) != Some(413) {
            wrong.push(format!("oversized body: {:?}", a.map(|a| a.status)));
        }
        o.status(a, 413);
    }
    if let Some(id) = &id {
        let a = c.call(ROUTE, "DELETE", &format!("/episodes/{id}"), "", b"").await;
        o.status(a, 204);
    }
    let mut note = format!("{} kinds x {} rounds", cases.len() + 1, ctx.cfg.burst_rounds.max(1));
    if id.is_none() {
        note.push_str("; no episode for the bad step: its create was not answered 201");
    }
    if !wrong.is_empty() {
        wrong.truncate(5);
        note.push_str(&format!("; unexpected: {}", wrong.join(", ")));
    }
    (o, note)
}

/// How a storm connection ended.
enum Dribble {
    /// Answered (503 over the cap) and closed: the status and the envelope's code.
    Answered(u16, String),
    /// Closed by the server without an answer (or with a 408) after this long.
    Cut(Duration),
    /// Still open at the limit.
    Held,
    ConnectFailed,
}

/// One slow client: a request head dribbled a byte every 500 ms until the server closes.
async fn dribble(addr: SocketAddr, limit: Duration) -> Dribble {
    let t = Instant::now();
    let Ok(mut s) = tokio::net::TcpStream::connect(addr).await else { return Dribble::ConnectFailed };
    let _ = s.write_all(b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ").await;
    let mut got = Vec::new();
    let mut b = [0u8; 4096];
    loop {
        if t.elapsed() > limit {
            return Dribble::Held;
        }
        match tokio::time::timeout(Duration::from_millis(500), s.read(&mut b)).await {
            Ok(Ok(n)) if n > 0 => got.extend_from_slice(&b[..n]),
            Ok(_) => break,
            Err(_) => {
                // Nothing yet: one more byte of the header value (a write error means closed).
                if s.write_all(b"x").await.is_err() && got.is_empty() {
                    break;
                }
            }
        }
    }
    let text = String::from_utf8_lossy(&got);
    let status: u16 = text.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    match status {
        0 | 408 => Dribble::Cut(t.elapsed()),
        s => {
            let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
            let code = serde_json::from_str::<serde_json::Value>(body).ok().and_then(|v| v["error"]["code"].as_str().map(str::to_string)).unwrap_or_default();
            Dribble::Answered(s, code)
        }
    }
}

/// More slow connections than the cap, all at once: those over it must get 503 with the
/// envelope, the others be cut at the read timeout.
async fn storm(ctx: &Ctx) -> (Outcome, String) {
    const ROUTE: &str = "fault: slow-client storm";
    let start = ctx.rec.begin_saturation();
    let n = ctx.cfg.max_connections + 8;
    let limit = ctx.cfg.read_timeout * 2 + Duration::from_secs(5);
    let tasks: Vec<_> = (0..n).map(|_| tokio::spawn(dribble(ctx.addr, limit))).collect();
    let mut o = Outcome::new();
    let (mut refused, mut cut, mut late, mut slowest) = (0, 0, 0, Duration::ZERO);
    // The head timer starts at the connection's first wait; answering the 503 may take the
    // refusing task a read's 200 ms, and a loaded machine its scheduling.
    let cut_by = ctx.cfg.read_timeout + Duration::from_secs(3);
    for t in tasks {
        match t.await {
            Ok(Dribble::Answered(503, code)) if code == "unavailable" => {
                refused += 1;
                ctx.rec.answered(ROUTE, Answer { status: 503, close: true }, 0.0, br#"{"error": {"message": "too many open connections"}}"#);
                o.saw("503", true);
            }
            Ok(Dribble::Answered(s, code)) => {
                ctx.rec.answered(ROUTE, Answer { status: s, close: true }, 0.0, code.as_bytes());
                o.saw(&s.to_string(), false);
            }
            Ok(Dribble::Cut(after)) => {
                cut += 1;
                slowest = slowest.max(after);
                ctx.rec.count(ROUTE, "cut", None);
                if after > cut_by {
                    late += 1;
                }
                o.saw("cut", after <= cut_by);
            }
            Ok(Dribble::Held) => {
                ctx.rec.count(ROUTE, "held", None);
                o.saw("held", false);
            }
            Ok(Dribble::ConnectFailed) | Err(_) => {
                ctx.rec.count(ROUTE, "transport", None);
                o.saw("transport", false);
            }
        }
    }
    if refused == 0 {
        // Over the cap by design: no refusal means the cap was not enforced.
        o.unexpected += 1;
    }
    ctx.rec.end_saturation("slow-client storm", start).await;
    let note = format!("{n} connections: {refused} refused at the cap, {cut} cut after at most {:.1} s (read timeout {:.1} s){}", slowest.as_secs_f64(), ctx.cfg.read_timeout.as_secs_f64(), if late > 0 { format!(", {late} late") } else { String::new() });
    (o, note)
}

/// Episodes created up to the cap and held (topped up as the traffic frees slots), so creates
/// get 429; then deleted, after which a create succeeds again.
async fn full_table(ctx: &Ctx) -> (Outcome, String) {
    const ROUTE: &str = "fault: full episode table";
    let start = ctx.rec.begin_saturation();
    let mut c = Client::new(ctx.addr, ctx.rec.clone());
    let mut o = Outcome::new();
    let mut ids = Vec::new();
    let body = br#"{"goal": {"state": 0}}"#;
    let (mut refused, mut full) = (0usize, false);
    for _ in 0..ctx.cfg.max_episodes + 8 {
        if matches!(create(&mut c, &mut o, &mut ids, body).await, Some(429 | 503)) {
            full = true;
            refused += 1;
            break;
        }
    }
    let held = ids.len();
    let until = Instant::now() + ctx.cfg.full_hold;
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(250)).await;
        if matches!(create(&mut c, &mut o, &mut ids, body).await, Some(429 | 503)) {
            refused += 1;
        }
    }
    let mut deleted = 0;
    for id in std::mem::take(&mut ids) {
        let a = c.call(ROUTE, "DELETE", &format!("/episodes/{id}"), "", b"").await;
        deleted += usize::from(a.map(|a| a.status) == Some(204));
        o.status(a, 204);
    }
    // The slots are free again.
    let again = create(&mut c, &mut o, &mut ids, body).await;
    if again != Some(201) {
        o.unexpected += 1;
    }
    for id in std::mem::take(&mut ids) {
        let a = c.call(ROUTE, "DELETE", &format!("/episodes/{id}"), "", b"").await;
        o.status(a, 204);
    }
    if !full {
        o.unexpected += 1;
    }
    ctx.rec.end_saturation("full episode table", start).await;
    let note = format!(
        "{held} created to fill the table (cap {}), {refused} creates refused while full, {deleted} deleted; a create afterwards: {}",
        ctx.cfg.max_episodes,
        again.map_or("no answer".into(), |s| s.to_string())
    );
    (o, note)
}

/// One create of the full-table fault: its status (`None`: no answer).
async fn create(c: &mut Client, o: &mut Outcome, ids: &mut Vec<String>, body: &[u8]) -> Option<u16> {
    let a = c.call("fault: full episode table", "POST", "/episodes", "application/json", body).await;
    match a.map(|a| a.status) {
        Some(201) => {
            if let Some(id) = c.json()["id"].as_str() {
                ids.push(id.to_string());
            }
            o.saw("201", true);
        }
        // Full: 429 from the table (503 would be a store that cannot be reached).
        Some(s @ (429 | 503)) => o.saw(&s.to_string(), true),
        Some(s) => o.saw(&s.to_string(), false),
        None => o.saw("transport", false),
    }
    a.map(|a| a.status)
}

/// The faults in turn, one every `fault_every` from `run0`, each with its whole interval
/// before `end` (the run ends on an interval of plain traffic).
async fn injector(ctx: Arc<Ctx>, run0: Instant, end: Instant) -> Vec<FaultRow> {
    let mut rows = Vec::new();
    for k in 1u32.. {
        let at = run0 + ctx.cfg.fault_every * k;
        if at + ctx.cfg.fault_every > end {
            break;
        }
        tokio::time::sleep_until(at.into()).await;
        let t = Instant::now();
        let at_s = (t - run0).as_secs_f64();
        let (kind, expected, (o, note)) = match (k - 1) % 3 {
            0 => ("bad inputs", "415 (truncated JPEG/PNG, wrong type), 413 (oversized), 400 (bad JSON), 201/204 (its episode)", bad_inputs(&ctx).await),
            1 => ("slow-client storm", "503 over the cap, the rest cut at the read timeout", storm(&ctx).await),
            _ => ("full episode table", "201 up to the cap, then 429; 204 deletes; 201 after", full_table(&ctx).await),
        };
        rows.push(FaultRow {
            kind: kind.into(),
            at_s,
            seconds: t.elapsed().as_secs_f64(),
            sent: o.sent,
            ok: o.unexpected == 0 && o.sent > 0,
            answers: o.answers,
            expected: expected.into(),
            unexpected: o.unexpected,
            note,
        });
    }
    rows
}

fn class(key: &str) -> String {
    match key.as_bytes().first() {
        Some(d @ b'1'..=b'5') => format!("{}xx", *d as char),
        _ => key.to_string(),
    }
}

/// The RSS figures are medians over this long at the end of the warm-up and of the run: half
/// a fault interval (no fault runs in the run's last one), at most 30 s and the warm-up.
fn rss_window(cfg: &SoakConfig) -> Duration {
    (cfg.fault_every / 2).min(Duration::from_secs(30)).min(cfg.warmup).max(Duration::from_secs(1))
}

/// Run the soak: start the server, warm up, run with the faults, stop the server, report.
/// `images` are the encoded query images `/localize` is sent.
pub fn run(cfg: &SoakConfig, world: SoakWorld, images: Vec<Vec<u8>>) -> anyhow::Result<SoakReport> {
    cfg.check()?;
    anyhow::ensure!(!images.is_empty(), "no query images");
    anyhow::ensure!(world.states > 0, "the episodes' world has no states");
    let img = crate::util::decode_image(&images[0], u64::MAX).context("decoding the first query image")?;
    let encode = |f: image::ImageFormat| -> anyhow::Result<Vec<u8>> {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, f)?;
        Ok(out.into_inner())
    };
    let (jpeg, png) = (encode(image::ImageFormat::Jpeg)?, encode(image::ImageFormat::Png)?);
    let loadavg_start = crate::util::loadavg()[0];
    let mut server = Child::start(cfg)?;
    let rt = crate::server::runtime()?;
    let addr = server.addr;
    let server_states = rt.block_on(async {
        let mut c = BufReader::new(tokio::net::TcpStream::connect(addr).await?);
        let mut buf = Vec::new();
        let a = request(&mut c, "GET", "/readyz", "", b"", &mut buf).await?;
        anyhow::ensure!(a.status == 200, "GET /readyz: HTTP {}", a.status);
        let v: serde_json::Value = serde_json::from_slice(&buf)?;
        v["map"]["states"].as_u64().map(|n| n as usize).context("the server has no map (--map none?): the soak's plans and episodes need one")
    })?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let plan_goals = (0..16).map(|_| rng.random_range(0..server_states)).collect();
    let t0 = Instant::now();
    let run0 = t0 + cfg.warmup;
    let rec = Arc::new(Rec::new(run0));
    let ctx = Arc::new(Ctx { addr, cfg: cfg.clone(), rec: rec.clone(), world, images, server_states, plan_goals, jpeg, png });
    let stop = Arc::new(AtomicBool::new(false));
    let pid = server.child.id();
    let rss_of = move || crate::util::pid_status_kib(pid, "VmRSS:").map_or(f64::NAN, |k| k / 1024.0);

    let (faults, rss_series, rss_start, rss_end, healthy, traffic_error) = rt.block_on(async {
        let clients: Vec<_> = (0..cfg.clients).map(|i| tokio::spawn(traffic(ctx.clone(), i, stop.clone()))).collect();
        let series = Arc::new(Mutex::new(Vec::new()));
        let sampler = {
            let (series, stop) = (series.clone(), stop.clone());
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs(1));
                while !stop.load(Ordering::Relaxed) {
                    tick.tick().await;
                    let t = Instant::now().checked_duration_since(run0).map_or_else(|| -(run0 - Instant::now()).as_secs_f64(), |d| d.as_secs_f64());
                    series.lock().expect("rss series").push((t, rss_of()));
                }
            })
        };
        let end = run0 + cfg.duration;
        let faults = injector(ctx.clone(), run0, end).await;
        tokio::time::sleep_until(end.into()).await;
        // Both figures under the same traffic: the medians of the samples over the last
        // `window` of the warm-up and of the run (the live memory of 16 requests in flight
        // moves a single sample by several MiB).
        let window = rss_window(cfg).as_secs_f64();
        let med = |from: f64, to: f64| {
            let v: Vec<f64> = series.lock().expect("rss series").iter().filter(|s| s.0 >= from && s.0 <= to && s.1.is_finite()).map(|s| s.1).collect();
            crate::util::median(&v)
        };
        let rss_start = med(-window, 0.0);
        let rss_end = med(cfg.duration.as_secs_f64() - window, cfg.duration.as_secs_f64());
        let mut probe = Client::new(addr, Arc::new(Rec::new(run0)));
        let healthy = probe.call("probe", "GET", "/healthz", "", b"").await.map(|a| a.status) == Some(200);
        stop.store(true, Ordering::Relaxed);
        let mut traffic_error = None;
        for c in clients {
            match tokio::time::timeout(Duration::from_secs(60), c).await {
                Ok(Ok(Ok(()))) => {}
                Ok(Ok(Err(e))) => traffic_error = Some(format!("{e:#}")),
                Ok(Err(e)) => traffic_error = Some(format!("a traffic client failed: {e}")),
                Err(_) => traffic_error = Some("a traffic client did not finish within 60 s of the end".into()),
            }
        }
        let _ = sampler.await;
        let s = std::mem::take(&mut *series.lock().expect("rss series"));
        (faults, s, rss_start, rss_end, healthy, traffic_error)
    });
    let seconds = run0.elapsed().as_secs_f64();
    let server_exit = server.stop();
    let clean_exit = server_exit == "exit status: 0";
    if let Some(e) = traffic_error {
        anyhow::bail!("the soak's traffic stopped: {e}");
    }

    let tallies = std::mem::take(&mut *rec.routes.lock().expect("tallies"));
    let mut answers: BTreeMap<String, usize> = BTreeMap::new();
    let mut by_class: BTreeMap<String, usize> = BTreeMap::new();
    let mut routes = Vec::new();
    for (route, t) in &tallies {
        for (k, n) in &t.answers {
            *answers.entry(k.clone()).or_default() += n;
            *by_class.entry(class(k)).or_default() += n;
        }
        if !route.starts_with("fault: ") {
            let mut lat = t.lat.clone();
            lat.sort_by(f64::total_cmp);
            routes.push(RouteRow { route: route.clone(), requests: t.answers.values().sum(), p50_ms: percentile(&lat, 0.5), p99_ms: percentile(&lat, 0.99), answers: t.answers.clone() });
        }
    }
    let order = [LOCALIZE, PLAN, CREATE, STEP, DELETE];
    routes.sort_by_key(|r| order.iter().position(|o| *o == r.route).unwrap_or(order.len()));
    let errors = std::mem::take(&mut *rec.errors.lock().expect("errors"));
    let during = errors.iter().filter(|e| e.during_saturation).count();
    let outside = errors.len() - during;
    let rss_max = rss_series.iter().map(|s| s.1).fold(f64::NAN, f64::max);
    let rss_growth_pct = (rss_end - rss_start) / rss_start * 100.0;

    let mut failures = Vec::new();
    if outside > 0 {
        let first: Vec<String> = errors.iter().filter(|e| !e.during_saturation).take(3).map(|e| format!("{} {} at {:.1} s: {}", e.status, e.route, e.at_s, e.message)).collect();
        failures.push(format!("{outside} 5xx outside the injected saturation (first: {})", first.join("; ")));
    }
    if !(rss_growth_pct < TARGET_RSS_GROWTH_PCT) {
        failures.push(format!("RSS grew {rss_growth_pct:.1} % ({rss_start:.1} -> {rss_end:.1} MiB; target < {TARGET_RSS_GROWTH_PCT} %)"));
    }
    for f in faults.iter().filter(|f| !f.ok) {
        failures.push(format!("fault {} at {:.0} s: {} unexpected answers ({:?}; {})", f.kind, f.at_s, f.unexpected, f.answers, f.note));
    }
    if faults.is_empty() {
        failures.push("no fault was injected (the run is shorter than two fault intervals)".into());
    }
    if routes.iter().all(|r| r.answers.keys().all(|k| !k.starts_with('2'))) {
        failures.push("the traffic got no 2xx answer".into());
    }
    if !healthy {
        failures.push("GET /healthz did not answer 200 at the end".into());
    }
    if !clean_exit {
        failures.push(format!("the server did not exit cleanly on SIGTERM: {server_exit}\n{}", server.tail(20)));
    }
    let windows = std::mem::take(&mut *rec.windows.lock().expect("windows"));
    Ok(SoakReport {
        seconds,
        warmup_s: cfg.warmup.as_secs_f64(),
        clients: cfg.clients,
        fault_every_s: cfg.fault_every.as_secs_f64(),
        requests: answers.values().sum(),
        by_class,
        answers,
        routes,
        faults,
        saturation_windows: windows,
        server_errors_during_saturation: during,
        server_errors_outside: outside,
        server_errors: errors.into_iter().take(100).collect(),
        rss_window_s: rss_window(cfg).as_secs_f64(),
        rss_start_mib: rss_start,
        rss_end_mib: rss_end,
        rss_max_mib: rss_max,
        rss_growth_pct,
        rss_mib: rss_series,
        server_pid: pid,
        server_exit,
        loadavg_start,
        loadavg_end: crate::util::loadavg()[0],
        passed: failures.is_empty(),
        failures,
    })
}
