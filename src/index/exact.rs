//! Exact brute-force search: one matrix-vector product over the row-major descriptor matrix,
//! then a top-k selection.
//!
//! The scan is memory-bound for any database that does not fit in cache (each descriptor is
//! read once and used for 2 flops per element), so the kernel only has to keep up with DRAM:
//! 64 independent f32 accumulators per row let LLVM emit packed multiply-adds without any
//! reassociation of a single serial sum (which it may not do for floats). The AVX2+FMA and
//! AVX-512 copies are selected at run time because the crate is compiled for baseline x86-64
//! (SSE2), whose 4-wide adds cannot saturate memory bandwidth from one core.

use rayon::prelude::*;

/// Accumulator lanes per row. 64 f32 = four AVX-512 or eight AVX2 registers: independent
/// FMA chains enough to cover the 4-cycle FMA latency at 2 issues per cycle. (With 16 lanes,
/// one zmm register, every FMA waited for the previous one: 2.5x slower on L3-resident data.)
const LANES: usize = 64;

/// Rows per parallel task when scanning with rayon: large enough that task overhead is
/// negligible (~1 MB of descriptors at d = 1280), small enough to balance two cores.
const ROWS_PER_TASK: usize = 256;

/// Below this many matrix elements a parallel scan costs more in task overhead than it saves.
pub const PARALLEL_MIN_ELEMENTS: usize = 1 << 21;

#[inline(always)]
fn dot_generic<const FMA: bool>(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0f32; LANES];
    let (ca, ra) = (a.chunks_exact(LANES), a.chunks_exact(LANES).remainder());
    let cb = b.chunks_exact(LANES);
    let rb = cb.remainder();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            // mul_add only where FMA exists: without it `mul_add` is a libm call.
            acc[i] = if FMA { x[i].mul_add(y[i], acc[i]) } else { acc[i] + x[i] * y[i] };
        }
    }
    let mut tail = 0f32;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    // Pairwise reduction of the lanes (also vectorised).
    let mut w = LANES / 2;
    while w > 0 {
        for i in 0..w {
            acc[i] += acc[i + w];
        }
        w /= 2;
    }
    acc[0] + tail
}

#[inline(always)]
fn scan_generic<const FMA: bool>(matrix: &[f32], dim: usize, q: &[f32], out: &mut [f32]) {
    for (row, o) in matrix.chunks_exact(dim).zip(out.iter_mut()) {
        *o = dot_generic::<FMA>(row, q);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn scan_avx512(matrix: &[f32], dim: usize, q: &[f32], out: &mut [f32]) {
    scan_generic::<true>(matrix, dim, q, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scan_avx2(matrix: &[f32], dim: usize, q: &[f32], out: &mut [f32]) {
    scan_generic::<true>(matrix, dim, q, out)
}

/// Dot products of `q` with every row of `matrix` (row-major, `dim` columns) into `out`,
/// single-threaded, with the widest SIMD the CPU has.
pub fn scan_into(matrix: &[f32], dim: usize, q: &[f32], out: &mut [f32]) {
    assert_eq!(q.len(), dim, "query dimension");
    assert_eq!(matrix.len(), dim * out.len(), "matrix is out.len() x dim");
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the features the function was compiled for were detected at run time.
            return unsafe { scan_avx512(matrix, dim, q, out) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            return unsafe { scan_avx2(matrix, dim, q, out) };
        }
    }
    scan_generic::<false>(matrix, dim, q, out)
}

/// Dot product of two equal-length vectors with the same kernel as the scan.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut out = [0f32; 1];
    scan_into(a, a.len(), b, &mut out);
    out[0]
}

/// Similarities of `q` with all rows; parallel over row blocks when `parallel` and the matrix
/// is large enough for it to pay.
pub fn scan(matrix: &[f32], dim: usize, q: &[f32], parallel: bool) -> Vec<f32> {
    let n = if dim == 0 { 0 } else { matrix.len() / dim };
    let mut out = vec![0f32; n];
    if parallel && matrix.len() >= PARALLEL_MIN_ELEMENTS {
        out.par_chunks_mut(ROWS_PER_TASK)
            .zip(matrix.par_chunks(ROWS_PER_TASK * dim))
            .for_each(|(o, m)| scan_into(m, dim, q, o));
    } else {
        scan_into(matrix, dim, q, &mut out);
    }
    out
}

/// Indices of the `k` largest scores, best first; ties broken by the lower index so results are
/// deterministic. NaN scores never occur (vectors are validated finite before they get here).
pub fn top_k(scores: &[f32], k: usize) -> Vec<(usize, f32)> {
    let k = k.min(scores.len());
    if k == 0 {
        return Vec::new();
    }
    if k <= SMALL_K {
        // One pass keeping a sorted buffer of k: after the first few hundred rows almost every
        // score fails the single comparison with the current k-th best, so this costs about a
        // read of `scores` instead of materialising and partitioning N (index, score) pairs.
        let mut best: Vec<(usize, f32)> = Vec::with_capacity(k + 1);
        for (i, &s) in scores.iter().enumerate() {
            if best.len() == k && s <= best[k - 1].1 {
                continue; // equal scores keep the earlier (lower) index
            }
            let pos = best.partition_point(|e| e.1 >= s);
            best.insert(pos, (i, s));
            best.truncate(k);
        }
        return best;
    }
    let better = |a: &(usize, f32), b: &(usize, f32)| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0));
    let mut idx: Vec<(usize, f32)> = scores.iter().copied().enumerate().collect();
    if k < idx.len() {
        idx.select_nth_unstable_by(k - 1, better);
        idx.truncate(k);
    }
    idx.sort_unstable_by(better);
    idx
}

/// Up to this k the insertion buffer beats select_nth on the whole score vector.
const SMALL_K: usize = 128;

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32]) -> f64 {
        a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
    }

    #[test]
    fn scan_matches_naive_for_odd_dims() {
        for dim in [1usize, 7, 16, 17, 33, 1280] {
            let n = 37;
            let m: Vec<f32> = (0..n * dim).map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0).collect();
            let q: Vec<f32> = (0..dim).map(|i| ((i * 104729 % 997) as f32 / 498.5) - 1.0).collect();
            for parallel in [false, true] {
                let s = scan(&m, dim, &q, parallel);
                for (r, &v) in s.iter().enumerate() {
                    let want = naive(&m[r * dim..(r + 1) * dim], &q);
                    assert!((v as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()), "dim {dim} row {r}: {v} vs {want}");
                }
            }
        }
    }

    #[test]
    fn top_k_orders_and_breaks_ties_by_index() {
        let s = [0.1, 0.9, 0.5, 0.9, -1.0];
        assert_eq!(top_k(&s, 3), vec![(1, 0.9), (3, 0.9), (2, 0.5)]);
        assert_eq!(top_k(&s, 10).len(), 5);
        assert!(top_k(&s, 0).is_empty());
    }

    #[test]
    fn small_and_large_k_paths_agree() {
        let s: Vec<f32> = (0..5000).map(|i| ((i * 7919) % 613) as f32 / 613.0).collect();
        let small = top_k(&s, SMALL_K);
        // Same selection through the select_nth path: take the top SMALL_K of a larger k.
        let large = top_k(&s, SMALL_K + 100);
        assert_eq!(&large[..SMALL_K], &small[..]);
        assert!(small.windows(2).all(|w| w[0].1 > w[1].1 || (w[0].1 == w[1].1 && w[0].0 < w[1].0)));
    }
}
