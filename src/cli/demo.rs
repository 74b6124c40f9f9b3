//! `vloc demo`: the README's main job on a Freedoom map, as a chain of the stage commands
//! (hloc style: each stage is also its own subcommand, and its artifact is reused when present).
//!
//! 1. `vloc doom export` of the map into `data/<wad>-<map>` (+ `static-maps/<wad>-<map>`);
//! 2. `vloc index build` of its localization images (`loc/`) into `index/<wad>-<map>` (for a
//!    new export, built while the export renders its last two stages);
//! 3. `vloc eval localization` of a seeded sample of grid-state views against that index;
//! 4. a short `vloc eval nav --protocol ignet` comparison (lb, lb-markov, oracle, random) on
//!    the same export and index, into `reports/demo`.
//!
//! After it, `vloc serve` (no arguments) serves that index and map.

use crate::dataset::PosedImageSet;
use crate::localize::{Localizer, OpenOptions};
use crate::pipeline::{self, Made};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    #[arg(long, default_value = pipeline::DEFAULT_WAD)]
    pub wad: String,
    #[arg(long, default_value = pipeline::DEFAULT_MAP)]
    pub map: String,
    /// Where exports go (`DATA/<wad>-<map>`).
    #[arg(long, default_value = pipeline::DATA_DIR)]
    pub data: PathBuf,
    /// Where indexes go (`INDEX/<wad>-<map>`).
    #[arg(long, default_value = pipeline::INDEX_DIR)]
    pub index_dir: PathBuf,
    /// Feature extractor for the index.
    #[arg(long, default_value = crate::features::DEFAULT_MODEL)]
    pub model: String,
    /// Grid-state views localized in the evaluation (a seeded sample; 0 = all).
    #[arg(long, default_value_t = 500)]
    pub queries: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes per difficulty bin of the closing IG-Net-protocol comparison (0 = skip it).
    #[arg(long, default_value_t = 5)]
    pub compare_episodes: usize,
    /// Report directory of the comparison.
    #[arg(long, default_value = "reports/demo")]
    pub compare_out: PathBuf,
    /// Redo every stage even when its artifact exists.
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    let name = pipeline::scene_name(&a.wad, &a.map);
    let out = a.data.join(&name);
    eprintln!("[1/4] export {} {} -> {}", a.wad, a.map, out.display());
    let settings = pipeline::ExportSettings { seed: a.seed, ..Default::default() };
    let req = pipeline::ExportRequest {
        wad: a.wad.clone(),
        map: a.map.clone(),
        out: out.clone(),
        settings,
        static_maps: pipeline::STATIC_MAPS_DIR.into(),
        force: a.force,
        progress: true,
    };
    let index_path = a.index_dir.join(&name);
    // A new export is indexed while its last two stages render (see the pipeline function).
    let pipeline::ExportAndIndex { export, summary, index, index_made, overlapped, .. } = pipeline::ensure_export_and_index(&req, &index_path, &a.model, a.force)?;
    match summary {
        None => println!("reusing the export {} ({} states; --force to redo)", out.display(), export.states.len()),
        Some(s) => super::doom::print_export_summary(&req.wad, &req.map, &s),
    }

    eprintln!("[2/4] index {} -> {}", out.join("loc").display(), index_path.display());
    match index_made {
        Made::Reused => println!("reusing the index {} ({} images; --force to redo)", index_path.display(), index.len()),
        Made::Built { seconds } => println!(
            "indexed {} images ({}-d {}) into {} in {seconds:.1} s ({:.1} images/s){}",
            index.len(),
            index.dim(),
            index.meta.model.name,
            index_path.display(),
            index.len() as f64 / seconds,
            if overlapped { ", while the export rendered its trajectories and positions" } else { "" }
        ),
    }

    eprintln!("[3/4] localization of grid-state views against the index");
    let mut queries: PosedImageSet = export.grid_set()?;
    pipeline::sample_queries(&mut queries, a.queries, a.seed);
    let extractor = crate::features::load(&a.model, None)?;
    // The refine row too when the export has depth (every export since depth maps were added).
    let loc = Localizer::from_parts(index, extractor, &OpenOptions::default())?;
    let rep = crate::localize::eval::evaluate(&loc, &index_path.display().to_string(), &queries, 16, true)?;
    print!("{}", rep.to_markdown());
    println!();
    drop(loc);

    if a.compare_episodes > 0 {
        eprintln!("[4/4] IG-Net-protocol comparison, {} episodes per bin -> {}", a.compare_episodes, a.compare_out.display());
        let nav = super::eval::NavArgs {
            // The export and index of stages 1-2, whatever their settings.
            env: format!("grid:{}", out.display()),
            protocol: Some("ignet".into()),
            table: None,
            agents: Some("lb,lb-markov,oracle,random".into()),
            episodes: Some(a.compare_episodes),
            seed: Some(a.seed),
            episodes_file: None,
            targets_from: None,
            targets: None,
            trials: None,
            max_steps: None,
            success_radius: None,
            success_steps: None,
            bin_edges: None,
            out: a.compare_out.clone(),
            jobs: None,
            force: a.force,
            model: a.model.clone(),
            index: Some(index_path.clone()),
            data_dir: a.data.clone(),
            index_dir: a.index_dir.clone(),
            cell: 1.0,
            loc_density: 1.0,
            export_seed: a.seed,
            max_cells: 0,
            compare: Vec::new(),
        };
        let (run, tables) = super::eval::run_nav_quiet(&nav, true)?;
        print!("{tables}");
        let rate: Vec<String> = run.timing.iter().map(|t| format!("{} {:.2}", t.agent, t.episodes_per_s)).collect();
        println!("\nepisodes/s: {}; full report in {} (IG-Net protocol: vloc eval nav --env doom:{}:{} --protocol ignet --out reports/NAME)", rate.join(", "), a.compare_out.display(), a.wad, a.map);
    }
    println!("Serve it: cargo run --release -- serve   (index {}, map static-maps/{name}/map.yaml)", index_path.display());
    Ok(())
}
