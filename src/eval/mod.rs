//! Evaluation protocols, metrics and reports (issue #7).
//!
//! `metrics`: per-episode SR / SPL / DDR (IG-Net sec. 5) and average steps / success (Rosano
//! sec. 4), and their aggregation per agent and difficulty bin. `episodes`: habitat-style episode
//! sets, saved once and replayed by every agent.

pub mod episodes;
pub mod metrics;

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
}
