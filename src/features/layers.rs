//! Building blocks shared by the extractors: BatchNorm folding, TF "SAME" padding, a direct
//! depthwise convolution (candle 0.11 would split `groups = C` into C separate convs), pointwise
//! convolutions as one matmul, and descriptor post-processing.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Module, Result, Shape, Tensor, D};
use candle_nn::VarBuilder;
use rayon::prelude::*;

/// Fold an inference-mode BatchNorm (`{prefix}.weight/bias/running_mean/running_var`) into the
/// preceding bias-free convolution: returns `(w * s, beta - mean * s)` with `s = gamma / sqrt(var + eps)`,
/// `w` of shape `(cout, ...)`. Done once at load, so the forward pass has no BatchNorm at all.
pub fn fold_bn(w: &Tensor, bn: VarBuilder, eps: f64) -> Result<(Tensor, Tensor)> {
    let c = w.dim(0)?;
    let gamma = bn.get(c, "weight")?;
    let beta = bn.get(c, "bias")?;
    let mean = bn.get(c, "running_mean")?;
    let var = bn.get(c, "running_var")?;
    let scale = (gamma / (var + eps)?.sqrt()?)?;
    let mut bshape = vec![c];
    bshape.extend(std::iter::repeat_n(1, w.rank() - 1));
    let w = w.broadcast_mul(&scale.reshape(bshape)?)?;
    let b = (beta - (mean * &scale)?)?;
    Ok((w, b))
}

/// TF/Keras "SAME" padding for one spatial dimension: output `ceil(n / stride)`, the extra pixel
/// (when the total is odd) goes at the end. Returns `(before, after)`.
pub fn same_padding(n: usize, k: usize, stride: usize) -> (usize, usize) {
    let out = n.div_ceil(stride);
    let total = ((out - 1) * stride + k).saturating_sub(n);
    (total / 2, total - total / 2)
}

/// Activation fused into a convolution's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    None,
    Relu,
    Relu6,
}

impl Act {
    /// In place over a slice; the match is outside the loop so each arm vectorises (max/min).
    #[inline(always)]
    pub(crate) fn apply_slice(self, d: &mut [f32]) {
        match self {
            Act::None => {}
            Act::Relu => d.iter_mut().for_each(|v| *v = v.max(0.0)),
            // max/min rather than clamp: same result on finite values, and it vectorises.
            #[allow(clippy::manual_clamp)]
            Act::Relu6 => d.iter_mut().for_each(|v| *v = v.max(0.0).min(6.0)),
        }
    }
}

/// Depthwise k x k convolution with TF "SAME" padding, a per-channel bias and a fused activation,
/// on NCHW f32. One output plane per (image, channel), planes in parallel; within a plane each
/// kernel tap adds `w * input_row[shifted]` to a whole output row, so the inner loop is a
/// contiguous axpy for stride 1. Summation order differs from a framework's, results agree to
/// float rounding.
#[derive(Debug, Clone)]
pub struct DepthwiseConv {
    /// `(c, k, k)` row-major, BatchNorm already folded in.
    weight: Vec<f32>,
    bias: Vec<f32>,
    channels: usize,
    k: usize,
    stride: usize,
    act: Act,
}

