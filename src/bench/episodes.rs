//! `vloc bench episodes`: what keeping episodes in Redis adds to a step, next to the in-process
//! store, on the same episodes in one run.
//!
//! The server's state is loaded once per store (the index, the map's graph); the same seeded
//! episodes (start and goal states of an export, goals given as poses) are driven through the
//! service's own step operation (`server::episodes::step`, what `POST /episodes/{id}/step`
//! calls: decode, agent step with its localizations, store) in round-robin order, the
//! observations being the export's grid images. Per step: the wall time and the store's share
//! (read + rebuild, write), its round trips to Redis and the bytes it wrote. Beside them: memory
//! per live episode (process RSS growth per episode in memory; Redis's `MEMORY USAGE` of one
//! episode's key), and the floor under the store's share: after each Redis step, a bare `PING`
//! and a bare `SET` of as many bytes as the step wrote, on a connection of the bench's own.

use crate::server::episodes::{self, CreateEpisode};
use crate::server::service::{Place, PoseIn};
use crate::server::{AppState, ServeConfig};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

/// The target: Redis may add at most this much to the p50 of a step on loopback.
pub const TARGET_ADDED_P50_MS: f64 = 1.0;

#[derive(Debug, Clone)]
pub struct EpisodesBenchConfig {
    pub index: PathBuf,
    pub map: PathBuf,
    /// An export with grid images (the environment).
    pub export: PathBuf,
    /// The shared store to compare with the in-process one.
    pub redis: String,
    pub episodes: usize,
    pub steps: usize,
    pub seed: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StoreRow {
    pub store: String,
    pub steps: usize,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    /// The store's share of a step (read + rebuild + write), p50.
    pub store_p50_ms: f64,
    pub store_p99_ms: f64,
    /// Of the store's share: serialising the state, p50.
    pub encode_p50_ms: f64,
    /// Process RSS growth per live episode (MiB) at its first step (in memory only: the Redis
    /// side's first steps run first and warm the extractor's buffers).
    pub rss_mib_per_episode: Option<f64>,
    /// Round trips to the store per step (mean).
    pub round_trips_per_step: f64,
    /// Bytes written to the store per step (mean).
    pub bytes_out_per_step: f64,
    /// Steps that ran on the state the replica kept (no read).
    pub reused_share: f64,
    /// Redis's own count for one episode's key (bytes), `None` in memory.
    pub stored_bytes: Option<u64>,
    /// Every episode's action sequence (the two stores must agree).
    #[serde(skip)]
    pub actions: Vec<Vec<String>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodesReport {
    pub map_states: usize,
    pub rows: Vec<StoreRow>,
    pub added_p50_ms: f64,
    pub added_p99_ms: f64,
    /// The median of the per-step differences (the same step of the same episode in Redis
    /// minus in memory, taken one right after the other): steadier under a varying machine
    /// load than the difference of the two medians.
    pub added_paired_p50_ms: f64,
    pub added_store_p50_ms: f64,
    /// A bare `PING` to the same Redis, p50 / p99 (ms), timed after each Redis step.
    pub ping_p50_ms: f64,
    pub ping_p99_ms: f64,
    /// A bare `SET` of as many bytes as the step before wrote, p50 / p99 (ms).
    pub write_p50_ms: f64,
    pub write_p99_ms: f64,
    pub target_ok: bool,
    pub same_actions: bool,
    pub loadavg: f64,
}

fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    crate::util::quantile_sorted(&v, q)
}

/// One store's server state and its episodes.
struct Side {
    state: std::sync::Arc<AppState>,
    /// (episode id, env state, last action moved)
    open: Vec<(String, usize, bool)>,
    wall: Vec<f64>,
    in_store: Vec<f64>,
    encode: Vec<f64>,
    trips: Vec<u32>,
    bytes_out: Vec<usize>,
    reused: usize,
    actions: Vec<Vec<String>>,
    rss_mib_per_episode: Option<f64>,
}

fn side(cfg: &EpisodesBenchConfig, store: Option<&str>, export: &crate::dataset::export::ExportDir, rt: &tokio::runtime::Runtime) -> anyhow::Result<Side> {
    let serve = ServeConfig {
        index: cfg.index.clone(),
        map: Some(cfg.map.clone()),
        episodes: store.map(str::to_string),
        max_episodes: cfg.episodes.max(1),
        ..ServeConfig::default()
    };
    let state = AppState::load(serve)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut open = Vec::new();
    for _ in 0..cfg.episodes {
        let (start, goal) = (rng.random_range(0..export.states.len()), rng.random_range(0..export.states.len()));
        let g = export.states[goal].pose;
        let req = CreateEpisode {
            goal: Place { pose: Some(PoseIn { x: g.x, y: g.y, z: g.z, yaw_deg: g.yaw_deg() }), state: None, image: None },
            replan_every: 5,
            belief: None,
            estimator: None,
        };
        let created = rt.block_on(episodes::create(&state, req)).map_err(|e| anyhow::anyhow!("creating an episode: {e}"))?;
        open.push((created.id, start, true));
    }
    let n = open.len();
    Ok(Side { state, open, wall: Vec::new(), in_store: Vec::new(), encode: Vec::new(), trips: Vec::new(), bytes_out: Vec::new(), reused: 0, actions: vec![Vec::new(); n], rss_mib_per_episode: None })
}

/// One step of episode `e` of a side.
fn step_one(side: &mut Side, e: usize, seq: usize, export: &crate::dataset::export::ExportDir, images: &[String], cache: &mut HashMap<usize, axum::body::Bytes>, rt: &tokio::runtime::Runtime) -> anyhow::Result<()> {
    let (id, at, moved) = side.open[e].clone();
    let bytes = match cache.get(&at) {
        Some(b) => b.clone(),
        None => {
            let p = export.root.join("grid").join(&images[at]);
            let b = axum::body::Bytes::from(std::fs::read(&p).map_err(|err| anyhow::anyhow!("{}: {err}", p.display()))?);
            cache.insert(at, b.clone());
            b
        }
    };
    let t = Instant::now();
    let (out, st) = rt.block_on(episodes::step(&side.state, &id, bytes, moved, Some(seq))).map_err(|err| anyhow::anyhow!("step {seq} of {id}: {err}"))?;
    side.wall.push(t.elapsed().as_secs_f64() * 1e3);
    side.in_store.push(st.load_ms + st.save_ms);
    side.encode.push(st.encode_ms);
    side.trips.push(st.round_trips);
    side.bytes_out.push(st.bytes_out);
    side.reused += st.reused as usize;
    let action: crate::geometry::Action = out.action.parse().map_err(|_| anyhow::anyhow!("the server answered action {:?}", out.action))?;
    side.open[e] = match export.next(at, action) {
        Some(n) => (id, n, true),
        None => (id, at, false),
    };
    side.actions[e].push(out.action);
    Ok(())
}

fn row(side: Side, rt: &tokio::runtime::Runtime) -> anyhow::Result<StoreRow> {
    let stored_bytes = match side.open.first() {
        Some((id, _, _)) => side.state.episodes.stored_bytes(id)?,
        None => None,
    };
    for (id, _, _) in &side.open {
        rt.block_on(episodes::remove(&side.state, id)).map_err(|e| anyhow::anyhow!("deleting {id}: {e}"))?;
    }
    let n = side.wall.len().max(1) as f64;
    Ok(StoreRow {
        store: side.state.episodes.kind().into(),
        steps: side.wall.len(),
        round_trips_per_step: side.trips.iter().map(|&t| t as f64).sum::<f64>() / n,
        bytes_out_per_step: side.bytes_out.iter().sum::<usize>() as f64 / n,
        reused_share: side.reused as f64 / n,
        p50_ms: quantile(side.wall.clone(), 0.5),
        p90_ms: quantile(side.wall.clone(), 0.9),
        p99_ms: quantile(side.wall, 0.99),
        store_p50_ms: quantile(side.in_store.clone(), 0.5),
        store_p99_ms: quantile(side.in_store, 0.99),
        encode_p50_ms: quantile(side.encode, 0.5),
        rss_mib_per_episode: side.rss_mib_per_episode,
        stored_bytes,
        actions: side.actions,
    })
}

/// The floor under a Redis step's share: Redis's own round trips, without the agent.
struct Floor {
    conn: redis::Connection,
    ping: Vec<f64>,
    write: Vec<f64>,
}

/// The scratch key of the bare writes.
const FLOOR_KEY: &str = "vloc:bench:floor";

impl Floor {
    fn connect(url: &str) -> anyhow::Result<Self> {
        let conn = redis::Client::open(url)
            .and_then(|c| c.get_connection_with_timeout(std::time::Duration::from_secs(2)))
            .map_err(|e| anyhow::anyhow!("--redis {url}: {e}"))?;
        Ok(Floor { conn, ping: Vec::new(), write: Vec::new() })
    }

