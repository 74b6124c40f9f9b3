//! `--env` of the comparison runs: what an evaluation needs (a Freedoom export with grid images
//! and an index of its `loc/` images), prepared on first use and reused afterwards.
//!
//! - `doom:WAD:MAP`: with the default export settings the artifacts are the demo's own
//!   (`DATA/<wad>-<map>`, `INDEX/<wad>-<map>`), so `vloc demo` and `vloc eval nav` share one
//!   export; other settings go to `DATA/cache/<wad>-<map>-<key>/` (export, static map and index
//!   together), `key` a hash of the settings.
//! - `grid:DIR`: an existing export; its index is cached beside it (`DIR.index-<model>`) unless
//!   `--index` names one.

use super::EvalError;
use crate::dataset::export::ExportDir;
use crate::pipeline::{ensure_export, ExportRequest, Made};
use std::path::{Path, PathBuf};

/// Where the environment comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum EnvSpec {
    Doom { wad: String, map: String },
    Grid { dir: PathBuf },
}

impl std::str::FromStr for EnvSpec {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        let bad = |m: &str| EvalError::BadEnv(format!("--env '{s}': {m}; expected doom:WAD:MAP (e.g. doom:freedoom2:MAP01) or grid:EXPORT_DIR"));
        match s.split_once(':') {
            Some(("doom", rest)) => {
                let (wad, map) = rest.split_once(':').ok_or_else(|| bad("no map"))?;
                if wad.is_empty() || map.is_empty() || map.contains(':') {
                    return Err(bad("empty WAD or map"));
                }
                Ok(EnvSpec::Doom { wad: wad.to_string(), map: map.to_string() })
            }
            Some(("grid", dir)) if !dir.is_empty() => Ok(EnvSpec::Grid { dir: PathBuf::from(dir) }),
            Some(("grid", _)) => Err(bad("empty directory")),
            _ => Err(bad("unknown kind")),
        }
    }
}

pub use crate::pipeline::ExportSettings;

#[derive(Debug, Clone)]
pub struct PrepareOptions {
    /// Root of exports (`data`).
    pub data_dir: PathBuf,
    /// Root of indexes (`index`).
    pub index_dir: PathBuf,
    /// Root of static maps (`static-maps`) for the default-settings export.
    pub static_maps: PathBuf,
    pub export: ExportSettings,
    /// Feature extractor of the index.
    pub model: String,
    /// Use this index instead of the cached one (it must match the export's loc/ and the model).
    pub index: Option<PathBuf>,
    pub progress: bool,
}

impl Default for PrepareOptions {
    fn default() -> Self {
        PrepareOptions {
            data_dir: crate::pipeline::DATA_DIR.into(),
            index_dir: crate::pipeline::INDEX_DIR.into(),
            static_maps: crate::pipeline::STATIC_MAPS_DIR.into(),
            export: ExportSettings::default(),
            model: crate::features::DEFAULT_MODEL.into(),
            index: None,
            progress: true,
        }
    }
}

/// A prepared environment.
#[derive(Debug, Clone)]
pub struct PreparedEnv {
    pub spec: String,
    pub export_dir: PathBuf,
    /// Where the index of `loc/` is (or will be) and whether the user named it: it is built
    /// on first use by an agent that localizes (`ensure_index`), never for oracle/random runs.
    pub index: Option<(PathBuf, bool)>,
    /// Scene id of the episodes (e.g. `freedoom2-map01`).
    pub scene_id: String,
    /// What was built and what was reused, for the log.
    pub notes: Vec<String>,
}

/// Prepare (or reuse) the export and index of `spec`.
pub fn prepare(spec: &EnvSpec, o: &PrepareOptions) -> Result<PreparedEnv, EvalError> {
    let mut notes = Vec::new();
    let (export_dir, index_dir, spec_s) = match spec {
        EnvSpec::Doom { wad, map } => {
            let name = crate::pipeline::scene_name(wad, map);
            let default_dir = o.data_dir.join(&name);
            let keyed = o.data_dir.join("cache").join(format!("{name}-{}", o.export.key()));
            let usable = |d: &Path| ExportDir::open(d).ok().filter(|e| o.export.matches(e)).is_some();
            let is_default = o.export == ExportSettings::default();
            let (dir, index, maps) = if usable(&keyed) {
                (keyed.clone(), keyed.join("index"), keyed.join("static-maps"))
            } else if is_default && (usable(&default_dir) || !default_dir.exists()) {
                (default_dir.clone(), o.index_dir.join(&name), o.static_maps.clone())
            } else {
                // Other settings, or a default-named export made with other settings: never
                // overwrite it, use the keyed cache directory.
                (keyed.clone(), keyed.join("index"), keyed.join("static-maps"))
            };
            let req = ExportRequest { wad: wad.clone(), map: map.clone(), out: dir.clone(), settings: o.export.clone(), static_maps: maps, force: false, progress: o.progress };
            match ensure_export(&req)?.1 {
                Made::Reused => notes.push(format!("reusing the export {}", dir.display())),
                Made::Built { seconds } => notes.push(format!("exported {wad} {map} into {} in {seconds:.0} s", dir.display())),
            }
            (dir, index, format!("doom:{wad}:{map}"))
        }
        EnvSpec::Grid { dir } => {
            let model = o.model.replace(['/', '\\'], "_");
            let mut cached = dir.clone().into_os_string();
            cached.push(format!(".index-{model}"));
            (dir.clone(), PathBuf::from(cached), format!("grid:{}", dir.display()))
        }
    };
    let export = ExportDir::open(&export_dir).map_err(|e| EvalError::BadEnv(format!("{spec_s}: {e}")))?;
    if !export.has_grid_images() {
        return Err(EvalError::BadEnv(format!(
            "{spec_s}: {} has no grid-state images (exported with --no-grid-images); the grid protocols need them",
            export_dir.display()
        )));
    }
    let index = Some(match &o.index {
        Some(p) => (p.clone(), true),
        None => (index_dir, false),
    });
    let scene_id = export.meta.static_map.clone();
    Ok(PreparedEnv { spec: spec_s, export_dir, index, scene_id, notes })
}

/// The index of this export's `loc/` at `dir`, reused or built (see [`crate::pipeline::ensure_index`]).
pub fn ensure_index(export: &ExportDir, dir: &Path, model: &str, user: bool, progress: bool, notes: &mut Vec<String>) -> Result<(), EvalError> {
    let set = export.loc_set().map_err(|e| EvalError::BadEnv(format!("{}: {e}", export.root.display())))?;
    ensure_index_of(&set, dir, model, user, progress, notes)
}

/// `ensure_index` for any posed-image set (e.g. the export's offline database).
pub fn ensure_index_of(set: &crate::dataset::PosedImageSet, dir: &Path, model: &str, user: bool, progress: bool, notes: &mut Vec<String>) -> Result<(), EvalError> {
    notes.push(crate::pipeline::ensure_index(set, dir, model, user, false, progress)?.2);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_specs_parse_or_say_what_is_expected() {
        assert_eq!(
            "doom:freedoom2:MAP01".parse::<EnvSpec>().unwrap(),
            EnvSpec::Doom { wad: "freedoom2".into(), map: "MAP01".into() }
        );
        assert_eq!("grid:data/x".parse::<EnvSpec>().unwrap(), EnvSpec::Grid { dir: "data/x".into() });
        for bad in ["doom:freedoom2", "foo:bar", "grid:", "doom::MAP01", "data/x"] {
            let e = bad.parse::<EnvSpec>().unwrap_err().to_string();
            assert!(e.contains("expected doom:WAD:MAP"), "{bad}: {e}");
        }
    }
}
