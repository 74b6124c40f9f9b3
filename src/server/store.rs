//! Where open episodes live between their steps: [`EpisodeStore`], with the in-process store
//! (the default: one replica, nothing outside it) and the Redis store (`--episodes
//! redis://HOST:PORT`), which replicas share so that any of them serves any step.
//!
//! The Redis store keeps each episode as one hash, `vloc:ep:{id}` (`vloc:{map}:ep:{id}` for a
//! map of a service of several) = {`v`: version, `r`: the episode's whole state as JSON (see
//! [`EpisodeRecord`]) but its Markov belief, `b`: the belief as raw f64 bytes}, expiring after the idle time, and the
//! live episodes in one sorted set, `vloc:live` (`vloc:{map}:live`) (member id, score the expiry time in ms by
//! Redis's clock). Concurrent steps of one episode are serialised by optimistic versioning: a
//! step computes on a state of a known version and writes back with a Lua compare-and-set
//! that succeeds only if Redis still holds that version; a step that lost the race is run
//! again on the newer state (a few times, then 409). No lock is held while a step computes, so
//! a replica killed mid-step leaves nothing to expire: its step simply never happened. The cap
//! on live episodes is checked and the episode created in one Lua script, so it holds across
//! replicas.
//!
//! One round trip per step: a replica keeps the state it wrote last for each episode (the live
//! agent and the version it wrote, at most `--max-episodes` of them). A step of an episode it
//! keeps runs on that agent and is written by the compare-and-set alone (the new state staged
//! beside the episode as `vloc:ep:{id}:next:{version}` in the same pipeline and renamed into
//! place by the script, so that it never passes through Lua); if another replica
//! stepped the episode since, the version no longer matches and the step is run again on the
//! state read from Redis, as a step that lost a race. A version is a random token chosen by its
//! writer, not a counter, so a kept version can never match a different state that happens to
//! have reached the same count (after a Redis restored from an older snapshot, say).

use super::episodes::{Episode, EpisodeRecord, EpisodeSpec, StepOut};
use super::ApiError;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("no episode '{id}' (finished, deleted or expired)")]
    NotFound { id: String },
    #[error("{max} episodes are open (the maximum): delete one or wait for idle ones to expire")]
    Full { max: usize },
    #[error("episode '{id}': {attempts} concurrent steps won the race against this one: retry it")]
    Conflict { id: String, attempts: usize },
    #[error("the episode store {url} cannot be reached: {message}")]
    Unreachable { url: String, message: String },
    #[error("episode '{id}': its stored state does not read back: {message}")]
    Corrupt { id: String, message: String },
    #[error("--episodes {url}: {message}")]
    BadUrl { url: String, message: String },
}

/// Time a step spent in the store, in milliseconds: reading (and rebuilding) the episode, and
/// writing it back; and what it cost the shared store.
#[derive(Debug, Clone, Copy, Default)]
pub struct StoreTime {
    pub load_ms: f64,
    pub save_ms: f64,
    /// The part of `save_ms` spent serialising the state (JSON and belief bytes).
    pub encode_ms: f64,
    /// Requests to the shared store (0 in memory; 1 for a step on the state this replica kept).
    pub round_trips: u32,
    /// Bytes the step sent to the shared store (the record written back).
    pub bytes_out: usize,
    /// The step ran on the state this replica wrote last (no read).
    pub reused: bool,
}

/// What a step did to its episode.
pub enum Stepped {
    /// It took one more action: the new state is kept.
    Advanced(StepOut),
    /// It answered from the history (a retried step): nothing to write.
    Replayed(StepOut),
}

/// Builds an episode from a stored record (the server's graph and localizer attached).
pub type Rebuild<'a> = dyn Fn(EpisodeRecord) -> Result<Episode, ApiError> + 'a;
/// One step on an episode.
pub type StepFn<'a> = dyn FnMut(&mut Episode) -> Result<Stepped, ApiError> + 'a;

