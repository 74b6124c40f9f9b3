//! `vloc bench index`: search latency and recall of HNSW vs the exact scan on synthetic
//! L2-normalised vectors, the exact scan against the memory-bandwidth limit, and build cost.
//!
//! Two data sets, reported separately because HNSW behaves very differently on them:
//! - `iid`: independent uniform vectors, normalised. In high dimension all pairwise distances
//!   concentrate, so the graph has no locality to exploit: HNSW's worst case.
//! - `clustered`: vectors near a 3-D manifold (random Fourier features of a position along a
//!   random-walk trajectory plus a heading, plus 5% noise), as place descriptors along a
//!   camera trajectory are. Queries are fresh points of the same manifold.
//!
//! Searches are timed one query at a time on the calling thread (single thread). Builds use
//! the rayon pool (report its size). The bandwidth limit is measured in the same run, with a
//! trivial reduction over (a) a 2 GiB buffer (beyond the L3) and (b) the very bytes of each
//! scanned matrix; the exact-scan row compares its latency with (b).

use crate::index::exact;
use crate::index::graph::{HnswGraph, HnswParams, Quantization};
use crate::index::sq8::{self, Sq8};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::fmt::Write as _;
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DataKind {
    Iid,
    Clustered,
}

impl DataKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            DataKind::Iid => "iid",
            DataKind::Clustered => "clustered",
        }
    }
}

