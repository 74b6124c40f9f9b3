//! `vloc bench plan`: planner timings (cold Dijkstra, goal trees, re-plans) on synthetic maps.

use crate::plan::bench;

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
}

pub fn run(a: BenchPlanArgs) -> anyhow::Result<()> {
    let pb = crate::util::progress(a.sizes.len() as u64, "bench plan");
    let json = a.json;
    if !json {
        pb.suspend(|| println!(
            "{:>9} {:>9} {:>9} | {:>12} {:>9} {:>10} {:>13} | {:>10} {:>8} {:>9}",
            "states", "edges", "build ms", "dijkstra ms", "A* ms", "tree ms", "petgraph ms", "replan ms", "path len", "snap ms"
        ));
    }
    let rows = bench::run(&a.sizes, a.repeats, a.replans, |r| {
        pb.inc(1);
        if json {
            pb.suspend(|| println!("{}", serde_json::to_string(r).expect("row serialises")));
        } else {
            pb.suspend(|| println!(
                "{:>9} {:>9} {:>9.1} | {:>12.3} {:>9.3} {:>10.3} {:>13.3} | {:>10.5} {:>8.1} {:>9.5}",
                r.states, r.edges, r.build_ms, r.dijkstra_cold_ms, r.astar_cold_ms, r.goal_tree_ms, r.petgraph_all_ms, r.replan_ms, r.replan_path_len, r.snap_ms
            ));
        }
    });
    pb.finish_and_clear();
    debug_assert_eq!(rows.len(), a.sizes.len());
    if !json {
        println!("dijkstra = point-to-point corner to corner (cold, fresh buffers); A* = the same query by A*;");
        println!("tree = full reverse Dijkstra building a goal tree;");
        println!("petgraph = petgraph::algo::dijkstra to all nodes (costs only); replan = a whole path walked down a cached tree.");
        println!("targets: dijkstra <= 10 ms at 100k states; replan <= 0.1 ms");
    }
    Ok(())
}
