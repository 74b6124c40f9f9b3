//! Fused f32 kernels for the ViT encoder on plain row-major buffers: a linear layer as one gemm
//! over all `batch * tokens` rows with bias, residual and exact-erf GELU fused into it, a
//! LayerNorm, and multi-head attention reading q/k/v in place from the fused qkv projection
//! (strided gemms per (image, head), no transposed copies, softmax on a cache-resident score
//! block).
//!
//! Why: through candle each linear was a gemm plus a broadcast bias add, GELU a scalar erf per
//! element, the heads split/merge two copies, and softmax and the residual adds one pass each;
//! together 19 % of the ViT-B/16 forward pass (profile in models/README.md).

use super::{avx512, SendPtr};
use rayon::prelude::*;

use crate::features::profile;



thread_local! {
    /// Set while this thread runs its own share of a batch (see [`serial`]): every kernel here
    /// then stays on the calling thread.
    static SERIAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Run `f` with every kernel of this module single-threaded on the calling thread. A batch split
/// into one group of images per pool thread then runs each group without a fork-join per
/// kernel: 3-5 % faster on the ViT-B/16 gemms at batch 8 than gemm's own two-thread split, and
/// the attention, LayerNorm and GELU passes stay in the core's own cache.
pub fn serial<T>(f: impl FnOnce() -> T) -> T {
    struct Reset(bool);
    impl Drop for Reset {
        fn drop(&mut self) {
            SERIAL.with(|c| c.set(self.0));
        }
    }
    let _reset = Reset(SERIAL.with(|c| c.replace(true)));
    f()
}

fn is_serial() -> bool {
    SERIAL.with(|c| c.get())
}

fn par() -> gemm::Parallelism {
    match rayon::current_num_threads() {
        _ if is_serial() => gemm::Parallelism::None,
        0 | 1 => gemm::Parallelism::None,
        t => gemm::Parallelism::Rayon(t),
    }
}

/// `f` over `chunk`-sized pieces of `y`, over the pool unless [`serial`].
fn for_chunks(y: &mut [f32], chunk: usize, f: impl Fn(&mut [f32]) + Sync + Send) {
    if is_serial() {
        y.chunks_mut(chunk).for_each(f);
    } else {
        y.par_chunks_mut(chunk).for_each(f);
    }
}

/// `e^x` in f32, branch-free so loops over it vectorise: `x = k ln2 + r`, `|r| <= ln2/2`, a
/// degree-7 Taylor polynomial for `e^r` (relative error < 2e-8 before rounding) and `2^k` built
/// from the exponent bits. Inputs are clamped to [-87, 88] (no denormals, no overflow).
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.max(-87.0).min(88.0);
    let kr = x * LOG2E + ROUND;
    let k = kr - ROUND;
    // The integer k sits in the low mantissa bits of `kr`: reading it with integer ops keeps the
    // loops vectorised (`k as i32` is a saturating conversion LLVM leaves scalar).
    let ki = kr.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    f32::from_bits((ki.wrapping_add(127) << 23) as u32) * p
}

/// Exact-erf GELU `0.5 x (1 + erf(x / sqrt 2))`, erf by Abramowitz & Stegun 7.1.26 (absolute
/// error <= 1.5e-7), so |error| <= ~1e-7 |x| next to the float64 reference.
#[inline(always)]
pub fn gelu_erf(x: f32) -> f32 {
    let z = (x * std::f32::consts::FRAC_1_SQRT_2).abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t * (0.254_829_6 + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152_1 + t * 1.061_405_4))));
    let erf_abs = 1.0 - poly * exp_f32(-z * z);
    let erf = erf_abs.copysign(x);
    0.5 * x * (1.0 + erf)
}

/// Activation fused into [`Linear`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinAct {
    None,
    Gelu,
}

/// `y = act(x W^T + b)` (or `x + b + x W^T` into a residual) over all rows at once.
#[derive(Debug, Clone)]
pub struct Linear {
    weights: Weights,
    din: usize,
    dout: usize,
}