/// Open episodes, their cap and their idle expiry.
pub trait EpisodeStore: Send + Sync {
    /// `memory` or `redis` (reported in `/readyz`).
    fn kind(&self) -> &'static str;
    /// Add an episode (429 beyond the cap); returns its id.
    fn insert(&self, ep: Episode) -> Result<String, StoreError>;
    /// Run `step` on the episode, serialised with every other step of it (across replicas for
    /// a shared store), and keep the result.
    fn update(&self, id: &str, rebuild: &Rebuild<'_>, step: &mut StepFn<'_>) -> Result<(StepOut, StoreTime), ApiError>;
    /// The episode's creation parameters and history.
    fn read(&self, id: &str) -> Result<(EpisodeSpec, Vec<StepOut>), StoreError>;
    fn remove(&self, id: &str) -> Result<(), StoreError>;
    /// Live episodes (after dropping expired ones).
    fn live(&self) -> Result<usize, StoreError>;
    /// Drop expired episodes; returns how many went.
    fn sweep(&self) -> Result<usize, StoreError>;
    /// Bytes the store itself reports for one episode (Redis's `MEMORY USAGE`), if it can.
    fn stored_bytes(&self, _id: &str) -> Result<Option<u64>, StoreError> {
        Ok(None)
    }
}

/// The store `--episodes` names: `memory` (or nothing) or `redis://HOST:PORT[/DB]`. A
/// non-empty `namespace` (a map's name in a service of several) keeps that map's episodes, and
/// its cap, apart from the others' in a shared store.
pub fn open(spec: Option<&str>, namespace: &str, max: usize, idle: Duration) -> Result<Arc<dyn EpisodeStore>, StoreError> {
    match spec {
        None | Some("memory") => Ok(Arc::new(MemoryStore::new(max, idle))),
        Some(url) if url.starts_with("redis://") || url.starts_with("redis+unix://") || url.starts_with("unix://") => {
            Ok(Arc::new(RedisStore::connect(url, namespace, max, idle)?))
        }
        Some(other) => Err(StoreError::BadUrl { url: other.into(), message: "expected `memory` or a redis://HOST:PORT URL".into() }),
    }
}

// ---------------------------------------------------------------------------------- memory

struct Slot {
    ep: Episode,
    last_used: Instant,
}

/// Episodes in this process's memory, the live agents themselves (nothing is serialised).
pub struct MemoryStore {
    max: usize,
    idle: Duration,
    next: AtomicU64,
    salt: u64,
    map: Mutex<HashMap<String, Arc<Mutex<Slot>>>>,
}

impl MemoryStore {
    pub fn new(max: usize, idle: Duration) -> Self {
        let salt = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
        Self { max, idle, next: AtomicU64::new(1), salt, map: Mutex::new(HashMap::new()) }
    }

    fn get(&self, id: &str) -> Result<Arc<Mutex<Slot>>, StoreError> {
        self.sweep_now();
        self.map.lock().expect("episode map").get(id).cloned().ok_or_else(|| StoreError::NotFound { id: id.into() })
    }

    fn sweep_now(&self) -> usize {
        let mut m = self.map.lock().expect("episode map");
        let before = m.len();
        let idle = self.idle;
        // An episode whose lock is held is being stepped: not idle.
        m.retain(|_, e| e.try_lock().map(|e| e.last_used.elapsed() < idle).unwrap_or(true));
        metrics::gauge!("vloc_episodes_open").set(m.len() as f64);
        before - m.len()
    }
}

