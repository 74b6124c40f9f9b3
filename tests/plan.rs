//! Navigability graphs, the planner and the re-planning policy (the agents: `agents.rs`).

use image::{Rgb, RgbImage};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use vloc::geometry::{heading_to_yaw, Action, Cell, GridFrame, Pose};
use vloc::map::{
    from_offline, from_static_map, from_transitions, load_zhu_json, ActionCosts, MapError, MapGraphOptions, NavGraph,
    NavGraphBuilder, OfflineStep, StateRecord, StaticMap,
};
use vloc::plan::{astar_path, dijkstra_path, distances_from, plan_between, shortest_path, GoalTree, PlanError, ReplanConfig, ReplanReason, Replanner};

// ---------------------------------------------------------------- a hand-made grid world

/// A small world: '#' wall, '.' free; row 0 of the text is the top (max y), as in a ROS image.
pub(crate) const WORLD: [&str; 6] = [
    "#########",
    "#...#...#",
    "#.#.#.#.#",
    "#.#...#.#",
    "#...#...#",
    "#########",
];

/// Independent transition-table construction (does not use the crate's map builder): states
/// for every free cell x 4 headings, `[forward, backward, turn_left, turn_right]`, -1 blocked.
pub(crate) fn world_table(frame: &GridFrame) -> (Vec<StateRecord>, Vec<[i64; 4]>) {
    let h = WORLD.len() as i64;
    let free = |c: i64, r: i64| -> bool {
        let py = h - 1 - r;
        py >= 0 && py < h && c >= 0 && (c as usize) < WORLD[0].len() && WORLD[py as usize].as_bytes()[c as usize] == b'.'
    };
    let mut states = Vec::new();
    let mut id = std::collections::HashMap::new();
    for r in 0..h {
        for c in 0..WORLD[0].len() as i64 {
            if free(c, r) {
                for k in 0..4u32 {
                    let (x, y) = frame.cell_center(Cell { col: c, row: r });
                    id.insert((c, r, k), states.len() as i64);
                    states.push(StateRecord { cell: Cell { col: c, row: r }, heading: k, pose: Pose::new(x, y, 0.0, heading_to_yaw(k, 4)) });
                }
            }
        }
    }
    let dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)];
    let table = states
        .iter()
        .map(|s| {
            let (c, r, k) = (s.cell.col, s.cell.row, s.heading);
            let (dx, dy) = dirs[k as usize];
            let mv = |sx: i64, sy: i64| if free(c + sx, r + sy) { id[&(c + sx, r + sy, k)] } else { -1 };
            [mv(dx, dy), mv(-dx, -dy), id[&(c, r, (k + 1) % 4)], id[&(c, r, (k + 3) % 4)]]
        })
        .collect();
    (states, table)
}

pub(crate) fn unit_frame() -> GridFrame {
    GridFrame::new(0.0, 0.0, 1.0)
}

pub(crate) fn world_graph(actions: &[Action]) -> (Vec<StateRecord>, Vec<[i64; 4]>, NavGraph) {
    let (s, t) = world_table(&unit_frame());
    let g = from_transitions(&s, &t, 4, actions, ActionCosts { turn: 1.0 }, Some(unit_frame()), "world").unwrap();
    (s, t, g)
}

/// Write the world as a ROS map (trinary PGM, free 254, occupied 0) and return the YAML path.
pub(crate) fn write_world_map(dir: &Path, resolution: f64) -> std::path::PathBuf {
    let (w, h) = (WORLD[0].len(), WORLD.len());
    let mut pgm = format!("P5\n# vloc test\n{w} {h}\n255\n").into_bytes();
    for row in WORLD {
        pgm.extend(row.bytes().map(|b| if b == b'.' { 254u8 } else { 0 }));
    }
    std::fs::write(dir.join("map.pgm"), pgm).unwrap();
    let yaml = dir.join("map.yaml");
    std::fs::write(
        &yaml,
        format!("image: map.pgm\nresolution: {resolution}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"),
    )
    .unwrap();
    yaml
}

// ---------------------------------------------------------------- Dijkstra vs brute force

