//! Readers for the Freedoom export directory (`vloc doom export`, format `vloc-doom-export/1`).
//!
//! `DIR/meta.json`, `states.csv` (`state,col,row,heading,x,y,z,yaw_deg`), `transitions.csv`
//! (`state,forward,backward,turn_left,turn_right`, next state or -1), the posed-image sets `grid/`
//! (optional), `loc/`, `offline/positions/`, and `offline/trajectories.csv`. Every file is
//! validated on reading; errors name the file, line and field.

use crate::dataset::{DatasetError, PosedImageSet};
use crate::geometry::{Action, Cell, GridFrame, Pose};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "vloc-doom-export/1";
pub const STATES_HEADER: [&str; 8] = ["state", "col", "row", "heading", "x", "y", "z", "yaw_deg"];
pub const TRANSITIONS_HEADER: [&str; 5] = ["state", "forward", "backward", "turn_left", "turn_right"];
pub const TRAJECTORIES_HEADER: [&str; 9] =
    ["trajectory", "step", "image", "x", "y", "z", "yaw_deg", "state", "action"];

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Meta { path: String, message: String },
    #[error("{path}: header is '{found}', expected '{expected}'")]
    Header { path: String, found: String, expected: String },
    #[error("{path}:{line}: field '{field}' = '{value}': expected {expected}")]
    Field {
        path: String,
        line: u64,
        field: String,
        value: String,
        expected: String,
    },
    #[error("{path}:{line}: {message}")]
    Row { path: String, line: u64, message: String },
    #[error("{path}: {message}")]
    Missing { path: String, message: String },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

impl crate::util::Classify for ExportError {
    /// An export directory is the caller's input, also when a file of it cannot be read.
    fn is_bad_input(&self) -> bool {
        match self {
            ExportError::Io { .. } | ExportError::Meta { .. } | ExportError::Header { .. } | ExportError::Field { .. } | ExportError::Row { .. } | ExportError::Missing { .. } => true,
            ExportError::Dataset(e) => crate::util::Classify::is_bad_input(e),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GridMeta {
    pub origin_x: f64,
    pub origin_y: f64,
    pub resolution: f64,
    pub cols: i64,
    pub rows: i64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Counts {
    pub cells: usize,
    pub states: usize,
    pub edges: usize,
    pub loc_images: usize,
    pub grid_images: usize,
    pub trajectories: usize,
    pub positions: usize,
}

/// `meta.json`. Unknown keys (per-stage timings, options, image description) are kept in `extra`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExportMeta {
    pub format: String,
    pub wad: String,
    pub map: String,
    pub cell_m: f64,
    pub seed: u64,
    pub static_map: String,
    pub units: String,
    pub grid: GridMeta,
    pub headings: u32,
    pub counts: Counts,
    pub walkable_area_m2: f64,
    #[serde(default)]
    pub seconds: serde_json::Map<String, serde_json::Value>,
    #[serde(default)]
    pub options: serde_json::Map<String, serde_json::Value>,
    pub vizdoom_version: String,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl ExportMeta {
    pub fn frame(&self) -> GridFrame {
        GridFrame::new(self.grid.origin_x, self.grid.origin_y, self.grid.resolution)
    }
}

/// One grid state: a cell and a heading k (yaw = 360/headings * k degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridState {
    pub id: usize,
    pub cell: Cell,
    pub heading: u32,
    /// Cell centre, floor height at the centre, yaw of the heading.
    pub pose: Pose,
}

/// One row of `offline/trajectories.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryStep {
    pub step: usize,
    /// Path relative to `DIR/offline/`.
    pub image: String,
    pub pose: Pose,
    pub state: usize,
    /// The action taken at this step; `None` on the last row (the goal).
    pub action: Option<Action>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub id: usize,
    pub steps: Vec<TrajectoryStep>,
}

impl Trajectory {
    pub fn goal(&self) -> &TrajectoryStep {
        self.steps.last().expect("trajectories have at least one step")
    }
}

/// An opened, validated export directory.
#[derive(Debug, Clone)]
pub struct ExportDir {
    pub root: PathBuf,
    pub meta: ExportMeta,
    pub states: Vec<GridState>,
    /// `transitions[state][Action::index()]` = next state id, or -1 (blocked: the agent stays).
    pub transitions: Vec<[i64; 4]>,
    by_cell: HashMap<(Cell, u32), usize>,
}

fn io_err(path: &Path, source: std::io::Error) -> ExportError {
    ExportError::Io { path: path.display().to_string(), source }
}

fn reader(path: &Path, header: &[&str], exact: bool) -> Result<(csv::Reader<std::fs::File>, Vec<usize>), ExportError> {
    let f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let mut rdr = csv::ReaderBuilder::new().has_headers(true).flexible(false).from_reader(f);
    let found: Vec<String> = rdr
        .headers()
        .map_err(|e| ExportError::Row { path: path.display().to_string(), line: 1, message: e.to_string() })?
        .iter()
        .map(|h| h.trim().to_string())
        .collect();
    let bad = || ExportError::Header {
        path: path.display().to_string(),
        found: found.join(","),
        expected: header.join(","),
    };
    if exact && found != header {
        return Err(bad());
    }
    let idx = header
        .iter()
        .map(|h| found.iter().position(|f| f == h).ok_or_else(bad))
        .collect::<Result<Vec<_>, _>>()?;
    Ok((rdr, idx))
}

struct Row<'a> {
    path: &'a Path,
    line: u64,
    rec: csv::StringRecord,
}

impl Row<'_> {
    fn field_err(&self, field: &str, value: &str, expected: &str) -> ExportError {
        ExportError::Field {
            path: self.path.display().to_string(),
            line: self.line,
            field: field.to_string(),
            value: value.to_string(),
            expected: expected.to_string(),
        }
    }
    fn str(&self, i: usize) -> &str {
        self.rec[i].trim()
    }
    fn int(&self, i: usize, field: &str) -> Result<i64, ExportError> {
        self.str(i).parse().map_err(|_| self.field_err(field, self.str(i), "an integer"))
    }
    fn f64(&self, i: usize, field: &str) -> Result<f64, ExportError> {
        let v: f64 = self.str(i).parse().map_err(|_| self.field_err(field, self.str(i), "a decimal number"))?;
        if !v.is_finite() {
            return Err(self.field_err(field, self.str(i), "a finite number (no NaN or infinity)"));
        }
        Ok(v)
    }
}

