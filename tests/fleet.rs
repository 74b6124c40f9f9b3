//! Replicas of `vloc serve` behind HAProxy, episodes in Redis, all on loopback: the
//! repository's `deploy/haproxy.cfg` in front of two replicas sharing one `redis-server`; steps
//! of 20 episodes alternate replicas, one replica is killed with SIGKILL mid-run and restarted,
//! then the other is stopped with SIGTERM (the first half of a rolling restart); every episode must take
//! the actions it takes in a single process, no episode may be lost, and no request may fail
//! beyond those in flight at the kill.
//!
//! The world is the server tests' small static map and synthetic views, indexed on disk once;
//! the environment is the graph's own transition table.

use crate::fixtures::{binary, repo};
use crate::server::{png, step_env, view, world};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use vloc::geometry::Action;

/// A child process killed (SIGKILL) when dropped.
struct Proc {
    child: Child,
    name: String,
}

impl Proc {
    fn pid(&self) -> i32 {
        self.child.id() as i32
    }
    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.pid(), sig);
        }
    }
    /// Wait for the exit (at most `limit`); the exit code (`None`: killed by a signal).
    fn wait(&mut self, limit: Duration) -> Option<i32> {
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s.code();
            }
            assert!(t.elapsed() < limit, "{} did not exit within {limit:?}", self.name);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn spawn(name: &str, cmd: &mut Command, log: &Path) -> Proc {
    let out = std::fs::File::create(log).unwrap();
    let err = out.try_clone().unwrap();
    let child = cmd.stdin(Stdio::null()).stdout(out).stderr(err).spawn().unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
    Proc { child, name: name.into() }
}

/// The world's index on disk (`vloc serve` opens a directory), built once.
fn index_dir() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let w = world();
        let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fleet-index");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_vloc"))
            .args(["index", "build", "--images", w.dir.to_str().unwrap(), "--out", out.to_str().unwrap(), "--force", "--no-hnsw"])
            .current_dir(repo())
            .output()
            .unwrap();
        assert!(o.status.success(), "index build: {}", String::from_utf8_lossy(&o.stderr));
        out
    })
    .clone()
}

fn replica(port: u16, episodes: &str, log: &Path) -> Proc {
    let w = world();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vloc"));
    cmd.current_dir(repo()).args([
        "serve",
        "--index",
        index_dir().to_str().unwrap(),
        "--map",
        w.dir.join("map.yaml").to_str().unwrap(),
        "--addr",
        &format!("127.0.0.1:{port}"),
        // The synthetic views alias under an ImageNet CNN: Rosano's top-1 is exact on them.
        "--estimator",
        "top1",
        "--k",
        "5",
        "--episodes",
        episodes,
        "--drain-s",
        "1.5",
        // One extraction worker: a lone client's images are embedded one at a time, as in the
        // single-process run.
        "--embed-workers",
        "1",
    ]);
    spawn(&format!("replica :{port}"), &mut cmd, log)
}

