//! The map viewer: its read-only routes (in the service and in `vloc report serve`), and the page
//! itself driven in headless Chromium against a real `vloc serve` process on loopback.

use crate::server::{self, client, error_of, png, view, world};
use crate::webdriver::{self, Driver};
use serde_json::{json, Value};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use vloc::eval::episodes::{Difficulty, Episode, EpisodeInfo, EpisodeSet, Goal};
use vloc::eval::metrics::EpisodeOutcome;
use vloc::eval::nav::{EpisodeResult, ReplanRecord};
use vloc::geometry::{Action, Pose};

const RADIUS_M: f64 = 1.0;

fn xyd(g: &vloc::map::NavGraph, s: u32) -> [f64; 3] {
    let p = g.state(s).pose;
    [p.x, p.y, p.yaw_deg()]
}

/// Two agents on one episode of the test world, recorded as `vloc eval nav` records them (the
/// real `EpisodeResult` / `EpisodeSet` types, so the files have the report's fields): `lb` driven
/// through the server's episode API in a table environment over the graph, `oracle` following
/// the server's `/plan`. Returns the rows and the id of the LB's server episode (left open).
fn write_report(dir: &Path, base: &str) -> (Vec<EpisodeResult>, String) {
    let c = client();
    let g = &world().graph;
    let start = g.state_at(&Pose::from_degrees(0.5, 0.5, 0.0, 0.0), "start").unwrap();
    let goal = g.state_at(&Pose::from_degrees(4.5, 3.5, 0.0, 180.0), "goal").unwrap();
    let goal_xy = g.state(goal).pose;
    let dist = |s: u32| g.state(s).pose.planar_distance(&goal_xy);
    let outcome = |traj: &[u32], success_stop: bool| EpisodeOutcome {
        success: traj.iter().any(|&s| dist(s) <= RADIUS_M),
        success_stop,
        steps: (traj.len() - 1) as u32,
        path_length_m: traj.windows(2).map(|w| g.state(w[0]).pose.planar_distance(&g.state(w[1]).pose)).sum(),
        euclidean_distance: dist(start),
        geodesic_distance: None,
        min_distance: traj.iter().map(|&s| dist(s)).fold(f64::INFINITY, f64::min),
    };
    let blank = |agent: &str| EpisodeResult::unstarted("0", agent, Some(Difficulty::Easy), outcome(&[start], false));

    // lb: the server's LB episode, observations = the views of the true states.
    let created: Value = c
        .post(format!("{base}/episodes"))
        .json(&json!({"goal": {"image": server::base64_png(&view(goal as u64))}, "replan_every": 5}))
        .send()
        .unwrap()
        .json()
        .unwrap();
    let id = created["id"].as_str().unwrap().to_string();
    let mut lb = blank("lb");
    let (mut cur, mut ok, mut traj) = (start, true, vec![start]);
    for step in 0..40 {
        let out: Value = c
            .post(format!("{base}/episodes/{id}/step?last_action_ok={ok}"))
            .header("content-type", "image/png")
            .body(png(&view(cur as u64)))
            .send()
            .unwrap()
            .json()
            .unwrap();
        if out["replanned"] == true {
            let e = &out["estimate"];
            let est = [e["x"].as_f64().unwrap(), e["y"].as_f64().unwrap(), e["yaw_deg"].as_f64().unwrap()];
            let truth = xyd(g, cur);
            lb.replans.push(ReplanRecord {
                step,
                reason: out["reason"].as_str().unwrap().into(),
                estimate: Some(est),
                truth,
                error_m: Some(((est[0] - truth[0]).powi(2) + (est[1] - truth[1]).powi(2)).sqrt()),
                yaw_error_deg: None,
            });
        }
        if out["arrived"] == true {
            lb.stop_step = Some(step as u32);
            break;
        }
        let action: Action = out["action"].as_str().unwrap().parse().unwrap();
        let (n, moved) = server::step_env(g, cur, action);
        lb.blocked += u32::from(!moved);
        lb.actions.push(action);
        cur = n;
        ok = moved;
        traj.push(cur);
    }
    lb.outcome = outcome(&traj, lb.stop_step.is_some() && dist(cur) <= RADIUS_M);
    lb.reached_step = traj.iter().position(|&s| dist(s) <= RADIUS_M).map(|p| p as u32);
    lb.episode_steps = (traj.len() - 1) as u32;
    lb.trajectory = traj.iter().map(|&s| xyd(g, s)).collect();
    assert!(lb.replans.len() >= 2, "the LB episode re-planned {} times", lb.replans.len());

    // oracle: the shortest path.
    let plan: Value = c.post(format!("{base}/plan")).json(&json!({"from": {"state": start}, "to": {"state": goal}})).send().unwrap().json().unwrap();
    let mut oracle = blank("oracle");
    let states: Vec<u32> = plan["path"].as_array().unwrap().iter().map(|p| p["state"].as_u64().unwrap() as u32).collect();
    oracle.actions = plan["actions"].as_array().unwrap().iter().map(|a| a.as_str().unwrap().parse().unwrap()).collect();
    oracle.trajectory = states.iter().map(|&s| xyd(g, s)).collect();
    oracle.outcome = outcome(&states, true);
    oracle.episode_steps = (states.len() - 1) as u32;
    oracle.reached_step = states.iter().position(|&s| dist(s) <= RADIUS_M).map(|p| p as u32);
    oracle.stop_step = Some(oracle.episode_steps);

    let sp = g.state(start).pose;
    let set = EpisodeSet {
        protocol: "ignet".into(),
        seed: 0,
        max_steps: 40,
        episodes: vec![Episode {
            episode_id: "0".into(),
            scene_id: "viewer-test".into(),
            start_position: [sp.x, sp.y, 0.0],
            start_rotation: vloc::eval::episodes::yaw_to_quat(sp.yaw),
            goals: vec![Goal { position: [goal_xy.x, goal_xy.y, 0.0], radius: RADIUS_M }],
            info: EpisodeInfo { geodesic_distance: None, euclidean_distance: dist(start), difficulty: Some(Difficulty::Easy), target_distance: None },
            goal_yaw_deg: goal_xy.yaw_deg(),
            goal_image: None,
            start_state: Some(start),
            goal_state: Some(goal),
        }],
        rejected_by_oracle: Default::default(),
        bin_edges_m: None,
        impossible_bins: Default::default(),
    };
    let rows = vec![lb, oracle];
    let mut jsonl = String::new();
    for r in &rows {
        let mut v = serde_json::to_value(r).unwrap();
        // A field this version does not know: the page must ignore it.
        v["future_field"] = json!({"anything": [1, 2, 3]});
        jsonl.push_str(&v.to_string());
        jsonl.push('\n');
    }
    std::fs::write(dir.join("trajectories.jsonl"), jsonl).unwrap();
    std::fs::write(dir.join("episodes.json"), serde_json::to_vec_pretty(&set).unwrap()).unwrap();
    std::fs::write(dir.join("summary.json"), br#"{"format": "vloc-eval-nav/1", "export": null}"#).unwrap();
    (rows, id)
}

#[test]
fn service_serves_the_viewer_and_its_data() {
    if !server::weights_present() {
        return;
    }
    let report = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer-service-report");
    let _ = std::fs::remove_dir_all(&report);
    std::fs::create_dir_all(&report).unwrap();
    let s = server::start(|cfg| cfg.report = Some(report.clone()));
    let c = client();
    let w = world();

    let page = c.get(s.url("/")).send().unwrap();
    assert!(page.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let html = page.text().unwrap();
    assert!(html.contains("/viewer/app.js") && html.contains("role=\"tablist\""), "{html}");
    let js = c.get(s.url("/viewer/app.js")).send().unwrap();
    assert!(js.headers()["content-type"].to_str().unwrap().starts_with("text/javascript"));
    assert!(js.text().unwrap().contains("class MapView"));
    // The page needs nothing from outside this server.
    assert!(!html.contains("http://") && !html.contains("https://"), "the page references an outside URL");

    let cfg: Value = c.get(s.url("/viewer/config")).send().unwrap().json().unwrap();
    assert_eq!((cfg["mode"].as_str(), cfg["api"].as_bool(), cfg["map"].as_bool()), (Some("service"), Some(true), Some(true)), "{cfg}");

    // The map: metadata, the PNG in image order (row 0 = max y: the wall at grid row 1 of 4 is image row 2).
    let m: Value = c.get(s.url("/map")).send().unwrap().json().unwrap();
    assert_eq!((m["width"].as_u64(), m["height"].as_u64(), m["states"].as_u64()), (Some(5), Some(4), Some(w.graph.state_count() as u64)), "{m}");
    assert_eq!(m["bounds"], json!([0.0, 0.0, 5.0, 4.0]));
    let img = image::load_from_memory(&c.get(s.url("/map/image.png")).send().unwrap().bytes().unwrap()).unwrap().to_luma8();
    assert_eq!(img.dimensions(), (5, 4));
    let (wc, wr) = server::WALL;
    assert!(img.get_pixel(wc as u32, (3 - wr) as u32)[0] < 100 && img.get_pixel(0, 0)[0] == 255);
    let st: Value = c.get(s.url("/map/states")).send().unwrap().json().unwrap();
    assert_eq!(st["count"].as_u64(), Some(w.graph.state_count() as u64));
    let p7 = w.graph.state(7).pose;
    assert_eq!((st["x"][7].as_f64(), st["y"][7].as_f64()), (Some(p7.x), Some(p7.y)));

    // The database: entries, thumbnails and original files; matches name their row.
    let db: Value = c.get(s.url("/database?offset=2&limit=3")).send().unwrap().json().unwrap();
    assert_eq!((db["count"].as_u64(), db["entries"].as_array().unwrap().len()), (Some(w.graph.state_count() as u64), 3));
    assert_eq!(db["entries"][0]["id"], 2);
    let thumb = c.get(s.url("/database/7/image")).send().unwrap();
    assert_eq!(thumb.headers()["content-type"], "image/png");
    let thumb = image::load_from_memory(&thumb.bytes().unwrap()).unwrap();
    assert_eq!((thumb.width(), thumb.height()), (96, 96)); // under the 160 px cap: unchanged
    let full = c.get(s.url("/database/7/image?full=true")).send().unwrap().bytes().unwrap();
    assert_eq!(full.as_ref(), std::fs::read(w.dir.join("views/007.png")).unwrap().as_slice());
    assert_eq!(error_of(c.get(s.url("/database/99999/image")).send().unwrap()), (404, "not_found".into()));
    assert_eq!(error_of(c.get(s.url("/database/x/image")).send().unwrap()).0, 400);
    assert_eq!(error_of(c.get(s.url("/database?limit=many")).send().unwrap()).0, 400);
    let loc: Value = c.post(s.url("/localize?k=3")).header("content-type", "image/png").body(png(&view(7))).send().unwrap().json().unwrap();
    assert_eq!(loc["matches"][0]["id"], 7, "{loc}");

    // /plan reports the planner's time beside the plan.
    let plan: Value = c.post(s.url("/plan")).json(&json!({"from": {"state": 0}, "to": {"state": 40}})).send().unwrap().json().unwrap();
    assert!(plan["timing_ms"]["plan"].as_f64().unwrap() >= 0.0 && plan["timing_ms"]["total"].as_f64().unwrap() >= plan["timing_ms"]["plan"].as_f64().unwrap(), "{plan}");
    assert!(plan["actions"].as_array().is_some());

    // Report files: only the report's own names, only once they exist.
    assert_eq!(error_of(c.get(s.url("/report/trajectories.jsonl")).send().unwrap()), (404, "not_found".into()));
    std::fs::write(report.join("trajectories.jsonl"), "{}\n").unwrap();
    assert_eq!(c.get(s.url("/report/trajectories.jsonl")).send().unwrap().text().unwrap(), "{}\n");
    let listing: Value = c.get(s.url("/report")).send().unwrap().json().unwrap();
    assert_eq!(listing["files"], json!(["trajectories.jsonl"]));

    let api: Value = c.get(s.url("/openapi.json")).send().unwrap().json().unwrap();
    for p in ["/", "/viewer/config", "/map", "/map/image.png", "/map/states", "/database", "/database/{id}/image", "/report", "/report/{file}", "/plan"] {
        assert!(api["paths"][p].is_object(), "openapi lacks {p}");
    }
    assert!(api["components"]["schemas"]["PlanResponse"].is_object());
}

#[test]
fn report_server_refuses_everything_but_the_report_files() {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer-report-serve");
    let _ = std::fs::remove_dir_all(&root);
    let dir = root.join("report");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(root.join("secret.txt"), "outside").unwrap();
    std::fs::write(dir.join("trajectories.jsonl"), "{\"episode_id\": \"0\"}\n").unwrap();
    std::fs::write(dir.join("other.txt"), "not a report file").unwrap();
    // A report file name that points out of the report.
    #[cfg(unix)]
    std::os::unix::fs::symlink(root.join("secret.txt"), dir.join("summary.json")).unwrap();
    // The map of the server tests' world, given explicitly (this report's summary names no export).
    let map = world().dir.join("map.yaml");
    let cfg = vloc::server::viewer::ReportServeConfig { addr: "127.0.0.1:0".parse().unwrap(), dir: dir.clone(), map: Some(map) };
    let state = vloc::server::viewer::report_state(&cfg).unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let (atx, arx) = std::sync::mpsc::channel();
    let th = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async move {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            atx.send(l.local_addr().unwrap()).unwrap();
            vloc::server::viewer::serve_report_on(l, state, async move {
                let _ = rx.await;
            })
            .await
            .unwrap();
        });
    });
    let addr = arx.recv_timeout(Duration::from_secs(10)).unwrap();
    let url = |p: &str| format!("http://{addr}{p}");
    let c = client();
    assert_eq!(c.get(url("/report/trajectories.jsonl")).send().unwrap().text().unwrap(), "{\"episode_id\": \"0\"}\n");
    let cfg: Value = c.get(url("/viewer/config")).send().unwrap().json().unwrap();
    assert_eq!((cfg["mode"].as_str(), cfg["api"].as_bool(), cfg["map"].as_bool()), (Some("report"), Some(false), Some(true)), "{cfg}");
    assert_eq!(cfg["report"]["files"], json!(["trajectories.jsonl"]), "the symlink out of the report is not listed as a file: {cfg}");
    for bad in ["/report/other.txt", "/report/..%2Fsecret.txt", "/report/%2e%2e%2fsecret.txt", "/report/summary.json", "/report/%2Fetc%2Fpasswd", "/report/episodes.json"] {
        let r = c.get(url(bad)).send().unwrap();
        assert_eq!(r.headers()["content-type"], "application/json", "{bad}");
        let (status, code) = error_of(r);
        assert_eq!((status, code.as_str()), (404, "not_found"), "{bad}");
    }
    // Raw request lines, as a client that does not normalise dot segments sends them.
    for raw in ["/report/../secret.txt", "/report/%2e%2e/secret.txt", "/report/%2e%2e%2fsecret.txt", "/report/..", "/report/%2e%2e"] {
        use std::io::{Read, Write};
        let mut t = std::net::TcpStream::connect(addr).unwrap();
        write!(t, "GET {raw} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").unwrap();
        let mut resp = String::new();
        t.read_to_string(&mut resp).unwrap();
        assert!(resp.starts_with("HTTP/1.1 404") && resp.contains("\"not_found\"") && !resp.contains("outside"), "{raw}: {resp}");
    }
    // No API in report mode: its routes are unknown, with the same envelope.
    assert_eq!(error_of(c.post(url("/localize")).body("x").send().unwrap()), (404, "not_found".into()));
    assert_eq!(error_of(c.post(url("/map")).send().unwrap()).0, 405);
    let m: Value = c.get(url("/map")).send().unwrap().json().unwrap();
    assert_eq!(m["states"], Value::Null, "report mode builds the graph only on demand");
    let st: Value = c.get(url("/map/states")).send().unwrap().json().unwrap();
    assert_eq!(st["count"].as_u64(), Some(world().graph.state_count() as u64));
    assert!(c.get(url("/")).send().unwrap().text().unwrap().contains("/viewer/app.js"));
    let _ = tx.send(());
    th.join().unwrap();
}