/// Where the product runs. With AVX-512 or AVX2 + FMA: the 1x1 kernel's register tiles over
/// weights packed once at load, bias (and the residual) in the epilogue. On a Zen 3 core (AVX2)
/// the ViT-B/16 projections ran at 58 / 58 / 54 GFLOP/s on one thread against the `gemm`
/// crate's 47-50, 115-125 on two, because gemm packs the 2-9 MB of weights again on every call;
/// on a Zen 5 (AVX-512, two threads, 197 rows: one image) 355-397 against 276-307, and 183-202
/// against 165-181 on one thread at 788 rows (a thread's four images of a batch of 8). Elsewhere
/// the `gemm` crate (the portable path).
#[derive(Debug, Clone)]
enum Weights {
    /// `wt` `(din, dout)` row-major, i.e. W^T, so the gemm's right-hand side is read row by row.
    Gemm { wt: Vec<f32>, bias: Vec<f32> },
    /// Packed panels with the bias (padded) inside.
    Packed(super::Pointwise),
}

impl Linear {
    /// `weights`: `(dout_i, din)` row-major blocks stacked along the output (several PyTorch
    /// linears with the same input fused into one, e.g. q, k, v), `biases` likewise.
    pub fn stacked(weights: &[Vec<f32>], biases: &[Vec<f32>], din: usize) -> Self {
        Self::stacked_as(weights, biases, din, super::simd())
    }

    /// [`Self::stacked`] on the packed SIMD path (`packed`, which needs AVX-512 or AVX2 + FMA) or
    /// on gemm.
    fn stacked_as(weights: &[Vec<f32>], biases: &[Vec<f32>], din: usize, packed: bool) -> Self {
        let dout: usize = biases.iter().map(|b| b.len()).sum();
        for (w, b) in weights.iter().zip(biases) {
            assert_eq!(w.len(), b.len() * din, "linear weight size");
        }
        let bias = biases.concat();
        if packed {
            let rows: Vec<f32> = weights.concat();
            let pw = super::Pointwise::from_rows(&rows, bias, super::layers::Act::None);
            return Self { weights: Weights::Packed(pw), din, dout };
        }
        let mut wt = vec![0f32; din * dout];
        let mut col = 0;
        for (w, b) in weights.iter().zip(biases) {
            let d = b.len();
            for o in 0..d {
                for i in 0..din {
                    wt[i * dout + col + o] = w[o * din + i];
                }
            }
            col += d;
        }
        Self { weights: Weights::Gemm { wt, bias }, din, dout }
    }

    pub fn dout(&self) -> usize {
        self.dout
    }

    /// `act(x W^T + b)` for `rows` rows of `x`.
    pub fn forward(&self, x: &[f32], rows: usize, act: LinAct) -> Vec<f32> {
        let mut y = vec![0f32; rows * self.dout];
        self.forward_into(x, rows, act, &mut y);
        y
    }

    /// `y = act(x W^T + b)` into `y` (`rows * dout`; its contents are overwritten).
    pub fn forward_into(&self, x: &[f32], rows: usize, act: LinAct, y: &mut [f32]) {
        assert_eq!(x.len(), rows * self.din, "linear input size");
        assert_eq!(y.len(), rows * self.dout, "linear output size");
        let dout = self.dout;
        let (wt, bias) = match &self.weights {
            Weights::Packed(pw) => {
                pw.run(x, rows, y, None, !is_serial());
                if act == LinAct::Gelu {
                    for_chunks(y, (4096 / dout).max(1) * dout, gelu_rows);
                }
                return;
            }
            Weights::Gemm { wt, bias } => (wt, bias),
        };
        // SAFETY: y is rows x dout, x rows x din, wt din x dout, all row-major and dense.
        unsafe { self.gemm(wt, x, rows, y, false) };
        let per = (4096 / dout).max(1) * dout;
        for_chunks(y, per, |c| bias_act(c, bias, act));
    }

