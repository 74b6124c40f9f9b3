//! One integration-test binary; each topic is a module (ripgrep's layout).
mod plan;
