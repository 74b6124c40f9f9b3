//! [`Pointwise`]: the 1x1 convolution `[P, cin] x [cin, cout]` on NHWC rows (see the room's docs).

#![allow(clippy::needless_range_loop)]

use super::layers::Act;
use super::{avx512, for_items, simd, to_vec, AlignedBuf, SendConst, SendPtr, LANES, PANEL_V};
use candle_core::{Result, Tensor};

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// 1x1 convolution `act(x W + b) (+ residual)` on `[P, cin]` rows.
#[derive(Clone)]
pub struct Pointwise {
    cin: usize,
    cout: usize,
    /// Panels of output columns: (first column, vectors, offset into `packed`).
    panels: Vec<(usize, usize, usize)>,
    /// Per panel `[cin][vectors * 16]`, zero columns past `cout`.
    packed: AlignedBuf,
    /// `[cin, cout]` row-major for the portable path, made on first use (an AVX-512 machine never
    /// needs this second copy of the weights).
    wt: std::sync::OnceLock<Vec<f32>>,
    /// `cout` rounded up to 16, zero padded.
    bias: AlignedBuf,
    act: Act,
}

impl std::fmt::Debug for Pointwise {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Pointwise({} -> {}, {:?})", self.cin, self.cout, self.act)
    }
}

impl Pointwise {
    /// `weight` `(cout, cin, 1, 1)` or `(cout, cin)` (PyTorch layout), `bias` `(cout,)`.
    pub fn new(weight: &Tensor, bias: &Tensor, act: Act) -> Result<Self> {
        let cout = weight.dim(0)?;
        let b = to_vec(bias)?;
        if b.len() != cout {
            candle_core::bail!("pointwise: bias of {} for {cout} outputs", b.len());
        }
        Ok(Self::from_rows(&to_vec(weight)?, b, act))
    }

    /// From `w` `(cout, cin)` row-major (PyTorch's linear layout) and `b` `(cout,)`: the same
    /// kernel as a dense layer over rows (the ViT's projections on CPUs without AVX-512).
    pub fn from_rows(w: &[f32], mut b: Vec<f32>, act: Act) -> Self {
        let cout = b.len();
        assert!(cout > 0 && w.len().is_multiple_of(cout), "pointwise: {} weights for {cout} outputs", w.len());
        let cin = w.len() / cout;
        // Panel width: 4 vectors for the AVX-512 tiles, which read a whole 256-byte panel row
        // per input channel. The AVX2 tiles read one 16-column strip at a time, so there each
        // panel is one strip, contiguous: strips of a 4-vector panel sat 256 bytes apart per input
        // channel, which maps a strip onto a quarter of the L1 sets (8 KB of 32 KB), so a strip
        // of 192+ channels no longer stayed in L1 between row tiles (every weight load missed).
        let panel_v = if avx512() { PANEL_V } else { 1 };
        let mut panels = Vec::new();
        let mut packed = Vec::new();
        for c0 in (0..cout).step_by(panel_v * LANES) {
            let nv = (cout - c0).min(panel_v * LANES).div_ceil(LANES);
            panels.push((c0, nv, packed.len()));
            for ci in 0..cin {
                for j in 0..nv * LANES {
                    packed.push(if c0 + j < cout { w[(c0 + j) * cin + ci] } else { 0.0 });
                }
            }
        }
        b.resize(cout.next_multiple_of(LANES), 0.0);
        let (packed, bias) = (AlignedBuf::from_slice(&packed), AlignedBuf::from_slice(&b));
        Self { cin, cout, panels, packed, wt: std::sync::OnceLock::new(), bias, act }
    }

    /// `f(output, input, weight)` for every weight, read from the panels.
    fn each_weight(&self, mut f: impl FnMut(usize, usize, f32)) {
        for &(c0, nv, off) in &self.panels {
            let width = nv * LANES;
            for ci in 0..self.cin {
                for j in 0..width.min(self.cout - c0) {
                    f(c0 + j, ci, self.packed[off + ci * width + j]);
                }
            }
        }
    }

    /// `(cout, cin)` row-major (the [`Self::from_rows`] layout), from the panels.
    fn weight_rows(&self) -> Vec<f32> {
        let mut w = vec![0f32; self.cout * self.cin];
        self.each_weight(|o, i, v| w[o * self.cin + i] = v);
        w
    }

