//! The planner benchmark behind `vloc bench plan`: cold Dijkstra on synthetic maps of 10k, 100k
//! and 1M states, goal-tree builds and re-plans through a cached tree, next to petgraph's
//! `algo::dijkstra` (costs only) on the same graph for reference.

use super::{astar_path, dijkstra_path, GoalTree};
use crate::geometry::Pose;
use crate::map::{from_static_map, MapGraphOptions, MapMeta, MapMode, NavGraph, StaticMap};
use petgraph::graph::NodeIndex;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;

/// Figures for one graph size (times in milliseconds).
#[derive(Debug, Clone, Serialize)]
pub struct PlanBenchRow {
    pub states: usize,
    pub edges: usize,
    pub build_ms: f64,
    /// Point-to-point Dijkstra between opposite corners (median).
    pub dijkstra_cold_ms: f64,
    /// Point-to-point A* between the same corners (median).
    pub astar_cold_ms: f64,
    /// Full reverse Dijkstra building the goal tree (median).
    pub goal_tree_ms: f64,
    /// petgraph `algo::dijkstra` from the same start to all nodes (median).
    pub petgraph_all_ms: f64,
    /// A whole re-plan through the cached tree from a random state (mean).
    pub replan_ms: f64,
    /// Mean actions in those re-planned paths.
    pub replan_path_len: f64,
    /// Snapping a random pose to the graph (mean).
    pub snap_ms: f64,
}

/// A square map with about `states / 4` free cells: random 3x3 obstacle blocks on ~10 % of it,
/// so the search has walls to go around. Deterministic in `seed`.
pub fn synthetic_graph(states: usize, seed: u64) -> NavGraph {
    let side = ((states as f64 / 4.0 / 0.9).sqrt()).ceil() as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut gray = vec![254u8; side * side];
    let blocks = side * side / 90;
    for _ in 0..blocks {
        let (bx, by) = (rng.random_range(0..side), rng.random_range(0..side));
        for y in by..(by + 3).min(side) {
            for x in bx..(bx + 3).min(side) {
                gray[y * side + x] = 0;
            }
        }
    }
    // Keep the corners free so that start and goal exist.
    for &(x, y) in &[(0, 0), (side - 1, side - 1)] {
        gray[y * side + x] = 254;
    }
    let meta = MapMeta { image: "synthetic".into(), resolution: 1.0, origin: [0.0, 0.0, 0.0], negate: false, occupied_thresh: 0.65, free_thresh: 0.196, mode: MapMode::Trinary };
    let map = StaticMap::from_gray(meta, side, side, &gray);
    from_static_map(&map, &MapGraphOptions::default()).expect("synthetic map builds")
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Run the benchmark for each size; `repeats` cold runs per figure, `replans` re-plans.
pub fn run(sizes: &[usize], repeats: usize, replans: usize, mut progress: impl FnMut(&PlanBenchRow)) -> Vec<PlanBenchRow> {
    let mut rows = Vec::new();
    for &n in sizes {
        let t = Instant::now();
        let g = synthetic_graph(n, 7);
        let build_ms = ms(t);
        let side = g.planning_grid().expect("map graph").cols as f64;
        let start = g.snap(&Pose::new(0.5, 0.5, 0.0, 0.0)).expect("start");
        let goal = g.snap(&Pose::new(side - 0.5, side - 0.5, 0.0, 0.0)).expect("goal");
        let mut cold = Vec::new();
        let mut astar = Vec::new();
        let mut tree_t = Vec::new();
        let mut pg = Vec::new();
        let mut tree = None;
        for _ in 0..repeats.max(1) {
            let t = Instant::now();
            let p = dijkstra_path(&g, start, goal).expect("corners are connected");
            cold.push(ms(t));
            let t = Instant::now();
            let q = astar_path(&g, start, goal).expect("corners are connected");
            astar.push(ms(t));
            assert!((p.cost - q.cost).abs() < 1e-9, "A* and Dijkstra disagree");
            let t = Instant::now();
            tree = Some(GoalTree::build(&g, goal).expect("tree"));
            tree_t.push(ms(t));
            let t = Instant::now();
            let d = petgraph::algo::dijkstra(g.graph(), NodeIndex::new(start as usize), None, |e| e.weight().cost);
            pg.push(ms(t));
            std::hint::black_box(d);
        }
        let tree = tree.expect("built");
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let froms: Vec<u32> = (0..replans.max(1)).map(|_| rng.random_range(0..g.state_count() as u32)).collect();
        let t = Instant::now();
        let mut len = 0usize;
        for &s in &froms {
            if let Ok(p) = tree.path_from(&g, s) {
                len += p.actions.len();
            }
        }
        let replan_ms = ms(t) / froms.len() as f64;
        let poses: Vec<Pose> = (0..1000).map(|_| Pose::new(rng.random_range(0.0..side), rng.random_range(0.0..side), 0.0, rng.random_range(-3.1..3.1))).collect();
        let t = Instant::now();
        for p in &poses {
            std::hint::black_box(g.snap(p).expect("snap"));
        }
        let snap_ms = ms(t) / poses.len() as f64;
        let row = PlanBenchRow {
            states: g.state_count(),
            edges: g.edge_count(),
            build_ms,
            dijkstra_cold_ms: median(cold),
            astar_cold_ms: median(astar),
            goal_tree_ms: median(tree_t),
            petgraph_all_ms: median(pg),
            replan_ms,
            replan_path_len: len as f64 / froms.len() as f64,
            snap_ms,
        };
        progress(&row);
        rows.push(row);
    }
    rows
}
