//! Thin binary: parse, dispatch, map the outcome to a fixed exit code.
fn main() {
    std::process::exit(vloc::cli::main());
}
