//! `vloc bench index`: HNSW vs exact search figures (see `crate::bench::index`).

use crate::bench::index::{self as bench, BenchConfig, DataKind};
use crate::index::{HnswParams, Quantization};
use clap::Args;

#[derive(Debug, Args)]
pub struct BenchIndexArgs {
    /// Descriptor dimensions.
    #[arg(long, value_delimiter = ',', default_value = "1280,4096")]
    dims: Vec<usize>,
    /// Database sizes (each with every dimension).
    #[arg(long, value_delimiter = ',', default_value = "10000,100000")]
    sizes: Vec<usize>,
    /// Also run N = 1M at dim 512 (HNSW build takes several minutes).
    #[arg(long)]
    million: bool,
    #[arg(long, value_delimiter = ',', value_enum, default_value = "clustered,iid")]
    data: Vec<DataKind>,
    /// HNSW ef values searched.
    #[arg(long, value_delimiter = ',', default_value = "16,32,64,128,256")]
    ef: Vec<usize>,
    /// Queries per case (HNSW latency and recall).
    #[arg(long, default_value_t = 200)]
    queries: usize,
    /// Queries timed for the exact scan.
    #[arg(long, default_value_t = 30)]
    exact_queries: usize,
    /// Graph storages to build and search: f32 ("none") and/or 8-bit codes ("sq8").
    #[arg(long, value_delimiter = ',', value_enum, default_value = "none,sq8")]
    quantization: Vec<Quantization>,
    /// Candidates the 8-bit exact scan re-scores in f32.
    #[arg(long, default_value_t = crate::index::AUTO_RESCORE)]
    scan8_rescore: usize,
    #[arg(long, default_value_t = HnswParams::default().max_nb_connection)]
    m: usize,
    #[arg(long, default_value_t = HnswParams::default().ef_construction)]
    ef_construction: usize,
    /// Skip HNSW for cases with more than this many f32 elements (N x dim); the exact scan
    /// still runs. The default keeps the full run under ~15 minutes on 2 cores.
    #[arg(long, default_value_t = 130_000_000)]
    hnsw_max_elements: usize,
    /// The same limit for iid data (its HNSW builds are ~5x slower).
    #[arg(long, default_value_t = 12_800_000)]
    iid_hnsw_max_elements: usize,
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Print JSON instead of Markdown.
    #[arg(long)]
    json: bool,
}

pub fn run(a: BenchIndexArgs) -> anyhow::Result<()> {
    let mut cases: Vec<(usize, usize)> = a.dims.iter().flat_map(|&d| a.sizes.iter().map(move |&n| (d, n))).collect();
    if a.million {
        cases.push((512, 1_000_000));
    }
    if cases.iter().any(|&(d, n)| d == 0 || n == 0) || a.ef.contains(&0) {
        return Err(crate::cli::BadInput("--dims, --sizes and --ef must be positive".into()).into());
    }
    if a.quantization.is_empty() || a.scan8_rescore == 0 {
        return Err(crate::cli::BadInput("--quantization needs at least one value and --scan8-rescore must be positive".into()).into());
    }
    let params = HnswParams { max_nb_connection: a.m, ef_construction: a.ef_construction, ef_search: 64, ..HnswParams::default() };
    params.validate().map_err(crate::cli::BadInput)?;
    let cfg = BenchConfig {
        cases,
        data: a.data,
        efs: a.ef,
        quantizations: a.quantization,
        scan8_rescore: a.scan8_rescore,
        queries: a.queries,
        exact_queries: a.exact_queries,
        params,
        hnsw_max_elements: a.hnsw_max_elements,
        iid_hnsw_max_elements: a.iid_hnsw_max_elements,
        seed: a.seed,
        progress: true,
    };
    let rep = bench::run(&cfg);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print!("{}", rep.to_markdown());
    }
    Ok(())
}