impl EpisodeStore for MemoryStore {
    fn kind(&self) -> &'static str {
        "memory"
    }

    fn insert(&self, ep: Episode) -> Result<String, StoreError> {
        self.sweep_now();
        let mut m = self.map.lock().expect("episode map");
        if m.len() >= self.max {
            return Err(StoreError::Full { max: self.max });
        }
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        let id = format!("ep-{n}-{:08x}", (self.salt ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15)) as u32);
        m.insert(id.clone(), Arc::new(Mutex::new(Slot { ep, last_used: Instant::now() })));
        metrics::gauge!("vloc_episodes_open").set(m.len() as f64);
        Ok(id)
    }

    fn update(&self, id: &str, _rebuild: &Rebuild<'_>, step: &mut StepFn<'_>) -> Result<(StepOut, StoreTime), ApiError> {
        let t = Instant::now();
        let slot = self.get(id)?;
        let mut slot = slot.lock().map_err(|_| ApiError::Internal("episode state poisoned by an earlier failure".into()))?;
        slot.last_used = Instant::now();
        let load_ms = t.elapsed().as_secs_f64() * 1e3;
        let out = match step(&mut slot.ep)? {
            Stepped::Advanced(o) | Stepped::Replayed(o) => o,
        };
        Ok((out, StoreTime { load_ms, ..StoreTime::default() }))
    }

    fn read(&self, id: &str) -> Result<(EpisodeSpec, Vec<StepOut>), StoreError> {
        let slot = self.get(id)?;
        let slot = slot.lock().map_err(|_| StoreError::Corrupt { id: id.into(), message: "poisoned by an earlier failure".into() })?;
        Ok((slot.ep.spec.clone(), slot.ep.history.clone()))
    }

    fn remove(&self, id: &str) -> Result<(), StoreError> {
        let mut m = self.map.lock().expect("episode map");
        let r = m.remove(id).map(|_| ()).ok_or_else(|| StoreError::NotFound { id: id.into() });
        metrics::gauge!("vloc_episodes_open").set(m.len() as f64);
        r
    }

    fn live(&self) -> Result<usize, StoreError> {
        self.sweep_now();
        Ok(self.map.lock().expect("episode map").len())
    }

    fn sweep(&self) -> Result<usize, StoreError> {
        Ok(self.sweep_now())
    }
}

// ----------------------------------------------------------------------------------- redis


/// Redis's own clock in ms (one clock for every replica).
const NOW_MS: &str = "local t = redis.call('TIME') local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000) ";

/// KEYS: live set, episode. ARGV: cap, idle ms, record, id, belief, version. 1 created, 0 full,
/// -1 id taken.
const CREATE: &str = "redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now) \
    if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[1]) then return 0 end \
    if redis.call('EXISTS', KEYS[2]) == 1 then return -1 end \
    redis.call('HSET', KEYS[2], 'v', ARGV[6], 'r', ARGV[3], 'b', ARGV[5]) \
    redis.call('PEXPIRE', KEYS[2], ARGV[2]) \
    redis.call('ZADD', KEYS[1], now + tonumber(ARGV[2]), ARGV[4]) \
    return 1";

/// KEYS: episode, live set, the staged state. ARGV: version stepped on, new version, idle ms,
/// id. The new state arrives beforehand as its own hash (staged by a plain `HSET` in the same
/// pipeline: the state never passes through Lua, where a 64 KB argument alone costs Redis
/// ~0.1 ms), and replaces the episode if Redis still holds the version stepped on. 1 written,
/// 0 the version moved on (another step won), -1 the episode is gone, -2 nothing staged. Redis
/// holding the new version already is this very write, sent again after its reply was lost:
/// written.
const SAVE: &str = "local v = redis.call('HGET', KEYS[1], 'v') \
    if v == ARGV[2] then redis.call('DEL', KEYS[3]) return 1 end \
    if not v or v ~= ARGV[1] then redis.call('DEL', KEYS[3]) return v and 0 or -1 end \
    if redis.call('EXISTS', KEYS[3]) == 0 then return -2 end \
    redis.call('RENAME', KEYS[3], KEYS[1]) \
    redis.call('PEXPIRE', KEYS[1], ARGV[3]) \
    redis.call('ZADD', KEYS[2], now + tonumber(ARGV[3]), ARGV[4]) \
    return 1";

