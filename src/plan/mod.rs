//! Shortest paths on a `NavGraph`: point-to-point Dijkstra returning states and actions, goal-
//! rooted shortest-path trees (one reverse Dijkstra per goal, cached) so that re-planning toward
//! the same goal is a walk down the tree, and the re-planning policy of the localization
//! baseline (`replan`).
//!
//! petgraph's `algo::dijkstra` returns costs only (and keeps them in a HashMap); here the
//! search runs over the graph's edges (derived on the fly on a lattice) with lazily zeroed `Vec`
//! labels; `shared::SharedPlanner` is the thread-safe planner with a byte-bounded tree cache
//! that the server uses.

pub mod replan;
pub mod shared;

pub use replan::{ReplanConfig, ReplanEvent, ReplanReason, Replanner, ReplannerState};
pub use shared::{PlanRoute, SharedPlanner};

use crate::geometry::{Action, Pose};
use crate::map::{edge_key, Landmarks, MapError, NavGraph, StateId};
use serde::Serialize;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("no path from state {from} at {from_pose} to state {to} at {to_pose}")]
    NoPath { from: StateId, to: StateId, from_pose: Pose, to_pose: Pose },
    #[error("state {id} does not exist (the graph has {count} states)")]
    UnknownState { id: StateId, count: usize },
    #[error(transparent)]
    Map(#[from] MapError),
}

impl crate::util::Classify for PlanError {
    /// No path is a failed task; an unknown state or a bad map or pose is bad input.
    fn is_bad_input(&self) -> bool {
        match self {
            PlanError::NoPath { .. } => false,
            PlanError::UnknownState { .. } => true,
            PlanError::Map(e) => e.is_bad_input(),
        }
    }
}

/// A planned path: `states[0]` is the start, `states[i + 1]` the result of `actions[i]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub states: Vec<StateId>,
    pub actions: Vec<Action>,
    /// Sum of the edge costs.
    pub cost: f64,
    /// Distance travelled in metres (turns add 0).
    pub length_m: f64,
}

impl Plan {
    fn single(s: StateId) -> Plan {
        Plan { states: vec![s], actions: Vec::new(), cost: 0.0, length_m: 0.0 }
    }
}

/// Search buffers that cost nothing until touched: zero means "unreached" in both, so they are
/// allocated zeroed (pages the OS maps on first write) and a search that settles a few hundred
/// states of a 6-million-state lattice touches a few pages, not 80 MB.
struct Labels {
    /// Cost to reach each state, stored as `bits ^ INF_BITS` (so infinity is 0).
    dist: Vec<u64>,
    /// `edge_key + 1` of the edge that reached each state (0 = none).
    via: Vec<u32>,
}

const INF_BITS: u64 = 0x7FF0_0000_0000_0000;

impl Labels {
    fn new(n: usize) -> Self {
        Labels { dist: vec![0; n], via: vec![0; n] }
    }
    #[inline]
    fn dist(&self, v: u32) -> f64 {
        f64::from_bits(self.dist[v as usize] ^ INF_BITS)
    }
    #[inline]
    fn set(&mut self, v: u32, d: f64, via: u32) {
        self.dist[v as usize] = d.to_bits() ^ INF_BITS;
        self.via[v as usize] = via;
    }
}

/// A radix heap over the bit patterns of non-negative f64 keys (which order like the values):
/// a monotone priority queue, as Dijkstra needs (no key below the last popped one), with O(1)
/// push and amortised O(log C) pop. About twice as fast as `BinaryHeap` here.
struct RadixHeap {
    last: u64,
    len: usize,
    buckets: [Vec<(u64, u32)>; 65],
}