/// Bellman-Ford over a plain edge list: the independent reference for arbitrary costs.
fn bellman_ford(n: usize, edges: &[(usize, usize, f64)], s: usize) -> Vec<f64> {
    let mut d = vec![f64::INFINITY; n];
    d[s] = 0.0;
    for _ in 0..n {
        for &(a, b, c) in edges {
            if d[a] + c < d[b] {
                d[b] = d[a] + c;
            }
        }
    }
    d
}

/// BFS hop counts: the reference for unit costs.
fn bfs(n: usize, edges: &[(usize, usize, f64)], s: usize) -> Vec<f64> {
    let mut d = vec![f64::INFINITY; n];
    d[s] = 0.0;
    let mut q = std::collections::VecDeque::from([s]);
    while let Some(v) = q.pop_front() {
        for &(a, b, _) in edges {
            if a == v && d[b].is_infinite() {
                d[b] = d[v] + 1.0;
                q.push_back(b);
            }
        }
    }
    d
}

/// A random graph through the builder: n states, up to one edge per (state, action).
fn random_graph(n: usize, density: f64, unit: bool, seed: u64) -> (NavGraph, Vec<(usize, usize, f64)>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = NavGraphBuilder::new(4, 1.0);
    let f = unit_frame();
    for i in 0..n {
        b.grid_state(&f, Cell { col: i as i64, row: 0 }, 0);
    }
    let mut edges = Vec::new();
    for i in 0..n {
        for a in Action::ALL {
            if rng.random_bool(density) {
                let j = rng.random_range(0..n);
                let c = if unit { 1.0 } else { rng.random_range(1..=9) as f64 * 0.25 };
                if b.edge(i as u32, j as u32, a, c) {
                    edges.push((i, j, c));
                }
            }
        }
    }
    (b.finish(None, Some(f)), edges)
}

/// The plan is a real walk in the graph whose cost is the sum of its edges.
fn assert_valid_plan(g: &NavGraph, p: &vloc::plan::Plan) {
    assert_eq!(p.states.len(), p.actions.len() + 1);
    let mut cost = 0.0;
    for (i, &a) in p.actions.iter().enumerate() {
        assert_eq!(g.next_state(p.states[i], a), Some(p.states[i + 1]), "step {i}");
        cost += g.edges_from(p.states[i]).find(|e| e.0 == a).unwrap().2;
    }
    assert!((cost - p.cost).abs() < 1e-9);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn dijkstra_equals_brute_force(n in 2usize..14, density in 0.2f64..0.9, unit in any::<bool>(), seed in any::<u64>()) {
        let (g, edges) = random_graph(n, density, unit, seed);
        for s in 0..n {
            let reference = if unit { bfs(n, &edges, s) } else { bellman_ford(n, &edges, s) };
            let d = distances_from(&g, s as u32).unwrap();
            let pg = petgraph::algo::dijkstra(&g.to_petgraph(), petgraph::graph::NodeIndex::new(s), None, |e| e.weight().cost);
            for t in 0..n {
                prop_assert!((d[t] - reference[t]).abs() < 1e-9 || (d[t].is_infinite() && reference[t].is_infinite()));
                prop_assert_eq!(pg.get(&petgraph::graph::NodeIndex::new(t)).copied().unwrap_or(f64::INFINITY).is_finite(), reference[t].is_finite());
                match shortest_path(&g, s as u32, t as u32) {
                    Ok(p) => {
                        prop_assert!((p.cost - reference[t]).abs() < 1e-9);
                        assert_valid_plan(&g, &p);
                    }
                    Err(PlanError::NoPath { .. }) => prop_assert!(reference[t].is_infinite()),
                    Err(e) => prop_assert!(false, "unexpected {e}"),
                }
                match astar_path(&g, s as u32, t as u32) {
                    Ok(p) => {
                        prop_assert!((p.cost - reference[t]).abs() < 1e-9);
                        assert_valid_plan(&g, &p);
                    }
                    Err(PlanError::NoPath { .. }) => prop_assert!(reference[t].is_infinite()),
                    Err(e) => prop_assert!(false, "unexpected {e}"),
                }
            }
        }
    }
}

