//! `vloc doom ...`: export a Freedoom map through the ViZDoom sidecar.

use crate::dataset::export::ExportDir;
use crate::env::doom::{export, replay_check, ExportOptions};
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum DoomCmd {
    /// Export a map: walkable cells, static map, engine-grounded transitions, localization DB,
    /// grid-state images and IG-Net offline data (format vloc-doom-export/1).
    Export {
        /// A WAD bundled with vizdoom (freedoom1, freedoom2) or a WAD file path.
        #[arg(long, default_value = "freedoom2")]
        wad: String,
        #[arg(long, default_value = "MAP01")]
        map: String,
        /// Output directory (built in `.vloc-export-NAME.partial` beside it, then renamed; an
        /// interrupted export keeps its transitions search there and the same command resumes).
        #[arg(long)]
        out: PathBuf,
        /// Cell size in metres (an even number of map units at 32 units per metre).
        #[arg(long, default_value_t = 1.0)]
        cell: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Export only the N cells nearest (BFS) to the player start (0 = all).
        #[arg(long, default_value_t = 0)]
        max_cells: usize,
        /// Keep monsters (dynamic objects) in the rendered images.
        #[arg(long)]
        monsters: bool,
        /// The untouched map (closed doors, triggers, light specials) instead of the static copy.
        #[arg(long)]
        original: bool,
        /// Skip the images of every grid state (GridEnv then needs them: use DoomEnv instead).
        #[arg(long)]
        no_grid_images: bool,
        /// Localization database images per m2 of walkable area.
        #[arg(long, default_value_t = 1.0)]
        loc_density: f64,
        /// Expert trajectories (IG-Net offline data).
        #[arg(long, default_value_t = 200)]
        trajectories: usize,
        /// Uniformly sampled posed images (IG-Net offline data).
        #[arg(long, default_value_t = 2000)]
        positions: usize,
        /// Where the ROS static map goes (`<dir>/<name>/map.yaml`).
        #[arg(long, default_value = crate::pipeline::STATIC_MAPS_DIR)]
        static_maps: PathBuf,
        /// Static map name (default WAD-map, e.g. freedoom2-map01).
        #[arg(long)]
        name: Option<String>,
        /// Replace --out if it exists, and discard an interrupted export made with other settings
        /// (kept otherwise: the same command resumes it).
        #[arg(long)]
        force: bool,
        /// Game processes probing the transitions (0 = one per CPU); the export is the same for
        /// any number (the original map, with its triggers, is always probed on one).
        #[arg(long, default_value_t = 0)]
        engines: usize,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Replay an export's transitions in the live engine and print the agreement.
    ReplayCheck {
        /// The export directory.
        dir: PathBuf,
        /// Random (state, forward/backward) pairs to replay (0 = every state, both actions).
        #[arg(long, default_value_t = 1000)]
        samples: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

pub fn run(c: DoomCmd) -> anyhow::Result<()> {
    match c {
        DoomCmd::Export {
            wad, map, out, cell, seed, max_cells, monsters, original, no_grid_images, loc_density,
            trajectories, positions, static_maps, name, force, engines, json,
        } => {
            let o = ExportOptions {
                wad, map, out, cell_m: cell, seed, max_cells, monsters, original, no_grid_images, loc_density,
                trajectories, positions, static_maps, name, force, engines, progress: true,
            };
            let s = export(&o)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print_export_summary(&o.wad, &o.map, &s);
            }
            Ok(())
        }
        DoomCmd::ReplayCheck { dir, samples, seed } => {
            let e = ExportDir::open(&dir)?;
            let r = replay_check(&e, samples, seed)?;
            for m in r.mismatches.iter().take(20) {
                println!("  mismatch: state {} {}: table {:?}, live {:?}", m.0, m.1, m.2, m.3);
            }
            println!(
                "replayed {} transitions of {} in the live engine: {} agree ({:.2} %), {:.1} s",
                r.total, dir.display(), r.agree, 100.0 * r.rate(), r.seconds
            );
            Ok(())
        }
    }
}

/// The human summary of an export (also printed by `vloc demo`).
pub(crate) fn print_export_summary(wad: &str, map: &str, s: &crate::env::doom::ExportSummary) {
    let c = |k: &str| s.counts.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
    let secs = |k: &str| s.seconds.get(k).and_then(|v| v.as_f64()).unwrap_or(0.0);
    println!("exported {wad} {map} -> {}", s.out);
    println!(
        "  cells {}  states {}  edges {}  walkable area {:.0} m2",
        c("cells"), c("states"), c("edges"), s.walkable_area_m2
    );
    println!(
        "  images {} (loc {}, grid {}, trajectories {} in {} images, positions {})",
        s.images(), c("loc_images"), c("grid_images"), c("trajectories"), c("trajectory_images"), c("positions")
    );
    println!(
        "  seconds {:.1} (transitions {:.1}, grid {:.1}, loc {:.1}, trajectories {:.1}, positions {:.1})",
        secs("total"), secs("transitions"), secs("grid_images"), secs("loc_images"), secs("trajectories"), secs("positions")
    );
    println!("  static map {}/map.yaml", s.static_map);
}
