//! Static maps and the navigability graph.
//!
//! `NavGraph` is a petgraph `DiGraph` whose nodes are grid states (cell, heading) and whose
//! edges are actions with costs (translations cost their length in metres; turns a small
//! configurable cost). It is built from a ROS static map (`build::from_static_map`), from a
//! transition table (Freedoom export `transitions.csv`, or the Zhu et al. / AI2-THOR `graph`)
//! or from offline trajectories and position samples only (the IG-Net setting). Beside the
//! petgraph graph it keeps forward and reverse CSR arrays, which the planner walks (a
//! `Vec`-indexed Dijkstra is several times faster than petgraph's HashMap-based one).

pub mod build;
pub mod export;
pub mod ros;

pub use build::{
    from_offline, from_static_map, from_transitions, load_zhu_json, ActionCosts, MapGraphOptions, OfflineStep,
    StateRecord,
};
pub use export::{from_export, from_export_offline, from_export_with};
pub use ros::{MapMeta, MapMode, StaticMap};

use crate::geometry::{angle_diff, heading_to_yaw, yaw_to_heading, Action, Cell, GridFrame, Pose};
use petgraph::graph::{DiGraph, NodeIndex};
use std::collections::HashMap;
use std::path::Path;

/// A state id: the node index in the graph (0..n, contiguous).
pub type StateId = u32;

#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: key '{key}': {message}")]
    Yaml { path: String, key: String, message: String },
    #[error("{path}: bad map image: {message}")]
    Image { path: String, message: String },
    #[error("{what} ({x:.3}, {y:.3}) is off the map (extent x {min_x:.3}..{max_x:.3}, y {min_y:.3}..{max_y:.3})")]
    OffMap { what: String, x: f64, y: f64, min_x: f64, min_y: f64, max_x: f64, max_y: f64 },
    #[error("{what} ({x:.3}, {y:.3}) is in an occupied or unknown cell (col {col}, row {row})")]
    Occupied { what: String, x: f64, y: f64, col: i64, row: i64 },
    #[error("{what} ({x:.3}, {y:.3}) is {distance:.3} m from the nearest graph state (at most {max:.3} m allowed)")]
    NotNearGraph { what: String, x: f64, y: f64, distance: f64, max: f64 },
    #[error("the graph has no states")]
    EmptyGraph,
    #[error("{what} pose {pose} is not finite")]
    NonFinite { what: String, pose: Pose },
    #[error("{source_name}: {message}")]
    BadTable { source_name: String, message: String },
    #[error("bad graph options: {0}")]
    BadOptions(String),
}

impl MapError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        MapError::Io { path: path.display().to_string(), source }
    }
}

/// A graph node: a grid cell and a discrete heading, and its world pose (cell centre, heading yaw).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavState {
    pub cell: Cell,
    pub heading: u32,
    pub pose: Pose,
}

/// A graph edge: the action and its planning cost (metres for translations).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavEdge {
    pub action: Action,
    pub cost: f64,
}

impl NavEdge {
    /// The distance travelled in metres (turns travel 0).
    pub fn length_m(&self) -> f64 {
        match self.action {
            Action::Forward | Action::Backward => self.cost,
            Action::TurnLeft | Action::TurnRight => 0.0,
        }
    }
}

/// The free/occupied planning grid a map-built graph was made from, so that off-map and
/// occupied queries get their typed errors.
#[derive(Debug, Clone)]
pub struct PlanningGrid {
    pub frame: GridFrame,
    pub cols: usize,
    pub rows: usize,
    pub free: Vec<bool>,
}

impl PlanningGrid {
    pub fn in_bounds(&self, c: Cell) -> bool {
        c.col >= 0 && c.row >= 0 && (c.col as usize) < self.cols && (c.row as usize) < self.rows
    }
    pub fn is_free(&self, c: Cell) -> bool {
        self.in_bounds(c) && self.free[c.row as usize * self.cols + c.col as usize]
    }
    pub fn bounds(&self) -> [f64; 4] {
        let f = &self.frame;
        [
            f.origin_x,
            f.origin_y,
            f.origin_x + self.cols as f64 * f.resolution,
            f.origin_y + self.rows as f64 * f.resolution,
        ]
    }
}

