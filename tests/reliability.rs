//! Reliability: a defective image is refused the same way on every path that decodes one (the
//! HTTP routes and the CLI), and the server keeps serving.

use crate::fixtures::vloc_text;
use crate::server::{client, start, view, weights_present, world};
use std::io::Cursor;

fn jpeg(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// A 415 with the envelope whose message names the defect.
fn refused(r: reqwest::blocking::Response, what: &str) -> String {
    let status = r.status().as_u16();
    let v: serde_json::Value = r.json().unwrap_or_else(|e| panic!("{what}: no JSON envelope: {e}"));
    assert_eq!((status, v["error"]["code"].as_str()), (415, Some("unsupported_media_type")), "{what}: {v}");
    let m = v["error"]["message"].as_str().unwrap().to_string();
    assert!(m.contains("corrupt JPEG") && m.contains("premature end"), "{what}: {m}");
    m
}

#[test]
fn a_jpeg_cut_to_a_third_is_415_on_every_route_and_an_error_in_the_cli() {
    if !weights_present() {
        return;
    }
    let s = start(|_| {});
    let c = client();
    let good = jpeg(&view(3));
    let cut = good[..good.len() / 3].to_vec();

    let raw = c.post(s.url("/localize")).header("content-type", "image/jpeg").body(cut.clone()).send().unwrap();
    refused(raw, "raw body");
    let part = reqwest::blocking::multipart::Part::bytes(cut.clone()).file_name("q.jpg").mime_str("image/jpeg").unwrap();
    let multipart = c.post(s.url("/localize")).multipart(reqwest::blocking::multipart::Form::new().part("image", part)).send().unwrap();
    refused(multipart, "multipart");
    use base64::Engine;
    let b64 = base64::engine::general_purpose::STANDARD.encode(&cut);
    let plan = c.post(s.url("/plan")).json(&serde_json::json!({"from": {"state": 0}, "to": {"image": b64}})).send().unwrap();
    refused(plan, "base64 place");
    let ep = c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"state": 0}})).send().unwrap();
    assert_eq!(ep.status(), 201);
    let id = ep.json::<serde_json::Value>().unwrap()["id"].as_str().unwrap().to_string();
    let step = c.post(s.url(&format!("/episodes/{id}/step"))).header("content-type", "image/jpeg").body(cut.clone()).send().unwrap();
    refused(step, "episode step");
    // The server still localizes the whole image, and the episode still steps.
    let v: serde_json::Value = c.post(s.url("/localize")).header("content-type", "image/jpeg").body(good.clone()).send().unwrap().json().unwrap();
    assert_eq!(v["state"], 3, "{v}");
    let r = c.post(s.url(&format!("/episodes/{id}/step"))).header("content-type", "image/jpeg").body(good).send().unwrap();
    assert_eq!(r.status(), 200);

    // `vloc localize` names the file and the defect, exit 2 (bad input).
    let d = tempfile::tempdir().unwrap();
    let set = vloc::dataset::PosedImageSet::load(&world().dir).unwrap();
    let extractor = vloc::features::load("efficientnet-lite0", None).unwrap();
    let mut index = vloc::index::build_from_set(&set, extractor.as_ref(), &vloc::index::BuildOptions { progress: false, ..Default::default() }).unwrap();
    let idx = d.path().join("index");
    index.save(&idx, false).unwrap();
    let q = d.path().join("cut.jpg");
    std::fs::write(&q, &cut).unwrap();
    let (code, out, err) = vloc_text(&["localize", "--index", idx.to_str().unwrap(), q.to_str().unwrap()]);
    assert_eq!(code, 2, "{out}{err}");
    assert!(err.contains("cut.jpg") && err.contains("corrupt JPEG") && err.contains("premature end"), "{err}");
    assert!(out.is_empty(), "{out}");
}

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// Read until the peer closes (or `limit` passes): what the server sent.
fn read_all(s: &mut TcpStream, limit: Duration) -> (String, Duration) {
    let t = Instant::now();
    s.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    while t.elapsed() < limit {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => out.extend_from_slice(&buf[..n]),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) => break,
        }
    }
    (String::from_utf8_lossy(&out).into_owned(), t.elapsed())
}