    /// The layer's output channels `cols` only: `[P, cin] -> [P, cols.len()]`, the same activation.
    pub fn output_range(&self, cols: std::ops::Range<usize>) -> Self {
        assert!(cols.start < cols.end && cols.end <= self.cout, "pointwise: outputs {cols:?} of {}", self.cout);
        let w = self.weight_rows();
        Self::from_rows(&w[cols.start * self.cin..cols.end * self.cin], self.bias[cols].to_vec(), self.act)
    }

    /// The layer's sum over input channels `rows` only: `[P, rows.len()] -> [P, cout]`, with the
    /// bias when `with_bias` (else zero), no activation (a partial sum: the parts of a split add
    /// up to the layer only where it has none).
    pub fn input_range(&self, rows: std::ops::Range<usize>, with_bias: bool) -> Self {
        assert!(rows.start < rows.end && rows.end <= self.cin, "pointwise: inputs {rows:?} of {}", self.cin);
        assert_eq!(self.act, Act::None, "pointwise: a partial sum over inputs needs a layer without activation");
        let w = self.weight_rows();
        let mut part = Vec::with_capacity(self.cout * rows.len());
        for o in 0..self.cout {
            part.extend_from_slice(&w[o * self.cin + rows.start..o * self.cin + rows.end]);
        }
        let bias = if with_bias { self.bias[..self.cout].to_vec() } else { vec![0.0; self.cout] };
        Self::from_rows(&part, bias, Act::None)
    }

    /// `[cin, cout]` row-major, from the panels.
    fn wt(&self) -> &[f32] {
        self.wt.get_or_init(|| {
            let mut wt = vec![0f32; self.cin * self.cout];
            self.each_weight(|o, i, v| wt[i * self.cout + o] = v);
            wt
        })
    }

    pub fn cin(&self) -> usize {
        self.cin
    }

    pub fn cout(&self) -> usize {
        self.cout
    }

    /// `out[P, cout] = act(x[P, cin] W + b) + residual[P, cout]`.
    pub fn run(&self, x: &[f32], p: usize, out: &mut [f32], residual: Option<&[f32]>, par: bool) {
        self.run_with(x, p, out, residual, par, simd())
    }

    /// `acc[P, cout] += act(x[P, cin] W + b)`: the residual read from and written to the same
    /// buffer, each element read before it is written, in the SIMD tiles' epilogue.
    pub fn run_accumulate(&self, x: &[f32], p: usize, acc: &mut [f32], par: bool) {
        assert!(x.len() >= p * self.cin && acc.len() >= p * self.cout, "pointwise buffers too small");
        #[cfg(target_arch = "x86_64")]
        if simd() {
            let o = acc.as_mut_ptr();
            // SAFETY: sizes checked; every item reads its residual elements before it writes them
            // (the same elements) and items cover disjoint output regions.
            unsafe { self.run_simd(x.as_ptr(), p, SendPtr(o), SendConst(o as *const f32), par) };
            return;
        }
        let mut y = vec![0f32; p * self.cout];
        self.run_portable(x, p, &mut y, None, par);
        acc[..p * self.cout].iter_mut().zip(&y).for_each(|(a, v)| *a += v);
    }