#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// (dim, N) cases.
    pub cases: Vec<(usize, usize)>,
    pub data: Vec<DataKind>,
    pub efs: Vec<usize>,
    /// Graph storages built and searched per case (`params.quantization` is ignored).
    pub quantizations: Vec<Quantization>,
    /// Candidates the 8-bit scan re-scores in f32.
    pub scan8_rescore: usize,
    /// Queries timed per case for HNSW (exact is timed on fewer for large N, see `exact_queries`).
    pub queries: usize,
    pub exact_queries: usize,
    pub params: HnswParams,
    /// Skip HNSW builds for cases with more than this many elements (N x dim), to bound run time.
    pub hnsw_max_elements: usize,
    /// The same bound for iid data, whose builds are ~5x slower (no locality to exploit).
    pub iid_hnsw_max_elements: usize,
    pub seed: u64,
    pub progress: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Bandwidth {
    pub buffer_bytes: u64,
    pub gb_per_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ExactRow {
    pub data: String,
    pub dim: usize,
    pub n: usize,
    pub bytes: u64,
    pub queries: usize,
    pub p50_ms: f64,
    /// p50 of this thread's CPU time per query (robust to other jobs on the machine).
    pub cpu_p50_ms: f64,
    /// N x dim x 4 / DRAM read bandwidth (the 2 GiB measurement).
    pub dram_bound_ms: f64,
    /// Time of a trivial reduction over the same bytes (best of 3): the achievable floor here.
    pub read_same_bytes_ms: f64,
    /// p50 / read_same_bytes.
    pub ratio: f64,
    /// The 8-bit scan (a quarter of the bytes) + f32 re-scoring of the best `scan8_rescore`.
    pub scan8_p50_ms: f64,
    pub scan8_recall_at_1: f64,
    pub scan8_recall_at_10: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct HnswRow {
    pub data: String,
    pub dim: usize,
    pub n: usize,
    /// Vectors in the graph: "none" (f32) or "sq8" (codes, candidates re-scored in f32).
    pub quantization: String,
    pub ef: usize,
    pub p50_ms: f64,
    pub p90_ms: f64,
    /// p50 of this thread's CPU time per query.
    pub cpu_p50_ms: f64,
    /// Share of queries whose HNSW top-1 is the exact top-1.
    pub recall_at_1: f64,
    /// Mean overlap of HNSW top-10 with exact top-10.
    pub recall_at_10: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BuildRow {
    pub data: String,
    pub dim: usize,
    pub n: usize,
    pub quantization: String,
    pub threads: usize,
    pub seconds: f64,
    pub inserts_per_s: f64,
    /// hnsw_rs dump (graph + data) per entry, bytes; the index also stores dim x 4 of descriptors.
    pub hnsw_dump_bytes_per_entry: f64,
    pub descriptor_bytes_per_entry: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub cpu_features: String,
    /// /proc/loadavg at start and end: the machine is shared, figures are only as quiet as it was.
    pub loadavg_start: String,
    pub loadavg_end: String,
    pub rayon_threads: usize,
    pub params: HnswParams,
    pub scan8_rescore: usize,
    pub dram: Bandwidth,
    pub exact: Vec<ExactRow>,
    pub hnsw: Vec<HnswRow>,
    pub build: Vec<BuildRow>,
    pub skipped: Vec<String>,
    pub seconds: f64,
}

/// Row-major `n x dim` synthetic vectors, L2-normalised; deterministic in `seed` and
/// generated in parallel (per-row seeded RNG).
pub fn synthetic(kind: DataKind, n: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut v = vec![0f32; n * dim];
    match kind {
        DataKind::Iid => {
            v.par_chunks_mut(dim).enumerate().for_each(|(i, row)| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                row.iter_mut().for_each(|x| *x = rng.random_range(-1.0f32..1.0));
            });
        }
        DataKind::Clustered => {
            // The manifold (frequencies and phases) depends on the dimension only, so database
            // and query sets drawn with different seeds lie on the same manifold.
            let mut frng = ChaCha8Rng::seed_from_u64(0x5EED ^ dim as u64);
            let f: Vec<[f32; 4]> = (0..dim)
                .map(|_| [frng.random_range(-0.6..0.6), frng.random_range(-0.6..0.6), frng.random_range(-1.0..1.0), frng.random_range(0.0..6.283)])
                .collect();
            // Latent points: positions along one random-walk trajectory (0.5 m steps in a
            // 100 m square) and a heading, with the walk index spread over the rows.
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let (mut x, mut y, mut h) = (50f32, 50f32, 0f32);
            let latent: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    h += rng.random_range(-0.3..0.3);
                    x = (x + 0.5 * h.cos()).clamp(0.0, 100.0);
                    y = (y + 0.5 * h.sin()).clamp(0.0, 100.0);
                    [x, y, rng.random_range(0.0..6.283f32)]
                })
                .collect();
            v.par_chunks_mut(dim).zip(latent.par_iter()).enumerate().for_each(|(i, (row, z))| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                for (x, fj) in row.iter_mut().zip(&f) {
                    *x = (fj[0] * z[0] + fj[1] * z[1] + fj[2] * z[2].sin() * 3.0 + fj[3]).sin() + 0.05 * rng.random_range(-1.0f32..1.0);
                }
            });
        }
    }
    v.par_chunks_mut(dim).for_each(|row| {
        let n = exact::dot(row, row).sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    });
    v
}

/// Trivial streaming reduction (wrapping u64 adds, 8 independent lanes): bandwidth-bound on
/// any buffer larger than the caches.
fn read_sum(bytes: &[u8]) -> u64 {
    let mut acc = [0u64; 8];
    let chunks = bytes.chunks_exact(64);
    let rem = chunks.remainder();
    for c in chunks {
        for (i, a) in acc.iter_mut().enumerate() {
            *a = a.wrapping_add(u64::from_le_bytes(c[i * 8..i * 8 + 8].try_into().expect("8 bytes")));
        }
    }
    rem.iter().fold(acc.iter().fold(0u64, |s, a| s.wrapping_add(*a)), |s, b| s.wrapping_add(*b as u64))
}

/// Best-of-`reps` seconds to stream `bytes` once.
fn time_read(bytes: &[u8], reps: usize) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        std::hint::black_box(read_sum(std::hint::black_box(bytes)));
        best = best.min(t.elapsed().as_secs_f64());
    }
    best
}

