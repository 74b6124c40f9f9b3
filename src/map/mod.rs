//! Static maps and the navigability graph.
//!
//! `NavGraph` is a directed graph whose states are grid states (cell, heading) and whose edges
//! are actions with costs (translations cost their length in metres; turns a small configurable
//! cost); a state has at most one edge per action (a deterministic model), so an edge is named by
//! (state, action). It is built from a ROS static map (`build::from_static_map`), from a
//! transition table (Freedoom export `transitions.csv`, or the Zhu et al. / AI2-THOR `graph`) or
//! from offline trajectories and position samples only (the IG-Net setting).
//!
//! Two representations sit behind the one type:
//! - a **lattice** for map-built graphs: states and edges are derived on the fly from a bit per
//!   grid cell (free or not) and a rank index (free cells before each 64-cell word), so a state
//!   costs 1 byte per `headings` plus 4 bytes per free cell (its cell index), about 4.6 bytes per
//!   free cell in all on a typical SLAM map, instead of ~200 bytes for materialised edge lists;
//! - **explicit** per-(state, action) tables with a reverse index, for transition tables and
//!   offline data (small graphs whose edges follow no grid rule).
//!
//! On top of either, an **overlay** holds what the base cannot express: edges removed (moves an
//! agent learned to be blocked) and edges added or redirected (a drop-off that only goes one way,
//! an engine-measured exception to the grid rule). `without_edges` and `with_edges` return a new
//! graph sharing the base.

pub mod build;
pub mod export;
mod lattice;
pub mod mrpt;
pub mod ros;

pub use build::{
    from_offline, from_static_map, from_static_map_explicit, from_transitions, inflate_occupied, load_zhu_json,
    ActionCosts, MapGraphOptions, OfflineStep, StateRecord,
};
pub use export::{from_export, from_export_offline, from_export_with};
pub use ros::{MapMeta, MapMode, StaticMap};

use crate::geometry::{angle_diff, heading_to_yaw, yaw_to_heading, Action, Cell, GridFrame, Pose};
pub use lattice::Landmarks;
use lattice::Lattice;
use petgraph::graph::{DiGraph, NodeIndex};
use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::{Arc, OnceLock};

/// A state id: dense in 0..n.
pub type StateId = u32;

/// The largest state count: an edge key `state * 4 + action + 1` must fit in a `u32`.
pub const MAX_STATES: usize = (u32::MAX as usize - 4) / 4;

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
    #[error("{path}: bad MRPT grid map: {message}")]
    Mrpt { path: String, message: String },
}

impl crate::util::Classify for MapError {
    /// Maps, poses and graph options all come from the caller.
    fn is_bad_input(&self) -> bool {
        match self {
            MapError::Io { .. }
            | MapError::Yaml { .. }
            | MapError::Image { .. }
            | MapError::OffMap { .. }
            | MapError::Occupied { .. }
            | MapError::NotNearGraph { .. }
            | MapError::EmptyGraph
            | MapError::NonFinite { .. }
            | MapError::BadTable { .. }
            | MapError::BadOptions(_)
            | MapError::Mrpt { .. } => true,
        }
    }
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

/// The free/occupied planning grid a map-built graph was made from (one bit per cell), so that
/// off-map and occupied queries get their typed errors; it also ranks the free cells (the index
/// of a free cell among the free cells in row-major order), which is how lattice states are
/// numbered.
#[derive(Debug, Clone)]
pub struct PlanningGrid {
    pub frame: GridFrame,
    pub cols: usize,
    pub rows: usize,
    /// Bit `i % 64` of word `i / 64` is cell `i = row * cols + col`.
    bits: Vec<u64>,
    /// Free cells in the words before each word.
    prefix: Vec<u32>,
    free_count: usize,
}

impl PlanningGrid {
    /// From one flag per cell (row-major, row 0 = minimum y).
    pub fn from_mask(frame: GridFrame, cols: usize, rows: usize, free: &[bool]) -> PlanningGrid {
        assert_eq!(free.len(), cols * rows, "one flag per cell");
        let mut bits = vec![0u64; (cols * rows).div_ceil(64)];
        for (i, _) in free.iter().enumerate().filter(|(_, &f)| f) {
            bits[i >> 6] |= 1 << (i & 63);
        }
        Self::from_bits(frame, cols, rows, bits)
    }

