//! `vloc index build|info`, `vloc localize`, `vloc eval localization`.

use crate::dataset::PosedImageSet;
use crate::index::{self, BuildOptions, HnswParams, PlaceIndex, SearchKind};
use crate::localize::{eval, ConsensusParams, Estimator, Localizer, OpenOptions, Refinement};
use clap::{Args, Subcommand};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

#[derive(Debug, Subcommand)]
pub enum IndexCmd {
    /// Embed a posed-image set and write a place index (descriptors, poses, HNSW graph).
    Build {
        /// The database: a posed-image set (poses.csv + images).
        #[arg(long)]
        images: PathBuf,
        /// Feature extractor.
        #[arg(long, default_value = "efficientnet-lite0")]
        model: String,
        /// Weights file (default: the model's entry in models/manifest.json).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Output directory, e.g. index/NAME (must not exist unless --force).
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing index at --out.
        #[arg(long)]
        force: bool,
        /// Images decoded and embedded per batch.
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// Exact search only: no HNSW graph.
        #[arg(long)]
        no_hnsw: bool,
        /// HNSW neighbours per node (M).
        #[arg(long, default_value_t = HnswParams::default().max_nb_connection)]
        hnsw_m: usize,
        /// HNSW candidate list size while building.
        #[arg(long, default_value_t = HnswParams::default().ef_construction)]
        ef_construction: usize,
        /// Default HNSW candidate list size when searching.
        #[arg(long, default_value_t = HnswParams::default().ef_search)]
        ef_search: usize,
        /// Vectors inside the HNSW graph: 8-bit codes (4x fewer bytes read per distance;
        /// candidates re-scored in f32) or f32.
        #[arg(long, value_enum, default_value = "sq8")]
        quantization: index::Quantization,
    },
    /// Print an index's metadata; with --verify also check every file's size and checksum.
    Info {
        dir: PathBuf,
        #[arg(long)]
        verify: bool,
        #[arg(long)]
        json: bool,
    },
}


/// Search options shared by `localize` and `eval localization`.
#[derive(Debug, Args)]
pub struct SearchArgs {
    /// The index directory (index/NAME).
    #[arg(long)]
    index: PathBuf,
    /// Weights file for the index's model (default: its manifest entry). Must match the
    /// weights the index was built with (checked by sha256).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Matches retrieved per query.
    #[arg(long, default_value_t = 10)]
    k: usize,
    #[arg(long, value_enum, default_value = "auto")]
    search: SearchKind,
    /// HNSW candidate list size (default: the index's ef_search).
    #[arg(long)]
    ef: Option<usize>,
    /// Consensus cluster radius in metres.
    #[arg(long, default_value_t = 1.5)]
    radius: f64,
    /// Consensus cluster heading tolerance in degrees.
    #[arg(long, default_value_t = 45.0)]
    yaw_tolerance: f64,
    /// Refine estimator: the database posed-image set with depth (default: the directory the
    /// index records it was built from).
    #[arg(long)]
    database: Option<PathBuf>,
    /// Refine estimator: matches aligned per query (the first N of the top k).
    #[arg(long, default_value_t = 10)]
    refine_candidates: usize,
}