    /// `acc += x W^T + b` (the residual connection fused into the projection).
    pub fn forward_add(&self, x: &[f32], rows: usize, acc: &mut [f32]) {
        assert_eq!(x.len(), rows * self.din, "linear input size");
        assert_eq!(acc.len(), rows * self.dout, "residual size");
        let (wt, bias) = match &self.weights {
            Weights::Packed(pw) => return pw.run_accumulate(x, rows, acc, !is_serial()),
            Weights::Gemm { wt, bias } => (wt, bias),
        };
        let dout = self.dout;
        for_chunks(acc, dout * 16, |c| {
            for r in c.chunks_exact_mut(dout) {
                r.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
            }
        });
        // SAFETY: as in `forward`; read_dst accumulates into acc.
        unsafe { self.gemm(wt, x, rows, acc, true) };
    }

    unsafe fn gemm(&self, wt: &[f32], x: &[f32], rows: usize, dst: &mut [f32], read_dst: bool) {
        gemm::gemm(
            rows, self.dout, self.din,
            dst.as_mut_ptr(), 1, self.dout as isize, read_dst,
            x.as_ptr(), 1, self.din as isize,
            wt.as_ptr(), 1, self.dout as isize,
            1.0f32, 1.0f32, false, false, false, par(),
        );
    }
}

/// GELU in place over whole rows (the bias is already in), 16 lanes at a time with AVX-512, 8
/// with AVX2 + FMA.
fn gelu_rows(c: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: features detected.
        return unsafe { gelu_avx512(c) };
    }
    #[cfg(target_arch = "x86_64")]
    if super::avx2() {
        // SAFETY: features detected.
        return unsafe { gelu_avx2(c) };
    }
    c.iter_mut().for_each(|v| *v = gelu_erf(*v));
}

#[inline(always)]
fn bias_act(c: &mut [f32], bias: &[f32], act: LinAct) {
    for r in c.chunks_exact_mut(bias.len()) {
        match act {
            LinAct::None => r.iter_mut().zip(bias).for_each(|(v, b)| *v += b),
            LinAct::Gelu => r.iter_mut().zip(bias).for_each(|(v, b)| *v = gelu_erf(*v + b)),
        }
    }
}

/// [`gelu_erf`] on 16 lanes at a time: the auto-vectorised `gelu_erf` loop ran at ~2.5 cycles per
/// element (a full-precision `vdivps`); [`gelu16`] uses a refined reciprocal estimate instead.
/// The tail (fewer than 16) is scalar.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn gelu_avx512(c: &mut [f32]) {
    use std::arch::x86_64::*;
    let n16 = c.len() / 16 * 16;
    let p = c.as_mut_ptr();
    for j in (0..n16).step_by(16) {
        _mm512_storeu_ps(p.add(j), gelu16(_mm512_loadu_ps(p.add(j))));
    }
    for v in &mut c[n16..] {
        *v = gelu_erf(*v);
    }
}

/// 16 lanes of [`exp_f32`] (same range reduction, polynomial and clamping).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
#[inline]
unsafe fn exp16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let round = _mm512_set1_ps(12_582_912.0);
    let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-87.0)), _mm512_set1_ps(88.0));
    let kr = _mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), round);
    let k = _mm512_sub_ps(kr, round);
    let ki = _mm512_sub_epi32(_mm512_castps_si512(kr), _mm512_castps_si512(round));
    let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(0.693_145_75), x);
    let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(1.428_606_8e-6), r);
    let mut p = _mm512_set1_ps(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(ki, _mm512_set1_epi32(127))));
    _mm512_mul_ps(p, scale)
}