    /// From the packed bits (`bits.len() == ceil(cols * rows / 64)`, no bits past the end).
    pub fn from_bits(frame: GridFrame, cols: usize, rows: usize, bits: Vec<u64>) -> PlanningGrid {
        assert_eq!(bits.len(), (cols * rows).div_ceil(64), "one bit per cell");
        let mut prefix = Vec::with_capacity(bits.len());
        let mut n = 0usize;
        for w in &bits {
            prefix.push(n as u32);
            n += w.count_ones() as usize;
        }
        PlanningGrid { frame, cols, rows, bits, prefix, free_count: n }
    }

    pub fn in_bounds(&self, c: Cell) -> bool {
        c.col >= 0 && c.row >= 0 && (c.col as usize) < self.cols && (c.row as usize) < self.rows
    }
    pub fn is_free(&self, c: Cell) -> bool {
        self.in_bounds(c) && self.free_at(c.row as usize * self.cols + c.col as usize)
    }
    /// Free flag of cell index `i` (in bounds).
    #[inline]
    pub fn free_at(&self, i: usize) -> bool {
        self.bits[i >> 6] >> (i & 63) & 1 != 0
    }
    /// The rank of free cell index `i` among the free cells (row-major); meaningless when the
    /// cell is not free.
    #[inline]
    pub fn rank(&self, i: usize) -> u32 {
        let w = self.bits[i >> 6] & ((1u64 << (i & 63)) - 1);
        self.prefix[i >> 6] + w.count_ones()
    }
    /// Number of free cells.
    pub fn free_count(&self) -> usize {
        self.free_count
    }
    /// The free flags as one bool per cell (row-major).
    pub fn to_mask(&self) -> Vec<bool> {
        (0..self.cols * self.rows).map(|i| self.free_at(i)).collect()
    }
    /// Heap bytes held.
    pub fn heap_bytes(&self) -> usize {
        self.bits.capacity() * 8 + self.prefix.capacity() * 4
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

/// One distinct position of an explicit graph (a cell) and the states there.
#[derive(Debug, Clone)]
struct Position {
    x: f64,
    y: f64,
    states: Vec<StateId>,
}

const NONE: u32 = u32::MAX;

/// The key of edge (state, action): `state * 4 + action index`.
#[inline]
pub fn edge_key(s: StateId, a: Action) -> u32 {
    s * 4 + a.index() as u32
}

/// An explicit graph: one slot per (state, action) and a reverse index sorted by (source, action).
#[derive(Debug, Clone)]
struct Explicit {
    states: Vec<NavState>,
    lookup: HashMap<(Cell, u32), StateId>,
    positions: Vec<Position>,
    cell_pos: HashMap<Cell, usize>,
    /// `next[4 s + a]`: the target of (s, a), NONE when blocked.
    next: Vec<u32>,
    cost: Vec<f64>,
    /// In-edges of `t` are `rev[rev_off[t]..rev_off[t + 1]]`: (source, action index).
    rev_off: Vec<u32>,
    rev: Vec<(u32, u8)>,
    edges: usize,
    grid: Option<PlanningGrid>,
    frame: Option<GridFrame>,
    /// Largest factors with `cost >= f * distance` on every edge, Euclidean and Manhattan:
    /// `max(fe * euclid, fm * manhattan)` is then a consistent A* heuristic on this graph.
    h_scale: [f64; 2],
}

#[derive(Debug)]
enum Base {
    Lattice(Lattice),
    Explicit(Explicit),
}

/// Edges that replace the base's: `None` removes (state, action), `Some((target, cost))` adds or
/// redirects it.
#[derive(Debug, Clone, Default)]
struct Overlay {
    over: HashMap<u32, Option<(StateId, f64)>>,
    /// Added edges by target: (source, action, cost), for the reverse search.
    added_in: HashMap<StateId, Vec<(StateId, Action, f64)>>,
}

impl Overlay {
    fn rebuild_index(&mut self) {
        self.added_in.clear();
        for (&k, v) in &self.over {
            if let Some((t, c)) = *v {
                let a = Action::from_index((k % 4) as usize).expect("action index");
                self.added_in.entry(t).or_default().push((k / 4, a, c));
            }
        }
        for v in self.added_in.values_mut() {
            v.sort_by_key(|&(s, a, _)| (s, a.index()));
        }
    }
    fn has_added(&self) -> bool {
        !self.added_in.is_empty()
    }
}

/// The navigability graph.
#[derive(Debug, Clone)]
pub struct NavGraph {
    base: Arc<Base>,
    overlay: Arc<Overlay>,
    headings: u32,
    cell_m: f64,
    edge_count: Arc<OnceLock<usize>>,
}

/// Collects states and edges, then freezes them into an explicit `NavGraph`.
#[derive(Debug)]
pub struct NavGraphBuilder {
    states: Vec<NavState>,
    lookup: HashMap<(Cell, u32), StateId>,
    /// `next[4 s + a]` and its cost, as in `Explicit`.
    next: Vec<u32>,
    cost: Vec<f64>,
    headings: u32,
    cell_m: f64,
}

impl NavGraphBuilder {
    pub fn new(headings: u32, cell_m: f64) -> Self {
        assert!(headings > 0 && cell_m > 0.0);
        NavGraphBuilder { states: Vec::new(), lookup: HashMap::new(), next: Vec::new(), cost: Vec::new(), headings, cell_m }
    }

    /// Add (or find) the state at (cell, heading) with the given pose; returns its id.
    pub fn state(&mut self, cell: Cell, heading: u32, pose: Pose) -> StateId {
        if let Some(&id) = self.lookup.get(&(cell, heading)) {
            return id;
        }
        assert!(self.states.len() < MAX_STATES, "more than {MAX_STATES} states");
        let id = self.states.len() as StateId;
        self.states.push(NavState { cell, heading, pose });
        self.next.extend([NONE; 4]);
        self.cost.extend([0.0; 4]);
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
        self.states.len()
    }

    pub fn state_info(&self, id: StateId) -> NavState {
        self.states[id as usize]
    }

    /// Add an edge; the first edge for a (state, action) pair wins (a deterministic model),
    /// self-loops are dropped (an action that leaves the agent in place is a blocked one).
    /// Returns whether it was added.
    /// Costs must be finite and non-negative (Dijkstra's precondition; the builders check theirs).
    pub fn edge(&mut self, from: StateId, to: StateId, action: Action, cost: f64) -> bool {
        assert!(cost >= 0.0 && cost.is_finite(), "edge cost {cost}: expected finite and >= 0");
        assert!((from as usize) < self.states.len() && (to as usize) < self.states.len(), "edge between unknown states");
        if from == to {
            return false;
        }
        let k = edge_key(from, action) as usize;
        if self.next[k] != NONE {
            return false;
        }
        self.next[k] = to;
        self.cost[k] = cost;
        true
    }

    pub fn finish(self, grid: Option<PlanningGrid>, frame: Option<GridFrame>) -> NavGraph {
        let n = self.states.len();
        // Reverse index by counting sort on the target; sources ascend, then actions, as the
        // forward slots are visited in that order.
        let mut rev_off = vec![0u32; n + 1];
        let mut edges = 0;
        for &t in &self.next {
            if t != NONE {
                rev_off[t as usize + 1] += 1;
                edges += 1;
            }
        }
        for v in 0..n {
            rev_off[v + 1] += rev_off[v];
        }
        let mut fill = rev_off.clone();
        let mut rev = vec![(0u32, 0u8); edges];
        for (k, &t) in self.next.iter().enumerate() {
            if t != NONE {
                rev[fill[t as usize] as usize] = ((k / 4) as u32, (k % 4) as u8);
                fill[t as usize] += 1;
            }
        }
        let mut positions: Vec<Position> = Vec::new();
        let mut cell_pos: HashMap<Cell, usize> = HashMap::new();
        for (i, s) in self.states.iter().enumerate() {
            let k = *cell_pos.entry(s.cell).or_insert_with(|| {
                positions.push(Position { x: s.pose.x, y: s.pose.y, states: Vec::new() });
                positions.len() - 1
            });
            positions[k].states.push(i as StateId);
        }
        let (mut fe, mut fm) = (f64::INFINITY, f64::INFINITY);
        for (k, &t) in self.next.iter().enumerate() {
            if t == NONE {
                continue;
            }
            let a = self.states[k / 4].pose;
            let b = self.states[t as usize].pose;
            let (dx, dy) = ((a.x - b.x).abs(), (a.y - b.y).abs());
            let c = self.cost[k];
            if dx + dy > 0.0 {
                fe = fe.min(c / dx.hypot(dy));
                fm = fm.min(c / (dx + dy));
            }
        }
        // No moving edge at all: the heuristic is 0 (plain Dijkstra).
        let h_scale = [if fe.is_finite() { fe } else { 0.0 }, if fm.is_finite() { fm } else { 0.0 }];
        let base = Explicit {
            states: self.states,
            lookup: self.lookup,
            positions,
            cell_pos,
            next: self.next,
            cost: self.cost,
            rev_off,
            rev,
            edges,
            grid,
            frame,
            h_scale,
        };
        NavGraph::from_base(Base::Explicit(base), self.headings, self.cell_m)
    }
}

/// A* goal data: the goal state, its lattice cell and the active landmarks.
pub struct AStarGoal<'a> {
    state: StateId,
    lattice: Option<lattice::Goal>,
    landmarks: Option<lattice::Active<'a>>,
}

/// The out-edges of one state, at most one per action, in action order (no allocation).
#[derive(Debug, Clone, Copy)]
pub struct EdgeList {
    items: [(Action, StateId, f64); 4],
    len: u8,
    pos: u8,
}

impl EdgeList {
    fn new() -> Self {
        EdgeList { items: [(Action::Forward, 0, 0.0); 4], len: 0, pos: 0 }
    }
    #[inline]
    fn push(&mut self, e: (Action, StateId, f64)) {
        self.items[self.len as usize] = e;
        self.len += 1;
    }
}

impl Iterator for EdgeList {
    type Item = (Action, StateId, f64);
    fn next(&mut self) -> Option<Self::Item> {
        (self.pos < self.len).then(|| {
            self.pos += 1;
            self.items[self.pos as usize - 1]
        })
    }
}

impl NavGraph {
    fn from_base(base: Base, headings: u32, cell_m: f64) -> NavGraph {
        NavGraph { base: Arc::new(base), overlay: Arc::new(Overlay::default()), headings, cell_m, edge_count: Arc::new(OnceLock::new()) }
    }