impl RadixHeap {
    fn new() -> Self {
        RadixHeap { last: 0, len: 0, buckets: std::array::from_fn(|_| Vec::new()) }
    }
    #[inline]
    fn bucket(last: u64, k: u64) -> usize {
        if k == last {
            0
        } else {
            64 - (k ^ last).leading_zeros() as usize
        }
    }
    #[inline]
    fn push(&mut self, key: f64, v: u32) {
        let k = key.to_bits();
        debug_assert!(key >= 0.0 && k >= self.last, "radix heap keys must be monotone");
        self.buckets[Self::bucket(self.last, k)].push((k, v));
        self.len += 1;
    }
    fn pop(&mut self) -> Option<(f64, u32)> {
        if self.len == 0 {
            return None;
        }
        if self.buckets[0].is_empty() {
            let i = (1..65).find(|&i| !self.buckets[i].is_empty()).expect("len > 0");
            let moved = std::mem::take(&mut self.buckets[i]);
            self.last = moved.iter().map(|e| e.0).min().expect("non-empty");
            for &(k, v) in &moved {
                self.buckets[Self::bucket(self.last, k)].push((k, v));
            }
            // Reuse the allocation of the emptied bucket.
            let mut moved = moved;
            moved.clear();
            self.buckets[i] = moved;
        }
        self.len -= 1;
        self.buckets[0].pop().map(|(k, v)| (f64::from_bits(k), v))
    }
}

/// Forward Dijkstra from `source`; stops when `target` is settled. `via` holds the key + 1 of
/// the edge that reached each state.
fn dijkstra_forward(graph: &NavGraph, source: u32, target: Option<u32>, lab: &mut Labels) {
    let mut heap = RadixHeap::new();
    lab.set(source, 0.0, 0);
    heap.push(0.0, source);
    while let Some((d, v)) = heap.pop() {
        if d > lab.dist(v) {
            continue; // stale entry
        }
        if Some(v) == target {
            break;
        }
        graph.for_each_out(v, |a, u, c| {
            let nd = d + c;
            if nd < lab.dist(u) {
                lab.set(u, nd, edge_key(v, a) + 1);
                heap.push(nd, u);
            }
        });
    }
}

/// Reverse Dijkstra toward `goal` over all states: `via` holds the action index + 1 of the
/// first edge of a cheapest path from each state.
fn dijkstra_reverse(graph: &NavGraph, goal: u32, lab: &mut Labels) {
    let mut heap = RadixHeap::new();
    lab.set(goal, 0.0, 0);
    heap.push(0.0, goal);
    while let Some((d, v)) = heap.pop() {
        if d > lab.dist(v) {
            continue;
        }
        graph.for_each_in(v, |u, a, c| {
            let nd = d + c;
            if nd < lab.dist(u) {
                lab.set(u, nd, a.index() as u32 + 1);
                heap.push(nd, u);
            }
        });
    }
}

/// A*'s labels, one 16-byte slot per state holding what `Labels` keeps in two arrays plus the
/// closed flag: a settled state's neighbours then cost one cache miss each, not three (A* on a
/// large lattice is bound by memory latency). Zeroed lazily like `Labels`.
struct AStarLabels {
    /// [dist bits low, dist bits high (both ^ INF_BITS), edge key + 1, closed]
    slots: Vec<[u32; 4]>,
}

impl AStarLabels {
    fn new(n: usize) -> Self {
        AStarLabels { slots: vec![[0u32; 4]; n] }
    }
    #[inline]
    fn dist(&self, v: u32) -> f64 {
        let s = &self.slots[v as usize];
        f64::from_bits(((s[1] as u64) << 32 | s[0] as u64) ^ INF_BITS)
    }
    #[inline]
    fn set(&mut self, v: u32, d: f64, via: u32) {
        let b = d.to_bits() ^ INF_BITS;
        let s = &mut self.slots[v as usize];
        s[0] = b as u32;
        s[1] = (b >> 32) as u32;
        s[2] = via;
    }
}

/// How much A*'s key favours depth among states of (nearly) equal f: key = g (1 - TIE) + h. On
/// an open lattice many states share the optimal f (every staircase of the same moves costs the
/// same), and with the heuristic's own down-scaling (1 - 1e-9) the shallowest of them would go
/// first, a breadth-first sweep of the whole plateau; this goes deep first. The key equals A*
/// with the heuristic raised by a factor of at most 1 + TIE, so a path is at most TIE (1e-7)
/// relatively dearer than the cheapest; path costs here are sums of a few step and turn costs,
/// whose distinct totals lie much farther apart, so the cost found is the least.
const TIE: f64 = 1e-7;

