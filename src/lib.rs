//! vloc: visual localization by image retrieval and map-based navigation.
//!
//! Data flows one way:
//! `image -> features -> index -> pose (localize) -> graph state (map) -> plan -> action`.
//! The CLI (`cli`) and the HTTP service (`server`) are thin callers of these modules.

pub mod agents;
pub mod bench;
pub mod cli;
pub mod dataset;
pub mod env;
pub mod eval;
pub mod features;
pub mod geometry;
pub mod ignet;
pub mod index;
pub mod localize;
pub mod map;
pub mod plan;
pub mod server;
pub mod util;

pub use geometry::{Action, Pose};