#[test]
fn transitions_unit_distances_equal_floyd_warshall() {
    let (states, table, g) = world_graph(&Action::ALL);
    let n = states.len();
    // Floyd-Warshall on the raw table (every action costs 1: cells are 1 m, turns cost 1).
    let mut d = vec![vec![f64::INFINITY; n]; n];
    for i in 0..n {
        d[i][i] = 0.0;
        for &t in &table[i] {
            if t >= 0 && t as usize != i {
                d[i][t as usize] = 1.0;
            }
        }
    }
    for k in 0..n {
        for i in 0..n {
            for j in 0..n {
                if d[i][k] + d[k][j] < d[i][j] {
                    d[i][j] = d[i][k] + d[k][j];
                }
            }
        }
    }
    for (i, row) in d.iter().enumerate() {
        assert_eq!(&distances_from(&g, i as u32).unwrap(), row, "from state {i}");
    }
    // Without backward (the IG-Net action set) no distance gets shorter and some get longer.
    let (_, _, g3) = world_graph(&Action::IGNET);
    let mut longer = 0;
    for (i, row) in d.iter().enumerate() {
        let d3 = distances_from(&g3, i as u32).unwrap();
        for (a, b) in d3.iter().zip(row) {
            assert!(a >= b);
            longer += (a > b) as usize;
        }
    }
    assert!(longer > 0);
}

#[test]
fn transitions_table_errors() {
    let (s, mut t) = world_table(&unit_frame());
    t[3][0] = 10_000;
    let e = from_transitions(&s, &t, 4, &Action::ALL, ActionCosts { turn: 1.0 }, None, "transitions.csv").unwrap_err().to_string();
    assert!(e.contains("transitions.csv") && e.contains("state 3, action forward: next state 10000 out of range"), "{e}");
    let e = from_transitions(&s[..4], &t, 4, &Action::ALL, ActionCosts { turn: 1.0 }, None, "t").unwrap_err().to_string();
    assert!(e.contains("4 states but"), "{e}");
}

#[test]
fn goal_tree_matches_fresh_dijkstra() {
    let d = tempfile::tempdir().unwrap();
    let map = StaticMap::load(&write_world_map(d.path(), 0.5)).unwrap();
    let g = from_static_map(&map, &MapGraphOptions { backward: false, ..Default::default() }).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..8 {
        let goal = rng.random_range(0..g.state_count() as u32);
        let tree = GoalTree::build(&g, goal).unwrap();
        for s in 0..g.state_count() as u32 {
            match (shortest_path(&g, s, goal), tree.path_from(&g, s)) {
                (Ok(a), Ok(b)) => {
                    let c = astar_path(&g, s, goal).unwrap();
                    assert!((dijkstra_path(&g, s, goal).unwrap().cost - a.cost).abs() < 1e-9);
                    assert!((a.cost - c.cost).abs() < 1e-9, "A* vs Dijkstra {s} -> {goal}");
                    assert!((a.cost - b.cost).abs() < 1e-9 && (a.length_m - b.length_m).abs() < 1e-9, "{s} -> {goal}");
                    assert_valid_plan(&g, &b);
                    assert_eq!(b.states.last(), Some(&goal));
                }
                (Err(PlanError::NoPath { .. }), Err(PlanError::NoPath { .. })) => {}
                (a, b) => panic!("{s} -> {goal}: {a:?} vs {b:?}"),
            }
        }
    }
}

// ---------------------------------------------------------------- static maps and graphs

#[test]
fn static_map_graph_follows_the_grid_frame() {
    let d = tempfile::tempdir().unwrap();
    let map = StaticMap::load(&write_world_map(d.path(), 0.5)).unwrap();
    assert_eq!((map.width, map.height), (9, 6));
    let g = from_static_map(&map, &MapGraphOptions::default()).unwrap();
    let frame = map.frame();
    // 21 free pixels x 4 headings.
    assert_eq!(g.state_count(), 21 * 4);
    for s in 0..g.state_count() as u32 {
        let st = g.state(s);
        assert_eq!(frame.world_to_cell(st.pose.x, st.pose.y), st.cell);
        assert_eq!(frame.cell_center(st.cell), (st.pose.x, st.pose.y));
    }
    // Image row 1 (second from the top) is grid row 4 (y in [2.0, 2.5)): "#...#...#" is free at col 1.
    let s = g.state_at(&Pose::from_degrees(0.75, 2.25, 0.0, 90.0), "start").unwrap();
    assert_eq!(g.state(s).cell, Cell { col: 1, row: 4 });
    assert_eq!(g.state(s).heading, 1);
    // Forward from (1,4) facing north leaves the map's free space: blocked. Facing east: (2,4).
    assert_eq!(g.next_state(s, Action::Forward), None);
    let east = g.state_at(&Pose::from_degrees(0.75, 2.25, 0.0, 0.0), "start").unwrap();
    assert_eq!(g.state(g.next_state(east, Action::Forward).unwrap()).cell, Cell { col: 2, row: 4 });
    assert_eq!(g.state(g.next_state(east, Action::TurnLeft).unwrap()).heading, 1);
    assert_eq!(g.state(g.next_state(east, Action::TurnRight).unwrap()).heading, 3);
}

