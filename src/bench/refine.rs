//! `vloc bench refine`: CPU time per query of the refine estimator, every configuration on the
//! same queries and the same retrieval in one run, with the accuracy each reaches.
//!
//! The queries are embedded and searched once; each configuration then refines every query on
//! one worker thread at a time with the database keyframes already prepared (their cost, paid
//! once per database image, is reported beside), and the per-query figure is the worker
//! thread's CPU time, which other jobs on a shared machine do not inflate. Configurations run
//! interleaved per query (in alternating order) so that a change of machine load during the
//! run falls on all of them alike.

use crate::dataset::PosedImageSet;
use crate::geometry::Pose;
use crate::index::{load_rgb, PlaceIndex};
use crate::localize::eval::{accuracy, Accuracy};
use crate::localize::refine::{RefineParams, Refiner, StageCpu};
use crate::localize::{refine_or_prior, LocalizeError, Localizer, Match};
use rayon::prelude::*;
use serde::Serialize;
use std::path::PathBuf;

/// Target of the default configuration: CPU ms per query (median, one thread, top-10).
pub const TARGET_P50_MS: f64 = 20.0;
/// Accuracy kept: the default's median errors within this of the baseline's.
pub const TARGET_MEDIAN_M: f64 = 0.05;
pub const TARGET_MEDIAN_DEG: f64 = 0.5;

#[derive(Debug, clap::Args)]
pub struct BenchRefineArgs {
    #[arg(long, default_value = "index/freedoom2-map01")]
    pub index: PathBuf,
    /// The RGB-D posed-image set the index was built from (default: the one it records).
    #[arg(long)]
    pub database: Option<PathBuf>,
    /// Queries with ground truth (a posed-image set).
    #[arg(long, default_value = "data/freedoom2-map01/grid")]
    pub queries: PathBuf,
    /// A seeded random sample of this many queries (0 = all); the same sample as
    /// `vloc eval localization --sample N --seed S`.
    #[arg(long, default_value_t = 200)]
    pub sample: usize,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Configurations, by name (see `RefineParams::preset`); the first is the reference the
    /// others are compared with.
    #[arg(long, value_delimiter = ',', default_value = "baseline,default")]
    pub configs: Vec<String>,
    /// Matches retrieved and aligned per query.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Worker threads refining queries side by side (each query on one thread; the figures
    /// are per-thread CPU times, so more workers only shorten the run).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    #[arg(long)]
    pub json: bool,
}

