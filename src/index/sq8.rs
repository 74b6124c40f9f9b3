//! 8-bit scalar quantization of unit descriptors, for candidate generation only.
//!
//! Both searches are memory-bound: an exact scan reads every descriptor once, an HNSW query
//! at d = 4096 reads ~2,000 scattered 16 KB rows (measured: ~1 us each, the time of a DRAM /
//! L3 read, against ~40 ns of arithmetic). Storing a signed byte per component reads 4x fewer
//! bytes. The codes only *propose* candidates: every caller re-scores its candidate list with
//! the f32 descriptors (qdrant's "rescore" step), so the similarities it reports are exact and
//! a quantization error can only cost recall, which `vloc bench index` measures.
//!
//! Scheme: one symmetric scale for the whole matrix, `code = round(x / scale)` clamped to
//! +-127, with `scale` the 99.99th percentile of |x| over (a sample of) the matrix divided by
//! 127: for unit vectors whose components are roughly Gaussian with sigma = 1/sqrt(d), the step
//! is ~0.03 sigma and fewer than 1e-4 of the components clip.
//!
//! Kernels: sums of products / squared differences of i8 pairs widened to i16 and accumulated
//! with `pmaddwd` (AVX-512BW: 32 components per instruction; AVX2: 16), selected at run time
//! because the crate is compiled for baseline x86-64. A 32-bit accumulator holds any dimension
//! below 2^31 / (2 * 254^2) * 32 = 530k components; longer inputs are split.

use serde::{Deserialize, Serialize};

/// Share of |x| kept inside the code range (the rest clips to +-127).
const CLIP_QUANTILE: f64 = 0.9999;
/// Components sampled (evenly strided) to estimate the quantile on large matrices.
const FIT_SAMPLES: usize = 1 << 20;
/// Components per kernel call that keep every i32 lane from overflowing (see the module doc).
const MAX_CHUNK: usize = 1 << 19;

/// The quantizer: one scale for every component.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sq8 {
    /// Value of one code step.
    pub scale: f32,
}

impl Sq8 {
    /// Fit the scale to a matrix of unit vectors (any layout: only the values matter).
    pub fn fit(values: &[f32]) -> Self {
        let stride = (values.len() / FIT_SAMPLES).max(1);
        let mut s: Vec<f32> = values.iter().step_by(stride).map(|x| x.abs()).filter(|x| x.is_finite()).collect();
        if s.is_empty() {
            return Self { scale: 1.0 / 127.0 };
        }
        let i = (((s.len() - 1) as f64) * CLIP_QUANTILE).round() as usize;
        let (_, q, _) = s.select_nth_unstable_by(i, f32::total_cmp);
        // A matrix of zeros (cannot be unit vectors, but stay total) gets a harmless scale.
        let q = if *q > 0.0 { *q } else { 1.0 };
        Self { scale: q / 127.0 }
    }

    pub fn encode_one(&self, x: f32) -> i8 {
        (x / self.scale).round().clamp(-127.0, 127.0) as i8
    }

    /// Codes of `values`, in the same order.
    pub fn encode(&self, values: &[f32]) -> Vec<i8> {
        let inv = 1.0 / self.scale;
        values.iter().map(|x| (x * inv).round().clamp(-127.0, 127.0) as i8).collect()
    }

    /// Codes of a row-major matrix, in parallel over rows.
    pub fn encode_matrix(&self, matrix: &[f32], dim: usize) -> Vec<i8> {
        use rayon::prelude::*;
        let mut out = vec![0i8; matrix.len()];
        let inv = 1.0 / self.scale;
        out.par_chunks_mut(dim.max(1) * 256).zip(matrix.par_chunks(dim.max(1) * 256)).for_each(|(o, m)| {
            for (c, x) in o.iter_mut().zip(m) {
                *c = (x * inv).round().clamp(-127.0, 127.0) as i8;
            }
        });
        out
    }

    /// Approximate dot product of two encoded vectors.
    pub fn dot(&self, a: &[i8], b: &[i8]) -> f32 {
        dot_i8(a, b) as f32 * self.scale * self.scale
    }
}

#[inline(always)]
fn dot_portable(a: &[i8], b: &[i8]) -> i32 {
    a.iter().zip(b).map(|(x, y)| *x as i32 * *y as i32).sum()
}