/// Compressed sparse rows: the out-edges of node `v` are `offsets[v]..offsets[v+1]`.
#[derive(Debug, Clone, Default)]
pub struct Csr {
    pub offsets: Vec<u32>,
    /// The other end of each edge (target in the forward CSR, source in the reverse one).
    pub nodes: Vec<u32>,
    pub costs: Vec<f64>,
    /// Index of the edge in the forward CSR (identity there).
    pub edge: Vec<u32>,
}

impl Csr {
    #[inline]
    pub fn range(&self, v: u32) -> std::ops::Range<usize> {
        self.offsets[v as usize] as usize..self.offsets[v as usize + 1] as usize
    }
}

/// One distinct position of the graph (a cell) and the states there.
#[derive(Debug, Clone)]
struct Position {
    x: f64,
    y: f64,
    states: Vec<StateId>,
}

/// The navigability graph.
#[derive(Debug, Clone)]
pub struct NavGraph {
    graph: DiGraph<NavState, NavEdge, u32>,
    headings: u32,
    cell_m: f64,
    grid: Option<PlanningGrid>,
    frame: Option<GridFrame>,
    lookup: HashMap<(Cell, u32), StateId>,
    positions: Vec<Position>,
    cell_pos: HashMap<Cell, usize>,
    fwd: Csr,
    rev: Csr,
    /// Forward-CSR edge index -> action.
    actions: Vec<Action>,
    /// State positions (x, y), for the A* heuristic.
    xy: Vec<[f64; 2]>,
    /// Largest factors with `cost >= f * distance` on every edge, Euclidean and Manhattan:
    /// `max(fe * euclid, fm * manhattan)` is then a consistent A* heuristic on this graph.
    h_scale: [f64; 2],
}

/// Collects states and edges, then freezes them into a `NavGraph`.
#[derive(Debug)]
pub struct NavGraphBuilder {
    graph: DiGraph<NavState, NavEdge, u32>,
    lookup: HashMap<(Cell, u32), StateId>,
    /// Per state, a bit per action already given an edge.
    seen_edges: Vec<u8>,
    headings: u32,
    cell_m: f64,
}

impl NavGraphBuilder {
    pub fn new(headings: u32, cell_m: f64) -> Self {
        assert!(headings > 0 && cell_m > 0.0);
        NavGraphBuilder {
            graph: DiGraph::default(),
            lookup: HashMap::new(),
            seen_edges: Vec::new(),
            headings,
            cell_m,
        }
    }

    /// Add (or find) the state at (cell, heading) with the given pose; returns its id.
    pub fn state(&mut self, cell: Cell, heading: u32, pose: Pose) -> StateId {
        if let Some(&id) = self.lookup.get(&(cell, heading)) {
            return id;
        }
        let id = self.graph.add_node(NavState { cell, heading, pose }).index() as StateId;
        self.lookup.insert((cell, heading), id);
        id
    }

    /// The state at the centre of `cell` of `frame` facing `heading`.
    pub fn grid_state(&mut self, frame: &GridFrame, cell: Cell, heading: u32) -> StateId {
        let (x, y) = frame.cell_center(cell);
        self.state(cell, heading, Pose::new(x, y, 0.0, heading_to_yaw(heading, self.headings)))
    }

    pub fn find(&self, cell: Cell, heading: u32) -> Option<StateId> {
        self.lookup.get(&(cell, heading)).copied()
    }

    pub fn state_count(&self) -> usize {
        self.graph.node_count()
    }

    pub fn state_info(&self, id: StateId) -> NavState {
        self.graph[NodeIndex::new(id as usize)]
    }

