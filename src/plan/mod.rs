//! Shortest paths on a `NavGraph`: point-to-point Dijkstra returning states and actions, goal-
//! rooted shortest-path trees (one reverse Dijkstra per goal, cached) so that re-planning toward
//! the same goal is a walk down the tree, and the re-planning policy of the localization
//! baseline (`replan`).
//!
//! petgraph's `algo::dijkstra` returns costs only (and keeps them in a HashMap); here the
//! search runs over the graph's CSR arrays with `Vec` distances and predecessor edges.

pub mod bench;
pub mod replan;

pub use replan::{ReplanConfig, ReplanEvent, ReplanReason, Replanner};

use crate::geometry::{Action, Pose};
use crate::map::{Csr, MapError, NavGraph, StateId};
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

const NONE: u32 = u32::MAX;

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

/// Dijkstra over a CSR from `source`; stops when `target` is settled. `dist` must come in as
/// all-infinity and `via` as all-NONE; on return they hold the costs and the CSR slot of the
/// edge that reached each node (NONE for the source / unreached).
fn dijkstra_csr(csr: &Csr, source: u32, target: Option<u32>, dist: &mut [f64], via: &mut [u32]) {
    let mut heap = RadixHeap::new();
    dist[source as usize] = 0.0;
    heap.push(0.0, source);
    while let Some((d, v)) = heap.pop() {
        if d > dist[v as usize] {
            continue; // stale entry
        }
        if Some(v) == target {
            break;
        }
        for k in csr.range(v) {
            let u = csr.nodes[k];
            let nd = d + csr.costs[k];
            if nd < dist[u as usize] {
                dist[u as usize] = nd;
                via[u as usize] = k as u32;
                heap.push(nd, u);
            }
        }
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

/// A* over the forward CSR with the graph's consistent heuristic. With a consistent heuristic
/// the popped f values never decrease, so the radix heap serves here too (keys are clamped to
/// the last popped f against rounding).
fn astar_csr(graph: &NavGraph, source: u32, target: u32, dist: &mut [f64], via: &mut [u32]) {
    let csr = graph.forward_csr();
    let mut closed = vec![false; dist.len()];
    let mut heap = RadixHeap::new();
    dist[source as usize] = 0.0;
    heap.push(graph.cost_lower_bound(source, target), source);
    while let Some((f, v)) = heap.pop() {
        if closed[v as usize] {
            continue;
        }
        if v == target {
            break;
        }
        closed[v as usize] = true;
        let g = dist[v as usize];
        for k in csr.range(v) {
            let u = csr.nodes[k];
            let nd = g + csr.costs[k];
            if nd < dist[u as usize] {
                dist[u as usize] = nd;
                via[u as usize] = k as u32;
                heap.push((nd + graph.cost_lower_bound(u, target)).max(f), u);
            }
        }
    }
}

/// The search behind a point-to-point query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Search {
    Dijkstra,
    AStar,
}

/// The cheapest path from `from` to `to` (start == goal gives a one-state path): point-to-
/// point Dijkstra with predecessors. (A* is available through `shortest_path_with`; on grid
/// maps with turn costs its heuristic leaves most states on the f-plateau, see the bench.)
pub fn shortest_path(graph: &NavGraph, from: StateId, to: StateId) -> Result<Plan, PlanError> {
    shortest_path_with(graph, from, to, Search::Dijkstra)
}

/// Alias of `shortest_path` naming the algorithm.
pub fn dijkstra_path(graph: &NavGraph, from: StateId, to: StateId) -> Result<Plan, PlanError> {
    shortest_path_with(graph, from, to, Search::Dijkstra)
}

/// The same query by A* with the graph's consistent heuristic.
pub fn astar_path(graph: &NavGraph, from: StateId, to: StateId) -> Result<Plan, PlanError> {
    shortest_path_with(graph, from, to, Search::AStar)
}

pub fn shortest_path_with(graph: &NavGraph, from: StateId, to: StateId, algo: Search) -> Result<Plan, PlanError> {
    check(graph, from)?;
    check(graph, to)?;
    if from == to {
        return Ok(Plan::single(from));
    }
    let n = graph.state_count();
    let (mut dist, mut via) = (vec![f64::INFINITY; n], vec![NONE; n]);
    let csr = graph.forward_csr();
    match algo {
        Search::Dijkstra => dijkstra_csr(csr, from, Some(to), &mut dist, &mut via),
        Search::AStar => astar_csr(graph, from, to, &mut dist, &mut via),
    }
    if !dist[to as usize].is_finite() {
        return Err(no_path(graph, from, to));
    }
    // Walk the predecessor edges back from the goal. In the forward CSR edge slot k belongs to
    // the source whose range contains it; keep the sources by walking the path in reverse.
    let mut edges = Vec::new();
    let mut v = to;
    while v != from {
        let k = via[v as usize];
        edges.push(k);
        v = source_of(csr, k);
    }
    edges.reverse();
    Ok(plan_from_edges(graph, from, &edges))
}

/// The source node of forward-CSR slot `k` (binary search over the offsets).
fn source_of(csr: &Csr, k: u32) -> u32 {
    (csr.offsets.partition_point(|&o| o <= k) - 1) as u32
}

fn plan_from_edges(graph: &NavGraph, from: StateId, edges: &[u32]) -> Plan {
    let csr = graph.forward_csr();
    let mut p = Plan { states: Vec::with_capacity(edges.len() + 1), actions: Vec::with_capacity(edges.len()), cost: 0.0, length_m: 0.0 };
    p.states.push(from);
    for &k in edges {
        let a = graph.edge_action(k);
        let c = csr.costs[k as usize];
        p.states.push(csr.nodes[k as usize]);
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
    let n = graph.state_count();
    let (mut dist, mut via) = (vec![f64::INFINITY; n], vec![NONE; n]);
    dijkstra_csr(graph.forward_csr(), from, None, &mut dist, &mut via);
    Ok(dist)
}

/// The shortest-path tree rooted at a goal: for every state, its cost to the goal and the
/// first edge of a cheapest path. Built by one Dijkstra on the reversed graph.
#[derive(Debug, Clone)]
pub struct GoalTree {
    goal: StateId,
    dist: Vec<f64>,
    /// Forward-CSR edge slot leaving each state toward the goal (NONE at the goal/unreachable).
    next: Vec<u32>,
}

impl GoalTree {
    pub fn build(graph: &NavGraph, goal: StateId) -> Result<GoalTree, PlanError> {
        check(graph, goal)?;
        let n = graph.state_count();
        let (mut dist, mut via) = (vec![f64::INFINITY; n], vec![NONE; n]);
        let rev = graph.reverse_csr();
        dijkstra_csr(rev, goal, None, &mut dist, &mut via);
        // `via[v]` is a reverse-CSR slot; its forward edge leaves v toward the goal.
        let next = via.iter().map(|&k| if k == NONE { NONE } else { rev.edge[k as usize] }).collect();
        Ok(GoalTree { goal, dist, next })
    }

    pub fn goal(&self) -> StateId {
        self.goal
    }

    /// Cost from `s` to the goal, `None` when the goal cannot be reached from `s`.
    pub fn cost_to_goal(&self, s: StateId) -> Option<f64> {
        self.dist.get(s as usize).copied().filter(|d| d.is_finite())
    }

    /// The first action of a cheapest path from `s` and the state it leads to.
    pub fn next(&self, graph: &NavGraph, s: StateId) -> Option<(Action, StateId)> {
        let k = *self.next.get(s as usize)?;
        (k != NONE).then(|| (graph.edge_action(k), graph.forward_csr().nodes[k as usize]))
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
            let k = self.next[v as usize];
            edges.push(k);
            v = graph.forward_csr().nodes[k as usize];
        }
        Ok(plan_from_edges(graph, s, &edges))
    }
}

/// A small LRU cache of goal trees keyed by goal state.
#[derive(Debug)]
pub struct GoalTreeCache {
    capacity: usize,
    /// Most recently used last.
    trees: Vec<Arc<GoalTree>>,
}

impl GoalTreeCache {
    pub fn new(capacity: usize) -> Self {
        GoalTreeCache { capacity: capacity.max(1), trees: Vec::new() }
    }

    /// The tree toward `goal`, built on first use.
    pub fn get(&mut self, graph: &NavGraph, goal: StateId) -> Result<Arc<GoalTree>, PlanError> {
        if let Some(i) = self.trees.iter().position(|t| t.goal == goal) {
            let t = self.trees.remove(i);
            self.trees.push(t.clone());
            return Ok(t);
        }
        let t = Arc::new(GoalTree::build(graph, goal)?);
        if self.trees.len() == self.capacity {
            self.trees.remove(0);
        }
        self.trees.push(t.clone());
        Ok(t)
    }

    pub fn len(&self) -> usize {
        self.trees.len()
    }
    pub fn is_empty(&self) -> bool {
        self.trees.is_empty()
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
    let to_state = graph.state_at(to, "goal")?;
    let from_state = start_state(graph, from)?;
    let plan = shortest_path(graph, from_state, to_state)?;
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
