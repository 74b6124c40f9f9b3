//! Command-line interface: clap commands that call library functions and nothing more.
//!
//! Exit codes are fixed: 0 success, 1 the task failed, 2 bad usage or bad input.

use clap::{Parser, Subcommand};

mod dataset;
mod doom;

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
    /// Freedoom maps through the ViZDoom sidecar: export.
    #[command(subcommand)]
    Doom(doom::DoomCmd),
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
        Command::Doom(c) => doom::run(c),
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
        if cause.is::<BadInput>() || cause.is::<crate::dataset::DatasetError>() {
            return EXIT_BAD_INPUT;
        }
        if let Some(crate::env::EnvError::BadInput(_) | crate::env::EnvError::Export(_)) = cause.downcast_ref::<crate::env::EnvError>() {
            return EXIT_BAD_INPUT;
        }
    }
    EXIT_FAILURE
}