fn rows<'a, 'r>(
    path: &'a Path,
    rdr: &'r mut csv::Reader<std::fs::File>,
) -> impl Iterator<Item = Result<Row<'a>, ExportError>> + use<'a, 'r> {
    rdr.records().map(move |r| {
        let rec = r.map_err(|e| {
            let line = e.position().map(|p| p.line()).unwrap_or(0);
            let message = match e.kind() {
                csv::ErrorKind::UnequalLengths { expected_len, len, .. } => {
                    format!("row has {len} fields, the header has {expected_len}")
                }
                _ => e.to_string(),
            };
            ExportError::Row { path: path.display().to_string(), line, message }
        })?;
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        Ok(Row { path, line, rec })
    })
}

impl ExportDir {
    /// Open and validate `meta.json`, `states.csv` and `transitions.csv` (the image sets are
    /// read on demand by the accessors).
    pub fn open(dir: &Path) -> Result<Self, ExportError> {
        let meta_path = dir.join("meta.json");
        let text = std::fs::read_to_string(&meta_path).map_err(|e| io_err(&meta_path, e))?;
        let mp = meta_path.display().to_string();
        let meta: ExportMeta = serde_json::from_str(&text)
            .map_err(|e| ExportError::Meta { path: mp.clone(), message: e.to_string() })?;
        if meta.format != FORMAT {
            return Err(ExportError::Meta {
                path: mp,
                message: format!("format '{}', expected '{FORMAT}'", meta.format),
            });
        }
        let g = &meta.grid;
        if !(g.resolution.is_finite() && g.resolution > 0.0 && g.origin_x.is_finite() && g.origin_y.is_finite())
            || g.cols <= 0
            || g.rows <= 0
        {
            return Err(ExportError::Meta {
                path: mp,
                message: format!("grid {g:?}: expected finite origin, resolution > 0, cols and rows > 0"),
            });
        }
        if meta.headings == 0 || 360 % meta.headings != 0 {
            return Err(ExportError::Meta {
                path: mp,
                message: format!("headings = {}: expected a divisor of 360 (4)", meta.headings),
            });
        }
        let frame = meta.frame();
        let n_head = meta.headings;

        // states.csv
        let sp = dir.join("states.csv");
        let (mut rdr, ix) = reader(&sp, &STATES_HEADER, true)?;
        let mut states = Vec::new();
        let mut by_cell = HashMap::new();
        for row in rows(&sp, &mut rdr) {
            let row = row?;
            let id = row.int(ix[0], "state")?;
            if id != states.len() as i64 {
                return Err(row.field_err("state", row.str(ix[0]), &format!("{} (ids are contiguous from 0)", states.len())));
            }
            let col = row.int(ix[1], "col")?;
            let r = row.int(ix[2], "row")?;
            if !(0..g.cols).contains(&col) {
                return Err(row.field_err("col", row.str(ix[1]), &format!("0..{} (meta grid.cols)", g.cols)));
            }
            if !(0..g.rows).contains(&r) {
                return Err(row.field_err("row", row.str(ix[2]), &format!("0..{} (meta grid.rows)", g.rows)));
            }
            let heading = row.int(ix[3], "heading")?;
            if !(0..n_head as i64).contains(&heading) {
                return Err(row.field_err("heading", row.str(ix[3]), &format!("0..{}", n_head - 1)));
            }
            let (x, y, z, yaw) = (row.f64(ix[4], "x")?, row.f64(ix[5], "y")?, row.f64(ix[6], "z")?, row.f64(ix[7], "yaw_deg")?);
            let cell = Cell { col, row: r };
            if frame.world_to_cell(x, y) != cell {
                return Err(row.field_err("x", row.str(ix[4]), &format!("a position inside cell ({col}, {r})")));
            }
            let want_yaw = 360.0 / n_head as f64 * heading as f64;
            if crate::geometry::wrap_degrees(yaw - want_yaw).abs() > 1e-6 {
                return Err(row.field_err("yaw_deg", row.str(ix[7]), &format!("{want_yaw} (heading {heading})")));
            }
            let heading = heading as u32;
            if by_cell.insert((cell, heading), states.len()).is_some() {
                return Err(ExportError::Row {
                    path: sp.display().to_string(),
                    line: row.line,
                    message: format!("duplicate state for cell ({col}, {r}) heading {heading}"),
                });
            }
            states.push(GridState { id: states.len(), cell, heading, pose: Pose::from_degrees(x, y, z, yaw) });
        }
        if states.is_empty() {
            return Err(ExportError::Missing { path: sp.display().to_string(), message: "no states".into() });
        }

        // transitions.csv
        let tp = dir.join("transitions.csv");
        let (mut rdr, ix) = reader(&tp, &TRANSITIONS_HEADER, true)?;
        let mut transitions = Vec::with_capacity(states.len());
        let n = states.len() as i64;
        for row in rows(&tp, &mut rdr) {
            let row = row?;
            let id = row.int(ix[0], "state")?;
            if id != transitions.len() as i64 {
                return Err(row.field_err("state", row.str(ix[0]), &format!("{} (one row per state, in order)", transitions.len())));
            }
            let mut t = [0i64; 4];
            for (k, name) in TRANSITIONS_HEADER[1..].iter().enumerate() {
                let v = row.int(ix[k + 1], name)?;
                if v < -1 || v >= n {
                    return Err(row.field_err(name, row.str(ix[k + 1]), &format!("-1 or a state id in 0..{}", n - 1)));
                }
                t[k] = v;
            }
            transitions.push(t);
        }
        if transitions.len() != states.len() {
            return Err(ExportError::Missing {
                path: tp.display().to_string(),
                message: format!("{} rows for {} states", transitions.len(), states.len()),
            });
        }
        let export = Self { root: dir.to_path_buf(), meta, states, transitions, by_cell };
        // Exports written before the camera file existed get it on their first opening; a
        // read-only copy still opens (the refine estimator then names the missing file).
        if let Err(e) = export.write_loc_camera() {
            tracing::warn!("{e}");
        }
        Ok(export)
    }

