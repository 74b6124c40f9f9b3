//! The HTTP service end to end: the real server on a loopback port, a real HTTP client.
//!
//! The world is a small static map (5 x 4 free cells, one occupied) whose every grid state has a
//! distinct synthetic view; the index holds those views embedded with the real EfficientNet-Lite0
//! weights (made by ./setup.sh). Episodes are driven with the views of a table environment that
//! follows the graph's own transitions.

use std::io::Cursor;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Duration;
use vloc::geometry::{Action, Pose};
use vloc::map::{MapGraphOptions, NavGraph};
use vloc::server::{AppState, ServeConfig};

const W: usize = 5;
const H: usize = 4;
/// The occupied cell (col, row) in grid coordinates (row 0 = bottom).
pub(crate) const WALL: (usize, usize) = (2, 1);

pub(crate) use crate::fixtures::have_weights as weights_present;

/// A view unique to a state: smooth colour blobs placed from a per-state seed.
pub(crate) fn view(seed: u64) -> image::RgbImage {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut next = || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 33) as f32 / (1u64 << 31) as f32
    };
    let blobs: Vec<(f32, f32, f32, [f32; 3])> = (0..6).map(|_| (next() * 96.0, next() * 96.0, 8.0 + next() * 24.0, [next(), next(), next()])).collect();
    image::RgbImage::from_fn(96, 96, |x, y| {
        let mut c = [0.1f32; 3];
        for (bx, by, r, col) in &blobs {
            let d2 = (x as f32 - bx).powi(2) + (y as f32 - by).powi(2);
            let w = (-d2 / (r * r)).exp();
            for k in 0..3 {
                c[k] += w * col[k];
            }
        }
        image::Rgb(c.map(|v| (v.min(1.0) * 255.0) as u8))
    })
}

pub(crate) fn png(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

pub(crate) struct World {
    pub(crate) dir: PathBuf,
    pub(crate) graph: NavGraph,
}

pub(crate) fn world() -> &'static World {
    static W_: OnceLock<World> = OnceLock::new();
    W_.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("server-world");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("views")).unwrap();
        // PGM row 0 is the top (max y).
        let mut pgm = format!("P5\n{W} {H}\n255\n").into_bytes();
        for r in (0..H).rev() {
            for c in 0..W {
                pgm.push(if (c, r) == WALL { 0 } else { 254 });
            }
        }
        std::fs::write(dir.join("map.pgm"), pgm).unwrap();
        std::fs::write(
            dir.join("map.yaml"),
            "image: map.pgm\nresolution: 1.0\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
        )
        .unwrap();
        let map = vloc::map::StaticMap::load(&dir.join("map.yaml")).unwrap();
        let graph = vloc::map::from_static_map(&map, &MapGraphOptions::default()).unwrap();
        let mut csv = String::from("image,x,y,z,yaw_deg\n");
        for s in 0..graph.state_count() as u32 {
            let p = graph.state(s).pose;
            let name = format!("views/{s:03}.png");
            std::fs::write(dir.join(&name), png(&view(s as u64))).unwrap();
            csv.push_str(&format!("{name},{},{},0,{}\n", p.x, p.y, p.yaw_deg()));
        }
        std::fs::write(dir.join("poses.csv"), csv).unwrap();
        World { dir, graph }
    })
}

pub(crate) struct Server {
    pub(crate) addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
    state: Arc<AppState>,
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Server {
    pub(crate) fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }
}

