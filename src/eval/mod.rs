//! Evaluation protocols, metrics and reports.
//!
//! `metrics`: per-episode SR / SPL / DDR (IG-Net sec. 5) and average steps / success (Rosano
//! sec. 4), and their aggregation per agent and difficulty bin. `episodes`: habitat-style episode
//! sets, saved once and replayed by every agent. `prepare`: the `--env` artifacts (export,
//! index), built on first use. `nav`: the comparison run (every agent on the same episodes in
//! `GridEnv`). `summary`: the per-agent figures; `report` / `plots`: results.md, episodes.jsonl, summary.json and PNG plots.
//! `stats`: the intervals beside every rate and the paired tests; `compare`: paired comparisons
//! of two agents on the same episodes (of a run, or read back from a report's episodes.jsonl).

pub mod compare;
pub mod episodes;
pub mod metrics;
pub mod nav;
pub mod plots;
pub mod prepare;
pub mod provenance;
pub mod report;
pub mod stats;
pub mod summary;
pub mod tables;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{path}: {message}")]
    EpisodeFile { path: String, message: String },
    #[error("io {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A bad `--env` (unknown kind, missing export, no grid images).
    #[error("{0}")]
    BadEnv(String),
    /// A bad `--agents` entry.
    #[error("agent spec '{spec}': {message}")]
    BadAgent { spec: String, message: String },
    /// Bad protocol settings (steps, radius, bins, episode counts).
    #[error("{0}")]
    BadSettings(String),
    /// The map cannot hold the requested episodes.
    #[error(transparent)]
    Sampling(#[from] episodes::BinTooSparse),
    #[error("plot {path}: {message}")]
    Plot { path: String, message: String },
    /// The journal of an interrupted run made with other settings (`--force` discards it).
    #[error("{dir}: an interrupted run with other settings ({fields}) is kept there; rerun it with the same settings to resume it, or pass --force to discard it")]
    ResumeRefused { dir: String, fields: String },
    /// Another run holds the journal's lock (the same `--out` twice at once).
    #[error("{dir}: another `vloc eval nav` of the same --out is writing this journal; wait for it to end or give another --out")]
    JournalBusy { dir: String },
    /// The run stopped after `results` results as asked (`NavConfig::stop_after`).
    #[error("stopped after {results} results as asked (VLOC_EVAL_STOP_AFTER); {resume}")]
    Stopped { results: usize, resume: String },
    #[error(transparent)]
    Env(crate::env::EnvError),
    #[error(transparent)]
    Map(#[from] crate::map::MapError),
    #[error(transparent)]
    Plan(#[from] crate::plan::PlanError),
    #[error(transparent)]
    Index(#[from] crate::index::IndexError),
    #[error(transparent)]
    Localize(#[from] crate::localize::LocalizeError),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    #[error(transparent)]
    Pipeline(#[from] crate::pipeline::PipelineError),
}

impl EvalError {
    pub fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        EvalError::Io { path: path.display().to_string(), source }
    }

}

impl crate::util::Classify for EvalError {
    /// Errors caused by the input (exit code 2) rather than by the task failing (1); wrapped
    /// errors of other modules classify themselves.
    fn is_bad_input(&self) -> bool {
        use crate::util::Classify as C;
        match self {
            EvalError::EpisodeFile { .. } | EvalError::BadEnv(_) | EvalError::BadAgent { .. } | EvalError::BadSettings(_) | EvalError::Sampling(_) | EvalError::ResumeRefused { .. } | EvalError::JournalBusy { .. } => true,
            EvalError::Io { .. } | EvalError::Plot { .. } | EvalError::Stopped { .. } => false,
            EvalError::Env(e) => e.is_bad_input(),
            EvalError::Map(e) => e.is_bad_input(),
            EvalError::Plan(e) => e.is_bad_input(),
            EvalError::Index(e) => C::is_bad_input(e),
            EvalError::Localize(e) => C::is_bad_input(e),
            EvalError::Features(e) => e.is_bad_input(),
            EvalError::Pipeline(e) => e.is_bad_input(),
        }
    }
}
