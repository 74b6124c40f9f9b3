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
//! below 2^31 / (2 * 254^2) * 32 = 530k components; longer inputs are split. The scan of a
//! query against every row (`scan_into`) has its own kernels, four rows per pass: AVX-512 VNNI
//! (`vpdpbusd` on biased codes, no widening) or AVX-512BW with the query widened once; both
//! give exactly the per-row integer scores.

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

    pub fn has_vnni() -> bool {
        std::arch::is_x86_feature_detected!("avx512vnni") && has_avx512bw()
    }

    pub fn has_avx512bw() -> bool {
        std::arch::is_x86_feature_detected!("avx512bw") && std::arch::is_x86_feature_detected!("avx512vl")
    }

    /// Rows handled per pass over the query: four accumulators plus the query and code
    /// registers fit easily in the 32 zmm registers, and the query load is shared four ways.
    const ROWS: usize = 4;

    /// How far ahead of the loads the scans prefetch. A server's scan follows a forward pass
    /// that has evicted the codes from L2 (and the TLB): the hardware prefetcher stops at
    /// every 4 KiB page, so the plain loop waits on L3/DRAM at each one. Measured after a
    /// Lite0 forward pass on the default map (1,994 x 1280): 0.21-0.25 ms without, 0.15-0.19
    /// with 2-16 KiB ahead (8 KiB best by a little), no cost when the codes are hot.
    const PREFETCH_BYTES: usize = 8192;

    /// Mask of the last `dim % 64` bytes of a row (all ones when the row ends on a block).
    fn tail_mask(dim: usize) -> __mmask64 {
        match dim % 64 {
            0 => u64::MAX,
            t => (1u64 << t) - 1,
        }
    }

    /// `vpdpbusd` multiplies unsigned by signed bytes, so the database codes are biased to
    /// u8 on the fly (`c ^ 0x80` = c + 128) and the query stays signed:
    /// sum (c + 128) q = sum c q + 128 sum q. Each byte product (at most 255 x 128 in
    /// magnitude) fits the instruction's 16-bit intermediate, and the non-saturating form
    /// accumulates modulo 2^32, as does the correction, so the result is exact whenever the
    /// true dot product fits in an i32 (`dim <= SCAN_EXACT_MAX_DIM`, checked by the caller).
    ///
    /// # Safety
    /// The CPU must support AVX-512 F/BW/VL/VNNI; `q.len() == dim`, `codes.len() == dim * out.len()`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    pub unsafe fn scan_vnni(codes: &[i8], dim: usize, q: &[i8], out: &mut [i32]) {
        debug_assert!(q.len() == dim && codes.len() == dim * out.len());
        let bias = (128 * q.iter().map(|&x| x as i64).sum::<i64>()) as i32;
        let mut r = 0;
        while r + ROWS <= out.len() {
            // SAFETY: rows r..r + ROWS are inside `codes` (checked by the loop condition).
            let s = unsafe { vnni_rows::<ROWS>(codes.as_ptr().add(r * dim), dim, q.as_ptr()) };
            for (o, v) in out[r..r + ROWS].iter_mut().zip(s) {
                *o = v.wrapping_sub(bias);
            }
            r += ROWS;
        }
        while r < out.len() {
            // SAFETY: row r is inside `codes`.
            let [v] = unsafe { vnni_rows::<1>(codes.as_ptr().add(r * dim), dim, q.as_ptr()) };
            out[r] = v.wrapping_sub(bias);
            r += 1;
        }
    }

    /// sum (c + 128) q for `R` consecutive rows starting at `c` (wrapping).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn vnni_rows<const R: usize>(c: *const i8, dim: usize, q: *const i8) -> [i32; R] {
        let flip = _mm512_set1_epi8(i8::MIN);
        let mut acc = [_mm512_setzero_si512(); R];
        let full = dim / 64;
        for j in 0..full {
            let o = j * 64;
            // SAFETY: o + 64 <= dim for the query and for each of the R rows.
            let qv = unsafe { _mm512_loadu_si512(q.add(o) as *const _) };
            for (k, a) in acc.iter_mut().enumerate() {
                let p = c.wrapping_add(k * dim + o);
                // Prefetch never faults, so the address may run past the matrix (hence
                // wrapping_add: no out-of-bounds pointer arithmetic).
                _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(PREFETCH_BYTES));
                let cv = unsafe { _mm512_loadu_si512(p as *const _) };
                *a = _mm512_dpbusd_epi32(*a, _mm512_xor_si512(cv, flip), qv);
            }
        }
        if dim % 64 != 0 {
            // Masked loads read (and fault on) only the bytes inside the row. The masked-off
            // query bytes are zero, so the biased zeros of the codes add nothing.
            let (m, o) = (tail_mask(dim), full * 64);
            let qv = unsafe { _mm512_maskz_loadu_epi8(m, q.add(o)) };
            for (k, a) in acc.iter_mut().enumerate() {
                let cv = unsafe { _mm512_maskz_loadu_epi8(m, c.add(k * dim + o)) };
                *a = _mm512_dpbusd_epi32(*a, _mm512_xor_si512(cv, flip), qv);
            }
        }
        acc.map(|a| _mm512_reduce_add_epi32(a))
    }

    /// Without VNNI: the query is widened to i16 once per scan (not once per row), then each
    /// row's codes are widened and multiplied with `vpmaddwd`, four rows per pass. Exact under
    /// the same bound as `scan_vnni` (i32 lanes wrap, the true sum fits).
    ///
    /// # Safety
    /// The CPU must support AVX-512 F/BW/VL; `q.len() == dim`, `codes.len() == dim * out.len()`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn scan_avx512bw(codes: &[i8], dim: usize, q: &[i8], out: &mut [i32]) {
        debug_assert!(q.len() == dim && codes.len() == dim * out.len());
        // Zero-padded to whole 32-component blocks so the tail needs no mask on the query.
        let mut q16 = vec![0i16; dim.div_ceil(32) * 32];
        for (w, &x) in q16.iter_mut().zip(q) {
            *w = x as i16;
        }
        let mut r = 0;
        while r + ROWS <= out.len() {
            // SAFETY: rows r..r + ROWS are inside `codes`.
            let s = unsafe { bw_rows::<ROWS>(codes.as_ptr().add(r * dim), dim, q16.as_ptr()) };
            out[r..r + ROWS].copy_from_slice(&s);
            r += ROWS;
        }
        while r < out.len() {
            // SAFETY: row r is inside `codes`.
            let [v] = unsafe { bw_rows::<1>(codes.as_ptr().add(r * dim), dim, q16.as_ptr()) };
            out[r] = v;
            r += 1;
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn bw_rows<const R: usize>(c: *const i8, dim: usize, q16: *const i16) -> [i32; R] {
        let mut acc = [_mm512_setzero_si512(); R];
        let mut o = 0;
        while o < dim {
            // The last block may be partial: load only the bytes inside the row (the padded
            // query is zero past `dim`, the masked-off codes are zero too).
            let m: __mmask32 = if o + 32 <= dim { u32::MAX } else { (1u32 << (dim - o)) - 1 };
            // SAFETY: q16 holds whole 32-lane blocks up to dim rounded up; code bytes outside
            // the row are masked off.
            let qv = unsafe { _mm512_loadu_si512(q16.add(o) as *const _) };
            for (k, a) in acc.iter_mut().enumerate() {
                let p = c.wrapping_add(k * dim + o);
                // One prefetch per 64 bytes (this loop reads 32 per step).
                if o % 64 == 0 {
                    _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(PREFETCH_BYTES));
                }
                let cv = unsafe { _mm256_maskz_loadu_epi8(m, p) };
                *a = _mm512_add_epi32(*a, _mm512_madd_epi16(_mm512_cvtepi8_epi16(cv), qv));
            }
            o += 32;
        }
        acc.map(|a| _mm512_reduce_add_epi32(a))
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

/// Dimensions up to which every dot product of two i8 vectors fits in an i32
/// (dim x 128^2 <= 2^31): the scan kernels below are exact there.
pub const SCAN_EXACT_MAX_DIM: usize = (1 << 31) / (128 * 128);

/// Which kernel [`scan_into`] uses on this CPU (for benchmark labels).
pub fn scan_kernel() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if x86::has_vnni() {
            return "avx512-vnni";
        }
        if x86::has_avx512bw() {
            return "avx512bw";
        }
    }
    "per-row"
}