#[test]
fn typed_errors_off_map_occupied_unreachable() {
    let d = tempfile::tempdir().unwrap();
    let map = StaticMap::load(&write_world_map(d.path(), 1.0)).unwrap();
    let g = from_static_map(&map, &MapGraphOptions::default()).unwrap();
    let start = Pose::from_degrees(1.5, 1.5, 0.0, 0.0);
    let e = plan_between(&g, &start, &Pose::from_degrees(20.0, 1.5, 0.0, 0.0)).unwrap_err();
    assert!(matches!(e, PlanError::Map(MapError::OffMap { .. })), "{e}");
    assert!(e.to_string().contains("goal (20.000, 1.500) is off the map (extent x 0.000..9.000"), "{e}");
    let e = plan_between(&g, &start, &Pose::from_degrees(0.5, 0.5, 0.0, 0.0)).unwrap_err();
    assert!(e.to_string().contains("goal (0.500, 0.500) is in an occupied or unknown cell (col 0, row 0)"), "{e}");
    let e = plan_between(&g, &Pose::from_degrees(-3.0, 1.0, 0.0, 0.0), &start).unwrap_err();
    assert!(e.to_string().contains("start (-3.000, 1.000) is off the map"), "{e}");
    // A start grazing a wall snaps to the nearest free state.
    let (p, r) = plan_between(&g, &Pose::from_degrees(0.9, 1.5, 0.0, 0.0), &start).unwrap();
    assert_eq!(p.states.len(), 1);
    assert_eq!((r.path[0].x, r.path[0].y), (1.5, 1.5));
    // Start == goal: a one-state path.
    let (p, _) = plan_between(&g, &start, &start).unwrap();
    assert_eq!((p.states.len(), p.actions.len(), p.length_m), (1, 0, 0.0));
    // Unreachable: a one-way edge table where the goal has no way in.
    let (s, mut t) = world_table(&unit_frame());
    for row in t.iter_mut() {
        for v in row.iter_mut() {
            if *v >= 0 && s[*v as usize].cell == (Cell { col: 7, row: 1 }) {
                *v = -1;
            }
        }
    }
    let g = from_transitions(&s, &t, 4, &Action::ALL, ActionCosts { turn: 1.0 }, Some(unit_frame()), "cut").unwrap();
    let e = plan_between(&g, &start, &Pose::from_degrees(7.5, 1.5, 0.0, 0.0)).unwrap_err();
    assert!(matches!(e, PlanError::NoPath { .. }));
    assert!(e.to_string().contains("at (1.500, 1.500, 0.000, 0.0 deg) to state"), "{e}");
    // Off a table-built graph: farther than a cell from every state.
    let e = plan_between(&g, &start, &Pose::from_degrees(50.0, 50.0, 0.0, 0.0)).unwrap_err();
    assert!(matches!(e, PlanError::Map(MapError::NotNearGraph { .. })), "{e}");
}

#[test]
fn static_map_file_errors_name_the_file_or_key() {
    let d = tempfile::tempdir().unwrap();
    let yaml = write_world_map(d.path(), 1.0);
    std::fs::remove_file(d.path().join("map.pgm")).unwrap();
    let e = StaticMap::load(&yaml).unwrap_err().to_string();
    assert!(e.contains("map.pgm") && e.contains("No such file"), "{e}");
    std::fs::write(d.path().join("map.pgm"), b"P5\n9 6\n255\n\x00\x00").unwrap();
    let e = StaticMap::load(&yaml).unwrap_err().to_string();
    assert!(e.contains("map.pgm: bad map image: truncated raster"), "{e}");
    std::fs::write(&yaml, "image: map.pgm\nresolution: 1.0\norigin: [0, 0, 0]\nnegate: 0\nfree_thresh: 0.196\n").unwrap();
    let e = StaticMap::load(&yaml).unwrap_err().to_string();
    assert!(e.contains("map.yaml: key 'occupied_thresh': missing required key"), "{e}");
    let e = StaticMap::load(&d.path().join("nope.yaml")).unwrap_err().to_string();
    assert!(e.contains("nope.yaml"), "{e}");
}

