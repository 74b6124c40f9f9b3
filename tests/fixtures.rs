//! Shared fixtures of the integration tests: the Python venv check and one small Freedoom
//! export (freedoom2 MAP01, the 60 cells nearest the start) built once per test run.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use vloc::env::ExportOptions;

/// The repository root (the tests' fixtures and the set-up's venv and weights live there).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Run the `vloc` binary of this build.
pub fn vloc(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_vloc")).args(args).output().expect("run vloc")
}

/// [`vloc`] as (exit code, stdout, stderr).
pub fn vloc_text(args: &[&str]) -> (i32, String, String) {
    let out = vloc(args);
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// The Python of the Freedoom sidecar and the reference checks: `VLOC_PYTHON` (as the library
/// reads it), else the set-up's `.venv/bin/python`. Missing: a hard failure under CI, else the
/// calling test is skipped and counted in the summary printed at the end of the run.
pub fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("VLOC_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = repo().join(".venv/bin/python");
    if p.is_file() {
        return Some(p);
    }
    missing(&format!("{} (run ./setup.sh)", p.display()));
    None
}

pub fn have_venv() -> bool {
    python().is_some()
}

/// The EfficientNet-Lite0 weights of `./setup.sh` (same rules as [`python`]).
pub fn lite0_weights() -> Option<PathBuf> {
    let p = repo().join("models/efficientnet-lite0.safetensors");
    if p.is_file() {
        return Some(p);
    }
    missing(&format!("{} (run ./setup.sh)", p.display()));
    None
}

pub fn have_weights() -> bool {
    lite0_weights().is_some()
}

/// An executable on PATH (or in /usr/sbin, where Debian puts haproxy): same rules as
/// [`python`] (`.ci/run` installs the packages, so under CI a missing one fails the test).
pub fn binary(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    let found = std::env::split_paths(&path).chain([PathBuf::from("/usr/sbin"), PathBuf::from("/usr/bin")]).map(|d| d.join(name)).find(|p| p.is_file());
    if found.is_none() {
        missing(&format!("the {name} binary (./setup.sh installs it)"));
    }
    found
}

/// Tests skipped for a missing prerequisite: (prerequisite, test name).
static SKIPPED: std::sync::Mutex<Vec<(String, String)>> = std::sync::Mutex::new(Vec::new());

/// A test cannot run without `what`: fail under CI, else record it for the end-of-run summary.
fn missing(what: &str) {
    if std::env::var_os("CI").is_some() {
        panic!("{what} is missing under CI");
    }
    let test = std::thread::current().name().unwrap_or("?").to_string();
    let mut s = SKIPPED.lock().unwrap_or_else(|e| e.into_inner());
    if s.is_empty() {
        // SAFETY: registers a plain extern "C" function with no captured state.
        unsafe {
            libc::atexit(print_skipped);
        }
    }
    s.push((what.to_string(), test));
}

/// At process exit (after libtest's own summary): one line per missing prerequisite, so a run
/// without the set-up cannot pass for a full one. Written straight to fd 1: the test harness's
/// output capture and Rust's stdout handle are gone by then.
extern "C" fn print_skipped() {
    let s = SKIPPED.lock().unwrap_or_else(|e| e.into_inner());
    let mut by_what: std::collections::BTreeMap<&str, Vec<&str>> = Default::default();
    for (what, test) in s.iter() {
        by_what.entry(what).or_default().push(test);
    }
    let mut text = String::new();
    for (what, tests) in by_what {
        let mut tests = tests.clone();
        tests.sort();
        tests.dedup();
        let n = tests.len();
        let plural = if n == 1 { "" } else { "s" };
        text.push_str(&format!("\nSKIPPED: missing {what}; checks skipped in {n} test{plural}: {}\n", tests.join(", ")));
    }
    // SAFETY: writes an initialised buffer of the given length to stdout.
    unsafe {
        libc::write(1, text.as_ptr().cast(), text.len());
    }
}

pub fn small_export(dir: &Path, seed: u64, max_cells: usize, grid: bool) -> ExportOptions {
    ExportOptions {
        out: dir.join("export"),
        seed,
        max_cells,
        no_grid_images: !grid,
        loc_density: 0.5,
        trajectories: 4,
        positions: 10,
        static_maps: dir.join("static-maps"),
        progress: false,
        ..ExportOptions::default()
    }
}

/// One small export of freedoom2 MAP01 (the 60 cells nearest the start), shared by the tests.
pub fn shared() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        // Under target/ (cargo's scratch dir for integration tests), replaced on every run.
        let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("env-shared-export");
        let mut o = small_export(&d, 11, 60, true);
        o.force = true;
        let s = vloc::env::doom::export(&o).expect("small export");
        assert_eq!(s.counts["cells"].as_u64(), Some(60), "{s:?}");
        o.out
    })
}


/// The same 60-cell region with a denser localization database (4 walk images per m2, one of
/// the two measured densities), for the closed-loop navigation tests.
pub fn nav_export() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("nav-dense-export");
        let mut o = small_export(&d, 11, 60, true);
        o.loc_density = 4.0;
        o.force = true;
        vloc::env::doom::export(&o).expect("small dense export");
        o.out
    })
}
