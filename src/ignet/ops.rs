//! Fused CPU ops for IG-Net's transformer, each with its backward pass: layer norm, softmax over
//! the last dim and GELU (tanh form).
//!
//! Why not candle-nn's: `candle_nn::ops::layer_norm` (what `candle_nn::LayerNorm::forward` runs
//! on contiguous input) and `candle_nn::ops::softmax_last_dim` are applied with
//! `apply_op*_no_bwd`: they silently cut the gradient. With them every parameter below the
//! decoders' input (the final LayerNorm) got no gradient and Adam skipped it, so only the six
//! two-layer heads were trained, on the features of a frozen random transformer. The composed
//! candle alternatives work but are ~10-25 small allocating ops each; candle's GELU spends most
//! of the training step in libm `tanhf`. These ops run in one pass each way over contiguous f32.
//!
//! Numerics: f32 storage, f64 row statistics in layer norm; tanh from a rational approximation
//! (max abs error < 1e-6 against f64 tanh, tested), so outputs match candle's ops to float
//! tolerance, not bit for bit.

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    use candle_core::backend::BackendStorage;
    let CpuStorage::F32(v) = s else { bail!("{op}: f32 tensors only, got {:?}", s.dtype()) };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{op}: contiguous input expected (shape {:?}, stride {:?})", l.shape(), l.stride()),
    }
}

/// The shared body of the element-wise backward ops: two contiguous f32 operands of one length
/// (`what` names the first, e.g. "inputs"), `f` writing the gradient into a fresh buffer of the
/// first operand's shape.
fn binary_f32(
    op: &str,
    what: &str,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    f: impl FnOnce(&[f32], &[f32], &mut [f32]),
) -> Result<(CpuStorage, Shape)> {
    let (a, g) = (f32_slice(s1, l1, op)?, f32_slice(s2, l2, op)?);
    if a.len() != g.len() {
        bail!("{op}: {} {what}, {} gradients", a.len(), g.len());
    }
    let mut out = vec![0f32; a.len()];
    f(a, g, &mut out);
    Ok((CpuStorage::F32(out), l1.shape().clone()))
}

/// Make glibc keep freed blocks for reuse instead of returning them to the kernel. A training step
/// allocates and frees ~100 MB of gradient and activation buffers; above glibc's mmap threshold
/// each one was a fresh mmap, so every step paid page faults and kernel page zeroing (~10 % of
/// the step in the profile). Process-wide and idempotent; a no-op off glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; both take a byte count.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 512 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

// ---------------------------------------------------------------------------------------------
// tanh and GELU

/// tanh(x) by a 13/6 rational approximation on [-7.9053, 7.9053] (outside it tanh(x) rounds to
/// +-1 in f32). Coefficients as in Eigen's `generic_fast_tanh_float`. Branch-free so the loops
/// that call it vectorise.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_7e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = ((((((A13 * x2 + A11) * x2 + A9) * x2 + A7) * x2 + A5) * x2 + A3) * x2 + A1) * x;
    let q = ((B6 * x2 + B4) * x2 + B2) * x2 + B0;
    p / q
}

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// GELU, tanh form: 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))) (what candle's `gelu` computes).
#[inline(always)]
pub fn gelu_f32(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh_f32(SQRT_2_OVER_PI * (x + GELU_C * x * x * x)))
}