    pub(crate) fn from_lattice(l: Lattice) -> NavGraph {
        let (h, c) = (l.headings(), l.cell_m());
        Self::from_base(Base::Lattice(l), h, c)
    }

    fn with_overlay(&self, overlay: Overlay) -> NavGraph {
        NavGraph {
            base: self.base.clone(),
            overlay: Arc::new(overlay),
            headings: self.headings,
            cell_m: self.cell_m,
            edge_count: Arc::new(OnceLock::new()),
        }
    }

    /// This graph without the given (state, action) edges: the same states and ids, the same
    /// grid and frame. An agent uses it to correct its map where the world blocked a move the
    /// map allowed (a ledge the static map shows as free floor).
    pub fn without_edges(&self, removed: &HashSet<(StateId, Action)>) -> NavGraph {
        let mut o = (*self.overlay).clone();
        for &(s, a) in removed {
            if (s as usize) < self.state_count() {
                o.over.insert(edge_key(s, a), None);
            }
        }
        o.rebuild_index();
        self.with_overlay(o)
    }

    /// This graph with the given edges (state, action, target, cost) added, or replacing the
    /// edge of that (state, action): what a grid cannot express, such as a one-way drop-off or
    /// a move the engine resolves elsewhere than the grid rule says. Self-loops remove the edge
    /// (an action that leaves the agent in place is a blocked one).
    pub fn with_edges(&self, added: &[(StateId, Action, StateId, f64)]) -> Result<NavGraph, MapError> {
        let n = self.state_count();
        let mut o = (*self.overlay).clone();
        for &(s, a, t, c) in added {
            if s as usize >= n || t as usize >= n {
                return Err(MapError::BadOptions(format!("edge {s} -{a}-> {t}: state out of range (the graph has {n} states)")));
            }
            if !(c >= 0.0 && c.is_finite()) {
                return Err(MapError::BadOptions(format!("edge {s} -{a}-> {t}: cost {c}, expected finite and >= 0")));
            }
            o.over.insert(edge_key(s, a), (s != t).then_some((t, c)));
        }
        o.rebuild_index();
        Ok(self.with_overlay(o))
    }