pub(crate) fn start(tweak: impl FnOnce(&mut ServeConfig)) -> Server {
    let w = world();
    let set = vloc::dataset::PosedImageSet::load(&w.dir).unwrap();
    let extractor = vloc::features::load("efficientnet-lite0", None).unwrap();
    let index = vloc::index::build_from_set(&set, extractor.as_ref(), &Default::default()).unwrap();
    // Synthetic blob views alias under an ImageNet CNN (similarities 0.85-0.94 between states), so
    // the test server uses Rosano et al.'s top-1 estimator, for which an identical view is exact.
    let mut localizer = vloc::localize::Localizer::new(index, extractor).unwrap().with_k(5).unwrap();
    localizer.estimator = vloc::localize::Estimator::Top1;
    let mut cfg = ServeConfig {
        index: w.dir.clone(),
        map: Some(w.dir.join("map.yaml")),
        estimator: Some(vloc::localize::Estimator::Top1),
        ..ServeConfig::default()
    };
    tweak(&mut cfg);
    let graph = vloc::map::from_static_map(&vloc::map::StaticMap::load(&w.dir.join("map.yaml")).unwrap(), &MapGraphOptions::default()).unwrap();
    let state = AppState::from_parts(cfg, localizer, Some(graph)).unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let st = state.clone();
    let thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            addr_tx.send(listener.local_addr().unwrap()).unwrap();
            vloc::server::serve_on(listener, st, async move {
                let _ = rx.await;
            })
            .await
            .unwrap();
        });
    });
    let addr = addr_rx.recv_timeout(Duration::from_secs(30)).expect("server bound");
    Server { addr, stop: Some(tx), thread: Some(thread), state }
}

pub(crate) fn client() -> reqwest::blocking::Client {
    reqwest::blocking::Client::builder().timeout(Duration::from_secs(60)).build().unwrap()
}

/// Status and the envelope's code of an error response.
pub(crate) fn error_of(r: reqwest::blocking::Response) -> (u16, String) {
    let status = r.status().as_u16();
    let v: serde_json::Value = r.json().expect("error bodies are JSON envelopes");
    let code = v["error"]["code"].as_str().expect("envelope has error.code").to_string();
    assert!(v["error"]["message"].as_str().is_some_and(|m| !m.is_empty()), "{v}");
    (status, code)
}

fn post_image(c: &reqwest::blocking::Client, url: &str, bytes: Vec<u8>, ct: &str) -> reqwest::blocking::Response {
    c.post(url).header("content-type", ct).body(bytes).send().unwrap()
}

#[test]
fn routes_happy_paths() {
    if !weights_present() {
        return;
    }
    let s = start(|_| {});
    let c = client();
    let w = world();
    assert_eq!(c.get(s.url("/healthz")).send().unwrap().status(), 200);
    let ready: serde_json::Value = c.get(s.url("/readyz")).send().unwrap().json().unwrap();
    assert_eq!(ready["ready"], true);
    assert_eq!(ready["map"]["states"], w.graph.state_count());
    assert_eq!(ready["index"]["model"], "efficientnet-lite0");

    // /localize with a raw PNG body: the view of state 7 localizes onto state 7's pose.
    let p7 = w.graph.state(7).pose;
    let r = post_image(&c, &s.url("/localize?k=3&estimator=top1"), png(&view(7)), "image/png");
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().unwrap();
    assert!((v["x"].as_f64().unwrap() - p7.x).abs() < 1e-9 && (v["y"].as_f64().unwrap() - p7.y).abs() < 1e-9, "{v}");
    assert_eq!(v["state"], 7);
    assert_eq!(v["matches"].as_array().unwrap().len(), 3);
    assert!(v["timing_ms"]["forward"].as_f64().unwrap() > 0.0);
    // The same as multipart/form-data, as JPEG.
    let mut jpg = Cursor::new(Vec::new());
    view(7).write_to(&mut jpg, image::ImageFormat::Jpeg).unwrap();
    let form = reqwest::blocking::multipart::Form::new()
        .part("image", reqwest::blocking::multipart::Part::bytes(jpg.into_inner()).file_name("q.jpg").mime_str("image/jpeg").unwrap());
    let v: serde_json::Value = c.post(s.url("/localize")).multipart(form).send().unwrap().json().unwrap();
    assert_eq!(v["state"], 7, "{v}");
    // The consensus estimator is selectable per request.
    let v: serde_json::Value = post_image(&c, &s.url("/localize?estimator=consensus"), png(&view(7)), "image/png").json().unwrap();
    assert_eq!(v["estimator"], "consensus");

    // /plan between poses, states and images gives the `vloc plan --json` object.
    let body = serde_json::json!({"from": {"pose": {"x": 0.5, "y": 0.5, "yaw_deg": 0}}, "to": {"pose": {"x": 4.5, "y": 2.5, "yaw_deg": 90}}});
    let plan: serde_json::Value = c.post(s.url("/plan")).json(&body).send().unwrap().json().unwrap();
    let actions = plan["actions"].as_array().unwrap();
    assert!(!actions.is_empty());
    assert_eq!(plan["path"].as_array().unwrap().len(), actions.len() + 1);
    assert!((plan["length_m"].as_f64().unwrap() - 6.0).abs() < 1e-9, "{plan}");
    let b64 = base64_png(&view(plan["to_state"].as_u64().unwrap()));
    let body = serde_json::json!({"from": {"state": plan["from_state"]}, "to": {"image": b64}});
    let plan2: serde_json::Value = c.post(s.url("/plan")).json(&body).send().unwrap().json().unwrap();
    assert_eq!(plan2["to_state"], plan["to_state"]);
    assert_eq!(plan2["length_m"], plan["length_m"]);

    // OpenAPI lists every route; metrics count the requests made so far.
    let api: serde_json::Value = c.get(s.url("/openapi.json")).send().unwrap().json().unwrap();
    for p in ["/localize", "/plan", "/episodes", "/episodes/{id}", "/episodes/{id}/step", "/healthz", "/readyz", "/metrics"] {
        assert!(api["paths"][p].is_object(), "openapi lacks {p}");
    }
    let m = c.get(s.url("/metrics")).send().unwrap().text().unwrap();
    assert!(m.contains("vloc_http_requests_total") && m.contains("route=\"/localize\""), "{m}");
    assert!(m.contains("vloc_localize_stage_seconds"), "{m}");
}

