//! The small fully connected networks of the RL agents, forward and backward written by hand over
//! f32 slices, with Adam.
//!
//! Why not candle's autograd: these models are a few dense layers over a batch of tens of rows.
//! At that size candle's per-op overhead (tensor allocation, graph recording, a kernel launch per
//! op) dominates the arithmetic; one `gemm` call per layer and pass, into buffers reused across
//! updates, keeps the CPU on the multiply-adds. The backward is three lines per layer and is
//! checked against finite differences and a hand-computed gradient in the tests.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// `dst (m x n, row-major) [+]= A (m x k) · B (k x n)`, A and B given by their row and column
/// strides (so transposes are free). Serial: the updates must be reproducible bit for bit.
#[allow(clippy::too_many_arguments)]
fn mm(m: usize, n: usize, k: usize, dst: &mut [f32], acc: bool, a: &[f32], a_rs: usize, a_cs: usize, b: &[f32], b_rs: usize, b_cs: usize) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= m * n, "gemm destination too small");
    assert!(k == 0 || (m - 1) * a_rs + (k - 1) * a_cs < a.len(), "gemm lhs out of bounds");
    assert!(k == 0 || (k - 1) * b_rs + (n - 1) * b_cs < b.len(), "gemm rhs out of bounds");
    if k == 0 {
        if !acc {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: the asserts above keep every index gemm reads or writes inside the slices.
    unsafe {
        gemm::gemm(
            m, n, k,
            dst.as_mut_ptr(), 1, n as isize, acc,
            a.as_ptr(), a_cs as isize, a_rs as isize,
            b.as_ptr(), b_cs as isize, b_rs as isize,
            1.0f32, 1.0f32, false, false, false, gemm::Parallelism::None,
        );
    }
}

/// `y[i][o] = b[o] + x[i] · w[o]` for `n` rows of width `inp` and `out` rows of `w`.
/// With AVX2 and FMA (checked at run time) an FMA kernel; otherwise plain loops. Each path
/// gives the same result run after run (training stays reproducible on one CPU); the two paths
/// round differently from each other.
fn dense_rows(x: &[f32], n: usize, inp: usize, w: &[f32], b: &[f32], out: usize, y: &mut [f32]) {
    assert!(x.len() >= n * inp && w.len() >= out * inp && b.len() >= out && y.len() >= n * out, "dense layer buffers too small");
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA (checked just above); the assert bounds every access.
        unsafe { dense_rows_fma(x, n, inp, w, b, out, y) };
        return;
    }
    for i in 0..n {
        let xr = &x[i * inp..(i + 1) * inp];
        for o in 0..out {
            let s: f32 = xr.iter().zip(&w[o * inp..(o + 1) * inp]).map(|(a, c)| a * c).sum();
            y[i * out + o] = b[o] + s;
        }
    }
}