/// d gelu / dx of the tanh form.
#[inline(always)]
pub fn gelu_grad_f32(x: f32) -> f32 {
    let t = tanh_f32(SQRT_2_OVER_PI * (x + GELU_C * x * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * x * x)
}

/// Run `body` compiled for AVX2 + FMA when the CPU has them (the crate is built for baseline
/// x86-64, i.e. SSE2); the arithmetic is the same either way (no fused multiply-adds are
/// introduced: Rust never contracts `a * b + c`).
macro_rules! dispatch_avx2 {
    ($vis:vis $name:ident ( $($arg:ident : $ty:ty),* ) $body:block) => {
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { imp($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the features were detected at run time.
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

dispatch_avx2!(pub(crate) gelu_slice(x: &[f32], y: &mut [f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y = gelu_f32(x);
    }
});

dispatch_avx2!(pub(crate) gelu_bwd_slice(x: &[f32], g: &[f32], dx: &mut [f32]) {
    for ((d, &x), &g) in dx.iter_mut().zip(x).zip(g) {
        *d = g * gelu_grad_f32(x);
    }
});

/// Constants of one Adam step, f32 as candle's `affine` casts them (`T::from_f64`).
#[derive(Clone, Copy)]
pub(crate) struct AdamConsts {
    pub beta1: f32,
    pub one_minus_beta1: f32,
    pub beta2: f32,
    pub one_minus_beta2: f32,
    pub scale_m: f32,
    pub scale_v: f32,
    pub eps: f32,
    pub lr: f32,
}

// Exactly candle's AdamW::step with weight_decay 0, element-wise: every `x * c` of a tensor by a
// scalar is candle's affine `x * c + 0`, `x + eps` is `x * 1 + eps`. Written over zipped slices
// (no bounds checks) so that it vectorises; sqrt and division are correctly rounded in SIMD too,
// so the result is bit-identical to the scalar form.
dispatch_avx2!(adam_slice(theta: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamConsts) {
    for (((th, &gi), mi), vi) in theta.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let next_m = (*mi * c.beta1 + 0.0) + (gi * c.one_minus_beta1 + 0.0);
        let next_v = (*vi * c.beta2 + 0.0) + ((gi * gi) * c.one_minus_beta2 + 0.0);
        let m_hat = next_m * c.scale_m + 0.0;
        let v_hat = next_v * c.scale_v + 0.0;
        let next_theta = *th * 1.0 + 0.0;
        let adjusted = m_hat / (v_hat.sqrt() * 1.0 + c.eps);
        *th = next_theta - (adjusted * c.lr + 0.0);
        *mi = next_m;
        *vi = next_v;
    }
});

impl AdamConsts {
    /// The constants of update number `step_t` (1-based): candle's AdamW bias corrections in
    /// f64, then everything cast to f32 as its `affine` does.
    pub(crate) fn at_step(lr: f64, beta1: f64, beta2: f64, eps: f64, step_t: i32) -> Self {
        let scale_m = 1f64 / (1f64 - beta1.powi(step_t));
        let scale_v = 1f64 / (1f64 - beta2.powi(step_t));
        AdamConsts {
            beta1: beta1 as f32,
            one_minus_beta1: (1.0 - beta1) as f32,
            beta2: beta2 as f32,
            one_minus_beta2: (1.0 - beta2) as f32,
            scale_m: scale_m as f32,
            scale_v: scale_v as f32,
            eps: eps as f32,
            lr: lr as f32,
        }
    }
}

/// One in-place Adam update of `theta` (lengths must match; the caller checks).
pub(crate) fn adam_update(theta: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamConsts) {
    adam_slice(theta, g, m, v, c)
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "ignet-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let mut y = vec![0f32; x.len()];
        gelu_slice(x, &mut y);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad.contiguous()?, &GeluBwd)?))
    }
}

struct GeluBwd;

impl CustomOp2 for GeluBwd {
    fn name(&self) -> &'static str {
        "ignet-gelu-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        binary_f32(self.name(), "inputs", (s1, l1), (s2, l2), gelu_bwd_slice)
    }
}

/// GELU (tanh form) with a backward pass.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Gelu)
}

// ---------------------------------------------------------------------------------------------
// softmax over the last dim

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "ignet-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let n = *l.dims().last().unwrap_or(&1);
        let mut y = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(n.max(1)).zip(y.chunks_exact_mut(n.max(1))) {
            let m = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0f32;
            for (o, &v) in yr.iter_mut().zip(xr) {
                *o = (v - m).exp();
                sum += *o;
            }
            for o in yr.iter_mut() {
                *o /= sum;
            }
        }
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBwd)?))
    }
}

struct SoftmaxBwd;

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "ignet-softmax-bwd"
    }

    /// dx = y * (g - sum(g * y)) per row.
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let n = (*l1.dims().last().unwrap_or(&1)).max(1);
        binary_f32(self.name(), "outputs", (s1, l1), (s2, l2), |y, g, dx| {
            for ((yr, gr), dr) in y.chunks_exact(n).zip(g.chunks_exact(n)).zip(dx.chunks_exact_mut(n)) {
                let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                for ((d, &yv), &gv) in dr.iter_mut().zip(yr).zip(gr) {
                    *d = yv * (gv - dot);
                }
            }
        })
    }
}

/// Softmax over the last dim with a backward pass.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

// ---------------------------------------------------------------------------------------------
// layer norm

