//! Environments the agents act in: the live Freedoom/ViZDoom bridge (`DoomEnv`, a Python
//! sidecar) and the pre-rendered grid over an export directory (`GridEnv`, no Python).

pub mod doom;
pub mod grid;

pub use doom::{DoomEnv, DoomOptions, ExportOptions, ExportSummary};
pub use grid::GridEnv;

use crate::geometry::{Action, Pose};
use image::RgbImage;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// Python or vizdoom is missing: the message names the set-up command.
    #[error("{0}")]
    SetUp(String),
    /// The sidecar failed or answered something unexpected.
    #[error("{0}")]
    Sidecar(String),
    /// The sidecar refused its input (bad WAD/map/option, invalid pose): exit code 2.
    #[error("{0}")]
    BadInput(String),
    #[error("dataset {path}: {message}")]
    Dataset { path: String, message: String },
    #[error(transparent)]
    Export(#[from] crate::dataset::export::ExportError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

impl crate::util::Classify for EnvError {
    /// A missing engine or a crashed sidecar is the machine's; a bad map name or export the caller's.
    fn is_bad_input(&self) -> bool {
        match self {
            EnvError::BadInput(_) => true,
            EnvError::Export(e) => crate::util::Classify::is_bad_input(e),
            EnvError::SetUp(_) | EnvError::Sidecar(_) | EnvError::Dataset { .. } | EnvError::Io(_) => false,
        }
    }
}

/// The outcome of one action.
#[derive(Debug, Clone)]
pub struct Step {
    pub observation: RgbImage,
    pub pose: Pose,
    /// The action did not produce its one-step move (collision, closed transition).
    pub blocked: bool,
}

/// An environment: reset to a pose, step with discrete actions, read the observation and the
/// true pose (the latter only for oracles and evaluation, never for the LB or IG-Net agents).
pub trait Env {
    fn reset(&mut self, pose: Pose) -> Result<Step, EnvError>;
    fn step(&mut self, action: Action) -> Result<Step, EnvError>;
    fn observation(&self) -> &RgbImage;
    fn true_pose(&self) -> Pose;
}