impl DepthwiseConv {
    /// `weight` of shape `(c, 1, k, k)` (PyTorch depthwise layout), `bias` of shape `(c,)`.
    pub fn new(weight: &Tensor, bias: &Tensor, stride: usize, act: Act) -> Result<Self> {
        let (c, one, k, k2) = weight.dims4()?;
        if one != 1 || k != k2 {
            candle_core::bail!("depthwise weight must be (c, 1, k, k), got {:?}", weight.dims());
        }
        Ok(Self {
            weight: weight.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?,
            bias: bias.to_dtype(DType::F32)?.to_vec1()?,
            channels: c,
            k,
            stride,
            act,
        })
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn stride(&self) -> usize {
        self.stride
    }

    /// One channel plane: `src` is `h x w`, `dst` is `oh x ow`.
    fn plane(&self, c: usize, src: &[f32], (h, w): (usize, usize), dst: &mut [f32], (oh, ow): (usize, usize)) {
        let (k, s) = (self.k, self.stride);
        let (pt, _) = same_padding(h, k, s);
        let (pl, _) = same_padding(w, k, s);
        let wk = &self.weight[c * k * k..(c + 1) * k * k];
        dst.fill(self.bias[c]);
        for oy in 0..oh {
            let out = &mut dst[oy * ow..(oy + 1) * ow];
            for ky in 0..k {
                let iy = (oy * s + ky) as isize - pt as isize;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                let row = &src[iy as usize * w..(iy as usize + 1) * w];
                for kx in 0..k {
                    let wv = wk[ky * k + kx];
                    // Output columns whose input column ox*s + kx - pl lies inside the row.
                    let lo = pl.saturating_sub(kx).div_ceil(s);
                    let hi_excl = if w + pl > kx { (w + pl - kx - 1) / s + 1 } else { 0 };
                    let hi_excl = hi_excl.min(ow);
                    if lo >= hi_excl {
                        continue;
                    }
                    let start = lo * s + kx - pl;
                    if s == 1 {
                        let n = hi_excl - lo;
                        for (o, i) in out[lo..hi_excl].iter_mut().zip(&row[start..start + n]) {
                            *o += wv * i;
                        }
                    } else {
                        for (j, o) in out[lo..hi_excl].iter_mut().enumerate() {
                            *o += wv * row[start + j * s];
                        }
                    }
                }
            }
        }
        self.act.apply_slice(dst);
    }
}

impl CustomOp1 for DepthwiseConv {
    fn name(&self) -> &'static str {
        "depthwise-conv-same"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = layout.shape().dims4()?;
        if c != self.channels {
            candle_core::bail!("depthwise conv: input has {c} channels, weights {}", self.channels);
        }
        let src = match storage {
            CpuStorage::F32(v) => v.as_slice(),
            _ => candle_core::bail!("depthwise conv: f32 input expected"),
        };
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("depthwise conv: contiguous input expected".into()))?;
        let src = &src[start..end];
        let (oh, ow) = (h.div_ceil(self.stride), w.div_ceil(self.stride));
        let mut dst = vec![0f32; n * c * oh * ow];
        dst.par_chunks_mut(oh * ow).enumerate().for_each(|(p, out)| {
            let plane = &src[p * h * w..(p + 1) * h * w];
            self.plane(p % c, plane, (h, w), out, (oh, ow));
        });
        Ok((CpuStorage::F32(dst), Shape::from((n, c, oh, ow))))
    }
}

impl Module for DepthwiseConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }
}

/// `act(x + bias[c])` over `(n, c, ...)` in one pass: candle's broadcast add plus clamp would be
/// three passes through strided (slow) broadcasting paths on the largest tensors of the network.
#[derive(Debug, Clone)]
pub struct BiasAct {
    bias: Vec<f32>,
    act: Act,
}

impl BiasAct {
    pub fn new(bias: &Tensor, act: Act) -> Result<Self> {
        Ok(Self { bias: bias.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?, act })
    }
}

impl CustomOp1 for BiasAct {
    fn name(&self) -> &'static str {
        "bias-act"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = layout.shape().dims();
        if dims.len() < 2 || dims[1] != self.bias.len() {
            candle_core::bail!("bias-act: input {dims:?}, bias of {}", self.bias.len());
        }
        let src = match storage {
            CpuStorage::F32(v) => v.as_slice(),
            _ => candle_core::bail!("bias-act: f32 input expected"),
        };
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("bias-act: contiguous input expected".into()))?;
        let src = &src[start..end];
        let c = self.bias.len();
        let plane = dims[2..].iter().product::<usize>().max(1);
        let mut dst = vec![0f32; src.len()];
        dst.par_chunks_mut(plane).zip(src.par_chunks(plane)).enumerate().for_each(|(p, (o, i))| {
            let b = self.bias[p % c];
            o.iter_mut().zip(i).for_each(|(o, i)| *o = i + b);
            self.act.apply_slice(o);
        });
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }
}

