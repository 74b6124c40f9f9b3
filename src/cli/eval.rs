//! `vloc eval nav`: the comparison run of the agents under the IG-Net or Rosano protocol;
//! `vloc eval compare`: paired comparisons of two agents of a written report.

use crate::eval::nav::{parse_agent_list, NavConfig, NavSettings, Protocol};
use crate::eval::prepare::{prepare, EnvSpec, PrepareOptions};
use crate::pipeline::ExportSettings;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct NavArgs {
    /// doom:WAD:MAP (exported and indexed on first use, then reused) or grid:EXPORT_DIR.
    #[arg(long)]
    pub env: String,
    /// ignet (sec. 5: forward/turns, success within 8 m, 200 steps, 3 bins) or rosano (sec. 4:
    /// grid states, 4 actions, goal state within 100 steps, episodes up to 5000 steps).
    #[arg(long, required_unless_present = "table")]
    pub protocol: Option<String>,
    /// One of the papers' tables: ignet2 (IG-Net Table 2: every seed agent, IG-Net, IG-Net no
    /// auxiliary, the four VGM rows), ignet3 (position noise 0.1 / 0.2 / 0.4), ignet4 (the
    /// auxiliary-loss ablations), rosano3 (Rosano et al. Table 3: LB, OR, RW at test targets 0,
    /// 1, 2, 4, 8 steps from 10 training targets, 10 starts each). Sets the protocol, the agents
    /// (checkpoints at models/KIND-<scene>.safetensors), the paired comparisons and, for
    /// rosano3, --targets 10 unless given; the paper's printed rows go beside ours.
    #[arg(long)]
    pub table: Option<String>,
    /// Comma-separated agent specs: lb (Rosano et al.'s LB as printed), lb-markov (ours),
    /// lb-offline and lb-markov-offline (IG-Net's data only), ignet[:PATH], ignet-noaux[:PATH],
    /// vgm[:PATH], vgm-tuned[:PATH], vgm-loaded[:PATH], vgm-tuned-loaded[:PATH],
    /// a2c[:PATH], a2c-multi[:PATH] (Rosano protocol), oracle, random.
    /// Default: lb,lb-markov,oracle,random, or the agents of --table.
    #[arg(long)]
    pub agents: Option<String>,
    /// Episodes per difficulty bin (ignet, default 50) or in total (rosano, default 100).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Episode seed (default: ignet 0, rosano 1).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Replay a saved episode set (episodes.json of an earlier run) instead of sampling.
    #[arg(long)]
    pub episodes_file: Option<PathBuf>,
    /// Rosano et al.'s multi-target test: goals at 0, 1, 2, 4 and 8 steps from the training
    /// targets of this A2C or A2C-multi checkpoint (rosano protocol; replaces --episodes).
    #[arg(long, conflicts_with = "targets")]
    pub targets_from: Option<PathBuf>,
    /// Rosano et al.'s multi-target test without a checkpoint: N training targets drawn
    /// uniformly among the states (seeded by --seed), goals at 0, 1, 2, 4 and 8 steps from them
    /// (rosano protocol; under --table rosano3 those of the paper's environment nearest in
    /// size, Rosano et al. Table 2: 3 on 148-180 states, 5 on 408-468, 7 on 676, 10 on 979).
    #[arg(long)]
    pub targets: Option<usize>,
    /// With --targets-from or --targets: start states per test target (default 10; under
    /// --table rosano3 those of the paper's environment nearest in size, Rosano et al. Table 2:
    /// 3 on its 148- and 180-state rooms, 10 on RBE's 979 states).
    #[arg(long)]
    pub trials: Option<usize>,
    /// Step limit (default: ignet 200, rosano 5000).
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// IG-Net success radius in metres (default 8).
    #[arg(long)]
    pub success_radius: Option<f64>,
    /// Rosano success threshold in steps (default 100).
    #[arg(long)]
    pub success_steps: Option<u32>,
    /// IG-Net bin edges in metres, easy,medium,hard lower bounds (default the paper's 15,40,80).
    #[arg(long, value_delimiter = ',')]
    pub bin_edges: Option<Vec<f64>>,
    /// Report directory (replaced atomically). Finished results are journaled in
    /// `<out>.partial/` as they come; the same command after an interruption continues from
    /// them.
    #[arg(long)]
    pub out: PathBuf,
    /// Workers running episodes in parallel, each with its own environment and agents (default:
    /// the number of cores; the results are the same for any number). Each worker's matmuls get
    /// RAYON_NUM_THREADS / N threads (at least one).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Discard the journal of an interrupted run made with other settings (refused otherwise).
    #[arg(long)]
    pub force: bool,
    /// Feature extractor of the LB localizer's index.
    #[arg(long, default_value = crate::features::DEFAULT_MODEL)]
    pub model: String,
    /// Use this index of the export's loc/ instead of the cached one.
    #[arg(long)]
    pub index: Option<PathBuf>,
    /// Root of exports for doom:... (the default settings use DATA/<wad>-<map>, the demo's).
    #[arg(long, default_value = crate::pipeline::DATA_DIR)]
    pub data_dir: PathBuf,
    /// Root of indexes for doom:... with the default settings.
    #[arg(long, default_value = crate::pipeline::INDEX_DIR)]
    pub index_dir: PathBuf,
    /// doom:... export setting: cell size in metres.
    #[arg(long, default_value_t = 1.0)]
    pub cell: f64,
    /// doom:... export setting: localization images per m2.
    #[arg(long, default_value_t = 1.0)]
    pub loc_density: f64,
    /// doom:... export setting: export seed.
    #[arg(long, default_value_t = 0)]
    pub export_seed: u64,
    /// doom:... export setting: only the N cells nearest the start (0 = the whole map).
    #[arg(long, default_value_t = 0)]
    pub max_cells: usize,
    /// Paired comparison of two agents of --agents on the same episodes (McNemar for SR and
    /// SR-stop, paired bootstrap for SPL), appended to results.md; repeat for more pairs.
    #[arg(long, value_name = "A,B")]
    pub compare: Vec<String>,
}

