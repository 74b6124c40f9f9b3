//! The three ways to build a `NavGraph`: a static map, a transition table, offline data only.

use super::lattice::heading_step;
use super::{MapError, NavGraph, NavGraphBuilder, PlanningGrid, StateId, StaticMap};
use crate::geometry::{wrap_degrees, yaw_to_heading, Action, Cell, GridFrame, Pose};
use std::path::Path;

/// Planning costs of the actions. Translations cost their length in metres; turns a small
/// cost so that, among paths of equal length, the one with fewer turns wins.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionCosts {
    /// Cost of one turn (metres-equivalent).
    pub turn: f64,
}

impl ActionCosts {
    /// The default: a turn costs 5 % of a cell step.
    pub fn for_cell(cell_m: f64) -> Self {
        ActionCosts { turn: 0.05 * cell_m }
    }
}

/// Options of `from_static_map`.
#[derive(Debug, Clone, PartialEq)]
pub struct MapGraphOptions {
    /// Cell size in metres; `None` = the map's own resolution.
    pub cell_m: Option<f64>,
    /// Robot radius in metres: a cell stays free only when no non-free pixel (occupied,
    /// unknown, or outside the map) has its centre within this distance (0 = none: exported
    /// maps already mark only the cells the agent can stand in).
    pub robot_radius_m: f64,
    /// Inflation radius in metres as Nav2's inflation layer applies it to the planner's
    /// lethal cells: a free cell within this distance of an occupied pixel (occupancy 100, the
    /// lethal threshold) is not entered; unknown space and the map's edge are not inflated.
    /// 0 = none.
    pub inflate_m: f64,
    /// 4 or 8 headings.
    pub headings: u32,
    /// Include the backward action (Rosano's protocol has it, IG-Net's does not).
    pub backward: bool,
    /// Turn cost; `None` = `ActionCosts::for_cell(cell)`.
    pub turn_cost: Option<f64>,
}

impl Default for MapGraphOptions {
    fn default() -> Self {
        MapGraphOptions { cell_m: None, robot_radius_m: 0.0, inflate_m: 0.0, headings: 4, backward: true, turn_cost: None }
    }
}