/// Input columns per tile: a tile of four rows of `w` (4 x 2 KB) stays in L1 while every row of
/// `x` passes it, and a tile of `x` (at most 100 x 2 KB) stays in L2 while all of `w` passes.
#[cfg(target_arch = "x86_64")]
const K_TILE: usize = 512;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dense_rows_fma(x: &[f32], n: usize, inp: usize, w: &[f32], b: &[f32], out: usize, y: &mut [f32]) {
    use std::arch::x86_64::*;
    #[inline(always)]
    unsafe fn hsum(a: __m256, c: __m256) -> f32 {
        let s = _mm256_add_ps(a, c);
        let q = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1));
        let q = _mm_hadd_ps(q, q);
        _mm_cvtss_f32(_mm_hadd_ps(q, q))
    }
    for i in 0..n {
        y[i * out..(i + 1) * out].copy_from_slice(&b[..out]);
    }
    let (xp, wp, yp) = (x.as_ptr(), w.as_ptr(), y.as_mut_ptr());
    let full = inp / 16 * 16;
    for k0 in (0..full).step_by(K_TILE) {
        let k1 = (k0 + K_TILE).min(full);
        let mut o = 0;
        // Four rows of w at a time: each vector of x is loaded once for four sums; two
        // accumulators per row hide the FMA latency.
        while o + 4 <= out {
            for i in 0..n {
                let xr = xp.add(i * inp);
                let mut acc = [_mm256_setzero_ps(); 8];
                let mut k = k0;
                while k < k1 {
                    let x0 = _mm256_loadu_ps(xr.add(k));
                    let x1 = _mm256_loadu_ps(xr.add(k + 8));
                    for r in 0..4 {
                        let wr = wp.add((o + r) * inp + k);
                        acc[2 * r] = _mm256_fmadd_ps(_mm256_loadu_ps(wr), x0, acc[2 * r]);
                        acc[2 * r + 1] = _mm256_fmadd_ps(_mm256_loadu_ps(wr.add(8)), x1, acc[2 * r + 1]);
                    }
                    k += 16;
                }
                for r in 0..4 {
                    *yp.add(i * out + o + r) += hsum(acc[2 * r], acc[2 * r + 1]);
                }
            }
            o += 4;
        }
        for o in o..out {
            for i in 0..n {
                let xr = xp.add(i * inp);
                let wr = wp.add(o * inp);
                let (mut a0, mut a1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
                let mut k = k0;
                while k < k1 {
                    a0 = _mm256_fmadd_ps(_mm256_loadu_ps(wr.add(k)), _mm256_loadu_ps(xr.add(k)), a0);
                    a1 = _mm256_fmadd_ps(_mm256_loadu_ps(wr.add(k + 8)), _mm256_loadu_ps(xr.add(k + 8)), a1);
                    k += 16;
                }
                *yp.add(i * out + o) += hsum(a0, a1);
            }
        }
    }
    // The columns past the last multiple of 16.
    if full < inp {
        for i in 0..n {
            for o in 0..out {
                let mut s = 0f32;
                for k in full..inp {
                    s += x[i * inp + k] * w[o * inp + k];
                }
                y[i * out + o] += s;
            }
        }
    }
}

/// A dense layer `y = x W^T + b`, `W` row-major `(out, inp)` (PyTorch's layout).
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    pub inp: usize,
    pub out: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl Linear {
    /// He-uniform weights scaled by `gain` (ReLU layers 1, the output layer small so that the
    /// initial policy is near uniform), zero bias.
    pub fn new(inp: usize, out: usize, gain: f32, rng: &mut ChaCha8Rng) -> Self {
        let bound = gain * (6.0 / inp as f32).sqrt();
        let w = (0..inp * out).map(|_| rng.random_range(-bound..=bound)).collect();
        Linear { inp, out, w, b: vec![0.0; out] }
    }

    pub fn zeros_like(&self) -> Self {
        Linear { inp: self.inp, out: self.out, w: vec![0.0; self.w.len()], b: vec![0.0; self.out] }
    }

    /// `y (n x out) = x (n x inp) W^T + b`.
    ///
    /// Dot products of `x`'s rows with `W`'s rows, not a `gemm` call: at the RL batch sizes (16 to
    /// 100 rows) `gemm` repacks all of `W` on every call, which for A2C-multi's 5120 x 512
    /// siamese layer (10 MB) cost more than the multiply-adds (docs/measurements.md).
    pub fn forward(&self, x: &[f32], n: usize, y: &mut Vec<f32>) {
        y.resize(n * self.out, 0.0);
        dense_rows(x, n, self.inp, &self.w, &self.b, self.out, &mut y[..n * self.out]);
    }

    /// Accumulate the gradients of `W` and `b` into `g` from the input `x` and `dy`, and write
    /// the input gradient `dx (n x inp)` when asked.
    pub fn backward(&self, x: &[f32], dy: &[f32], n: usize, g: &mut Linear, dx: Option<&mut Vec<f32>>) {
        mm(self.out, self.inp, n, &mut g.w, true, dy, 1, self.out, x, self.inp, 1);
        for row in dy.chunks_exact(self.out).take(n) {
            for (gb, d) in g.b.iter_mut().zip(row) {
                *gb += d;
            }
        }
        if let Some(dx) = dx {
            dx.resize(n * self.inp, 0.0);
            mm(n, self.inp, self.out, dx, false, dy, self.out, 1, &self.w, self.inp, 1);
        }
    }
}

pub fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

