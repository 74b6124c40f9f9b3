//! 3x3 stride-1 "same" (padding 1) convolutions by Winograd F(4x4, 3x3) (Lavin & Gray 2016) on NHWC
//! f32, with bias, activation and an optional 2x2 max pool fused into the output transform.
//!
//! Why: VGG16's 13 convolutions are 99 % of its work. candle 0.11's conv2d copies NCHW->NHWC,
//! re-flattens the kernel and runs a scalar im2col on every call. Here each 4x4 output tile costs
//! 36 multiplies per (cin, cout) pair instead of 144 (4x fewer), the weights are transformed once
//! at load, and the 36 products are 36 independent gemms `(tiles x cin) x (cin x cout)` of the
//! `gemm` crate (AVX-512 kernels) over a block of tiles of the whole batch, so the deep layers
//! (few tiles per image) still get a tall gemm at batch 8. NHWC makes every transform a loop over
//! contiguous channels, which vectorises.
//!
//! Numerics: the transforms scale values by up to 5 (input), 1/24 (weights) and 8 (output), so the
//! rounding error is several times that of a direct convolution; the agreement test against
//! onnxruntime measures it on the full VGG16 (see models/README.md).

use super::{avx512, SendPtr};
use rayon::prelude::*;

use super::layers::Act;
use crate::features::profile;

/// Input transform B^T (6x6) of F(4, 3), interpolation points 0, +-1, +-2, inf.
/// Rows: [4,0,-5,0,1,0], [0,-4,-4,1,1,0], [0,4,-4,-1,1,0], [0,-2,-1,2,1,0], [0,2,-1,-2,1,0], [0,4,0,-5,0,1].
#[inline(always)]
fn bt6(x: [&[f32]; 6], o: [&mut [f32]; 6]) {
    let n = o[0].len();
    let [o0, o1, o2, o3, o4, o5] = o;
    let (o0, o1, o2, o3, o4, o5) = (&mut o0[..n], &mut o1[..n], &mut o2[..n], &mut o3[..n], &mut o4[..n], &mut o5[..n]);
    let (x0, x1, x2, x3, x4, x5) = (&x[0][..n], &x[1][..n], &x[2][..n], &x[3][..n], &x[4][..n], &x[5][..n]);
    for c in 0..n {
        let (a0, a1, a2, a3, a4, a5) = (x0[c], x1[c], x2[c], x3[c], x4[c], x5[c]);
        o0[c] = 4.0 * a0 - 5.0 * a2 + a4;
        o1[c] = -4.0 * (a1 + a2) + a3 + a4;
        o2[c] = 4.0 * (a1 - a2) - a3 + a4;
        o3[c] = 2.0 * (a3 - a1) - a2 + a4;
        o4[c] = 2.0 * (a1 - a3) - a2 + a4;
        o5[c] = 4.0 * a1 - 5.0 * a3 + a5;
    }
}

/// Output transform A^T (4x6): [1,1,1,1,1,0], [0,1,-1,2,-2,0], [0,1,1,4,4,0], [0,1,-1,8,-8,1].
#[inline(always)]
fn at6(x: [&[f32]; 6], o: [&mut [f32]; 4]) {
    let n = o[0].len();
    let [o0, o1, o2, o3] = o;
    let (o0, o1, o2, o3) = (&mut o0[..n], &mut o1[..n], &mut o2[..n], &mut o3[..n]);
    let (x0, x1, x2, x3, x4, x5) = (&x[0][..n], &x[1][..n], &x[2][..n], &x[3][..n], &x[4][..n], &x[5][..n]);
    for c in 0..n {
        let (a0, a1, a2, a3, a4, a5) = (x0[c], x1[c], x2[c], x3[c], x4[c], x5[c]);
        let (p12, m12, p34, m34) = (a1 + a2, a1 - a2, a3 + a4, a3 - a4);
        o0[c] = a0 + p12 + p34;
        o1[c] = m12 + 2.0 * m34;
        o2[c] = p12 + 4.0 * p34;
        o3[c] = m12 + 8.0 * m34 + a5;
    }
}