#[inline(always)]
fn l2_portable(a: &[i8], b: &[i8]) -> i32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = *x as i32 - *y as i32;
            d * d
        })
        .sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// `SQUARED_DIFF`: sum (a - b)^2, otherwise sum a * b. Two accumulators per 64 components
    /// so consecutive `pmaddwd`s do not wait on each other.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn kernel_avx512<const SQUARED_DIFF: bool>(a: &[i8], b: &[i8]) -> i32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let (mut acc0, mut acc1) = (_mm512_setzero_si512(), _mm512_setzero_si512());
        let mut i = 0;
        while i + 64 <= n {
            // SAFETY: i + 64 <= n, so both 32-byte loads at i and i + 32 are in bounds.
            let (a0, b0) = unsafe { (_mm256_loadu_si256(pa.add(i) as *const __m256i), _mm256_loadu_si256(pb.add(i) as *const __m256i)) };
            let (a1, b1) = unsafe { (_mm256_loadu_si256(pa.add(i + 32) as *const __m256i), _mm256_loadu_si256(pb.add(i + 32) as *const __m256i)) };
            let (a0, b0, a1, b1) = (_mm512_cvtepi8_epi16(a0), _mm512_cvtepi8_epi16(b0), _mm512_cvtepi8_epi16(a1), _mm512_cvtepi8_epi16(b1));
            if SQUARED_DIFF {
                let (d0, d1) = (_mm512_sub_epi16(a0, b0), _mm512_sub_epi16(a1, b1));
                acc0 = _mm512_add_epi32(acc0, _mm512_madd_epi16(d0, d0));
                acc1 = _mm512_add_epi32(acc1, _mm512_madd_epi16(d1, d1));
            } else {
                acc0 = _mm512_add_epi32(acc0, _mm512_madd_epi16(a0, b0));
                acc1 = _mm512_add_epi32(acc1, _mm512_madd_epi16(a1, b1));
            }
            i += 64;
        }
        let mut s = _mm512_reduce_add_epi32(_mm512_add_epi32(acc0, acc1));
        let (ta, tb) = (&a[i..n], &b[i..n]);
        s += if SQUARED_DIFF { super::l2_portable(ta, tb) } else { super::dot_portable(ta, tb) };
        s
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn kernel_avx2<const SQUARED_DIFF: bool>(a: &[i8], b: &[i8]) -> i32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let (mut acc0, mut acc1) = (_mm256_setzero_si256(), _mm256_setzero_si256());
        let mut i = 0;
        while i + 32 <= n {
            // SAFETY: i + 32 <= n, so both 16-byte loads at i and i + 16 are in bounds.
            let (a0, b0) = unsafe { (_mm_loadu_si128(pa.add(i) as *const __m128i), _mm_loadu_si128(pb.add(i) as *const __m128i)) };
            let (a1, b1) = unsafe { (_mm_loadu_si128(pa.add(i + 16) as *const __m128i), _mm_loadu_si128(pb.add(i + 16) as *const __m128i)) };
            let (a0, b0, a1, b1) = (_mm256_cvtepi8_epi16(a0), _mm256_cvtepi8_epi16(b0), _mm256_cvtepi8_epi16(a1), _mm256_cvtepi8_epi16(b1));
            if SQUARED_DIFF {
                let (d0, d1) = (_mm256_sub_epi16(a0, b0), _mm256_sub_epi16(a1, b1));
                acc0 = _mm256_add_epi32(acc0, _mm256_madd_epi16(d0, d0));
                acc1 = _mm256_add_epi32(acc1, _mm256_madd_epi16(d1, d1));
            } else {
                acc0 = _mm256_add_epi32(acc0, _mm256_madd_epi16(a0, b0));
                acc1 = _mm256_add_epi32(acc1, _mm256_madd_epi16(a1, b1));
            }
            i += 32;
        }
        let acc = _mm256_add_epi32(acc0, acc1);
        let lanes: [i32; 8] = unsafe { std::mem::transmute(acc) };
        let mut s: i32 = lanes.iter().sum();
        let (ta, tb) = (&a[i..n], &b[i..n]);
        s += if SQUARED_DIFF { super::l2_portable(ta, tb) } else { super::dot_portable(ta, tb) };
        s
    }
}