#[test]
fn png_map_averages_the_channels() {
    let d = tempfile::tempdir().unwrap();
    // (254, 254, 254) free; (0, 0, 0) occupied; (250, 200, 165) averages to 205: unknown.
    let img = RgbImage::from_fn(3, 1, |x, _| match x {
        0 => Rgb([254, 254, 254]),
        1 => Rgb([0, 0, 0]),
        _ => Rgb([250, 200, 165]),
    });
    img.save(d.path().join("m.png")).unwrap();
    let yaml = d.path().join("m.yaml");
    std::fs::write(&yaml, "image: m.png\nresolution: 0.1\norigin: [1.0, 2.0, 0.0]\nnegate: false\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n").unwrap();
    let m = StaticMap::load(&yaml).unwrap();
    assert_eq!(m.data, vec![0, 100, -1]);
    std::fs::write(d.path().join("m.png"), b"not an image").unwrap();
    let e = StaticMap::load(&yaml).unwrap_err().to_string();
    assert!(e.contains("m.png: bad map image: not a PGM (P5/P2) and not a readable PNG/JPEG"), "{e}");
}

#[test]
fn cell_size_inflation_and_eight_headings() {
    // An open 8x8 m room at 0.5 m resolution with one occupied pixel in the middle.
    let n = 16;
    let mut gray = vec![254u8; n * n];
    gray[8 * n + 8] = 0;
    let meta = vloc::map::MapMeta {
        image: "x".into(),
        resolution: 0.5,
        origin: [0.0, 0.0, 0.0],
        negate: false,
        occupied_thresh: 0.65,
        free_thresh: 0.196,
        mode: vloc::map::MapMode::Trinary,
    };
    let map = StaticMap::from_gray(meta, n, n, &gray);
    let base = from_static_map(&map, &MapGraphOptions::default()).unwrap();
    assert_eq!(base.state_count(), (n * n - 1) * 4);
    // 1 m cells: 8x8 cells, the one with the occupied pixel is blocked.
    let coarse = from_static_map(&map, &MapGraphOptions { cell_m: Some(1.0), ..Default::default() }).unwrap();
    assert_eq!(coarse.state_count(), 63 * 4);
    assert!(coarse.state_at(&Pose::new(4.2, 3.8, 0.0, 0.0), "goal").is_err()); // pixel (8, 7) -> cell (4, 3)
    // Inflation by 0.5 m blocks the 4-neighbours of the obstacle and the map border ring.
    let infl = from_static_map(&map, &MapGraphOptions { robot_radius_m: 0.5, ..Default::default() }).unwrap();
    assert_eq!(infl.state_count(), (14 * 14 - 5) * 4);
    // 8 headings: diagonal steps cost sqrt(2) cells; the heading 45 deg forward goes (+1, +1).
    let g8 = from_static_map(&map, &MapGraphOptions { headings: 8, ..Default::default() }).unwrap();
    let s = g8.state_at(&Pose::from_degrees(1.25, 1.25, 0.0, 45.0), "start").unwrap();
    let t = g8.next_state(s, Action::Forward).unwrap();
    assert_eq!(g8.state(t).cell, Cell { col: 3, row: 3 });
    let p = shortest_path(&g8, s, t).unwrap();
    assert!((p.length_m - 0.5 * 2f64.sqrt()).abs() < 1e-12);
    assert!(from_static_map(&map, &MapGraphOptions { headings: 6, ..Default::default() }).is_err());
}