    /// The localization database's camera file (`loc/camera.json`, the RGB-D set's own
    /// description of its images and depth), derived from `meta.json`'s `image` section
    /// (`width`, `height`, `hfov_deg`; depth in millimetres) and written atomically when
    /// `loc/poses.csv` has a depth column and the file is absent or different.
    pub fn write_loc_camera(&self) -> Result<(), ExportError> {
        let loc = self.root.join("loc");
        let poses = loc.join(crate::dataset::POSES_FILE);
        let Ok(header) = std::fs::read_to_string(&poses).map(|t| t.lines().next().unwrap_or("").to_string()) else {
            return Ok(());
        };
        if !header.split(',').any(|h| h.trim() == "depth") {
            return Ok(());
        }
        let mp = self.root.join("meta.json").display().to_string();
        let im = self.meta.extra.get("image").ok_or_else(|| ExportError::Meta { path: mp.clone(), message: "no 'image' section (width, height, hfov_deg) for loc/camera.json".into() })?;
        let num = |k: &str| im.get(k).and_then(|v| v.as_f64()).ok_or_else(|| ExportError::Meta { path: mp.clone(), message: format!("image.{k}: expected a number") });
        let (w, h, hfov) = (num("width")?, num("height")?, num("hfov_deg")?);
        if !(w >= 2.0 && h >= 2.0 && w <= 65_535.0 && h <= 65_535.0 && hfov > 1.0 && hfov < 179.0) {
            return Err(ExportError::Meta { path: mp, message: format!("image {w}x{h}, hfov_deg {hfov}: expected 2..65535 px and (1, 179) deg") });
        }
        // The sidecar's depth PNGs are in millimetres (meta.json image.depth.format).
        let cam = crate::dataset::camera::Camera::from_hfov(w as u32, h as u32, hfov, 0.001);
        let path = loc.join(crate::dataset::camera::CAMERA_FILE);
        if crate::dataset::camera::Camera::load(&path).ok().as_ref() == Some(&cam) {
            return Ok(());
        }
        Ok(cam.write(&loc)?)
    }

