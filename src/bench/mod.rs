//! Benchmarks: the measured figures behind the README's speed and memory claims. Each prints
//! figures (ratios taken side by side in one run) and is a `vloc bench` subcommand; none of
//! the library's rooms depends on this one.
//!
//! - `features`: forward passes of the extractors against onnxruntime;
//! - `index`: exact, 8-bit and HNSW search on synthetic descriptors;
//! - `serve`: a loopback load test of `POST /localize` beside the bare forward pass;
//! - `episodes`: a step with episodes in Redis next to the in-process store;
//! - `soak`: a bounded run of mixed traffic against a child `vloc serve` with faults injected;
//! - `plan`: planner timings on synthetic grids and real maps;
//! - `ignet`: IG-Net training-step timings;
//! - `refine`: the refine estimator's CPU per query and accuracy, configurations side by side.

pub mod episodes;
pub mod features;
pub mod ignet;
pub mod index;
pub mod plan;
pub mod refine;
pub mod serve;
pub mod soak;
pub mod stats;
