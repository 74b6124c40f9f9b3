//! Real robot maps at full size: the lattice graph against the materialised reference builder,
//! the edge overlay, map loading errors, inflation, the shared planner, and the laser-SLAM maps
//! Debian's mrpt-common ships (installed by setup.sh).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use vloc::geometry::{Action, Cell, Pose};
use vloc::map::{from_static_map, from_static_map_explicit, MapGraphOptions, MapMeta, MapMode, NavGraph, StaticMap};
use vloc::plan::{shortest_path_landmarks, shortest_path_with, GoalTree, PlanRoute, Search, SharedPlanner};

const MRPT_DATASETS: &str = "/usr/share/mrpt/datasets";

/// A map file of Debian's mrpt-common, converted to a ROS map in `dir`.
fn mrpt_map(name: &str, dir: &Path) -> PathBuf {
    let src = Path::new(MRPT_DATASETS).join(name);
    assert!(src.exists(), "{} is missing: install Debian's mrpt-common (./setup.sh does)", src.display());
    vloc::map::mrpt::read_gridmap(&src).unwrap().write_ros(dir).unwrap()
}

fn meta(resolution: f64) -> MapMeta {
    MapMeta { image: "x".into(), resolution, origin: [-1.0, 2.0, 0.0], negate: false, occupied_thresh: 0.65, free_thresh: 0.196, mode: MapMode::Trinary }
}

/// A random map with walls, unknown patches and a few open areas.
fn random_map(w: usize, h: usize, seed: u64) -> StaticMap {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let gray: Vec<u8> = (0..w * h)
        .map(|_| match rng.random_range(0..10) {
            0 => 0,
            1 => 205,
            _ => 254,
        })
        .collect();
    StaticMap::from_gray(meta(0.25), w, h, &gray)
}