fn as_bytes(v: &[f32]) -> &[u8] {
    // SAFETY: f32 has no padding or invalid bit patterns as u8; the length is scaled exactly.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

/// Measure single-thread DRAM read bandwidth on a 2 GiB buffer (4x the 480 MiB L3 seen here).
pub fn dram_bandwidth() -> Bandwidth {
    let n = 2usize << 30;
    let buf: Vec<u8> = (0..n).into_par_iter().map(|i| i as u8).collect();
    let s = time_read(&buf, 3);
    Bandwidth { buffer_bytes: n as u64, gb_per_s: n as f64 / s / 1e9 }
}



pub fn run(cfg: &BenchConfig) -> BenchReport {
    let t0 = Instant::now();
    let log = |s: String| {
        if cfg.progress {
            eprintln!("[bench index {:>6.1} s] {s}", t0.elapsed().as_secs_f64());
        }
    };
    let dram = dram_bandwidth();
    log(format!("DRAM read bandwidth (1 thread, 2 GiB): {:.2} GB/s", dram.gb_per_s));
    let mut rep = BenchReport {
        cpu_features: cpu_features(),
        loadavg_start: loadavg(),
        loadavg_end: String::new(),
        rayon_threads: rayon::current_num_threads(),
        params: cfg.params,
        scan8_rescore: cfg.scan8_rescore,
        dram,
        exact: vec![],
        hnsw: vec![],
        build: vec![],
        skipped: vec![],
        seconds: 0.0,
    };
    for &(dim, n) in &cfg.cases {
        for &kind in &cfg.data {
            let data = synthetic(kind, n, dim, cfg.seed);
            let nq = cfg.queries.max(1);
            let queries = synthetic(kind, nq, dim, cfg.seed.wrapping_add(1_000_003));
            log(format!("{} d={dim} N={n}: data generated", kind.as_str()));

            // Ground truth (parallel exact scan, not timed) and the timed single-thread scan.
            let truth: Vec<Vec<usize>> = queries
                .chunks_exact(dim)
                .map(|q| exact::top_k(&exact::scan(&data, dim, q, true), 10).into_iter().map(|(i, _)| i).collect())
                .collect();
            let neq = cfg.exact_queries.clamp(1, nq);
            let mut scores = vec![0f32; n];
            let (lat, cpu): (Vec<f64>, Vec<f64>) = queries
                .chunks_exact(dim)
                .take(neq)
                .map(|q| {
                    let (t, c) = (Instant::now(), crate::util::thread_cpu_ms());
                    exact::scan_into(&data, dim, q, &mut scores);
                    std::hint::black_box(exact::top_k(&scores, 10));
                    (t.elapsed().as_secs_f64() * 1e3, crate::util::thread_cpu_ms() - c)
                })
                .unzip();
            let bytes = (n * dim * 4) as u64;
            let read_ms = time_read(as_bytes(&data), 3) * 1e3;
            let p50 = crate::util::quantile(&lat, 0.5);

            // The 8-bit scan: codes made once (not timed, as the index makes them once), the
            // query encoded, every row scored, the best re-scored in f32, all timed.
            let quant = Sq8::fit(&data);
            let codes = quant.encode_matrix(&data, dim);
            let mut iscores = vec![0i32; n];
            let (mut lat8, mut r1_8, mut r10_8) = (Vec::with_capacity(nq), 0usize, 0usize);
            for (q, t) in queries.chunks_exact(dim).zip(&truth) {
                let st = Instant::now();
                sq8::scan_into(&codes, dim, &quant.encode(q), &mut iscores);
                let mut hits: Vec<(usize, f32)> = sq8::top_k_i32(&iscores, cfg.scan8_rescore.max(10))
                    .into_iter()
                    .map(|id| (id, exact::dot(&data[id * dim..(id + 1) * dim], q)))
                    .collect();
                hits.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
                hits.truncate(10);
                lat8.push(st.elapsed().as_secs_f64() * 1e3);
                r1_8 += (hits.first().map(|r| r.0) == t.first().copied()) as usize;
                r10_8 += t.iter().filter(|id| hits.iter().any(|r| r.0 == **id)).count();
                if lat8.len() >= neq.max(nq.min(50)) {
                    break;
                }
            }
            let n8 = lat8.len();
            drop(codes);
            rep.exact.push(ExactRow {
                data: kind.as_str().into(),
                dim,
                n,
                bytes,
                queries: neq,
                p50_ms: p50,
                cpu_p50_ms: crate::util::quantile(&cpu, 0.5),
                dram_bound_ms: bytes as f64 / (rep.dram.gb_per_s * 1e9) * 1e3,
                read_same_bytes_ms: read_ms,
                ratio: p50 / read_ms,
                scan8_p50_ms: crate::util::quantile(&lat8, 0.5),
                scan8_recall_at_1: r1_8 as f64 / n8 as f64,
                scan8_recall_at_10: r10_8 as f64 / (10 * n8) as f64,
            });
            log(format!("exact p50 {p50:.3} ms (read of the same bytes {read_ms:.3} ms)"));

            let limit = if kind == DataKind::Iid { cfg.iid_hnsw_max_elements.min(cfg.hnsw_max_elements) } else { cfg.hnsw_max_elements };
            if n * dim > limit {
                rep.skipped.push(format!(
                    "HNSW {} d={dim} N={n}: N x dim over the limit {limit} (--hnsw-max-elements / --iid-hnsw-max-elements)",
                    kind.as_str()
                ));
                continue;
            }
            for &quantization in &cfg.quantizations {
                let params = HnswParams { quantization, ..cfg.params };
                let qs = quantization.as_str();
                let tb = Instant::now();
                let g = HnswGraph::build(&data, dim, params, &|_| {});
                let secs = tb.elapsed().as_secs_f64();
                let dump_bytes = dump_size(&g).unwrap_or(f64::NAN);
                rep.build.push(BuildRow {
                    data: kind.as_str().into(),
                    dim,
                    n,
                    quantization: qs.into(),
                    threads: rayon::current_num_threads(),
                    seconds: secs,
                    inserts_per_s: n as f64 / secs,
                    hnsw_dump_bytes_per_entry: dump_bytes / n as f64,
                    descriptor_bytes_per_entry: dim * 4,
                });
                log(format!("hnsw ({qs}) build {secs:.1} s"));
                for &ef in &cfg.efs {
                    let mut lat = Vec::with_capacity(nq);
                    let mut cpu = Vec::with_capacity(nq);
                    let (mut r1, mut r10) = (0usize, 0usize);
                    for (q, t) in queries.chunks_exact(dim).zip(&truth) {
                        let (st, c) = (Instant::now(), crate::util::thread_cpu_ms());
                        // Timed with the f32 re-scoring, as `PlaceIndex::search` runs it.
                        let res = g.search_rescored(&data, dim, q, 10, ef);
                        lat.push(st.elapsed().as_secs_f64() * 1e3);
                        cpu.push(crate::util::thread_cpu_ms() - c);
                        r1 += (res.first().map(|r| r.0) == t.first().copied()) as usize;
                        r10 += t.iter().filter(|id| res.iter().any(|r| r.0 == **id)).count();
                    }
                    let l = super::stats::Latency::of(&lat);
                    let (p50, p90) = (l.p50_ms, l.p90_ms);
                    rep.hnsw.push(HnswRow {
                        data: kind.as_str().into(),
                        dim,
                        n,
                        quantization: qs.into(),
                        ef,
                        p50_ms: p50,
                        p90_ms: p90,
                        cpu_p50_ms: crate::util::quantile(&cpu, 0.5),
                        recall_at_1: r1 as f64 / nq as f64,
                        recall_at_10: r10 as f64 / (10 * nq) as f64,
                    });
                    log(format!("hnsw ({qs}) ef={ef}: p50 {p50:.3} ms, recall@1 {:.3}", r1 as f64 / nq as f64));
                }
            }
        }
    }
    rep.seconds = t0.elapsed().as_secs_f64();
    rep.loadavg_end = loadavg();
    rep
}

fn loadavg() -> String {
    crate::util::loadavg().map(|l| format!("{l:.2}")).join(" ")
}

/// On-disk size of the hnsw_rs dump (graph + data files), bytes.
fn dump_size(g: &HnswGraph) -> Option<f64> {
    let d = tempfile::tempdir().ok()?;
    let base = g.dump(d.path(), "bench").ok()?;
    let (a, b) = HnswGraph::file_names(&base);
    let s = std::fs::metadata(d.path().join(a)).ok()?.len() + std::fs::metadata(d.path().join(b)).ok()?.len();
    Some(s as f64)
}

fn cpu_features() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let mut f = vec![];
        if std::arch::is_x86_feature_detected!("avx512f") {
            f.push("avx512f");
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            f.push("avx2");
        }
        if std::arch::is_x86_feature_detected!("fma") {
            f.push("fma");
        }
        f.join(",")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        String::from("non-x86")
    }
}