/// Clear the free pixels that have an obstacle pixel's centre within `radius_cells` (squared
/// distance <= radius^2): `obstacle(i)` names the obstacle pixels and `outside_blocks` makes
/// everything outside the map an obstacle too. Exact (every obstacle within the radius counts),
/// in O(pixels x radius): each row first holds the distance to its nearest obstacle, then each
/// free pixel looks at the rows within the radius.
fn inflate_mask(free: &mut [bool], w: usize, h: usize, radius_cells: f64, obstacle: impl Fn(usize) -> bool, outside_blocks: bool) {
    if radius_cells <= 0.0 || w == 0 || h == 0 {
        return;
    }
    let r2 = radius_cells * radius_cells + 1e-9;
    let r = radius_cells.floor() as usize;
    let cap = (r + 1).min(u16::MAX as usize) as u16;
    // Horizontal distance (in pixels, capped) to the nearest obstacle in the same row.
    let mut hd = vec![cap; w * h];
    for y in 0..h {
        let row = &mut hd[y * w..(y + 1) * w];
        let mut last: Option<usize> = None; // nearest obstacle to the left
        if outside_blocks {
            // the pixel at x = -1
            for (x, d) in row.iter_mut().enumerate() {
                *d = (*d).min((x + 1).min(cap as usize) as u16);
            }
        }
        for x in 0..w {
            if obstacle(y * w + x) {
                last = Some(x);
            }
            if let Some(l) = last {
                row[x] = row[x].min((x - l).min(cap as usize) as u16);
            }
        }
        let mut next: Option<usize> = None;
        for x in (0..w).rev() {
            if obstacle(y * w + x) {
                next = Some(x);
            }
            if let Some(n) = next {
                row[x] = row[x].min((n - x).min(cap as usize) as u16);
            } else if outside_blocks {
                row[x] = row[x].min((w - x).min(cap as usize) as u16);
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            if !free[y * w + x] {
                continue;
            }
            let blocked = (-(r as i64)..=r as i64).any(|dy| {
                let yy = y as i64 + dy;
                let dy2 = (dy * dy) as f64;
                if yy < 0 || yy >= h as i64 {
                    return outside_blocks && dy2 <= r2;
                }
                let d = hd[yy as usize * w + x] as f64;
                d < cap as f64 && dy2 + d * d <= r2
            });
            if blocked {
                free[y * w + x] = false;
            }
        }
    }
}

/// The free pixels of `map` (occupancy exactly 0) after Nav2-style inflation of its occupied
/// pixels by `radius_m` (see `MapGraphOptions::inflate_m`), row-major, row 0 = minimum y.
pub fn inflate_occupied(map: &StaticMap, radius_m: f64) -> Vec<bool> {
    let mut free: Vec<bool> = map.data.iter().map(|&v| v == 0).collect();
    inflate_mask(&mut free, map.width, map.height, radius_m / map.meta.resolution, |i| map.data[i] >= 100, false);
    free
}

/// Build the planning grid of a static map: free cells at `cell_m` after inflation. A coarse
/// cell is free when it lies inside the map and every map pixel whose centre falls in it is free.
pub fn planning_grid(map: &StaticMap, opts: &MapGraphOptions) -> Result<PlanningGrid, MapError> {
    let res = map.meta.resolution;
    let cell = opts.cell_m.unwrap_or(res);
    if !(cell > 0.0 && cell.is_finite()) {
        return Err(MapError::BadOptions(format!("cell size {cell}: expected > 0 metres")));
    }
    for (what, r) in [("robot radius", opts.robot_radius_m), ("inflation radius", opts.inflate_m)] {
        if !(r >= 0.0 && r.is_finite()) {
            return Err(MapError::BadOptions(format!("{what} {r}: expected >= 0 metres")));
        }
    }
    let (w, h) = (map.width, map.height);
    let mut free = inflate_occupied(map, opts.inflate_m);
    inflate_mask(&mut free, w, h, opts.robot_radius_m / res, |i| map.data[i] != 0, true);
    if (cell - res).abs() < 1e-9 * res {
        return Ok(PlanningGrid::from_mask(map.frame(), w, h, &free));
    }
    let frame = GridFrame::new(map.meta.origin[0], map.meta.origin[1], cell);
    let cols = ((w as f64 * res) / cell + 1e-9).floor() as usize;
    let rows = ((h as f64 * res) / cell + 1e-9).floor() as usize;
    if cols == 0 || rows == 0 {
        return Err(MapError::BadOptions(format!(
            "cell size {cell} m exceeds the map extent {:.3} x {:.3} m",
            w as f64 * res,
            h as f64 * res
        )));
    }
    let mut coarse = vec![true; cols * rows];
    let mut any = vec![false; cols * rows];
    let pf = map.frame();
    for py in 0..h {
        for px in 0..w {
            let (x, y) = pf.cell_center(Cell { col: px as i64, row: py as i64 });
            let c = frame.world_to_cell(x, y);
            if c.col < 0 || c.row < 0 || c.col as usize >= cols || c.row as usize >= rows {
                continue;
            }
            let k = c.row as usize * cols + c.col as usize;
            any[k] = true;
            coarse[k] &= free[py * w + px];
        }
    }
    for (c, a) in coarse.iter_mut().zip(&any) {
        *c &= *a;
    }
    Ok(PlanningGrid::from_mask(frame, cols, rows, &coarse))
}

/// The checked options shared by both static-map builders: the grid, headings and turn cost.
fn static_map_parts(map: &StaticMap, opts: &MapGraphOptions) -> Result<(PlanningGrid, u32, f64), MapError> {
    if opts.headings != 4 && opts.headings != 8 {
        return Err(MapError::BadOptions(format!("{} headings: expected 4 or 8", opts.headings)));
    }
    let grid = planning_grid(map, opts)?;
    let turn = opts.turn_cost.unwrap_or(ActionCosts::for_cell(grid.frame.resolution).turn);
    if !(turn >= 0.0 && turn.is_finite()) {
        return Err(MapError::BadOptions(format!("turn cost {turn}: expected >= 0 (Dijkstra needs non-negative costs)")));
    }
    if grid.cols * grid.rows > u32::MAX as usize || grid.free_count() > super::MAX_STATES / opts.headings as usize {
        return Err(MapError::BadOptions(format!(
            "{} x {} cells with {} free at {} headings: more than the {} states a graph can hold (use a coarser --cell)",
            grid.cols,
            grid.rows,
            grid.free_count(),
            opts.headings,
            super::MAX_STATES
        )));
    }
    Ok((grid, opts.headings, turn))
}

/// (1) From a static map: every free cell x heading; forward/backward to the neighbour in the
/// heading direction when it is free (diagonals also need both side cells free: no corner
/// cutting), turns always. The graph is a lattice derived from the grid on the fly (nothing
/// per edge is stored); state ids are `rank(cell) * headings + heading` with cells ranked in
/// row-major order.
pub fn from_static_map(map: &StaticMap, opts: &MapGraphOptions) -> Result<NavGraph, MapError> {
    let (grid, n, turn) = static_map_parts(map, opts)?;
    Ok(NavGraph::from_lattice(super::lattice::Lattice::new(grid, n, opts.backward, turn)))
}

/// The same graph as `from_static_map` with every state and edge materialised in explicit
/// tables: the reference the lattice is checked against (same ids, edges, costs and plans).
/// It needs ~50 times the memory; prefer `from_static_map`.
pub fn from_static_map_explicit(map: &StaticMap, opts: &MapGraphOptions) -> Result<NavGraph, MapError> {
    let (grid, n, turn) = static_map_parts(map, opts)?;
    let cell = grid.frame.resolution;
    let mut b = NavGraphBuilder::new(n, cell);
    // States in row-major cell order, headings innermost: state = n * rank(cell) + heading.
    for row in 0..grid.rows as i64 {
        for col in 0..grid.cols as i64 {
            let c = Cell { col, row };
            if grid.is_free(c) {
                for k in 0..n {
                    b.grid_state(&grid.frame, c, k);
                }
            }
        }
    }
    let state = |c: Cell, k: u32| -> StateId { grid.rank(c.row as usize * grid.cols + c.col as usize) * n + k };
    let can_move = |c: Cell, (dx, dy): (i64, i64)| -> bool {
        let t = Cell { col: c.col + dx, row: c.row + dy };
        grid.is_free(t)
            && (dx == 0 || dy == 0 || (grid.is_free(Cell { col: c.col + dx, row: c.row }) && grid.is_free(Cell { col: c.col, row: c.row + dy })))
    };
    for row in 0..grid.rows as i64 {
        for col in 0..grid.cols as i64 {
            let c = Cell { col, row };
            if !grid.is_free(c) {
                continue;
            }
            for k in 0..n {
                let s = state(c, k);
                let (dx, dy) = heading_step(k, n);
                let len = cell * ((dx * dx + dy * dy) as f64).sqrt();
                if can_move(c, (dx, dy)) {
                    b.edge(s, state(Cell { col: col + dx, row: row + dy }, k), Action::Forward, len);
                }
                if opts.backward && can_move(c, (-dx, -dy)) {
                    b.edge(s, state(Cell { col: col - dx, row: row - dy }, k), Action::Backward, len);
                }
                b.edge(s, state(c, (k + 1) % n), Action::TurnLeft, turn);
                b.edge(s, state(c, (k + n - 1) % n), Action::TurnRight, turn);
            }
        }
    }
    Ok(b.finish(Some(grid), None))
}

/// One state of a transition table: its cell, heading index and pose (the Freedoom export's
/// `states.csv` row; `GridState` of `crate::dataset::export` maps onto it field by field).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateRecord {
    pub cell: Cell,
    pub heading: u32,
    pub pose: Pose,
}