/// Per row of `x` (length `n`): mean and 1/sqrt(var + eps), in f64.
pub(crate) fn row_stats(xr: &[f32], eps: f64) -> (f64, f64) {
    let n = xr.len() as f64;
    let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

struct LayerNormOp {
    eps: f64,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "ignet-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let (w, b) = (f32_slice(s2, l2, self.name())?, f32_slice(s3, l3, self.name())?);
        let n = *l1.dims().last().unwrap_or(&0);
        if n == 0 || w.len() != n || b.len() != n {
            bail!("{}: last dim {n}, weight {}, bias {}", self.name(), w.len(), b.len());
        }
        let mut y = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(n).zip(y.chunks_exact_mut(n)) {
            let (mean, rstd) = row_stats(xr, self.eps);
            let (mean, rstd) = (mean as f32, rstd as f32);
            for (((o, &v), &wv), &bv) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                *o = (v - mean) * rstd * wv + bv;
            }
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let n = x.dim(D::Minus1)?;
        let rows = x.elem_count() / n;
        // One pass gives (rows + 2, n): dx rows, then d weight, then d bias.
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &LayerNormBwd { eps: self.eps })?;
        let dx = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let dw = packed.get(rows)?;
        let db = packed.get(rows + 1)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

struct LayerNormBwd {
    eps: f64,
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "ignet-layer-norm-bwd"
    }

    /// With xhat = (x - mean) rstd and y = xhat w + b:
    /// db = sum_rows g, dw = sum_rows g xhat, dx = rstd (g w - mean(g w) - xhat mean(g w xhat)).
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let g = f32_slice(s3, l3, self.name())?;
        let n = w.len();
        if n == 0 || x.len() % n != 0 || g.len() != x.len() {
            bail!("{}: {} inputs, {} gradients, {} features", self.name(), x.len(), g.len(), n);
        }
        let rows = x.len() / n;
        let mut out = vec![0f32; (rows + 2) * n];
        let (dx_all, dwb) = out.split_at_mut(rows * n);
        let (dw, db) = dwb.split_at_mut(n);
        let mut xhat = vec![0f32; n];
        let mut gw = vec![0f32; n];
        for ((xr, gr), dxr) in x.chunks_exact(n).zip(g.chunks_exact(n)).zip(dx_all.chunks_exact_mut(n)) {
            let (mean, rstd) = row_stats(xr, self.eps);
            let (mean32, rstd32) = (mean as f32, rstd as f32);
            let (mut s_gw, mut s_gwx) = (0f64, 0f64);
            for i in 0..n {
                xhat[i] = (xr[i] - mean32) * rstd32;
                gw[i] = gr[i] * w[i];
                s_gw += gw[i] as f64;
                s_gwx += (gw[i] * xhat[i]) as f64;
                dw[i] += gr[i] * xhat[i];
                db[i] += gr[i];
            }
            let (m_gw, m_gwx) = ((s_gw / n as f64) as f32, (s_gwx / n as f64) as f32);
            for i in 0..n {
                dxr[i] = rstd32 * (gw[i] - m_gw - xhat[i] * m_gwx);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((rows + 2, n))))
    }
}

/// A layer norm over the last dim (learned weight and bias) whose backward reaches x, the weight
/// and the bias. Same parameter names as `candle_nn::layer_norm` (`weight`, `bias`).
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(weight: Tensor, bias: Tensor, eps: f64) -> Self {
        Self { weight, bias, eps }
    }
}

pub fn layer_norm(size: usize, eps: f64, vb: candle_nn::VarBuilder) -> Result<LayerNorm> {
    let weight = vb.get_with_hints(size, "weight", candle_nn::Init::Const(1.0))?;
    let bias = vb.get_with_hints(size, "bias", candle_nn::Init::Const(0.0))?;
    Ok(LayerNorm::new(weight, bias, eps))
}