    /// Add an edge; the first edge for a (state, action) pair wins (a deterministic model),
    /// self-loops are dropped (an action that leaves the agent in place is a blocked one).
    /// Returns whether it was added.
    /// Costs must be finite and non-negative (Dijkstra's precondition; the builders check theirs).
    pub fn edge(&mut self, from: StateId, to: StateId, action: Action, cost: f64) -> bool {
        assert!(cost >= 0.0 && cost.is_finite(), "edge cost {cost}: expected finite and >= 0");
        if from == to {
            return false;
        }
        if self.seen_edges.len() <= from as usize {
            self.seen_edges.resize(self.graph.node_count().max(from as usize + 1), 0);
        }
        let bit = 1u8 << action.index();
        if self.seen_edges[from as usize] & bit != 0 {
            return false;
        }
        self.seen_edges[from as usize] |= bit;
        self.graph.add_edge(NodeIndex::new(from as usize), NodeIndex::new(to as usize), NavEdge { action, cost });
        true
    }

    pub fn finish(self, grid: Option<PlanningGrid>, frame: Option<GridFrame>) -> NavGraph {
        let n = self.graph.node_count();
        let m = self.graph.edge_count();
        // Forward CSR sorted by (source, action) so paths and ties are deterministic.
        let mut order: Vec<(u32, u8, u32, f64)> = self
            .graph
            .raw_edges()
            .iter()
            .map(|e| (e.source().index() as u32, e.weight.action.index() as u8, e.target().index() as u32, e.weight.cost))
            .collect();
        order.sort_by_key(|&(s, a, _, _)| (s, a));
        let mut fwd = Csr { offsets: vec![0; n + 1], nodes: Vec::with_capacity(m), costs: Vec::with_capacity(m), edge: Vec::with_capacity(m) };
        let mut actions = Vec::with_capacity(m);
        for (i, &(s, a, t, c)) in order.iter().enumerate() {
            fwd.offsets[s as usize + 1] += 1;
            fwd.nodes.push(t);
            fwd.costs.push(c);
            fwd.edge.push(i as u32);
            actions.push(Action::from_index(a as usize).expect("action index"));
        }
        for v in 0..n {
            fwd.offsets[v + 1] += fwd.offsets[v];
        }
        // Reverse CSR by counting sort on the target.
        let mut rev = Csr { offsets: vec![0; n + 1], nodes: vec![0; m], costs: vec![0.0; m], edge: vec![0; m] };
        for &(_, _, t, _) in &order {
            rev.offsets[t as usize + 1] += 1;
        }
        for v in 0..n {
            rev.offsets[v + 1] += rev.offsets[v];
        }
        let mut fill = rev.offsets.clone();
        for (i, &(s, _, t, c)) in order.iter().enumerate() {
            let k = fill[t as usize] as usize;
            fill[t as usize] += 1;
            rev.nodes[k] = s;
            rev.costs[k] = c;
            rev.edge[k] = i as u32;
        }
        let mut positions: Vec<Position> = Vec::new();
        let mut cell_pos: HashMap<Cell, usize> = HashMap::new();
        for (i, s) in self.graph.node_weights().enumerate() {
            let k = *cell_pos.entry(s.cell).or_insert_with(|| {
                positions.push(Position { x: s.pose.x, y: s.pose.y, states: Vec::new() });
                positions.len() - 1
            });
            positions[k].states.push(i as StateId);
        }
        let xy: Vec<[f64; 2]> = self.graph.node_weights().map(|s| [s.pose.x, s.pose.y]).collect();
        let (mut fe, mut fm) = (f64::INFINITY, f64::INFINITY);
        for v in 0..n {
            for k in fwd.range(v as u32) {
                let [ax, ay] = xy[v];
                let [bx, by] = xy[fwd.nodes[k] as usize];
                let (dx, dy) = ((ax - bx).abs(), (ay - by).abs());
                let c = fwd.costs[k];
                if dx + dy > 0.0 {
                    fe = fe.min(c / dx.hypot(dy));
                    fm = fm.min(c / (dx + dy));
                }
            }
        }
        // No moving edge at all: the heuristic is 0 (plain Dijkstra).
        let h_scale = [if fe.is_finite() { fe } else { 0.0 }, if fm.is_finite() { fm } else { 0.0 }];
        NavGraph {
            xy,
            h_scale,
            graph: self.graph,
            headings: self.headings,
            cell_m: self.cell_m,
            grid,
            frame,
            lookup: self.lookup,
            positions,
            cell_pos,
            fwd,
            rev,
            actions,
        }
    }
}