    /// One bare PING, then one bare SET of `bytes` bytes.
    fn measure(&mut self, bytes: usize) -> anyhow::Result<()> {
        let t = Instant::now();
        redis::cmd("PING").query::<String>(&mut self.conn)?;
        self.ping.push(t.elapsed().as_secs_f64() * 1e3);
        let payload = vec![0x5au8; bytes];
        let t = Instant::now();
        redis::cmd("SET").arg(FLOOR_KEY).arg(&payload).query::<()>(&mut self.conn)?;
        self.write.push(t.elapsed().as_secs_f64() * 1e3);
        Ok(())
    }

    fn clear(&mut self) -> anyhow::Result<()> {
        redis::cmd("DEL").arg(FLOOR_KEY).query::<()>(&mut self.conn)?;
        Ok(())
    }
}

/// Both stores side by side: each its own server state over the same index and map, the same
/// seeded episodes, every step taken in one store then in the other (the two see the same
/// machine load).
pub fn run(cfg: &EpisodesBenchConfig) -> anyhow::Result<EpisodesReport> {
    let export = crate::dataset::export::ExportDir::open(&cfg.export)?;
    let images = export.grid_images()?;
    let rt = crate::server::runtime()?;
    let mut mem = side(cfg, None, &export, &rt)?;
    let mut redis = side(cfg, Some(&cfg.redis), &export, &rt)?;
    let map_states = mem.state.graph.as_ref().map_or(0, |g| g.state_count());
    let mut cache: HashMap<usize, axum::body::Bytes> = HashMap::new();
    // Memory per live episode in the process: the first step (the initial re-plan, which makes
    // the Markov belief) of every in-process episode, after the Redis side's first steps have
    // warmed the extractor's buffers; the Redis side keeps nothing between steps.
    for e in 0..redis.open.len() {
        step_one(&mut redis, e, 0, &export, &images, &mut cache, &rt)?;
    }
    let rss0 = crate::util::rss_mib();
    for e in 0..mem.open.len() {
        step_one(&mut mem, e, 0, &export, &images, &mut cache, &rt)?;
    }
    mem.rss_mib_per_episode = Some((crate::util::rss_mib() - rss0) / mem.open.len().max(1) as f64);
    let mut floor = Floor::connect(&cfg.redis)?;
    for seq in 1..cfg.steps {
        for e in 0..mem.open.len() {
            step_one(&mut mem, e, seq, &export, &images, &mut cache, &rt)?;
            step_one(&mut redis, e, seq, &export, &images, &mut cache, &rt)?;
            floor.measure(redis.bytes_out.last().copied().unwrap_or(0))?;
        }
    }
    floor.clear()?;
    // Both sides took their steps in the same (episode, step) order.
    let paired: Vec<f64> = redis.wall.iter().zip(&mem.wall).map(|(r, m)| r - m).collect();
    let (mem, redis) = (row(mem, &rt)?, row(redis, &rt)?);
    let added_p50_ms = redis.p50_ms - mem.p50_ms;
    let added_p99_ms = redis.p99_ms - mem.p99_ms;
    let added_store_p50_ms = redis.store_p50_ms - mem.store_p50_ms;
    let same_actions = mem.actions == redis.actions;
    Ok(EpisodesReport {
        map_states,
        target_ok: added_p50_ms <= TARGET_ADDED_P50_MS,
        added_p50_ms,
        added_p99_ms,
        added_paired_p50_ms: quantile(paired, 0.5),
        added_store_p50_ms,
        ping_p50_ms: quantile(floor.ping.clone(), 0.5),
        ping_p99_ms: quantile(floor.ping, 0.99),
        write_p50_ms: quantile(floor.write.clone(), 0.5),
        write_p99_ms: quantile(floor.write, 0.99),
        same_actions,
        rows: vec![mem, redis],
        loadavg: crate::util::loadavg()[0],
    })
}