/// Weight transform G (6x3), in f64 at load time.
const G: [[f64; 3]; 6] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Mutable disjoint rows `idx[r]` (each `len` long) of `buf`.
///
/// SAFETY: the caller guarantees the rows are pairwise disjoint, inside the buffer, and not
/// accessed by anyone else while the slices live.
#[inline(always)]
unsafe fn rows_mut<'a, const R: usize>(base: *mut f32, idx: [usize; R], len: usize) -> [&'a mut [f32]; R] {
    idx.map(|i| std::slice::from_raw_parts_mut(base.add(i * len), len))
}


/// A 3x3, stride-1, padding-1 convolution + bias + activation (+ optional fused 2x2 max pool).
#[derive(Debug, Clone)]
pub struct Conv3x3 {
    /// `(36, cin, cout)`: U = G g G^T per (cin, cout) pair, position-major.
    u: Vec<f32>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    act: Act,
}

/// Image dims `(n, h, w)` of an NHWC buffer.
pub type Dims = (usize, usize, usize);

impl Conv3x3 {
    /// `weight` `(cout, cin, 3, 3)` row-major (PyTorch layout), `bias` `(cout,)`.
    pub fn new(weight: &[f32], bias: &[f32], cin: usize, cout: usize, act: Act) -> Self {
        assert_eq!(weight.len(), cout * cin * 9, "3x3 conv weight size");
        assert_eq!(bias.len(), cout, "3x3 conv bias size");
        let mut u = vec![0f32; 36 * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                let g = &weight[(co * cin + ci) * 9..][..9];
                // t = G g (6x3), then U = t G^T (6x6)
                let mut t = [[0f64; 3]; 6];
                for (i, ti) in t.iter_mut().enumerate() {
                    for (j, tij) in ti.iter_mut().enumerate() {
                        *tij = (0..3).map(|k| G[i][k] * g[k * 3 + j] as f64).sum();
                    }
                }
                for i in 0..6 {
                    for j in 0..6 {
                        let v: f64 = (0..3).map(|k| t[i][k] * G[j][k]).sum();
                        u[((i * 6 + j) * cin + ci) * cout + co] = v as f32;
                    }
                }
            }
        }
        Self { u, bias: bias.to_vec(), cin, cout, act }
    }

    pub fn cin(&self) -> usize {
        self.cin
    }

    pub fn cout(&self) -> usize {
        self.cout
    }

    /// Tiles per gemm block: the 36 transformed input and output rows of a block stay within a
    /// few MB (L2/L3), but never fewer than 128 tiles so the gemms stay tall.
    fn block_tiles(&self, total: usize) -> usize {
        let per_tile = 36 * (self.cin + self.cout) * 4;
        (6usize << 20).div_ceil(per_tile).clamp(128, 2048).min(total)
    }

    /// `x` NHWC `(n, h, w, cin)` -> NHWC `(n, h, w, cout)`, or `(n, h/2, w/2, cout)` with `pool`.
    pub fn forward(&self, x: &[f32], (n, h, w): Dims, pool: bool, name: &str) -> Vec<f32> {
        assert_eq!(x.len(), n * h * w * self.cin, "3x3 conv input size");
        let (cin, cout) = (self.cin, self.cout);
        let (th, tw) = (h.div_ceil(4), w.div_ceil(4));
        let total = n * th * tw;
        let (oh, ow) = if pool { (h / 2, w / 2) } else { (h, w) };
        let mut out = vec![0f32; n * oh * ow * cout];
        let tb = self.block_tiles(total);
        let mut v = vec![0f32; 36 * tb * cin];
        let mut m = vec![0f32; 36 * tb * cout];
        let zeros = vec![0f32; cin];
        let outp = SendPtr(out.as_mut_ptr());
        let tile_pos = |t: usize| (t / (th * tw), (t / tw) % th, t % tw);
        let fast = avx512();
        for t0 in (0..total).step_by(tb) {
            let nb = tb.min(total - t0);
            {
                let _s = profile::span("winograd-in", || name.to_string());
                let vp = SendPtr(v.as_mut_ptr());
                (0..nb).into_par_iter().with_min_len(8).for_each_init(
                    || vec![0f32; 36 * cin],
                    |tmp, i| {
                        let (b, ty, tx) = tile_pos(t0 + i);
                        let vp = vp;
                        // SAFETY: tile i writes only rows (pos * tb + i) of v, no other worker does.
                        unsafe {
                            if fast {
                                input_tile_avx512(x, (h, w, cin), (b, ty, tx), &zeros, tmp, vp.0, tb, i)
                            } else {
                                input_tile(x, (h, w, cin), (b, ty, tx), &zeros, tmp, vp.0, tb, i)
                            }
                        }
                    },
                );
            }
            {
                let _s = profile::span("gemm", || name.to_string());
                let (vp, mp) = (SendPtr(v.as_mut_ptr()), SendPtr(m.as_mut_ptr()));
                let u = &self.u;
                (0..36usize).into_par_iter().for_each(|pos| {
                    let (vp, mp) = (vp, mp);
                    // SAFETY: position `pos` reads its own nb x cin block of v and cin x cout
                    // block of u and writes its own nb x cout block of m (row-major, dense).
                    unsafe {
                        gemm::gemm(
                            nb, cout, cin,
                            mp.0.add(pos * tb * cout), 1, cout as isize, false,
                            vp.0.add(pos * tb * cin) as *const f32, 1, cin as isize,
                            u.as_ptr().add(pos * cin * cout), 1, cout as isize,
                            0.0f32, 1.0f32, false, false, false, gemm::Parallelism::None,
                        );
                    }
                });
            }
            {
                let _s = profile::span("winograd-out", || name.to_string());
                let m = &m;
                (0..nb).into_par_iter().with_min_len(8).for_each_init(
                    || vec![0f32; 40 * cout],
                    |tmp, i| {
                        let (b, ty, tx) = tile_pos(t0 + i);
                        let op = outp;
                        // SAFETY: each tile writes only its own output pixels (4x4 or the 2x2 pooled).
                        unsafe {
                            if fast {
                                self.output_tile_avx512(m, tb, i, tmp, op.0, (h, w), (oh, ow), (b, ty, tx), pool)
                            } else {
                                self.output_tile(m, tb, i, tmp, op.0, (h, w), (oh, ow), (b, ty, tx), pool)
                            }
                        }
                    },
                );
            }
        }
        out
    }

    #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn output_tile_avx512(
        &self, m: &[f32], tb: usize, i: usize, tmp: &mut [f32], out: *mut f32,
        hw: (usize, usize), ohw: (usize, usize), tile: (usize, usize, usize), pool: bool,
    ) {
        self.output_tile(m, tb, i, tmp, out, hw, ohw, tile, pool)
    }

    /// Output transform of tile `i` of the block: Y = A^T M A (4x4 x cout), + bias, activation,
    /// optionally 2x2 max pool, written to the output pixels inside the image.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn output_tile(
        &self, m: &[f32], tb: usize, i: usize, tmp: &mut [f32], out: *mut f32,
        (h, w): (usize, usize), (oh, ow): (usize, usize), (b, ty, tx): (usize, usize, usize), pool: bool,
    ) {
        let c = self.cout;
        let row = |pos: usize| &m[(pos * tb + i) * c..][..c];
        // s[j][r] = sum_k A^T[r][k] M[k][j]: 24 rows, laid out j-major (j*4 + r).
        let (s, y) = tmp.split_at_mut(24 * c);
        for j in 0..6 {
            let x = [row(j), row(6 + j), row(12 + j), row(18 + j), row(24 + j), row(30 + j)];
            let o = rows_mut(s.as_mut_ptr(), [j * 4, j * 4 + 1, j * 4 + 2, j * 4 + 3], c);
            at6(x, o);
        }
        // y[r][q] = sum_k s[k][r] A^T[q][k]: 16 rows (r*4 + q).
        for r in 0..4 {
            let sr = |k: usize| std::slice::from_raw_parts(s.as_ptr().add((k * 4 + r) * c), c);
            let x = [sr(0), sr(1), sr(2), sr(3), sr(4), sr(5)];
            let o = rows_mut(y.as_mut_ptr(), [r * 4, r * 4 + 1, r * 4 + 2, r * 4 + 3], c);
            at6(x, o);
        }
        let bias = &self.bias[..c];
        let y = &mut y[..16 * c];
        for px in y.chunks_exact_mut(c) {
            px.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
            self.act.apply_slice(px);
        }
        if pool {
            for p in 0..2 {
                let oy = 2 * ty + p;
                if oy >= oh {
                    continue;
                }
                for q in 0..2 {
                    let ox = 2 * tx + q;
                    if ox >= ow {
                        continue;
                    }
                    let dst = std::slice::from_raw_parts_mut(out.add(((b * oh + oy) * ow + ox) * c), c);
                    let r0 = (2 * p) * 4 + 2 * q;
                    let (a, bb, cc, d) = (&y[r0 * c..][..c], &y[(r0 + 1) * c..][..c], &y[(r0 + 4) * c..][..c], &y[(r0 + 5) * c..][..c]);
                    for k in 0..c {
                        dst[k] = a[k].max(bb[k]).max(cc[k].max(d[k]));
                    }
                }
            }
        } else {
            for r in 0..4 {
                let yy = 4 * ty + r;
                if yy >= h {
                    break;
                }
                for q in 0..4 {
                    let xx = 4 * tx + q;
                    if xx >= w {
                        break;
                    }
                    let dst = std::slice::from_raw_parts_mut(out.add(((b * h + yy) * w + xx) * c), c);
                    dst.copy_from_slice(&y[(r * 4 + q) * c..][..c]);
                }
            }
        }
    }
}