impl Module for BiasAct {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }
}

/// 1x1 convolution: per image one gemm `(cout, cin) x (cin, h*w)` accumulating into an output
/// pre-filled with the bias, then the activation in place. (candle's batched matmul with a
/// broadcast weight plus a broadcast bias add cost several times the gemm itself here.)
#[derive(Debug, Clone)]
pub struct PointwiseConv {
    /// `(cout, cin)` row-major
    weight: Vec<f32>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    act: Act,
}

impl PointwiseConv {
    /// `weight` of shape `(cout, cin, 1, 1)` or `(cout, cin)`; `bias` `(cout,)`.
    pub fn new(weight: &Tensor, bias: &Tensor, act: Act) -> Result<Self> {
        let (cout, cin) = (weight.dim(0)?, weight.elem_count() / weight.dim(0)?);
        Ok(Self {
            weight: weight.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?,
            bias: bias.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?,
            cin,
            cout,
            act,
        })
    }
}

impl CustomOp1 for PointwiseConv {
    fn name(&self) -> &'static str {
        "pointwise-conv"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = layout.shape().dims4()?;
        if c != self.cin {
            candle_core::bail!("pointwise conv: input has {c} channels, weights {}", self.cin);
        }
        let src = match storage {
            CpuStorage::F32(v) => v.as_slice(),
            _ => candle_core::bail!("pointwise conv: f32 input expected"),
        };
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("pointwise conv: contiguous input expected".into()))?;
        let src = &src[start..end];
        let hw = h * w;
        let mut dst = vec![0f32; n * self.cout * hw];
        let threads = rayon::current_num_threads();
        let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
        for (i, out) in dst.chunks_mut(self.cout * hw).enumerate() {
            for (row, b) in out.chunks_mut(hw).zip(&self.bias) {
                row.fill(*b);
            }
            let x = &src[i * c * hw..(i + 1) * c * hw];
            // SAFETY: `out` is cout x hw row-major (row stride hw), `weight` cout x cin (row
            // stride cin), `x` cin x hw (row stride hw); all three slices have exactly these sizes.
            unsafe {
                gemm::gemm(
                    self.cout, hw, self.cin,
                    out.as_mut_ptr(), 1, hw as isize, true,
                    self.weight.as_ptr(), 1, self.cin as isize,
                    x.as_ptr(), 1, hw as isize,
                    1.0f32, 1.0f32, false, false, false, par,
                );
            }
        }
        if self.act != Act::None {
            dst.par_chunks_mut(hw.max(1)).for_each(|p| self.act.apply_slice(p));
        }
        Ok((CpuStorage::F32(dst), Shape::from((n, self.cout, h, w))))
    }
}

impl Module for PointwiseConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }
}

/// A fully connected layer `act(x W^T + b)` for the few-rows case (VGG16's fc6/fc7: a batch of
/// <= 8 rows against a 4096 x 25088 weight). That product is bound by reading the weight once
/// (411 MB for fc6), so the kernel streams each weight row exactly once through 16-lane FMA
/// accumulators for up to 4 input rows at a time (the input rows stay in L2); output rows are
/// spread over the pool. candle's `Linear` (gemm with m = batch) measured 5-10x slower here.
#[derive(Debug, Clone)]
pub struct Dense {
    /// `(dout, din)` row-major (PyTorch layout).
    weight: Vec<f32>,
    bias: Vec<f32>,
    din: usize,
    dout: usize,
    act: Act,
}

impl Dense {
    /// `weight` `(dout, din)`, `bias` `(dout,)`.
    pub fn new(weight: &Tensor, bias: &Tensor, act: Act) -> Result<Self> {
        let (dout, din) = weight.dims2()?;
        Ok(Self {
            weight: weight.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?,
            bias: bias.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?,
            din,
            dout,
            act,
        })
    }

    pub fn dout(&self) -> usize {
        self.dout
    }

