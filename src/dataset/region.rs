//! A region of an export as an export of its own: the grid states of about N states around a
//! point, the transitions leaving the region closed (a wall, as at the edge of the rooms of
//! Rosano et al.'s environments), the grid images linked from the parent. Every command that
//! reads an export (training, `vloc eval nav --env grid:DIR`, the oracle) then works on the region
//! unchanged.
//!
//! Selection: breadth-first over cells from the cell of the state nearest the point, a cell's
//! neighbours being the cells its states' moves reach, whole cells (all headings) at a time
//! until at least N states; then only the states that can both reach and be reached from the
//! seed state inside the region (a strongly connected environment: every start can reach every
//! target, which the RL training's random starts need).

use super::export::{ExportDir, ExportError, STATES_HEADER, TRANSITIONS_HEADER};
use crate::geometry::Cell;
use std::collections::{HashMap, HashSet, VecDeque};
use std::path::Path;

/// The chosen region: the parent's state ids, ascending (their order in the region export).
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    pub states: Vec<usize>,
    pub seed_state: usize,
    pub cells: usize,
}

fn closure(next: &dyn Fn(usize) -> Vec<usize>, from: usize, inside: &HashSet<usize>) -> HashSet<usize> {
    let mut seen = HashSet::from([from]);
    let mut q = VecDeque::from([from]);
    while let Some(u) = q.pop_front() {
        for v in next(u) {
            if inside.contains(&v) && seen.insert(v) {
                q.push_back(v);
            }
        }
    }
    seen
}

/// Select about `want` states around `(x, y)` (module doc).
pub fn select(e: &ExportDir, x: f64, y: f64, want: usize) -> Result<Region, ExportError> {
    let bad = |m: String| ExportError::Missing { path: e.root.display().to_string(), message: m };
    if want == 0 {
        return Err(bad("region of 0 states: expected at least 1".into()));
    }
    let seed = (0..e.states.len())
        .min_by(|&a, &b| {
            let d = |s: usize| (e.states[s].pose.x - x).hypot(e.states[s].pose.y - y);
            d(a).total_cmp(&d(b)).then(a.cmp(&b))
        })
        .ok_or_else(|| bad("no states".into()))?;
    let mut by_cell: HashMap<Cell, Vec<usize>> = HashMap::new();
    for s in &e.states {
        by_cell.entry(s.cell).or_default().push(s.id);
    }
    let next = |s: usize| -> Vec<usize> { e.transitions[s].iter().filter(|&&v| v >= 0).map(|&v| v as usize).collect() };
    let mut picked: HashSet<usize> = HashSet::new();
    let mut seen_cells = HashSet::from([e.states[seed].cell]);
    let mut q = VecDeque::from([e.states[seed].cell]);
    while let Some(c) = q.pop_front() {
        if picked.len() >= want {
            break;
        }
        for &s in &by_cell[&c] {
            picked.insert(s);
            for v in next(s) {
                let vc = e.states[v].cell;
                if seen_cells.insert(vc) {
                    q.push_back(vc);
                }
            }
        }
    }
    let fwd = closure(&next, seed, &picked);
    let mut rev: HashMap<usize, Vec<usize>> = HashMap::new();
    for &s in &picked {
        for v in next(s) {
            rev.entry(v).or_default().push(s);
        }
    }
    let back = closure(&|s| rev.get(&s).cloned().unwrap_or_default(), seed, &picked);
    let mut states: Vec<usize> = fwd.intersection(&back).copied().collect();
    states.sort_unstable();
    let cells = states.iter().map(|&s| e.states[s].cell).collect::<HashSet<_>>().len();
    Ok(Region { states, seed_state: seed, cells })
}

fn io(path: &Path, source: std::io::Error) -> ExportError {
    ExportError::Io { path: path.display().to_string(), source }
}

