//! The planner benchmark behind `vloc bench plan`: cold Dijkstra on synthetic maps of 10k, 100k
//! and 1M states, goal-tree builds and re-plans through a cached tree, next to petgraph's
//! `algo::dijkstra` (costs only) on the same graph for reference; and `run_map`, the same on a
//! real map file with memory, BFS checks and the server's cold and cached answers.

use crate::plan::{astar_path, dijkstra_path, GoalTree};
use crate::geometry::Pose;
use crate::map::{from_static_map, MapGraphOptions, MapMeta, MapMode, NavGraph, StaticMap};
use petgraph::graph::NodeIndex;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

pub use super::stats::Timing;
use super::stats::{median_timing as median_t, timed as time};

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

fn per_call(t: Timing, n: usize) -> Timing {
    t.per(n)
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
        let pg_graph = g.to_petgraph();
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
            let (d, t) = time(|| petgraph::algo::dijkstra(&pg_graph, NodeIndex::new(start as usize), None, |e| e.weight().cost));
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
        drop(pg_graph);
        progress(&row);
        rows.push(row);
    }
    rows
}

/// Options of the real-map benchmark.
#[derive(Debug, Clone)]
pub struct MapBenchOptions {
    pub graph: MapGraphOptions,
    /// Random far start/goal pairs (cold searches and cold service plans).
    pub pairs: usize,
    /// Re-plans through one cached tree.
    pub replans: usize,
    /// Also build the materialised reference graph and compare (memory, time, costs).
    pub compare_explicit: bool,
    pub seed: u64,
}

/// One cold query: a random far pair, each search's time and the costs found.
#[derive(Debug, Clone, Serialize)]
pub struct PairRow {
    pub from: u32,
    pub to: u32,
    pub straight_m: f64,
    pub length_m: f64,
    pub cost: f64,
    /// Translation length by a breadth-first search over the free cells (independent of the
    /// graph code): the plan's length must equal it unless turns made a longer path cheaper.
    pub bfs_length_m: f64,
    pub dijkstra: Timing,
    pub astar: Timing,
    /// The server's path for a goal without a tree: the search, the report and its JSON.
    pub service_cold: Timing,
    pub path_states: usize,
}

/// Figures for one real map.
#[derive(Debug, Clone, Serialize)]
pub struct MapBenchReport {
    pub map: String,
    pub width: usize,
    pub height: usize,
    pub free_cells: usize,
    pub states: usize,
    pub edges: usize,
    pub load: Timing,
    pub build: Timing,
    pub graph_bytes: usize,
    pub graph_bytes_per_free_cell: f64,
    /// Peak RSS after loading and building (MiB).
    pub peak_rss_after_build_mib: f64,
    pub pairs: Vec<PairRow>,
    pub dijkstra_p50: Timing,
    pub astar_p50: Timing,
    pub service_cold_p50: Timing,
    /// The service planner's set-up (landmark distances for A*) and their bytes.
    pub service_setup: Timing,
    pub landmark_bytes: usize,
    pub goal_tree_build: Timing,
    pub goal_tree_bytes: usize,
    /// Re-plans through the cached tree: path walk, and the server's whole answer (lookup,
    /// walk, report, JSON), medians per call.
    pub replan_p50: Timing,
    pub service_cached_p50: Timing,
    pub replan_path_len: f64,
    /// Peak RSS at the end of the lattice figures (MiB).
    pub peak_rss_mib: f64,
    pub explicit: Option<ExplicitRow>,
}

/// The materialised reference graph on the same map.
#[derive(Debug, Clone, Serialize)]
pub struct ExplicitRow {
    pub build: Timing,
    pub graph_bytes: usize,
    pub dijkstra_p50: Timing,
    /// Pairs whose Dijkstra path (states and actions) equals the lattice's.
    pub same_paths: usize,
    pub peak_rss_mib: f64,
}

fn median_of(rows: &[PairRow], f: impl Fn(&PairRow) -> Timing) -> Timing {
    median_t(&rows.iter().map(f).collect::<Vec<_>>())
}