/// Zero the gradient where the ReLU's output was zero.
pub fn relu_backward(out: &[f32], d: &mut [f32]) {
    for (g, &o) in d.iter_mut().zip(out) {
        if o <= 0.0 {
            *g = 0.0;
        }
    }
}

/// A stack of dense layers with ReLU after every layer but the last.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub layers: Vec<Linear>,
}

/// The activations of one forward pass (input of each layer, then the output), kept for backward.
#[derive(Debug, Default, Clone)]
pub struct Trace {
    pub acts: Vec<Vec<f32>>,
    pub n: usize,
}

impl Trace {
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], |v| v.as_slice())
    }
}

impl Mlp {
    /// Layers of the given widths (`sizes[0]` = input); the last layer's weights scaled by `out_gain`.
    pub fn new(sizes: &[usize], out_gain: f32, rng: &mut ChaCha8Rng) -> Self {
        let k = sizes.len() - 1;
        let layers = (0..k).map(|i| Linear::new(sizes[i], sizes[i + 1], if i + 1 == k { out_gain } else { 1.0 }, rng)).collect();
        Mlp { layers }
    }

    pub fn zeros_like(&self) -> Self {
        Mlp { layers: self.layers.iter().map(Linear::zeros_like).collect() }
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].inp
    }

    pub fn output_dim(&self) -> usize {
        self.layers.last().expect("an MLP has layers").out
    }

    /// Forward `n` rows of `x`; `t` keeps the activations (its buffers are reused).
    pub fn forward(&self, x: &[f32], n: usize, t: &mut Trace) {
        let k = self.layers.len();
        t.acts.resize_with(k + 1, Vec::new);
        t.n = n;
        t.acts[0].clear();
        t.acts[0].extend_from_slice(&x[..n * self.input_dim()]);
        for (i, l) in self.layers.iter().enumerate() {
            let (head, tail) = t.acts.split_at_mut(i + 1);
            l.forward(&head[i], n, &mut tail[0]);
            if i + 1 < k {
                relu(&mut tail[0]);
            }
        }
    }

    /// Backward from `dout (n x out)` through the trace, accumulating into `g`; the input
    /// gradient is written to `dx` when asked.
    pub fn backward(&self, t: &Trace, dout: &[f32], g: &mut Mlp, dx: Option<&mut Vec<f32>>) {
        let k = self.layers.len();
        let mut d = dout.to_vec();
        let mut next = Vec::new();
        let mut dx = dx;
        for i in (0..k).rev() {
            if i + 1 < k {
                relu_backward(&t.acts[i + 1], &mut d);
            }
            let want_dx = i > 0 || dx.is_some();
            if want_dx {
                self.layers[i].backward(&t.acts[i], &d, t.n, &mut g.layers[i], Some(&mut next));
                if i == 0 {
                    if let Some(out) = dx.take() {
                        std::mem::swap(out, &mut next);
                    }
                } else {
                    std::mem::swap(&mut d, &mut next);
                }
            } else {
                self.layers[i].backward(&t.acts[i], &d, t.n, &mut g.layers[i], None);
            }
        }
    }

    pub fn params(&self) -> Vec<&[f32]> {
        self.layers.iter().flat_map(|l| [l.w.as_slice(), l.b.as_slice()]).collect()
    }

    pub fn params_mut(&mut self) -> Vec<&mut Vec<f32>> {
        self.layers.iter_mut().flat_map(|l| [&mut l.w, &mut l.b]).collect()
    }
}

/// Adam (Kingma and Ba) over a list of parameter buffers. Adam rather than the RMSProp of Zhu et
/// al.'s A3C: with one synchronous learner there is no shared-statistics question, and Adam's
/// bias correction makes the first thousand updates of a fresh model less sensitive to the rate.
#[derive(Debug, Clone)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    /// Per parameter tensor: its rate is `lr * scale` (all 1 unless set by `with_scales`).
    scale: Vec<f32>,
    t: i32,
}

impl Adam {
    pub fn new(lr: f32, shapes: &[usize]) -> Self {
        Adam { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, m: shapes.iter().map(|&n| vec![0.0; n]).collect(), v: shapes.iter().map(|&n| vec![0.0; n]).collect(), scale: vec![1.0; shapes.len()], t: 0 }
    }