#[test]
fn report_serve_cli_refuses_bad_input_with_exit_2() {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer-report-cli");
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let run = |args: &[&str]| Command::new(env!("CARGO_BIN_EXE_vloc")).args(args).output().unwrap();
    let dir = root.to_str().unwrap();
    let o = run(&["report", "serve", &format!("{dir}/missing")]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a directory"), "{o:?}");
    let o = run(&["report", "serve", dir]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no trajectories.jsonl"), "{o:?}");
    std::fs::write(root.join("trajectories.jsonl"), "").unwrap();
    let o = run(&["report", "serve", dir, "--map", &format!("{dir}/nope.yaml")]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--map"), "{o:?}");
}

/// `vloc serve` as a child process; killed on drop.
struct ServeProcess {
    child: Child,
    base: String,
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn_serve(index: &Path, map: &Path, report: &Path) -> ServeProcess {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vloc"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["serve", "--estimator", "top1", "--k", "5", "--addr", "127.0.0.1:0"])
        .arg("--index")
        .arg(index)
        .arg("--map")
        .arg(map)
        .arg("--report")
        .arg(report)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start vloc serve");
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let base = loop {
        match lines.next() {
            Some(Ok(l)) => {
                if let Some(u) = l.strip_prefix("vloc: serving on ") {
                    break u.trim().to_string();
                }
            }
            other => panic!("vloc serve exited before serving: {other:?}"),
        }
    };
    // Keep draining stderr so the server never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    ServeProcess { child, base }
}

/// Numeric arrays equal as numbers (JSON 0 and 0.0 alike).
#[track_caller]
fn assert_nums(got: &Value, want: &Value, what: &str) {
    let nums = |v: &Value| v.as_array().unwrap_or_else(|| panic!("{what}: not an array: {v}")).iter().map(f).collect::<Vec<f64>>();
    assert_eq!(nums(got), nums(want), "{what}");
}

fn f(v: &Value) -> f64 {
    v.as_str().and_then(|s| s.parse().ok()).or_else(|| v.as_f64()).unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn viewer_in_headless_chromium() {
    let Some(browser) = webdriver::browser() else { return };
    if !server::weights_present() {
        return;
    }
    let w = world();
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer-e2e");
    let _ = std::fs::remove_dir_all(&root);
    let shots = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer-screenshots");
    std::fs::create_dir_all(&shots).unwrap();
    let report = root.join("report");
    std::fs::create_dir_all(&report).unwrap();
    // The index of the world's views, on disk for the server process.
    let set = vloc::dataset::PosedImageSet::load(&w.dir).unwrap();
    let extractor = vloc::features::load("efficientnet-lite0", None).unwrap();
    let mut index = vloc::index::build_from_set(&set, extractor.as_ref(), &Default::default()).unwrap();
    index.save(&root.join("index"), true).unwrap();
    let srv = spawn_serve(&root.join("index"), &w.dir.join("map.yaml"), &report);
    let (rows, live_id) = write_report(&report, &srv.base);
    let c = client();

    let driver = Driver::start(&browser);
    let s = driver.session(&browser, &root.join("profile"), 1280, 800);
    // The viewport itself at 1280 x 800 (a headless window's size includes no page chrome, but
    // be exact): device metrics, as for the phone below.
    s.cdp("Emulation.setDeviceMetricsOverride", json!({"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": false}));
    s.goto(&format!("{}/", srv.base));
    s.wait_for("the page to load", "return document.body.dataset.ready === '1'", Duration::from_secs(30));
    assert_nums(&s.js("return [innerWidth, innerHeight]", json!([])), &json!([1280, 800]), "viewport");

    // Keyboard: the tabs follow the arrow keys.
    s.js("document.getElementById('tab-map').focus()", json!([]));
    s.press("\u{E014}"); // ArrowRight
    assert_eq!(s.js("return document.activeElement.id + ' ' + document.getElementById('tab-localize').getAttribute('aria-selected')", json!([])), "tab-localize true");
    assert_eq!(s.js("return document.getElementById('panel-localize').hidden", json!([])), false);

    // ---- Localize a known image (state 7's view) through the file input ----
    let q = root.join("query-state7.png");
    std::fs::write(&q, png(&view(7))).unwrap();
    s.send_keys("#loc-file", q.to_str().unwrap());
    s.wait_for("the localization", "return document.getElementById('loc-result').dataset.x", Duration::from_secs(60));
    let api: Value = c.post(format!("{}/localize?k=5", srv.base)).header("content-type", "image/png").body(png(&view(7))).send().unwrap().json().unwrap();
    let shown = s.js("const d = document.getElementById('loc-result').dataset; return [d.x, d.y, d.yaw, d.estimator, d.state, d.score]", json!([]));
    assert_eq!((f(&shown[0]), f(&shown[1]), f(&shown[2])), (api["x"].as_f64().unwrap(), api["y"].as_f64().unwrap(), api["yaw_deg"].as_f64().unwrap()), "page {shown} vs API {api}");
    assert_eq!(shown[3], api["estimator"]);
    assert_eq!(shown[4].as_str().unwrap(), api["state"].to_string());
    assert_eq!(api["state"], 7);
    let n_thumbs = s.wait_for(
        "the match thumbnails",
        "const im = [...document.querySelectorAll('#loc-matches img')]; return im.length && im.every(i => i.complete && i.naturalWidth > 0) ? im.length : 0",
        Duration::from_secs(20),
    );
    assert_eq!(n_thumbs.as_u64(), Some(api["matches"].as_array().unwrap().len() as u64));
    assert_eq!(s.js("return document.querySelectorAll('#map-main [data-match]').length", json!([])).as_u64(), Some(5), "the matches are drawn on the map");
    s.screenshot(&shots.join("01-localize-1280x800.png"));

    // ---- Plan between two clicked points ----
    s.click("#tab-plan");
    s.click("#pick-start");
    let at = |x: f64, y: f64| {
        let p = s.js("return vloc.main.worldToClient(arguments[0], arguments[1])", json!([x, y]));
        (p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap())
    };
    let (x, y) = at(0.5, 0.5);
    s.click_at(x, y);
    assert_eq!(s.js("return document.getElementById('pick-goal').getAttribute('aria-pressed')", json!([])), "true", "picking the start arms the goal");
    let (x, y) = at(4.5, 2.5);
    s.click_at(x, y);
    s.wait_for("the plan", "return document.getElementById('plan-result').dataset.steps", Duration::from_secs(30));
    let req = s.js("return document.getElementById('plan-result').dataset.request", json!([]));
    let req: Value = serde_json::from_str(req.as_str().unwrap()).unwrap();
    let api: Value = c.post(format!("{}/plan", srv.base)).json(&req).send().unwrap().json().unwrap();
    let n_api = api["actions"].as_array().unwrap().len();
    let shown = s.js(
        "const d = document.getElementById('plan-result').dataset; return [Number(d.steps), document.querySelectorAll('#plan-steps li').length, Number(document.getElementById('plan-path').dataset.points), Number(d.from), Number(d.to)]",
        json!([]),
    );
    assert_nums(&shown, &json!([n_api, n_api, n_api + 1, api["from_state"], api["to_state"]]), &format!("page vs API {api}"));
    let g = &w.graph;
    assert_eq!(api["from_state"].as_u64(), Some(g.state_at(&Pose::from_degrees(0.5, 0.5, 0.0, 0.0), "start").unwrap() as u64), "the start click landed in cell (0, 0): {req}");
    assert_eq!(api["to_state"].as_u64(), Some(g.state_at(&Pose::from_degrees(4.5, 2.5, 0.0, 0.0), "goal").unwrap() as u64), "the goal click landed in cell (4, 2): {req}");
    assert!(n_api > 0);
    s.screenshot(&shots.join("02-plan-1280x800.png"));
    // An occupied goal: the API's envelope, shown as an alert; the last plan is hidden.
    s.click("#pick-goal");
    let (x, y) = at(2.5, 1.5);
    s.click_at(x, y);
    let code = s.wait_for("the plan error", "const e = document.getElementById('plan-error'); return !e.hidden && e.dataset.code", Duration::from_secs(30));
    assert_eq!(code, "unprocessable");
    let msg = s.js("return document.getElementById('plan-error').textContent", json!([]));
    assert!(msg.as_str().unwrap().starts_with("422 unprocessable:") && msg.as_str().unwrap().contains("occupied"), "{msg}");
    s.screenshot(&shots.join("03-plan-error-1280x800.png"));

    // ---- Play an episode of the served report ----
    s.click("#tab-episodes");
    let n = s.wait_for("the report's episodes", "return document.getElementById('ep-list').options.length", Duration::from_secs(20));
    assert_eq!(n.as_u64(), Some(rows.len() as u64));
    let lb = &rows[0];
    assert_eq!(s.js("return document.getElementById('ep-list').value", json!([])).as_str().unwrap().split('|').nth(1), Some("lb"));
    let state_at_step = || s.js("const d = document.getElementById('ep-state').dataset; return [Number(d.step), Number(d.x), Number(d.y), Number(d.yaw), Number(d.replans)]", json!([]));
    let expect = |k: usize| {
        let t = lb.trajectory[k];
        json!([k, t[0], t[1], t[2], lb.replans.iter().filter(|r| r.step <= k).count()])
    };
    assert_nums(&state_at_step(), &expect(0), "step 0");
    for k in 1..=3 {
        s.click("#ep-next");
        assert_nums(&state_at_step(), &expect(k), &format!("after {k} x next"));
    }
    let last = lb.trajectory.len() - 1;
    assert_eq!(s.js("return Number(document.getElementById('ep-step').max)", json!([])).as_u64(), Some(last as u64));
    s.js("const e = document.getElementById('ep-speed'); e.value = '50'; e.dispatchEvent(new Event('change'))", json!([]));
    s.click("#ep-first");
    s.click("#ep-play");
    s.wait_for("the episode to play to its end", &format!("return document.getElementById('ep-player').dataset.playing === 'false' && Number(document.getElementById('ep-state').dataset.step) === {last}"), Duration::from_secs(30));
    assert_nums(&state_at_step(), &expect(last), "after playing");
    assert_eq!(s.js("return document.querySelectorAll('#ep-replans li[data-step]').length", json!([])).as_u64(), Some(lb.replans.len() as u64));
    assert_eq!(s.js("return document.querySelectorAll('#map-main [data-layer=success-radius]').length", json!([])).as_u64(), Some(1), "the goal's success radius is drawn");
    // Filters: outcome and agent.
    s.js("const e = document.getElementById('ep-agent'); e.value = 'oracle'; e.dispatchEvent(new Event('change'))", json!([]));
    assert_eq!(s.js("return document.getElementById('ep-count').textContent", json!([])), "1");
    s.js("const e = document.getElementById('ep-agent'); e.value = ''; e.dispatchEvent(new Event('change'))", json!([]));
    // Side by side: the oracle on the same episode, one step slider for both.
    s.js("const l = document.getElementById('ep-list'); l.value = l.options[0].value; l.dispatchEvent(new Event('change'))", json!([]));
    s.click("#ep-compare option:nth-child(2)");
    s.wait_for("the second map", "return !document.getElementById('map-second').hidden && document.getElementById('ep-state-cmp')", Duration::from_secs(10));
    s.click("#ep-next");
    let cmp = s.js("const d = document.getElementById('ep-state-cmp').dataset; return [Number(d.step), Number(d.x), Number(d.y)]", json!([]));
    let o = &rows[1].trajectory[1];
    assert_nums(&cmp, &json!([1, o[0], o[1]]), "the second agent at step 1");
    s.screenshot(&shots.join("04-episodes-1280x800.png"));

    // ---- A phone-sized viewport: the same page stacks the map over the controls ----
    s.cdp("Emulation.setDeviceMetricsOverride", json!({"width": 390, "height": 844, "deviceScaleFactor": 1, "mobile": true}));
    std::thread::sleep(Duration::from_millis(400));
    let overflow = s.js("return document.documentElement.scrollWidth - innerWidth", json!([]));
    assert!(overflow.as_i64().unwrap() <= 0, "horizontal overflow of {overflow} px at 390 px wide");
    s.screenshot(&shots.join("05-episodes-phone-390x844.png"));
    s.click("#tab-plan");
    s.screenshot(&shots.join("06-plan-phone-390x844.png"));

    // ---- The LB's episode on the server, opened live: its re-plans and estimates, no true pose ----
    s.cdp("Emulation.setDeviceMetricsOverride", json!({"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": false}));
    s.click("#tab-episodes");
    s.send_keys("#ep-live-id", &live_id);
    s.click("#ep-live-go");
    s.wait_for("the live episode", "return document.getElementById('ep-list').value.includes('(live)')", Duration::from_secs(20));
    assert_eq!(s.js("return document.querySelectorAll('#ep-replans li[data-step]').length", json!([])).as_u64(), Some(lb.replans.len() as u64));
    s.click("#ep-last");
    let last_est = lb.replans.last().unwrap().estimate.unwrap();
    let shown = s.js("return document.getElementById('ep-state').textContent", json!([]));
    assert!(shown.as_str().unwrap().contains(&format!("x {:.2}, y {:.2}", last_est[0], last_est[1])), "{shown}");
    assert_eq!(s.js("return document.querySelectorAll('#map-main [data-layer=goal]').length", json!([])).as_u64(), Some(1), "the live goal state is drawn");

    // ---- No console errors: the page's own record and the browser's log ----
    let recorded = s.js("const e = document.getElementById('console-errors'); return [e.dataset.count, e.textContent]", json!([]));
    assert_eq!(recorded[0], "0", "page errors: {}", recorded[1]);
    let severe: Vec<Value> = s.browser_log().into_iter().filter(|e| e["level"] == "SEVERE").collect();
    // The one expected failure: the occupied goal's 422, which the browser logs as a failed resource.
    let unexpected: Vec<&Value> = severe.iter().filter(|e| !e["message"].as_str().unwrap_or("").contains("/plan - Failed to load resource: the server responded with a status of 422")).collect();
    assert!(unexpected.is_empty(), "console errors: {unexpected:?}");
    eprintln!("screenshots in {}", shots.display());
}