/// 16 lanes of [`gelu_erf`]; `1 / (1 + p z)` from `rcp14` plus one Newton step (relative error
/// ~1e-8, below the erf approximation's own 1.5e-7).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
#[inline]
unsafe fn gelu16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let sign = _mm512_set1_epi32(i32::MIN);
    let xs = _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
    let z = _mm512_castsi512_ps(_mm512_andnot_si512(sign, _mm512_castps_si512(xs)));
    let one = _mm512_set1_ps(1.0);
    let den = _mm512_fmadd_ps(z, _mm512_set1_ps(0.327_591_1), one);
    let r0 = _mm512_rcp14_ps(den);
    let t = _mm512_mul_ps(r0, _mm512_fnmadd_ps(den, r0, _mm512_set1_ps(2.0)));
    let mut poly = _mm512_set1_ps(1.061_405_4);
    for c in [-1.453_152_1, 1.421_413_8, -0.284_496_74, 0.254_829_6] {
        poly = _mm512_fmadd_ps(poly, t, _mm512_set1_ps(c));
    }
    poly = _mm512_mul_ps(poly, t);
    let e = exp16(_mm512_mul_ps(_mm512_sub_ps(_mm512_setzero_ps(), z), z));
    let erf_abs = _mm512_fnmadd_ps(poly, e, one);
    let erf = _mm512_castsi512_ps(_mm512_or_si512(_mm512_castps_si512(erf_abs), _mm512_and_si512(sign, _mm512_castps_si512(x))));
    _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5), x), _mm512_add_ps(one, erf))
}

/// 8 lanes of [`exp_f32`] (as [`exp16`]: the same range reduction, polynomial and clamping).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let round = _mm256_set1_ps(12_582_912.0);
    let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.0)), _mm256_set1_ps(88.0));
    let kr = _mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), round);
    let k = _mm256_sub_ps(kr, round);
    let ki = _mm256_sub_epi32(_mm256_castps_si256(kr), _mm256_castps_si256(round));
    let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(0.693_145_75), x);
    let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(1.428_606_8e-6), r);
    let mut p = _mm256_set1_ps(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(ki, _mm256_set1_epi32(127)))))
}

/// [`gelu_erf`] on 8 lanes (the same erf and exp approximations as [`gelu16`]; the reciprocal
/// from `rcp_ps` plus one Newton step, ~2e-7 relative), scalar on the tail.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2(c: &mut [f32]) {
    use std::arch::x86_64::*;
    let n8 = c.len() / 8 * 8;
    let p = c.as_mut_ptr();
    let sign = _mm256_set1_ps(-0.0);
    let one = _mm256_set1_ps(1.0);
    for j in (0..n8).step_by(8) {
        let x = _mm256_loadu_ps(p.add(j));
        let z = _mm256_andnot_ps(sign, _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::FRAC_1_SQRT_2)));
        let den = _mm256_fmadd_ps(z, _mm256_set1_ps(0.327_591_1), one);
        let r0 = _mm256_rcp_ps(den);
        let r1 = _mm256_mul_ps(r0, _mm256_fnmadd_ps(den, r0, _mm256_set1_ps(2.0)));
        let t = _mm256_mul_ps(r1, _mm256_fnmadd_ps(den, r1, _mm256_set1_ps(2.0)));
        let mut poly = _mm256_set1_ps(1.061_405_4);
        for k in [-1.453_152_1, 1.421_413_8, -0.284_496_74, 0.254_829_6] {
            poly = _mm256_fmadd_ps(poly, t, _mm256_set1_ps(k));
        }
        poly = _mm256_mul_ps(poly, t);
        let e = exp8(_mm256_mul_ps(_mm256_sub_ps(_mm256_setzero_ps(), z), z));
        let erf_abs = _mm256_fnmadd_ps(poly, e, one);
        let erf = _mm256_or_ps(erf_abs, _mm256_and_ps(sign, x));
        _mm256_storeu_ps(p.add(j), _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(0.5), x), _mm256_add_ps(one, erf)));
    }
    for v in &mut c[n8..] {
        *v = gelu_erf(*v);
    }
}

/// LayerNorm over rows of `d` (biased variance, as PyTorch), in f32 with a two-pass variance.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    eps: f32,
}

impl LayerNorm {
    pub fn new(gamma: Vec<f32>, beta: Vec<f32>, eps: f64) -> Self {
        Self { gamma, beta, eps: eps as f32 }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = vec![0f32; x.len()];
        self.forward_into(x, &mut y);
        y
    }