#[inline]
fn kernel<const SQUARED_DIFF: bool>(a: &[i8], b: &[i8]) -> i32 {
    debug_assert_eq!(a.len(), b.len());
    #[cfg(target_arch = "x86_64")]
    {
        // std caches the CPUID result: each check is one relaxed atomic load.
        if std::arch::is_x86_feature_detected!("avx512bw") {
            // SAFETY: the features the function was compiled for were detected at run time.
            return unsafe { x86::kernel_avx512::<SQUARED_DIFF>(a, b) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { x86::kernel_avx2::<SQUARED_DIFF>(a, b) };
        }
    }
    if SQUARED_DIFF {
        l2_portable(a, b)
    } else {
        dot_portable(a, b)
    }
}

/// Exact integer dot product of two code vectors (64-bit sum over chunks that cannot overflow,
/// saturated into i32: unreachable for unit-vector codes below 10^5 dimensions).
pub fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    if a.len() <= MAX_CHUNK {
        return kernel::<false>(a, b);
    }
    let s: i64 = a.chunks(MAX_CHUNK).zip(b.chunks(MAX_CHUNK)).map(|(x, y)| kernel::<false>(x, y) as i64).sum();
    s.clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

/// Exact integer squared L2 distance of two code vectors (as [`dot_i8`], in u64 then saturated).
pub fn l2sq_i8(a: &[i8], b: &[i8]) -> u32 {
    if a.len() <= MAX_CHUNK {
        return kernel::<true>(a, b) as u32;
    }
    let s: u64 = a.chunks(MAX_CHUNK).zip(b.chunks(MAX_CHUNK)).map(|(x, y)| kernel::<true>(x, y) as u32 as u64).sum();
    s.min(u32::MAX as u64) as u32
}

/// Integer dot products of the query codes with every row of `codes` (row-major, `dim`
/// columns) into `out`, on the calling thread.
pub fn scan_into(codes: &[i8], dim: usize, q: &[i8], out: &mut [i32]) {
    assert_eq!(q.len(), dim, "query dimension");
    assert_eq!(codes.len(), dim * out.len(), "codes are out.len() x dim");
    for (row, o) in codes.chunks_exact(dim).zip(out.iter_mut()) {
        *o = dot_i8(row, q);
    }
}

/// Rows of the `m` largest scores (order among them unspecified: callers re-score). One pass
/// with a sorted buffer of m, as `exact::top_k`: almost every row fails the single comparison
/// with the current m-th best.
pub fn top_k_i32(scores: &[i32], m: usize) -> Vec<usize> {
    let m = m.min(scores.len());
    if m == 0 {
        return Vec::new();
    }
    let mut best: Vec<(i32, usize)> = Vec::with_capacity(m + 1);
    for (i, &s) in scores.iter().enumerate() {
        if best.len() == m && s <= best[m - 1].0 {
            continue;
        }
        let pos = best.partition_point(|e| e.0 >= s);
        best.insert(pos, (s, i));
        best.truncate(m);
    }
    best.into_iter().map(|(_, i)| i).collect()
}

/// The hnsw_rs distance over codes: squared L2 in code units (same ranking as the dot product
/// for unit vectors, up to quantization error; never negative, as hnsw_rs assumes).
#[derive(Debug, Clone, Copy, Default)]
pub struct DistSq8;

impl hnsw_rs::prelude::Distance<i8> for DistSq8 {
    fn eval(&self, va: &[i8], vb: &[i8]) -> f32 {
        l2sq_i8(va, vb) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn codes(n: usize, seed: u64) -> Vec<i8> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-127i32..=127) as i8).collect()
    }

    #[test]
    fn kernels_match_the_portable_sums_at_every_length() {
        // Lengths around the 32/64-wide blocks and their tails, and the extremes +-127.
        for n in [0usize, 1, 15, 16, 31, 32, 33, 63, 64, 65, 127, 1280, 4096, 4099] {
            let (a, b) = (codes(n, 1 + n as u64), codes(n, 1000 + n as u64));
            assert_eq!(dot_i8(&a, &b), dot_portable(&a, &b), "dot, n = {n}");
            assert_eq!(l2sq_i8(&a, &b), l2_portable(&a, &b) as u32, "l2, n = {n}");
        }
        let (hi, lo) = (vec![127i8; 4096], vec![-127i8; 4096]);
        assert_eq!(l2sq_i8(&hi, &lo), 4096 * 254 * 254);
        assert_eq!(dot_i8(&hi, &lo), -4096 * 127 * 127);
    }

    #[test]
    fn top_k_i32_keeps_the_largest() {
        let s = [5, -3, 9, 9, 0, 7];
        let mut t = top_k_i32(&s, 3);
        t.sort();
        assert_eq!(t, vec![2, 3, 5]);
        assert_eq!(top_k_i32(&s, 10).len(), 6);
        assert!(top_k_i32(&s, 0).is_empty());
    }

    #[test]
    fn long_inputs_are_summed_without_overflow() {
        let n = MAX_CHUNK * 2 + 5;
        let (hi, lo) = (vec![127i8; n], vec![-127i8; n]);
        // 1M x 254^2 = 6.8e10 does not fit: saturates instead of wrapping.
        assert_eq!(l2sq_i8(&hi, &lo), u32::MAX);
        let ones = vec![1i8; n];
        assert_eq!(dot_i8(&ones, &ones), n as i32);
    }

    #[test]
    fn quantized_dot_tracks_the_f32_dot_of_unit_vectors() {
        let dim = 1280;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut unit = || {
            let mut v: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter_mut().for_each(|x| *x /= n);
            v
        };
        let m: Vec<Vec<f32>> = (0..50).map(|_| unit()).collect();
        let flat: Vec<f32> = m.iter().flatten().copied().collect();
        let q = Sq8::fit(&flat);
        // The largest |x| of a unit vector here is ~sqrt(3/dim) = 0.048: the scale sits below it.
        assert!(q.scale > 0.0 && q.scale * 127.0 <= 0.05, "scale {}", q.scale);
        for w in m.windows(2) {
            let exact: f32 = w[0].iter().zip(&w[1]).map(|(a, b)| a * b).sum();
            let approx = q.dot(&q.encode(&w[0]), &q.encode(&w[1]));
            assert!((exact - approx).abs() < 2e-3, "{exact} vs {approx}");
        }
        // Encoding is symmetric and clamps.
        assert_eq!(q.encode_one(1.0), 127);
        assert_eq!(q.encode_one(-1.0), -127);
        assert_eq!(q.encode_one(0.0), 0);
        assert_eq!(q.encode_matrix(&flat, dim), q.encode(&flat));
    }
}