/// A* with the graph's consistent heuristic, ties toward depth (`TIE`). The popped keys never
/// decrease (up to the tie term), so the radix heap serves here too (keys are clamped to the
/// last popped one).
fn astar(graph: &NavGraph, source: u32, target: u32, landmarks: Option<&Landmarks>, lab: &mut AStarLabels) {
    let goal = graph.astar_goal(source, target, landmarks);
    let mut heap = RadixHeap::new();
    lab.set(source, 0.0, 0);
    heap.push(graph.astar_bound(source, &goal), source);
    while let Some((f, v)) = heap.pop() {
        if lab.slots[v as usize][3] != 0 {
            continue;
        }
        if v == target {
            break;
        }
        lab.slots[v as usize][3] = 1;
        let g = lab.dist(v);
        graph.for_each_out_bounded(v, &goal, |a, u, c, h| {
            let nd = g + c;
            if nd < lab.dist(u) {
                lab.set(u, nd, edge_key(v, a) + 1);
                heap.push((nd * (1.0 - TIE) + h).max(f), u);
            }
        });
    }
}

fn check(graph: &NavGraph, id: StateId) -> Result<(), PlanError> {
    if (id as usize) < graph.state_count() {
        Ok(())
    } else {
        Err(PlanError::UnknownState { id, count: graph.state_count() })
    }
}

fn no_path(graph: &NavGraph, from: StateId, to: StateId) -> PlanError {
    PlanError::NoPath { from, to, from_pose: graph.state(from).pose, to_pose: graph.state(to).pose }
}

/// The search behind a point-to-point query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Search {
    Dijkstra,
    #[value(name = "astar")]
    #[serde(rename = "astar")]
    AStar,
}

/// The cheapest path from `from` to `to` (start == goal gives a one-state path): point-to-
/// point Dijkstra with predecessors.
pub fn shortest_path(graph: &NavGraph, from: StateId, to: StateId) -> Result<Plan, PlanError> {
    shortest_path_with(graph, from, to, Search::Dijkstra)
}

/// Alias of `shortest_path` naming the algorithm.
pub fn dijkstra_path(graph: &NavGraph, from: StateId, to: StateId) -> Result<Plan, PlanError> {
    shortest_path_with(graph, from, to, Search::Dijkstra)
}

/// The same query by A* with the graph's consistent heuristic: the same cost as Dijkstra's
/// path (among several cheapest paths it may pick another), after settling far fewer states
/// on open maps.
pub fn astar_path(graph: &NavGraph, from: StateId, to: StateId) -> Result<Plan, PlanError> {
    shortest_path_with(graph, from, to, Search::AStar)
}

pub fn shortest_path_with(graph: &NavGraph, from: StateId, to: StateId, algo: Search) -> Result<Plan, PlanError> {
    shortest_path_landmarks(graph, from, to, algo, None)
}

/// `shortest_path_with`, A* raising its bound with landmark distances of this graph
/// (`NavGraph::landmarks`; ignored by Dijkstra).
pub fn shortest_path_landmarks(graph: &NavGraph, from: StateId, to: StateId, algo: Search, landmarks: Option<&Landmarks>) -> Result<Plan, PlanError> {
    check(graph, from)?;
    check(graph, to)?;
    if from == to {
        return Ok(Plan::single(from));
    }
    // Both searches leave, per state, the key + 1 of the edge that reached it.
    let (reached, via): (f64, Box<dyn Fn(u32) -> u32>) = match algo {
        Search::Dijkstra => {
            let mut lab = Labels::new(graph.state_count());
            dijkstra_forward(graph, from, Some(to), &mut lab);
            (lab.dist(to), Box::new(move |v| lab.via[v as usize]))
        }
        Search::AStar => {
            let mut lab = AStarLabels::new(graph.state_count());
            astar(graph, from, to, landmarks, &mut lab);
            (lab.dist(to), Box::new(move |v| lab.slots[v as usize][2]))
        }
    };
    if !reached.is_finite() {
        return Err(no_path(graph, from, to));
    }
    // Walk the predecessor edges back from the goal.
    let mut edges = Vec::new();
    let mut v = to;
    while v != from {
        let k = via(v) - 1;
        let (s, a) = (k / 4, Action::ALL[(k % 4) as usize]);
        edges.push((s, a));
        v = s;
    }
    edges.reverse();
    Ok(plan_from_edges(graph, from, &edges))
}

