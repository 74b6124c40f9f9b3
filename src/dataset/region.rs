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
//!
//! The LB agents' map and database are the region's own, as Rosano et al.'s rooms are a robot's
//! whole world: `static-map/` has only the region's cells free, and `loc/` holds the parent's
//! localization images whose poses fall in the region's cells (the rows of its `poses.csv`
//! kept as they are, the images linked). Without that the LB would localize among images of
//! the whole map and plan through cells the region closes.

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
/// leaving the region -> -1), `grid/` (poses + links to the parent's images), and the LB agents'
/// map and database of the region (module doc). Returns the localization images kept.
pub fn write(e: &ExportDir, r: &Region, center: (f64, f64), out: &Path) -> Result<usize, ExportError> {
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
    let frame = e.meta.frame();
    let cells: HashSet<Cell> = r.states.iter().map(|&s| e.states[s].cell).collect();
    write_static_map(&e.meta.grid, &cells, &tmp.join("static-map"))?;
    let loc_images = if parent.join("loc").join(super::POSES_FILE).is_file() {
        write_loc(&parent.join("loc"), &tmp.join("loc"), &|x, y| cells.contains(&frame.world_to_cell(x, y)))?
    } else {
        0
    };
    let mut meta = e.meta.clone();
    meta.counts.states = r.states.len();
    meta.counts.cells = r.cells;
    meta.counts.grid_images = r.states.len();
    meta.counts.edges = edges;
    meta.counts.trajectories = 0;
    meta.counts.positions = 0;
    meta.counts.loc_images = loc_images;
    meta.walkable_area_m2 = r.cells as f64 * meta.cell_m * meta.cell_m;
    meta.extra.insert(
        "region".into(),
        serde_json::json!({"parent": parent.display().to_string(), "center": [center.0, center.1], "seed_state": r.seed_state, "states": r.states.len(), "cells": r.cells}),
    );
    w("meta.json", &serde_json::to_string_pretty(&meta).expect("json"))?;
    std::fs::rename(&tmp, out).map_err(|x| io(out, x))?;
    Ok(loc_images)
}

/// The region's occupancy map on the export's grid (map_server PGM + YAML, one pixel a cell,
/// row 0 of the image the top): its cells free, every other cell occupied.
fn write_static_map(grid: &super::export::GridMeta, cells: &HashSet<Cell>, dir: &Path) -> Result<(), ExportError> {
    std::fs::create_dir_all(dir).map_err(|x| io(dir, x))?;
    let (w, h) = (grid.cols.max(0) as usize, grid.rows.max(0) as usize);
    let mut pgm = format!("P5\n# the cells of a region: free 254, occupied 0\n{w} {h}\n255\n").into_bytes();
    pgm.reserve(w * h);
    for row in (0..h as i64).rev() {
        pgm.extend((0..w as i64).map(|col| if cells.contains(&Cell { col, row }) { 254u8 } else { 0 }));
    }
    let yaml = format!(
        "image: map.pgm\nresolution: {}\norigin: [{}, {}, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n",
        grid.resolution, grid.origin_x, grid.origin_y
    );
    std::fs::write(dir.join("map.pgm"), pgm).map_err(|x| io(&dir.join("map.pgm"), x))?;
    std::fs::write(dir.join("map.yaml"), yaml).map_err(|x| io(&dir.join("map.yaml"), x))
}