    /// The graph as a petgraph `DiGraph` (node index = state id), for petgraph's algorithms and
    /// reference checks; this materialises every state and edge.
    pub fn to_petgraph(&self) -> DiGraph<NavState, NavEdge, u32> {
        let n = self.state_count();
        let mut g = DiGraph::with_capacity(n, n * 3);
        for s in 0..n as StateId {
            g.add_node(self.state(s));
        }
        for s in 0..n as StateId {
            for (action, t, cost) in self.edges_from(s) {
                g.add_edge(NodeIndex::new(s as usize), NodeIndex::new(t as usize), NavEdge { action, cost });
            }
        }
        g
    }

    /// Whether this graph is a grid lattice (built from a static map).
    pub fn is_lattice(&self) -> bool {
        matches!(*self.base, Base::Lattice(_))
    }

    pub fn state_count(&self) -> usize {
        match &*self.base {
            Base::Lattice(l) => l.state_count(),
            Base::Explicit(e) => e.states.len(),
        }
    }
    /// Number of edges (counted once, on first use, for a lattice).
    pub fn edge_count(&self) -> usize {
        *self.edge_count.get_or_init(|| match (&*self.base, self.overlay.over.is_empty()) {
            (Base::Explicit(e), true) => e.edges,
            _ => (0..self.state_count() as StateId).map(|s| self.edges_from(s).count()).sum(),
        })
    }
    pub fn headings(&self) -> u32 {
        self.headings
    }
    /// The cell size in metres (the length of a straight step).
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }
    pub fn planning_grid(&self) -> Option<&PlanningGrid> {
        match &*self.base {
            Base::Lattice(l) => Some(l.grid()),
            Base::Explicit(e) => e.grid.as_ref(),
        }
    }
    fn frame(&self) -> Option<GridFrame> {
        match &*self.base {
            Base::Lattice(l) => Some(l.grid().frame),
            Base::Explicit(e) => e.grid.as_ref().map(|g| g.frame).or(e.frame),
        }
    }
    /// Heap bytes held by the graph (base and overlay; shared bases count in full).
    pub fn heap_bytes(&self) -> usize {
        let base = match &*self.base {
            Base::Lattice(l) => l.heap_bytes(),
            Base::Explicit(e) => {
                e.states.capacity() * std::mem::size_of::<NavState>()
                    + e.lookup.capacity() * (std::mem::size_of::<((Cell, u32), StateId)>() + 1)
                    + e.positions.iter().map(|p| std::mem::size_of::<Position>() + p.states.capacity() * 4).sum::<usize>()
                    + e.cell_pos.capacity() * (std::mem::size_of::<(Cell, usize)>() + 1)
                    + e.next.capacity() * 4
                    + e.cost.capacity() * 8
                    + e.rev_off.capacity() * 4
                    + e.rev.capacity() * 8
                    + e.grid.as_ref().map_or(0, |g| g.heap_bytes())
            }
        };
        base + self.overlay.over.capacity() * 32 + self.overlay.added_in.values().map(|v| 24 + v.capacity() * 24).sum::<usize>()
    }
    /// The state `id` (cell, heading, pose). Panics when `id` is out of range.
    pub fn state(&self, id: StateId) -> NavState {
        match &*self.base {
            Base::Lattice(l) => l.state(id),
            Base::Explicit(e) => e.states[id as usize],
        }
    }
    pub fn find(&self, cell: Cell, heading: u32) -> Option<StateId> {
        match &*self.base {
            Base::Lattice(l) => l.find(cell, heading),
            Base::Explicit(e) => e.lookup.get(&(cell, heading)).copied(),
        }
    }