fn envelope_code(resp: &str) -> String {
    let body = resp.split("\r\n\r\n").nth(1).unwrap_or("");
    let v: serde_json::Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("no envelope ({e}) in {resp:?}"));
    v["error"]["code"].as_str().unwrap().to_string()
}

#[test]
fn slow_idle_and_surplus_connections_are_cut_and_the_server_keeps_serving() {
    if !weights_present() {
        return;
    }
    let s = start(|cfg| {
        cfg.read_timeout = Duration::from_millis(800);
        cfg.max_connections = 6;
        cfg.body_limit = 1 << 20;
    });
    let c = client();
    let good = crate::server::png(&view(1));

    // A head dribbled slower than the timeout: the connection is closed, no answer owed.
    let mut slow = TcpStream::connect(s.addr).unwrap();
    slow.write_all(b"POST /localize HTTP/1.1\r\nHost: x\r\n").unwrap();
    let (got, took) = read_all(&mut slow, Duration::from_secs(10));
    assert!(took < Duration::from_secs(5), "slow head held for {took:?}");
    assert!(got.is_empty() || got.starts_with("HTTP/1.1 408"), "{got:?}");

    // A body dribbled slower than the timeout: 408 with the envelope, then the close.
    let mut slow = TcpStream::connect(s.addr).unwrap();
    slow.write_all(format!("POST /localize HTTP/1.1\r\nHost: x\r\nContent-Type: image/png\r\nContent-Length: {}\r\n\r\n", good.len()).as_bytes()).unwrap();
    slow.write_all(&good[..10]).unwrap();
    let (got, took) = read_all(&mut slow, Duration::from_secs(10));
    assert!(got.starts_with("HTTP/1.1 408"), "{got:?}");
    assert_eq!(envelope_code(&got), "request_timeout");
    assert!(took < Duration::from_secs(5), "{took:?}");

    // Idle connections up to the cap, then one more: 503 with the envelope.
    // The kernel completes a connect before the server's accept loop has counted it, so on a
    // loaded machine the extra connection may still find a free slot: ask again (each answered
    // one frees its slot) until the six idle ones are all counted, well before their timeout.
    let idle: Vec<TcpStream> = (0..6).map(|_| TcpStream::connect(s.addr).unwrap()).collect();
    let asked = Instant::now();
    let got = loop {
        let mut extra = TcpStream::connect(s.addr).unwrap();
        extra.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
        let (got, _) = read_all(&mut extra, Duration::from_secs(5));
        if got.starts_with("HTTP/1.1 503") || asked.elapsed() > Duration::from_millis(500) {
            break got;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(got.starts_with("HTTP/1.1 503"), "{got:?}");
    assert_eq!(envelope_code(&got), "unavailable");
    // The idle ones are closed by the read timeout, freeing their slots.
    for mut i in idle {
        let (_, took) = read_all(&mut i, Duration::from_secs(10));
        assert!(took < Duration::from_secs(5), "idle connection held for {took:?}");
    }

    // Pipelined requests are answered in order; a half-closed client still gets its answer.
    let mut p = TcpStream::connect(s.addr).unwrap();
    p.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\nGET /nope HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
    let (got, _) = read_all(&mut p, Duration::from_secs(5));
    let first = got.find("HTTP/1.1 200").expect("first answer");
    let second = got.find("HTTP/1.1 404").expect("second answer");
    assert!(first < second, "{got:?}");
    let mut h = TcpStream::connect(s.addr).unwrap();
    h.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    h.shutdown(std::net::Shutdown::Write).unwrap();
    let (got, _) = read_all(&mut h, Duration::from_secs(5));
    assert!(got.starts_with("HTTP/1.1 200"), "{got:?}");

    // Wrong methods and an oversized multipart part: 405 and 413 with the envelope.
    for (m, path) in [("GET", "/localize"), ("PUT", "/plan"), ("PATCH", "/episodes"), ("POST", "/healthz"), ("DELETE", "/localize")] {
        let r = c.request(m.parse().unwrap(), s.url(path)).send().unwrap();
        assert_eq!(crate::server::error_of(r), (405, "method_not_allowed".into()), "{m} {path}");
    }
    // (A sized body: a chunked upload cut off by the early answer is the client's send error.)
    let mut big = b"--B\r\nContent-Disposition: form-data; name=\"image\"; filename=\"q.png\"\r\nContent-Type: image/png\r\n\r\n".to_vec();
    big.extend(std::iter::repeat_n(7u8, 2 << 20));
    big.extend_from_slice(b"\r\n--B--\r\n");
    let r = c.post(s.url("/localize")).header("content-type", "multipart/form-data; boundary=B").body(big).send().unwrap();
    assert_eq!(crate::server::error_of(r), (413, "payload_too_large".into()));

    // Still serving.
    let v: serde_json::Value = c.post(s.url("/localize")).header("content-type", "image/png").body(good).send().unwrap().json().unwrap();
    assert_eq!(v["state"], 1, "{v}");
}

#[test]
fn concurrent_steps_of_one_episode_are_serialised() {
    if !weights_present() {
        return;
    }
    let s = start(|_| {});
    let c = client();
    let ep: serde_json::Value = c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"state": 0}})).send().unwrap().json().unwrap();
    let url = s.url(&format!("/episodes/{}/step", ep["id"].as_str().unwrap()));
    let img = crate::server::png(&view(5));
    let (threads, per) = (6, 3);
    let statuses: Vec<u16> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..threads)
            .map(|_| {
                let (c, url, img) = (client(), url.clone(), img.clone());
                sc.spawn(move || (0..per).map(|_| c.post(&url).header("content-type", "image/png").body(img.clone()).send().unwrap().status().as_u16()).collect::<Vec<_>>())
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    assert!(statuses.iter().all(|&st| st == 200), "{statuses:?}");
    let info: serde_json::Value = c.get(s.url(&format!("/episodes/{}", ep["id"].as_str().unwrap()))).send().unwrap().json().unwrap();
    assert_eq!(info["steps"], threads * per, "every step counted once: {info}");
}

#[test]
fn episode_churn_frees_every_slot() {
    if !weights_present() {
        return;
    }
    let s = start(|cfg| cfg.max_episodes = 4);
    let c = client();
    let img = crate::server::png(&view(2));
    let create = || c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"state": 7}})).send().unwrap();
    for i in 0..300 {
        let r = create();
        assert_eq!(r.status(), 201, "cycle {i}");
        let id = r.json::<serde_json::Value>().unwrap()["id"].as_str().unwrap().to_string();
        if i % 100 == 0 {
            let r = c.post(s.url(&format!("/episodes/{id}/step"))).header("content-type", "image/png").body(img.clone()).send().unwrap();
            assert_eq!(r.status(), 200, "cycle {i}");
        }
        assert_eq!(c.delete(s.url(&format!("/episodes/{id}"))).send().unwrap().status(), 204, "cycle {i}");
        assert_eq!(c.delete(s.url(&format!("/episodes/{id}"))).send().unwrap().status(), 404, "cycle {i}: deleted twice");
    }
    // Every slot was freed: the cap is reached only by the episodes open now.
    for _ in 0..4 {
        assert_eq!(create().status(), 201);
    }
    assert_eq!(crate::server::error_of(create()), (429, "too_many_requests".into()));
}