fn plan_from_edges(graph: &NavGraph, from: StateId, edges: &[(StateId, Action)]) -> Plan {
    let mut p = Plan { states: Vec::with_capacity(edges.len() + 1), actions: Vec::with_capacity(edges.len()), cost: 0.0, length_m: 0.0 };
    p.states.push(from);
    for &(s, a) in edges {
        let (t, c) = graph.edge(s, a).expect("a path edge exists");
        p.states.push(t);
        p.actions.push(a);
        p.cost += c;
        if matches!(a, Action::Forward | Action::Backward) {
            p.length_m += c;
        }
    }
    p
}

/// Costs of the cheapest paths from `from` to every state (infinity when unreachable).
pub fn distances_from(graph: &NavGraph, from: StateId) -> Result<Vec<f64>, PlanError> {
    check(graph, from)?;
    let mut lab = Labels::new(graph.state_count());
    dijkstra_forward(graph, from, None, &mut lab);
    Ok((0..graph.state_count() as u32).map(|v| lab.dist(v)).collect())
}

/// The shortest-path tree rooted at a goal: for every state, its cost to the goal and the
/// first action of a cheapest path. Built by one Dijkstra on the reversed graph; 9 bytes per
/// state.
#[derive(Debug, Clone)]
pub struct GoalTree {
    goal: StateId,
    /// Encoded as in `Labels` (0 = unreachable).
    dist: Vec<u64>,
    /// Action index + 1 of the first edge toward the goal (0 at the goal / unreachable).
    next: Vec<u8>,
}

impl GoalTree {
    pub fn build(graph: &NavGraph, goal: StateId) -> Result<GoalTree, PlanError> {
        check(graph, goal)?;
        let mut lab = Labels::new(graph.state_count());
        dijkstra_reverse(graph, goal, &mut lab);
        let next = lab.via.iter().map(|&a| a as u8).collect();
        Ok(GoalTree { goal, dist: lab.dist, next })
    }

    pub fn goal(&self) -> StateId {
        self.goal
    }

    /// Heap bytes of the tree (what a cache bounded by bytes counts).
    pub fn heap_bytes(&self) -> usize {
        self.dist.capacity() * 8 + self.next.capacity()
    }

    /// Cost from `s` to the goal, `None` when the goal cannot be reached from `s`.
    pub fn cost_to_goal(&self, s: StateId) -> Option<f64> {
        self.dist.get(s as usize).map(|&d| f64::from_bits(d ^ INF_BITS)).filter(|d| d.is_finite())
    }

    /// The first action of a cheapest path from `s` and the state it leads to.
    pub fn next(&self, graph: &NavGraph, s: StateId) -> Option<(Action, StateId)> {
        let a = *self.next.get(s as usize)?;
        if a == 0 {
            return None;
        }
        let a = Action::ALL[a as usize - 1];
        graph.next_state(s, a).map(|t| (a, t))
    }

    /// The whole path from `s` to the goal: a walk down the tree.
    pub fn path_from(&self, graph: &NavGraph, s: StateId) -> Result<Plan, PlanError> {
        check(graph, s)?;
        if s == self.goal {
            return Ok(Plan::single(s));
        }
        if self.cost_to_goal(s).is_none() {
            return Err(no_path(graph, s, self.goal));
        }
        let mut edges = Vec::new();
        let mut v = s;
        while v != self.goal {
            let (a, t) = self.next(graph, v).expect("a reachable state has a tree edge");
            edges.push((v, a));
            v = t;
        }
        Ok(plan_from_edges(graph, s, &edges))
    }
}

/// An LRU cache of goal trees keyed by goal state, bounded by a tree count and by bytes (a tree
/// of a 6.6-million-state lattice takes ~60 MB). A tree larger than the byte budget is handed
/// out without being kept.
#[derive(Debug)]
pub struct GoalTreeCache {
    capacity: usize,
    max_bytes: usize,
    bytes: usize,
    /// Most recently used last.
    trees: Vec<Arc<GoalTree>>,
}