#[derive(Debug, Args)]
pub struct LocalizeArgs {
    #[command(flatten)]
    search: SearchArgs,
    /// Default: refine when the database has depth, else top1.
    #[arg(long, value_enum)]
    estimator: Option<Estimator>,
    /// One JSON object per image (JSON Lines) instead of text.
    #[arg(long)]
    json: bool,
    /// Query images (PNG/JPEG).
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

#[derive(Debug, Args)]
pub struct EvalLocalizationArgs {
    #[command(flatten)]
    search: SearchArgs,
    /// Queries with ground truth: a posed-image set.
    #[arg(long)]
    queries: PathBuf,
    /// Print JSON instead of Markdown.
    #[arg(long)]
    json: bool,
    /// Also write localization.md and localization.json into this directory.
    #[arg(long)]
    out_dir: Option<PathBuf>,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Skip the refine estimator (by default it runs when the database has depth).
    #[arg(long)]
    no_refine: bool,
    /// Evaluate a seeded random sample of this many queries (0 = all).
    #[arg(long, default_value_t = 0)]
    sample: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl SearchArgs {
    fn open_options(&self, estimator: Option<Estimator>, refinement: Refinement) -> OpenOptions {
        OpenOptions {
            weights: self.weights.clone(),
            k: self.k,
            search: self.search,
            ef: self.ef,
            estimator,
            consensus: ConsensusParams { radius_m: self.radius, yaw_tolerance: self.yaw_tolerance.to_radians() },
            refinement,
            database: self.database.clone(),
            refine: crate::localize::refine::RefineParams { candidates: self.refine_candidates, ..Default::default() },
        }
    }
}

pub fn run(c: IndexCmd) -> anyhow::Result<()> {
    match c {
        IndexCmd::Build { images, model, weights, out, force, batch, no_hnsw, hnsw_m, ef_construction, ef_search, quantization } => {
            if out.exists() && !force {
                return Err(index::IndexError::Exists { path: out.display().to_string() }.into());
            }
            let set = PosedImageSet::load(&images)?;
            let extractor = crate::features::load(&model, weights.as_deref()).map_err(index::IndexError::Feature)?;
            let hnsw = (!no_hnsw).then_some(HnswParams { max_nb_connection: hnsw_m, ef_construction, ef_search, quantization });
            // Resumable: an interrupted build's descriptors stay beside --out and the same command continues.
            let opts = BuildOptions { batch, hnsw, progress: true, resume: Some(index::resume_file(&out)) };
            let t = std::time::Instant::now();
            let mut idx = index::build_from_set(&set, extractor.as_ref(), &opts)?;
            idx.save(&out, force)?;
            println!(
                "indexed {} images ({}-d {}) into {} in {:.1} s{}",
                idx.len(),
                idx.dim(),
                idx.meta.model.name,
                out.display(),
                t.elapsed().as_secs_f64(),
                if idx.has_hnsw() { " (exact + HNSW)" } else { " (exact only)" }
            );
            Ok(())
        }
        IndexCmd::Info { dir, verify, json } => {
            let meta = if verify { PlaceIndex::load(&dir)?.meta } else { index::read_meta(&dir)? };
            if json {
                println!("{}", serde_json::to_string_pretty(&meta)?);
                return Ok(());
            }
            print_info(&dir, &meta, verify);
            Ok(())
        }
    }
}

fn print_info(dir: &Path, m: &index::IndexMeta, verified: bool) {
    println!("{}: {} ({}), vloc {}", dir.display(), m.format, if verified { "all files verified" } else { "not verified: pass --verify" }, m.vloc_version);
    println!("  model: {} (weights sha256 {}), dim {}", m.model.name, m.model.weights_sha256, m.dim);
    println!("  preprocessing: {}", m.model.preprocessing);
    println!("  entries: {}", m.count);
    match &m.hnsw {
        Some(h) => println!(
            "  hnsw: M {}, ef_construction {}, ef_search {}, max_layer {}, vectors {}{}, {} (files {}.hnsw.*)",
            h.params.max_nb_connection,
            h.params.ef_construction,
            h.params.ef_search,
            h.max_layer,
            h.params.quantization.as_str(),
            h.quantizer.map(|q| format!(" (scale {:.3e})", q.scale)).unwrap_or_default(),
            h.distance,
            h.basename
        ),
        None => println!("  hnsw: none (exact search only)"),
    }
    if let Some(f) = &m.files {
        for fi in [Some(&f.descriptors), Some(&f.poses), f.hnsw_graph.as_ref(), f.hnsw_data.as_ref()].into_iter().flatten() {
            println!("  file {}: {} bytes, sha256 {}", fi.name, fi.bytes, fi.sha256);
        }
    }
    if let Some(d) = &m.dataset {
        println!("  dataset: {} (poses.csv sha256 {})", d.path, d.poses_sha256);
    }
    for (k, v) in &m.build_seconds {
        println!("  build {k}: {v:.1} s");
    }
}

pub fn run_localize(a: LocalizeArgs) -> anyhow::Result<()> {
    let refinement = match a.estimator {
        Some(Estimator::Refine) => Refinement::Required,
        // The best available: refine when the database has depth.
        None => Refinement::IfDepth,
        Some(_) => Refinement::Off,
    };
    let loc = Localizer::open(&a.search.index, &a.search.open_options(a.estimator, refinement))?;
    for chunk in a.images.chunks(8) {
        let imgs: Vec<image::RgbImage> = chunk.par_iter().map(|p| index::load_rgb(p)).collect::<Result<_, _>>()?;
        for (p, e) in chunk.iter().zip(loc.localize_images(&imgs)?) {
            let name = p.display().to_string();
            if a.json {
                println!("{}", e.to_json(&name));
            } else {
                let best = &e.matches[0];
                println!(
                    "{name}: {} score {:.3} ({} of {} matches agree; best {} sim {:.3})",
                    e.pose,
                    e.score,
                    e.support,
                    e.matches.len(),
                    best.image,
                    best.similarity
                );
            }
        }
    }
    Ok(())
}

pub fn run_eval(a: EvalLocalizationArgs) -> anyhow::Result<()> {
    // An export without depth is still evaluated with the retrieval estimators.
    let refinement = if a.no_refine { Refinement::Off } else { Refinement::IfDepth };
    let loc = Localizer::open(&a.search.index, &a.search.open_options(None, refinement))?;
    if let Some(why) = &loc.refine_unavailable {
        eprintln!("note: refine estimator skipped: {why}");
    }
    let mut queries = PosedImageSet::load(&a.queries)?;
    crate::pipeline::sample_queries(&mut queries, a.sample, a.seed);
    let name = a.search.index.display().to_string();
    let rep = eval::evaluate(&loc, &name, &queries, a.batch, true)?;
    let md = rep.to_markdown();
    let json = serde_json::to_string_pretty(&rep)?;
    if let Some(dir) = &a.out_dir {
        let csv = rep.refine_csv();
        let mut files = vec![("localization.md", &md), ("localization.json", &json)];
        if !rep.refine_rows.is_empty() {
            files.push(("refine_queries.csv", &csv));
        }
        for (f, body) in files {
            let p = dir.join(f);
            crate::util::write_atomic(&p, body.as_bytes()).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        }
    }
    if a.json {
        println!("{json}");
    } else {
        print!("{md}");
    }
    Ok(())
}