impl BenchReport {
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "vloc bench index: CPU {}, rayon threads {}, HNSW M = {}, ef_construction = {}; DRAM read {:.2} GB/s (1 thread, 2 GiB)\n",
            self.cpu_features, self.rayon_threads, self.params.max_nb_connection, self.params.ef_construction, self.dram.gb_per_s
        );
        let _ = writeln!(s, "Exact scan (1 thread, top-10); scan8 = 8-bit codes ({} kernel), best {} re-scored in f32:\n", sq8::scan_kernel(), self.scan8_rescore);
        let _ = writeln!(s, "| data | dim | N | MB | p50 ms | CPU p50 ms | read same bytes ms | DRAM bound ms | p50 / read | scan8 p50 ms | scan8 recall@1 | scan8 recall@10 |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
        for r in &self.exact {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.0} | {:.3} | {:.3} | {:.3} | {:.3} | {:.2} | {:.3} | {:.3} | {:.3} |",
                r.data,
                r.dim,
                r.n,
                r.bytes as f64 / 1e6,
                r.p50_ms,
                r.cpu_p50_ms,
                r.read_same_bytes_ms,
                r.dram_bound_ms,
                r.ratio,
                r.scan8_p50_ms,
                r.scan8_recall_at_1,
                r.scan8_recall_at_10
            );
        }
        let _ = writeln!(s, "\nHNSW search (1 thread, k = 10, including the f32 re-scoring; recall vs exact):\n");
        let _ = writeln!(s, "| data | dim | N | vectors | ef | p50 ms | p90 ms | CPU p50 ms | recall@1 | recall@10 |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        for r in &self.hnsw {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                r.data, r.dim, r.n, r.quantization, r.ef, r.p50_ms, r.p90_ms, r.cpu_p50_ms, r.recall_at_1, r.recall_at_10
            );
        }
        let _ = writeln!(s, "\nHNSW build:\n");
        let _ = writeln!(s, "| data | dim | N | vectors | threads | s | inserts/s | hnsw dump B/entry | descriptors B/entry |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
        for r in &self.build {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {:.1} | {:.0} | {:.0} | {} |",
                r.data, r.dim, r.n, r.quantization, r.threads, r.seconds, r.inserts_per_s, r.hnsw_dump_bytes_per_entry, r.descriptor_bytes_per_entry
            );
        }
        for k in &self.skipped {
            let _ = writeln!(s, "\nskipped: {k}");
        }
        let _ = writeln!(s, "\ntotal {:.0} s; load average {} at start, {} at end (2 shared cores)", self.seconds, self.loadavg_start, self.loadavg_end);
        s
    }
}