    /// Rates per parameter tensor: tensor `i` steps with `lr * scales[i]`.
    pub fn with_scales(mut self, scales: Vec<f32>) -> Self {
        assert_eq!(scales.len(), self.m.len(), "Adam: one scale per parameter tensor");
        self.scale = scales;
        self
    }

    /// One step: `params[i] -= lr * m_hat / (sqrt(v_hat) + eps)` from `grads[i]`.
    pub fn step(&mut self, params: Vec<&mut Vec<f32>>, grads: &[&[f32]]) {
        self.t += 1;
        let c1 = 1.0 - self.beta1.powi(self.t);
        let c2 = 1.0 - self.beta2.powi(self.t);
        for (i, p) in params.into_iter().enumerate() {
            let (m, v, g) = (&mut self.m[i], &mut self.v[i], grads[i]);
            assert!(m.len() == p.len() && v.len() == p.len() && g.len() == p.len(), "Adam: parameter {i} changed shape");
            // Zipped iterators, no indexing: without bounds checks the loop vectorizes (the
            // indexed form was a fifth of A2C-multi's update time over its 3.4 M parameters).
            let (b1, b2, lr, eps) = (self.beta1, self.beta2, self.lr * self.scale[i], self.eps);
            for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= lr * (*m / c1) / ((*v / c2).sqrt() + eps);
            }
        }
    }
}

/// Scale the gradients so that their global L2 norm is at most `max` (returns the norm before).
pub fn clip_global_norm(grads: &mut [&mut Vec<f32>], max: f32) -> f32 {
    let norm = grads.iter().flat_map(|g| g.iter()).map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt() as f32;
    if norm > max && norm > 0.0 {
        let s = max / norm;
        for g in grads.iter_mut() {
            for x in g.iter_mut() {
                *x *= s;
            }
        }
    }
    norm
}

/// Softmax of one row of logits, in place, returning log-probabilities beside.
pub fn log_softmax(logits: &[f32], logp: &mut [f32]) {
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = logits.iter().map(|&l| (l - m).exp()).sum();
    let lz = z.ln() + m;
    for (o, &l) in logp.iter_mut().zip(logits) {
        *o = l - lz;
    }
}

/// Draw an index from probabilities `exp(logp)`.
pub fn sample(logp: &[f32], rng: &mut ChaCha8Rng) -> usize {
    let u: f32 = rng.random();
    let mut c = 0.0;
    for (i, &l) in logp.iter().enumerate() {
        c += l.exp();
        if u < c {
            return i;
        }
    }
    logp.len() - 1
}

pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// The advantage actor-critic loss of one sample and its gradient with respect to the outputs
/// `[4 logits, value]`: `L = -log pi(a) A - beta H(pi) + c_v (R - V)^2 / 2`, the advantage
/// `A = R - V` held constant (Mnih et al. 2016). Returns (policy loss, value loss, entropy);
/// `d` receives `dL/d(outputs) * scale`.
pub fn a2c_loss(out: &[f32], action: usize, ret: f32, beta: f32, c_v: f32, scale: f32, d: &mut [f32]) -> (f32, f32, f32) {
    let na = out.len() - 1;
    let mut logp = [0f32; 8];
    let logp = &mut logp[..na];
    log_softmax(&out[..na], logp);
    let v = out[na];
    let adv = ret - v;
    let h: f32 = -logp.iter().map(|&l| l.exp() * l).sum::<f32>();
    for j in 0..na {
        let p = logp[j].exp();
        let onehot = if j == action { 1.0 } else { 0.0 };
        // d(-log pi(a) A)/dl_j = -(1[j=a] - p_j) A; d(-beta H)/dl_j = beta p_j (log p_j + H).
        d[j] = scale * (-(onehot - p) * adv + beta * p * (logp[j] + h));
    }
    d[na] = scale * c_v * (v - ret);
    (-logp[action] * adv, 0.5 * adv * adv, h)
}

/// Write parameters as little-endian f32 tensors named `prefix.layer.{i}.weight|bias`.
pub fn mlp_tensors(prefix: &str, m: &Mlp, out: &mut Vec<(String, Vec<usize>, Vec<u8>)>) {
    for (i, l) in m.layers.iter().enumerate() {
        out.push((format!("{prefix}.layer.{i}.weight"), vec![l.out, l.inp], l.w.iter().flat_map(|x| x.to_le_bytes()).collect()));
        out.push((format!("{prefix}.layer.{i}.bias"), vec![l.out], l.b.iter().flat_map(|x| x.to_le_bytes()).collect()));
    }
}