#[derive(Debug, clap::Args)]
pub struct CompareArgs {
    /// A report directory of `vloc eval nav` (its episodes.jsonl is read; no agent is run).
    #[arg(long)]
    pub report: PathBuf,
    /// Two agents of the report, A,B; repeat for more pairs.
    #[arg(long, value_name = "A,B", required = true)]
    pub compare: Vec<String>,
}

/// The library calls of `vloc eval nav` (also used by the demo's last stage); returns the tables.
pub fn run_nav_quiet(a: &NavArgs, progress: bool) -> anyhow::Result<(crate::eval::nav::NavRun, String)> {
    let spec: EnvSpec = a.env.parse()?;
    let table: Option<crate::eval::tables::PaperTable> = a.table.as_deref().map(str::parse).transpose()?;
    let protocol: Protocol = match (&a.protocol, table) {
        (Some(p), None) => p.parse()?,
        (None, Some(t)) => t.protocol(),
        (Some(p), Some(t)) => {
            let p: Protocol = p.parse()?;
            if p != t.protocol() {
                return Err(crate::eval::EvalError::BadSettings(format!("--table {} is the {} protocol's, not --protocol {}", t.as_str(), t.protocol().as_str(), p.as_str())).into());
            }
            p
        }
        (None, None) => return Err(crate::eval::EvalError::BadSettings("--protocol ignet|rosano or --table NAME is required".into()).into()),
    };
    let agents = match (&a.agents, table) {
        (Some(s), _) => parse_agent_list(s)?,
        (None, Some(t)) => t.agents().iter().map(|s| s.to_string()).collect(),
        (None, None) => parse_agent_list("lb,lb-markov,oracle,random")?,
    };
    // Bad --compare names fail before anything is exported or run; a table brings the pairs
    // its paper argues from (those of its agents that are in the run).
    let mut pairs = crate::eval::compare::parse_pairs(&a.compare)?;
    if let (true, Some(t)) = (pairs.is_empty(), table) {
        pairs = t.comparisons().iter().filter(|(x, y)| agents.iter().any(|g| g == x) && agents.iter().any(|g| g == y)).map(|(x, y)| (x.to_string(), y.to_string())).collect();
    }
    crate::eval::compare::check_pairs(&pairs, &agents)?;
    let mut settings = NavSettings::new(protocol);
    if let Some(n) = a.episodes {
        settings.episodes = n;
    }
    if let Some(s) = a.seed {
        settings.seed = s;
    }
    if let Some(m) = a.max_steps {
        settings.max_steps = m;
    }
    if let Some(r) = a.success_radius {
        settings.success_radius = r;
    }
    if let Some(s) = a.success_steps {
        settings.success_steps = s;
    }
    if let Some(e) = &a.bin_edges {
        let [lo, mid, hi] = e[..] else {
            return Err(crate::eval::EvalError::BadSettings(format!("--bin-edges {e:?}: expected exactly three distances in metres")).into());
        };
        settings.bin_edges_m = [lo, mid, hi];
    }
    settings.validate()?;
    if a.jobs == Some(0) {
        return Err(crate::eval::EvalError::BadSettings("--jobs 0: expected at least 1 worker".into()).into());
    }
    // The resume tests' hook: stop (as an interruption would) after this many results.
    let stop_after = match std::env::var("VLOC_EVAL_STOP_AFTER") {
        Ok(v) => Some(v.parse::<usize>().ok().filter(|k| *k > 0).ok_or_else(|| crate::eval::EvalError::BadSettings(format!("VLOC_EVAL_STOP_AFTER={v}: expected a positive number of results")))?),
        Err(_) => None,
    };
    let journal = crate::eval::nav::journal_dir(&a.out);
    let po = PrepareOptions {
        data_dir: a.data_dir.clone(),
        index_dir: a.index_dir.clone(),
        export: ExportSettings { cell_m: a.cell, loc_density: a.loc_density, seed: a.export_seed, max_cells: a.max_cells },
        model: a.model.clone(),
        index: a.index.clone(),
        progress,
        ..PrepareOptions::default()
    };
    let env = prepare(&spec, &po)?;
    for n in &env.notes {
        eprintln!("{n}");
    }
    let cfg = NavConfig {
        settings,
        agents,
        episodes_file: a.episodes_file.clone(),
        model: a.model.clone(),
        progress,
        targets_from: a.targets_from.clone(),
        trials: a.trials,
        training_targets: a.targets,
        table,
        command: Some(command_line()),
        jobs: a.jobs.unwrap_or_else(crate::eval::nav::default_jobs),
        journal: Some(journal.clone()),
        force: a.force,
        stop_after,
    };
    let run = crate::eval::nav::run(&env, &cfg)?;
    crate::eval::report::write_with_comparisons(&run, &a.out, &pairs)?;
    // The report is in place: the journal has served.
    crate::eval::nav::remove_journal(&journal)?;
    let mut tables = crate::eval::report::tables_markdown(&run, &crate::eval::report::summarize(&run));
    if !pairs.is_empty() {
        tables.push('\n');
        tables.push_str(&crate::eval::compare::markdown(&crate::eval::report::comparisons(&run, &pairs)?));
    }
    Ok((run, tables))
}