/// (2) From a transition table: `transitions[i][a]` is the state reached from state `i` by
/// the action with `Action::index() == a` (forward, backward, turn_left, turn_right), or -1
/// when blocked. `actions` selects which columns become edges (e.g. `Action::IGNET`).
/// Translation costs are the planar distance between the two states (one cell on a regular
/// grid); turns cost `costs.turn`. `frame`, when known (the export's `meta.grid`), speeds
/// snapping up.
pub fn from_transitions(
    states: &[StateRecord],
    transitions: &[[i64; 4]],
    headings: u32,
    actions: &[Action],
    costs: ActionCosts,
    frame: Option<GridFrame>,
    source_name: &str,
) -> Result<NavGraph, MapError> {
    let bad = |message: String| MapError::BadTable { source_name: source_name.to_string(), message };
    if !(costs.turn >= 0.0 && costs.turn.is_finite()) {
        return Err(MapError::BadOptions(format!("turn cost {}: expected >= 0", costs.turn)));
    }
    if states.len() != transitions.len() {
        return Err(bad(format!("{} states but {} transition rows", states.len(), transitions.len())));
    }
    if states.is_empty() {
        return Err(MapError::EmptyGraph);
    }
    // Cell size: the typical forward step (median over forward edges) when a frame is absent.
    let cell_m = match frame {
        Some(f) => f.resolution,
        None => {
            let mut d: Vec<f64> = transitions
                .iter()
                .enumerate()
                .filter(|(_, t)| t[0] >= 0 && (t[0] as usize) < states.len())
                .map(|(i, t)| states[i].pose.planar_distance(&states[t[0] as usize].pose))
                .filter(|&d| d > 1e-9)
                .collect();
            d.sort_by(f64::total_cmp);
            d.get(d.len() / 2).copied().unwrap_or(1.0)
        }
    };
    let mut b = NavGraphBuilder::new(headings, cell_m);
    for (i, s) in states.iter().enumerate() {
        if !s.pose.is_finite() {
            return Err(bad(format!("state {i}: non-finite pose {}", s.pose)));
        }
        if s.heading >= headings {
            return Err(bad(format!("state {i}: heading {} out of 0..{headings}", s.heading)));
        }
        let id = b.state(s.cell, s.heading, s.pose);
        if id as usize != i {
            return Err(bad(format!(
                "state {i}: (col {}, row {}, heading {}) duplicates state {id}",
                s.cell.col, s.cell.row, s.heading
            )));
        }
    }
    for (i, row) in transitions.iter().enumerate() {
        for &a in actions {
            let t = row[a.index()];
            if t == -1 {
                continue;
            }
            if t < 0 || t as usize >= states.len() {
                return Err(bad(format!("state {i}, action {a}: next state {t} out of range (-1 or 0..{})", states.len())));
            }
            let cost = match a {
                Action::Forward | Action::Backward => states[i].pose.planar_distance(&states[t as usize].pose),
                _ => costs.turn,
            };
            b.edge(i as StateId, t as StateId, a, cost);
        }
    }
    Ok(b.finish(None, frame))
}