pub(crate) fn base64_png(img: &image::RgbImage) -> String {
    use base64::Engine;
    base64::engine::general_purpose::STANDARD.encode(png(img))
}

/// A table environment over the same graph: the observation is the state's view.
pub(crate) fn step_env(g: &NavGraph, s: u32, a: Action) -> (u32, bool) {
    match g.next_state(s, a) {
        Some(n) => (n, true),
        None => (s, false),
    }
}

#[test]
fn episode_is_driven_to_its_goal() {
    if !weights_present() {
        return;
    }
    let s = start(|_| {});
    let c = client();
    let g = &world().graph;
    let start_state = g.state_at(&Pose::from_degrees(0.5, 0.5, 0.0, 0.0), "start").unwrap();
    let goal = g.state_at(&Pose::from_degrees(4.5, 3.5, 0.0, 180.0), "goal").unwrap();
    let r = c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"image": base64_png(&view(goal as u64))}, "replan_every": 5})).send().unwrap();
    assert_eq!(r.status(), 201);
    let created: serde_json::Value = r.json().unwrap();
    assert_eq!(created["goal_state"], goal);
    let id = created["id"].as_str().unwrap().to_string();
    let (mut cur, mut ok) = (start_state, true);
    let mut arrived = false;
    let mut reasons = Vec::new();
    for _ in 0..40 {
        let url = s.url(&format!("/episodes/{id}/step?last_action_ok={ok}"));
        let out: serde_json::Value = post_image(&c, &url, png(&view(cur as u64)), "image/png").json().unwrap();
        if let Some(r) = out["reason"].as_str() {
            reasons.push(r.to_string());
        }
        let action: Action = out["action"].as_str().unwrap().parse().unwrap();
        let (n, moved) = step_env(g, cur, action);
        cur = n;
        ok = moved;
        if out["arrived"] == true && cur == goal {
            arrived = true;
            break;
        }
    }
    assert!(arrived, "episode did not reach state {goal}; at {cur}, re-plans {reasons:?}");
    assert_eq!(reasons.first().map(String::as_str), Some("initial"));
    let info: serde_json::Value = c.get(s.url(&format!("/episodes/{id}"))).send().unwrap().json().unwrap();
    assert!(info["steps"].as_u64().unwrap() >= 5 && info["history"][0]["replanned"] == true, "{info}");
    assert_eq!(c.delete(s.url(&format!("/episodes/{id}"))).send().unwrap().status(), 204);
    assert_eq!(error_of(c.get(s.url(&format!("/episodes/{id}"))).send().unwrap()), (404, "not_found".into()));
}