/// A scratch redis-server on a free loopback port (no persistence), once it listens; its URL.
fn start_redis(bin: &Path, log: &Path) -> (Proc, String) {
    let port = free_port();
    let p = spawn("redis-server", Command::new(bin).args(["--port", &port.to_string(), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"]), log);
    let t = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t.elapsed() < Duration::from_secs(10), "redis-server did not listen");
        std::thread::sleep(Duration::from_millis(20));
    }
    (p, format!("redis://127.0.0.1:{port}"))
}

fn client() -> reqwest::blocking::Client {
    reqwest::blocking::Client::builder().timeout(Duration::from_secs(30)).build().unwrap()
}

fn wait_ready(c: &reqwest::blocking::Client, base: &str, what: &str, limit: Duration) {
    let t = Instant::now();
    loop {
        if let Ok(r) = c.get(format!("{base}/readyz")).send() {
            if r.status() == 200 {
                return;
            }
        }
        assert!(t.elapsed() < limit, "{what} at {base} not ready within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The 20 episodes: (start state, goal state), spread over the map.
fn episodes() -> Vec<(u32, u32)> {
    let n = world().graph.state_count() as u32;
    (0..20u32).map(|i| ((i * 7) % n, (i * 13 + 5) % n)).filter(|(a, b)| a != b).collect()
}

/// Steps per episode: every episode takes all of them (an agent at its goal turns in place), so
/// the kill and the stop fall in the middle of the run.
const STEPS: usize = 16;

/// What one request saw: the answer, 5xx answers and transport errors before it, the instance.
struct Sent {
    body: serde_json::Value,
    failures: usize,
    instance: String,
}

/// POST a step; transport errors and 5xx are retried (the same `seq`: the server answers a
/// step already taken from the history), up to 10 s.
fn post_step(c: &reqwest::blocking::Client, base: &str, id: &str, seq: usize, ok: bool, img: &[u8]) -> Sent {
    let t = Instant::now();
    let mut failures = 0;
    loop {
        let url = format!("{base}/episodes/{id}/step?seq={seq}&last_action_ok={ok}");
        match c.post(&url).header("content-type", "image/png").body(img.to_vec()).send() {
            Ok(r) if r.status().is_success() => {
                let instance = r.headers().get("x-vloc-instance").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
                return Sent { body: r.json().unwrap(), failures, instance };
            }
            Ok(r) if r.status().is_server_error() => failures += 1,
            Ok(r) => panic!("step {seq} of {id}: HTTP {} {}", r.status(), r.text().unwrap_or_default()),
            Err(_) => failures += 1,
        }
        assert!(t.elapsed() < Duration::from_secs(10), "step {seq} of {id}: no answer within 10 s ({failures} failures)");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn create(c: &reqwest::blocking::Client, base: &str, goal: u32) -> String {
    let r = c.post(format!("{base}/episodes")).json(&serde_json::json!({"goal": {"state": goal}})).send().unwrap();
    assert_eq!(r.status(), 201, "create: {}", r.text().unwrap_or_default());
    r.json::<serde_json::Value>().unwrap()["id"].as_str().unwrap().to_string()
}

/// Drive every episode to its end in a single process: each episode's actions.
fn reference(base: &str) -> Vec<Vec<String>> {
    let c = client();
    let g = &world().graph;
    let mut all = Vec::new();
    for (start, goal) in episodes() {
        let id = create(&c, base, goal);
        let (mut at, mut ok) = (start, true);
        let mut actions = Vec::new();
        for seq in 0..STEPS {
            let s = post_step(&c, base, &id, seq, ok, &png(&view(at as u64)));
            assert_eq!(s.failures, 0, "the single process failed a request");
            let a: Action = s.body["action"].as_str().unwrap().parse().unwrap();
            actions.push(a.as_str().to_string());
            (at, ok) = step_env(g, at, a);
        }
        all.push(actions);
    }
    all
}

/// An instance's name as the response header gives it.
fn instance_of(c: &reqwest::blocking::Client, base: &str) -> String {
    let r = c.get(format!("{base}/healthz")).send().unwrap();
    r.headers().get("x-vloc-instance").unwrap().to_str().unwrap().to_string()
}

#[test]
fn replicas_behind_haproxy_survive_a_kill_and_a_graceful_stop_with_the_actions_of_one_process() {
    if !crate::server::weights_present() {
        return;
    }
    let (Some(redis_bin), Some(haproxy_bin)) = (binary("redis-server"), binary("haproxy")) else { return };
    let t0 = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let logs = tmp.path();
    let c = client();

    // The single-process run.
    let solo_port = free_port();
    let want = {
        let _solo = replica(solo_port, "memory", &logs.join("solo.log"));
        let base = format!("http://127.0.0.1:{solo_port}");
        wait_ready(&c, &base, "the single replica", Duration::from_secs(60));
        reference(&base)
    };

    // Redis (no persistence: the replicas' shared memory), two replicas, the balancer.
    let (_redis, redis_url) = start_redis(&redis_bin, &logs.join("redis.log"));
    let ports = [free_port(), free_port()];
    let mut replicas: Vec<Proc> = ports.iter().enumerate().map(|(i, &p)| replica(p, &redis_url, &logs.join(format!("replica{i}.log")))).collect();
    for &p in &ports {
        wait_ready(&c, &format!("http://127.0.0.1:{p}"), "a replica", Duration::from_secs(60));
    }
    let lb_port = free_port();
    let _haproxy = spawn(
        "haproxy",
        Command::new(&haproxy_bin)
            .args(["-db", "-f", repo().join("deploy/haproxy.cfg").to_str().unwrap()])
            .env("VLOC_LISTEN", format!("127.0.0.1:{lb_port}"))
            .env("VLOC_REPLICA_1", format!("127.0.0.1:{}", ports[0]))
            .env("VLOC_REPLICA_2", format!("127.0.0.1:{}", ports[1])),
        &logs.join("haproxy.log"),
    );
    let lb = format!("http://127.0.0.1:{lb_port}");
    wait_ready(&c, &lb, "the balancer", Duration::from_secs(20));
    let names: Vec<String> = ports.iter().map(|p| instance_of(&c, &format!("http://127.0.0.1:{p}"))).collect();

    // Round-robin over the episodes, one step each per round, all through the balancer.
    let g = &world().graph;
    let eps = episodes();
    let ids: Vec<String> = eps.iter().map(|&(_, goal)| create(&c, &lb, goal)).collect();
    let mut at: Vec<(u32, bool)> = eps.iter().map(|&(s, _)| (s, true)).collect();
    let mut got: Vec<Vec<String>> = vec![Vec::new(); eps.len()];
    let mut served: Vec<Vec<String>> = vec![Vec::new(); eps.len()];
    let total: usize = want.iter().map(Vec::len).sum();
    let (kill_at, restart_at, term_at) = (total / 4, total / 2, 3 * total / 4);
    let (mut sent, mut failures) = (0usize, 0usize);
    let mut restarted_name = None;
    for seq in 0..STEPS {
        for e in 0..eps.len() {
            if seq >= want[e].len() {
                continue;
            }
            if sent == kill_at {
                // SIGKILL a few milliseconds into the next request (often in flight on that
                // replica): what it held is lost, the balancer retries it on the other one.
                let pid = replicas[0].pid();
                std::thread::spawn(move || {
                    std::thread::sleep(Duration::from_millis(8));
                    // SAFETY: kill(2) on our own child's pid (reaped by the main thread later).
                    unsafe {
                        libc::kill(pid, libc::SIGKILL);
                    }
                });
            }
            if sent == restart_at {
                assert_eq!(replicas[0].wait(Duration::from_secs(5)), None, "the replica died of the SIGKILL");
                replicas[0] = replica(ports[0], &redis_url, &logs.join("replica0-again.log"));
                let base = format!("http://127.0.0.1:{}", ports[0]);
                wait_ready(&c, &base, "the restarted replica", Duration::from_secs(60));
                restarted_name = Some(instance_of(&c, &base));
                // Back in the balancer's rotation after its health checks pass (rise 2 x 500 ms).
                std::thread::sleep(Duration::from_millis(1500));
            }
            if sent == term_at {
                // SIGTERM: /readyz fails, the balancer stops sending, then the replica exits.
                replicas[1].signal(libc::SIGTERM);
            }
            let (cur, ok) = at[e];
            let s = post_step(&c, &lb, &ids[e], seq, ok, &png(&view(cur as u64)));
            failures += s.failures;
            sent += 1;
            let a: Action = s.body["action"].as_str().unwrap().parse().unwrap();
            assert_eq!(s.body["step"], seq, "{}", s.body);
            got[e].push(a.as_str().to_string());
            served[e].push(s.instance);
            at[e] = step_env(g, cur, a);
        }
    }
    assert_eq!(replicas[1].wait(Duration::from_secs(10)), Some(0), "SIGTERM: the replica exits 0 after draining");

    for e in 0..eps.len() {
        assert_eq!(got[e], want[e], "episode {e} ({}): actions differ from the single process", ids[e]);
        // No episode lost: the shared store holds every step.
        let info: serde_json::Value = c.get(format!("{lb}/episodes/{}", ids[e])).send().unwrap().json().unwrap();
        assert_eq!(info["steps"], want[e].len(), "episode {e}: {info}");
    }
    // The single client has one request in flight at the kill: at most that one may fail, and
    // the balancer's retries should hide even it.
    assert!(failures <= 1, "{failures} requests failed (5xx or transport) across the kill and the graceful stop");
    let all: Vec<&String> = served.iter().flatten().collect();
    for n in &names {
        assert!(all.iter().any(|s| *s == n), "replica {n} served no step: {:?}", &all[..all.len().min(10)]);
    }
    let restarted = restarted_name.expect("the replica was restarted");
    assert!(!names.contains(&restarted), "a restarted replica is a new instance");
    assert!(all.iter().any(|s| **s == restarted), "the restarted replica served no step after rejoining");
    // Steps of one episode went to both replicas (the state is not tied to one).
    let mixed = served.iter().filter(|s| names.iter().all(|n| s.contains(n))).count();
    assert!(mixed >= eps.len() / 2, "only {mixed} episodes had steps on both replicas");
    eprintln!("fleet: {sent} steps, {failures} failed requests, {:.1} s", t0.elapsed().as_secs_f64());
    assert!(t0.elapsed() < Duration::from_secs(180), "the failover test must run within 3 minutes");
}

/// Two replicas in one process sharing one Redis, each episode's steps spread over both in
/// runs of one to three, so that a step lands on the state its replica kept (one round trip), on
/// a replica whose kept state another replica has stepped past since, or on one that never held
/// the episode. With step numbers the stale state is caught by its history before any work;
/// without them the step runs on it, the compare-and-set refuses the kept version and the step
/// is run again on Redis's state. Retried steps on either replica answer from the history and
/// write nothing. Every episode takes the actions it takes in a single process.
#[test]
fn replicas_stepping_the_same_episodes_in_turn_take_the_actions_of_one_process() {
    if !crate::server::weights_present() {
        return;
    }
    let Some(redis_bin) = binary("redis-server") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (_redis, url) = start_redis(&redis_bin, &tmp.path().join("redis.log"));
    let w = world();
    let load = |episodes: Option<&str>| {
        vloc::server::AppState::load(vloc::server::ServeConfig {
            index: index_dir(),
            map: Some(w.dir.join("map.yaml")),
            estimator: Some(vloc::localize::Estimator::Top1),
            k: 5,
            embed_workers: 1,
            episodes: episodes.map(str::to_string),
            ..Default::default()
        })
        .unwrap()
    };
    let (solo, replicas) = (load(None), [load(Some(&url)), load(Some(&url))]);
    let rt = vloc::server::runtime().unwrap();
    let create = |st: &std::sync::Arc<vloc::server::AppState>, goal: u32| {
        let req: vloc::server::episodes::CreateEpisode = serde_json::from_value(serde_json::json!({"goal": {"state": goal}})).unwrap();
        rt.block_on(vloc::server::episodes::create(st, req)).unwrap().id
    };
    let step = |st: &std::sync::Arc<vloc::server::AppState>, id: &str, at: u32, ok: bool, seq: Option<usize>| {
        rt.block_on(vloc::server::episodes::step(st, id, png(&view(at as u64)).into(), ok, seq)).unwrap_or_else(|e| panic!("step {seq:?} of {id}: {e}"))
    };
    // The replica of each step (indexed by step + episode): runs of one, two and three.
    const TURNS: [usize; 12] = [0, 0, 1, 0, 1, 1, 0, 0, 0, 1, 0, 1];
    let g = &w.graph;
    let (mut kept, mut stale_refused, mut read, mut replayed) = (0, 0, 0, 0);
    for (e, (start, goal)) in episodes().into_iter().take(6).enumerate() {
        let with_seq = e % 2 == 0;
        let mut want = Vec::new();
        let id = create(&solo, goal);
        let (mut at, mut ok) = (start, true);
        for seq in 0..STEPS {
            let (out, _) = step(&solo, &id, at, ok, Some(seq));
            want.push(out.action.clone());
            (at, ok) = step_env(g, at, out.action.parse().unwrap());
        }
        let id = create(&replicas[e % 2], goal);
        let (mut at, mut ok) = (start, true);
        let mut got = Vec::new();
        for seq in 0..STEPS {
            let r = TURNS[(seq + e) % TURNS.len()];
            let (out, t) = step(&replicas[r], &id, at, ok, with_seq.then_some(seq));
            assert_eq!(out.step, seq, "episode {e}");
            match (t.reused, t.round_trips) {
                (true, 1) => kept += 1,
                (true, 3) => stale_refused += 1,
                (false, 2) => read += 1,
                other => panic!("episode {e} step {seq} on replica {r}: (reused, round trips) = {other:?}"),
            }
            assert!(t.bytes_out > 0, "a step taken writes its state");
            if with_seq && seq % 4 == 1 {
                // The answer lost, the step sent again: to each replica.
                for rr in [r, 1 - r] {
                    let (again, t2) = step(&replicas[rr], &id, at, ok, Some(seq));
                    assert_eq!((again.step, &again.action), (seq, &out.action), "episode {e}: a retried step answers from the history");
                    // On the replica that took it, the kept state answers at once; the other
                    // one may first step its stale state, whose write Redis refuses.
                    if rr == r {
                        assert_eq!(t2.bytes_out, 0, "episode {e}: a retried step on the replica that took it sends nothing");
                    }
                    assert_eq!(replicas[rr].episodes.read(&id).unwrap().1.len(), seq + 1, "episode {e}: a retried step is not taken again");
                    replayed += 1;
                }
            }
            got.push(out.action.clone());
            (at, ok) = step_env(g, at, out.action.parse().unwrap());
        }
        assert_eq!(got, want, "episode {e} (step numbers: {with_seq}): actions differ from the single process");
        for st in &replicas {
            let (_, history) = st.episodes.read(&id).unwrap();
            assert_eq!(history.len(), STEPS, "episode {e}: every step is in Redis");
        }
    }
    eprintln!("replica steps: {kept} on the kept state, {stale_refused} on a stale one (refused, run again), {read} read from Redis, {replayed} retries");
    assert!(kept > 0 && stale_refused > 0 && read > 0, "every path was taken: kept {kept}, stale {stale_refused}, read {read}");
}

/// SIGTERM on a lone replica: `/readyz` fails at once while requests are still served during
/// the drain, then the process exits 0.
#[test]
fn sigterm_fails_readyz_first_then_drains_and_exits() {
    if !crate::server::weights_present() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut r = replica(port, "memory", &tmp.path().join("r.log"));
    let base = format!("http://127.0.0.1:{port}");
    let c = client();
    wait_ready(&c, &base, "the replica", Duration::from_secs(60));
    let id = create(&c, &base, 3);
    r.signal(libc::SIGTERM);
    let t = Instant::now();
    let ready = loop {
        let v = c.get(format!("{base}/readyz")).send().unwrap();
        if v.status() == 503 {
            break v.json::<serde_json::Value>().unwrap();
        }
        assert!(t.elapsed() < Duration::from_secs(1), "/readyz still 200 a second after SIGTERM");
    };
    assert_eq!(ready["draining"], true, "{ready}");
    // Still serving meanwhile (the balancer has not noticed yet).
    let s = post_step(&c, &base, &id, 0, true, &png(&view(0)));
    assert_eq!(s.failures, 0);
    assert_eq!(c.get(format!("{base}/healthz")).send().unwrap().status(), 200);
    assert_eq!(r.wait(Duration::from_secs(10)), Some(0), "exit code after the drain");
    assert!(t.elapsed() >= Duration::from_millis(1400), "exited before the drain time");
}

/// `vloc serve --maps FILE`: two maps in one process, each at `/maps/{name}/...`, the default
/// one also at the root routes; memory per map in `/maps`, `/readyz` and `/metrics`; a bad
/// maps file is exit 2 naming the field.
#[test]
fn several_maps_in_one_service_each_at_its_own_routes() {
    if !crate::server::weights_present() {
        return;
    }
    let w = world();
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("maps.toml");
    std::fs::write(
        &file,
        format!(
            "default = \"alpha\"\n\n[[map]]\nname = \"alpha\"\nindex = \"{}\"\nmap = \"{}\"\n\n[[map]]\nname = \"beta\"\nindex = \"{}\"\n",
            index_dir().display(),
            w.dir.join("map.yaml").display(),
            index_dir().display()
        ),
    )
    .unwrap();
    let port = free_port();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vloc"));
    cmd.current_dir(repo()).args(["serve", "--maps", file.to_str().unwrap(), "--addr", &format!("127.0.0.1:{port}"), "--estimator", "top1", "--k", "5", "--embed-workers", "1"]);
    let _p = spawn("vloc serve --maps", &mut cmd, &tmp.path().join("maps.log"));
    let base = format!("http://127.0.0.1:{port}");
    let c = client();
    wait_ready(&c, &base, "the two-map service", Duration::from_secs(90));

    let maps: serde_json::Value = c.get(format!("{base}/maps")).send().unwrap().json().unwrap();
    let list = maps["maps"].as_array().unwrap();
    assert_eq!(list.iter().map(|m| m["name"].as_str().unwrap()).collect::<Vec<_>>(), ["alpha", "beta"], "{maps}");
    assert_eq!(list[0]["default"], true);
    assert!(list.iter().all(|m| m["memory_bytes"].as_u64().unwrap() > 0), "every map's memory is measured: {maps}");
    assert!(list[1]["map"].is_null(), "beta has no static map: {maps}");
    let ready: serde_json::Value = c.get(format!("{base}/readyz")).send().unwrap().json().unwrap();
    assert_eq!(ready["ready"], true);
    assert!(ready["maps"].as_array().unwrap().iter().all(|m| m["memory_bytes"].as_u64().unwrap() > 0), "{ready}");
    let metrics = c.get(format!("{base}/metrics")).send().unwrap().text().unwrap();
    assert!(metrics.contains("vloc_map_memory_bytes{map=\"alpha\"}") && metrics.contains("vloc_map_memory_bytes{map=\"beta\"}"), "{metrics}");

    // Localization on either map; planning and episodes only where there is a static map.
    let img = png(&view(5));
    for m in ["alpha", "beta"] {
        let r = c.post(format!("{base}/maps/{m}/localize")).header("content-type", "image/png").body(img.clone()).send().unwrap();
        assert_eq!(r.status(), 200, "{m}");
        let v: serde_json::Value = r.json().unwrap();
        assert_eq!(v["state"].is_null(), m == "beta", "{m}: {v}");
    }
    let id = create(&c, &format!("{base}/maps/alpha"), 3);
    let s = post_step(&c, &format!("{base}/maps/alpha"), &id, 0, true, &png(&view(0)));
    assert_eq!(s.body["step"], 0);
    // The root routes are the default map's: the same episode.
    let info: serde_json::Value = c.get(format!("{base}/episodes/{id}")).send().unwrap().json().unwrap();
    assert_eq!(info["steps"], 1, "{info}");
    assert_eq!(c.get(format!("{base}/maps/beta/episodes/{id}")).send().unwrap().status(), 404, "episodes belong to their map");
    let r = c.post(format!("{base}/maps/beta/episodes")).json(&serde_json::json!({"goal": {"state": 3}})).send().unwrap();
    assert_eq!(r.status(), 503, "no static map: no episodes");
    assert_eq!(c.post(format!("{base}/maps/gamma/localize")).header("content-type", "image/png").body(img).send().unwrap().status(), 404);

    // A bad maps file: exit 2, the file and the field named.
    std::fs::write(&file, format!("[[map]]\nname = \"a\"\nindex = \"{0}\"\n\n[[map]]\nname = \"a\"\nindex = \"{0}\"\n", index_dir().display())).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_vloc")).current_dir(repo()).args(["serve", "--maps", file.to_str().unwrap(), "--addr", "127.0.0.1:0"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("maps.toml") && err.contains("map[1].name") && err.contains("named twice"), "{err}");
    std::fs::write(&file, "default = \"x\"\n[[map]]\nname = \"a b\"\nindex = \"i\"\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_vloc")).current_dir(repo()).args(["serve", "--maps", file.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("map[0].name"), "{err}");
}
