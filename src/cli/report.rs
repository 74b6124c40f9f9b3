//! `vloc report`: evaluation reports in the browser.

use crate::server::viewer::ReportServeConfig;
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Debug, clap::Subcommand)]
pub enum ReportCmd {
    /// Serve the map viewer over a report directory (`vloc eval nav --out DIR`): play its
    /// episodes step by step at http://ADDR/ (read-only; no index needed).
    Serve(ReportServeArgs),
}

#[derive(Debug, clap::Args)]
pub struct ReportServeArgs {
    /// The report directory (trajectories.jsonl, episodes.json, summary.json, ...).
    pub dir: PathBuf,
    /// Static map drawn under the episodes (default: the report's export's `static-map/map.yaml`).
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// Address to bind (loopback by default).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
}

pub fn run(c: ReportCmd) -> anyhow::Result<()> {
    match c {
        ReportCmd::Serve(a) => {
            if !a.dir.is_dir() {
                return Err(super::BadInput(format!("{}: not a directory (expected a `vloc eval nav --out` report)", a.dir.display())).into());
            }
            if !a.dir.join("trajectories.jsonl").is_file() {
                return Err(super::BadInput(format!("{}: no trajectories.jsonl (expected a `vloc eval nav --out` report)", a.dir.display())).into());
            }
            if let Some(m) = &a.map {
                if !m.is_file() {
                    return Err(super::BadInput(format!("--map {}: no such file (expected a ROS map.yaml)", m.display())).into());
                }
            }
            let cfg = ReportServeConfig { addr: a.addr, dir: a.dir, map: a.map };
            crate::server::runtime()?.block_on(crate::server::serve_report(cfg))
        }
    }
}