    pub fn frame(&self) -> GridFrame {
        self.meta.frame()
    }

    /// The state at a cell and heading, if exported.
    pub fn state_at(&self, cell: Cell, heading: u32) -> Option<usize> {
        self.by_cell.get(&(cell, heading)).copied()
    }

    /// The state whose cell contains the pose and whose heading is nearest its yaw.
    pub fn state_of_pose(&self, pose: &Pose) -> Option<usize> {
        let cell = self.frame().world_to_cell(pose.x, pose.y);
        self.state_at(cell, crate::geometry::yaw_to_heading(pose.yaw, self.meta.headings))
    }

    /// Next state for an action (`None` = blocked).
    pub fn next(&self, state: usize, action: Action) -> Option<usize> {
        let v = self.transitions[state][action.index()];
        (v >= 0).then_some(v as usize)
    }

    pub fn loc_set(&self) -> Result<PosedImageSet, ExportError> {
        Ok(PosedImageSet::load(&self.root.join("loc"))?)
    }

    pub fn has_grid_images(&self) -> bool {
        self.root.join("grid").join(crate::dataset::POSES_FILE).is_file()
    }

    /// The grid-state images (absent when exported with `--no-grid-images`).
    pub fn grid_set(&self) -> Result<PosedImageSet, ExportError> {
        if !self.has_grid_images() {
            return Err(ExportError::Missing {
                path: self.root.join("grid").display().to_string(),
                message: "no grid-state images (exported with --no-grid-images)".into(),
            });
        }
        Ok(PosedImageSet::load(&self.root.join("grid"))?)
    }

    /// `image` path (relative to `grid/`) of every state, from `grid/poses.csv`'s `state` column.
    pub fn grid_images(&self) -> Result<Vec<String>, ExportError> {
        let gp = self.root.join("grid").join(crate::dataset::POSES_FILE);
        if !gp.is_file() {
            return Err(ExportError::Missing {
                path: gp.display().to_string(),
                message: "no grid-state images (exported with --no-grid-images)".into(),
            });
        }
        let (mut rdr, ix) = reader(&gp, &["image", "state"], false)?;
        let mut out = vec![None; self.states.len()];
        for row in rows(&gp, &mut rdr) {
            let row = row?;
            let s = row.int(ix[1], "state")?;
            if !(0..self.states.len() as i64).contains(&s) {
                return Err(row.field_err("state", row.str(ix[1]), &format!("a state id in 0..{}", self.states.len() - 1)));
            }
            out[s as usize] = Some(row.str(ix[0]).to_string());
        }
        out.into_iter()
            .enumerate()
            .map(|(s, im)| {
                im.ok_or_else(|| ExportError::Missing { path: gp.display().to_string(), message: format!("no image for state {s}") })
            })
            .collect()
    }

