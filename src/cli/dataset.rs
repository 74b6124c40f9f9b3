//! `vloc dataset ...`: validate posed-image sets, import COLMAP models and 7-Scenes
//! sequences, render a synthetic RGB-D set, cut a region out of a Freedoom export.

use crate::dataset::{camera::Camera, colmap, sevenscenes, synthetic, PosedImageSet};
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum DatasetCmd {
    /// Validate a posed-image set (poses.csv + images) and print its summary.
    Check {
        /// The dataset directory (holds poses.csv).
        dir: PathBuf,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Import a COLMAP text model (cameras.txt, images.txt) into a posed-image set.
    ImportColmap {
        /// Directory with cameras.txt and images.txt.
        sparse_dir: PathBuf,
        /// Directory the image names in images.txt are relative to.
        #[arg(long)]
        images: PathBuf,
        /// Output directory (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Which world axis of the reconstruction points up.
        #[arg(long, value_enum, default_value = "z", allow_hyphen_values = true)]
        up: colmap::UpAxis,
    },
    /// Import 7-Scenes sequences (frame-N.color.png, 16-bit depth in mm, 4x4 camera-to-world
    /// pose files) into an RGB-D posed-image set (depth column, camera.json).
    #[command(name = "import-7scenes")]
    ImportSevenScenes {
        /// The scene directory (seq-XX/ folders, TrainSplit.txt, TestSplit.txt).
        scene: PathBuf,
        /// Output directory (must not exist).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "all")]
        split: sevenscenes::Split,
        /// Comma-separated sequence directories instead of a split (seq-01,seq-02).
        #[arg(long, value_delimiter = ',')]
        sequences: Option<Vec<String>>,
        /// Keep every n-th frame of each sequence.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// The world's up axis (auto: the mean of the cameras' up axes).
        #[arg(long, value_enum, default_value = "auto", allow_hyphen_values = true)]
        up: sevenscenes::Up,
        /// Intrinsics in pixels (pixel centres at integers); the dataset's published values by default.
        #[arg(long, default_value_t = 585.0)]
        fx: f64,
        #[arg(long, default_value_t = 585.0)]
        fy: f64,
        #[arg(long, default_value_t = 320.0)]
        cx: f64,
        #[arg(long, default_value_t = 240.0)]
        cy: f64,
        #[arg(long)]
        json: bool,
    },
    /// Render a synthetic RGB-D set of a textured box room with a chosen pinhole camera:
    /// OUT/db (images, depth, camera.json) and OUT/queries (ground-truth poses).
    Synthesize {
        /// Output directory (must not exist).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        #[arg(long, default_value_t = 260.0)]
        fx: f64,
        #[arg(long, default_value_t = 260.0)]
        fy: f64,
        /// Principal point (pixel centres at integers; default the image centre).
        #[arg(long)]
        cx: Option<f64>,
        #[arg(long)]
        cy: Option<f64>,
        /// Database grid spacing (m) and headings per position.
        #[arg(long, default_value_t = 1.0)]
        spacing: f64,
        #[arg(long, default_value_t = 4)]
        headings: u32,
        #[arg(long, default_value_t = 100)]
        queries: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The query cameras' pitch and roll in degrees (the database is level; the refine
        /// estimator assumes both are).
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        query_pitch_deg: f64,
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        query_roll_deg: f64,
    },
    /// Cut a region of about N grid states around a point out of a Freedoom export, as an export
    /// of its own (moves leaving it closed, images linked): the RL agents' environments.
    Region {
        /// The export directory (vloc doom export) with grid images.
        #[arg(long)]
        data: PathBuf,
        /// The point the region grows from, "X,Y" in metres.
        #[arg(long, allow_hyphen_values = true)]
        at: String,
        /// States wanted (whole cells are added until at least this many).
        #[arg(long, default_value_t = 1000)]
        states: usize,
        /// Output directory (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(c: DatasetCmd) -> anyhow::Result<()> {
    match c {
        DatasetCmd::Check { dir, json } => {
            let (_, rep) = PosedImageSet::check(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                let b = rep.bounds;
                println!("{}: {} posed images, OK", rep.root, rep.images);
                println!("  image sizes: {}..{} x {}..{}", rep.min_width, rep.max_width, rep.min_height, rep.max_height);
                println!(
                    "  positions: x {:.2}..{:.2} m, y {:.2}..{:.2} m, z {:.2}..{:.2} m",
                    b[0], b[3], b[1], b[4], b[2], b[5]
                );
                if let Some(c) = &rep.camera {
                    print_camera(c);
                }
            }
            Ok(())
        }
        DatasetCmd::ImportColmap { sparse_dir, images, out, up } => {
            let rep = colmap::import(&sparse_dir, &images, &out, up)?;
            println!(
                "imported {} images into {} ({} skipped: camera along the up axis)",
                rep.images, rep.out, rep.skipped_vertical
            );
            Ok(())
        }
        DatasetCmd::ImportSevenScenes { scene, out, split, sequences, every, up, fx, fy, cx, cy, json } => {
            let o = sevenscenes::ImportOptions { split, sequences, every, up, fx, fy, cx, cy };
            let rep = sevenscenes::import(&scene, &out, &o)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
                return Ok(());
            }
            println!("imported {} frames of {} into {} ({} skipped: camera along the up axis)", rep.frames, rep.sequences.join(","), rep.out, rep.skipped_vertical);
            print_camera(&rep.camera);
            println!(
                "  up axis [{:.3}, {:.3}, {:.3}]; |pitch| median {:.1} deg, max {:.1}; |roll| median {:.1} deg, max {:.1}",
                rep.up[0], rep.up[1], rep.up[2], rep.pitch_deg_median, rep.pitch_deg_max, rep.roll_deg_median, rep.roll_deg_max
            );
            if rep.pitch_deg_max > 5.0 || rep.roll_deg_max > 5.0 {
                println!("  note: the refine estimator assumes level cameras (fixed pitch and roll); tilted frames localize with larger errors (README: RGB-D posed-image sets)");
            }
            Ok(())
        }
        DatasetCmd::Synthesize { out, width, height, fx, fy, cx, cy, spacing, headings, queries, seed, query_pitch_deg, query_roll_deg } => {
            let (cx, cy) = (cx.unwrap_or(0.5 * width as f64 - 0.5), cy.unwrap_or(0.5 * height as f64 - 0.5));
            let text = serde_json::json!({"width": width, "height": height, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "depth_scale": 0.001}).to_string();
            let camera = Camera::parse(&text, std::path::Path::new("--width/--height/--fx/--fy/--cx/--cy"))?;
            let spec = synthetic::SynthSpec { camera, spacing_m: spacing, headings, queries, seed, query_pitch_deg, query_roll_deg };
            let rep = synthetic::write_set(&out, &spec)?;
            println!("wrote {} ({} RGB-D images) and {} ({} queries)", rep.database, rep.database_images, rep.queries, rep.query_images);
            print_camera(&rep.camera);
            Ok(())
        }
        DatasetCmd::Region { data, at, states, out } => {
            let xy: Vec<f64> = at.split(',').map(|v| v.trim().parse::<f64>()).collect::<Result<_, _>>().unwrap_or_default();
            if xy.len() != 2 || !xy.iter().all(|v| v.is_finite()) {
                return Err(super::BadInput(format!("--at '{at}': expected X,Y in metres (e.g. 12.5,-3)")).into());
            }
            let e = crate::dataset::export::ExportDir::open(&data)?;
            let r = crate::dataset::region::select(&e, xy[0], xy[1], states)?;
            let loc = crate::dataset::region::write(&e, &r, (xy[0], xy[1]), &out)?;
            println!(
                "wrote {}: {} states in {} cells around ({}, {}) (grown from state {} of {}); map: the region's cells; localization database: the {loc} of {} images whose poses fall in them",
                out.display(),
                r.states.len(),
                r.cells,
                xy[0],
                xy[1],
                r.seed_state,
                data.display(),
                e.meta.counts.loc_images
            );
            Ok(())
        }
    }
}

fn print_camera(c: &Camera) {
    println!(
        "  camera: {}x{}, fx {:.2}, fy {:.2}, cx {:.2}, cy {:.2} (hfov {:.1} deg), depth unit {} m",
        c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.hfov_deg(), c.depth_scale
    );
}