/// The byte budget of `GoalTreeCache::new`.
pub const DEFAULT_TREE_CACHE_BYTES: usize = 512 << 20;

impl GoalTreeCache {
    pub fn new(capacity: usize) -> Self {
        Self::with_budget(capacity, DEFAULT_TREE_CACHE_BYTES)
    }

    pub fn with_budget(capacity: usize, max_bytes: usize) -> Self {
        GoalTreeCache { capacity: capacity.max(1), max_bytes, bytes: 0, trees: Vec::new() }
    }

    /// The cached tree toward `goal` (made most recent), without building one.
    pub fn lookup(&mut self, goal: StateId) -> Option<Arc<GoalTree>> {
        let i = self.trees.iter().position(|t| t.goal == goal)?;
        let t = self.trees.remove(i);
        self.trees.push(t.clone());
        Some(t)
    }

    /// Keep `tree` (replacing one toward the same goal), evicting the least recently used
    /// until both bounds hold.
    pub fn insert(&mut self, tree: Arc<GoalTree>) {
        if let Some(i) = self.trees.iter().position(|t| t.goal == tree.goal) {
            self.bytes -= self.trees.remove(i).heap_bytes();
        }
        let b = tree.heap_bytes();
        if b > self.max_bytes {
            return;
        }
        while !self.trees.is_empty() && (self.trees.len() >= self.capacity || self.bytes + b > self.max_bytes) {
            self.bytes -= self.trees.remove(0).heap_bytes();
        }
        self.bytes += b;
        self.trees.push(tree);
    }

    /// The tree toward `goal`, built on first use.
    pub fn get(&mut self, graph: &NavGraph, goal: StateId) -> Result<Arc<GoalTree>, PlanError> {
        if let Some(t) = self.lookup(goal) {
            return Ok(t);
        }
        let t = Arc::new(GoalTree::build(graph, goal)?);
        self.insert(t.clone());
        Ok(t)
    }

    pub fn len(&self) -> usize {
        self.trees.len()
    }
    pub fn is_empty(&self) -> bool {
        self.trees.is_empty()
    }
    /// Bytes of the trees held.
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

/// A graph with its goal-tree cache: `plan` re-plans toward a goal by walking its tree.
#[derive(Debug)]
pub struct Planner {
    graph: Arc<NavGraph>,
    cache: GoalTreeCache,
}

impl Planner {
    pub fn new(graph: Arc<NavGraph>) -> Self {
        Planner { graph, cache: GoalTreeCache::new(8) }
    }
    pub fn with_cache(graph: Arc<NavGraph>, capacity: usize) -> Self {
        Planner { graph, cache: GoalTreeCache::new(capacity) }
    }
    pub fn graph(&self) -> &Arc<NavGraph> {
        &self.graph
    }
    /// The cheapest path from `from` to `to` through the cached tree of `to`.
    pub fn plan(&mut self, from: StateId, to: StateId) -> Result<Plan, PlanError> {
        let tree = self.cache.get(&self.graph, to)?;
        tree.path_from(&self.graph, from)
    }
    pub fn tree(&mut self, goal: StateId) -> Result<Arc<GoalTree>, PlanError> {
        self.cache.get(&self.graph, goal)
    }
}

/// One path point of a report (degrees at the edge).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct PathPoint {
    pub state: StateId,
    pub x: f64,
    pub y: f64,
    pub yaw_deg: f64,
}

/// The result of planning between two poses: the `vloc plan --json` and `POST /plan` body.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct PlanReport {
    pub from_state: StateId,
    pub to_state: StateId,
    pub actions: Vec<String>,
    pub path: Vec<PathPoint>,
    pub length_m: f64,
}