    /// LayerNorm of `x` into `y` (same length).
    pub fn forward_into(&self, x: &[f32], y: &mut [f32]) {
        assert_eq!(x.len(), y.len(), "layernorm sizes");
        let d = self.gamma.len();
        let rows = |(yo, xi): (&mut [f32], &[f32])| {
            for (yr, xr) in yo.chunks_exact_mut(d).zip(xi.chunks_exact(d)) {
                let mean = sum16(xr) / d as f32;
                let mut sq = [0f32; 16];
                let mut tail = 0f32;
                let main = d / 16 * 16;
                for c in xr[..main].chunks_exact(16) {
                    for l in 0..16 {
                        let v = c[l] - mean;
                        sq[l] += v * v;
                    }
                }
                for v in &xr[main..] {
                    tail += (v - mean) * (v - mean);
                }
                let var = (sq.iter().sum::<f32>() + tail) / d as f32;
                let inv = 1.0 / (var + self.eps).sqrt();
                for (((o, v), g), b) in yr.iter_mut().zip(xr).zip(&self.gamma).zip(&self.beta) {
                    *o = (v - mean) * inv * g + b;
                }
            }
        };
        if is_serial() {
            y.chunks_mut(d * 8).zip(x.chunks(d * 8)).for_each(rows);
        } else {
            y.par_chunks_mut(d * 8).zip(x.par_chunks(d * 8)).for_each(rows);
        }
    }
}

/// Sum with 16 partial sums (vectorises; rounding like a blocked reduction).
#[inline(always)]
fn sum16(x: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let main = x.len() / 16 * 16;
    for c in x[..main].chunks_exact(16) {
        for l in 0..16 {
            acc[l] += c[l];
        }
    }
    acc.iter().sum::<f32>() + x[main..].iter().sum::<f32>()
}

/// Multi-head self-attention core: `qkv` is `(n * t, 3 d)` (q | k | v, heads contiguous inside
/// each), the result `(n * t, d)` with heads merged. One task per (image, head): scores = q k^T
/// scaled (strided gemm straight on qkv), row softmax in place, context = P v written into its
/// head's columns of the output.
pub fn attention(qkv: &[f32], n: usize, t: usize, d: usize, heads: usize) -> Vec<f32> {
    let mut ctx = vec![0f32; n * t * d];
    attention_into(qkv, n, t, d, heads, &mut ctx);
    ctx
}

thread_local! {
    /// This thread's `t x t` score block (a fresh 155 KB block per rayon split was an mmap and
    /// page faults each time).
    static SCORES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`attention`] into `ctx` (`n * t * d`; overwritten).
pub fn attention_into(qkv: &[f32], n: usize, t: usize, d: usize, heads: usize, ctx: &mut [f32]) {
    assert_eq!(qkv.len(), n * t * 3 * d, "qkv size");
    assert_eq!(ctx.len(), n * t * d, "attention output size");
    let hd = d / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let out = SendPtr(ctx.as_mut_ptr());
    let fast = avx512();
    let one = |task: usize| {
        SCORES.with_borrow_mut(|scores| {
            if scores.len() < t * t {
                scores.resize(t * t, 0.0);
            }
            let scores = &mut scores[..t * t];
            let (b, h) = (task / heads, task % heads);
            let base = b * t * 3 * d + h * hd;
            let out = out;
            // SAFETY: q/k/v of (b, h) are read with row stride 3d inside qkv; the output block
            // (rows of image b, columns of head h) is written by this task only.
            unsafe {
                let q = qkv.as_ptr().add(base);
                let k = q.add(d);
                let v = q.add(2 * d);
                gemm::gemm(
                    t, t, hd,
                    scores.as_mut_ptr(), 1, t as isize, false,
                    q, 1, (3 * d) as isize,
                    k, (3 * d) as isize, 1,
                    0.0f32, scale, false, false, false, gemm::Parallelism::None,
                );
                if fast {
                    softmax_rows_avx512(scores, t)
                } else {
                    softmax_rows(scores, t)
                }
                gemm::gemm(
                    t, hd, t,
                    out.0.add(b * t * d + h * hd), 1, d as isize, false,
                    scores.as_ptr(), 1, t as isize,
                    v, 1, (3 * d) as isize,
                    0.0f32, 1.0f32, false, false, false, gemm::Parallelism::None,
                );
            }
        })
    };
    if is_serial() {
        (0..n * heads).for_each(one);
    } else {
        (0..n * heads).into_par_iter().for_each(one);
    }
}