/// Label the 4-connected components of the free cells (the lattice's strongly connected
/// components: turns and backward moves make every move reversible); returns the label per
/// cell (u32::MAX = not free) and the largest component's label.
fn components(grid: &crate::map::PlanningGrid) -> (Vec<u32>, u32) {
    let (w, h) = (grid.cols, grid.rows);
    let mut label = vec![u32::MAX; w * h];
    let (mut best, mut best_n, mut next) = (0u32, 0usize, 0u32);
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !grid.free_at(start) || label[start] != u32::MAX {
            continue;
        }
        let mut n = 0;
        label[start] = next;
        stack.push(start);
        while let Some(i) = stack.pop() {
            n += 1;
            let (x, y) = (i % w, i / w);
            let mut visit = |j: usize| {
                if grid.free_at(j) && label[j] == u32::MAX {
                    label[j] = next;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < w {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - w);
            }
            if y + 1 < h {
                visit(i + w);
            }
        }
        if n > best_n {
            (best, best_n) = (next, n);
        }
        next += 1;
    }
    (label, best)
}

/// Breadth-first search over the free cells (4-connected), `from` to `to` cell index: steps.
fn bfs_cells(grid: &crate::map::PlanningGrid, from: usize, to: usize) -> Option<usize> {
    let (w, h) = (grid.cols, grid.rows);
    let mut dist = vec![u32::MAX; w * h];
    let mut q = std::collections::VecDeque::from([from]);
    dist[from] = 0;
    while let Some(i) = q.pop_front() {
        if i == to {
            return Some(dist[i] as usize);
        }
        let (x, y) = (i % w, i / w);
        let next = [(x > 0).then(|| i - 1), (x + 1 < w).then(|| i + 1), (y > 0).then(|| i - w), (y + 1 < h).then(|| i + w)];
        for j in next.into_iter().flatten() {
            if grid.free_at(j) && dist[j] == u32::MAX {
                dist[j] = dist[i] + 1;
                q.push_back(j);
            }
        }
    }
    None
}