#[test]
fn bad_input_corpus_gets_4xx_envelopes_and_the_server_keeps_answering() {
    if !weights_present() {
        return;
    }
    let s = start(|cfg| {
        cfg.max_pixels = 200_000;
        cfg.body_limit = 1 << 20;
        cfg.max_episodes = 1;
    });
    let c = client();
    let good = png(&view(3));
    let mut truncated = good.clone();
    truncated.truncate(good.len() / 2);
    let cases: Vec<(&str, Vec<u8>, &str, u16)> = vec![
        ("truncated png", truncated, "image/png", 415),
        ("zero bytes", Vec::new(), "image/png", 415),
        ("not an image", b"hello, world".to_vec(), "image/jpeg", 415),
        ("huge dimensions", png(&image::RgbImage::new(600, 400)), "image/png", 413),
        ("over the body limit", vec![0u8; 2 << 20], "image/png", 413),
        ("wrong content type", good.clone(), "text/plain", 415),
        ("no content type", good.clone(), "", 415),
        ("multipart without image", b"--x\r\nContent-Disposition: form-data; name=\"other\"\r\n\r\n1\r\n--x--\r\n".to_vec(), "multipart/form-data; boundary=x", 400),
    ];
    for (what, body, ct, want) in cases {
        let mut req = c.post(s.url("/localize")).body(body);
        if !ct.is_empty() {
            req = req.header("content-type", ct);
        }
        let (status, _) = error_of(req.send().unwrap_or_else(|e| panic!("{what}: {e:?}")));
        assert_eq!(status, want, "{what}");
    }
    // Regression (a reset seen under load): a response sent without reading the request
    // body says `Connection: close`, so a keep-alive client does not reuse the closing connection;
    // a request whose body was read keeps its connection.
    let r = post_image(&c, &s.url("/localize"), good.clone(), "text/plain");
    assert_eq!(r.headers().get("connection").map(|v| v.to_str().unwrap().to_string()), Some("close".into()));
    assert_eq!(error_of(r).0, 415);
    let r = post_image(&c, &s.url("/localize"), good.clone(), "image/png");
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers().get("connection"), None);
    assert_eq!(error_of(c.post(s.url("/localize?k=0")).header("content-type", "image/png").body(good.clone()).send().unwrap()).0, 400);
    assert_eq!(error_of(c.post(s.url("/localize?estimator=median")).header("content-type", "image/png").body(good.clone()).send().unwrap()).0, 400);

    let plan = |body: &str, ct: &str| error_of(c.post(s.url("/plan")).header("content-type", ct).body(body.to_string()).send().unwrap());
    let pose = |x: &str, y: &str| format!(r#"{{"from": {{"pose": {{"x": 0.5, "y": 0.5, "yaw_deg": 0}}}}, "to": {{"pose": {{"x": {x}, "y": {y}, "yaw_deg": 0}}}}}}"#);
    assert_eq!(plan("{not json", "application/json"), (400, "bad_request".into()));
    assert_eq!(plan(&pose("NaN", "1"), "application/json").0, 400);
    assert_eq!(plan(&pose("1e999", "1"), "application/json").0, 400);
    assert_eq!(plan(&pose("1.5", "2.5"), "image/png").0, 415);
    assert_eq!(plan(&pose("40.5", "1.5"), "application/json"), (422, "unprocessable".into()));
    // The occupied cell as a goal.
    assert_eq!(plan(&pose("2.5", "1.5"), "application/json"), (422, "unprocessable".into()));
    assert_eq!(plan(r#"{"from": {"state": 0}, "to": {"state": 99999}}"#, "application/json"), (404, "not_found".into()));
    assert_eq!(plan(r#"{"from": {"state": 0, "pose": {"x": 1, "y": 1, "yaw_deg": 0}}, "to": {"state": 1}}"#, "application/json").0, 400);
    assert_eq!(plan(r#"{"from": {"state": 0}, "to": {"image": "***"}}"#, "application/json").0, 400);
    assert_eq!(plan(r#"{"from": {"state": 0}, "to": {"statue": 1}}"#, "application/json").0, 400);

    let (status, code) = error_of(c.post(s.url("/episodes/nope/step")).header("content-type", "image/png").body(good.clone()).send().unwrap());
    assert_eq!((status, code.as_str()), (404, "not_found"));
    assert_eq!(error_of(c.get(s.url("/no/such/route")).send().unwrap()).0, 404);
    assert_eq!(error_of(c.delete(s.url("/plan")).send().unwrap()).0, 405);
    // Episode cap: the second open episode is refused with 429.
    let ep = serde_json::json!({"goal": {"state": 0}});
    assert_eq!(c.post(s.url("/episodes")).json(&ep).send().unwrap().status(), 201);
    assert_eq!(error_of(c.post(s.url("/episodes")).json(&ep).send().unwrap()).0, 429);
    assert_eq!(error_of(c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"state": 0}, "replan_every": 0})).send().unwrap()).0, 400);
    // The estimator of an episode: a known name, and refine only with a database with depth.
    assert_eq!(error_of(c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"state": 0}, "estimator": "median"})).send().unwrap()).0, 400);
    assert_eq!(error_of(c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"state": 0}, "estimator": "refine"})).send().unwrap()).0, 400);
    // Still healthy, and still localizing correctly.
    assert_eq!(c.get(s.url("/healthz")).send().unwrap().status(), 200);
    let v: serde_json::Value = post_image(&c, &s.url("/localize"), good, "image/png").json().unwrap();
    assert_eq!(v["state"], 3);
    assert_eq!(s.state.episodes.live().unwrap(), 1);
}

