//! Command-line interface: clap commands that call library functions and nothing more.
//!
//! Exit codes are fixed: 0 success, 1 the task failed, 2 bad usage or bad input.

use clap::{Parser, Subcommand};

mod bench;
mod dataset;
mod demo;
mod doom;
mod eval;
mod features;
mod index;
mod map;
mod plan;
mod report;
mod serve;
mod train;

pub const EXIT_OK: i32 = 0;
pub const EXIT_FAILURE: i32 = 1;
pub const EXIT_BAD_INPUT: i32 = 2;

#[derive(Debug, Parser)]
#[command(name = "vloc", version, about = "Visual localization by image retrieval and map-based navigation")]
pub struct Cli {
    /// Log filter (tracing EnvFilter syntax), e.g. `info` or `vloc=debug`. Also VLOC_LOG.
    #[arg(long, global = true, default_value = "warn")]
    pub log: String,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Posed-image sets: validate, import from COLMAP.
    #[command(subcommand)]
    Dataset(dataset::DatasetCmd),
    /// The README's main job: export a Freedoom map, index it, evaluate localization on it.
    Demo(demo::DemoArgs),
    /// Freedoom maps through the ViZDoom sidecar: export.
    #[command(subcommand)]
    Doom(doom::DoomCmd),
    /// Image feature extractors: embed images.
    #[command(subcommand)]
    Features(features::FeaturesCmd),
    /// The model manifest: list models and their weights.
    #[command(subcommand)]
    Models(features::ModelsCmd),
    /// Place index: build from a posed-image set, inspect.
    #[command(subcommand)]
    Index(index::IndexCmd),
    /// Localize query images against a place index.
    Localize(index::LocalizeArgs),
    /// Evaluations against ground truth.
    #[command(subcommand)]
    Eval(EvalCmd),
    /// Static maps: import an MRPT grid map as a ROS map.
    #[command(subcommand)]
    Map(map::MapCmd),
    /// Plan the cheapest path between two poses on a ROS static map.
    Plan(plan::PlanArgs),
    /// The HTTP service: the map viewer at /, /localize, /plan, /episodes, /healthz, /readyz, /metrics, /openapi.json.
    Serve(serve::ServeArgs),
    /// Evaluation reports: play a report's episodes in the map viewer.
    #[command(subcommand)]
    Report(report::ReportCmd),
    /// Train learned agents offline (IG-Net).
    #[command(subcommand)]
    Train(train::TrainCmd),
    /// Benchmarks printing measured figures.
    #[command(subcommand)]
    Bench(bench::BenchCmd),
}

#[derive(Debug, Subcommand)]
pub enum EvalCmd {
    /// Localization accuracy of an index on a posed query set (both estimators, HNSW vs exact).
    Localization(index::EvalLocalizationArgs),
    /// Comparison run of navigation agents (lb, lb-markov, lb-offline, ignet, oracle, random...) on the same saved
    /// episodes under the IG-Net or Rosano protocol; paper-layout reports and plots.
    Nav(eval::NavArgs),
    /// Paired comparisons of two agents of a `vloc eval nav` report, read from its
    /// episodes.jsonl (no rerun): SR / SR-stop with McNemar's exact test, SPL with a paired bootstrap.
    Compare(eval::CompareArgs),
}

/// Parse the command line, run, and return the process exit code.
pub fn main() -> i32 {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { EXIT_BAD_INPUT } else { EXIT_OK };
        }
    };
    init_tracing(&cli.log);
    let result = match cli.command {
        Command::Dataset(c) => dataset::run(c),
        Command::Demo(a) => demo::run(a),
        Command::Doom(c) => doom::run(c),
        Command::Features(c) => features::run(c),
        Command::Models(c) => features::run_models(c),
        Command::Index(c) => index::run(c),
        Command::Localize(a) => index::run_localize(a),
        Command::Eval(EvalCmd::Localization(a)) => index::run_eval(a),
        Command::Eval(EvalCmd::Nav(a)) => eval::run_nav(a),
        Command::Eval(EvalCmd::Compare(a)) => eval::run_compare(a),
        Command::Map(c) => map::run(c),
        Command::Plan(a) => plan::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Report(c) => report::run(c),
        Command::Train(c) => train::run(c),
        Command::Bench(c) => bench::run(c),
    };
    match result {
        Ok(()) => EXIT_OK,
        Err(e) => {
            eprintln!("error: {e:#}");
            exit_code(&e)
        }
    }
}

fn init_tracing(default: &str) {
    let filter = std::env::var("VLOC_LOG").unwrap_or_else(|_| default.to_string());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(filter))
        .with_writer(std::io::stderr)
        .try_init();
}

/// Errors that mean "the input was wrong" (exit 2) rather than "the task failed" (exit 1).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

fn exit_code(e: &anyhow::Error) -> i32 {
    for cause in e.chain() {
        if cause.is::<BadInput>()
            || cause.is::<crate::dataset::DatasetError>()
            || cause.is::<crate::map::MapError>()
            || is_bad_feature_input(cause)
        {
            return EXIT_BAD_INPUT;
        }
        if let Some(e) = cause.downcast_ref::<crate::eval::EvalError>() {
            if e.is_bad_input() {
                return EXIT_BAD_INPUT;
            }
        }
        if let Some(e) = cause.downcast_ref::<crate::index::IndexError>() {
            return if e.is_bad_input() { EXIT_BAD_INPUT } else { EXIT_FAILURE };
        }
        if let Some(e) = cause.downcast_ref::<crate::ignet::IgNetError>() {
            return if e.is_bad_input() { EXIT_BAD_INPUT } else { EXIT_FAILURE };
        }
        if let Some(e) = cause.downcast_ref::<crate::localize::LocalizeError>() {
            return if e.is_bad_input() { EXIT_BAD_INPUT } else { EXIT_FAILURE };
        }
        // No path is a failed task; off-map/occupied/unknown states are bad input.
        if let Some(p) = cause.downcast_ref::<crate::plan::PlanError>() {
            return match p {
                crate::plan::PlanError::NoPath { .. } => EXIT_FAILURE,
                _ => EXIT_BAD_INPUT,
            };
        }
        if let Some(crate::env::EnvError::BadInput(_) | crate::env::EnvError::Export(_)) = cause.downcast_ref::<crate::env::EnvError>() {
            return EXIT_BAD_INPUT;
        }
    }
    EXIT_FAILURE
}

/// Feature errors caused by the input (unknown model, missing/bad weights file, bad image) -> exit 2.
fn is_bad_feature_input(cause: &(dyn std::error::Error + 'static)) -> bool {
    use crate::features::FeatureError as F;
    matches!(
        cause.downcast_ref::<F>(),
        Some(F::UnknownModel(_) | F::MissingWeights { .. } | F::BadWeights { .. } | F::BadImage { .. })
    )
}
