//! Shared fixtures of the integration tests: the Python venv check and one small Freedoom
//! export (freedoom2 MAP01, the 60 cells nearest the start) built once per test run.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use vloc::env::ExportOptions;

pub fn have_venv() -> bool {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    if p.exists() || std::env::var_os("VLOC_PYTHON").is_some() {
        return true;
    }
    if std::env::var_os("CI").is_some() {
        panic!("{} is missing under CI: python3 -m venv .venv && .venv/bin/pip install -r envs/doom/requirements.txt", p.display());
    }
    eprintln!("note: skipping a Freedoom test: {} is missing (run ./setup.sh)", p.display());
    false
}

/// The EfficientNet-Lite0 weights of `./setup.sh` are present (a hard failure under CI).
pub fn have_weights() -> bool {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/efficientnet-lite0.safetensors");
    if p.exists() {
        return true;
    }
    if std::env::var_os("CI").is_some() {
        panic!("{} is missing under CI: run ./setup.sh", p.display());
    }
    eprintln!("note: skipping: {} missing (run ./setup.sh)", p.display());
    false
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
