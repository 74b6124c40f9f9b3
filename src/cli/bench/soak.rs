//! `vloc bench soak`: mixed traffic against a child `vloc serve` with a fault every interval.

use crate::bench::soak::{SoakConfig, SoakReport, SoakWorld, TARGET_RSS_GROWTH_PCT};
use crate::cli::BadInput;
use clap::Args;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Args)]
pub struct BenchSoakArgs {
    /// Length of the run after the warm-up, minutes.
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// Concurrent keep-alive traffic clients.
    #[arg(long, default_value_t = 16)]
    clients: usize,
    /// Seconds between faults (bad inputs, slow-client storm, full episode table, in turn).
    #[arg(long, default_value_t = 60.0)]
    fault_every_s: f64,
    /// Seconds of traffic before the run; the RSS baseline is taken at its end (the server's
    /// RSS climbs for about a minute of 16 clients).
    #[arg(long, default_value_t = 60.0)]
    warmup_s: f64,
    /// The export whose grid views are the queries and the episodes' observations.
    #[arg(long, default_value = "data/freedoom2-map01")]
    data: PathBuf,
    #[arg(long, default_value = crate::server::DEFAULT_INDEX)]
    index: PathBuf,
    #[arg(long, default_value = crate::server::DEFAULT_MAP)]
    map: PathBuf,
    /// The server's default estimator (default: its own, refine when the database has depth).
    #[arg(long, value_enum)]
    estimator: Option<crate::localize::Estimator>,
    /// The server's --max-connections (the storm opens more than this).
    #[arg(long, default_value_t = 512)]
    max_connections: usize,
    /// The server's --max-episodes (the full-table fault creates up to it).
    #[arg(long, default_value_t = 256)]
    max_episodes: usize,
    /// The server's --read-timeout-s (the storm's connections must be cut by then).
    #[arg(long, default_value_t = 30.0)]
    read_timeout_s: f64,
    /// The server's --body-limit-mib (the oversized body is one byte over).
    #[arg(long, default_value_t = 16)]
    body_limit_mib: usize,
    /// Rounds of the bad-input burst.
    #[arg(long, default_value_t = 8)]
    burst_rounds: usize,
    /// Seconds the full episode table is held.
    #[arg(long, default_value_t = 10.0)]
    full_hold_s: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

fn seconds(name: &str, v: f64, zero_ok: bool) -> anyhow::Result<Duration> {
    if !(v.is_finite() && (v > 0.0 || (zero_ok && v == 0.0))) {
        let what = if zero_ok { "a non-negative" } else { "a positive" };
        return Err(BadInput(format!("--{name} {v}: expected {what} number")).into());
    }
    Ok(Duration::from_secs_f64(v))
}

pub fn run(a: BenchSoakArgs) -> anyhow::Result<()> {
    let duration = seconds("minutes", a.minutes * 60.0, false)?;
    let fault_every = seconds("fault-every-s", a.fault_every_s, false)?;
    let warmup = seconds("warmup-s", a.warmup_s, true)?;
    let read_timeout = seconds("read-timeout-s", a.read_timeout_s, false)?;
    let full_hold = seconds("full-hold-s", a.full_hold_s, true)?;
    if a.clients == 0 {
        return Err(BadInput("--clients 0: expected at least 1".into()).into());
    }
    if a.max_connections <= a.clients + 1 {
        return Err(BadInput(format!("--max-connections {}: expected more than --clients ({}) + 1", a.max_connections, a.clients)).into());
    }
    if a.max_episodes <= a.clients {
        return Err(BadInput(format!("--max-episodes {}: expected more than --clients ({}): each client holds an episode at a time", a.max_episodes, a.clients)).into());
    }
    if a.body_limit_mib == 0 {
        return Err(BadInput("--body-limit-mib 0: expected at least 1".into()).into());
    }
    let world = SoakWorld::from_export(&a.data)?;
    let images = super::query_images(&a.data.join("grid"))?;
    let mut serve_args = vec!["--index".to_string(), a.index.display().to_string(), "--map".into(), a.map.display().to_string()];
    if let Some(e) = a.estimator {
        serve_args.extend(["--estimator".into(), e.as_str().into()]);
    }
    let cfg = SoakConfig {
        exe: std::env::current_exe()?,
        serve_args,
        duration,
        warmup,
        clients: a.clients,
        fault_every,
        max_connections: a.max_connections,
        max_episodes: a.max_episodes,
        read_timeout,
        body_limit_mib: a.body_limit_mib,
        burst_rounds: a.burst_rounds,
        full_hold,
        seed: a.seed,
    };
    let rep = crate::bench::soak::run(&cfg, world, images)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print(&rep, &a);
    }
    if !rep.passed {
        anyhow::bail!("the soak failed: {}", rep.failures.join("; "));
    }
    Ok(())
}