/// Write the region as an export in `out` (which must not exist): `meta.json` (the parent's,
/// counts updated, a `region` entry naming the parent), `states.csv`, `transitions.csv` (moves
/// leaving the region -> -1), `grid/` (poses + links to the parent's images), and links to the
/// parent's `static-map/` and `loc/` (the LB agents' map and database).
pub fn write(e: &ExportDir, r: &Region, center: (f64, f64), out: &Path) -> Result<(), ExportError> {
    if out.exists() {
        return Err(ExportError::Missing { path: out.display().to_string(), message: "exists already: choose a new directory for the region".into() });
    }
    let images = e.grid_images()?;
    let parent = std::fs::canonicalize(&e.root).map_err(|x| io(&e.root, x))?;
    let tmp = out.with_extension("partial");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(tmp.join("grid")).map_err(|x| io(&tmp, x))?;
    let new_id: HashMap<usize, usize> = r.states.iter().enumerate().map(|(i, &s)| (s, i)).collect();
    let mut states = STATES_HEADER.join(",") + "\n";
    let mut trans = TRANSITIONS_HEADER.join(",") + "\n";
    let mut poses = String::from("image,x,y,z,yaw_deg,state\n");
    let mut edges = 0usize;
    for (i, &s) in r.states.iter().enumerate() {
        let g = &e.states[s];
        let p = g.pose;
        states += &format!("{i},{},{},{},{},{},{},{}\n", g.cell.col, g.cell.row, g.heading, p.x, p.y, p.z, p.yaw_deg());
        let t: Vec<String> = e.transitions[s]
            .iter()
            .map(|&v| match (v >= 0).then(|| new_id.get(&(v as usize))).flatten() {
                Some(j) => j.to_string(),
                None => "-1".into(),
            })
            .collect();
        edges += t[..2].iter().filter(|v| *v != "-1").count();
        trans += &format!("{i},{}\n", t.join(","));
        poses += &format!("{},{},{},{},{},{i}\n", images[s], p.x, p.y, p.z, p.yaw_deg());
        let link = tmp.join("grid").join(&images[s]);
        if let Some(d) = link.parent() {
            std::fs::create_dir_all(d).map_err(|x| io(d, x))?;
        }
        std::os::unix::fs::symlink(parent.join("grid").join(&images[s]), &link).map_err(|x| io(&link, x))?;
    }
    let w = |name: &str, text: &str| std::fs::write(tmp.join(name), text).map_err(|x| io(&tmp.join(name), x));
    w("states.csv", &states)?;
    w("transitions.csv", &trans)?;
    w("grid/poses.csv", &poses)?;
    for d in ["static-map", "loc"] {
        if parent.join(d).exists() {
            std::os::unix::fs::symlink(parent.join(d), tmp.join(d)).map_err(|x| io(&tmp.join(d), x))?;
        }
    }
    let mut meta = e.meta.clone();
    meta.counts.states = r.states.len();
    meta.counts.cells = r.cells;
    meta.counts.grid_images = r.states.len();
    meta.counts.edges = edges;
    meta.counts.trajectories = 0;
    meta.counts.positions = 0;
    meta.walkable_area_m2 = r.cells as f64 * meta.cell_m * meta.cell_m;
    meta.extra.insert(
        "region".into(),
        serde_json::json!({"parent": parent.display().to_string(), "center": [center.0, center.1], "seed_state": r.seed_state, "states": r.states.len(), "cells": r.cells}),
    );
    w("meta.json", &serde_json::to_string_pretty(&meta).expect("json"))?;
    std::fs::rename(&tmp, out).map_err(|x| io(out, x))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_region_of_the_tiny_export_is_an_export_with_closed_edges() {
        let d = tempfile::tempdir().unwrap();
        super::super::export::tests::write_tiny(d.path());
        let e = ExportDir::open(d.path()).unwrap();
        // One cell's worth: the seed cell (0, 0) only.
        let r = select(&e, 0.4, 0.5, 3).unwrap();
        assert_eq!(r.states, vec![0, 1, 2, 3]);
        let out = d.path().join("region");
        write(&e, &r, (0.4, 0.5), &out).unwrap();
        let sub = ExportDir::open(&out).unwrap();
        assert_eq!(sub.states.len(), 4);
        // Forward from heading 0 led to cell 1: now a wall.
        assert_eq!(sub.next(0, crate::geometry::Action::Forward), None);
        assert_eq!(sub.next(0, crate::geometry::Action::TurnLeft), Some(1));
        assert_eq!(sub.grid_images().unwrap()[2], "2.png");
        assert!(image::open(out.join("grid/2.png")).is_ok());
        assert!(write(&e, &r, (0.4, 0.5), &out).unwrap_err().to_string().contains("exists already"));
        // The whole tiny map: both cells, all eight states strongly connected.
        assert_eq!(select(&e, 0.4, 0.5, 100).unwrap().states.len(), 8);
    }
}