/// Read the Zhu et al. (AI2-THOR scene dump) layout from its HDF5-free JSON form:
/// `{"location": [[x, z], ...], "rotation": [deg, ...], "graph": [[f, b, l, r], ...]}` with
/// the HDF5 dataset names; `graph[i][a]` = next state or -1 (collision); actions 0..3 =
/// forward, backward, turn left, turn right (the same order as `transitions.csv`).
/// AI2-THOR is Unity (y up, left-handed): world x = location x, world y = location z, and
/// `rotation` is clockwise from +z seen from above, so yaw = 90 deg - rotation. Cells come
/// from `step_m` (0.5 m in those scenes) and headings are 4.
pub fn load_zhu_json(path: &Path, step_m: f64) -> Result<(Vec<StateRecord>, Vec<[i64; 4]>), MapError> {
    #[derive(serde::Deserialize)]
    struct Zhu {
        location: Vec<[f64; 2]>,
        rotation: Vec<f64>,
        graph: Vec<[i64; 4]>,
    }
    let text = std::fs::read_to_string(path).map_err(|e| MapError::io(path, e))?;
    let z: Zhu = serde_json::from_str(&text).map_err(|e| MapError::BadTable {
        source_name: path.display().to_string(),
        message: format!("expected {{\"location\": [[x, z]..], \"rotation\": [deg..], \"graph\": [[f, b, l, r]..]}}: {e}"),
    })?;
    if z.location.len() != z.rotation.len() || z.location.len() != z.graph.len() {
        return Err(MapError::BadTable {
            source_name: path.display().to_string(),
            message: format!("{} locations, {} rotations, {} graph rows: expected equal counts", z.location.len(), z.rotation.len(), z.graph.len()),
        });
    }
    let states = z
        .location
        .iter()
        .zip(&z.rotation)
        .map(|(&[x, y], &rot)| {
            let yaw = wrap_degrees(90.0 - rot).to_radians();
            StateRecord {
                cell: Cell { col: (x / step_m).round() as i64, row: (y / step_m).round() as i64 },
                heading: yaw_to_heading(yaw, 4),
                pose: Pose::new(x, y, 0.0, yaw),
            }
        })
        .collect();
    Ok((states, z.graph))
}

/// One row of the offline data (`offline/trajectories.csv`): the pose at a step and the action
/// taken there (`None` on a trajectory's last row).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OfflineStep {
    pub trajectory: u64,
    pub step: u64,
    pub pose: Pose,
    pub action: Option<Action>,
}