#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn input_tile_avx512(
    x: &[f32], hwc: (usize, usize, usize), tile: (usize, usize, usize), zeros: &[f32], tmp: &mut [f32],
    v: *mut f32, tb: usize, i: usize,
) {
    input_tile(x, hwc, tile, zeros, tmp, v, tb, i)
}

/// Input transform of one 6x6 patch (rows 4ty-1.., cols 4tx-1.., zero outside): V = B^T d B,
/// written to rows `pos * tb + i` of `v` (`cin` each).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn input_tile(
    x: &[f32], (h, w, c): (usize, usize, usize), (b, ty, tx): (usize, usize, usize), zeros: &[f32],
    tmp: &mut [f32], v: *mut f32, tb: usize, i: usize,
) {
    let y0 = (4 * ty) as isize - 1;
    let x0 = (4 * tx) as isize - 1;
    let px = |r: usize, q: usize| -> &[f32] {
        let (yy, xx) = (y0 + r as isize, x0 + q as isize);
        if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
            zeros
        } else {
            &x[((b * h + yy as usize) * w + xx as usize) * c..][..c]
        }
    };
    // t[j][r] = sum_k B^T[r][k] d[k][j]: 36 rows, j-major (j*6 + r).
    for j in 0..6 {
        let d = [px(0, j), px(1, j), px(2, j), px(3, j), px(4, j), px(5, j)];
        let o = rows_mut(tmp.as_mut_ptr(), [j * 6, j * 6 + 1, j * 6 + 2, j * 6 + 3, j * 6 + 4, j * 6 + 5], c);
        bt6(d, o);
    }
    // V[r][q] = sum_k t[k][r] B^T[q][k]
    for r in 0..6 {
        let t = |k: usize| std::slice::from_raw_parts(tmp.as_ptr().add((k * 6 + r) * c), c);
        let d = [t(0), t(1), t(2), t(3), t(4), t(5)];
        let rows = [0, 1, 2, 3, 4, 5].map(|q| (r * 6 + q) * tb + i);
        let o = rows_mut(v, rows, c);
        bt6(d, o);
    }
}