/// Read an MLP of the given widths back from a safetensors file (named as `mlp_tensors` writes).
pub fn read_mlp(st: &safetensors::SafeTensors, prefix: &str, sizes: &[usize]) -> Result<Mlp, String> {
    let mut layers = Vec::new();
    for i in 0..sizes.len() - 1 {
        let (inp, out) = (sizes[i], sizes[i + 1]);
        let w = read_f32(st, &format!("{prefix}.layer.{i}.weight"), &[out, inp])?;
        let b = read_f32(st, &format!("{prefix}.layer.{i}.bias"), &[out])?;
        layers.push(Linear { inp, out, w, b });
    }
    Ok(Mlp { layers })
}

/// One f32 tensor of a given shape, or a message naming what is wrong with it.
pub fn read_f32(st: &safetensors::SafeTensors, name: &str, shape: &[usize]) -> Result<Vec<f32>, String> {
    let t = st.tensor(name).map_err(|_| format!("no tensor '{name}'"))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape() != shape {
        return Err(format!("tensor '{name}': {:?} {:?}, expected F32 {shape:?}", t.dtype(), t.shape()));
    }
    let v: Vec<f32> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if v.iter().any(|x| !x.is_finite()) {
        return Err(format!("tensor '{name}' holds non-finite values"));
    }
    Ok(v)
}

