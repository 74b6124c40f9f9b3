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
mod rl;
mod serve;
mod train;
mod vgm;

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
    /// Train learned agents: IG-Net offline, the RL agents (A2C, A2C-multi) in the grid environment.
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
    if !matches!(cli.command, Command::Serve(_) | Command::Report(_) | Command::Bench(_)) {
        // A one-shot command piped into `head` ends quietly when the pipe closes, as Unix
        // tools do (Rust ignores SIGPIPE, so println! would panic instead). Not for the
        // servers: a client closing its socket must not end the process.
        restore_sigpipe();
    }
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

fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: resets one signal's disposition to the default before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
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
    e.chain().find_map(classify).map_or(EXIT_FAILURE, |bad| if bad { EXIT_BAD_INPUT } else { EXIT_FAILURE })
}

/// The first module error of a chain decides (`Some(true)`: the input was wrong). Every module
/// error type of the library is listed; each classifies its own variants exhaustively.
fn classify(cause: &(dyn std::error::Error + 'static)) -> Option<bool> {
    use crate::util::Classify;
    fn is<T: Classify + std::error::Error + 'static>(cause: &(dyn std::error::Error + 'static)) -> Option<bool> {
        cause.downcast_ref::<T>().map(Classify::is_bad_input)
    }
    if cause.is::<BadInput>() {
        return Some(true);
    }
    None.or_else(|| is::<crate::dataset::DatasetError>(cause))
        .or_else(|| is::<crate::dataset::export::ExportError>(cause))
        .or_else(|| is::<crate::features::FeatureError>(cause))
        .or_else(|| is::<crate::index::IndexError>(cause))
        .or_else(|| is::<crate::localize::LocalizeError>(cause))
        .or_else(|| is::<crate::localize::refine::RefineError>(cause))
        .or_else(|| is::<crate::map::MapError>(cause))
        .or_else(|| is::<crate::plan::PlanError>(cause))
        .or_else(|| is::<crate::env::EnvError>(cause))
        .or_else(|| is::<crate::server::maps::MapsFileError>(cause))
        .or_else(|| is::<crate::server::store::StoreError>(cause))
        .or_else(|| is::<crate::ignet::IgNetError>(cause))
        .or_else(|| is::<crate::rl::RlError>(cause))
        .or_else(|| is::<crate::vgm::VgmError>(cause))
        .or_else(|| is::<crate::eval::EvalError>(cause))
        .or_else(|| is::<crate::pipeline::PipelineError>(cause))
        .or_else(|| is::<crate::util::ImageDecodeError>(cause))
        .or_else(|| is::<crate::server::viewer::ViewerError>(cause))
        .or_else(|| is::<crate::server::batcher::BatchError>(cause))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_codes_come_from_the_first_module_error_of_the_chain() {
        use anyhow::Context;
        let plan = |e: crate::plan::PlanError| exit_code(&Err::<(), _>(e).context("planning").unwrap_err());
        let p = crate::geometry::Pose::new(0.0, 0.0, 0.0, 0.0);
        assert_eq!(plan(crate::plan::PlanError::NoPath { from: 0, to: 1, from_pose: p, to_pose: p }), EXIT_FAILURE);
        assert_eq!(plan(crate::plan::PlanError::UnknownState { id: 9, count: 3 }), EXIT_BAD_INPUT);
        assert_eq!(plan(crate::plan::PlanError::Map(crate::map::MapError::EmptyGraph)), EXIT_BAD_INPUT);
        let idx = crate::index::IndexError::NotAnIndex { path: "x".into() };
        assert_eq!(exit_code(&crate::eval::EvalError::Index(idx).into()), EXIT_BAD_INPUT);
        assert_eq!(exit_code(&crate::server::batcher::BatchError::Stopped.into()), EXIT_FAILURE);
        assert_eq!(exit_code(&crate::features::FeatureError::UnknownModel("m".into()).into()), EXIT_BAD_INPUT);
        assert_eq!(exit_code(&crate::env::EnvError::Sidecar("died".into()).into()), EXIT_FAILURE);
        assert_eq!(exit_code(&BadInput("--k 0".into()).into()), EXIT_BAD_INPUT);
        assert_eq!(exit_code(&anyhow::anyhow!("something else")), EXIT_FAILURE);
    }
}
