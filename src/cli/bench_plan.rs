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

fn cell(t: bench::Timing, prec: usize) -> String {
    format!("{:.p$}/{:.p$}", t.wall_ms, t.cpu_ms, p = prec)
}

pub fn run(a: BenchPlanArgs) -> anyhow::Result<()> {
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