    /// A consistent lower bound on the cost from `s` to `t` (A* heuristic). On a lattice it
    /// knows the headings (a state must turn to face where it goes, and to end in the goal's
    /// heading); on an explicit graph it scales the Euclidean and Manhattan distances by the
    /// smallest cost per metre of its edges. With added overlay edges (which may be shortcuts)
    /// it is 0.
    #[inline]
    pub fn cost_lower_bound(&self, s: StateId, t: StateId) -> f64 {
        if self.overlay.has_added() {
            return 0.0;
        }
        match &*self.base {
            Base::Lattice(l) => l.lower_bound(s, t),
            Base::Explicit(e) => {
                let (a, b) = (e.states[s as usize].pose, e.states[t as usize].pose);
                let (dx, dy) = ((a.x - b.x).abs(), (a.y - b.y).abs());
                (e.h_scale[0] * dx.hypot(dy)).max(e.h_scale[1] * (dx + dy))
            }
        }
    }

    /// `for_each_out` with each target's `cost_lower_bound` to `goal`, as A* needs it (on a plain
    /// lattice the bound comes from the coordinates the move already has).
    #[inline]
    pub fn for_each_out_bounded(&self, s: StateId, goal: &AStarGoal<'_>, mut f: impl FnMut(Action, StateId, f64, f64)) {
        if let (Base::Lattice(l), Some(g), true) = (&*self.base, &goal.lattice, self.overlay.over.is_empty()) {
            return l.for_each_out_bounded(s, g, goal.landmarks.as_ref(), f);
        }
        // With an overlay the edges come from it; the lattice bound still holds when edges
        // were only removed (`astar_goal` drops it when some were added).
        self.for_each_out(s, |a, t, c| f(a, t, c, self.astar_bound(t, goal)));
    }