impl PlanReport {
    pub fn new(graph: &NavGraph, plan: &Plan) -> PlanReport {
        PlanReport {
            from_state: plan.states[0],
            to_state: *plan.states.last().expect("a plan has a state"),
            actions: plan.actions.iter().map(|a| a.as_str().to_string()).collect(),
            path: plan
                .states
                .iter()
                .map(|&s| {
                    let p = graph.state(s).pose;
                    PathPoint { state: s, x: p.x, y: p.y, yaw_deg: p.yaw_deg() }
                })
                .collect(),
            length_m: plan.length_m,
        }
    }
}

/// The graph state of a start pose: strict like a goal (off the map is an error), except that a
/// start in an occupied cell is snapped to the nearest free state (an estimate can graze a wall).
pub fn start_state(graph: &NavGraph, from: &Pose) -> Result<StateId, MapError> {
    match graph.state_at(from, "start") {
        Err(MapError::Occupied { .. }) => graph.snap(from),
        r => r,
    }
}

/// Plan between two world poses. The goal must be a free graph state (`OffMap`, `Occupied`,
/// `NotNearGraph` otherwise); the start must be on the map, and a start in an occupied cell is
/// snapped to the nearest free state (a robot's pose estimate can graze a wall).
pub fn plan_between(graph: &NavGraph, from: &Pose, to: &Pose) -> Result<(Plan, PlanReport), PlanError> {
    plan_between_with(graph, from, to, Search::Dijkstra)
}

/// `plan_between` with the search to use.
pub fn plan_between_with(graph: &NavGraph, from: &Pose, to: &Pose, search: Search) -> Result<(Plan, PlanReport), PlanError> {
    let to_state = graph.state_at(to, "goal")?;
    let from_state = start_state(graph, from)?;
    let plan = shortest_path_with(graph, from_state, to_state, search)?;
    let report = PlanReport::new(graph, &plan);
    Ok((plan, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Cell;
    use crate::map::{ActionCosts, NavGraphBuilder};

    /// A line of cells 0..n facing +x with forward edges only, plus one isolated state.
    fn line(n: i64) -> NavGraph {
        let f = crate::geometry::GridFrame::new(0.0, 0.0, 1.0);
        let mut b = NavGraphBuilder::new(4, 1.0);
        for c in 0..n {
            b.grid_state(&f, Cell { col: c, row: 0 }, 0);
        }
        for c in 0..n - 1 {
            b.edge(c as u32, c as u32 + 1, Action::Forward, 1.0);
        }
        b.grid_state(&f, Cell { col: 0, row: 5 }, 0);
        let _ = ActionCosts::for_cell(1.0);
        b.finish(None, Some(f))
    }

    #[test]
    fn path_tree_and_errors_on_a_line() {
        let g = line(6);
        let p = shortest_path(&g, 1, 4).unwrap();
        assert_eq!(p.states, vec![1, 2, 3, 4]);
        assert_eq!(p.actions, vec![Action::Forward; 3]);
        assert_eq!(p.length_m, 3.0);
        assert_eq!(shortest_path(&g, 2, 2).unwrap().states, vec![2]);
        let e = shortest_path(&g, 4, 1).unwrap_err().to_string();
        assert!(e.contains("no path from state 4 at (4.500, 0.500"), "{e}");
        assert!(matches!(shortest_path(&g, 0, 99), Err(PlanError::UnknownState { id: 99, .. })));
        let t = GoalTree::build(&g, 4).unwrap();
        assert_eq!(t.path_from(&g, 1).unwrap(), p);
        assert_eq!(t.cost_to_goal(0), Some(4.0));
        assert_eq!(t.cost_to_goal(5), None);
        assert_eq!(t.next(&g, 3), Some((Action::Forward, 4)));
        assert!(matches!(t.path_from(&g, 6), Err(PlanError::NoPath { .. })));
    }

    #[test]
    fn lru_keeps_the_recent_goals() {
        let g = Arc::new(line(6));
        let mut c = GoalTreeCache::new(2);
        let a = c.get(&g, 3).unwrap();
        c.get(&g, 4).unwrap();
        assert!(Arc::ptr_eq(&a, &c.get(&g, 3).unwrap()));
        c.get(&g, 5).unwrap(); // evicts 4, the least recently used
        assert_eq!(c.len(), 2);
        assert!(Arc::ptr_eq(&a, &c.get(&g, 3).unwrap()));
    }
}