/// Every state, edge (both directions) and a sample of plans agree between two graphs.
fn assert_same_graph(a: &NavGraph, b: &NavGraph, pairs: usize, seed: u64) {
    assert_eq!(a.state_count(), b.state_count());
    assert_eq!(a.edge_count(), b.edge_count());
    let n = a.state_count() as u32;
    for s in 0..n {
        assert_eq!(a.state(s), b.state(s), "state {s}");
        assert_eq!(a.edges_from(s).collect::<Vec<_>>(), b.edges_from(s).collect::<Vec<_>>(), "out-edges of {s}");
        let (mut ia, mut ib) = (Vec::new(), Vec::new());
        a.for_each_in(s, |u, act, c| ia.push((u, act, c)));
        b.for_each_in(s, |u, act, c| ib.push((u, act, c)));
        assert_eq!(ia, ib, "in-edges of {s}");
        let st = a.state(s);
        assert_eq!(a.find(st.cell, st.heading), Some(s));
        assert_eq!(b.find(st.cell, st.heading), Some(s));
    }
    if n == 0 {
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..pairs {
        let (s, t) = (rng.random_range(0..n), rng.random_range(0..n));
        let pa = shortest_path_with(a, s, t, Search::Dijkstra);
        let pb = shortest_path_with(b, s, t, Search::Dijkstra);
        match (&pa, &pb) {
            (Ok(x), Ok(y)) => {
                assert_eq!(x, y, "Dijkstra {s} -> {t}");
                let q = shortest_path_with(a, s, t, Search::AStar).unwrap();
                assert!((q.cost - x.cost).abs() <= 1e-9 * x.cost.max(1.0), "A* {} vs Dijkstra {}", q.cost, x.cost);
                assert_eq!(GoalTree::build(a, t).unwrap().path_from(a, s).unwrap(), GoalTree::build(b, t).unwrap().path_from(b, s).unwrap());
            }
            (Err(_), Err(_)) => {}
            _ => panic!("{s} -> {t}: one graph finds a path, the other not"),
        }
        let pose = Pose::new(rng.random_range(-2.0..12.0), rng.random_range(1.0..15.0), 0.0, rng.random_range(-3.0..3.0));
        assert_eq!(a.snap(&pose).unwrap(), b.snap(&pose).unwrap());
        assert_eq!(a.state_at(&pose, "goal").ok(), b.state_at(&pose, "goal").ok());
    }
}

#[test]
fn the_lattice_equals_the_materialised_graph_on_every_option() {
    let map = random_map(37, 29, 3);
    let options = [
        MapGraphOptions::default(),
        MapGraphOptions { backward: false, ..Default::default() },
        MapGraphOptions { headings: 8, ..Default::default() },
        MapGraphOptions { headings: 8, backward: false, turn_cost: Some(0.0), ..Default::default() },
        MapGraphOptions { cell_m: Some(0.5), ..Default::default() },
        MapGraphOptions { robot_radius_m: 0.3, ..Default::default() },
        MapGraphOptions { inflate_m: 0.6, ..Default::default() },
    ];
    for (i, o) in options.iter().enumerate() {
        let a = from_static_map(&map, o).unwrap();
        let b = from_static_map_explicit(&map, o).unwrap();
        assert!(a.is_lattice() && !b.is_lattice());
        assert_same_graph(&a, &b, 40, i as u64);
        assert!(a.heap_bytes() * 5 < b.heap_bytes(), "lattice {} vs explicit {} bytes", a.heap_bytes(), b.heap_bytes());
    }
}

#[test]
fn removed_and_added_edges_overlay_the_lattice_as_a_rebuilt_graph_would() {
    let map = random_map(23, 19, 9);
    let a = from_static_map(&map, &MapGraphOptions::default()).unwrap();
    let b = from_static_map_explicit(&map, &MapGraphOptions::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let n = a.state_count() as u32;
    let removed: HashSet<(u32, Action)> = (0..200).map(|_| (rng.random_range(0..n), Action::ALL[rng.random_range(0..4)])).collect();
    let (ra, rb) = (a.without_edges(&removed), b.without_edges(&removed));
    assert_same_graph(&ra, &rb, 40, 1);
    // Landmarks of the full lattice still bound A* on the graph with edges removed.
    let lm = a.landmarks(3).unwrap();
    for s in (0..n).step_by(97) {
        let t = (s * 31 + 7) % n;
        if let Ok(p) = shortest_path_with(&ra, s, t, Search::Dijkstra) {
            let q = shortest_path_landmarks(&ra, s, t, Search::AStar, Some(&lm)).unwrap();
            assert!((q.cost - p.cost).abs() <= 1e-9 * p.cost.max(1.0));
        }
    }
    for &(s, act) in &removed {
        assert_eq!(ra.next_state(s, act), None);
    }
    // A one-way drop-off from the first state to the last, and a redirected forward move.
    let drop = (0, Action::Forward, n - 1, 0.1);
    let redirect = (5, Action::Backward, 17, 2.0);
    let (wa, wb) = (ra.with_edges(&[drop, redirect]).unwrap(), rb.with_edges(&[drop, redirect]).unwrap());
    assert_same_graph(&wa, &wb, 40, 2);
    assert_eq!(wa.edge(0, Action::Forward), Some((n - 1, 0.1)));
    let p = shortest_path_with(&wa, 0, n - 1, Search::AStar).unwrap();
    assert_eq!((p.actions.clone(), p.cost), (vec![Action::Forward], 0.1));
    assert!(wa.with_edges(&[(0, Action::Forward, n, 1.0)]).is_err());
    assert!(wa.with_edges(&[(0, Action::Forward, 1, f64::NAN)]).is_err());
    // The base is shared, the original graph untouched.
    assert_eq!(a.edge_count(), b.edge_count());
}

/// Translation steps between two free cells by a breadth-first search over the 4-connected
/// free pixels of the map itself (independent of the graph code).
fn bfs_steps(map: &StaticMap, from: Cell, to: Cell) -> Option<usize> {
    let (w, h) = (map.width as i64, map.height as i64);
    let idx = |c: Cell| (c.row * w + c.col) as usize;
    let mut dist = vec![usize::MAX; map.data.len()];
    dist[idx(from)] = 0;
    let mut q = VecDeque::from([from]);
    while let Some(c) = q.pop_front() {
        if c == to {
            return Some(dist[idx(c)]);
        }
        for (dx, dy) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            let t = Cell { col: c.col + dx, row: c.row + dy };
            if t.col >= 0 && t.row >= 0 && t.col < w && t.row < h && map.data[idx(t)] == 0 && dist[idx(t)] == usize::MAX {
                dist[idx(t)] = dist[idx(c)] + 1;
                q.push_back(t);
            }
        }
    }
    None
}

#[test]
fn a_real_slam_map_from_debian_plans_like_the_reference_and_a_bfs() {
    let d = tempfile::tempdir().unwrap();
    let yaml = mrpt_map("uwb_ro-localization_demo_map.gridmap.gz", d.path());
    let map = StaticMap::load(&yaml).unwrap();
    // Counts computed independently (NumPy over the MRPT cells with MRPT's log-odds table).
    assert_eq!((map.width, map.height, map.meta.resolution), (700, 650, 0.04));
    assert_eq!(map.data.iter().filter(|&&v| v == 0).count(), 85787);
    assert_eq!(map.data.iter().filter(|&&v| v == 100).count(), 3317);
    let g = from_static_map(&map, &MapGraphOptions::default()).unwrap();
    assert_eq!(g.state_count(), 4 * 85787);
    assert!(g.heap_bytes() as f64 / 85787.0 < 8.0, "{} bytes per free cell", g.heap_bytes() as f64 / 85787.0);
    let lm = g.landmarks(4).unwrap();
    // Far pairs within one component: plan length = BFS length, A* (with and without landmarks)
    // = Dijkstra's cost.
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let n = g.state_count() as u32;
    let mut checked = 0;
    while checked < 6 {
        let (s, t) = (rng.random_range(0..n), rng.random_range(0..n));
        let Some(steps) = bfs_steps(&map, g.state(s).cell, g.state(t).cell) else { continue };
        if steps < 100 {
            continue;
        }
        let p = shortest_path_with(&g, s, t, Search::Dijkstra).unwrap();
        assert!((p.length_m - steps as f64 * 0.04).abs() < 1e-9, "{} m vs BFS {steps} steps", p.length_m);
        for q in [shortest_path_with(&g, s, t, Search::AStar).unwrap(), shortest_path_landmarks(&g, s, t, Search::AStar, Some(&lm)).unwrap()] {
            assert!((q.cost - p.cost).abs() <= 1e-9 * p.cost, "A* {} vs Dijkstra {}", q.cost, p.cost);
        }
        checked += 1;
    }
    // The materialised reference agrees state for state and edge for edge.
    let b = from_static_map_explicit(&map, &MapGraphOptions::default()).unwrap();
    assert_same_graph(&g, &b, 12, 5);
}

#[test]
fn the_malaga_campus_map_imports_at_full_size() {
    let d = tempfile::tempdir().unwrap();
    let yaml = mrpt_map("2006-MalagaCampus.gridmap.gz", d.path());
    let map = StaticMap::load(&yaml).unwrap();
    assert_eq!((map.width, map.height, map.meta.resolution, map.meta.origin), (1888, 2738, 0.08, [-10.0, -127.04, 0.0]));
    assert_eq!(map.data.iter().filter(|&&v| v == 0).count(), 1_645_138);
    let g = from_static_map(&map, &MapGraphOptions::default()).unwrap();
    assert_eq!(g.state_count(), 4 * 1_645_138);
    // A 1 m plan touches a few states only (the labels are allocated lazily).
    let s = g.state_at(&Pose::new(20.0, 0.0, 0.0, 0.0), "start").unwrap();
    let t = g.state_at(&Pose::new(21.0, 0.0, 0.0, 0.0), "goal").unwrap();
    let p = shortest_path_with(&g, s, t, Search::Dijkstra).unwrap();
    assert_eq!(p.actions, vec![Action::Forward; 12]);
}

fn write_map(dir: &Path, yaml: &str, image: &[u8]) -> PathBuf {
    std::fs::write(dir.join("m.pgm"), image).unwrap();
    let p = dir.join("m.yaml");
    std::fs::write(&p, yaml).unwrap();
    p
}

#[test]
fn malformed_maps_give_clear_errors() {
    let d = tempfile::tempdir().unwrap();
    let ok = "image: m.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
    let raster = b"P5 2 2 255\n\xfe\xfe\x00\xfe";
    let err = |yaml: &str, image: &[u8]| StaticMap::load(&write_map(d.path(), yaml, image)).unwrap_err().to_string();
    assert!(StaticMap::load(&write_map(d.path(), ok, raster)).is_ok());
    // A 20-byte PGM claiming 100000 x 100000 pixels: refused from its header.
    let huge = b"P5 100000 100000 25\n";
    assert_eq!(huge.len(), 20);
    let e = err(ok, huge);
    assert!(e.contains("m.pgm: bad map image: truncated raster: 100000x100000") && e.contains("needs 10000000000 bytes, found 0"), "{e}");
    let e = err(ok, &raster[..raster.len() - 1]);
    assert!(e.contains("m.pgm") && e.contains("truncated raster"), "{e}");
    let e = err(ok, b"P7 2 2 255\n\x00\x00\x00\x00");
    assert!(e.contains("m.pgm") && e.contains("not a PGM (P5/P2) and not a readable PNG/JPEG"), "{e}");
    let e = err(&ok.replace("0.05", ".nan"), raster);
    assert!(e.contains("m.yaml: key 'resolution': expected a finite number"), "{e}");
    let e = err(&ok.replace("0.196", "-0.2"), raster);
    assert!(e.contains("m.yaml: key 'free_thresh': expected a probability in [0, 1], got -0.2"), "{e}");
    let e = err(&ok.replace("0.65", "-0.65"), raster);
    assert!(e.contains("key 'occupied_thresh'") && e.contains("-0.65"), "{e}");
    // The CLI: exit 2 and the same message.
    let yaml = write_map(d.path(), ok, huge);
    let out = Command::new(env!("CARGO_BIN_EXE_vloc")).args(["plan", "--map", yaml.to_str().unwrap(), "--from", "0,0,0", "--to", "0,0,0"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("truncated raster"));
}

#[test]
fn inflation_keeps_plans_off_the_walls_but_not_off_unknown_space() {
    // A 1 m-resolution corridor: occupied row, 5 free rows, unknown row.
    let (w, h) = (12, 7);
    let mut gray = vec![254u8; w * h];
    gray[..w].fill(0); // top image row: occupied
    gray[(h - 1) * w..].fill(205); // bottom image row: unknown
    let map = StaticMap::from_gray(MapMeta { resolution: 1.0, origin: [0.0, 0.0, 0.0], ..meta(1.0) }, w, h, &gray);
    let free_rows = |o: MapGraphOptions| {
        let g = from_static_map(&map, &o).unwrap();
        (0..h as i64).filter(|&r| g.find(Cell { col: 5, row: r }, 0).is_some()).collect::<Vec<_>>()
    };
    assert_eq!(free_rows(MapGraphOptions::default()), vec![1, 2, 3, 4, 5]);
    // --inflate 2: rows within 2 m of the occupied row (row 6) go; unknown row 0 is not inflated.
    assert_eq!(free_rows(MapGraphOptions { inflate_m: 2.0, ..Default::default() }), vec![1, 2, 3]);
    // The robot radius keeps off everything not free, the map's edge included.
    assert_eq!(free_rows(MapGraphOptions { robot_radius_m: 1.0, ..Default::default() }), vec![2, 3, 4]);
    // A plan between two corridor cells keeps to the allowed rows.
    let g = from_static_map(&map, &MapGraphOptions { inflate_m: 2.0, ..Default::default() }).unwrap();
    let (s, t) = (g.state_at(&Pose::new(0.5, 3.5, 0.0, 0.0), "start").unwrap(), g.state_at(&Pose::new(11.5, 1.5, 0.0, 0.0), "goal").unwrap());
    let p = shortest_path_with(&g, s, t, Search::Dijkstra).unwrap();
    assert!(p.states.iter().all(|&x| g.state(x).cell.row <= 3));
    assert!(from_static_map(&map, &MapGraphOptions { inflate_m: -1.0, ..Default::default() }).is_err());
    let out = Command::new(env!("CARGO_BIN_EXE_vloc")).args(["plan", "--map", "x.yaml", "--from", "0,0,0", "--to", "0,0,0", "--inflate", "abc"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn the_shared_planner_searches_first_then_builds_a_tree_for_a_repeated_goal() {
    let map = random_map(40, 30, 11);
    let g = Arc::new(from_static_map(&map, &MapGraphOptions::default()).unwrap());
    let planner = SharedPlanner::new(g.clone(), Search::AStar, 1 << 30);
    let n = g.state_count() as u32;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (s, t) = loop {
        let (s, t) = (rng.random_range(0..n), rng.random_range(0..n));
        if shortest_path_with(&g, s, t, Search::Dijkstra).is_ok() && s != t {
            break (s, t);
        }
    };
    let reference = shortest_path_with(&g, s, t, Search::Dijkstra).unwrap();
    let (p1, r1) = planner.plan(s, t).unwrap();
    assert_eq!(r1, PlanRoute::Search);
    assert!(!planner.is_cached(t));
    let (p2, r2) = planner.plan(s, t).unwrap(); // asked again: the tree is built in the background
    assert_eq!(r2, PlanRoute::Search);
    let t0 = std::time::Instant::now();
    while (planner.is_building() || !planner.is_cached(t)) && t0.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let (p3, r3) = planner.plan(s, t).unwrap();
    assert_eq!(r3, PlanRoute::Tree);
    for p in [&p1, &p2, &p3] {
        assert!((p.cost - reference.cost).abs() <= 1e-9 * reference.cost.max(1.0));
    }
    let (bytes, trees) = planner.cache_usage();
    assert_eq!((bytes, trees), (9 * g.state_count(), 1));
    // A budget below one tree keeps none (and still answers).
    let tight = SharedPlanner::new(g.clone(), Search::Dijkstra, 100);
    assert!(tight.prepare(t).is_ok());
    assert_eq!(tight.cache_usage(), (0, 0));
}

#[test]
fn cli_imports_an_mrpt_map_and_rejects_a_bad_one() {
    let d = tempfile::tempdir().unwrap();
    let src = Path::new(MRPT_DATASETS).join("uwb_ro-localization_demo_map.gridmap.gz");
    assert!(src.exists(), "{} is missing: install Debian's mrpt-common (./setup.sh does)", src.display());
    let out_dir = d.path().join("uwb");
    let out = Command::new(env!("CARGO_BIN_EXE_vloc")).args(["map", "import-mrpt", "--input", src.to_str().unwrap(), "--out", out_dir.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("700 x 650 cells at 0.04 m, 85787 free"));
    let yaml = out_dir.join("map.yaml");
    let plan = Command::new(env!("CARGO_BIN_EXE_vloc")).args(["plan", "--map", yaml.to_str().unwrap(), "--from", "0,0,0", "--to", "1,0,0", "--json", "--search", "astar", "--inflate", "0.1"]).output().unwrap();
    assert!(plan.status.success(), "{}", String::from_utf8_lossy(&plan.stderr));
    let bad = d.path().join("bad.gridmap");
    std::fs::write(&bad, b"\x93COccupancyGridMap2D\x03\x08").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_vloc")).args(["map", "import-mrpt", "--input", bad.to_str().unwrap(), "--out", d.path().join("x").to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad.gridmap: bad MRPT grid map"));
}