#[test]
fn no_corner_cutting_on_diagonals() {
    // Two free cells touching only at a corner.
    let meta = vloc::map::MapMeta {
        image: "x".into(),
        resolution: 1.0,
        origin: [0.0, 0.0, 0.0],
        negate: false,
        occupied_thresh: 0.65,
        free_thresh: 0.196,
        mode: vloc::map::MapMode::Trinary,
    };
    let map = StaticMap::from_gray(meta, 2, 2, &[0, 254, 254, 0]); // top row: occ, free; bottom: free, occ
    let g = from_static_map(&map, &MapGraphOptions { headings: 8, ..Default::default() }).unwrap();
    let s = g.state_at(&Pose::from_degrees(0.5, 0.5, 0.0, 45.0), "start").unwrap();
    assert_eq!(g.next_state(s, Action::Forward), None);
}

#[test]
fn snapping_position_first_then_heading() {
    let (_, _, g) = world_graph(&Action::ALL);
    // Inside a wall cell next to free cell (1, 1): the nearest position, then the nearest heading.
    let s = g.snap(&Pose::from_degrees(0.6, 1.4, 0.0, 100.0)).unwrap();
    assert_eq!((g.state(s).cell, g.state(s).heading), (Cell { col: 1, row: 1 }, 1));
    let s = g.snap(&Pose::from_degrees(1.5, 1.5, 0.0, -80.0)).unwrap();
    assert_eq!(g.state(s).heading, 3);
    assert!(matches!(g.snap(&Pose::new(f64::NAN, 1.0, 0.0, 0.0)), Err(MapError::NonFinite { .. })));
    // Far off the map it still snaps (the localizer's best belief), to the nearest state.
    let s = g.snap(&Pose::from_degrees(100.0, 1.0, 0.0, 0.0)).unwrap();
    assert_eq!(g.state(s).cell.col, 7);
}

#[test]
fn snapping_equals_brute_force_nearest() {
    let d = tempfile::tempdir().unwrap();
    let map = StaticMap::load(&write_world_map(d.path(), 0.5)).unwrap();
    let g = from_static_map(&map, &MapGraphOptions::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    for _ in 0..2000 {
        let p = Pose::new(rng.random_range(-3.0..8.0), rng.random_range(-3.0..6.0), 0.0, rng.random_range(-4.0..4.0));
        let s = g.snap(&p).unwrap();
        let best = (0..g.state_count() as u32).map(|t| g.state(t).pose.planar_distance(&p)).fold(f64::INFINITY, f64::min);
        assert!((g.state(s).pose.planar_distance(&p) - best).abs() < 1e-12, "{p}");
        let yaw_err = vloc::geometry::angle_diff(g.state(s).pose.yaw, p.yaw).abs();
        assert!(yaw_err <= std::f64::consts::FRAC_PI_4 + 1e-9, "{p}");
    }
}

#[test]
fn zhu_layout_json() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("scene.json");
    // Two positions 0.5 m apart along +z (world +y); rotation 0 faces +z = yaw 90 deg.
    std::fs::write(
        &p,
        r#"{"location": [[0.0, 0.0], [0.0, 0.5], [0.0, 0.0]], "rotation": [0, 0, 90],
            "graph": [[1, -1, 2, 2], [-1, 0, -1, -1], [-1, -1, 0, 0]]}"#,
    )
    .unwrap();
    let (states, table) = load_zhu_json(&p, 0.5).unwrap();
    assert_eq!(states[0].heading, 1);
    assert!((states[0].pose.yaw_deg() - 90.0).abs() < 1e-9);
    assert_eq!(states[2].heading, 0);
    assert_eq!(states[1].cell, Cell { col: 0, row: 1 });
    let g = from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(0.5), None, "zhu").unwrap();
    let plan = shortest_path(&g, 2, 1).unwrap();
    assert_eq!(plan.actions, vec![Action::TurnLeft, Action::Forward]);
    assert!((plan.length_m - 0.5).abs() < 1e-12);
    std::fs::write(&p, r#"{"location": [[0, 0]], "rotation": [], "graph": [[0,0,0,0]]}"#).unwrap();
    assert!(load_zhu_json(&p, 0.5).unwrap_err().to_string().contains("equal counts"));
}

