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

/// A measured time: wall clock and this thread's CPU time (the latter excludes the time the
/// thread was descheduled, which on shared cores is the stable figure), in milliseconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timing {
    pub wall_ms: f64,
    pub cpu_ms: f64,
}

/// Figures for one graph size. Cold figures are medians over the repeats; re-plan and snap
/// figures are means per call.
#[derive(Debug, Clone, Serialize)]
pub struct PlanBenchRow {
    pub states: usize,
    pub edges: usize,
    pub build: Timing,
    /// Point-to-point Dijkstra between opposite corners.
    pub dijkstra_cold: Timing,
    /// Point-to-point A* between the same corners.
    pub astar_cold: Timing,
    /// Full reverse Dijkstra building the goal tree.
    pub goal_tree: Timing,
    /// petgraph `algo::dijkstra` from the same start to all nodes.
    pub petgraph_all: Timing,
    /// A whole re-plan through the cached tree from a random state.
    pub replan: Timing,
    /// Mean actions in those re-planned paths.
    pub replan_path_len: f64,
    /// Snapping a random pose to the graph.
    pub snap: Timing,
}

use crate::util::thread_cpu_ms;

/// Time `f` once.
fn time<T>(f: impl FnOnce() -> T) -> (T, Timing) {
    let (w, c) = (Instant::now(), thread_cpu_ms());
    let out = f();
    let t = Timing { wall_ms: w.elapsed().as_secs_f64() * 1e3, cpu_ms: thread_cpu_ms() - c };
    (out, t)
}

fn median_t(v: &[Timing]) -> Timing {
    let mut w: Vec<f64> = v.iter().map(|t| t.wall_ms).collect();
    let mut c: Vec<f64> = v.iter().map(|t| t.cpu_ms).collect();
    w.sort_by(f64::total_cmp);
    c.sort_by(f64::total_cmp);
    Timing { wall_ms: w[w.len() / 2], cpu_ms: c[c.len() / 2] }
}

fn per_call(t: Timing, n: usize) -> Timing {
    Timing { wall_ms: t.wall_ms / n as f64, cpu_ms: t.cpu_ms / n as f64 }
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

/// Run the benchmark for each size; `repeats` cold runs per figure, `replans` re-plans.
pub fn run(sizes: &[usize], repeats: usize, replans: usize, mut progress: impl FnMut(&PlanBenchRow)) -> Vec<PlanBenchRow> {
    let mut rows = Vec::new();
    for &n in sizes {
        let (g, build) = time(|| synthetic_graph(n, 7));
        let side = g.planning_grid().expect("map graph").cols as f64;
        let start = g.snap(&Pose::new(0.5, 0.5, 0.0, 0.0)).expect("start");
        let goal = g.snap(&Pose::new(side - 0.5, side - 0.5, 0.0, 0.0)).expect("goal");
        let (mut cold, mut astar, mut tree_t, mut pg) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut tree = None;
        for _ in 0..repeats.max(1) {
            let (p, t) = time(|| dijkstra_path(&g, start, goal).expect("corners are connected"));
            cold.push(t);
            let (q, t) = time(|| astar_path(&g, start, goal).expect("corners are connected"));
            astar.push(t);
            assert!((p.cost - q.cost).abs() < 1e-9, "A* and Dijkstra disagree");
            let (tr, t) = time(|| GoalTree::build(&g, goal).expect("tree"));
            tree_t.push(t);
            tree = Some(tr);
            let (d, t) = time(|| petgraph::algo::dijkstra(g.graph(), NodeIndex::new(start as usize), None, |e| e.weight().cost));
            pg.push(t);
            std::hint::black_box(d);
        }
        let tree = tree.expect("built");
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let froms: Vec<u32> = (0..replans.max(1)).map(|_| rng.random_range(0..g.state_count() as u32)).collect();
        let (len, t) = time(|| froms.iter().filter_map(|&s| tree.path_from(&g, s).ok()).map(|p| p.actions.len()).sum::<usize>());
        let replan = per_call(t, froms.len());
        let poses: Vec<Pose> = (0..1000)
            .map(|_| Pose::new(rng.random_range(0.0..side), rng.random_range(0.0..side), 0.0, rng.random_range(-3.1..3.1)))
            .collect();
        let (_, t) = time(|| {
            for p in &poses {
                std::hint::black_box(g.snap(p).expect("snap"));
            }
        });
        let row = PlanBenchRow {
            states: g.state_count(),
            edges: g.edge_count(),
            build,
            dijkstra_cold: median_t(&cold),
            astar_cold: median_t(&astar),
            goal_tree: median_t(&tree_t),
            petgraph_all: median_t(&pg),
            replan,
            replan_path_len: len as f64 / froms.len() as f64,
            snap: per_call(t, poses.len()),
        };
        progress(&row);
        rows.push(row);
    }
    rows
}