/// (3) From offline data only (the IG-Net setting: no map). Poses are discretised on `frame`
/// with `headings` headings. Nodes: every observed (cell, heading) of the trajectories, and every
/// heading at every observed cell of the trajectories and of the position samples (standing
/// there was observed, and turning in place needs no free space). Edges: the transitions
/// observed between consecutive trajectory rows (an action that left the agent in the same
/// state is a blocked one and adds nothing), and turns at every node. Nothing else: no edge is
/// assumed from adjacency.
pub fn from_offline(
    steps: &[OfflineStep],
    positions: &[Pose],
    frame: GridFrame,
    headings: u32,
    costs: ActionCosts,
) -> Result<NavGraph, MapError> {
    if !(costs.turn >= 0.0 && costs.turn.is_finite()) {
        return Err(MapError::BadOptions(format!("turn cost {}: expected >= 0", costs.turn)));
    }
    let mut b = NavGraphBuilder::new(headings, frame.resolution);
    let key = |p: &Pose| (frame.world_to_cell(p.x, p.y), yaw_to_heading(p.yaw, headings));
    let mut cells: Vec<Cell> = Vec::new();
    for s in steps {
        if !s.pose.is_finite() {
            return Err(MapError::BadTable {
                source_name: "offline trajectories".into(),
                message: format!("trajectory {} step {}: non-finite pose", s.trajectory, s.step),
            });
        }
        cells.push(key(&s.pose).0);
    }
    cells.extend(positions.iter().filter(|p| p.is_finite()).map(|p| frame.world_to_cell(p.x, p.y)));
    for &c in &cells {
        for k in 0..headings {
            b.grid_state(&frame, c, k);
        }
    }
    let mut rows: Vec<&OfflineStep> = steps.iter().collect();
    rows.sort_by_key(|s| (s.trajectory, s.step));
    for w in rows.windows(2) {
        let (a, z) = (w[0], w[1]);
        if a.trajectory != z.trajectory || z.step != a.step + 1 {
            continue;
        }
        let Some(action) = a.action else { continue };
        let (ca, ka) = key(&a.pose);
        let (cz, kz) = key(&z.pose);
        let (sa, sz) = (b.find(ca, ka).expect("node"), b.find(cz, kz).expect("node"));
        let cost = match action {
            Action::Forward | Action::Backward => {
                let (ax, ay) = frame.cell_center(ca);
                let (zx, zy) = frame.cell_center(cz);
                (ax - zx).hypot(ay - zy)
            }
            _ => costs.turn,
        };
        b.edge(sa, sz, action, cost);
    }
    let n = b.state_count() as StateId;
    for s in 0..n {
        let st = b.state_info(s);
        b.edge(s, b.find(st.cell, (st.heading + 1) % headings).expect("heading"), Action::TurnLeft, costs.turn);
        b.edge(s, b.find(st.cell, (st.heading + headings - 1) % headings).expect("heading"), Action::TurnRight, costs.turn);
    }
    Ok(b.finish(None, Some(frame)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The disk stamping `inflate_mask` replaced: every obstacle pixel (and the outside ring)
    /// clears the free pixels within the radius.
    fn stamped(free: &[bool], w: usize, h: usize, rc: f64) -> Vec<bool> {
        let r = rc.floor() as i64;
        let mut out = free.to_vec();
        let is_free = |x: i64, y: i64| x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h && free[y as usize * w + x as usize];
        for y in -(r + 1)..=h as i64 + r {
            for x in -(r + 1)..=w as i64 + r {
                if is_free(x, y) {
                    continue;
                }
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (px, py) = (x + dx, y + dy);
                        if ((dx * dx + dy * dy) as f64) <= rc * rc + 1e-9 && px >= 0 && py >= 0 && (px as usize) < w && (py as usize) < h {
                            out[py as usize * w + px as usize] = false;
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn row_distance_inflation_equals_disk_stamping() {
        let (w, h) = (23, 17);
        let mut seed = 12345u64;
        let free: Vec<bool> = (0..w * h)
            .map(|_| {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (seed >> 33) % 9 != 0
            })
            .collect();
        for rc in [0.5, 1.0, 1.5, 2.0, 2.9, 4.2] {
            let mut got = free.clone();
            inflate_mask(&mut got, w, h, rc, |i| !free[i], true);
            assert_eq!(got, stamped(&free, w, h, rc), "radius {rc}");
        }
    }
}