/// Benchmark a real map: load, build, memory, cold searches between random far pairs (checked
/// against a BFS), the server's cold and cached answers, a goal tree and re-plans through it.
pub fn run_map(path: &std::path::Path, o: &MapBenchOptions, mut note: impl FnMut(&str)) -> Result<MapBenchReport, crate::plan::PlanError> {
    use crate::plan::{shortest_path_with, PlanReport, Search, SharedPlanner};
    let (map, load) = time(|| StaticMap::load(path));
    let map = map?;
    let (g, build) = time(|| from_static_map(&map, &o.graph));
    let g = std::sync::Arc::new(g?);
    let peak_rss_after_build_mib = crate::util::peak_rss_mib();
    let grid = g.planning_grid().expect("a map-built graph has a grid").clone();
    note(&format!("loaded {} x {} in {:.0} ms, graph in {:.0} ms, peak RSS {peak_rss_after_build_mib:.0} MiB", map.width, map.height, load.wall_ms, build.wall_ms));
    let (label, big) = components(&grid);
    let cell_of = |s: u32| {
        let c = g.state(s).cell;
        c.row as usize * grid.cols + c.col as usize
    };
    let n = g.state_count() as u32;
    let [x0, y0, x1, y1] = grid.bounds();
    let far = 0.33 * (x1 - x0).hypot(y1 - y0);
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let pick = |rng: &mut ChaCha8Rng| loop {
        let s = rng.random_range(0..n);
        if label[cell_of(s)] == big {
            return s;
        }
    };
    let mut pairs_st = Vec::new();
    let mut tries = 0;
    while pairs_st.len() < o.pairs.max(1) && tries < 100_000 {
        tries += 1;
        let (s, t) = (pick(&mut rng), pick(&mut rng));
        let (a, b) = (g.state(s).pose, g.state(t).pose);
        if a.planar_distance(&b) >= far {
            pairs_st.push((s, t));
        }
    }
    let (service, landmarks) = time(|| SharedPlanner::new(g.clone(), Search::AStar, crate::plan::DEFAULT_TREE_CACHE_BYTES));
    note(&format!("service planner with landmarks in {:.0} ms", landmarks.wall_ms));
    let mut pairs = Vec::new();
    for (i, &(s, t)) in pairs_st.iter().enumerate() {
        let (p, dijkstra) = time(|| shortest_path_with(&g, s, t, Search::Dijkstra));
        let p = p?;
        let (q, astar) = time(|| shortest_path_with(&g, s, t, Search::AStar));
        let q = q?;
        assert!((p.cost - q.cost).abs() <= 1e-9 * p.cost.max(1.0), "A* cost {} != Dijkstra cost {}", q.cost, p.cost);
        let (r, service_cold) = time(|| {
            let (plan, _) = service.plan(s, t)?;
            let report = PlanReport::new(&g, &plan);
            Ok::<_, crate::plan::PlanError>(serde_json::to_vec(&report).expect("report serialises").len())
        });
        r?;
        let bfs = bfs_cells(&grid, cell_of(s), cell_of(t)).expect("same component") as f64 * g.cell_m();
        note(&format!("pair {}/{}: {:.1} m, dijkstra {:.0} ms, A* {:.1} ms", i + 1, pairs_st.len(), p.length_m, dijkstra.wall_ms, astar.wall_ms));
        pairs.push(PairRow {
            from: s,
            to: t,
            straight_m: g.state(s).pose.planar_distance(&g.state(t).pose),
            length_m: p.length_m,
            cost: p.cost,
            bfs_length_m: bfs,
            dijkstra,
            astar,
            service_cold,
            path_states: p.states.len(),
        });
    }
    // One goal tree, then re-plans from random starts of the goal's component.
    let goal = pairs_st[0].1;
    let (tree, goal_tree_build) = time(|| service.prepare(goal));
    let tree = tree?;
    let froms: Vec<u32> = (0..o.replans.max(1)).map(|_| pick(&mut rng)).collect();
    let (mut walk, mut served, mut len) = (Vec::new(), Vec::new(), 0usize);
    for &s in &froms {
        let (p, t) = time(|| tree.path_from(&g, s));
        len += p?.actions.len();
        walk.push(t);
        let (r, t) = time(|| {
            let (plan, route) = service.plan(s, goal)?;
            debug_assert_eq!(route, crate::plan::PlanRoute::Tree);
            Ok::<_, crate::plan::PlanError>(serde_json::to_vec(&PlanReport::new(&g, &plan)).expect("report serialises").len())
        });
        r?;
        served.push(t);
    }
    let peak_rss_mib = crate::util::peak_rss_mib();
    let mut report = MapBenchReport {
        map: path.display().to_string(),
        width: map.width,
        height: map.height,
        free_cells: grid.free_count(),
        states: g.state_count(),
        edges: g.edge_count(),
        load,
        build,
        graph_bytes: g.heap_bytes(),
        graph_bytes_per_free_cell: g.heap_bytes() as f64 / grid.free_count().max(1) as f64,
        peak_rss_after_build_mib,
        dijkstra_p50: median_of(&pairs, |r| r.dijkstra),
        astar_p50: median_of(&pairs, |r| r.astar),
        service_cold_p50: median_of(&pairs, |r| r.service_cold),
        pairs,
        service_setup: landmarks,
        landmark_bytes: service.landmark_bytes(),
        goal_tree_build,
        goal_tree_bytes: tree.heap_bytes(),
        replan_p50: median_t(&walk),
        service_cached_p50: median_t(&served),
        replan_path_len: len as f64 / froms.len() as f64,
        peak_rss_mib,
        explicit: None,
    };
    drop(tree);
    drop(service);
    if o.compare_explicit {
        note("building the materialised reference graph");
        let (e, build) = time(|| crate::map::from_static_map_explicit(&map, &o.graph));
        let e = e?;
        let mut times = Vec::new();
        let mut same = 0;
        for &(s, t) in &pairs_st {
            let (p, tm) = time(|| shortest_path_with(&e, s, t, Search::Dijkstra));
            let p = p?;
            let q = shortest_path_with(&g, s, t, Search::Dijkstra)?;
            same += (p == q) as usize;
            times.push(tm);
        }
        report.explicit = Some(ExplicitRow { build, graph_bytes: e.heap_bytes(), dijkstra_p50: median_t(&times), same_paths: same, peak_rss_mib: crate::util::peak_rss_mib() });
    }
    Ok(report)
}
