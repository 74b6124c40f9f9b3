//! NHWC f32 kernels for EfficientNet-Lite0: the whole network runs on plain `[pixels, channels]`
//! row-major buffers (one layout change, inside the stem), no candle tensor ops between layers.
//!
//! - [`Pointwise`]: a 1x1 convolution is `[P, cin] x [cin, cout]`. An AVX-512 register-tiled kernel
//!   (up to 6 pixels x 64 output channels of accumulators) over weights packed once at load into
//!   64-column panels; folded-BN bias, ReLU6 and the residual add happen in the epilogue while the
//!   tile is in registers, so every output element is written exactly once.
//! - [`Depthwise`]: k x k depthwise with TF "SAME" padding, vectorised over 16 channels, 8 output
//!   pixels per register tile in the interior, bounds-checked taps only on the edge pixels.
//! - [`Stem`]: the 3x3 stride-2 convolution over 3 input channels reads the NCHW input directly and
//!   writes NHWC (it is the layout change).
//!
//! Why not candle's ops (the earlier NCHW kernels): per layer they allocated, pre-filled the bias,
//! ran the activation and the skip add as separate passes, and the depthwise kernel could only
//! vectorise along rows of 7..112 pixels; 1x1 convs on NCHW were gemms with n = h*w, k = 16..24.
//!
//! Every kernel has a portable path (no AVX-512: the `gemm` crate for the 1x1 convs, scalar loops
//! otherwise) that the tests compare the AVX-512 path against. `par` spreads a layer over the rayon
//! pool in coarse work items; callers pass `false` when each pool thread already runs its own image.

// Register tiles are indexed with constant-bound loops on purpose (see `pw_tile`).
#![allow(clippy::needless_range_loop)]

use super::layers::{same_padding, Act};
use candle_core::{DType, Result, Tensor};
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const LANES: usize = 16;
/// Output-channel panel width of the 1x1 kernel: 4 vectors of 16.
const PANEL_V: usize = 4;
/// Pixel rows per 1x1 work item: a multiple of every tile height (6, 8, 12, 16).
const PW_ROWS: usize = 48;

/// Whether the AVX-512 kernels can run here (std caches the CPUID result).
pub fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: only used to hand rayon workers disjoint regions of one output buffer.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

#[derive(Clone, Copy)]
struct SendConst(*const f32);
// SAFETY: read-only shared input.
unsafe impl Send for SendConst {}
unsafe impl Sync for SendConst {}

/// Run `f(i)` for `i in 0..n`, over the pool when `par`.
pub(crate) fn for_items(n: usize, par: bool, f: impl Fn(usize) + Sync + Send) {
    if par && n > 1 && rayon::current_num_threads() > 1 {
        (0..n).into_par_iter().for_each(f);
    } else {
        (0..n).for_each(f);
    }
}

/// One cache line of floats; [`AlignedBuf`] is made of these so that its start is 64-byte aligned.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([f32; LANES]);

/// A growable f32 buffer that starts on a cache line. Every NHWC map here has a channel count
/// that is a multiple of 16 at the depthwise layers, so with an aligned start every 16-float
/// vector of a pixel is one cache line; `Vec<f32>` (16-byte aligned from the allocator) split
/// most vector loads and stores across two lines, which cost 20-35 % on the depthwise kernel.
#[derive(Clone, Default)]
pub struct AlignedBuf {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedBuf {
    pub fn zeroed(n: usize) -> Self {
        Self { lines: vec![Line([0.0; LANES]); n.div_ceil(LANES)], len: n }
    }

    pub fn from_slice(v: &[f32]) -> Self {
        let mut b = Self::zeroed(v.len());
        b.copy_from_slice(v);
        b
    }

    /// At least `n` floats (new ones zero); never shrinks, so a reused buffer stops reallocating.
    pub fn grow(&mut self, n: usize) {
        if n > self.len {
            self.lines.resize(n.div_ceil(LANES), Line([0.0; LANES]));
            self.len = n;
        }
    }
}

impl std::ops::Deref for AlignedBuf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        // SAFETY: `Line` is `repr(C)` over `[f32; 16]`, so the lines are `16 * lines.len() >= len`
        // contiguous initialised floats.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr() as *const f32, self.len) }
    }
}

impl std::ops::DerefMut for AlignedBuf {
    fn deref_mut(&mut self) -> &mut [f32] {
        // SAFETY: as in `deref`, with unique access through `&mut self`.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr() as *mut f32, self.len) }
    }
}

/// `f` on the tensor's f32 values in row-major order: borrowed from the storage when the tensor
/// is a contiguous f32 CPU tensor (the usual input: a batch of 8 images is a 4.8 MB copy
/// otherwise, done on one thread before the parallel part), else a converted copy.
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)), Some((a, b))) = (&*storage, layout.contiguous_offsets()) {
            return Ok(f(&v[a..b]));
        }
    }
    Ok(f(&to_vec(t)?))
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
}

