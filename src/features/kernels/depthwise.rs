//! [`Depthwise`]: k x k depthwise convolution with TF "SAME" padding on NHWC maps.

#![allow(clippy::needless_range_loop)]

use super::layers::{same_padding, Act};
use super::{act_scalar, avx512, for_items, simd, to_vec, AlignedBuf, SendConst, SendPtr, LANES};
use candle_core::{Result, Tensor};

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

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

    /// The same convolution on channels `ch` only (a map of `ch.len()` channels in, the same out).
    pub fn channel_range(&self, ch: std::ops::Range<usize>) -> Self {
        assert!(ch.start < ch.end && ch.end <= self.c, "depthwise: channels {ch:?} of {}", self.c);
        let mut w = Vec::with_capacity(self.k * self.k * ch.len());
        for t in 0..self.k * self.k {
            w.extend_from_slice(&self.w[t * self.c + ch.start..t * self.c + ch.end]);
        }
        let bias = AlignedBuf::from_slice(&self.bias[ch.clone()]);
        Self { c: ch.len(), k: self.k, stride: self.stride, w: AlignedBuf::from_slice(&w), bias, act: self.act }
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
        self.run_rows_with(x, x_row0, (h, w), oy, out, par, simd())
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn run_rows_with(&self, x: &[f32], x_row0: usize, (h, w): (usize, usize), oy: std::ops::Range<usize>, out: &mut [f32], par: bool, fast: bool) {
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
        self.run_images_with(x, n, (h, w), out, par, simd())
    }

    pub(super) fn run_images_with(&self, x: &[f32], n: usize, (h, w): (usize, usize), out: &mut [f32], par: bool, fast: bool) {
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

    /// Output row `y`, channel vectors `v0..v1`, on the SIMD path when `fast` (AVX-512, else
    /// AVX2 + FMA: `fast` is `simd()`).
    unsafe fn row(&self, r: &Rows, y: usize, v0: usize, v1: usize, out: *mut f32, fast: bool) {
        #[cfg(target_arch = "x86_64")]
        if fast && !avx512() {
            match (self.k, self.stride) {
                (3, 1) => self.row_avx2::<3, 1>(r, y, v0, v1, out),
                (3, 2) => self.row_avx2::<3, 2>(r, y, v0, v1, out),
                (5, 1) => self.row_avx2::<5, 1>(r, y, v0, v1, out),
                _ => self.row_avx2::<5, 2>(r, y, v0, v1, out),
            }
            return;
        }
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
        let ow = r.ow;
        let args = self.row_args::<K, S>(r, oy, out);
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

#[cfg(target_arch = "x86_64")]
impl Depthwise {
    /// The tiles' view of output row `oy`: the K input rows its taps read (null in the
    /// padding), the left padding and the start of the output row. Shared by both ISAs' rows.
    unsafe fn row_args<const K: usize, const S: usize>(&self, r: &Rows, oy: usize, out: *mut f32) -> DwArgs<K> {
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
        DwArgs { rows, c, w, pl, wts: self.w.as_ptr(), bias: self.bias.as_ptr(), out: out.add((oy - r.oy0) * ow * c), act: self.act }
    }

    /// [`Self::row_avx512`]'s tiles on 8 lanes: each 16-channel vector as two halves, 8 pixels a
    /// tile. A tile whose taps reach into the padding runs on a zero-padded copy of the input
    /// columns it spans (every tile of a 7x7 or 14x14 row is such a tile).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_avx2<const K: usize, const S: usize>(&self, r: &Rows, oy: usize, v0: usize, v1: usize, out: *mut f32) {
        let ow = r.ow;
        let args = self.row_args::<K, S>(r, oy, out);
        let full = ow / 8 * 8;
        for coff in (v0 * LANES..v1 * LANES).step_by(8) {
            let mut ox = 0;
            while ox < full {
                dw_tile_avx2::<K, S, 8>(&args, ox, coff);
                ox += 8;
            }
            match ow - full {
                0 => {}
                1 => dw_tile_avx2::<K, S, 1>(&args, ox, coff),
                2 => dw_tile_avx2::<K, S, 2>(&args, ox, coff),
                3 => dw_tile_avx2::<K, S, 3>(&args, ox, coff),
                4 => dw_tile_avx2::<K, S, 4>(&args, ox, coff),
                5 => dw_tile_avx2::<K, S, 5>(&args, ox, coff),
                6 => dw_tile_avx2::<K, S, 6>(&args, ox, coff),
                _ => dw_tile_avx2::<K, S, 7>(&args, ox, coff),
            }
        }
    }
}

/// Floats of an AVX2 edge tile's padded copy: K <= 5 rows of `(T - 1) * S + K <= 19` columns
/// of 8 channels.
#[cfg(target_arch = "x86_64")]
const DW_EDGE_FLOATS: usize = 5 * 19 * 8;

/// `T` consecutive output pixels of 8 channels from `coff` (AVX2). Inside the row the taps read
/// the input in place; a tile that reaches into the padding first copies the columns it spans
/// (zeros outside the map) into a small buffer and runs the same loop on that.
///
/// Why not [`dw_tile`]'s scheme (K weights and T accumulators live across an unrolled column
/// loop, each input loaded once, a zero vector in the padding): on 16 registers LLVM spilled
/// the weights and accumulators to the stack and kept the per-column bounds tests, and perf
/// showed those stack moves and tests as the hottest instructions. Here the registers hold the
/// T accumulators and one weight vector, each input vector is read by the FMA that uses it
/// (one load per FMA fits Zen 3's two loads per cycle) and no tap is tested.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dw_tile_avx2<const K: usize, const S: usize, const T: usize>(a: &DwArgs<K>, ox0: usize, coff: usize) {
    let span = (T - 1) * S + K;
    let first = (ox0 * S) as isize - a.pl as isize;
    if first >= 0 && first as usize + span <= a.w {
        let mut rows = [std::ptr::null::<f32>(); K];
        for (p, row) in rows.iter_mut().zip(a.rows) {
            if !row.is_null() {
                *p = row.add(first as usize * a.c + coff);
            }
        }
        return dw_taps_avx2::<K, S, T>(&rows, a.c, a, ox0, coff);
    }
    debug_assert!(K * span * 8 <= DW_EDGE_FLOATS);
    // Every column of a non-null row is written below (zeros outside the map), so the buffer
    // needs no initialisation (zeroing all of it per tile was 8 % of a Lite0 pass).
    let mut buf = std::mem::MaybeUninit::<[f32; DW_EDGE_FLOATS]>::uninit();
    let base = buf.as_mut_ptr() as *mut f32;
    let mut rows = [std::ptr::null::<f32>(); K];
    for ky in 0..K {
        let row = a.rows[ky];
        if row.is_null() {
            continue;
        }
        let dst = base.add(ky * span * 8);
        for j in 0..span {
            let ix = first + j as isize;
            let v = if ix >= 0 && (ix as usize) < a.w { _mm256_loadu_ps(row.add(ix as usize * a.c + coff)) } else { _mm256_setzero_ps() };
            _mm256_storeu_ps(dst.add(j * 8), v);
        }
        rows[ky] = dst;
    }
    dw_taps_avx2::<K, S, T>(&rows, 8, a, ox0, coff)
}

/// The taps of one AVX2 tile: `rows[ky]` points at the tile's first input column (channel
/// `coff`), columns `cs` floats apart; null rows lie in the padding.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dw_taps_avx2<const K: usize, const S: usize, const T: usize>(rows: &[*const f32; K], cs: usize, a: &DwArgs<K>, ox0: usize, coff: usize) {
    let b = _mm256_loadu_ps(a.bias.add(coff));
    let mut acc = [b; T];
    for (ky, &row) in rows.iter().enumerate() {
        if row.is_null() {
            continue;
        }
        for kx in 0..K {
            let w = _mm256_loadu_ps(a.wts.add((ky * K + kx) * a.c + coff));
            for (t, acc) in acc.iter_mut().enumerate() {
                *acc = _mm256_fmadd_ps(_mm256_loadu_ps(row.add((t * S + kx) * cs)), w, *acc);
            }
        }
    }
    for (t, acc) in acc.iter().enumerate() {
        _mm256_storeu_ps(a.out.add((ox0 + t) * a.c + coff), super::pointwise::act8(a.act, *acc));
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
