//! [`Stem`]: the dense first convolution, reading NCHW and writing NHWC.

#![allow(clippy::needless_range_loop)]

use super::layers::{same_padding, Act};
use super::{act_scalar, avx2, avx512, for_items, to_vec, AlignedBuf, SendConst, SendPtr, LANES};
use candle_core::{Result, Tensor};

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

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
        self.run_with(x, h, w, out, par, super::simd())
    }

    pub(super) fn run_with(&self, x: &[f32], h: usize, w: usize, out: &mut [f32], par: bool, fast: bool) -> (usize, usize) {
        let (oh, ow) = self.out_size(h, w);
        assert!(x.len() >= self.cin * h * w && out.len() >= oh * ow * self.cout, "stem buffers too small");
        let wide = fast && avx512() && self.coutp <= 4 * LANES;
        let narrow = fast && !wide && avx2();
        let rows_per = 4usize;
        let (xp, op) = (SendConst(x.as_ptr()), SendPtr(out.as_mut_ptr()));
        for_items(oh.div_ceil(rows_per), par, |i| {
            let _ = (&xp, &op);
            for oy in i * rows_per..((i + 1) * rows_per).min(oh) {
                // SAFETY: each item writes its own output rows; sizes checked above.
                unsafe {
                    #[cfg(target_arch = "x86_64")]
                    if narrow {
                        self.row_avx2(xp.0, h, w, oy, ow, op.0);
                        continue;
                    }
                    #[cfg(target_arch = "x86_64")]
                    if wide {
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

#[cfg(target_arch = "x86_64")]
impl Stem {
    /// The AVX2 + FMA path: 16 output channels (two 8-lane vectors) of 6 pixels at a time, 12
    /// accumulators, the tap's two weight vectors and the broadcast input in 15 of the 16
    /// registers; the channel halves of a tile run one after the other.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_avx2(&self, x: *const f32, h: usize, w: usize, oy: usize, ow: usize, out: *mut f32) {
        let (k, s, pl) = (self.k, self.stride, same_padding(w, self.k, self.stride).0);
        let mut ox = 0;
        while ox < ow {
            let t = (ow - ox).min(6);
            let inside = ox * s >= pl && (ox + t - 1) * s + k - pl <= w;
            for half in 0..self.coutp / LANES {
                match (t, inside) {
                    (6, true) => self.tile_avx2::<6, false>(x, h, w, oy, ox, half, out),
                    (6, false) => self.tile_avx2::<6, true>(x, h, w, oy, ox, half, out),
                    _ => {
                        for o in ox..ox + t {
                            self.tile_avx2::<1, true>(x, h, w, oy, o, half, out);
                        }
                    }
                }
            }
            ox += t;
        }
    }

    /// Output pixels `ox0..ox0 + T` of row `oy`, channels `16 half..16 half + 16`; `CHECK`: test
    /// every tap column against the image.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_avx2<const T: usize, const CHECK: bool>(&self, x: *const f32, h: usize, w: usize, oy: usize, ox0: usize, half: usize, out: *mut f32) {
        let (k, s, cin, coutp, cout) = (self.k, self.stride, self.cin, self.coutp, self.cout);
        let (pt, _) = same_padding(h, k, s);
        let (pl, _) = same_padding(w, k, s);
        let ow = w.div_ceil(s);
        let c0 = half * LANES;
        let b = [_mm256_loadu_ps(self.bias.as_ptr().add(c0)), _mm256_loadu_ps(self.bias.as_ptr().add(c0 + 8))];
        let mut acc = [b; T];
        for ky in 0..k {
            let iy = (oy * s + ky) as isize - pt as isize;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            for kx in 0..k {
                for ci in 0..cin {
                    let row = x.add((ci * h + iy as usize) * w);
                    let wp = self.w.as_ptr().add(((ky * k + kx) * cin + ci) * coutp + c0);
                    let (w0, w1) = (_mm256_loadu_ps(wp), _mm256_loadu_ps(wp.add(8)));
                    for t in 0..T {
                        let ix = ((ox0 + t) * s + kx) as isize - pl as isize;
                        if CHECK && (ix < 0 || ix >= w as isize) {
                            continue;
                        }
                        let xv = _mm256_set1_ps(*row.offset(ix));
                        acc[t][0] = _mm256_fmadd_ps(xv, w0, acc[t][0]);
                        acc[t][1] = _mm256_fmadd_ps(xv, w1, acc[t][1]);
                    }
                }
            }
        }
        for t in 0..T {
            let dst = out.add((oy * ow + ox0 + t) * cout + c0);
            for v in 0..2 {
                let left = cout.saturating_sub(c0 + v * 8);
                if left == 0 {
                    break;
                }
                let y = super::pointwise::act8(self.act, acc[t][v]);
                if left >= 8 {
                    _mm256_storeu_ps(dst.add(v * 8), y);
                } else {
                    _mm256_maskstore_ps(dst.add(v * 8), super::pointwise::mask8(left), y);
                }
            }
        }
    }
}