    pub(super) fn run_with(&self, x: &[f32], p: usize, out: &mut [f32], residual: Option<&[f32]>, par: bool, fast: bool) {
        assert!(x.len() >= p * self.cin && out.len() >= p * self.cout, "pointwise buffers too small");
        if let Some(r) = residual {
            assert!(r.len() >= p * self.cout, "pointwise residual too small");
        }
        if p == 0 {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if fast {
            let rp = SendConst(residual.map_or(std::ptr::null(), |r| r.as_ptr()));
            // SAFETY: sizes checked above; `fast` is `simd()` (or a test's choice on this machine).
            unsafe { self.run_simd(x.as_ptr(), p, SendPtr(out.as_mut_ptr()), rp, par) };
            return;
        }
        let _ = fast;
        self.run_portable(x, p, out, residual, par);
    }

    fn run_portable(&self, x: &[f32], p: usize, out: &mut [f32], residual: Option<&[f32]>, par: bool) {
        let (cin, cout) = (self.cin, self.cout);
        for row in out[..p * cout].chunks_mut(cout) {
            row.copy_from_slice(&self.bias[..cout]);
        }
        let threads = rayon::current_num_threads();
        let parallelism = if par && threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
        // SAFETY: out is p x cout (row stride cout), x p x cin (row stride cin), wt cin x cout.
        unsafe {
            gemm::gemm(
                p, cout, cin,
                out.as_mut_ptr(), 1, cout as isize, true,
                x.as_ptr(), 1, cin as isize,
                self.wt().as_ptr(), 1, cout as isize,
                1.0f32, 1.0f32, false, false, false, parallelism,
            );
        }
        let out = &mut out[..p * cout];
        self.act.apply_slice(out);
        if let Some(r) = residual {
            out.iter_mut().zip(&r[..p * cout]).for_each(|(o, r)| *o += r);
        }
    }

    /// The SIMD path over raw buffers: `x` `[p, cin]`, `out` `[p, cout]`, `res` null or
    /// `[p, cout]` (it may be `out` itself: each element is read before it is written).
    ///
    /// # Safety
    /// AVX-512 or AVX2 + FMA present; the buffers hold at least the sizes above.
    #[cfg(target_arch = "x86_64")]
    unsafe fn run_simd(&self, x: *const f32, p: usize, op: SendPtr, rp: SendConst, par: bool) {
        if p == 0 {
            return;
        }
        let wide = avx512();
        let np = self.panels.len();
        // The AVX-512 tile height of a full panel (`panel_rows`), the AVX2 tile's otherwise.
        let tile = if wide { tile_rows(self.panels[0].1) } else { 6 };
        let rows = chunk_rows(p, np, par, tile);
        let chunks = p.div_ceil(rows);
        let xp = SendConst(x);
        // No blocking of the input channels: a strip streams its weights from L2 through every
        // row tile, and the prefetchers keep up. Blocks of 256 channels (partial sums in the
        // output, between passes or inside an item) were 3-14 % slower on every Lite0 and
        // ViT-B/16 shape, the variants alternated in one process on a Zen 3 core.
        // Items run panel-minor so consecutive items of one thread reuse the same input rows.
        for_items(chunks * np, par, |i| {
            let (ch, pi) = (i / np, i % np);
            let (r0, r1) = (ch * rows, ((ch + 1) * rows).min(p));
            let _ = (&xp, &op, &rp);
            // SAFETY: as the caller promised; item (ch, pi) writes only rows r0..r1 x the
            // panel's columns of `out`, disjoint from every other item.
            unsafe {
                if wide {
                    self.panel_rows(xp.0, r0, r1, self.panels[pi], op.0, rp.0)
                } else {
                    self.panel_rows_avx2(xp.0, r0, r1, self.panels[pi], op.0, rp.0)
                }
            }
        });
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn panel_rows(&self, x: *const f32, r0: usize, r1: usize, panel: (usize, usize, usize), out: *mut f32, res: *const f32) {
        let (c0, nv, off) = panel;
        let w = self.packed.as_ptr().add(off);
        let b = self.bias.as_ptr().add(c0);
        let ncols = (self.cout - c0).min(nv * LANES);
        let a = PwArgs { x, cin: self.cin, w, b, out, cout: self.cout, c0, ncols, res, act: self.act };
        // The row counts here are `tile_rows(nv)`.
        match nv {
            4 => pw_rows::<6, 4>(&a, r0, r1),
            3 => pw_rows::<8, 3>(&a, r0, r1),
            2 => pw_rows::<12, 2>(&a, r0, r1),
            _ => pw_rows::<16, 1>(&a, r0, r1),
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl Pointwise {
    /// The AVX2 + FMA path: the same packed panels, one 16-column strip (two 8-lane vectors) of
    /// the panel at a time in 6-row tiles: 12 accumulators, the strip's two weight vectors and
    /// the broadcast input fill 15 of the 16 registers (the shape of gemm's own 2x6 AVX2 kernel,
    /// without its per-call packing).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn panel_rows_avx2(&self, x: *const f32, r0: usize, r1: usize, panel: (usize, usize, usize), out: *mut f32, res: *const f32) {
        let (c0, nv, off) = panel;
        let ncols = (self.cout - c0).min(nv * LANES);
        let a = PwArgs { x, cin: self.cin, w: self.packed.as_ptr().add(off), b: self.bias.as_ptr().add(c0), out, cout: self.cout, c0, ncols, res, act: self.act };
        for v in 0..nv {
            if v * LANES >= ncols {
                break;
            }
            let mut t = r0;
            while t < r1 {
                let m = (r1 - t).min(6);
                pw_tile_avx2::<6>(&a, nv, v, t, m);
                t += m;
            }
        }
    }
}

/// Pixel rows of the AVX-512 register tile over a panel of `nv` 16-column vectors: 6 x 4,
/// 8 x 3, 12 x 2 or 16 x 1 accumulators (24-16 of the 32 registers).
fn tile_rows(nv: usize) -> usize {
    match nv {
        4 => 6,
        3 => 8,
        2 => 12,
        _ => 16,
    }
}

/// Pixel rows per work item of both SIMD paths, a multiple of the `tile` height: maps of up to
/// 256 rows in one piece, larger ones in near-equal pieces of at most 256; with `par`, enough
/// pieces for 4 items per pool thread when there are few panels (e.g. 40 or 80 outputs).
///
/// Why so many rows: an item streams its panel's weights through every row tile, and the next
/// piece of rows streams them again. In 48-row pieces the ViT-B/16 projections read their 2-9 MB
/// of weights 5 times per image from L3, and a 7x7 map's 49 rows were a 48-row and a 1-row
/// piece; in one piece the two threads also split the weights, not the rows (each reads half).
/// Side by side on a Zen 3 core (AVX2), 198-row against 48-row pieces: the Lite0 1x1 shapes
/// 48-69 -> 57-85 GFLOP/s on one thread, the ViT-B/16 ones 44-49 -> 59-66. On a Zen 5 (AVX-512,
/// two threads, the variants alternated in one process): the ViT-B/16 projections at 197 rows
/// 295-315 -> 355-397 GFLOP/s, the Lite0 14x14 and 7x7 shapes 244-347 -> 320-376 (one shape,
/// 49 x 1152 -> 320, 356 -> 340); pieces of at most 128 or 512 rows, or 2 items per thread,
/// were within 3 % of these.
fn chunk_rows(p: usize, panels: usize, par: bool, tile: usize) -> usize {
    const MAX_ROWS: usize = 256;
    let mut chunks = p.div_ceil(MAX_ROWS);
    if par {
        chunks = chunks.max((4 * rayon::current_num_threads()).div_ceil(panels.max(1)));
    }
    p.div_ceil(chunks.max(1)).next_multiple_of(tile).max(tile)
}

/// Lanes `0..n` of an 8-lane mask (`n` in 1..=8).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) unsafe fn mask8(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// `act(y)` on 8 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn act8(act: Act, y: __m256) -> __m256 {
    match act {
        Act::None => y,
        Act::Relu => _mm256_max_ps(y, _mm256_setzero_ps()),
        Act::Relu6 => _mm256_min_ps(_mm256_max_ps(y, _mm256_setzero_ps()), _mm256_set1_ps(6.0)),
    }
}

/// One `MR x 16` tile (strip `v` of a panel of `nv` vectors) over all input channels; rows past
/// `m` re-read row `m-1` and are not stored.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn pw_tile_avx2<const MR: usize>(a: &PwArgs, nv: usize, v: usize, row0: usize, m: usize) {
    let col = v * LANES;
    let left = a.ncols - col;
    let at = |r: usize| -> usize { (row0 + r.min(m - 1)) * a.cout + a.c0 + col };
    // Masks of the strip's two halves (the last strip of 24 or 40 outputs is partly outside).
    let n0 = left.min(8);
    let n1 = left.saturating_sub(8).min(8);
    let (m0, m1) = (mask8(n0), mask8(n1.max(1)));
    // The residual joins at the start when there is no activation to apply after the sum, so
    // a residual that is the output itself (`run_accumulate`) is read before it is written.
    let res_first = !a.res.is_null() && a.act == Act::None;
    // The bias is padded to a multiple of 16 and the packed columns past `cout` are zero.
    let (b0, b1) = (_mm256_loadu_ps(a.b.add(col)), _mm256_loadu_ps(a.b.add(col + 8)));
    let mut acc = [[b0, b1]; MR];
    if res_first {
        for (r, acc) in acc.iter_mut().enumerate() {
            let p = a.res.add(at(r));
            *acc = [_mm256_add_ps(b0, load16(p, 0, n0, m0)), _mm256_add_ps(b1, load16(p, 1, n1, m1))];
        }
    }
    let mut xr = [a.x; MR];
    for r in 0..MR {
        xr[r] = a.x.add((row0 + r.min(m - 1)) * a.cin);
    }
    let stride = nv * LANES;
    let mut wp = a.w.add(col);
    for k in 0..a.cin {
        let (w0, w1) = (_mm256_loadu_ps(wp), _mm256_loadu_ps(wp.add(8)));
        for r in 0..MR {
            let x = _mm256_set1_ps(*xr[r].add(k));
            acc[r][0] = _mm256_fmadd_ps(x, w0, acc[r][0]);
            acc[r][1] = _mm256_fmadd_ps(x, w1, acc[r][1]);
        }
        wp = wp.add(stride);
    }
    let res_last = !res_first && !a.res.is_null();
    for r in 0..MR {
        if r < m {
            let at = at(r);
            for (h, (n, mask)) in [(n0, m0), (n1, m1)].into_iter().enumerate() {
                if n == 0 {
                    continue;
                }
                let mut y = act8(a.act, acc[r][h]);
                if res_last {
                    y = _mm256_add_ps(y, load16(a.res.add(at), h, n, mask));
                }
                let o = a.out.add(at + h * 8);
                if n == 8 {
                    _mm256_storeu_ps(o, y);
                } else {
                    _mm256_maskstore_ps(o, mask, y);
                }
            }
        }
    }
}

/// Half `h` of a 16-float strip at `p`, `n` of its 8 lanes valid (mask `m`), zero past them.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn load16(p: *const f32, h: usize, n: usize, m: __m256i) -> __m256 {
    let p = p.add(h * 8);
    match n {
        8 => _mm256_loadu_ps(p),
        0 => _mm256_setzero_ps(),
        _ => _mm256_maskload_ps(p, m),
    }
}


#[cfg(target_arch = "x86_64")]
struct PwArgs {
    x: *const f32,
    cin: usize,
    /// The panel's packed weights `[cin][NV * 16]`.
    w: *const f32,
    /// Bias at the panel's first column.
    b: *const f32,
    out: *mut f32,
    cout: usize,
    c0: usize,
    ncols: usize,
    res: *const f32,
    act: Act,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn pw_rows<const MR: usize, const NV: usize>(a: &PwArgs, r0: usize, r1: usize) {
    let mut t = r0;
    while t < r1 {
        let m = (r1 - t).min(MR);
        pw_tile::<MR, NV>(a, t, m);
        t += m;
    }
}

/// One `MR x (NV*16)` register tile over the whole `cin`; rows past `m` re-read row `m-1` and are
/// not stored (no separate remainder kernel).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn pw_tile<const MR: usize, const NV: usize>(a: &PwArgs, row0: usize, m: usize) {
    let mut acc = [[_mm512_setzero_ps(); NV]; MR];
    for v in 0..NV {
        let b = _mm512_loadu_ps(a.b.add(v * LANES));
        for r in 0..MR {
            acc[r][v] = b;
        }
    }
    let mut xr = [a.x; MR];
    for r in 0..MR {
        xr[r] = a.x.add((row0 + r.min(m - 1)) * a.cin);
    }
    for k in 0..a.cin {
        let wp = a.w.add(k * NV * LANES);
        let mut wv = [_mm512_setzero_ps(); NV];
        for v in 0..NV {
            wv[v] = _mm512_loadu_ps(wp.add(v * LANES));
        }
        for r in 0..MR {
            let x = _mm512_set1_ps(*xr[r].add(k));
            for v in 0..NV {
                acc[r][v] = _mm512_fmadd_ps(x, wv[v], acc[r][v]);
            }
        }
    }
    // Constant trip counts with the tails as conditions: the loops unroll fully and `acc` stays
    // in registers (an iterator with a runtime bound made LLVM keep it on the stack and store every
    // accumulator after every FMA).
    let (zero, six) = (_mm512_setzero_ps(), _mm512_set1_ps(6.0));
    for r in 0..MR {
        if r < m {
            let at = (row0 + r) * a.cout + a.c0;
            for v in 0..NV {
                let col = v * LANES;
                if col < a.ncols {
                    let left = a.ncols - col;
                    let mask: __mmask16 = if left >= LANES { 0xffff } else { ((1u32 << left) - 1) as u16 };
                    let y = acc[r][v];
                    let mut y = match a.act {
                        Act::None => y,
                        Act::Relu => _mm512_max_ps(y, zero),
                        Act::Relu6 => _mm512_min_ps(_mm512_max_ps(y, zero), six),
                    };
                    if !a.res.is_null() {
                        y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(mask, a.res.add(at + col)));
                    }
                    _mm512_mask_storeu_ps(a.out.add(at + col), mask, y);
                }
            }
        }
    }
}