/// The rows of `parent/poses.csv` whose (x, y) `keep` accepts, written unchanged to
/// `dir/poses.csv`, their image (and depth) files linked, `camera.json` linked. Returns the
/// rows kept.
fn write_loc(parent: &Path, dir: &Path, keep: &dyn Fn(f64, f64) -> bool) -> Result<usize, ExportError> {
    let src = parent.join(super::POSES_FILE);
    let bad = |m: String| ExportError::Missing { path: src.display().to_string(), message: m };
    let mut rd = csv::Reader::from_path(&src).map_err(|x| bad(x.to_string()))?;
    let header = rd.headers().map_err(|x| bad(x.to_string()))?.clone();
    let col = |name: &str| header.iter().position(|h| h == name).ok_or_else(|| bad(format!("no '{name}' column (expected image,x,y,z,yaw_deg)")));
    let (ci, cx, cy) = (col("image")?, col("x")?, col("y")?);
    let cd = header.iter().position(|h| h == "depth");
    std::fs::create_dir_all(dir).map_err(|x| io(dir, x))?;
    let mut wr = csv::Writer::from_writer(Vec::new());
    wr.write_record(&header).map_err(|x| bad(x.to_string()))?;
    let mut kept = 0;
    for (i, rec) in rd.records().enumerate() {
        let rec = rec.map_err(|x| bad(x.to_string()))?;
        let num = |c: usize| rec[c].trim().parse::<f64>().map_err(|_| bad(format!("row {}: '{}' is not a number", i + 2, &rec[c])));
        if !keep(num(cx)?, num(cy)?) {
            continue;
        }
        for c in std::iter::once(ci).chain(cd) {
            let rel = &rec[c];
            if rel.is_empty() {
                continue;
            }
            let link = dir.join(rel);
            if let Some(d) = link.parent() {
                std::fs::create_dir_all(d).map_err(|x| io(d, x))?;
            }
            std::os::unix::fs::symlink(parent.join(rel), &link).map_err(|x| io(&link, x))?;
        }
        wr.write_record(&rec).map_err(|x| bad(x.to_string()))?;
        kept += 1;
    }
    let text = wr.into_inner().map_err(|x| bad(x.to_string()))?;
    std::fs::write(dir.join(super::POSES_FILE), text).map_err(|x| io(&dir.join(super::POSES_FILE), x))?;
    let cam = parent.join(super::camera::CAMERA_FILE);
    if cam.is_file() {
        std::os::unix::fs::symlink(&cam, dir.join(super::camera::CAMERA_FILE)).map_err(|x| io(&dir.join("camera.json"), x))?;
    }
    Ok(kept)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_region_of_the_tiny_export_is_an_export_with_closed_edges() {
        let d = tempfile::tempdir().unwrap();
        super::super::export::tests::write_tiny(d.path());
        std::fs::write(d.path().join("loc/a.jpg"), b"jpeg bytes").unwrap();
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
        // The LB's map is the region's: only its cell (0, 0) free, the parent's cell 1 not.
        let map = crate::map::StaticMap::load(&out.join("static-map/map.yaml")).unwrap();
        let free: Vec<Cell> = (0..e.meta.grid.rows).flat_map(|row| (0..e.meta.grid.cols).map(move |col| Cell { col, row })).filter(|&c| map.is_free(c)).collect();
        assert_eq!(free, vec![Cell { col: 0, row: 0 }]);
        // Its database: the parent's one image at (0.3, 0.4) lies in cell (0, 0).
        assert_eq!(std::fs::read_to_string(out.join("loc/poses.csv")).unwrap(), std::fs::read_to_string(d.path().join("loc/poses.csv")).unwrap());
        assert_eq!(std::fs::read(out.join("loc/a.jpg")).unwrap(), std::fs::read(d.path().join("loc/a.jpg")).unwrap());
        assert_eq!(ExportDir::open(&out).unwrap().meta.counts.loc_images, 1);
        // A region without that cell has an empty database (header only).
        let r1 = Region { states: vec![4, 5, 6, 7], seed_state: 4, cells: 1 };
        let out1 = d.path().join("region1");
        assert_eq!(write(&e, &r1, (1.4, 0.5), &out1).unwrap(), 0);
        assert_eq!(std::fs::read_to_string(out1.join("loc/poses.csv")).unwrap().trim(), "image,x,y,z,yaw_deg");
        // The whole tiny map: both cells, all eight states strongly connected.
        assert_eq!(select(&e, 0.4, 0.5, 100).unwrap().states.len(), 8);
    }

    /// The region's map follows map_server's conventions (image row 0 = the top, origin = the
    /// lower-left pixel): loaded back, exactly the region's cells are free.
    #[test]
    fn the_static_map_frees_exactly_the_regions_cells() {
        let d = tempfile::tempdir().unwrap();
        let grid = super::super::export::GridMeta { origin_x: -2.0, origin_y: 5.0, resolution: 0.5, cols: 3, rows: 2 };
        let cells = HashSet::from([Cell { col: 0, row: 0 }, Cell { col: 2, row: 1 }]);
        write_static_map(&grid, &cells, d.path()).unwrap();
        let map = crate::map::StaticMap::load(&d.path().join("map.yaml")).unwrap();
        assert_eq!((map.width, map.height, map.meta.resolution, map.meta.origin[0], map.meta.origin[1]), (3, 2, 0.5, -2.0, 5.0));
        for row in 0..2 {
            for col in 0..3 {
                let c = Cell { col, row };
                assert_eq!(map.is_free(c), cells.contains(&c), "{c:?}");
            }
        }
    }
}
