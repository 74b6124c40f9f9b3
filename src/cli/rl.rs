//! `vloc train a2c` and `vloc train a2c-multi`: the RL rows of Rosano et al. on an export's grid
//! (usually a region cut by `vloc dataset region`), features cached beside its grid images, the
//! checkpoint plus `<stem>.curve.csv` / `<stem>.curve.png` beside it.

use crate::dataset::export::ExportDir;
use crate::rl::{self, a2c, multi, A2cConfig, MultiConfig, StateFeatures, TableEnv};
use clap::Args;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct TrainRlArgs {
    /// Export directory with grid images (e.g. a region from `vloc dataset region`).
    #[arg(long)]
    data: PathBuf,
    /// Training targets: a number of target states drawn uniformly (seeded by --seed; the same
    /// number and seed give a2c and a2c-multi the same targets), or a comma-separated list of
    /// state ids (a single one as states:ID).
    #[arg(long, default_value = "10")]
    targets: String,
    /// Checkpoint to write (.safetensors).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes per model (default: a2c 50000 per target, the paper's; a2c-multi 1000000).
    #[arg(long)]
    episodes: Option<u64>,
    /// Stop a model after this many environment steps (a compute budget; 0 = none).
    #[arg(long, default_value_t = 0)]
    max_frames: u64,
    /// Stop a model after this many minutes of training (a wall-clock budget, checked after
    /// every update; the stopping point then depends on the machine's load; 0 = none).
    #[arg(long, default_value_t = 0.0)]
    max_minutes: f64,
    /// Episodes between optimality checks (default: a2c 500, a2c-multi 1000; 0 = never).
    #[arg(long)]
    check_every: Option<u64>,
    /// Synchronous actors.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Adam learning rate (default: a2c 7e-4, a2c-multi 3e-5).
    #[arg(long)]
    lr: Option<f32>,
    /// a2c-multi only: per-layer rates inversely proportional to each layer's fan-in (the
    /// siamese layer at --lr, the 512-1,024-input trunk layers 5-10x higher).
    #[arg(long)]
    fan_in_rates: bool,
    /// a2c-multi only: continue from this checkpoint's weights (same widths, features and
    /// training targets; the optimiser starts afresh; the new checkpoint lists the earlier runs).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Frozen image encoder of the state features.
    #[arg(long, default_value = crate::features::DEFAULT_MODEL)]
    encoder: String,
    /// Encoder weights (default: the manifest's file under models/).
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
}

/// The training targets: `N` states drawn uniformly (distinct, each reachable from some other
/// state), or the listed ids.
pub fn parse_targets(spec: &str, env: &TableEnv, seed: u64) -> anyhow::Result<Vec<u32>> {
    let bad = |m: String| -> anyhow::Error { super::BadInput(format!("--targets '{spec}': {m}")).into() };
    let n = env.len() as u32;
    if spec.contains(',') || spec.starts_with("states:") {
        let ids = spec
            .trim_start_matches("states:")
            .split(',')
            .map(|v| v.trim().parse::<u32>().map_err(|_| bad(format!("'{v}' is not a state id"))))
            .collect::<anyhow::Result<Vec<u32>>>()?;
        if let Some(&s) = ids.iter().find(|&&s| s >= n) {
            return Err(bad(format!("state {s}: expected 0..{}", n - 1)));
        }
        return Ok(ids);
    }
    let k: usize = spec.trim().parse().map_err(|_| bad("expected a number of targets or a comma-separated list of state ids".into()))?;
    let mut pool: Vec<u32> = (0..n).filter(|&t| !env.starts_for(t).is_empty()).collect();
    if k == 0 || k > pool.len() {
        return Err(bad(format!("{k} targets: expected 1..{}", pool.len())));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    pool.shuffle(&mut rng);
    pool.truncate(k);
    pool.sort_unstable();
    Ok(pool)
}

struct Setup {
    export: ExportDir,
    env: TableEnv,
    feats: StateFeatures,
    targets: Vec<(u32, crate::geometry::Pose)>,
}

fn setup(a: &TrainRlArgs) -> anyhow::Result<Setup> {
    if a.out.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(super::BadInput(format!("--out {}: expected a .safetensors path", a.out.display())).into());
    }
    let export = ExportDir::open(&a.data)?;
    let env = TableEnv::from_export(&export);
    env.validate()?;
    let ids = parse_targets(&a.targets, &env, a.seed)?;
    let t0 = Instant::now();
    let enc = crate::features::load(&a.encoder, a.encoder_weights.as_deref())?;
    let (feats, cached) = StateFeatures::of_export(&export, enc.as_ref(), true)?;
    eprintln!(
        "{} grid states, {}-d {} features {} in {:.1} s; targets {:?}",
        env.len(),
        feats.dim,
        enc.name(),
        if cached { "read from the cache" } else { "computed and cached" },
        t0.elapsed().as_secs_f64(),
        ids
    );
    let targets = ids.iter().map(|&t| (t, export.states[t as usize].pose)).collect();
    Ok(Setup { export, env, feats, targets })
}

