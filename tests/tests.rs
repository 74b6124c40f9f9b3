//! One integration-test binary; each topic is a module (ripgrep's layout).
mod agents;
mod bigmap;
mod cli;
mod env;
mod evalnav;
mod features;
mod fixtures;
mod ignet;
mod index;
mod nav;
mod plan;
mod rl;
mod refine;
mod server;
mod stats;
mod viewer;
mod webdriver;