    /// `x` `(n, din)` row-major -> `(n, dout)`.
    pub fn forward_rows(&self, x: &[f32], n: usize) -> Vec<f32> {
        assert_eq!(x.len(), n * self.din, "dense input size");
        let (din, dout) = (self.din, self.dout);
        // Transposed result (dout, n): each task owns a run of output features.
        let mut out_t = vec![0f32; dout * n];
        let fast = cfg!(target_arch = "x86_64") && std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma");
        out_t.par_chunks_mut(16 * n.max(1)).enumerate().for_each(|(blk, o)| {
            for (jj, oj) in o.chunks_mut(n.max(1)).enumerate() {
                let j = blk * 16 + jj;
                let w = &self.weight[j * din..][..din];
                if fast {
                    // SAFETY: the features were detected above.
                    unsafe { dot_rows_avx512(w, x, din, oj) }
                } else {
                    dot_rows(w, x, din, oj)
                }
                oj.iter_mut().for_each(|v| *v += self.bias[j]);
            }
        });
        let mut out = vec![0f32; n * dout];
        for i in 0..n {
            for j in 0..dout {
                out[i * dout + j] = out_t[j * n + i];
            }
        }
        self.act.apply_slice(&mut out);
        out
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn dot_rows_avx512(w: &[f32], x: &[f32], din: usize, out: &mut [f32]) {
    dot_rows(w, x, din, out)
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn dot_rows_avx512(w: &[f32], x: &[f32], din: usize, out: &mut [f32]) {
    dot_rows(w, x, din, out)
}

/// `out[i] = w . x[i]` for every row `i` of `x` (`din` each), four rows per sweep over `w`.
#[inline(always)]
fn dot_rows(w: &[f32], x: &[f32], din: usize, out: &mut [f32]) {
    const L: usize = 16;
    let main = din / L * L;
    for (g, og) in out.chunks_mut(4).enumerate() {
        let rows = og.len();
        let xr: [&[f32]; 4] = std::array::from_fn(|r| if r < rows { &x[(g * 4 + r) * din..][..din] } else { &w[..din] });
        let mut acc = [[0f32; L]; 4];
        for k in (0..main).step_by(L) {
            let wk = &w[k..k + L];
            for r in 0..4 {
                let xk = &xr[r][k..k + L];
                for l in 0..L {
                    acc[r][l] = wk[l].mul_add(xk[l], acc[r][l]);
                }
            }
        }
        for (r, o) in og.iter_mut().enumerate() {
            let tail: f32 = (main..din).map(|k| w[k] * xr[r][k]).sum();
            *o = acc[r].iter().sum::<f32>() + tail;
        }
    }
}

/// A dense k x k convolution with TF "SAME" padding (asymmetric when needed), bias and activation.
#[derive(Debug, Clone)]
pub struct SameConv {
    weight: Tensor,
    bias_act: BiasAct,
    stride: usize,
}

impl SameConv {
    pub fn new(weight: Tensor, bias: &Tensor, stride: usize, act: Act) -> Result<Self> {
        Ok(Self { weight, bias_act: BiasAct::new(bias, act)?, stride })
    }
}

impl Module for SameConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let k = self.weight.dim(2)?;
        let (pt, pb) = same_padding(h, k, self.stride);
        let (pl, pr) = same_padding(w, k, self.stride);
        let x = x.pad_with_zeros(2, pt, pb)?.pad_with_zeros(3, pl, pr)?;
        self.bias_act.forward(&x.conv2d(&self.weight, 0, self.stride, 1, 1)?)
    }
}

/// Rows of a `(n, d)` tensor as L2-normalised vectors (a zero row stays zero rather than NaN).
pub fn l2_rows(x: &Tensor) -> Result<Vec<Vec<f32>>> {
    let rows: Vec<Vec<f32>> = x.to_dtype(DType::F32)?.to_vec2()?;
    Ok(rows.into_iter().map(l2_normalise).collect())
}

pub fn l2_normalise(mut v: Vec<f32>) -> Vec<f32> {
    let norm = v.iter().map(|x| (*x as f64) * (*x as f64)).sum::<f64>().sqrt();
    if norm > 0.0 {
        let inv = (1.0 / norm) as f32;
        v.iter_mut().for_each(|x| *x *= inv);
    }
    v
}

/// Global average pool over the spatial dims: `(n, c, h, w) -> (n, c)`.
pub fn global_avg_pool(x: &Tensor) -> Result<Tensor> {
    x.flatten_from(2)?.mean(D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn same_padding_matches_tf() {
        // TF: out = ceil(n/s), pad_total = max((out-1)*s + k - n, 0), extra pixel at the end.
        assert_eq!(same_padding(224, 3, 2), (0, 1));
        assert_eq!(same_padding(112, 3, 1), (1, 1));
        assert_eq!(same_padding(28, 5, 2), (1, 2));
        assert_eq!(same_padding(7, 5, 1), (2, 2));
        assert_eq!(same_padding(1, 3, 2), (1, 1));
    }

    /// The direct depthwise kernel equals candle's grouped conv2d on the explicitly padded input,
    /// for both strides and odd/even sizes.
    #[test]
    fn depthwise_matches_grouped_conv() {
        let dev = Device::Cpu;
        for &(k, s, h, w) in &[(3, 1, 7, 9), (3, 2, 8, 8), (5, 2, 9, 6), (5, 1, 4, 5), (3, 2, 1, 1)] {
            let c = 4;
            let x = Tensor::randn(0f32, 1., (2, c, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (c, 1, k, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1., c, &dev).unwrap();
            let op = DepthwiseConv::new(&wt, &b, s, Act::None).unwrap();
            let got = op.forward(&x).unwrap();
            let (pt, pb) = same_padding(h, k, s);
            let (pl, pr) = same_padding(w, k, s);
            let xp = x.pad_with_zeros(2, pt, pb).unwrap().pad_with_zeros(3, pl, pr).unwrap();
            let want = xp
                .conv2d(&wt, 0, s, 1, c)
                .unwrap()
                .broadcast_add(&b.reshape((1, c, 1, 1)).unwrap())
                .unwrap();
            assert_eq!(got.dims(), want.dims(), "k{k} s{s} {h}x{w}");
            let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "k{k} s{s} {h}x{w}: max diff {diff}");
        }
    }

    #[test]
    fn pointwise_matches_conv2d() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (3, 5, 4, 6), &dev).unwrap();
        let wt = Tensor::randn(0f32, 1., (7, 5, 1, 1), &dev).unwrap();
        let b = Tensor::randn(0f32, 1., 7, &dev).unwrap();
        let got = PointwiseConv::new(&wt, &b, Act::Relu6).unwrap().forward(&x).unwrap();
        let want = x
            .conv2d(&wt, 0, 1, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 7, 1, 1)).unwrap())
            .unwrap()
            .clamp(0f32, 6f32)
            .unwrap();
        let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "max diff {diff}");
    }

    #[test]
    fn dense_matches_linear() {
        let dev = Device::Cpu;
        // din not a multiple of 16, n not a multiple of 4, dout not a multiple of 16.
        for n in [1usize, 3, 8] {
            let x = Tensor::randn(0f32, 1., (n, 100), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (37, 100), &dev).unwrap();
            let b = Tensor::randn(0f32, 1., 37, &dev).unwrap();
            let d = Dense::new(&wt, &b, Act::Relu).unwrap();
            let got = d.forward_rows(&x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), n);
            let want: Vec<f32> = candle_nn::Linear::new(wt, Some(b)).forward(&x).unwrap().relu().unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let diff = got.iter().zip(&want).fold(0f32, |a, (g, w)| a.max((g - w).abs()));
            assert!(diff < 1e-4, "n {n}: max diff {diff}");
        }
    }

    #[test]
    fn l2_normalise_unit_and_zero() {
        let v = l2_normalise(vec![3.0, 4.0]);
        assert!((v[0] - 0.6).abs() < 1e-7 && (v[1] - 0.8).abs() < 1e-7);
        assert_eq!(l2_normalise(vec![0.0, 0.0]), vec![0.0, 0.0]);
    }
}