/// Integer dot products of the query codes with every row of `codes` (row-major, `dim`
/// columns) into `out`, on the calling thread. The scores equal [`dot_i8`] of each row.
///
/// The per-row kernel re-widens the query for every row and reduces each row on its own; a
/// scan shares that work: the query is loaded once per 64 components for four rows, and with
/// AVX-512 VNNI one `vpdpbusd` multiplies and sums 64 byte pairs without widening at all.
pub fn scan_into(codes: &[i8], dim: usize, q: &[i8], out: &mut [i32]) {
    assert_eq!(q.len(), dim, "query dimension");
    assert_eq!(codes.len(), dim * out.len(), "codes are out.len() x dim");
    #[cfg(target_arch = "x86_64")]
    if dim > 0 && dim <= SCAN_EXACT_MAX_DIM {
        if x86::has_vnni() {
            // SAFETY: the features the function was compiled for were detected at run time;
            // the slice lengths were checked above.
            unsafe { x86::scan_vnni(codes, dim, q, out) };
            return;
        }
        if x86::has_avx512bw() {
            // SAFETY: as above.
            unsafe { x86::scan_avx512bw(codes, dim, q, out) };
            return;
        }
    }
    scan_rows(codes, dim, q, out);
}

/// The per-row scan (any CPU, any dimension): one [`dot_i8`] per row.
fn scan_rows(codes: &[i8], dim: usize, q: &[i8], out: &mut [i32]) {
    if dim == 0 {
        out.fill(0);
        return;
    }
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

    /// Every byte value (the codes stop at +-127, the kernels must not care).
    fn any_bytes(n: usize, seed: u64) -> Vec<i8> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-128i32..=127) as i8).collect()
    }

    fn scan_reference(codes: &[i8], dim: usize, q: &[i8]) -> Vec<i32> {
        codes.chunks_exact(dim).map(|r| dot_portable(r, q)).collect()
    }

    /// Each scan kernel this CPU has, by name, with the dispatching `scan_into`.
    #[allow(clippy::type_complexity)]
    fn scan_kernels() -> Vec<(&'static str, fn(&[i8], usize, &[i8], &mut [i32]))> {
        let mut k: Vec<(&'static str, fn(&[i8], usize, &[i8], &mut [i32]))> = vec![("scan_into", scan_into), ("per-row", scan_rows)];
        #[cfg(target_arch = "x86_64")]
        {
            if x86::has_vnni() {
                // SAFETY: the features were detected; the tests pass consistent lengths.
                k.push(("vnni", |c, d, q, o| unsafe { x86::scan_vnni(c, d, q, o) }));
            }
            if x86::has_avx512bw() {
                // SAFETY: as above.
                k.push(("avx512bw", |c, d, q, o| unsafe { x86::scan_avx512bw(c, d, q, o) }));
            }
        }
        k
    }

    #[test]
    fn scan_kernels_equal_the_portable_dot_at_every_tail_and_row_count() {
        let kernels = scan_kernels();
        for dim in [1usize, 2, 15, 31, 32, 33, 63, 64, 65, 127, 128, 129, 1279, 1280, 1281, 4096, 4099] {
            for rows in [0usize, 1, 2, 3, 4, 5, 7, 8, 9] {
                let (codes, q) = (any_bytes(rows * dim, (dim * 31 + rows) as u64), any_bytes(dim, 7 + dim as u64));
                let want = scan_reference(&codes, dim, &q);
                for (name, f) in &kernels {
                    let mut out = vec![i32::MIN; rows];
                    f(&codes, dim, &q, &mut out);
                    assert_eq!(out, want, "{name}: dim {dim}, rows {rows}");
                }
            }
        }
    }

    #[test]
    fn scan_kernels_are_exact_at_the_extremes() {
        // The largest magnitudes of either sign in every component, and the biased code of
        // -128 (zero after the bias) against the extremes of the query.
        let dim = 4099;
        for (c, qv) in [(127i8, 127i8), (127, -127), (-127, 127), (-128, -128), (-128, 127), (127, -128), (0, -128)] {
            let codes = [vec![c; dim], vec![-c.max(-127); dim], vec![0; dim], vec![c; dim], vec![c; dim]].concat();
            let q = vec![qv; dim];
            let want = scan_reference(&codes, dim, &q);
            assert_eq!(want[0], dim as i32 * c as i32 * qv as i32);
            for (name, f) in scan_kernels() {
                let mut out = vec![0; 5];
                f(&codes, dim, &q, &mut out);
                assert_eq!(out, want, "{name}: code {c}, query {qv}");
            }
        }
        // Near the exactness bound: the true sum 2^31 - 2^14 still fits, the biased one does not.
        let dim = SCAN_EXACT_MAX_DIM - 1;
        let (codes, q) = (vec![-128i8; dim], vec![-128i8; dim]);
        for (name, f) in scan_kernels() {
            let mut out = vec![0; 1];
            f(&codes, dim, &q, &mut out);
            assert_eq!(out[0], (dim * 128 * 128) as i32, "{name}");
        }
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
