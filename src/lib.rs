//! vloc: visual localization by image retrieval and map-based navigation.
//!
//! Data flows one way:
//! `image -> features -> index -> pose (localize) -> graph state (map) -> plan -> action`.
//! The CLI (`cli`) and the HTTP service (`server`) are thin callers of these modules.
//!
//! Floors, each using only the ones below it (no module reaches up, none in a loop):
//! 1. `geometry`, `util` (incl. the error classification and the one quantile), `imageio` (the one
//!    image decoder, strict), `plot`;
//! 2. `dataset` (posed-image sets, the Freedoom export's files, the artifact layout);
//! 3. `features` (extractors and their kernels); 4. `index`; 5. `localize`;
//! 6. `map`, `env` (the live bridge and the pre-rendered grid); 7. `plan`; 8. `agents`;
//! 9. `ignet`, `rl` (learned agents); 10. `pipeline` (ensure export / index, sample queries);
//! 11. `eval` (protocols, runs, reports); 12. `server`; 13. `cli` and `bench` (benchmarks).

pub mod agents;
pub mod bench;
pub mod cli;
pub mod dataset;
pub mod env;
pub mod eval;
pub mod features;
pub mod geometry;
pub mod ignet;
pub mod imageio;
pub mod index;
pub mod localize;
pub mod map;
pub mod pipeline;
pub mod plan;
pub mod plot;
pub mod rl;
pub mod server;
pub mod util;
pub mod vgm;

pub use geometry::{Action, Pose};