    /// Landmark distances for A* on a lattice (see `Landmarks`); `None` on an explicit graph.
    /// Valid for this graph and any `without_edges` of it (removing edges only lengthens
    /// paths), not for one with added edges.
    pub fn landmarks(&self, count: usize) -> Option<Landmarks> {
        match &*self.base {
            Base::Lattice(l) if !self.overlay.has_added() => Some(l.landmarks(count)),
            _ => None,
        }
    }

    /// What A* needs of its goal, prepared once per search.
    pub fn astar_goal<'a>(&self, from: StateId, goal: StateId, landmarks: Option<&'a Landmarks>) -> AStarGoal<'a> {
        match (&*self.base, self.overlay.has_added()) {
            (Base::Lattice(l), false) => AStarGoal {
                state: goal,
                lattice: Some(l.goal(goal)),
                landmarks: landmarks.map(|lm| lm.active(from / self.headings, goal / self.headings, 4)),
            },
            _ => AStarGoal { state: goal, lattice: None, landmarks: None },
        }
    }

    /// The lower bound A* uses at `s` toward `goal` (the same as the one `for_each_out_bounded`
    /// passes for a target).
    pub fn astar_bound(&self, s: StateId, goal: &AStarGoal<'_>) -> f64 {
        match (&*self.base, &goal.lattice) {
            (Base::Lattice(l), Some(g)) => l.lower_bound_alt(s, g, goal.landmarks.as_ref()),
            _ => self.cost_lower_bound(s, goal.state),
        }
    }

    /// Calls `f(action, target, cost)` for each out-edge of `s`, in action order.
    #[inline]
    pub fn for_each_out(&self, s: StateId, mut f: impl FnMut(Action, StateId, f64)) {
        if self.overlay.over.is_empty() {
            return self.base_out(s, f);
        }
        let mut slots: [Option<(StateId, f64)>; 4] = [None; 4];
        self.base_out(s, |a, t, c| slots[a.index()] = Some((t, c)));
        for (i, slot) in slots.iter_mut().enumerate() {
            let a = Action::from_index(i).expect("action index");
            if let Some(o) = self.overlay.over.get(&edge_key(s, a)) {
                *slot = *o;
            }
            if let Some((t, c)) = *slot {
                f(a, t, c);
            }
        }
    }

    #[inline]
    fn base_out(&self, s: StateId, mut f: impl FnMut(Action, StateId, f64)) {
        match &*self.base {
            Base::Lattice(l) => l.for_each_out(s, f),
            Base::Explicit(e) => {
                let k = s as usize * 4;
                for (i, a) in Action::ALL.iter().enumerate() {
                    let t = e.next[k + i];
                    if t != NONE {
                        f(*a, t, e.cost[k + i]);
                    }
                }
            }
        }
    }

    /// Calls `f(source, action, cost)` for each in-edge of `t`, ordered by (source, action).
    #[inline]
    pub fn for_each_in(&self, t: StateId, mut f: impl FnMut(StateId, Action, f64)) {
        if self.overlay.over.is_empty() {
            return self.base_in(t, f);
        }
        let mut v: Vec<(StateId, Action, f64)> = Vec::with_capacity(4);
        self.base_in(t, |s, a, c| {
            if !self.overlay.over.contains_key(&edge_key(s, a)) {
                v.push((s, a, c));
            }
        });
        if let Some(added) = self.overlay.added_in.get(&t) {
            v.extend_from_slice(added);
            v.sort_by_key(|&(s, a, _)| (s, a.index()));
        }
        for (s, a, c) in v {
            f(s, a, c);
        }
    }

    #[inline]
    fn base_in(&self, t: StateId, mut f: impl FnMut(StateId, Action, f64)) {
        match &*self.base {
            Base::Lattice(l) => l.for_each_in(t, f),
            Base::Explicit(e) => {
                for &(s, a) in &e.rev[e.rev_off[t as usize] as usize..e.rev_off[t as usize + 1] as usize] {
                    f(s, Action::ALL[a as usize], e.cost[s as usize * 4 + a as usize]);
                }
            }
        }
    }

    /// The edge (state, action): its target and cost, `None` when the action is blocked there.
    pub fn edge(&self, s: StateId, action: Action) -> Option<(StateId, f64)> {
        let mut out = None;
        self.for_each_out(s, |a, t, c| {
            if a == action {
                out = Some((t, c));
            }
        });
        out
    }
    /// The state reached by `action` from `s`, `None` when the action is blocked there.
    pub fn next_state(&self, s: StateId, action: Action) -> Option<StateId> {
        self.edge(s, action).map(|(t, _)| t)
    }
    /// The out-edges of `s` as (action, target, cost), in action order.
    pub fn edges_from(&self, s: StateId) -> EdgeList {
        let mut e = EdgeList::new();
        self.for_each_out(s, |a, t, c| e.push((a, t, c)));
        e
    }

    /// The state for a pose that must lie exactly on the graph: on a map-built graph the pose
    /// must be on the map (`OffMap`) and in a free cell (`Occupied`); on other graphs it must
    /// be within one cell of a state (`NotNearGraph`). The heading is the nearest one there.
    pub fn state_at(&self, pose: &Pose, what: &str) -> Result<StateId, MapError> {
        if !(pose.x.is_finite() && pose.y.is_finite() && pose.yaw.is_finite()) {
            return Err(MapError::NonFinite { what: what.into(), pose: *pose });
        }
        if let Some(g) = self.planning_grid() {
            let c = g.frame.world_to_cell(pose.x, pose.y);
            let [min_x, min_y, max_x, max_y] = g.bounds();
            if !g.in_bounds(c) {
                return Err(MapError::OffMap { what: what.into(), x: pose.x, y: pose.y, min_x, min_y, max_x, max_y });
            }
            let k = if g.is_free(c) { self.position_of(c) } else { None };
            return match k {
                Some(k) => Ok(self.heading_at(k, pose.yaw)),
                None => Err(MapError::Occupied { what: what.into(), x: pose.x, y: pose.y, col: c.col, row: c.row }),
            };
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

    /// Positions are the distinct cells of the graph: on a lattice the rank of a free cell, on
    /// an explicit graph the index of the cell's first state.
    fn position_count(&self) -> usize {
        match &*self.base {
            Base::Lattice(l) => l.grid().free_count(),
            Base::Explicit(e) => e.positions.len(),
        }
    }
    fn position_of(&self, c: Cell) -> Option<usize> {
        match &*self.base {
            Base::Lattice(l) => l.grid().is_free(c).then(|| l.grid().rank(c.row as usize * l.grid().cols + c.col as usize) as usize),
            Base::Explicit(e) => e.cell_pos.get(&c).copied(),
        }
    }
    fn position_xy(&self, k: usize) -> (f64, f64) {
        match &*self.base {
            Base::Lattice(l) => l.position_xy(k),
            Base::Explicit(e) => (e.positions[k].x, e.positions[k].y),
        }
    }

    fn heading_at(&self, k: usize, yaw: f64) -> StateId {
        let want = yaw_to_heading(yaw, self.headings);
        let states = match &*self.base {
            // Every heading exists at every free cell of a lattice.
            Base::Lattice(_) => return k as StateId * self.headings + want,
            Base::Explicit(e) => &e.positions[k].states,
        };
        // Exact heading first (the common case), else the smallest yaw difference.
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
        let count = self.position_count();
        if count == 0 {
            return None;
        }
        if let Some(f) = self.frame() {
            // On a regular grid the cell containing the point has the nearest centre.
            if pose.x.is_finite() && pose.y.is_finite() {
                let c = f.world_to_cell(pose.x, pose.y);
                let dist = |k: usize| {
                    let (x, y) = self.position_xy(k);
                    (x - pose.x).hypot(y - pose.y)
                };
                if let Some(k) = self.position_of(c) {
                    return Some((k, dist(k)));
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
                            if let Some(k) = self.position_of(Cell { col: c.col + dx, row: c.row + dy }) {
                                let d = dist(k);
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
        for k in 0..count {
            let (x, y) = self.position_xy(k);
            let d = (x - pose.x).hypot(y - pose.y);
            if d < best_d {
                best = k;
                best_d = d;
            }
        }
        Some((best, best_d))
    }
}
