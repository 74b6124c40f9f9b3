//! VGM, Visual Graph Memory (Kwon et al., ICCV 2021), as IG-Net's Table 2 compares it (sec. 5.1,
//! appendix A.2): a topological graph of visual nodes built during the episode (`graph`), graph
//! convolutions and attention of the current and goal views over it (`model`), trained offline by
//! imitation of the same expert trajectories IG-Net learns from (`train`), and the agents
//! `vgm`, `vgm-tuned` (th chosen on validation episodes: `tune`), `vgm-loaded` and
//! `vgm-tuned-loaded` (the graph starts with a training trajectory's nodes: `agent`).
//!
//! Every difference from the published model is written where it is made (`model`, `agent`).

pub mod agent;
pub mod graph;
pub mod model;
pub mod policy;
pub mod report;
mod resume;
pub mod train;
pub mod tune;

pub use agent::VgmAgent;
pub use graph::GraphMemory;
pub use model::{Vgm, VgmConfig};
pub use policy::VgmPolicy;
pub use train::{train, train_resumable, TrainedVgm, VgmTrainConfig};

#[derive(Debug, thiserror::Error)]
pub enum VgmError {
    #[error("training data: {0}")]
    Data(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("training diverged (non-finite loss) in epoch {epoch}")]
    Diverged { epoch: usize },
    #[error(transparent)]
    IgNet(#[from] crate::ignet::IgNetError),
    #[error("model: {0}")]
    Candle(#[from] candle_core::Error),
}

impl crate::util::Classify for VgmError {
    /// Bad data or a bad checkpoint are the input's; a divergence or a tensor error the run's.
    fn is_bad_input(&self) -> bool {
        match self {
            VgmError::Data(_) | VgmError::Checkpoint { .. } => true,
            VgmError::IgNet(e) => crate::util::Classify::is_bad_input(e),
            VgmError::Diverged { .. } | VgmError::Candle(_) => false,
        }
    }
}