fn apply(a: &TrainRlArgs, c: &mut rl::LoopConfig) {
    c.seed = a.seed;
    c.envs = a.envs;
    if let Some(lr) = a.lr {
        c.lr = lr;
    }
    c.max_frames = a.max_frames;
    c.max_seconds = a.max_minutes * 60.0;
    if let Some(e) = a.episodes {
        c.max_episodes = e;
    }
    if let Some(k) = a.check_every {
        c.check_every = k;
    }
}

pub fn run_a2c(a: TrainRlArgs) -> anyhow::Result<()> {
    if a.fan_in_rates || a.init.is_some() {
        return Err(super::BadInput("--fan-in-rates and --init: only for a2c-multi".into()).into());
    }
    let s = setup(&a)?;
    let mut cfg = A2cConfig::paper(a.seed);
    apply(&a, &mut cfg.train);
    let per = cfg.train.max_episodes;
    let pb = crate::util::progress(per * s.targets.len() as u64, "a2c episodes");
    let t0 = Instant::now();
    let set = a2c::train(&s.env, &s.feats, &s.targets, &cfg, &s.export.root.display().to_string(), &mut |i, e| pb.set_position(i as u64 * per + e.min(per)))?;
    pb.finish_and_clear();
    set.save(&a.out)?;
    let series: Vec<(String, Vec<rl::CurvePoint>)> = set.targets.iter().map(|t| (format!("target {}", t.state), t.summary.curve.clone())).collect();
    let (csv, png) = rl::write_curves(&a.out, &format!("A2C: {}", a.data.display()), &series)?;
    for t in &set.targets {
        let m = &t.summary;
        println!(
            "target {}: {} episodes, {} steps, {} updates in {:.1} s, stopped: {}",
            t.state,
            m.episodes,
            m.frames,
            m.updates,
            m.seconds,
            m.stop.as_str()
        );
    }
    println!("trained {} A2C models in {:.1} s; wrote {}, {}, {}", set.targets.len(), t0.elapsed().as_secs_f64(), a.out.display(), csv.display(), png.display());
    Ok(())
}

pub fn run_multi(a: TrainRlArgs) -> anyhow::Result<()> {
    let s = setup(&a)?;
    let mut cfg = MultiConfig::paper(a.seed);
    cfg.fan_in_rates = a.fan_in_rates;
    apply(&a, &mut cfg.train);
    let pb = crate::util::progress(cfg.train.max_episodes, "a2c-multi episodes");
    let init = a.init.as_deref().map(multi::MultiModel::load).transpose()?;
    let m = multi::train_from(init.as_ref(), &s.env, &s.feats, &s.targets, &cfg, &s.export.root.display().to_string(), &mut |e| pb.set_position(e))?;
    pb.finish_and_clear();
    m.save(&a.out)?;
    let (csv, png) = rl::write_curves(&a.out, &format!("A2C-multi: {}", a.data.display()), &[("all targets".to_string(), m.summary.curve.clone())])?;
    let x = &m.summary;
    println!(
        "A2C-multi on {} targets: {} episodes, {} steps, {} updates in {:.1} s, stopped: {}; greedy rollouts optimal: {:.0} % of {} per target",
        m.targets.len(),
        x.episodes,
        x.frames,
        x.updates,
        x.seconds,
        x.stop.as_str(),
        100.0 * m.optimal_fraction,
        cfg.check_starts
    );
    if !m.earlier.is_empty() {
        let (f, e, sec) = m.earlier.iter().fold((0u64, 0u64, 0f64), |(f, e, s), x| (f + x.frames, e + x.episodes, s + x.seconds));
        println!("continued {} earlier run(s): {} steps, {} episodes, {:.1} s before this one", m.earlier.len(), f, e, sec);
    }
    println!("wrote {}, {}, {}", a.out.display(), csv.display(), png.display());
    Ok(())
}
