//! `vloc bench plan`: planner timings (cold Dijkstra, goal trees, re-plans) on synthetic maps,
//! or with `--map` on a real ROS map (load, graph memory, cold far pairs, cached re-plans).

use crate::bench::plan as bench;

#[derive(Debug, clap::Args)]
pub struct BenchPlanArgs {
    /// Graph sizes in states.
    #[arg(long, value_delimiter = ',', default_value = "10000,100000,1000000")]
    pub sizes: Vec<usize>,
    /// Cold runs per figure (the median is printed).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Re-plans through the cached tree per size (the mean is printed).
    #[arg(long, default_value_t = 2000)]
    pub replans: usize,
    /// Print the rows as JSON lines.
    #[arg(long)]
    pub json: bool,
    /// A real ROS map (map.yaml) to benchmark instead of the synthetic sizes.
    #[arg(long)]
    pub map: Option<std::path::PathBuf>,
    /// With --map: random far start/goal pairs.
    #[arg(long, default_value_t = 9)]
    pub pairs: usize,
    /// With --map: inflation radius in metres (as `vloc plan --inflate`).
    #[arg(long, default_value_t = 0.0)]
    pub inflate: f64,
    /// With --map: also build the materialised reference graph (much more memory) and compare.
    #[arg(long)]
    pub compare_explicit: bool,
}

fn cell(t: bench::Timing, prec: usize) -> String {
    format!("{:.p$}/{:.p$}", t.wall_ms, t.cpu_ms, p = prec)
}

pub fn run(a: BenchPlanArgs) -> anyhow::Result<()> {
    if let Some(map) = &a.map {
        return run_map(map, &a);
    }
    let pb = crate::util::progress(a.sizes.len() as u64, "bench plan");
    let json = a.json;
    if !json {
        pb.suspend(|| {
            println!("times in ms as wall/cpu (cpu = this thread's CPU time, stable when other jobs share the cores)");
            println!(
                "{:>9} {:>9} {:>13} | {:>15} {:>15} {:>15} {:>17} | {:>15} {:>8} {:>15}",
                "states", "edges", "build", "dijkstra", "A*", "goal tree", "petgraph (all)", "replan", "path len", "snap"
            )
        });
    }
    let rows = bench::run(&a.sizes, a.repeats, a.replans, |r| {
        pb.inc(1);
        if json {
            pb.suspend(|| println!("{}", serde_json::to_string(r).expect("row serialises")));
        } else {
            pb.suspend(|| {
                println!(
                    "{:>9} {:>9} {:>13} | {:>15} {:>15} {:>15} {:>17} | {:>15} {:>8.1} {:>15}",
                    r.states,
                    r.edges,
                    cell(r.build, 0),
                    cell(r.dijkstra_cold, 3),
                    cell(r.astar_cold, 3),
                    cell(r.goal_tree, 3),
                    cell(r.petgraph_all, 2),
                    cell(r.replan, 5),
                    r.replan_path_len,
                    cell(r.snap, 5)
                )
            });
        }
    });
    pb.finish_and_clear();
    debug_assert_eq!(rows.len(), a.sizes.len());
    if !json {
        println!("dijkstra = point-to-point corner to corner (cold, fresh buffers); A* = the same query by A*;");
        println!("goal tree = full reverse Dijkstra for a goal; petgraph = petgraph::algo::dijkstra to all nodes (costs only);");
        println!("replan = a whole path walked down a cached goal tree; snap = nearest state to a random pose.");
        println!("targets: dijkstra <= 10 ms at 100k states; replan <= 0.1 ms");
    }
    Ok(())
}

fn run_map(map: &std::path::Path, a: &BenchPlanArgs) -> anyhow::Result<()> {
    let o = bench::MapBenchOptions {
        graph: crate::map::MapGraphOptions { inflate_m: a.inflate, ..Default::default() },
        pairs: a.pairs,
        replans: a.replans,
        compare_explicit: a.compare_explicit,
        seed: 7,
    };
    let load = crate::util::loadavg();
    let r = bench::run_map(map, &o, |m| eprintln!("{m}"))?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!("times in ms as wall/cpu (cpu = this thread's CPU time); load average {:.2} {:.2} {:.2}", load[0], load[1], load[2]);
    println!("map {}: {} x {} cells, {} free; {} states, {} edges", r.map, r.width, r.height, r.free_cells, r.states, r.edges);
    println!("load {}  build {}  graph {:.1} MiB ({:.2} bytes per free cell)  peak RSS after build {:.0} MiB", cell(r.load, 0), cell(r.build, 0), r.graph_bytes as f64 / 1048576.0, r.graph_bytes_per_free_cell, r.peak_rss_after_build_mib);
    println!("{:>9} {:>9} {:>9} {:>9} {:>7} | {:>15} {:>15} {:>15}", "from", "to", "length m", "bfs m", "states", "dijkstra", "A*", "service cold");
    for p in &r.pairs {
        println!("{:>9} {:>9} {:>9.2} {:>9.2} {:>7} | {:>15} {:>15} {:>15}", p.from, p.to, p.length_m, p.bfs_length_m, p.path_states, cell(p.dijkstra, 1), cell(p.astar, 1), cell(p.service_cold, 1));
    }
    let bfs_equal = r.pairs.iter().filter(|p| (p.length_m - p.bfs_length_m).abs() < 1e-6).count();
    println!("p50: dijkstra {}  A* {}  service cold {}  (length = BFS length on {}/{} pairs)", cell(r.dijkstra_p50, 1), cell(r.astar_p50, 1), cell(r.service_cold_p50, 1), bfs_equal, r.pairs.len());
    println!("service set-up (A* landmarks) {} ({:.1} MiB)", cell(r.service_setup, 0), r.landmark_bytes as f64 / 1048576.0);
    println!("goal tree {} ({:.1} MiB); re-plan through it p50 {} (mean {:.0} actions), service cached p50 {}", cell(r.goal_tree_build, 0), r.goal_tree_bytes as f64 / 1048576.0, cell(r.replan_p50, 3), r.replan_path_len, cell(r.service_cached_p50, 3));
    println!("peak RSS {:.0} MiB", r.peak_rss_mib);
    if let Some(e) = &r.explicit {
        println!("materialised reference graph: build {} ({:.1}x), {:.0} MiB ({:.1}x), dijkstra p50 {}, same paths {}/{}, peak RSS {:.0} MiB",
            cell(e.build, 0), e.build.wall_ms / r.build.wall_ms, e.graph_bytes as f64 / 1048576.0, e.graph_bytes as f64 / r.graph_bytes as f64, cell(e.dijkstra_p50, 1), e.same_paths, r.pairs.len(), e.peak_rss_mib);
    }
    println!("A* = plain heading-aware bound; service = the /plan path without HTTP: tree lookup or A* with landmarks, path, report and its JSON");
    println!("targets: load + plan <= 1.5 s and <= 300 MB (vloc plan); service cold p50 <= 50 ms, cached <= 1 ms");
    Ok(())
}