#[inline(always)]
fn act_scalar(act: Act, v: f32) -> f32 {
    match act {
        Act::None => v,
        Act::Relu => v.max(0.0),
        #[allow(clippy::manual_clamp)]
        Act::Relu6 => v.max(0.0).min(6.0),
    }
}

// ---------------------------------------------------------------------------------------------
// 1x1 convolution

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
        let cin = weight.elem_count() / cout;
        let w = to_vec(weight)?;
        let mut b = to_vec(bias)?;
        if b.len() != cout {
            candle_core::bail!("pointwise: bias of {} for {cout} outputs", b.len());
        }
        let mut panels = Vec::new();
        let mut packed = Vec::new();
        for c0 in (0..cout).step_by(PANEL_V * LANES) {
            let nv = (cout - c0).min(PANEL_V * LANES).div_ceil(LANES);
            panels.push((c0, nv, packed.len()));
            for ci in 0..cin {
                for j in 0..nv * LANES {
                    packed.push(if c0 + j < cout { w[(c0 + j) * cin + ci] } else { 0.0 });
                }
            }
        }
        b.resize(cout.next_multiple_of(LANES), 0.0);
        let (packed, bias) = (AlignedBuf::from_slice(&packed), AlignedBuf::from_slice(&b));
        Ok(Self { cin, cout, panels, packed, wt: std::sync::OnceLock::new(), bias, act })
    }

    /// `[cin, cout]` row-major, from the panels.
    fn wt(&self) -> &[f32] {
        self.wt.get_or_init(|| {
            let mut wt = vec![0f32; self.cin * self.cout];
            for &(c0, nv, off) in &self.panels {
                for ci in 0..self.cin {
                    for j in 0..(nv * LANES).min(self.cout - c0) {
                        wt[ci * self.cout + c0 + j] = self.packed[off + ci * nv * LANES + j];
                    }
                }
            }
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
        self.run_with(x, p, out, residual, par, avx512())
    }

    fn run_with(&self, x: &[f32], p: usize, out: &mut [f32], residual: Option<&[f32]>, par: bool, fast: bool) {
        assert!(x.len() >= p * self.cin && out.len() >= p * self.cout, "pointwise buffers too small");
        if let Some(r) = residual {
            assert!(r.len() >= p * self.cout, "pointwise residual too small");
        }
        if p == 0 {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if fast {
            let chunks = p.div_ceil(PW_ROWS);
            let np = self.panels.len();
            let (xp, op) = (SendConst(x.as_ptr()), SendPtr(out.as_mut_ptr()));
            let rp = SendConst(residual.map_or(std::ptr::null(), |r| r.as_ptr()));
            // Items run panel-minor so consecutive items of one thread reuse the same input rows.
            for_items(chunks * np, par, |i| {
                let (ch, pi) = (i / np, i % np);
                let (r0, r1) = (ch * PW_ROWS, ((ch + 1) * PW_ROWS).min(p));
                let _ = (&xp, &op, &rp);
                // SAFETY: AVX-512 was detected; item (ch, pi) writes only rows r0..r1 x the panel's
                // columns of `out`, disjoint from every other item; sizes were checked above.
                unsafe { self.panel_rows(xp.0, r0, r1, self.panels[pi], op.0, rp.0) }
            });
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

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn panel_rows(&self, x: *const f32, r0: usize, r1: usize, panel: (usize, usize, usize), out: *mut f32, res: *const f32) {
        let (c0, nv, off) = panel;
        let w = self.packed.as_ptr().add(off);
        let b = self.bias.as_ptr().add(c0);
        let ncols = (self.cout - c0).min(nv * LANES);
        let a = PwArgs { x, cin: self.cin, w, b, out, cout: self.cout, c0, ncols, res, act: self.act };
        match nv {
            4 => pw_rows::<6, 4>(&a, r0, r1),
            3 => pw_rows::<8, 3>(&a, r0, r1),
            2 => pw_rows::<12, 2>(&a, r0, r1),
            _ => pw_rows::<16, 1>(&a, r0, r1),
        }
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

// ---------------------------------------------------------------------------------------------
// depthwise convolution

/// Depthwise k x k convolution, TF "SAME" padding, bias and activation, on `[h, w, c]`.
#[derive(Clone)]
pub struct Depthwise {
    c: usize,
    k: usize,
    stride: usize,
    /// `[k*k][c]`: the taps of one channel vector are 16 contiguous floats.
    w: AlignedBuf,
    bias: AlignedBuf,
    act: Act,
}

impl std::fmt::Debug for Depthwise {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Depthwise(c {}, k {}, s {}, {:?})", self.c, self.k, self.stride, self.act)
    }
}

impl Depthwise {
    /// `weight` `(c, 1, k, k)` (PyTorch depthwise layout), `bias` `(c,)`.
    pub fn new(weight: &Tensor, bias: &Tensor, stride: usize, act: Act) -> Result<Self> {
        let (c, one, k, k2) = weight.dims4()?;
        if one != 1 || k != k2 {
            candle_core::bail!("depthwise weight must be (c, 1, k, k), got {:?}", weight.dims());
        }
        let wp = to_vec(weight)?;
        let bias = to_vec(bias)?;
        if bias.len() != c {
            candle_core::bail!("depthwise: bias of {} for {c} channels", bias.len());
        }
        let mut w = vec![0f32; k * k * c];
        for ch in 0..c {
            for t in 0..k * k {
                w[t * c + ch] = wp[ch * k * k + t];
            }
        }
        Ok(Self { c, k, stride, w: AlignedBuf::from_slice(&w), bias: AlignedBuf::from_slice(&bias), act })
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn stride(&self) -> usize {
        self.stride
    }

    pub fn channels(&self) -> usize {
        self.c
    }

    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (h.div_ceil(self.stride), w.div_ceil(self.stride))
    }

    /// `x` `[h, w, c]` -> `out` `[oh, ow, c]`; returns `(oh, ow)`.
    pub fn run(&self, x: &[f32], h: usize, w: usize, out: &mut [f32], par: bool) -> (usize, usize) {
        let (oh, _) = self.out_size(h, w);
        self.run_rows(x, 0, (h, w), 0..oh, out, par);
        self.out_size(h, w)
    }

    /// The input rows `[h0, h0 + rows)` of an `h x w` map feeding output rows `oy0..oy1` (the
    /// padding rows clipped).
    pub fn input_rows(&self, h: usize, oy: std::ops::Range<usize>) -> std::ops::Range<usize> {
        let (pt, _) = same_padding(h, self.k, self.stride);
        let lo = (oy.start * self.stride).saturating_sub(pt);
        let hi = ((oy.end.max(1) - 1) * self.stride + self.k).saturating_sub(pt).min(h);
        lo..hi.max(lo)
    }

    /// Output rows `oy` of the full `(h, w)` map into `out` (which starts at row `oy.start`), from
    /// `x` holding input rows from `x_row0` on (at least [`Self::input_rows`]).
    pub fn run_rows(&self, x: &[f32], x_row0: usize, (h, w): (usize, usize), oy: std::ops::Range<usize>, out: &mut [f32], par: bool) {
        self.run_rows_with(x, x_row0, (h, w), oy, out, par, avx512())
    }

    #[allow(clippy::too_many_arguments)]
    fn run_rows_with(&self, x: &[f32], x_row0: usize, (h, w): (usize, usize), oy: std::ops::Range<usize>, out: &mut [f32], par: bool, fast: bool) {
        let (oh, ow) = self.out_size(h, w);
        let c = self.c;
        let need = self.input_rows(h, oy.clone());
        assert!(oy.end <= oh && need.start >= x_row0, "depthwise rows {oy:?} of {oh}: input from row {x_row0}");
        assert!(x.len() >= (need.end - x_row0) * w * c && out.len() >= oy.len() * ow * c, "depthwise buffers too small");
        // Work items: output rows, split further into channel groups when there are few rows.
        let cv = c.div_ceil(LANES);
        let nrows = oy.len();
        let groups = if !par || nrows >= 16 { 1 } else { cv.min(16usize.div_ceil(nrows.max(1))) };
        let per = cv.div_ceil(groups);
        let (xp, op) = (SendConst(x.as_ptr()), SendPtr(out.as_mut_ptr()));
        let fast = fast && c % LANES == 0 && matches!((self.k, self.stride), (3, 1) | (3, 2) | (5, 1) | (5, 2));
        let oy0 = oy.start;
        let r = Rows { x: xp.0, row0: x_row0, h, w, oy0, ow };
        let r = &r;
        for_items(nrows * groups, par, |i| {
            let (y, g) = (oy0 + i / groups, i % groups);
            let (v0, v1) = (g * per, ((g + 1) * per).min(cv));
            let _ = (&xp, &op);
            // SAFETY: item (y, g) writes only output row y, channels v0*16..v1*16, and reads input
            // rows inside `need` (both checked above).
            unsafe { self.row(r, y, v0, v1, op.0, fast) }
        });
    }

    /// `n` whole images `[n, h, w, c]` -> `[n, oh, ow, c]`, all their rows as work items of one call.
    pub fn run_images(&self, x: &[f32], n: usize, (h, w): (usize, usize), out: &mut [f32], par: bool) {
        self.run_images_with(x, n, (h, w), out, par, avx512())
    }

    fn run_images_with(&self, x: &[f32], n: usize, (h, w): (usize, usize), out: &mut [f32], par: bool, fast: bool) {
        let (oh, ow) = self.out_size(h, w);
        let c = self.c;
        assert!(x.len() >= n * h * w * c && out.len() >= n * oh * ow * c, "depthwise buffers too small");
        let cv = c.div_ceil(LANES);
        let groups = if !par || n * oh >= 16 { 1 } else { cv.min(16usize.div_ceil((n * oh).max(1))) };
        let per = cv.div_ceil(groups);
        let (xp, op) = (SendConst(x.as_ptr()), SendPtr(out.as_mut_ptr()));
        let fast = fast && c % LANES == 0 && matches!((self.k, self.stride), (3, 1) | (3, 2) | (5, 1) | (5, 2));
        for_items(n * oh * groups, par, |i| {
            let (img, y, g) = (i / (oh * groups), (i / groups) % oh, i % groups);
            let (v0, v1) = (g * per, ((g + 1) * per).min(cv));
            let _ = (&xp, &op);
            // SAFETY: item (img, y, g) reads image img and writes only its output row y, channels
            // v0*16..v1*16 (sizes checked above).
            unsafe {
                let r = Rows { x: xp.0.add(img * h * w * c), row0: 0, h, w, oy0: 0, ow };
                self.row(&r, y, v0, v1, op.0.add(img * oh * ow * c), fast)
            }
        });
    }

    /// Output row `y`, channel vectors `v0..v1`, on the AVX-512 path when `fast`.
    unsafe fn row(&self, r: &Rows, y: usize, v0: usize, v1: usize, out: *mut f32, fast: bool) {
        #[cfg(target_arch = "x86_64")]
        if fast {
            match (self.k, self.stride) {
                (3, 1) => self.row_avx512::<3, 1>(r, y, v0, v1, out),
                (3, 2) => self.row_avx512::<3, 2>(r, y, v0, v1, out),
                (5, 1) => self.row_avx512::<5, 1>(r, y, v0, v1, out),
                _ => self.row_avx512::<5, 2>(r, y, v0, v1, out),
            }
            return;
        }
        let _ = fast;
        self.row_portable(r, y, (v0 * LANES).min(self.c), (v1 * LANES).min(self.c), out);
    }

    unsafe fn row_portable(&self, r: &Rows, oy: usize, c0: usize, c1: usize, out: *mut f32) {
        let (k, s, c) = (self.k, self.stride, self.c);
        let (h, w, ow) = (r.h, r.w, r.ow);
        let (pt, _) = same_padding(h, k, s);
        let (pl, _) = same_padding(w, k, s);
        let mut acc = vec![0f32; c1 - c0];
        for ox in 0..ow {
            acc.copy_from_slice(&self.bias[c0..c1]);
            for ky in 0..k {
                let iy = (oy * s + ky) as isize - pt as isize;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                for kx in 0..k {
                    let ix = (ox * s + kx) as isize - pl as isize;
                    if ix < 0 || ix >= w as isize {
                        continue;
                    }
                    let src = std::slice::from_raw_parts(r.x.add(((iy as usize - r.row0) * w + ix as usize) * c + c0), c1 - c0);
                    let wt = &self.w[(ky * k + kx) * c + c0..][..c1 - c0];
                    for ((a, v), wv) in acc.iter_mut().zip(src).zip(wt) {
                        *a += v * wv;
                    }
                }
            }
            let dst = std::slice::from_raw_parts_mut(out.add(((oy - r.oy0) * ow + ox) * c + c0), c1 - c0);
            for (d, a) in dst.iter_mut().zip(&acc) {
                *d = act_scalar(self.act, *a);
            }
        }
    }

    /// One output row, channel vectors `v0..v1`, in tiles of 8 output pixels and one shorter
    /// tile for the rest of the row. Every tile runs the same unrolled kernel: input columns in
    /// the padding are zero vectors (masked loads), so the edge pixels cost no slower path. (The
    /// earlier kernel checked every tap of the edge pixels one pixel at a time; on the 7- and
    /// 14-pixel rows of the late blocks that was 60-100 % of the pixels, at half the speed.)
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn row_avx512<const K: usize, const S: usize>(&self, r: &Rows, oy: usize, v0: usize, v1: usize, out: *mut f32) {
        let c = self.c;
        let (h, w, ow) = (r.h, r.w, r.ow);
        let (pt, _) = same_padding(h, K, S);
        let (pl, _) = same_padding(w, K, S);
        let mut rows = [std::ptr::null::<f32>(); K];
        for (ky, p) in rows.iter_mut().enumerate() {
            let iy = (oy * S + ky) as isize - pt as isize;
            if iy >= 0 && iy < h as isize {
                *p = r.x.add((iy as usize - r.row0) * w * c);
            }
        }
        let args = DwArgs { rows, c, w, pl, wts: self.w.as_ptr(), bias: self.bias.as_ptr(), out: out.add((oy - r.oy0) * ow * c), act: self.act };
        let full = ow / 8 * 8;
        for v in v0..v1 {
            let coff = v * LANES;
            let mut ox = 0;
            while ox < full {
                dw_tile::<K, S, 8>(&args, ox, coff);
                ox += 8;
            }
            match ow - full {
                0 => {}
                1 => dw_tile::<K, S, 1>(&args, ox, coff),
                2 => dw_tile::<K, S, 2>(&args, ox, coff),
                3 => dw_tile::<K, S, 3>(&args, ox, coff),
                4 => dw_tile::<K, S, 4>(&args, ox, coff),
                5 => dw_tile::<K, S, 5>(&args, ox, coff),
                6 => dw_tile::<K, S, 6>(&args, ox, coff),
                _ => dw_tile::<K, S, 7>(&args, ox, coff),
            }
        }
    }
}

/// Where a depthwise call's rows live: `x` holds input rows from `row0` on of the full `h x w`
/// map; the output buffer starts at output row `oy0` (rows are `ow` pixels).
struct Rows {
    x: *const f32,
    row0: usize,
    h: usize,
    w: usize,
    oy0: usize,
    ow: usize,
}
// SAFETY: `x` is read-only input shared by the workers of one call.
unsafe impl Send for Rows {}
unsafe impl Sync for Rows {}

#[cfg(target_arch = "x86_64")]
struct DwArgs<const K: usize> {
    /// Input row pointers for the K taps (null: the row lies in the padding).
    rows: [*const f32; K],
    c: usize,
    w: usize,
    pl: usize,
    wts: *const f32,
    bias: *const f32,
    /// Start of the output row.
    out: *mut f32,
    act: Act,
}

/// `T` consecutive output pixels of one channel vector. Per kernel row, each of the
/// `(T - 1) * S + K` input columns the tile spans is loaded once (a zero vector in the padding)
/// and feeds every output pixel whose window holds it: `T * K` FMAs for `K + (T - 1) * S + K`
/// loads, where one load per FMA made the kernel load-bound.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn dw_tile<const K: usize, const S: usize, const T: usize>(a: &DwArgs<K>, ox0: usize, coff: usize) {
    let b = _mm512_loadu_ps(a.bias.add(coff));
    let mut acc = [b; T];
    let ix0 = (ox0 * S) as isize - a.pl as isize;
    for ky in 0..K {
        let row = a.rows[ky];
        if row.is_null() {
            continue;
        }
        let mut wv = [b; K];
        for kx in 0..K {
            wv[kx] = _mm512_loadu_ps(a.wts.add((ky * K + kx) * a.c + coff));
        }
        // Constant bounds: the loops unroll and `t * S + kx == j` resolves at compile time.
        for j in 0..(T - 1) * S + K {
            let ix = ix0 + j as isize;
            let inside = ix >= 0 && ix < a.w as isize;
            // A masked-off load reads nothing (no fault), so the padding address is never touched.
            let v = _mm512_maskz_loadu_ps(if inside { 0xffff } else { 0 }, row.wrapping_offset(ix * a.c as isize).wrapping_add(coff));
            for t in 0..T {
                if j >= t * S && j - t * S < K {
                    acc[t] = _mm512_fmadd_ps(v, wv[j - t * S], acc[t]);
                }
            }
        }
    }
    let (zero, six) = (_mm512_setzero_ps(), _mm512_set1_ps(6.0));
    for t in 0..T {
        let y = acc[t];
        let y = match a.act {
            Act::None => y,
            Act::Relu => _mm512_max_ps(y, zero),
            Act::Relu6 => _mm512_min_ps(_mm512_max_ps(y, zero), six),
        };
        _mm512_storeu_ps(a.out.add((ox0 + t) * a.c + coff), y);
    }
}

// ---------------------------------------------------------------------------------------------
// stem

/// Dense k x k convolution with TF "SAME" padding over a few input channels: reads one NCHW image,
/// writes NHWC (the network's only layout change), bias and activation fused.
#[derive(Clone)]
pub struct Stem {
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    /// `[k][k][cin][cout_padded]`.
    w: AlignedBuf,
    coutp: usize,
    bias: AlignedBuf,
    act: Act,
}

impl std::fmt::Debug for Stem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Stem({} -> {}, k {}, s {}, {:?})", self.cin, self.cout, self.k, self.stride, self.act)
    }
}

impl Stem {
    /// `weight` `(cout, cin, k, k)`, `bias` `(cout,)`.
    pub fn new(weight: &Tensor, bias: &Tensor, stride: usize, act: Act) -> Result<Self> {
        let (cout, cin, k, k2) = weight.dims4()?;
        if k != k2 {
            candle_core::bail!("stem: square kernel expected, got {:?}", weight.dims());
        }
        let wp = to_vec(weight)?;
        let mut bias = to_vec(bias)?;
        if bias.len() != cout {
            candle_core::bail!("stem: bias of {} for {cout} outputs", bias.len());
        }
        let coutp = cout.next_multiple_of(LANES);
        let mut w = vec![0f32; k * k * cin * coutp];
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..k * k {
                    w[(t * cin + ci) * coutp + co] = wp[((co * cin + ci) * k * k) + t];
                }
            }
        }
        bias.resize(coutp, 0.0);
        Ok(Self { cin, cout, k, stride, w: AlignedBuf::from_slice(&w), coutp, bias: AlignedBuf::from_slice(&bias), act })
    }

    pub fn cin(&self) -> usize {
        self.cin
    }

    pub fn cout(&self) -> usize {
        self.cout
    }

    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (h.div_ceil(self.stride), w.div_ceil(self.stride))
    }

    /// `x` one NCHW image `[cin, h, w]` -> `out` `[oh, ow, cout]`; returns `(oh, ow)`.
    pub fn run(&self, x: &[f32], h: usize, w: usize, out: &mut [f32], par: bool) -> (usize, usize) {
        self.run_with(x, h, w, out, par, avx512())
    }

    fn run_with(&self, x: &[f32], h: usize, w: usize, out: &mut [f32], par: bool, fast: bool) -> (usize, usize) {
        let (oh, ow) = self.out_size(h, w);
        assert!(x.len() >= self.cin * h * w && out.len() >= oh * ow * self.cout, "stem buffers too small");
        let fast = fast && self.coutp <= 4 * LANES;
        let rows_per = 4usize;
        let (xp, op) = (SendConst(x.as_ptr()), SendPtr(out.as_mut_ptr()));
        for_items(oh.div_ceil(rows_per), par, |i| {
            let _ = (&xp, &op);
            for oy in i * rows_per..((i + 1) * rows_per).min(oh) {
                // SAFETY: each item writes its own output rows; sizes checked above.
                unsafe {
                    #[cfg(target_arch = "x86_64")]
                    if fast {
                        match self.coutp / LANES {
                            1 => self.row_avx512::<1>(xp.0, h, w, oy, ow, op.0),
                            2 => self.row_avx512::<2>(xp.0, h, w, oy, ow, op.0),
                            3 => self.row_avx512::<3>(xp.0, h, w, oy, ow, op.0),
                            _ => self.row_avx512::<4>(xp.0, h, w, oy, ow, op.0),
                        }
                        continue;
                    }
                    self.row_portable(xp.0, h, w, oy, ow, op.0);
                }
            }
        });
        (oh, ow)
    }

    #[allow(clippy::too_many_arguments)]
    unsafe fn row_portable(&self, x: *const f32, h: usize, w: usize, oy: usize, ow: usize, out: *mut f32) {
        let (k, s, cin, coutp, cout) = (self.k, self.stride, self.cin, self.coutp, self.cout);
        let (pt, _) = same_padding(h, k, s);
        let (pl, _) = same_padding(w, k, s);
        let mut acc = vec![0f32; coutp];
        for ox in 0..ow {
            acc.copy_from_slice(&self.bias);
            for ky in 0..k {
                let iy = (oy * s + ky) as isize - pt as isize;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                for kx in 0..k {
                    let ix = (ox * s + kx) as isize - pl as isize;
                    if ix < 0 || ix >= w as isize {
                        continue;
                    }
                    for ci in 0..cin {
                        let v = *x.add((ci * h + iy as usize) * w + ix as usize);
                        let wt = &self.w[((ky * k + kx) * cin + ci) * coutp..][..coutp];
                        acc.iter_mut().zip(wt).for_each(|(a, wv)| *a += v * wv);
                    }
                }
            }
            let dst = std::slice::from_raw_parts_mut(out.add((oy * ow + ox) * cout), cout);
            for (d, a) in dst.iter_mut().zip(&acc) {
                *d = act_scalar(self.act, *a);
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn row_avx512<const NV: usize>(&self, x: *const f32, h: usize, w: usize, oy: usize, ow: usize, out: *mut f32) {
        let (k, s, pl) = (self.k, self.stride, same_padding(w, self.k, self.stride).0);
        // Tiles of 8 output pixels: 8 x NV independent accumulators. One pixel at a time kept
        // only NV FMA chains in flight, so the stem ran at the FMA latency (a quarter of peak).
        // (Tiles of 4 above 2 vectors: 8 x 4 accumulators would not fit the 32 registers.)
        let tw = if NV <= 2 { 8 } else { 4 };
        let mut ox = 0;
        while ox < ow {
            let t = (ow - ox).min(tw);
            // Tiles whose every tap column lies inside the image skip the column checks.
            let inside = ox * s >= pl && (ox + t - 1) * s + k - pl <= w;
            match (t, inside) {
                (8, true) => self.tile_avx512::<NV, 8, false>(x, h, w, oy, ox, out),
                (8, false) => self.tile_avx512::<NV, 8, true>(x, h, w, oy, ox, out),
                (4, true) => self.tile_avx512::<NV, 4, false>(x, h, w, oy, ox, out),
                (4, false) => self.tile_avx512::<NV, 4, true>(x, h, w, oy, ox, out),
                _ => {
                    for o in ox..ox + t {
                        self.tile_avx512::<NV, 1, true>(x, h, w, oy, o, out);
                    }
                }
            }
            ox += t;
        }
    }

    /// Output pixels `ox0..ox0 + T` of row `oy`; `CHECK`: test every tap column against the image.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_avx512<const NV: usize, const T: usize, const CHECK: bool>(&self, x: *const f32, h: usize, w: usize, oy: usize, ox0: usize, out: *mut f32) {
        let (k, s, cin, coutp, cout) = (self.k, self.stride, self.cin, self.coutp, self.cout);
        let (pt, _) = same_padding(h, k, s);
        let (pl, _) = same_padding(w, k, s);
        let ow = w.div_ceil(s);
        let (zero, six) = (_mm512_setzero_ps(), _mm512_set1_ps(6.0));
        let mut acc = [[zero; NV]; T];
        for v in 0..NV {
            let b = _mm512_loadu_ps(self.bias.as_ptr().add(v * LANES));
            for a in acc.iter_mut() {
                a[v] = b;
            }
        }
        for ky in 0..k {
            let iy = (oy * s + ky) as isize - pt as isize;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            for kx in 0..k {
                for ci in 0..cin {
                    let row = x.add((ci * h + iy as usize) * w);
                    let wp = self.w.as_ptr().add(((ky * k + kx) * cin + ci) * coutp);
                    let mut wv = [zero; NV];
                    for v in 0..NV {
                        wv[v] = _mm512_loadu_ps(wp.add(v * LANES));
                    }
                    for t in 0..T {
                        let ix = ((ox0 + t) * s + kx) as isize - pl as isize;
                        if CHECK && (ix < 0 || ix >= w as isize) {
                            continue;
                        }
                        let xv = _mm512_set1_ps(*row.offset(ix));
                        for v in 0..NV {
                            acc[t][v] = _mm512_fmadd_ps(xv, wv[v], acc[t][v]);
                        }
                    }
                }
            }
        }
        for t in 0..T {
            let dst = out.add((oy * ow + ox0 + t) * cout);
            for v in 0..NV {
                let y = acc[t][v];
                let y = match self.act {
                    Act::None => y,
                    Act::Relu => _mm512_max_ps(y, zero),
                    Act::Relu6 => _mm512_min_ps(_mm512_max_ps(y, zero), six),
                };
                let left = cout.saturating_sub(v * LANES);
                if left == 0 {
                    break;
                }
                let mask: __mmask16 = if left >= LANES { 0xffff } else { ((1u32 << left) - 1) as u16 };
                _mm512_mask_storeu_ps(dst.add(v * LANES), mask, y);
            }
        }
    }
}

/// Mean over the `p` rows of `[p, c]`, into `out[c]` (summed in f64: the head has 49+ rows).
pub fn mean_rows(x: &[f32], p: usize, c: usize, out: &mut [f32]) {
    let mut acc = vec![0f64; c];
    for row in x[..p * c].chunks(c) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += *v as f64);
    }
    let inv = 1.0 / p.max(1) as f64;
    out[..c].iter_mut().zip(&acc).for_each(|(o, a)| *o = (*a * inv) as f32);
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        // A deterministic pseudo-random tensor (candle's randn is not seedable on the CPU).
        let n: usize = shape.iter().product();
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let v: Vec<f32> = (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn nchw_to_nhwc(t: &Tensor) -> Vec<f32> {
        t.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap().flatten_all().unwrap().to_vec1().unwrap()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)
    }

    /// Both paths (AVX-512 when present, portable always) equal candle's grouped conv2d on the
    /// explicitly padded input, for the Lite0 kernel/stride pairs and odd/even/tiny sizes.
    #[test]
    fn depthwise_matches_grouped_conv() {
        for &(k, s, h, w, c) in &[(3, 1, 7, 19, 32), (3, 2, 8, 8, 16), (5, 2, 9, 21, 48), (5, 1, 4, 5, 32), (3, 2, 1, 1, 16), (5, 1, 14, 14, 20), (5, 1, 7, 7, 32), (5, 2, 14, 14, 16), (3, 1, 5, 30, 16), (5, 2, 6, 2, 16)] {
            let x = rand(&[1, c, h, w], 1);
            let wt = rand(&[c, 1, k, k], 2);
            let b = rand(&[c], 3);
            let (pt, pb) = same_padding(h, k, s);
            let (pl, pr) = same_padding(w, k, s);
            let xp = x.pad_with_zeros(2, pt, pb).unwrap().pad_with_zeros(3, pl, pr).unwrap();
            let want = xp.conv2d(&wt, 0, s, 1, c).unwrap().broadcast_add(&b.reshape((1, c, 1, 1)).unwrap()).unwrap();
            let want = nchw_to_nhwc(&want.clamp(0f32, 6f32).unwrap());
            let op = Depthwise::new(&wt, &b, s, Act::Relu6).unwrap();
            let xin = nchw_to_nhwc(&x);
            let (oh, ow) = op.out_size(h, w);
            assert_eq!(oh * ow * c, want.len());
            for fast in [false, avx512()] {
                for par in [false, true] {
                    // Whole map, then in bands of 1 and 3 output rows fed only the input rows they need.
                    for band in [oh, 1, 3] {
                        let mut got = vec![f32::NAN; want.len()];
                        for y0 in (0..oh).step_by(band) {
                            let oy = y0..(y0 + band).min(oh);
                            let need = op.input_rows(h, oy.clone());
                            let xs = &xin[need.start * w * c..need.end * w * c];
                            op.run_rows_with(xs, need.start, (h, w), oy.clone(), &mut got[oy.start * ow * c..oy.end * ow * c], par, fast);
                        }
                        let d = max_diff(&got, &want);
                        assert!(d < 1e-5, "k{k} s{s} {h}x{w}x{c} fast {fast} par {par} band {band}: max diff {d}");
                    }
                    // Three copies of the image as one batch.
                    let x3 = [&xin[..], &xin[..], &xin[..]].concat();
                    let mut got = vec![f32::NAN; 3 * want.len()];
                    op.run_images_with(&x3, 3, (h, w), &mut got, par, fast);
                    let d = max_diff(&got, &[&want[..], &want[..], &want[..]].concat());
                    assert!(d < 1e-5, "k{k} s{s} {h}x{w}x{c} fast {fast} par {par} batch of 3: max diff {d}");
                }
            }
        }
    }

    /// The 1x1 kernel with every panel width (cout 16, 24, 40, 112, 200: masked tails), tile
    /// remainders (p not a multiple of 6/8/12/16/48), ReLU6 and the fused residual.
    #[test]
    fn pointwise_matches_conv2d() {
        for &(p, cin, cout, skip) in &[(37, 5, 16, false), (53, 16, 24, true), (7, 24, 40, false), (100, 33, 112, true), (49, 64, 200, false)] {
            let x = rand(&[1, cin, 1, p], 4);
            let wt = rand(&[cout, cin, 1, 1], 5);
            let b = rand(&[cout], 6);
            let res = rand(&[p, cout], 7).flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let y = x.conv2d(&wt, 0, 1, 1, 1).unwrap().broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap()).unwrap();
            let mut want = nchw_to_nhwc(&y.clamp(0f32, 6f32).unwrap());
            if skip {
                want.iter_mut().zip(&res).for_each(|(w, r)| *w += r);
            }
            let op = Pointwise::new(&wt, &b, Act::Relu6).unwrap();
            let xin = nchw_to_nhwc(&x);
            for fast in [false, avx512()] {
                for par in [false, true] {
                    let mut got = vec![f32::NAN; p * cout];
                    op.run_with(&xin, p, &mut got, skip.then_some(&res[..]), par, fast);
                    let d = max_diff(&got, &want);
                    assert!(d < 1e-4, "p {p} {cin}->{cout} skip {skip} fast {fast} par {par}: max diff {d}");
                }
            }
        }
    }

    #[test]
    fn stem_matches_padded_conv2d() {
        // Rows of one checked pixel, a checked tile of 8 and unchecked tiles of 8 (40 wide, s1 19 wide).
        for &(h, w, cout, s) in &[(16, 16, 32, 2), (15, 9, 24, 2), (5, 6, 32, 1), (6, 40, 32, 2), (4, 19, 16, 1), (3, 40, 64, 2), (3, 19, 48, 1)] {
            let x = rand(&[1, 3, h, w], 8);
            let wt = rand(&[cout, 3, 3, 3], 9);
            let b = rand(&[cout], 10);
            let (pt, pb) = same_padding(h, 3, s);
            let (pl, pr) = same_padding(w, 3, s);
            let xp = x.pad_with_zeros(2, pt, pb).unwrap().pad_with_zeros(3, pl, pr).unwrap();
            let y = xp.conv2d(&wt, 0, s, 1, 1).unwrap().broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap()).unwrap();
            let want = nchw_to_nhwc(&y.clamp(0f32, 6f32).unwrap());
            let op = Stem::new(&wt, &b, s, Act::Relu6).unwrap();
            let xin: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
            for fast in [false, avx512()] {
                let mut got = vec![f32::NAN; want.len()];
                op.run_with(&xin, h, w, &mut got, true, fast);
                let d = max_diff(&got, &want);
                assert!(d < 1e-5, "{h}x{w} -> {cout} s{s} fast {fast}: max diff {d}");
            }
        }
    }

    #[test]
    fn mean_rows_is_the_spatial_mean() {
        let x = rand(&[1, 6, 7, 5], 11);
        let want: Vec<f32> = x.flatten_from(2).unwrap().mean(2).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let mut got = vec![0f32; 6];
        mean_rows(&nchw_to_nhwc(&x), 35, 6, &mut got);
        assert!(max_diff(&got, &want) < 1e-6);
    }
}