impl NavGraph {
    /// This graph without the given (state, action) edges: the same states and ids, the same
    /// grid and frame. An agent uses it to correct its map where the world blocked a move the
    /// map allowed (a ledge the static map shows as free floor).
    pub fn without_edges(&self, removed: &std::collections::HashSet<(StateId, Action)>) -> NavGraph {
        let mut b = NavGraphBuilder::new(self.headings, self.cell_m);
        for s in self.graph.node_weights() {
            b.state(s.cell, s.heading, s.pose);
        }
        for e in self.graph.raw_edges() {
            let from = e.source().index() as StateId;
            if !removed.contains(&(from, e.weight.action)) {
                b.edge(from, e.target().index() as StateId, e.weight.action, e.weight.cost);
            }
        }
        b.finish(self.grid.clone(), self.frame)
    }

    /// The petgraph graph (node index = state id), for petgraph's algorithms.
    pub fn graph(&self) -> &DiGraph<NavState, NavEdge, u32> {
        &self.graph
    }
    pub fn state_count(&self) -> usize {
        self.graph.node_count()
    }
    pub fn edge_count(&self) -> usize {
        self.graph.edge_count()
    }
    pub fn headings(&self) -> u32 {
        self.headings
    }
    /// The cell size in metres (the length of a straight step).
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }
    pub fn planning_grid(&self) -> Option<&PlanningGrid> {
        self.grid.as_ref()
    }
    pub fn state(&self, id: StateId) -> &NavState {
        &self.graph[NodeIndex::new(id as usize)]
    }
    pub fn find(&self, cell: Cell, heading: u32) -> Option<StateId> {
        self.lookup.get(&(cell, heading)).copied()
    }
    pub fn forward_csr(&self) -> &Csr {
        &self.fwd
    }
    pub fn reverse_csr(&self) -> &Csr {
        &self.rev
    }
    /// A consistent lower bound on the cost from `s` to `t` (A* heuristic): the edge costs of
    /// this graph are never below these multiples of the Euclidean and Manhattan distances.
    #[inline]
    pub fn cost_lower_bound(&self, s: StateId, t: StateId) -> f64 {
        let [ax, ay] = self.xy[s as usize];
        let [bx, by] = self.xy[t as usize];
        let (dx, dy) = ((ax - bx).abs(), (ay - by).abs());
        (self.h_scale[0] * dx.hypot(dy)).max(self.h_scale[1] * (dx + dy))
    }

    /// The action of forward-CSR edge `e`.
    #[inline]
    pub fn edge_action(&self, e: u32) -> Action {
        self.actions[e as usize]
    }
    /// The state reached by `action` from `s`, `None` when the action is blocked there.
    pub fn next_state(&self, s: StateId, action: Action) -> Option<StateId> {
        self.fwd.range(s).find(|&e| self.actions[e] == action).map(|e| self.fwd.nodes[e])
    }
    /// The out-edges of `s` as (action, target, cost).
    pub fn edges_from(&self, s: StateId) -> impl Iterator<Item = (Action, StateId, f64)> + '_ {
        self.fwd.range(s).map(move |e| (self.actions[e], self.fwd.nodes[e], self.fwd.costs[e]))
    }

    /// The state for a pose that must lie exactly on the graph: on a map-built graph the pose
    /// must be on the map (`OffMap`) and in a free cell (`Occupied`); on other graphs it must
    /// be within one cell of a state (`NotNearGraph`). The heading is the nearest one there.
    pub fn state_at(&self, pose: &Pose, what: &str) -> Result<StateId, MapError> {
        if !(pose.x.is_finite() && pose.y.is_finite() && pose.yaw.is_finite()) {
            return Err(MapError::NonFinite { what: what.into(), pose: *pose });
        }
        if let Some(g) = &self.grid {
            let c = g.frame.world_to_cell(pose.x, pose.y);
            let [min_x, min_y, max_x, max_y] = g.bounds();
            if !g.in_bounds(c) {
                return Err(MapError::OffMap { what: what.into(), x: pose.x, y: pose.y, min_x, min_y, max_x, max_y });
            }
            if !g.is_free(c) || !self.cell_pos.contains_key(&c) {
                return Err(MapError::Occupied { what: what.into(), x: pose.x, y: pose.y, col: c.col, row: c.row });
            }
            return Ok(self.heading_at(self.cell_pos[&c], pose.yaw));
        }
        let (k, d) = self.nearest_position(pose).ok_or(MapError::EmptyGraph)?;
        if d > self.cell_m {
            return Err(MapError::NotNearGraph { what: what.into(), x: pose.x, y: pose.y, distance: d, max: self.cell_m });
        }
        Ok(self.heading_at(k, pose.yaw))
    }

    /// Snap an estimated pose to the nearest graph state: the nearest position first, then the
    /// nearest heading there. Never fails on a non-empty graph (a localizer's estimate may fall
    /// in a wall or off the map; the nearest free state is the best belief).
    pub fn snap(&self, pose: &Pose) -> Result<StateId, MapError> {
        if !(pose.x.is_finite() && pose.y.is_finite() && pose.yaw.is_finite()) {
            return Err(MapError::NonFinite { what: "snapped".into(), pose: *pose });
        }
        let (k, _) = self.nearest_position(pose).ok_or(MapError::EmptyGraph)?;
        Ok(self.heading_at(k, pose.yaw))
    }

    fn heading_at(&self, k: usize, yaw: f64) -> StateId {
        let states = &self.positions[k].states;
        // Exact heading first (the common case), else the smallest yaw difference.
        let want = yaw_to_heading(yaw, self.headings);
        if let Some(&s) = states.iter().find(|&&s| self.state(s).heading == want) {
            return s;
        }
        *states
            .iter()
            .min_by(|&&a, &&b| {
                let da = angle_diff(self.state(a).pose.yaw, yaw).abs();
                let db = angle_diff(self.state(b).pose.yaw, yaw).abs();
                da.total_cmp(&db).then(a.cmp(&b))
            })
            .expect("positions hold at least one state")
    }

    /// The nearest position to a pose and its planar distance.
    fn nearest_position(&self, pose: &Pose) -> Option<(usize, f64)> {
        if self.positions.is_empty() {
            return None;
        }
        let frame = self.grid.as_ref().map(|g| g.frame).or(self.frame);
        if let Some(f) = frame {
            // On a regular grid the cell containing the point has the nearest centre.
            if pose.x.is_finite() && pose.y.is_finite() {
                let c = f.world_to_cell(pose.x, pose.y);
                if let Some(&k) = self.cell_pos.get(&c) {
                    let p = &self.positions[k];
                    return Some((k, (p.x - pose.x).hypot(p.y - pose.y)));
                }
                // Search square rings of cells outward; a cell on ring r has its centre at least
                // (r - 0.5) cells from the point, so stop once that exceeds the best distance.
                // Far from every state (rings > 64) the linear scan below is cheaper.
                let mut best: Option<(usize, f64)> = None;
                for r in 1..=64i64 {
                    if let Some((_, d)) = best {
                        if (r as f64 - 0.5) * f.resolution > d {
                            return best;
                        }
                    }
                    for dy in -r..=r {
                        let step = if dy == -r || dy == r { 1 } else { 2 * r };
                        let mut dx = -r;
                        while dx <= r {
                            if let Some(&k) = self.cell_pos.get(&Cell { col: c.col + dx, row: c.row + dy }) {
                                let p = &self.positions[k];
                                let d = (p.x - pose.x).hypot(p.y - pose.y);
                                if best.is_none_or(|(bk, bd)| d < bd || (d == bd && k < bk)) {
                                    best = Some((k, d));
                                }
                            }
                            dx += step;
                        }
                    }
                }
            }
        }
        let (mut best, mut best_d) = (0, f64::INFINITY);
        for (k, p) in self.positions.iter().enumerate() {
            let d = (p.x - pose.x).hypot(p.y - pose.y);
            if d < best_d {
                best = k;
                best_d = d;
            }
        }
        Some((best, best_d))
    }
}