/// One configuration's figures.
#[derive(Debug, Clone, Serialize)]
pub struct ConfigRow {
    pub name: String,
    pub params: RefineParams,
    /// Thread CPU ms per query: median, 90th percentile, mean.
    pub cpu_ms_p50: f64,
    pub cpu_ms_p90: f64,
    pub cpu_ms_mean: f64,
    /// Mean CPU ms per query by stage (queries with an alignment).
    pub stages: StageCpu,
    /// Preparing one database keyframe (decode, pyramids, points), CPU ms, median.
    pub keyframe_ms: f64,
    pub accuracy: Accuracy,
    /// Queries with no alignment (the top1 pose answers).
    pub fallbacks: usize,
    /// Share of queries whose pose is within 5 cm and 0.5 deg of the reference configuration's.
    pub same_pose_percent: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchRefineReport {
    pub index: String,
    pub database_images: usize,
    pub queries_dir: String,
    pub queries: usize,
    pub k: usize,
    pub threads: usize,
    pub retrieval_seconds: f64,
    pub rows: Vec<ConfigRow>,
    pub loadavg_start: [f64; 3],
    pub loadavg_end: [f64; 3],
}

/// Run the benchmark.
pub fn run_bench(a: &BenchRefineArgs) -> anyhow::Result<BenchRefineReport> {
    if a.configs.is_empty() || a.k == 0 || a.threads == 0 {
        return Err(crate::cli::BadInput("--configs, --k and --threads need at least one".into()).into());
    }
    let configs: Vec<(String, RefineParams)> = a
        .configs
        .iter()
        .map(|n| RefineParams::preset(n).map(|p| (n.clone(), RefineParams { candidates: a.k, ..p })))
        .collect::<Result<_, _>>()
        .map_err(LocalizeError::Refine)?;
    let loadavg_start = crate::util::loadavg();
    let idx = PlaceIndex::load(&a.index)?;
    let extractor = crate::features::load(&idx.meta.model.name, None).map_err(LocalizeError::Feature)?;
    let loc = Localizer::new(idx, extractor)?.with_k(a.k)?;
    let refiners: Vec<Refiner> = configs
        .iter()
        .map(|(_, p)| Refiner::open(&loc.index, a.database.as_deref(), p.clone()).map_err(LocalizeError::Refine))
        .collect::<Result<_, _>>()?;
    let mut queries = PosedImageSet::load(&a.queries)?;
    if a.sample > 0 && a.sample < queries.entries.len() {
        use rand::seq::SliceRandom;
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(a.seed);
        queries.entries.shuffle(&mut rng);
        queries.entries.truncate(a.sample);
    }

    // Retrieval, once for every configuration.
    let t0 = std::time::Instant::now();
    let pb = crate::util::progress(queries.entries.len() as u64, "retrieval");
    let mut work: Vec<(image::RgbImage, Vec<Match>, Pose)> = Vec::with_capacity(queries.entries.len());
    for chunk in queries.entries.chunks(16) {
        let imgs: Vec<image::RgbImage> = chunk.par_iter().map(|e| load_rgb(&queries.image_path(e))).collect::<Result<_, _>>()?;
        let descs = loc.embed(&imgs)?;
        for ((img, d), e) in imgs.into_iter().zip(descs).zip(chunk) {
            work.push((img, loc.matches(&d, a.k, loc.mode)?, e.pose));
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    let retrieval_seconds = t0.elapsed().as_secs_f64();

    // Every keyframe a configuration may touch, prepared beforehand (when the cache holds the
    // whole database; otherwise the timings include the decoding of cache misses).
    let n_db = loc.index.len();
    let mut keyframe_ms = Vec::new();
    for r in &refiners {
        let mut ms: Vec<f64> = (0..n_db.min(crate::localize::refine::DEFAULT_CACHE))
            .into_par_iter()
            .map(|id| {
                let c0 = crate::util::thread_cpu_ms();
                r.keyframe(id).map(|_| crate::util::thread_cpu_ms() - c0)
            })
            .collect::<Result<_, _>>()
            .map_err(LocalizeError::Refine)?;
        ms.sort_by(f64::total_cmp);
        keyframe_ms.push(crate::util::quantile_sorted(&ms, 0.5));
    }

    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.threads).build()?;
    let pb = crate::util::progress(work.len() as u64, "refine");
    // Per query, per configuration: (pose, thread CPU ms, stages if aligned).
    let results: Vec<Vec<(Pose, f64, Option<StageCpu>)>> = pool.install(|| {
        work.par_iter()
            .enumerate()
            .map(|(qi, (img, matches, _))| {
                let mut order: Vec<usize> = (0..refiners.len()).collect();
                if qi % 2 == 1 {
                    order.reverse();
                }
                let mut out = vec![None; refiners.len()];
                for c in order {
                    let c0 = crate::util::thread_cpu_ms();
                    let (pose, _, _, refined) = refine_or_prior(&refiners[c], img, matches)?;
                    out[c] = Some((pose, crate::util::thread_cpu_ms() - c0, refined.map(|r| r.cpu)));
                }
                pb.inc(1);
                Ok(out.into_iter().map(|o| o.expect("every configuration ran")).collect())
            })
            .collect::<Result<_, LocalizeError>>()
    })?;
    pb.finish_and_clear();

    let truth: Vec<Pose> = work.iter().map(|w| w.2).collect();
    let rows = configs
        .iter()
        .enumerate()
        .map(|(c, (name, params))| {
            let mut ms: Vec<f64> = results.iter().map(|r| r[c].1).collect();
            ms.sort_by(f64::total_cmp);
            let stages: Vec<StageCpu> = results.iter().filter_map(|r| r[c].2).collect();
            let n = stages.len().max(1) as f64;
            let mean = |f: fn(&StageCpu) -> f64| stages.iter().map(f).sum::<f64>() / n;
            let errors: Vec<Option<(f64, f64)>> = results.iter().zip(&truth).map(|(r, t)| Some((r[c].0.distance(t), r[c].0.yaw_error(t)))).collect();
            let same = results.iter().filter(|r| r[c].0.distance(&r[0].0) <= 0.05 && r[c].0.yaw_error(&r[0].0) <= 0.5f64.to_radians()).count();
            ConfigRow {
                name: name.clone(),
                params: params.clone(),
                cpu_ms_p50: crate::util::quantile_sorted(&ms, 0.5),
                cpu_ms_p90: crate::util::quantile_sorted(&ms, 0.9),
                cpu_ms_mean: ms.iter().sum::<f64>() / ms.len().max(1) as f64,
                stages: StageCpu {
                    query: mean(|s| s.query),
                    keyframes: mean(|s| s.keyframes),
                    grid: mean(|s| s.grid),
                    seeds: mean(|s| s.seeds),
                    fine: mean(|s| s.fine),
                    verify: mean(|s| s.verify),
                },
                keyframe_ms: keyframe_ms[c],
                accuracy: accuracy(name, &errors),
                fallbacks: results.iter().filter(|r| r[c].2.is_none()).count(),
                same_pose_percent: 100.0 * same as f64 / results.len().max(1) as f64,
            }
        })
        .collect();
    Ok(BenchRefineReport {
        index: a.index.display().to_string(),
        database_images: n_db,
        queries_dir: a.queries.display().to_string(),
        queries: work.len(),
        k: a.k,
        threads: a.threads,
        retrieval_seconds,
        rows,
        loadavg_start,
        loadavg_end: crate::util::loadavg(),
    })
}

/// `vloc bench refine`: run and print.
pub fn run(a: BenchRefineArgs) -> anyhow::Result<()> {
    let rep = run_bench(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
        return Ok(());
    }
    println!(
        "refine bench: index {} ({} images), queries {} ({}{}), k = {}, {} worker thread(s); retrieval {:.1} s (not counted below)",
        rep.index,
        rep.database_images,
        rep.queries_dir,
        rep.queries,
        if a.sample > 0 { format!(", sample seed {}", a.seed) } else { String::new() },
        rep.k,
        rep.threads,
        rep.retrieval_seconds
    );
    println!(
        "{:<10} {:>8} {:>8} {:>8} | {:>8} {:>8} {:>7} {:>9} {:>9} {:>9} {:>5} | {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} | {:>7} {:>6}",
        "config", "p50 ms", "p90 ms", "mean ms", "median m", "med deg", "mean m", "<=.25m,2d", "<=.5m,5d", "<=1m,10d", "fail", "query", "kf", "grid", "seeds", "1/2", "verify", "kf ms", "same %"
    );
    for r in &rep.rows {
        let w = |i: usize| r.accuracy.within[i].percent;
        let s = &r.stages;
        println!(
            "{:<10} {:>8.1} {:>8.1} {:>8.1} | {:>8.3} {:>8.2} {:>7.3} {:>8.1}% {:>8.1}% {:>8.1}% {:>5} | {:>6.2} {:>6.2} {:>6.1} {:>6.1} {:>6.1} {:>6.1} | {:>7.2} {:>5.1}%",
            r.name, r.cpu_ms_p50, r.cpu_ms_p90, r.cpu_ms_mean, r.accuracy.median_translation_m, r.accuracy.median_yaw_deg, r.accuracy.mean_translation_m,
            w(0), w(1), w(2), r.fallbacks, s.query, s.keyframes, s.grid, s.seeds, s.fine, s.verify, r.keyframe_ms, r.same_pose_percent
        );
    }
    println!("CPU ms = the refining thread's CPU time per query; stage columns = mean ms per aligned query; kf ms = preparing one keyframe (once per database image, not in the per-query figures); same % = poses within 5 cm / 0.5 deg of the first configuration's");
    if let (Some(base), true) = (rep.rows.first(), rep.rows.len() > 1) {
        for r in &rep.rows[1..] {
            let dm = r.accuracy.median_translation_m - base.accuracy.median_translation_m;
            let dd = r.accuracy.median_yaw_deg - base.accuracy.median_yaw_deg;
            let ok = |b: bool| if b { "met" } else { "NOT met" };
            println!(
                "{} vs {}: {:.2}x less CPU per query at the median ({:.1} -> {:.1} ms), {:.2}x at p90; median error {:+.3} m, {:+.2} deg",
                r.name, base.name, base.cpu_ms_p50 / r.cpu_ms_p50, base.cpu_ms_p50, r.cpu_ms_p50, base.cpu_ms_p90 / r.cpu_ms_p90, dm, dd
            );
            println!(
                "  targets: p50 <= {TARGET_P50_MS} ms: {}; median within {TARGET_MEDIAN_M} m / {TARGET_MEDIAN_DEG} deg of {}: {}",
                ok(r.cpu_ms_p50 <= TARGET_P50_MS),
                base.name,
                ok(dm.abs() <= TARGET_MEDIAN_M && dd.abs() <= TARGET_MEDIAN_DEG)
            );
        }
    }
    println!(
        "load average (1 min): {:.2} at the start, {:.2} at the end; {} cores",
        rep.loadavg_start[0],
        rep.loadavg_end[0],
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    Ok(())
}