fn print(rep: &SoakReport, a: &BenchSoakArgs) {
    println!(
        "soak: {:.0} s after a {:.0} s warm-up, {} clients, a fault every {:.0} s; server pid {} (vloc serve --index {} --map {})",
        rep.seconds, rep.warmup_s, rep.clients, rep.fault_every_s, rep.server_pid, a.index.display(), a.map.display()
    );
    let codes = |prefix: char| -> String {
        let v: Vec<String> = rep.answers.iter().filter(|(k, _)| k.starts_with(prefix)).map(|(k, n)| format!("{k}: {n}")).collect();
        if v.is_empty() {
            String::new()
        } else {
            format!(" ({})", v.join(", "))
        }
    };
    let n = |k: &str| rep.by_class.get(k).copied().unwrap_or(0);
    println!(
        "requests {}: 2xx {}, 4xx {}{}, 5xx {}{}, transport errors {}, slow connections cut {}",
        rep.requests, n("2xx"), n("4xx"), codes('4'), n("5xx"), codes('5'), n("transport"), n("cut")
    );
    println!("{:<26} {:>8} {:>9} {:>9}  answers", "route", "requests", "p50 ms", "p99 ms");
    for r in &rep.routes {
        let ans: Vec<String> = r.answers.iter().map(|(k, n)| format!("{k}: {n}")).collect();
        println!("{:<26} {:>8} {:>9.1} {:>9.1}  {}", r.route, r.requests, r.p50_ms, r.p99_ms, ans.join(", "));
    }
    println!("faults:");
    for f in &rep.faults {
        let ans: Vec<String> = f.answers.iter().map(|(k, n)| format!("{k}: {n}")).collect();
        println!(
            "  {:>6.1} s  {:<19} {:>5.1} s  sent {:>4}  {}  [{}]  {}",
            f.at_s, f.kind, f.seconds, f.sent, ans.join(", "), if f.ok { "as expected" } else { "UNEXPECTED" }, f.note
        );
    }
    println!(
        "5xx: {} during the injected saturation (the storm's refusals at the connection cap, the full table), {} outside (target 0): {}",
        rep.server_errors_during_saturation,
        rep.server_errors_outside,
        if rep.server_errors_outside == 0 { "met" } else { "NOT met" }
    );
    println!(
        "server RSS (medians over {:.0} s): {:.1} MiB after the warm-up, {:.1} MiB at the end (max {:.1}): growth {:+.2} % (target < {TARGET_RSS_GROWTH_PCT} %): {}",
        rep.rss_window_s,
        rep.rss_start_mib,
        rep.rss_end_mib,
        rep.rss_max_mib,
        rep.rss_growth_pct,
        if rep.rss_growth_pct < TARGET_RSS_GROWTH_PCT { "met" } else { "NOT met" }
    );
    println!("server exit on SIGTERM: {}; load average (1 min): {:.2} at the start, {:.2} at the end", rep.server_exit, rep.loadavg_start, rep.loadavg_end);
    for f in &rep.failures {
        println!("FAILED: {f}");
    }
}