#[test]
fn offline_graph_holds_only_what_was_observed() {
    let f = unit_frame();
    let pose = |c: f64, r: f64, deg: f64| Pose::from_degrees(c + 0.5, r + 0.5, 0.0, deg);
    let step = |t, s, p, a| OfflineStep { trajectory: t, step: s, pose: p, action: a };
    // Trajectory 0: (1,1) east -> (2,1) -> (3,1), turn left, north to (3,2); then a blocked forward.
    let steps = vec![
        step(0, 0, pose(1.0, 1.0, 0.0), Some(Action::Forward)),
        step(0, 1, pose(2.0, 1.0, 0.0), Some(Action::Forward)),
        step(0, 2, pose(3.0, 1.0, 0.0), Some(Action::TurnLeft)),
        step(0, 3, pose(3.0, 1.0, 90.0), Some(Action::Forward)),
        step(0, 4, pose(3.0, 2.0, 90.0), Some(Action::Forward)),
        step(0, 5, pose(3.0, 2.0, 90.0), None),
    ];
    let positions = vec![pose(5.0, 5.0, 0.0)];
    let g = from_offline(&steps, &positions, f, 4, ActionCosts { turn: 0.1 }).unwrap();
    // 5 observed cells (4 from the trajectory, 1 position sample) x 4 headings.
    assert_eq!(g.state_count(), 5 * 4);
    let forwards: usize = (0..g.state_count() as u32).map(|s| g.edges_from(s).filter(|e| e.0 == Action::Forward).count()).sum();
    assert_eq!(forwards, 3); // the blocked forward adds nothing; nothing inferred from adjacency
    let a = g.state_at(&pose(1.0, 1.0, 0.0), "start").unwrap();
    let b = g.state_at(&pose(3.0, 2.0, 90.0), "goal").unwrap();
    let p = shortest_path(&g, a, b).unwrap();
    assert_eq!(p.actions, vec![Action::Forward, Action::Forward, Action::TurnLeft, Action::Forward]);
    // The reverse trip was never observed.
    assert!(matches!(shortest_path(&g, b, a), Err(PlanError::NoPath { .. })));
    // The position sample is a node with turns only.
    let s = g.state_at(&pose(5.0, 5.0, 0.0), "goal").unwrap();
    assert_eq!(g.edges_from(s).count(), 2);
}

// ---------------------------------------------------------------- re-planning triggers

fn fired(cfg: ReplanConfig, script: &[(u64, Option<(Action, bool)>)]) -> Vec<(usize, ReplanReason)> {
    let mut r = Replanner::new(cfg);
    script.iter().enumerate().filter_map(|(i, &(k, last))| r.check(k, last, false).map(|x| (i, x))).collect()
}