impl candle_core::Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op3(&self.weight, &self.bias, LayerNormOp { eps: self.eps })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module, Var};

    #[test]
    fn tanh_matches_f64_within_1e6() {
        let mut worst = 0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4; // [-20, 20]
            worst = worst.max((tanh_f32(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst < 1e-6, "max |tanh error| {worst}");
        assert_eq!(tanh_f32(0.0), 0.0);
        assert!(tanh_f32(f32::INFINITY) <= 1.0 && tanh_f32(-30.0) >= -1.0);
    }

    /// Central finite differences (f64) of a scalar function of one input element.
    fn numeric_grad(f: impl Fn(&[f64]) -> f64, x: &[f64]) -> Vec<f64> {
        let h = 1e-4;
        (0..x.len())
            .map(|i| {
                let (mut a, mut b) = (x.to_vec(), x.to_vec());
                a[i] += h;
                b[i] -= h;
                (f(&a) - f(&b)) / (2.0 * h)
            })
            .collect()
    }

    fn close(a: &[f32], b: &[f64], tol: f64) {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((*x as f64 - y).abs() < tol * (1.0 + y.abs()), "element {i}: analytic {x} vs numeric {y}");
        }
    }

    fn vals(n: usize, seed: u32) -> Vec<f32> {
        (0..n).map(|i| (((i as u32).wrapping_mul(2654435761u32) ^ seed) % 1000) as f32 / 250.0 - 2.0).collect()
    }

    #[test]
    fn gelu_matches_candle_and_its_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let xv = vals(64, 3);
        let x = Var::from_vec(xv.clone(), (8, 8), &dev).unwrap();
        let ours: Vec<f32> = gelu(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let theirs: Vec<f32> = x.as_tensor().gelu().unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for (a, b) in ours.iter().zip(&theirs) {
            assert!((a - b).abs() < 2e-6, "{a} vs candle {b}");
        }
        // Loss = sum(gelu(x) * c) with fixed weights c.
        let c = vals(64, 9);
        let loss = (gelu(x.as_tensor()).unwrap() * Tensor::from_vec(c.clone(), (8, 8), &dev).unwrap()).unwrap().sum_all().unwrap();
        let g: Vec<f32> = loss.backward().unwrap().get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let f = |v: &[f64]| -> f64 {
            v.iter()
                .zip(&c)
                .map(|(x, c)| 0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh()) * *c as f64)
                .sum()
        };
        close(&g, &numeric_grad(f, &xv.iter().map(|&v| v as f64).collect::<Vec<_>>()), 1e-4);
    }

    #[test]
    fn softmax_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let xv = vals(12, 5);
        let c = vals(12, 11);
        let x = Var::from_vec(xv.clone(), (4, 3), &dev).unwrap();
        let y = softmax_last_dim(x.as_tensor()).unwrap();
        let reference: Vec<f32> = candle_nn::ops::softmax_last_dim(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for (a, b) in y.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().zip(&reference) {
            assert!((a - b).abs() < 1e-6);
        }
        let loss = (y * Tensor::from_vec(c.clone(), (4, 3), &dev).unwrap()).unwrap().sum_all().unwrap();
        let g: Vec<f32> = loss.backward().unwrap().get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let f = |v: &[f64]| -> f64 {
            v.chunks(3)
                .zip(c.chunks(3))
                .map(|(r, cr)| {
                    let m = r.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = r.iter().map(|x| (x - m).exp()).collect();
                    let s: f64 = e.iter().sum();
                    e.iter().zip(cr).map(|(e, c)| e / s * *c as f64).sum::<f64>()
                })
                .sum()
        };
        close(&g, &numeric_grad(f, &xv.iter().map(|&v| v as f64).collect::<Vec<_>>()), 1e-3);
    }

    #[test]
    fn layer_norm_matches_candle_and_all_three_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let (rows, n) = (3, 8);
        let xv = vals(rows * n, 1);
        let wv: Vec<f32> = vals(n, 2).iter().map(|v| v + 2.5).collect();
        let bv = vals(n, 4);
        let c = vals(rows * n, 6);
        let x = Var::from_vec(xv.clone(), (rows, n), &dev).unwrap();
        let w = Var::from_vec(wv.clone(), n, &dev).unwrap();
        let b = Var::from_vec(bv.clone(), n, &dev).unwrap();
        let ln = LayerNorm::new(w.as_tensor().clone(), b.as_tensor().clone(), 1e-5);
        let y = ln.forward(x.as_tensor()).unwrap();
        let reference = candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
        let diff = (&y - &reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "{diff}");
        let loss = (y * Tensor::from_vec(c.clone(), (rows, n), &dev).unwrap()).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let get = |v: &Var| -> Vec<f32> { grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap() };
        let f64v = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        let (x64, w64, b64, c64) = (f64v(&xv), f64v(&wv), f64v(&bv), f64v(&c));
        let lnf = |x: &[f64], w: &[f64], b: &[f64]| -> f64 {
            x.chunks(n)
                .zip(c64.chunks(n))
                .map(|(r, cr)| {
                    let m = r.iter().sum::<f64>() / n as f64;
                    let v = r.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64;
                    (0..n).map(|i| ((r[i] - m) / (v + 1e-5).sqrt() * w[i] + b[i]) * cr[i]).sum::<f64>()
                })
                .sum()
        };
        close(&get(&x), &numeric_grad(|v| lnf(v, &w64, &b64), &x64), 1e-3);
        close(&get(&w), &numeric_grad(|v| lnf(&x64, v, &b64), &w64), 1e-3);
        close(&get(&b), &numeric_grad(|v| lnf(&x64, &w64, v), &b64), 1e-3);
    }
}