/// The process's command line as a shell would take it back (arguments with spaces or quotes
/// single-quoted), for the report.
fn command_line() -> String {
    let mut args = std::env::args();
    let prog = args.next().map(|p| std::path::Path::new(&p).file_name().map_or(p.clone(), |f| f.to_string_lossy().to_string())).unwrap_or_else(|| "vloc".into());
    std::iter::once(prog)
        .chain(args.map(|x| {
            if !x.is_empty() && x.chars().all(|c| c.is_ascii_alphanumeric() || "-_./:=,+@%".contains(c)) {
                x
            } else {
                format!("'{}'", x.replace('\'', "'\\''"))
            }
        }))
        .collect::<Vec<_>>()
        .join(" ")
}

pub fn run_nav(a: NavArgs) -> anyhow::Result<()> {
    let (run, tables) = run_nav_quiet(&a, true)?;
    print!("{tables}");
    println!();
    for t in &run.timing {
        let memo = t.memo.map_or(String::new(), |m| format!(", localizer memo {:.0} % hits ({} searches)", 100.0 * m.hit_rate, m.misses));
        println!("{}: {} episodes in {:.1} s ({:.2} episodes/s, {} steps){memo}", t.agent, t.episodes, t.wall_s, t.episodes_per_s, t.steps);
    }
    println!("report: {} (results.md, episodes.jsonl, trajectories.jsonl, summary.json, episodes.json, PNG plots)", a.out.display());
    Ok(())
}

pub fn run_compare(a: CompareArgs) -> anyhow::Result<()> {
    let (_, section) = crate::eval::compare::compare_report(&a.report, &a.compare)?;
    print!("{section}");
    println!("\nadded to {} (results.md, summary.json)", a.report.display());
    Ok(())
}