// Concurrent /localize requests mix passes run inline (an idle extractor) with queued, batched
// ones: every client gets its own view's state, with the similarity a lone request gets.
#[test]
fn concurrent_localize_requests_get_the_answers_of_lone_ones() {
    if !weights_present() {
        return;
    }
    let s = start(|cfg| cfg.embed_workers = 1);
    let c = client();
    let states: Vec<u64> = vec![1, 4, 7, 10, 13, 16];
    // Lone requests first (the extractor is idle: inline passes of one image).
    let lone: Vec<(u64, f64)> = states
        .iter()
        .map(|&st| {
            let v: serde_json::Value = post_image(&c, &s.url("/localize?k=1"), png(&view(st)), "image/png").json().unwrap();
            assert_eq!(v["timing_ms"]["batch_size"], 1, "{v}");
            (v["state"].as_u64().unwrap(), v["matches"][0]["similarity"].as_f64().unwrap())
        })
        .collect();
    assert_eq!(lone.iter().map(|l| l.0).collect::<Vec<_>>(), states);
    let url = s.url("/localize?k=1");
    let batches: Vec<u64> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..12)
            .map(|i| {
                let (url, states, lone) = (url.clone(), &states, &lone);
                sc.spawn(move || {
                    let c = client();
                    let mut sizes = Vec::new();
                    for r in 0..3 {
                        let j = (i + r) % states.len();
                        let v: serde_json::Value = post_image(&c, &url, png(&view(states[j])), "image/png").json().unwrap();
                        assert_eq!(v["state"].as_u64(), Some(states[j]), "{v}");
                        let sim = v["matches"][0]["similarity"].as_f64().unwrap();
                        assert!((sim - lone[j].1).abs() < 1e-4, "similarity {sim} under load vs {} alone", lone[j].1);
                        sizes.push(v["timing_ms"]["batch_size"].as_u64().unwrap());
                    }
                    sizes
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(batches.len(), 36);
    assert!(batches.iter().any(|&b| b > 1), "12 concurrent clients on one slot never formed a batch: {batches:?}");
    assert_eq!(c.get(s.url("/healthz")).send().unwrap().status(), 200);
}