/// Serialise named tensors with JSON metadata.
pub fn serialize(tensors: &[(String, Vec<usize>, Vec<u8>)], meta: std::collections::HashMap<String, String>) -> Result<Vec<u8>, String> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(n, s, b)| Ok((n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).map_err(|e| e.to_string())?)))
        .collect::<Result<_, String>>()?;
    crate::util::safetensors_bytes(views, Some(meta)).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn loss_of(m: &Mlp, x: &[f32], n: usize, action: &[usize], ret: &[f32]) -> f64 {
        let mut t = Trace::default();
        m.forward(x, n, &mut t);
        let o = m.output_dim();
        let mut d = vec![0f32; o];
        let mut total = 0.0f64;
        for i in 0..n {
            let (p, v, h) = a2c_loss(&t.output()[i * o..(i + 1) * o], action[i], ret[i], 0.01, 0.5, 1.0, &mut d);
            total += (p + 0.5 * v - 0.01 * h) as f64;
        }
        total
    }

    /// The analytic gradient of the actor-critic loss through a two-hidden-layer MLP matches
    /// central finite differences (the advantage is held constant in the analytic gradient, so
    /// the check uses a loss whose value term sees V and whose policy term sees a fixed A).
    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let m = Mlp::new(&[6, 7, 5, 5], 0.5, &mut rng);
        let n = 3;
        let x: Vec<f32> = (0..n * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let action = [0usize, 2, 3];
        let ret = [1.5f32, -0.3, 0.7];
        let mut t = Trace::default();
        m.forward(&x, n, &mut t);
        let mut dout = vec![0f32; n * 5];
        // Fix the advantages at the current values: the surrogate below then has exactly the
        // gradient a2c_loss returns.
        let adv: Vec<f32> = (0..n).map(|i| ret[i] - t.output()[i * 5 + 4]).collect();
        for i in 0..n {
            a2c_loss(&t.output()[i * 5..(i + 1) * 5], action[i], ret[i], 0.01, 0.5, 1.0, &mut dout[i * 5..(i + 1) * 5]);
        }
        let mut g = m.zeros_like();
        let mut dx = Vec::new();
        m.backward(&t, &dout, &mut g, Some(&mut dx));
        let surrogate = |m: &Mlp, x: &[f32]| -> f64 {
            let mut t = Trace::default();
            m.forward(x, n, &mut t);
            let mut s = 0.0f64;
            for i in 0..n {
                let o = &t.output()[i * 5..(i + 1) * 5];
                let mut lp = [0f32; 4];
                log_softmax(&o[..4], &mut lp);
                let h: f32 = -lp.iter().map(|&l| l.exp() * l).sum::<f32>();
                s += (-(lp[action[i]] as f64) * adv[i] as f64) - 0.01 * h as f64 + 0.5 * 0.5 * ((ret[i] - o[4]) as f64).powi(2);
            }
            s
        };
        let eps = 1e-3f32;
        let mut worst = 0.0f64;
        for (li, l) in m.layers.iter().enumerate() {
            for j in (0..l.w.len()).step_by(3) {
                let mut p = m.clone();
                p.layers[li].w[j] += eps;
                let up = surrogate(&p, &x);
                p.layers[li].w[j] -= 2.0 * eps;
                let down = surrogate(&p, &x);
                let fd = (up - down) / (2.0 * eps as f64);
                worst = worst.max((fd - g.layers[li].w[j] as f64).abs() / (1e-2 + fd.abs()));
            }
            for j in 0..l.b.len() {
                let mut p = m.clone();
                p.layers[li].b[j] += eps;
                let up = surrogate(&p, &x);
                p.layers[li].b[j] -= 2.0 * eps;
                let fd = (up - surrogate(&p, &x)) / (2.0 * eps as f64);
                worst = worst.max((fd - g.layers[li].b[j] as f64).abs() / (1e-2 + fd.abs()));
            }
        }
        for j in 0..x.len() {
            let mut xp = x.clone();
            xp[j] += eps;
            let up = surrogate(&m, &xp);
            xp[j] -= 2.0 * eps;
            let fd = (up - surrogate(&m, &xp)) / (2.0 * eps as f64);
            worst = worst.max((fd - dx[j] as f64).abs() / (1e-2 + fd.abs()));
        }
        assert!(worst < 2e-2, "worst relative gradient error {worst}");
        // And the loss function agrees with the surrogate at the current point.
        assert!((loss_of(&m, &x, n, &action, &ret) - surrogate(&m, &x)).abs() < 1e-4);
    }

    /// The dense kernel against a sum in f64, at shapes that exercise every edge: more rows
    /// than one block, outputs not a multiple of 4, inputs over one column tile and not a
    /// multiple of 16 (and one shorter than a vector).
    #[test]
    fn the_dense_layer_forward_matches_a_direct_sum_at_ragged_shapes() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for &(n, inp, out) in &[(1, 5, 3), (17, 1300, 7), (3, 16, 4), (40, 530, 9)] {
            let l = Linear { inp, out, w: (0..inp * out).map(|_| rng.random_range(-1.0..1.0)).collect(), b: (0..out).map(|_| rng.random_range(-1.0..1.0)).collect() };
            let x: Vec<f32> = (0..n * inp).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut y = vec![f32::NAN; 3];
            l.forward(&x, n, &mut y);
            assert_eq!(y.len(), n * out);
            for i in 0..n {
                for o in 0..out {
                    let want = l.b[o] as f64 + (0..inp).map(|k| x[i * inp + k] as f64 * l.w[o * inp + k] as f64).sum::<f64>();
                    let got = y[i * out + o] as f64;
                    assert!((got - want).abs() < 1e-4 * (1.0 + (inp as f64).sqrt()), "n {n} inp {inp} out {out} at ({i}, {o}): {got} vs {want}");
                }
            }
            // The same input gives the same bits.
            let mut again = Vec::new();
            l.forward(&x, n, &mut again);
            assert!(y.iter().zip(&again).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    #[test]
    fn adam_moves_against_the_gradient_and_clipping_bounds_the_norm() {
        let mut p = vec![1.0f32, -2.0];
        let mut opt = Adam::new(0.1, &[2]);
        opt.step(vec![&mut p], &[&[0.5, -4.0]]);
        // The first Adam step is lr * sign(g) (bias-corrected moments).
        assert!((p[0] - 0.9).abs() < 1e-5 && (p[1] + 1.9).abs() < 1e-5, "{p:?}");
        let mut g = vec![3.0f32, 4.0];
        let n = clip_global_norm(&mut [&mut g], 1.0);
        assert!((n - 5.0).abs() < 1e-6 && (g[0] - 0.6).abs() < 1e-6 && (g[1] - 0.8).abs() < 1e-6);
    }
}
