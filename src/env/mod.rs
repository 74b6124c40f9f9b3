//! Environments the agents act in: the live Freedoom/ViZDoom bridge and the pre-rendered grid.
//!
//! Owned by the environment work (issue #2).

use crate::geometry::{Action, Pose};
use image::RgbImage;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("{0}")]
    Sidecar(String),
    #[error("dataset {path}: {message}")]
    Dataset { path: String, message: String },
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

/// The outcome of one action.
#[derive(Debug, Clone)]
pub struct Step {
    pub observation: RgbImage,
    pub pose: Pose,
    /// The action did not move/turn the agent (collision, closed transition).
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