#[test]
fn replan_triggers_fire_exactly_when_they_should() {
    use Action::*;
    use ReplanReason::*;
    let ok = |a| Some((a, true));
    // Straight run with distinct observations: initial, then every 5 steps.
    let mut s = vec![(100, None)];
    s.extend((1..=10).map(|k| (100 + k, ok(Forward))));
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (5, Periodic), (10, Periodic)]);
    // A blocked action re-plans at once.
    let s = [(1, None), (2, ok(Forward)), (2, Some((Forward, false))), (3, ok(TurnLeft))];
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (2, Invalid)]);
    // Ping-pong left/right with identical renders: back at a seen observation after 2 steps,
    // and every later view is a revisit too (the history is the episode's, not the plan's).
    let s = [(1, None), (2, ok(TurnLeft)), (1, ok(TurnRight)), (2, ok(TurnLeft))];
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (2, Loop), (3, Loop)]);
    let since_replan = ReplanConfig { forget_at_replan: true, ..Default::default() };
    assert_eq!(fired(since_replan, &s), vec![(0, Initial), (2, Loop)]);
    // Ping-pong left/right with renders that differ every time (animated textures): the
    // oscillating action cycle fires after two periods, not before.
    let s = [(1, None), (2, ok(TurnLeft)), (3, ok(TurnRight)), (4, ok(TurnLeft)), (5, ok(TurnRight)), (6, ok(Forward))];
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (4, Loop)]);
    // Forward/backward oscillation across invalid re-plans is caught too.
    let s = [(1, None), (2, ok(Forward)), (3, ok(Backward)), (4, ok(Forward)), (5, ok(Backward))];
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (4, Loop)]);
    // A square walk (4 left turns) revisits the first observation on the 4th step: a loop.
    let s = [(1, None), (2, ok(TurnLeft)), (3, ok(TurnLeft)), (4, ok(TurnLeft)), (1, ok(TurnLeft))];
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (4, Loop)]);
    // Left, left, right, right is no oscillation and no revisit: nothing until the period.
    let s = [(1, None), (2, ok(TurnLeft)), (3, ok(TurnLeft)), (4, ok(TurnRight)), (5, ok(TurnRight)), (6, ok(Forward))];
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (5, Periodic)]);
    // A revisit across a re-plan is a loop (the paper's rule)...
    let mut s = vec![(1, None)];
    s.extend((2..=5).map(|k| (k, ok(Forward))));
    s.push((6, ok(Forward))); // periodic at index 5
    s.push((1, ok(Forward)));
    assert_eq!(fired(ReplanConfig::default(), &s), vec![(0, Initial), (5, Periodic), (6, Loop)]);
    // ... unless the history is forgotten at each re-plan (our LB with its belief).
    assert_eq!(fired(since_replan, &s), vec![(0, Initial), (5, Periodic)]);
    // Loop detection off: the revisit does not fire.
    let s = [(1, None), (2, ok(TurnLeft)), (1, ok(TurnRight))];
    assert_eq!(fired(ReplanConfig { loops: false, ..Default::default() }, &s), vec![(0, Initial)]);
    // N = 2.
    let s = [(1, None), (2, ok(Forward)), (3, ok(Forward)), (4, ok(Forward)), (5, ok(Forward))];
    assert_eq!(fired(ReplanConfig { every: 2, ..Default::default() }, &s), vec![(0, Initial), (2, Periodic), (4, Periodic)]);
    // An exhausted plan re-plans early (counted as periodic).
    let mut r = Replanner::new(ReplanConfig::default());
    assert_eq!(r.check(1, None, true), Some(Initial));
    assert_eq!(r.check(2, ok(Forward), true), Some(Periodic));
    assert_eq!(r.events().iter().map(|e| (e.step, e.reason)).collect::<Vec<_>>(), vec![(0, Initial), (1, Periodic)]);
}

// ---------------------------------------------------------------- the CLI

use crate::fixtures::vloc;

#[test]
fn cli_plan_json_and_exit_codes() {
    let d = tempfile::tempdir().unwrap();
    let yaml = write_world_map(d.path(), 1.0);
    let y = yaml.to_str().unwrap();
    let out = vloc(&["plan", "--map", y, "--from", "1.5,1.5,0", "--to", "3.5,3.5,90", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    let mut sorted = keys.clone();
    sorted.sort();
    assert_eq!(sorted, vec!["actions", "from_state", "length_m", "path", "to_state"]);
    let path = v["path"].as_array().unwrap();
    assert_eq!(path.len(), v["actions"].as_array().unwrap().len() + 1);
    assert_eq!((path[0]["x"].as_f64(), path[0]["y"].as_f64(), path[0]["yaw_deg"].as_f64()), (Some(1.5), Some(1.5), Some(0.0)));
    let last = path.last().unwrap();
    assert_eq!((last["x"].as_f64(), last["y"].as_f64(), last["yaw_deg"].as_f64()), (Some(3.5), Some(3.5), Some(90.0)));
    // (1,1) -> (3,3) around the walls: 2 east + 2 north is blocked by the wall at (2, 2)... any
    // shortest route is 4 cells.
    assert_eq!(v["length_m"].as_f64(), Some(4.0));
    // Text form, negative coordinates, and the typed errors' exit codes.
    let out = vloc(&["plan", "--map", y, "--from", "1.5,1.5,0", "--to", "1.5,2.5,90"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("actions: turn_left forward"));
    let out = vloc(&["plan", "--map", y, "--from", "-1.5,1.5,0", "--to", "1.5,2.5,90"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("start (-1.500, 1.500) is off the map"));
    let out = vloc(&["plan", "--map", y, "--from", "1.5,1.5,0", "--to", "0.5,0.5,0"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("occupied"));
    let out = vloc(&["plan", "--map", y, "--from", "1.5,1.5", "--to", "0.5,0.5,0"]);
    assert_eq!(out.status.code(), Some(2));
    // --cell coarser than the corridors: the start cell is no longer free.
    let out = vloc(&["plan", "--map", y, "--from", "1.5,1.5,0", "--to", "3.5,3.5,90", "--cell", "2"]);
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
}