/// NCHW -> NHWC.
pub fn nchw_to_nhwc(x: &[f32], (_n, c, h, w): (usize, usize, usize, usize)) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(h * w * c).enumerate().for_each(|(b, o)| {
        let src = &x[b * c * h * w..][..c * h * w];
        for ch in 0..c {
            for p in 0..h * w {
                o[p * c + ch] = src[ch * h * w + p];
            }
        }
    });
    out
}

/// NHWC -> NCHW.
pub fn nhwc_to_nchw(x: &[f32], (_n, h, w, c): (usize, usize, usize, usize)) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(h * w * c).enumerate().for_each(|(b, o)| {
        let src = &x[b * c * h * w..][..c * h * w];
        for p in 0..h * w {
            for ch in 0..c {
                o[ch * h * w + p] = src[p * c + ch];
            }
        }
    });
    out
}

/// 2x2 stride-2 max pool on NHWC (floor, as candle's `max_pool2d(2)`).
pub fn max_pool2_nhwc(x: &[f32], (n, h, w): Dims, c: usize) -> Vec<f32> {
    let (oh, ow) = (h / 2, w / 2);
    let mut out = vec![0f32; n * oh * ow * c];
    out.par_chunks_mut(ow * c).enumerate().for_each(|(r, o)| {
        let (b, oy) = (r / oh, r % oh);
        for ox in 0..ow {
            let at = |dy: usize, dx: usize| &x[((b * h + 2 * oy + dy) * w + 2 * ox + dx) * c..][..c];
            let (p, q, s, t) = (at(0, 0), at(0, 1), at(1, 0), at(1, 1));
            for k in 0..c {
                o[ox * c + k] = p[k].max(q[k]).max(s[k].max(t[k]));
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    /// Winograd F(4,3) equals candle's direct conv2d (padding 1) + bias + ReLU (+ max pool), NCHW in
    /// and out, on odd/even/partial-tile sizes.
    #[test]
    fn winograd_matches_direct_conv() {
        let dev = Device::Cpu;
        for &(n, cin, cout, h, w, pool) in
            &[(1, 3, 8, 9, 7, false), (2, 5, 6, 8, 8, true), (1, 4, 4, 14, 14, true), (2, 16, 20, 6, 11, false), (1, 3, 5, 1, 2, false)]
        {
            let x = Tensor::randn(0f32, 1., (n, cin, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (cout, cin, 3, 3), &dev).unwrap();
            let b = Tensor::randn(0f32, 1., cout, &dev).unwrap();
            let conv = Conv3x3::new(
                &wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                &b.to_vec1::<f32>().unwrap(),
                cin,
                cout,
                Act::Relu,
            );
            let xv = nchw_to_nhwc(&x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), (n, cin, h, w));
            let y = conv.forward(&xv, (n, h, w), pool, "test");
            let (oh, ow) = if pool { (h / 2, w / 2) } else { (h, w) };
            let got = nhwc_to_nchw(&y, (n, oh, ow, cout));
            let mut want = x.conv2d(&wt, 1, 1, 1, 1).unwrap().broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap()).unwrap().relu().unwrap();
            if pool {
                want = want.max_pool2d(2).unwrap();
            }
            let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(got.len(), want.len());
            let scale = want.iter().fold(0f32, |a, v| a.max(v.abs()));
            let diff = got.iter().zip(&want).fold(0f32, |a, (g, v)| a.max((g - v).abs()));
            assert!(diff <= 1e-5 * scale.max(1.0), "{n}x{cin}->{cout} {h}x{w} pool {pool}: diff {diff} (scale {scale})");
        }
    }

    #[test]
    fn layout_round_trip_and_pool() {
        let x: Vec<f32> = (0..2 * 3 * 4 * 5).map(|v| v as f32).collect();
        let y = nchw_to_nhwc(&x, (2, 3, 4, 5));
        assert_eq!(y[1], x[20]); // pixel (0,0), channel 1
        assert_eq!(nhwc_to_nchw(&y, (2, 4, 5, 3)), x);
        let p = max_pool2_nhwc(&y, (2, 4, 5), 3);
        // image 0, channel 0, pool window rows 0-1, cols 0-1: max is x[0][0][1][1] = 6.
        assert_eq!(p.len(), 2 * 2 * 2 * 3);
        assert_eq!(p[0], 6.0);
    }
}