/// How long a staged state may wait for its compare-and-set (sent right behind it): it only
/// outlives the pipeline when the connection breaks in between.
const STAGED_MS: &str = "30000";

/// KEYS: episode, live set. ARGV: id. Keys deleted (0: there was none).
const REMOVE: &str = "local n = redis.call('DEL', KEYS[1]) redis.call('ZREM', KEYS[2], ARGV[1]) return n";

/// KEYS: live set. {expired entries dropped, live entries}.
const SWEEP: &str = "local gone = redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now) return {gone, redis.call('ZCARD', KEYS[1])}";

/// How many times a step that lost the compare-and-set is run again on the newer state.
const CAS_ATTEMPTS: usize = 5;

/// A state this replica wrote, with the version it wrote.
struct Kept {
    version: String,
    ep: Episode,
    last_used: Instant,
}

/// What a compare-and-set did.
enum Saved {
    /// Written: the episode's new version.
    Written(String),
    /// Another step was written since the version stepped on.
    Moved,
    /// The episode is gone (deleted or expired).
    Gone,
}

/// An `EVAL` of `text` (the whole script, clock included).
fn eval(text: &str, keys: &[&str], args: &[&[u8]]) -> redis::Cmd {
    let mut cmd = redis::cmd("EVAL");
    cmd.arg(text).arg(keys.len());
    for k in keys {
        cmd.arg(*k);
    }
    for a in args {
        cmd.arg(*a);
    }
    cmd
}

/// A fresh version token (random: see the module doc).
fn new_version() -> String {
    format!("{:016x}", rand::random::<u64>())
}

/// Episodes in Redis, shared by every replica pointed at the same server.
pub struct RedisStore {
    client: redis::Client,
    /// The URL without a password, for messages.
    shown: String,
    max: usize,
    idle: Duration,
    /// Idle connections (each step takes one, so steps on different episodes do not queue on
    /// one socket).
    pool: Mutex<Vec<redis::Connection>>,
    /// `vloc:` or `vloc:{map}:`: the first part of every key.
    prefix: String,
    /// The live set's key.
    live_key: String,
    /// The state this replica wrote last, by episode id (at most `max`): a step on one of them
    /// needs no read.
    kept: Mutex<HashMap<String, Kept>>,
}

impl RedisStore {
    /// Connect and check the server answers (a wrong URL fails at start-up, not at the first
    /// episode).
    pub fn connect(url: &str, namespace: &str, max: usize, idle: Duration) -> Result<Self, StoreError> {
        let shown = match url.split_once('@') {
            Some((_, host)) => format!("redis://…@{host}"),
            None => url.to_string(),
        };
        let client = redis::Client::open(url).map_err(|e| StoreError::BadUrl { url: shown.clone(), message: e.to_string() })?;
        let prefix = if namespace.is_empty() { "vloc:".to_string() } else { format!("vloc:{namespace}:") };
        let live_key = format!("{prefix}live");
        let s = RedisStore { client, shown, max, idle: idle.max(Duration::from_millis(1)), pool: Mutex::new(Vec::new()), prefix, live_key, kept: Mutex::new(HashMap::new()) };
        s.with_conn(|c| redis::cmd("PING").query::<String>(c))?;
        Ok(s)
    }

    fn episode_key(&self, id: &str) -> String {
        format!("{}ep:{id}", self.prefix)
    }

    fn unreachable(&self, e: impl std::fmt::Display) -> StoreError {
        StoreError::Unreachable { url: self.shown.clone(), message: e.to_string() }
    }

    fn fresh(&self) -> Result<redis::Connection, StoreError> {
        let c = self.client.get_connection_with_timeout(Duration::from_secs(2)).map_err(|e| self.unreachable(e))?;
        // A Redis that stops answering must not hang a step for ever.
        c.set_read_timeout(Some(Duration::from_secs(5))).map_err(|e| self.unreachable(e))?;
        c.set_write_timeout(Some(Duration::from_secs(5))).map_err(|e| self.unreachable(e))?;
        Ok(c)
    }