/// The soak in short (`vloc bench soak`'s library function): four clients of mixed traffic
/// against a child `vloc serve` for 28 s, a fault every 7 s (each kind once), limits scaled
/// down so that every fault reaches them.
#[test]
fn a_short_soak_with_each_fault_has_no_5xx_outside_the_injected_saturation() {
    if !weights_present() {
        return;
    }
    use vloc::bench::soak::{run, SoakConfig, SoakWorld};
    let w = world();
    let d = tempfile::tempdir().unwrap();
    let set = vloc::dataset::PosedImageSet::load(&w.dir).unwrap();
    let extractor = vloc::features::load("efficientnet-lite0", None).unwrap();
    let mut index = vloc::index::build_from_set(&set, extractor.as_ref(), &vloc::index::BuildOptions { progress: false, ..Default::default() }).unwrap();
    let idx = d.path().join("index");
    index.save(&idx, false).unwrap();
    let views: Vec<Vec<u8>> = (0..w.graph.state_count() as u64).map(|s| crate::server::png(&view(s))).collect();
    let graph = &w.graph;
    let shown = views.clone();
    let world = SoakWorld::new(views.len(), move |s| Ok(shown[s].clone()), move |s, a| graph.next_state(s as u32, a).map(|t| t as usize));
    let cfg = SoakConfig {
        exe: env!("CARGO_BIN_EXE_vloc").into(),
        // Synthetic views alias under an ImageNet CNN: top-1 is exact for an identical view.
        serve_args: ["--index", idx.to_str().unwrap(), "--map", w.dir.join("map.yaml").to_str().unwrap(), "--estimator", "top1", "--k", "5"].map(String::from).to_vec(),
        duration: Duration::from_secs(28),
        warmup: Duration::from_secs(3),
        clients: 4,
        fault_every: Duration::from_secs(7),
        max_connections: 24,
        max_episodes: 16,
        read_timeout: Duration::from_secs(2),
        body_limit_mib: 1,
        burst_rounds: 3,
        full_hold: Duration::from_secs(2),
        seed: 7,
    };
    let t = Instant::now();
    let rep = run(&cfg, world, views).unwrap();
    let summary = serde_json::to_string(&serde_json::json!({"faults": rep.faults, "routes": rep.routes, "errors": rep.server_errors, "failures": rep.failures})).unwrap();

    assert_eq!(rep.server_errors_outside, 0, "{summary}");
    let kinds: Vec<&str> = rep.faults.iter().map(|f| f.kind.as_str()).collect();
    assert_eq!(kinds, ["bad inputs", "slow-client storm", "full episode table"], "{summary}");
    for f in &rep.faults {
        assert!(f.ok && f.unexpected == 0, "{} answered otherwise than expected: {summary}", f.kind);
    }
    let has = |kind: &str, key: &str| rep.faults.iter().any(|f| f.kind == kind && f.answers.get(key).copied().unwrap_or(0) > 0);
    for code in ["415", "413", "400"] {
        assert!(has("bad inputs", code), "no {code} in the bad-input burst: {summary}");
    }
    assert!(has("slow-client storm", "503") && has("slow-client storm", "cut"), "{summary}");
    assert!(has("full episode table", "429"), "{summary}");
    // The storm's refusals are the saturation's 5xx, and nothing else is.
    assert!(rep.server_errors_during_saturation >= 1, "{summary}");
    assert!(rep.server_errors.iter().all(|e| e.status == 503), "{summary}");
    // The traffic: every route answered, with 2xx (or 429 while the table was full).
    for route in ["POST /localize", "POST /plan", "POST /episodes", "POST /episodes/{id}/step", "DELETE /episodes/{id}"] {
        let r = rep.routes.iter().find(|r| r.route == route).unwrap_or_else(|| panic!("no {route} traffic: {summary}"));
        assert!(r.answers.keys().any(|k| k.starts_with('2')), "{route}: {summary}");
        assert!(r.answers.keys().all(|k| k.starts_with('2') || k == "429"), "{route}: {summary}");
        assert!(r.p99_ms.is_finite() && r.p50_ms <= r.p99_ms, "{route}: {summary}");
    }
    assert!(rep.rss_start_mib > 10.0 && rep.rss_end_mib > 10.0 && rep.rss_growth_pct.is_finite(), "RSS not reported: {} -> {}", rep.rss_start_mib, rep.rss_end_mib);
    assert_eq!(rep.server_exit, "exit status: 0");
    assert!(t.elapsed() < Duration::from_secs(90), "took {:?}", t.elapsed());
}