    pub fn positions_set(&self) -> Result<PosedImageSet, ExportError> {
        Ok(PosedImageSet::load(&self.root.join("offline").join("positions"))?)
    }

    /// IG-Net's training data as one posed-image set rooted at `offline/`: the position samples
    /// (`positions/...`) and every trajectory frame, with their poses. It is written once as
    /// `offline/poses.csv` (rewritten, atomically, only when its content would change), so that
    /// an index of it records the database it was built from like any other set. The LB agents
    /// given only IG-Net's data localize against it.
    pub fn offline_database(&self) -> Result<PosedImageSet, ExportError> {
        let root = self.root.join("offline");
        let mut csv = String::from("image,x,y,z,yaw_deg\n");
        let row = |csv: &mut String, image: &str, p: &Pose| {
            csv.push_str(&format!("{image},{},{},{},{}\n", p.x, p.y, p.z, p.yaw_deg()));
        };
        for e in &self.positions_set()?.entries {
            row(&mut csv, &format!("positions/{}", e.image), &e.pose);
        }
        for t in self.trajectories()? {
            for st in &t.steps {
                row(&mut csv, &st.image, &st.pose);
            }
        }
        let path = root.join(crate::dataset::POSES_FILE);
        if std::fs::read(&path).ok().as_deref() != Some(csv.as_bytes()) {
            crate::util::write_atomic(&path, csv.as_bytes()).map_err(|e| ExportError::Io { path: path.display().to_string(), source: e })?;
        }
        Ok(PosedImageSet::load(&root)?)
    }