    /// Run `f` on a pooled connection. A pooled connection found broken (Redis restarted since)
    /// is replaced once; only commands safe to send twice go through here, or ones whose
    /// second run is decided by the version (the compare-and-set).
    fn with_conn<T>(&self, mut f: impl FnMut(&mut redis::Connection) -> redis::RedisResult<T>) -> Result<T, StoreError> {
        let pooled = self.pool.lock().expect("redis pool").pop();
        let was_pooled = pooled.is_some();
        let mut c = match pooled {
            Some(c) => c,
            None => self.fresh()?,
        };
        let r = match f(&mut c) {
            Err(e) if was_pooled && (e.is_io_error() || e.is_connection_dropped() || e.is_connection_refusal()) => {
                c = self.fresh()?;
                f(&mut c)
            }
            r => r,
        };
        match r {
            Ok(v) => {
                self.pool.lock().expect("redis pool").push(c);
                Ok(v)
            }
            Err(e) if e.is_io_error() || e.is_connection_dropped() || e.is_connection_refusal() || e.is_timeout() => Err(self.unreachable(e)),
            Err(e) => {
                // A reply error (a script error, a wrong type): the connection itself is fine.
                self.pool.lock().expect("redis pool").push(c);
                Err(self.unreachable(e))
            }
        }
    }

    fn script<T: redis::FromRedisValue>(&self, body: &str, keys: &[&str], args: &[&[u8]]) -> Result<T, StoreError> {
        let text = format!("{NOW_MS}{body}");
        self.with_conn(|c| eval(&text, keys, args).query::<T>(c))
    }

    fn idle_ms(&self) -> String {
        self.idle.as_millis().max(1).to_string()
    }

    /// Keep the state just written (the least recently used one makes room beyond the cap).
    fn keep(&self, id: &str, version: String, ep: Episode) {
        let mut kept = self.kept.lock().expect("kept episodes");
        if kept.len() >= self.max && !kept.contains_key(id) {
            if let Some(oldest) = kept.iter().min_by_key(|(_, k)| k.last_used).map(|(id, _)| id.clone()) {
                kept.remove(&oldest);
            }
        }
        kept.insert(id.to_string(), Kept { version, ep, last_used: Instant::now() });
    }

    /// Write a stepped episode back if Redis still holds `version`, the one it was stepped on.
    fn save(&self, id: &str, version: &str, ep: &Episode, time: &mut StoreTime) -> Result<Saved, ApiError> {
        let t = Instant::now();
        let (key, idle) = (self.episode_key(id), self.idle_ms());
        let (bytes, belief) = encode(ep.record()).map_err(|e| ApiError::Internal(format!("episode '{id}': cannot serialise its state: {e}")))?;
        time.encode_ms += t.elapsed().as_secs_f64() * 1e3;
        let next = new_version();
        let staged = format!("{key}:next:{next}");
        let text = format!("{NOW_MS}{SAVE}");
        // One round trip: the state staged, then the compare-and-set that moves it in place.
        let (r,): (i64,) = self.with_conn(|c| {
            redis::pipe()
                .cmd("HSET")
                .arg(&staged)
                .arg("v")
                .arg(&next)
                .arg("r")
                .arg(&bytes)
                .arg("b")
                .arg(&belief)
                .ignore()
                .cmd("PEXPIRE")
                .arg(&staged)
                .arg(STAGED_MS)
                .ignore()
                .add_command(eval(&text, &[&key, &self.live_key, &staged], &[version.as_bytes(), next.as_bytes(), idle.as_bytes(), id.as_bytes()]))
                .query(c)
        })?;
        time.save_ms += t.elapsed().as_secs_f64() * 1e3;
        time.round_trips += 1;
        time.bytes_out += bytes.len() + belief.len();
        Ok(match r {
            1 => Saved::Written(next),
            0 => Saved::Moved,
            -1 => Saved::Gone,
            _ => return Err(self.unreachable(format!("episode '{id}': its new state, staged at {staged}, was gone when it was to be written")).into()),
        })
    }

