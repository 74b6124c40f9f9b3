//! Building blocks shared by the extractors: BatchNorm folding, TF "SAME" padding, activations,
//! the streaming fully connected layer, and descriptor post-processing. (Lite0's convolutions
//! are in `nhwc`.)

use candle_core::{DType, Result, Tensor};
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module};

    #[test]
    fn same_padding_matches_tf() {
        // TF: out = ceil(n/s), pad_total = max((out-1)*s + k - n, 0), extra pixel at the end.
        assert_eq!(same_padding(224, 3, 2), (0, 1));
        assert_eq!(same_padding(112, 3, 1), (1, 1));
        assert_eq!(same_padding(28, 5, 2), (1, 2));
        assert_eq!(same_padding(7, 5, 1), (2, 2));
        assert_eq!(same_padding(1, 3, 2), (1, 1));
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
