//! Several maps in one service (`vloc serve --maps maps.toml`): each map is a full
//! [`AppState`] (its index and extractor, its graph and planner, its episodes) behind
//! `/maps/{name}/...`; the default map is also served at the root routes, so clients of a
//! single-map service keep working. Maps are loaded at start, in the file's order, each one's
//! resident memory measured as it loads (`/readyz`, `/maps`, the `vloc_map_memory_bytes` gauge).
//!
//! ```toml
//! default = "freedoom2-map01"          # also served at /localize, /plan, /episodes...
//!
//! [[map]]
//! name = "freedoom2-map01"
//! index = "index/freedoom2-map01"      # relative paths: from the file's directory
//! map = "static-maps/freedoom2-map01/map.yaml"   # optional: localization only without
//! ```

use super::{AppState, ServeConfig};
use anyhow::Context;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum MapsFileError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {field}: {message}")]
    Invalid { path: String, field: String, message: String },
}

impl crate::util::Classify for MapsFileError {
    fn is_bad_input(&self) -> bool {
        match self {
            MapsFileError::Io { .. } | MapsFileError::Parse { .. } | MapsFileError::Invalid { .. } => true,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileIn {
    default: Option<String>,
    #[serde(default)]
    map: Vec<MapIn>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapIn {
    name: String,
    index: PathBuf,
    map: Option<PathBuf>,
}

/// One map of a maps file, paths resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct MapSpec {
    pub name: String,
    pub index: PathBuf,
    pub map: Option<PathBuf>,
}

/// A maps file, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct MapsFile {
    pub maps: Vec<MapSpec>,
    /// Index into `maps` of the map served at the root routes.
    pub default: Option<usize>,
}

/// A map name is one path segment of `/maps/{name}/...`.
fn valid_name(n: &str) -> bool {
    !n.is_empty() && n.len() <= 64 && n.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.') && n != "." && n != ".."
}

impl MapsFile {
    pub fn load(path: &Path) -> Result<Self, MapsFileError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| MapsFileError::Io { path: p.clone(), source })?;
        Self::parse(&text, path.parent().unwrap_or(Path::new(".")), &p)
    }

    /// Parse the text of a maps file whose relative paths are relative to `base`.
    pub fn parse(text: &str, base: &Path, shown: &str) -> Result<Self, MapsFileError> {
        let f: FileIn = toml::from_str(text).map_err(|e| MapsFileError::Parse { path: shown.into(), message: e.to_string() })?;
        let invalid = |field: String, message: String| MapsFileError::Invalid { path: shown.into(), field, message };
        if f.map.is_empty() {
            return Err(invalid("map".into(), "no [[map]] table: expected at least one map (name, index, optional map)".into()));
        }
        let mut maps: Vec<MapSpec> = Vec::new();
        for (i, m) in f.map.iter().enumerate() {
            if !valid_name(&m.name) {
                return Err(invalid(format!("map[{i}].name"), format!("{:?}: expected 1-64 letters, digits, '-', '_' or '.' (it is a URL segment)", m.name)));
            }
            if maps.iter().any(|o| o.name == m.name) {
                return Err(invalid(format!("map[{i}].name"), format!("{:?} is named twice", m.name)));
            }
            let resolve = |p: &Path| if p.is_absolute() { p.to_path_buf() } else { base.join(p) };
            maps.push(MapSpec { name: m.name.clone(), index: resolve(&m.index), map: m.map.as_deref().map(resolve) });
        }
        let default = match &f.default {
            None => None,
            Some(d) => Some(
                maps.iter()
                    .position(|m| &m.name == d)
                    .ok_or_else(|| invalid("default".into(), format!("{d:?} names no map (the maps are {})", maps.iter().map(|m| m.name.as_str()).collect::<Vec<_>>().join(", "))))?,
            ),
        };
        Ok(MapsFile { maps, default })
    }
}

/// One loaded map.
pub struct MapEntry {
    pub name: String,
    pub state: Arc<AppState>,
}

/// Every map of the service.
pub struct Maps {
    pub entries: Vec<MapEntry>,
    pub default: Option<usize>,
}

impl Maps {
    /// Load every map of `file` with the settings of `base` (each map its own index, graph and
    /// episode store namespace).
    pub fn load(base: &ServeConfig, file: &MapsFile) -> anyhow::Result<Arc<Self>> {
        let mut entries = Vec::new();
        for m in &file.maps {
            let cfg = ServeConfig { index: m.index.clone(), map: m.map.clone(), name: Some(m.name.clone()), ..base.clone() };
            let state = AppState::load(cfg).with_context(|| format!("map {:?}", m.name))?;
            eprintln!("vloc: map {} loaded ({:.1} MiB resident)", m.name, state.memory_bytes() as f64 / 1048576.0);
            entries.push(MapEntry { name: m.name.clone(), state });
        }
        Ok(Arc::new(Maps { entries, default: file.default }))
    }

    pub fn default_state(&self) -> Option<&Arc<AppState>> {
        self.default.map(|i| &self.entries[i].state)
    }
}