    /// (version, record) of an episode.
    fn load(&self, id: &str) -> Result<(String, EpisodeRecord), StoreError> {
        let key = self.episode_key(id);
        let (v, r, b): (Option<String>, Option<Vec<u8>>, Option<Vec<u8>>) = self.with_conn(|c| redis::cmd("HMGET").arg(&key).arg("v").arg("r").arg("b").query(c))?;
        let (Some(v), Some(r)) = (v, r) else { return Err(StoreError::NotFound { id: id.into() }) };
        let corrupt = |message: String| StoreError::Corrupt { id: id.into(), message };
        let mut rec: EpisodeRecord = serde_json::from_slice(&r).map_err(|e| corrupt(e.to_string()))?;
        if let Some(b) = b.filter(|b| !b.is_empty()) {
            if b.len() % 8 != 0 {
                return Err(corrupt(format!("belief of {} bytes: expected a multiple of 8", b.len())));
            }
            rec.agent.markov = Some(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect());
        }
        Ok((v, rec))
    }
}

/// A record as the hash's fields: `r` the JSON without the Markov belief, `b` the belief's f64s
/// as raw little-endian bytes (empty: none). The belief is most of an episode (8 bytes per map
/// state): as raw bytes it is neither base64-encoded nor scanned by the JSON parser.
fn encode(mut rec: EpisodeRecord) -> Result<(Vec<u8>, Vec<u8>), serde_json::Error> {
    let mut belief = Vec::new();
    if let Some(p) = rec.agent.markov.take() {
        belief.reserve_exact(8 * p.len());
        for x in p {
            belief.extend_from_slice(&x.to_le_bytes());
        }
    }
    Ok((serde_json::to_vec(&rec)?, belief))
}

