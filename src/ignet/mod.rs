//! IG-Net (ICLR 2024 submission, sec. 3-4 and appendix A.1) reimplemented in candle: the fusion
//! transformer over frozen image embeddings, its auxiliary decoders and losses, offline training.
//!
//! Choices the paper leaves open are written down where they are made: token layout and sizes in
//! `model`, target normalisation in `targets`, sampling and the epoch size in `train`.

pub mod agent;
pub mod cache;
pub mod data;
pub mod losses;
pub mod model;
pub mod ops;
pub mod report;
pub mod targets;
pub mod train;

pub use agent::{IgNetAgent, IgNetAgentOptions};
pub use losses::Ablation;
pub use model::{IgNet, IgNetConfig};
pub use train::{train, IgNetPolicy, NavTrajectory, PolicyOutput, TrainConfig, TrainData, TrainedIgNet};

#[derive(Debug, thiserror::Error)]
pub enum IgNetError {
    #[error("training data: {0}")]
    Data(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("training diverged (non-finite loss) in epoch {epoch}")]
    Diverged { epoch: usize },
    #[error("dataset {path}: {message}")]
    Dataset { path: String, message: String },
    #[error(transparent)]
    Export(#[from] crate::dataset::export::ExportError),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    #[error("model: {0}")]
    Candle(#[from] candle_core::Error),
}

impl crate::util::Classify for IgNetError {
    /// Errors caused by the input (bad dataset, checkpoint, weights, images) rather than the task.
    fn is_bad_input(&self) -> bool {
        match self {
            IgNetError::Data(_) | IgNetError::Dataset { .. } | IgNetError::Checkpoint { .. } => true,
            IgNetError::Export(e) => crate::util::Classify::is_bad_input(e),
            IgNetError::Features(f) => crate::util::Classify::is_bad_input(f),
            IgNetError::Diverged { .. } | IgNetError::Candle(_) => false,
        }
    }
}