    /// `offline/trajectories.csv`, grouped and validated: steps contiguous from 0, states known,
    /// every row but the last of a trajectory has an action and the last has none.
    pub fn trajectories(&self) -> Result<Vec<Trajectory>, ExportError> {
        let tp = self.root.join("offline").join("trajectories.csv");
        let (mut rdr, ix) = reader(&tp, &TRAJECTORIES_HEADER, false)?;
        let mut out: Vec<Trajectory> = Vec::new();
        let mut last_line = 0;
        for row in rows(&tp, &mut rdr) {
            let row = row?;
            let t = row.int(ix[0], "trajectory")?;
            let step = row.int(ix[1], "step")?;
            let image = row.str(ix[2]).to_string();
            if image.is_empty() || Path::new(&image).is_absolute() || image.split(['/', '\\']).any(|c| c == "..") {
                return Err(row.field_err("image", &image, "a path relative to offline/, inside it"));
            }
            let pose = Pose::from_degrees(row.f64(ix[3], "x")?, row.f64(ix[4], "y")?, row.f64(ix[5], "z")?, row.f64(ix[6], "yaw_deg")?);
            let state = row.int(ix[7], "state")?;
            if !(0..self.states.len() as i64).contains(&state) {
                return Err(row.field_err("state", row.str(ix[7]), &format!("a state id in 0..{}", self.states.len() - 1)));
            }
            let a = row.str(ix[8]);
            let action = if a.is_empty() {
                None
            } else {
                Some(a.parse::<Action>().map_err(|_| row.field_err("action", a, "forward, turn_left, turn_right or empty"))?)
            };
            match out.last_mut() {
                Some(tr) if tr.id as i64 == t => {
                    if step != tr.steps.len() as i64 {
                        return Err(row.field_err("step", row.str(ix[1]), &format!("{}", tr.steps.len())));
                    }
                    if tr.steps.last().is_some_and(|s| s.action.is_none()) {
                        return Err(row.field_err("action", "", "an action on every row but a trajectory's last"));
                    }
                }
                _ => {
                    if let Some(prev) = out.last() {
                        if prev.goal().action.is_some() {
                            return Err(ExportError::Row {
                                path: tp.display().to_string(),
                                line: last_line,
                                message: format!("trajectory {}'s last row has an action: the goal row's action must be empty", prev.id),
                            });
                        }
                    }
                    if t != out.len() as i64 {
                        return Err(row.field_err("trajectory", row.str(ix[0]), &format!("{} (ids contiguous from 0)", out.len())));
                    }
                    if step != 0 {
                        return Err(row.field_err("step", row.str(ix[1]), "0 (a trajectory starts at step 0)"));
                    }
                    out.push(Trajectory { id: t as usize, steps: Vec::new() });
                }
            }
            out.last_mut().expect("pushed").steps.push(TrajectoryStep { step: step as usize, image, pose, state: state as usize, action });
            last_line = row.line;
        }
        if let Some(prev) = out.last() {
            if prev.goal().action.is_some() {
                return Err(ExportError::Row {
                    path: tp.display().to_string(),
                    line: last_line,
                    message: format!("trajectory {}'s last row has an action: the goal row's action must be empty", prev.id),
                });
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A hand-made 2-cell export (cells (0,0) and (1,0), 4 headings each, east-west edges).
    pub(crate) fn write_tiny(dir: &Path) {
        let meta = serde_json::json!({
            "format": FORMAT, "wad": "freedoom2", "map": "MAP01", "cell_m": 1.0, "seed": 1,
            "static_map": "tiny", "units": "1 m = 32 map units",
            "grid": {"origin_x": 0.0, "origin_y": 0.0, "resolution": 1.0, "cols": 2, "rows": 1},
            "headings": 4,
            "counts": {"cells": 2, "states": 8, "edges": 2, "loc_images": 1, "grid_images": 8, "trajectories": 1, "positions": 1},
            "walkable_area_m2": 2.0, "seconds": {"total": 0.1}, "options": {"monsters": false}, "vizdoom_version": "1.3.2"
        });
        std::fs::write(dir.join("meta.json"), serde_json::to_string_pretty(&meta).unwrap()).unwrap();
        let mut s = String::from("state,col,row,heading,x,y,z,yaw_deg\n");
        let mut t = String::from("state,forward,backward,turn_left,turn_right\n");
        for c in 0..2 {
            for h in 0..4 {
                let id = c * 4 + h;
                s += &format!("{id},{c},0,{h},{}.5,0.5,0,{}\n", c, 90 * h);
                // Heading 0 (east) from cell 0 goes to cell 1; heading 2 (west) from cell 1 back.
                let fwd = match (c, h) { (0, 0) => 4, (1, 2) => 2, _ => -1 };
                let bwd = match (c, h) { (1, 0) => 0, (0, 2) => 6, _ => -1 };
                t += &format!("{id},{fwd},{bwd},{},{}\n", c * 4 + (h + 1) % 4, c * 4 + (h + 3) % 4);
            }
        }
        std::fs::write(dir.join("states.csv"), s).unwrap();
        std::fs::write(dir.join("transitions.csv"), t).unwrap();
        std::fs::create_dir_all(dir.join("grid")).unwrap();
        let mut g = String::from("image,x,y,z,yaw_deg,state\n");
        for id in 0..8 {
            let img = image::RgbImage::from_pixel(4, 4, image::Rgb([id as u8 * 30, 0, 0]));
            img.save(dir.join("grid").join(format!("{id}.png"))).unwrap();
            g += &format!("{id}.png,{}.5,0.5,0,{},{id}\n", id / 4, 90 * (id % 4));
        }
        std::fs::write(dir.join("grid/poses.csv"), g).unwrap();
        std::fs::create_dir_all(dir.join("offline/positions")).unwrap();
        std::fs::create_dir_all(dir.join("loc")).unwrap();
        std::fs::write(dir.join("loc/poses.csv"), "image,x,y,z,yaw_deg\na.jpg,0.3,0.4,0,12.5\n").unwrap();
        std::fs::write(dir.join("offline/positions/poses.csv"), "image,x,y,z,yaw_deg\na.jpg,1.3,0.4,0,-12.5\n").unwrap();
        std::fs::write(
            dir.join("offline/trajectories.csv"),
            "trajectory,step,image,x,y,z,yaw_deg,state,action\n0,0,traj/0000/0000.jpg,0.5,0.5,0,0,0,forward\n0,1,traj/0000/0001.jpg,1.5,0.5,0,0,4,\n",
        )
        .unwrap();
    }

    #[test]
    fn opens_a_valid_export() {
        let d = tempfile::tempdir().unwrap();
        write_tiny(d.path());
        let e = ExportDir::open(d.path()).unwrap();
        assert_eq!(e.states.len(), 8);
        assert_eq!(e.next(0, Action::Forward), Some(4));
        assert_eq!(e.next(0, Action::Backward), None);
        assert_eq!(e.next(6, Action::Forward), Some(2));
        assert_eq!(e.state_at(Cell { col: 1, row: 0 }, 2), Some(6));
        assert_eq!(e.state_of_pose(&Pose::from_degrees(1.2, 0.9, 0.0, 185.0)), Some(6));
        assert_eq!(e.grid_images().unwrap()[5], "5.png");
        assert_eq!(e.grid_set().unwrap().entries.len(), 8);
        let tr = e.trajectories().unwrap();
        assert_eq!(tr.len(), 1);
        assert_eq!(tr[0].steps[0].action, Some(Action::Forward));
        assert_eq!(tr[0].goal().state, 4);
        assert_eq!(e.loc_set().unwrap().entries.len(), 1);
        assert_eq!(e.positions_set().unwrap().entries.len(), 1);
        assert_eq!(e.meta.counts.states, 8);
    }

    fn err_after(edit: impl Fn(&Path)) -> String {
        let d = tempfile::tempdir().unwrap();
        write_tiny(d.path());
        edit(d.path());
        match ExportDir::open(d.path()) {
            Ok(e) => match e.trajectories() {
                Ok(_) => panic!("expected an error"),
                Err(x) => x.to_string(),
            },
            Err(x) => x.to_string(),
        }
    }

    fn replace(p: &Path, from: &str, to: &str) {
        let s = std::fs::read_to_string(p).unwrap();
        assert!(s.contains(from), "{from} not in {}", p.display());
        std::fs::write(p, s.replacen(from, to, 1)).unwrap();
    }

    #[test]
    fn validation_errors_name_file_line_and_field() {
        let e = err_after(|d| replace(&d.join("states.csv"), "4,1,0,0,1.5", "4,1,0,0,NaN"));
        assert!(e.contains("states.csv:6") && e.contains("'x'") && e.contains("finite"), "{e}");
        let e = err_after(|d| replace(&d.join("states.csv"), "2,0,0,2,0.5,0.5,0,180", "2,0,0,2,0.5,0.5,0,90"));
        assert!(e.contains("states.csv:4") && e.contains("yaw_deg"), "{e}");
        let e = err_after(|d| replace(&d.join("states.csv"), "5,1,0,1,1.5", "5,1,0,1,0.5"));
        assert!(e.contains("states.csv:7") && e.contains("inside cell (1, 0)"), "{e}");
        let e = err_after(|d| replace(&d.join("states.csv"), "3,0,0,3", "7,0,0,3"));
        assert!(e.contains("states.csv:5") && e.contains("contiguous"), "{e}");
        let e = err_after(|d| replace(&d.join("transitions.csv"), "0,4,-1", "0,9,-1"));
        assert!(e.contains("transitions.csv:2") && e.contains("'forward'") && e.contains("'9'"), "{e}");
        let e = err_after(|d| replace(&d.join("transitions.csv"), "1,-1,-1,2,0\n", "1,-1,-1,2\n"));
        assert!(e.contains("transitions.csv:3") && e.contains("4 fields"), "{e}");
        let e = err_after(|d| replace(&d.join("transitions.csv"), "state,forward", "state,fwd"));
        assert!(e.contains("header") && e.contains("state,forward,backward"), "{e}");
        let e = err_after(|d| replace(&d.join("meta.json"), FORMAT, "other/9"));
        assert!(e.contains("meta.json") && e.contains("other/9"), "{e}");
        let e = err_after(|d| replace(&d.join("meta.json"), "\"headings\"", "\"headingz\""));
        assert!(e.contains("meta.json") && e.contains("headings"), "{e}");
        let e = err_after(|d| replace(&d.join("offline/trajectories.csv"), "0,forward", "0,jump"));
        assert!(e.contains("trajectories.csv:2") && e.contains("'action'") && e.contains("jump"), "{e}");
        let e = err_after(|d| replace(&d.join("offline/trajectories.csv"), "0,4,\n", "0,4,forward\n"));
        assert!(e.contains("trajectories.csv:3") && e.contains("goal"), "{e}");
        let e = err_after(|d| replace(&d.join("offline/trajectories.csv"), "0,1,traj", "0,2,traj"));
        assert!(e.contains("trajectories.csv:3") && e.contains("'step'"), "{e}");
        let e = err_after(|d| std::fs::remove_file(d.join("transitions.csv")).unwrap());
        assert!(e.contains("transitions.csv"), "{e}");
    }
}