#[inline(always)]
fn softmax_rows(s: &mut [f32], t: usize) {
    for r in s.chunks_exact_mut(t) {
        let m = r.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
        r.iter_mut().for_each(|v| *v = exp_f32(*v - m));
        let inv = 1.0 / sum16(r);
        r.iter_mut().for_each(|v| *v *= inv);
    }
}

/// [`softmax_rows`] with explicit AVX-512 ([`exp16`], masked tails: rows of 197 are 12 vectors + 5).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn softmax_rows_avx512(s: &mut [f32], t: usize) {
    use std::arch::x86_64::*;
    let full = t / 16;
    let tail = t - full * 16;
    let mask: __mmask16 = ((1u32 << tail) - 1) as u16;
    for row in s.chunks_exact_mut(t) {
        let p = row.as_mut_ptr();
        let mut m = _mm512_set1_ps(f32::NEG_INFINITY);
        for j in 0..full {
            m = _mm512_max_ps(m, _mm512_loadu_ps(p.add(j * 16)));
        }
        if tail > 0 {
            m = _mm512_mask_max_ps(m, mask, m, _mm512_maskz_loadu_ps(mask, p.add(full * 16)));
        }
        let m = _mm512_set1_ps(_mm512_reduce_max_ps(m));
        let mut sum = _mm512_setzero_ps();
        for j in 0..full {
            let e = exp16(_mm512_sub_ps(_mm512_loadu_ps(p.add(j * 16)), m));
            sum = _mm512_add_ps(sum, e);
            _mm512_storeu_ps(p.add(j * 16), e);
        }
        if tail > 0 {
            let e = exp16(_mm512_sub_ps(_mm512_maskz_loadu_ps(mask, p.add(full * 16)), m));
            sum = _mm512_mask_add_ps(sum, mask, sum, e);
            _mm512_mask_storeu_ps(p.add(full * 16), mask, e);
        }
        let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
        for j in 0..full {
            _mm512_storeu_ps(p.add(j * 16), _mm512_mul_ps(_mm512_loadu_ps(p.add(j * 16)), inv));
        }
        if tail > 0 {
            _mm512_mask_storeu_ps(p.add(full * 16), mask, _mm512_mul_ps(_mm512_maskz_loadu_ps(mask, p.add(full * 16)), inv));
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn softmax_rows_avx512(s: &mut [f32], t: usize) {
    softmax_rows(s, t)
}

/// A pre-LN ViT block on `(n * t, d)` rows, in place.
#[derive(Debug, Clone)]
pub struct VitBlock {
    pub ln1: LayerNorm,
    pub qkv: Linear,
    pub proj: Linear,
    pub ln2: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
    pub heads: usize,
}

/// Activation buffers of one ViT forward pass, reused across layers and passes: a fresh set per
/// layer (~48 MB at batch 8) was ~16k page faults per image, ~9 % of the CPU time in the kernel.
#[derive(Default)]
pub struct VitScratch {
    y: Vec<f32>,
    qkv: Vec<f32>,
    ctx: Vec<f32>,
    h: Vec<f32>,
}

fn sized(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    &mut v[..n]
}

impl VitBlock {
    pub fn forward(&self, x: &mut [f32], n: usize, t: usize, s: &mut VitScratch) {
        let rows = n * t;
        let d = self.proj.dout();
        let sp = |kind: &'static str, what: &'static str| profile::span(kind, || what.to_string());
        let y = sized(&mut s.y, rows * d);
        {
            let _s = sp("layernorm", "ln1");
            self.ln1.forward_into(x, y);
        }
        let qkv = sized(&mut s.qkv, rows * self.qkv.dout());
        {
            let _s = sp("gemm", "qkv (fused, +bias)");
            self.qkv.forward_into(y, rows, LinAct::None, qkv);
        }
        let ctx = sized(&mut s.ctx, rows * d);
        {
            let _s = sp("attention", "scores+softmax+context");
            attention_into(qkv, n, t, d, self.heads, ctx);
        }
        {
            let _s = sp("gemm", "attn out proj (+bias+residual)");
            self.proj.forward_add(ctx, rows, x);
        }
        {
            let _s = sp("layernorm", "ln2");
            self.ln2.forward_into(x, y);
        }
        let h = sized(&mut s.h, rows * self.fc1.dout());
        {
            let _s = sp("gemm", "fc1 (+bias+gelu)");
            self.fc1.forward_into(y, rows, LinAct::Gelu, h);
        }
        let _s = sp("gemm", "fc2 (+bias+residual)");
        self.fc2.forward_add(h, rows, x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_gelu_match_libm() {
        let mut worst_exp = 0f64;
        let mut worst_gelu = 0f64;
        for i in -4000..=4000 {
            let x = i as f32 * 0.01;
            let e = exp_f32(x) as f64;
            let want = (x as f64).exp();
            worst_exp = worst_exp.max((e - want).abs() / want);
            let g = gelu_erf(x) as f64;
            let xd = x as f64;
            // erf via libm-free high-precision series is overkill: compare to candle's f64 gelu.
            let want = 0.5 * xd * (1.0 + candle_core::cpu::erf::erf_f64(xd / std::f64::consts::SQRT_2));
            worst_gelu = worst_gelu.max((g - want).abs() / xd.abs().max(1.0));
        }
        assert!(worst_exp < 3e-7, "exp relative error {worst_exp}");
        assert!(worst_gelu < 3e-7, "gelu error {worst_gelu}");
        assert!(exp_f32(-200.0) < 1e-37);
    }

    #[test]
    fn vector_gelu_and_softmax_match_scalar() {
        if !avx512() {
            return;
        }
        // 3,203 values: 200 vectors of 16 and a scalar tail of 3.
        // SAFETY (the closure): features checked above.
        gelu_matches_scalar(3203, 0.0047, 2e-7, |b| unsafe { gelu_avx512(b) });
        for t in [5usize, 16, 197] {
            let s0: Vec<f32> = (0..t * 3).map(|i| ((i * 29 % 61) as f32 - 30.0) * 0.3).collect();
            let (mut a, mut b) = (s0.clone(), s0.clone());
            softmax_rows(&mut a, t);
            // SAFETY: features checked above.
            unsafe { softmax_rows_avx512(&mut b, t) };
            for (i, (p, q)) in a.iter().zip(&b).enumerate() {
                assert!((p - q).abs() <= 1e-6 * p.abs().max(1e-3), "softmax t {t} {i}: {p} vs {q}");
            }
            for r in b.chunks(t) {
                assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            }
        }
    }

    /// Both paths of the linear layer (gemm; the packed SIMD tiles where the CPU has them) equal
    /// a float64 product: stacked q/k/v-like blocks, odd row counts, GELU, the residual form
    /// accumulated in place; 40 and 520 inputs.
    #[test]
    fn linear_paths_match_f64() {
        for din in [40usize, 520] {
            linear_paths_match_f64_at(din);
        }
    }

    fn linear_paths_match_f64_at(din: usize) {
        let douts = [24usize, 8, 17];
        let val = |i: usize, s: usize| (((i * 7919 + s * 104_729) % 1000) as f32 / 500.0) - 1.0;
        let weights: Vec<Vec<f32>> = douts.iter().enumerate().map(|(b, &d)| (0..d * din).map(|i| val(i, b)).collect()).collect();
        let biases: Vec<Vec<f32>> = douts.iter().enumerate().map(|(b, &d)| (0..d).map(|i| val(i, 10 + b)).collect()).collect();
        let dout: usize = douts.iter().sum();
        let (wall, ball) = (weights.concat(), biases.concat());
        for rows in [1usize, 7, 197] {
            let x: Vec<f32> = (0..rows * din).map(|i| val(i, 20)).collect();
            let want: Vec<f64> = (0..rows * dout)
                .map(|e| {
                    let (r, o) = (e / dout, e % dout);
                    ball[o] as f64 + (0..din).map(|i| x[r * din + i] as f64 * wall[o * din + i] as f64).sum::<f64>()
                })
                .collect();
            for packed in [false, super::super::simd()] {
                let lin = Linear::stacked_as(&weights, &biases, din, packed);
                let y = lin.forward(&x, rows, LinAct::None);
                let g = lin.forward(&x, rows, LinAct::Gelu);
                let mut acc: Vec<f32> = (0..rows * dout).map(|i| val(i, 30)).collect();
                let acc0 = acc.clone();
                lin.forward_add(&x, rows, &mut acc);
                for e in 0..rows * dout {
                    let w = want[e];
                    let tol = 1e-4 * (din as f64 / 40.0).sqrt();
                    assert!((y[e] as f64 - w).abs() < tol, "din {din} rows {rows} packed {packed} {e}: {} vs {w}", y[e]);
                    let gw = 0.5 * w * (1.0 + candle_core::cpu::erf::erf_f64(w / std::f64::consts::SQRT_2));
                    assert!((g[e] as f64 - gw).abs() < tol, "gelu din {din} rows {rows} packed {packed} {e}: {} vs {gw}", g[e]);
                    assert!((acc[e] as f64 - acc0[e] as f64 - w).abs() < tol, "residual din {din} rows {rows} packed {packed} {e}");
                }
            }
        }
    }

    #[test]
    fn avx2_gelu_matches_scalar() {
        if !super::super::avx2() {
            return;
        }
        // SAFETY (the closure): features checked above.
        gelu_matches_scalar(8003, 0.0031, 3e-7, |b| unsafe { gelu_avx2(b) });
    }

    /// `vector` on `n` values centred on 0, `step` apart, equals [`gelu_erf`] within `tol` relative.
    fn gelu_matches_scalar(n: usize, step: f32, tol: f32, vector: impl Fn(&mut [f32])) {
        let x: Vec<f32> = (0..n).map(|i| (i as f32 - (n / 2) as f32) * step).collect();
        let mut b = x.clone();
        vector(&mut b);
        for (i, (v, q)) in x.iter().zip(&b).enumerate() {
            let p = gelu_erf(*v);
            assert!((p - q).abs() <= tol * p.abs().max(1.0), "gelu {i} ({v}): {p} vs {q}");
        }
    }

    #[test]
    fn attention_matches_naive() {
        let (n, t, d, heads) = (2usize, 5usize, 8usize, 2usize);
        let qkv: Vec<f32> = (0..n * t * 3 * d).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        let got = attention(&qkv, n, t, d, heads);
        let hd = d / heads;
        for b in 0..n {
            for h in 0..heads {
                for i in 0..t {
                    let q = |k: usize| qkv[(b * t + i) * 3 * d + h * hd + k] as f64;
                    let s: Vec<f64> = (0..t)
                        .map(|j| (0..hd).map(|k| q(k) * qkv[(b * t + j) * 3 * d + d + h * hd + k] as f64).sum::<f64>() / (hd as f64).sqrt())
                        .collect();
                    let m = s.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = s.iter().map(|v| (v - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for k in 0..hd {
                        let want: f64 = (0..t).map(|j| e[j] / z * qkv[(b * t + j) * 3 * d + 2 * d + h * hd + k] as f64).sum();
                        let g = got[(b * t + i) * d + h * hd + k] as f64;
                        assert!((g - want).abs() < 1e-5, "b{b} h{h} i{i} k{k}: {g} vs {want}");
                    }
                }
            }
        }
    }
}
