//! `vloc bench serve`: a bounded loopback load test of `POST /localize`.
//!
//! The real server is started in-process on 127.0.0.1 (an ephemeral port); `clients` concurrent
//! keep-alive HTTP/1.1 connections send a fixed number of requests in total, each a real image.
//! Beside it: the bare forward pass (the extractor on one image, no HTTP), and the process RSS
//! before and after each level. Traffic never leaves the loopback interface, and every level stops
//! after its request count or its time limit, whichever comes first.

use super::AppState;
use serde::Serialize;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};

#[derive(Debug, Clone, Serialize)]
pub struct LoadRow {
    pub clients: usize,
    pub requests: usize,
    pub errors: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub throughput_rps: f64,
    pub rss_before_mib: f64,
    pub rss_after_mib: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// Median of the bare forward pass on one image (ms).
    pub forward_ms: f64,
    pub rows: Vec<LoadRow>,
}

/// Resident set size of this process in MiB (Linux `/proc/self/status`).
pub fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

/// One keep-alive connection: send `POST /localize` with `body`, read the status and body.
async fn one_request(stream: &mut BufReader<tokio::net::TcpStream>, body: &[u8]) -> std::io::Result<u16> {
    let head = format!(
        "POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    stream.get_mut().write_all(head.as_bytes()).await?;
    stream.get_mut().write_all(body).await?;
    let mut line = String::new();
    stream.read_line(&mut line).await?;
    let status: u16 = line.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut len = 0usize;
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
            }
        }
    }
    let mut buf = vec![0u8; len];
    stream.read_exact(&mut buf).await?;
    Ok(status)
}

/// Run the load levels against a server on `state`. `images` are encoded JPEG/PNG bodies.
pub async fn run(state: Arc<AppState>, images: Vec<Vec<u8>>, clients: &[usize], requests: usize, limit: Duration) -> anyhow::Result<LoadReport> {
    anyhow::ensure!(!images.is_empty(), "no query images");
    // The bare forward pass on one decoded image, median of 7 (after one warm-up).
    let img = crate::util::decode_image(&images[0], u64::MAX)?;
    let loc = state.localizer.clone();
    let forward_ms = tokio::task::spawn_blocking(move || -> anyhow::Result<f64> {
        loc.embed(std::slice::from_ref(&img))?;
        let mut t: Vec<f64> = (0..7)
            .map(|_| {
                let s = Instant::now();
                loc.embed(std::slice::from_ref(&img)).map(|_| s.elapsed().as_secs_f64() * 1e3)
            })
            .collect::<Result<_, _>>()?;
        t.sort_by(f64::total_cmp);
        Ok(t[3])
    })
    .await??;

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(super::serve_on(listener, state, async move {
        let _ = stop_rx.await;
    }));
    let images = Arc::new(images);
    let mut rows = Vec::new();
    for &c in clients {
        let rss_before_mib = rss_mib();
        let next = Arc::new(AtomicUsize::new(0));
        let deadline = Instant::now() + limit;
        let t0 = Instant::now();
        let mut tasks = Vec::new();
        for _ in 0..c.max(1) {
            let (next, images) = (next.clone(), images.clone());
            tasks.push(tokio::spawn(async move {
                let mut lat = Vec::new();
                let mut errors = 0usize;
                let mut conn = match tokio::net::TcpStream::connect(addr).await {
                    Ok(s) => BufReader::new(s),
                    Err(_) => return (lat, 1),
                };
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= requests || Instant::now() > deadline {
                        break;
                    }
                    let s = Instant::now();
                    match one_request(&mut conn, &images[i % images.len()]).await {
                        Ok(200) => lat.push(s.elapsed().as_secs_f64() * 1e3),
                        Ok(_) => errors += 1,
                        Err(_) => {
                            errors += 1;
                            match tokio::net::TcpStream::connect(addr).await {
                                Ok(s) => conn = BufReader::new(s),
                                Err(_) => break,
                            }
                        }
                    }
                }
                (lat, errors)
            }));
        }
        let mut lat = Vec::new();
        let mut errors = 0;
        for t in tasks {
            let (l, e) = t.await?;
            lat.extend(l);
            errors += e;
        }
        let secs = t0.elapsed().as_secs_f64();
        lat.sort_by(f64::total_cmp);
        rows.push(LoadRow {
            clients: c,
            requests: lat.len() + errors,
            errors,
            p50_ms: percentile(&lat, 0.5),
            p99_ms: percentile(&lat, 0.99),
            throughput_rps: lat.len() as f64 / secs,
            rss_before_mib,
            rss_after_mib: rss_mib(),
        });
    }
    let _ = stop_tx.send(());
    server.await??;
    Ok(LoadReport { forward_ms, rows })
}
