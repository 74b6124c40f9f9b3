//! One integration-test binary; each topic is a module (ripgrep's layout).
mod cli;
mod features;
mod index;
mod nav;
mod plan;
mod env;
mod fixtures;
