//! `vloc bench episodes`: what keeping episodes in Redis adds to a step, next to the in-process
//! store, on the same episodes in one run.
//!
//! The server's state is loaded once per store (the index, the map's graph); the same seeded
//! episodes (start and goal states of an export, goals given as poses) are driven through the
//! service's own step operation (`server::episodes::step`, what `POST /episodes/{id}/step`
//! calls: decode, agent step with its localizations, store) in round-robin order, the
//! observations being the export's grid images. Per step: the wall time and the store's share
//! (read + rebuild, write). Beside them: memory per live episode (process RSS growth per episode
//! in memory; Redis's `MEMORY USAGE` of one episode's key).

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
    /// Process RSS growth per live episode (MiB), after every episode took its steps.
    pub rss_mib_per_episode: f64,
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
    pub added_store_p50_ms: f64,
    pub target_ok: bool,
    pub same_actions: bool,
    pub loadavg: f64,
}

fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    crate::util::quantile_sorted(&v, q)
}

/// One store's run over the seeded episodes.
fn run_store(cfg: &EpisodesBenchConfig, store: Option<&str>, export: &crate::dataset::export::ExportDir, images: &[String]) -> anyhow::Result<(usize, StoreRow)> {
    let serve = ServeConfig {
        index: cfg.index.clone(),
        map: Some(cfg.map.clone()),
        episodes: store.map(str::to_string),
        max_episodes: cfg.episodes.max(1),
        ..ServeConfig::default()
    };
    let state = AppState::load(serve)?;
    let map_states = state.graph.as_ref().map_or(0, |g| g.state_count());
    let rt = crate::server::runtime()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let rss0 = crate::util::rss_mib();
    // (episode id, env state)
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
    let mut cache: HashMap<usize, axum::body::Bytes> = HashMap::new();
    let mut wall = Vec::new();
    let mut in_store = Vec::new();
    let mut actions = vec![Vec::new(); open.len()];
    for step in 0..cfg.steps {
        for (e, (id, at, moved)) in open.iter_mut().enumerate() {
            let bytes = match cache.get(at) {
                Some(b) => b.clone(),
                None => {
                    let p = export.root.join("grid").join(&images[*at]);
                    let b = axum::body::Bytes::from(std::fs::read(&p).map_err(|err| anyhow::anyhow!("{}: {err}", p.display()))?);
                    cache.insert(*at, b.clone());
                    b
                }
            };
            let t = Instant::now();
            let (out, st) = rt.block_on(episodes::step(&state, id, bytes, *moved, Some(step))).map_err(|e| anyhow::anyhow!("step {step} of {id}: {e}"))?;
            wall.push(t.elapsed().as_secs_f64() * 1e3);
            in_store.push(st.load_ms + st.save_ms);
            let action: crate::geometry::Action = out.action.parse().map_err(|_| anyhow::anyhow!("the server answered action {:?}", out.action))?;
            match export.next(*at, action) {
                Some(n) => (*at, *moved) = (n, true),
                None => *moved = false,
            }
            actions[e].push(out.action);
        }
    }
    let rss_mib_per_episode = (crate::util::rss_mib() - rss0) / open.len().max(1) as f64;
    let stored_bytes = match open.first() {
        Some((id, _, _)) => state.episodes.stored_bytes(id)?,
        None => None,
    };
    for (id, _, _) in &open {
        rt.block_on(episodes::remove(&state, id)).map_err(|e| anyhow::anyhow!("deleting {id}: {e}"))?;
    }
    let row = StoreRow {
        store: state.episodes.kind().into(),
        steps: wall.len(),
        p50_ms: quantile(wall.clone(), 0.5),
        p90_ms: quantile(wall.clone(), 0.9),
        p99_ms: quantile(wall, 0.99),
        store_p50_ms: quantile(in_store.clone(), 0.5),
        store_p99_ms: quantile(in_store, 0.99),
        rss_mib_per_episode,
        stored_bytes,
        actions,
    };
    Ok((map_states, row))
}

pub fn run(cfg: &EpisodesBenchConfig) -> anyhow::Result<EpisodesReport> {
    let export = crate::dataset::export::ExportDir::open(&cfg.export)?;
    let images = export.grid_images()?;
    let (map_states, mem) = run_store(cfg, None, &export, &images)?;
    let (_, redis) = run_store(cfg, Some(&cfg.redis), &export, &images)?;
    let added_p50_ms = redis.p50_ms - mem.p50_ms;
    let added_store_p50_ms = redis.store_p50_ms - mem.store_p50_ms;
    let same_actions = mem.actions == redis.actions;
    Ok(EpisodesReport {
        map_states,
        target_ok: added_p50_ms <= TARGET_ADDED_P50_MS,
        added_p50_ms,
        added_store_p50_ms,
        same_actions,
        rows: vec![mem, redis],
        loadavg: crate::util::loadavg()[0],
    })
}