impl EpisodeStore for RedisStore {
    fn kind(&self) -> &'static str {
        "redis"
    }

    fn insert(&self, ep: Episode) -> Result<String, StoreError> {
        let (rec, belief) = encode(ep.record()).map_err(|e| StoreError::Corrupt { id: "(new)".into(), message: e.to_string() })?;
        let (cap, idle) = (self.max.to_string(), self.idle_ms());
        let version = new_version();
        // Random ids: replicas create episodes independently and must never pick the same one.
        for _ in 0..4 {
            let id = format!("ep-{:016x}", rand::random::<u64>());
            let key = self.episode_key(&id);
            let r: i64 = self.script(CREATE, &[&self.live_key, &key], &[cap.as_bytes(), idle.as_bytes(), &rec, id.as_bytes(), &belief, version.as_bytes()])?;
            match r {
                1 => {
                    metrics::gauge!("vloc_episodes_open").increment(1.0);
                    // Its first step (most often on this replica) needs no read.
                    self.keep(&id, version, ep);
                    return Ok(id);
                }
                0 => return Err(StoreError::Full { max: self.max }),
                _ => continue,
            }
        }
        Err(self.unreachable("four random episode ids in a row were taken (a broken random source?)"))
    }

    fn update(&self, id: &str, rebuild: &Rebuild<'_>, step: &mut StepFn<'_>) -> Result<(StepOut, StoreTime), ApiError> {
        let mut time = StoreTime::default();
        // The state this replica wrote last, taken out while it is stepped (a concurrent step of
        // the same episode here reads Redis instead, and the compare-and-set orders the two).
        let kept = self.kept.lock().expect("kept episodes").remove(id);
        if let Some(Kept { version, mut ep, last_used }) = kept {
            match step(&mut ep) {
                Ok(Stepped::Advanced(out)) => {
                    time.reused = true;
                    match self.save(id, &version, &ep, &mut time)? {
                        Saved::Written(v) => {
                            self.keep(id, v, ep);
                            return Ok((out, time));
                        }
                        Saved::Gone => return Err(StoreError::NotFound { id: id.into() }.into()),
                        // Another replica stepped it since: this step is run again on Redis's
                        // state below.
                        Saved::Moved => metrics::counter!("vloc_episode_steps_stale_total").increment(1),
                    }
                }
                // A retried step, or a step number ahead of the kept history (another replica
                // stepped it since): the kept state may be behind Redis's (or the episode
                // deleted), so Redis's state answers. Neither touched the agent: it is kept
                // (unless a concurrent step here kept a newer one meanwhile).
                Ok(Stepped::Replayed(_)) | Err(ApiError::Conflict(_)) => {
                    self.kept.lock().expect("kept episodes").entry(id.to_string()).or_insert(Kept { version, ep, last_used });
                }
                // Nothing was written; the kept state, perhaps half-stepped, is dropped.
                Err(e) => return Err(e),
            }
        }
        for _ in 0..CAS_ATTEMPTS {
            let t = Instant::now();
            let (version, rec) = self.load(id)?;
            let mut ep = rebuild(rec)?;
            time.load_ms += t.elapsed().as_secs_f64() * 1e3;
            time.round_trips += 1;
            let out = match step(&mut ep)? {
                Stepped::Replayed(o) => return Ok((o, time)),
                Stepped::Advanced(o) => o,
            };
            match self.save(id, &version, &ep, &mut time)? {
                Saved::Written(v) => {
                    self.keep(id, v, ep);
                    return Ok((out, time));
                }
                Saved::Gone => return Err(StoreError::NotFound { id: id.into() }.into()),
                // Another step of this episode was written since we read it: run this one again
                // on the newer state (with a step number, the retry finds itself in the history).
                Saved::Moved => metrics::counter!("vloc_episode_step_conflicts_total").increment(1),
            }
        }
        Err(StoreError::Conflict { id: id.into(), attempts: CAS_ATTEMPTS }.into())
    }

    fn read(&self, id: &str) -> Result<(EpisodeSpec, Vec<StepOut>), StoreError> {
        let (_, rec) = self.load(id)?;
        Ok((rec.spec, rec.history))
    }

    fn remove(&self, id: &str) -> Result<(), StoreError> {
        self.kept.lock().expect("kept episodes").remove(id);
        let key = self.episode_key(id);
        let n: i64 = self.script(REMOVE, &[&key, &self.live_key], &[id.as_bytes()])?;
        if n == 0 {
            return Err(StoreError::NotFound { id: id.into() });
        }
        Ok(())
    }

    fn live(&self) -> Result<usize, StoreError> {
        let (_, live): (i64, i64) = self.script(SWEEP, &[&self.live_key], &[])?;
        metrics::gauge!("vloc_episodes_open").set(live as f64);
        Ok(live as usize)
    }

    fn sweep(&self) -> Result<usize, StoreError> {
        // A state kept here and idle as long is expired in Redis too (or was stepped on by
        // another replica since, which makes it stale): either way no step will reuse it.
        let idle = self.idle;
        self.kept.lock().expect("kept episodes").retain(|_, k| k.last_used.elapsed() < idle);
        let (gone, live): (i64, i64) = self.script(SWEEP, &[&self.live_key], &[])?;
        metrics::gauge!("vloc_episodes_open").set(live as f64);
        Ok(gone as usize)
    }

    fn stored_bytes(&self, id: &str) -> Result<Option<u64>, StoreError> {
        let key = self.episode_key(id);
        self.with_conn(|c| redis::cmd("MEMORY").arg("USAGE").arg(&key).arg("SAMPLES").arg(0).query(c))
    }
}

impl crate::util::Classify for StoreError {
    fn is_bad_input(&self) -> bool {
        match self {
            StoreError::BadUrl { .. } => true,
            StoreError::NotFound { .. } | StoreError::Full { .. } | StoreError::Conflict { .. } | StoreError::Unreachable { .. } | StoreError::Corrupt { .. } => false,
        }
    }
}
