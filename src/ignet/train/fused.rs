//! The IG-Net training step written out by hand: the forward pass keeping what the backward
//! needs, the backward pass derived layer by layer, the gradients and Adam's moments in flat
//! buffers. The same function of the same weights as `model::IgNet` + `losses::losses` +
//! candle's `backward`, which stay as its reference: the tests compare the losses and every
//! gradient, for every ablation.
//!
//! Why: in `vloc bench ignet` (one thread, batch 16, the default model) candle's autograd step
//! spent about half of its time outside the matrix products. Every gradient is accumulated as
//! `zeros_like` + `add` (a memset and a binary map per node: ~23 % of the step), each broadcast
//! bias add's backward is a reduction, and each matmul's backward multiplies for both operands,
//! the frozen input embeddings' included (a 1280 x 192 product per image that nothing reads).
//! Here each gradient is written once, bias gradients are column sums of the products' inputs,
//! and the frozen embeddings get no gradient. `vloc bench ignet` times both side by side.
//!
//! Numerics: f32 storage, layer-norm row statistics in f64 and GELU/softmax as in `ops`, so
//! the step matches the autograd one to float tolerance (the products may sum in another
//! order), not bit for bit. Adam applies `ops::adam_update`, the update the autograd path uses,
//! to the parameters that receive a gradient there (an ablated decoder gets none and stays as
//! initialised in both).

use super::adam::Adam;
use super::sampler::RawBatch;
use crate::ignet::losses::{Ablation, LossRow};
use crate::ignet::model::IgNetConfig;
use crate::ignet::ops::{adam_update, gelu_bwd_slice, gelu_slice, row_stats, AdamConsts};
use crate::ignet::targets::N_PATH;
use crate::ignet::IgNetError;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use std::collections::HashMap;

const LN_EPS: f64 = 1e-5;
/// Tokens per sample: ACT, current, goal.
const T: usize = 3;

// ---------------------------------------------------------------------------------------------
// strided products

/// A strided matrix view into a flat buffer.
#[derive(Debug, Clone, Copy)]
struct V {
    off: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl V {
    /// Row-major with rows `cols` apart.
    fn rm(off: usize, rows: usize, cols: usize) -> V {
        V { off, rows, cols, rs: cols, cs: 1 }
    }
    /// Row-major with rows `rs` apart (e.g. one token of every sample).
    fn rows_every(off: usize, rows: usize, cols: usize, rs: usize) -> V {
        V { off, rows, cols, rs, cs: 1 }
    }
    fn t(self) -> V {
        V { off: self.off, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }
    /// One past the last element the view touches.
    fn end(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            self.off
        } else {
            self.off + (self.rows - 1) * self.rs + (self.cols - 1) * self.cs + 1
        }
    }
}

/// `dst = a b`, or `dst += a b` with `acc`, one thread.
fn mm(dst: &mut [f32], d: V, acc: bool, a: &[f32], av: V, b: &[f32], bv: V) {
    assert!(d.rows == av.rows && d.cols == bv.cols && av.cols == bv.rows, "product shapes {d:?} = {av:?} x {bv:?}");
    assert!(d.end() <= dst.len() && av.end() <= a.len() && bv.end() <= b.len(), "product views out of range");
    if d.rows == 0 || d.cols == 0 {
        return;
    }
    if av.cols == 0 {
        if !acc {
            for r in 0..d.rows {
                for c in 0..d.cols {
                    dst[d.off + r * d.rs + c * d.cs] = 0.0;
                }
            }
        }
        return;
    }
    // SAFETY: the three views lie inside their slices (checked above); `dst` is borrowed
    // mutably, so it overlaps neither operand.
    unsafe {
        gemm::gemm(
            d.rows,
            d.cols,
            av.cols,
            dst.as_mut_ptr().add(d.off),
            d.cs as isize,
            d.rs as isize,
            acc,
            a.as_ptr().add(av.off),
            av.cs as isize,
            av.rs as isize,
            b.as_ptr().add(bv.off),
            bv.cs as isize,
            bv.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `dst[j] = sum over the rows of v` (a bias gradient).
fn colsum(src: &[f32], v: V, dst: &mut [f32]) {
    dst[..v.cols].fill(0.0);
    for r in 0..v.rows {
        let row = &src[v.off + r * v.rs..v.off + r * v.rs + v.cols];
        for (d, &s) in dst.iter_mut().zip(row) {
            *d += s;
        }
    }
}

/// Every row of `dst` (`rows` x `bias.len()`, contiguous) set to `bias`.
fn fill_rows(dst: &mut [f32], bias: &[f32]) {
    for row in dst.chunks_exact_mut(bias.len()) {
        row.copy_from_slice(bias);
    }
}

// ---------------------------------------------------------------------------------------------
// the parameters

/// A linear layer's parameters: offsets of `weight` (out x inp) and `bias` (out).
#[derive(Debug, Clone, Copy)]
struct Lin {
    w: usize,
    b: usize,
    inp: usize,
    out: usize,
}

#[derive(Debug, Clone, Copy)]
struct Ln {
    w: usize,
    b: usize,
}

#[derive(Debug, Clone, Copy)]
struct BlockP {
    ln1: Ln,
    qkv: Lin,
    proj: Lin,
    ln2: Ln,
    fc1: Lin,
    fc2: Lin,
}

/// What a decoder reads of the final tokens.
#[derive(Debug, Clone, Copy, PartialEq)]
enum HeadInput {
    Act,
    Cur,
    /// The current and goal tokens concatenated (adjacent in memory: a 2w-wide row per sample).
    CurGoal,
}

/// The decoders in the order of `IgNetOutput`, with their checkpoint names and inputs.
const HEADS: [(&str, HeadInput); 6] = [
    ("head_action", HeadInput::Act),
    ("head_relative", HeadInput::CurGoal),
    ("head_absolute", HeadInput::Cur),
    ("head_distance", HeadInput::Act),
    ("head_local_path", HeadInput::Act),
    ("head_global_path", HeadInput::Act),
];

struct Net {
    w: usize,
    heads_n: usize,
    dim: usize,
    proj: Lin,
    act: usize,
    type_cur: usize,
    type_goal: usize,
    blocks: Vec<BlockP>,
    ln_f: Ln,
    heads: Vec<(Lin, Lin)>,
}

struct Slot {
    name: String,
    off: usize,
    shape: Vec<usize>,
    len: usize,
    /// Whether the autograd path gives this parameter a gradient (ablated decoders get none).
    trained: bool,
}

// ---------------------------------------------------------------------------------------------
// the activations a step keeps

#[derive(Default)]
struct BlockActs {
    xhat1: Vec<f32>,
    rstd1: Vec<f32>,
    h1: Vec<f32>,
    qkv: Vec<f32>,
    /// Attention probabilities, (b, heads, T, T).
    p: Vec<f32>,
    y: Vec<f32>,
    xhat2: Vec<f32>,
    rstd2: Vec<f32>,
    h2: Vec<f32>,
    f1: Vec<f32>,
    g: Vec<f32>,
}

#[derive(Default)]
struct Acts {
    b: usize,
    /// Current then goal embeddings, (2b, dim).
    emb: Vec<f32>,
    /// The residual stream, (b T, w).
    x: Vec<f32>,
    blocks: Vec<BlockActs>,
    xhat_f: Vec<f32>,
    rstd_f: Vec<f32>,
    xf: Vec<f32>,
    /// Per decoder: pre-activation, activation, output.
    z: Vec<Vec<f32>>,
    gz: Vec<Vec<f32>>,
    o: Vec<Vec<f32>>,
    // backward scratch
    dxf: Vec<f32>,
    dx: Vec<f32>,
    dh: Vec<f32>,
    dwide: Vec<f32>,
    dqkv: Vec<f32>,
    dy: Vec<f32>,
    df1: Vec<f32>,
    dgz: Vec<f32>,
    dz: Vec<f32>,
    dp: Vec<f32>,
}

impl Acts {
    fn new(net: &Net, b: usize) -> Acts {
        let (w, r) = (net.w, b * T);
        let z = |n: usize| vec![0f32; n];
        let blocks = net
            .blocks
            .iter()
            .map(|bp| BlockActs {
                xhat1: z(r * w),
                rstd1: z(r),
                h1: z(r * w),
                qkv: z(r * 3 * w),
                p: z(b * net.heads_n * T * T),
                y: z(r * w),
                xhat2: z(r * w),
                rstd2: z(r),
                h2: z(r * w),
                f1: z(r * bp.fc1.out),
                g: z(r * bp.fc1.out),
            })
            .collect();
        let wide = net.blocks.iter().map(|bp| bp.fc1.out).max().unwrap_or(w).max(w);
        Acts {
            b,
            emb: z(2 * b * net.dim),
            x: z(r * w),
            blocks,
            xhat_f: z(r * w),
            rstd_f: z(r),
            xf: z(r * w),
            z: net.heads.iter().map(|(h1, _)| z(b * h1.out)).collect(),
            gz: net.heads.iter().map(|(h1, _)| z(b * h1.out)).collect(),
            o: net.heads.iter().map(|(_, h2)| z(b * h2.out)).collect(),
            dxf: z(r * w),
            dx: z(r * w),
            dh: z(r * w),
            dwide: z(r * wide),
            dqkv: z(r * 3 * w),
            dy: z(r * w),
            df1: z(r * wide),
            dgz: z(b * net.heads.iter().map(|(h1, _)| h1.out).max().unwrap_or(1)),
            dz: z(b * net.heads.iter().map(|(h1, _)| h1.out).max().unwrap_or(1)),
            dp: z(2 * b * w),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// layer norm, attention

/// y = xhat w + b per row, keeping xhat and 1/std.
fn ln_fwd(x: &[f32], th: &[f32], ln: Ln, n: usize, xhat: &mut [f32], rstd: &mut [f32], y: &mut [f32]) {
    let (w, b) = (&th[ln.w..ln.w + n], &th[ln.b..ln.b + n]);
    for (((xr, hr), yr), rs) in x.chunks_exact(n).zip(xhat.chunks_exact_mut(n)).zip(y.chunks_exact_mut(n)).zip(rstd.iter_mut()) {
        let (mean, r) = row_stats(xr, LN_EPS);
        let (mean, r) = (mean as f32, r as f32);
        *rs = r;
        for i in 0..n {
            let h = (xr[i] - mean) * r;
            hr[i] = h;
            yr[i] = h * w[i] + b[i];
        }
    }
}

/// dx += rstd (g w - mean(g w) - xhat mean(g w xhat)); the weight and bias gradients written.
fn ln_bwd(g: &[f32], xhat: &[f32], rstd: &[f32], th: &[f32], ln: Ln, n: usize, dx: &mut [f32], grad: &mut [f32]) {
    let w = &th[ln.w..ln.w + n];
    grad[ln.w..ln.w + n].fill(0.0);
    grad[ln.b..ln.b + n].fill(0.0);
    let mut gw = vec![0f32; n];
    for (((gr, hr), dr), &r) in g.chunks_exact(n).zip(xhat.chunks_exact(n)).zip(dx.chunks_exact_mut(n)).zip(rstd) {
        let (mut s_gw, mut s_gwx) = (0f64, 0f64);
        for i in 0..n {
            gw[i] = gr[i] * w[i];
            s_gw += gw[i] as f64;
            s_gwx += (gw[i] * hr[i]) as f64;
            grad[ln.w + i] += gr[i] * hr[i];
            grad[ln.b + i] += gr[i];
        }
        let (m_gw, m_gwx) = ((s_gw / n as f64) as f32, (s_gwx / n as f64) as f32);
        for i in 0..n {
            dr[i] += r * (gw[i] - m_gw - hr[i] * m_gwx);
        }
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Multi-head self-attention over the T tokens of each sample: qkv (b T, 3w) -> y (b T, w),
/// keeping the probabilities.
fn attn_fwd(qkv: &[f32], b: usize, w: usize, heads: usize, p: &mut [f32], y: &mut [f32]) {
    let dh = w / heads;
    // candle divides the scores by sqrt(dh) as an affine multiply by its inverse.
    let scale = (1.0 / (dh as f64).sqrt()) as f32;
    let at = |s: usize, t: usize, part: usize, h: usize| (s * T + t) * 3 * w + part * w + h * dh;
    for s in 0..b {
        for h in 0..heads {
            let pb = &mut p[(s * heads + h) * T * T..(s * heads + h + 1) * T * T];
            for t in 0..T {
                let q = &qkv[at(s, t, 0, h)..at(s, t, 0, h) + dh];
                let mut sc = [0f32; T];
                for (u, scu) in sc.iter_mut().enumerate() {
                    *scu = dot(q, &qkv[at(s, u, 1, h)..at(s, u, 1, h) + dh]) * scale;
                }
                let m = sc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for v in sc.iter_mut() {
                    *v = (*v - m).exp();
                    sum += *v;
                }
                for (u, v) in sc.iter().enumerate() {
                    pb[t * T + u] = v / sum;
                }
                let yo = (s * T + t) * w + h * dh;
                let yr = &mut y[yo..yo + dh];
                yr.fill(0.0);
                for u in 0..T {
                    let pu = pb[t * T + u];
                    for (o, &vv) in yr.iter_mut().zip(&qkv[at(s, u, 2, h)..at(s, u, 2, h) + dh]) {
                        *o += pu * vv;
                    }
                }
            }
        }
    }
}

/// The backward of [`attn_fwd`]: dy (b T, w) -> dqkv (b T, 3w), every element written.
fn attn_bwd(dy: &[f32], qkv: &[f32], p: &[f32], b: usize, w: usize, heads: usize, dqkv: &mut [f32]) {
    let dh = w / heads;
    let scale = (1.0 / (dh as f64).sqrt()) as f32;
    let at = |s: usize, t: usize, part: usize, h: usize| (s * T + t) * 3 * w + part * w + h * dh;
    for s in 0..b {
        for h in 0..heads {
            let pb = &p[(s * heads + h) * T * T..(s * heads + h + 1) * T * T];
            let dyt = |t: usize| &dy[(s * T + t) * w + h * dh..(s * T + t) * w + (h + 1) * dh];
            // dS = P (dP - rowsum(P dP)), dP[t][u] = dy_t . v_u; then scaled.
            let mut ds = [[0f32; T]; T];
            for t in 0..T {
                let mut dpt = [0f32; T];
                for (u, d) in dpt.iter_mut().enumerate() {
                    *d = dot(dyt(t), &qkv[at(s, u, 2, h)..at(s, u, 2, h) + dh]);
                }
                let rsum: f32 = (0..T).map(|u| pb[t * T + u] * dpt[u]).sum();
                for u in 0..T {
                    ds[t][u] = pb[t * T + u] * (dpt[u] - rsum) * scale;
                }
            }
            for t in 0..T {
                // dq_t = sum_u dS[t][u] k_u; dk_t = sum_u dS[u][t] q_u; dv_t = sum_u P[u][t] dy_u.
                for j in 0..dh {
                    let (mut dq, mut dk, mut dv) = (0f32, 0f32, 0f32);
                    for u in 0..T {
                        dq += ds[t][u] * qkv[at(s, u, 1, h) + j];
                        dk += ds[u][t] * qkv[at(s, u, 0, h) + j];
                        dv += pb[u * T + t] * dy[(s * T + u) * w + h * dh + j];
                    }
                    dqkv[at(s, t, 0, h) + j] = dq;
                    dqkv[at(s, t, 1, h) + j] = dk;
                    dqkv[at(s, t, 2, h) + j] = dv;
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// the step

/// The hand-written training step over flat copies of a model's parameters and its optimizer's
/// moments; [`FusedStep::write_back`] puts both back (for checkpoints, snapshots and resume
/// files, which read the `VarMap` and the `Adam`).
pub(crate) struct FusedStep {
    net: Net,
    slots: Vec<Slot>,
    theta: Vec<f32>,
    grad: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    step_t: i32,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Loss weights of (relative, absolute, distance, local path, global path).
    weights: [f64; 5],
    acts: Acts,
}

fn bad(msg: impl std::fmt::Display) -> IgNetError {
    IgNetError::Data(format!("hand-written training step: {msg}"))
}

impl FusedStep {
    /// Copy the parameters of `varmap` (an [`crate::ignet::IgNet`] of `config`) and the moments of
    /// `opt` (its optimizer, possibly restored from a resume file).
    pub(crate) fn new(varmap: &VarMap, config: &IgNetConfig, ablation: Ablation, opt: &Adam) -> Result<Self, IgNetError> {
        let weights = ablation.weights();
        // Which decoders the autograd path trains: the action head always, the others when
        // their loss weighs something.
        let head_weight = |name: &str| -> f64 {
            match name {
                "head_relative" => weights[0],
                "head_absolute" => weights[1],
                "head_distance" => weights[2],
                "head_local_path" => weights[3],
                "head_global_path" => weights[4],
                _ => 1.0,
            }
        };
        let data = varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let (mut slots, mut theta, mut index) = (Vec::new(), Vec::new(), HashMap::new());
        let mut by_id = HashMap::new();
        for name in names {
            let var = &data[name];
            let values = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let head = name.split('.').next().unwrap_or("");
            index.insert(name.clone(), slots.len());
            by_id.insert(var.as_tensor().id(), slots.len());
            slots.push(Slot { name: name.clone(), off: theta.len(), shape: var.dims().to_vec(), len: values.len(), trained: head_weight(head) != 0.0 });
            theta.extend(values);
        }
        drop(data);
        let get = |name: &str, shape: &[usize]| -> Result<usize, IgNetError> {
            let s = index.get(name).map(|&i| &slots[i]).ok_or_else(|| bad(format!("the model has no parameter '{name}'")))?;
            if s.shape != shape {
                return Err(bad(format!("parameter '{name}' has shape {:?}, expected {shape:?}", s.shape)));
            }
            Ok(s.off)
        };
        let lin = |p: &str, inp: usize, out: usize| -> Result<Lin, IgNetError> {
            Ok(Lin { w: get(&format!("{p}.weight"), &[out, inp])?, b: get(&format!("{p}.bias"), &[out])?, inp, out })
        };
        let w = config.width;
        let ln = |p: &str| -> Result<Ln, IgNetError> { Ok(Ln { w: get(&format!("{p}.weight"), &[w])?, b: get(&format!("{p}.bias"), &[w])? }) };
        if config.heads == 0 || w % config.heads != 0 {
            return Err(bad(format!("width {w} is not a multiple of {} heads", config.heads)));
        }
        let blocks = (0..config.depth)
            .map(|i| {
                let p = format!("blocks.{i}");
                Ok(BlockP {
                    ln1: ln(&format!("{p}.ln1"))?,
                    qkv: lin(&format!("{p}.attn.qkv"), w, 3 * w)?,
                    proj: lin(&format!("{p}.attn.proj"), w, w)?,
                    ln2: ln(&format!("{p}.ln2"))?,
                    fc1: lin(&format!("{p}.mlp.fc1"), w, w * config.mlp_ratio)?,
                    fc2: lin(&format!("{p}.mlp.fc2"), w * config.mlp_ratio, w)?,
                })
            })
            .collect::<Result<Vec<_>, IgNetError>>()?;
        let outs = [config.n_actions, 5, 5, 1, N_PATH * 5, N_PATH * 5];
        let heads = HEADS
            .iter()
            .zip(outs)
            .map(|(&(name, input), out)| {
                let inp = if input == HeadInput::CurGoal { 2 * w } else { w };
                Ok((lin(&format!("{name}.fc1"), inp, w)?, lin(&format!("{name}.fc2"), w, out)?))
            })
            .collect::<Result<Vec<_>, IgNetError>>()?;
        let net = Net {
            w,
            heads_n: config.heads,
            dim: config.embed_dim,
            proj: lin("proj", config.embed_dim, w)?,
            act: get("act_token", &[1, 1, w])?,
            type_cur: get("type_cur", &[1, 1, w])?,
            type_goal: get("type_goal", &[1, 1, w])?,
            blocks,
            ln_f: ln("ln_f")?,
            heads,
        };
        // proj, three learned tokens, ln_f, 12 tensors per block, 4 per decoder.
        let expected = 2 + 3 + 2 + 12 * config.depth + 4 * HEADS.len();
        if slots.len() != expected {
            return Err(bad(format!("the model has {} parameter tensors, IG-Net at depth {} has {expected}", slots.len(), config.depth)));
        }
        let n = theta.len();
        let (mut m, mut v) = (vec![0f32; n], vec![0f32; n]);
        let (step_t, moments) = opt.state();
        for (id, mm_, vv) in moments {
            let i = *by_id.get(&id).ok_or_else(|| bad("the optimizer holds a parameter the model does not"))?;
            let s = &slots[i];
            if mm_.len() != s.len || vv.len() != s.len {
                return Err(bad(format!("moments of {} values for '{}' of {}", mm_.len(), s.name, s.len)));
            }
            m[s.off..s.off + s.len].copy_from_slice(&mm_);
            v[s.off..s.off + s.len].copy_from_slice(&vv);
        }
        let (lr, beta1, beta2, eps) = opt.hyper();
        Ok(FusedStep { net, slots, theta, grad: vec![0f32; n], m, v, step_t, lr, beta1, beta2, eps, weights, acts: Acts::default() })
    }

    /// Forward, losses, backward and the Adam update of one batch; the batch's losses.
    pub(crate) fn step(&mut self, batch: &RawBatch) -> Result<LossRow, IgNetError> {
        let row = self.forward_backward(batch)?;
        self.adam();
        Ok(row)
    }

    /// The gradients of the last [`FusedStep::forward_backward`] by parameter name (tests).
    #[cfg(test)]
    fn gradients(&self) -> HashMap<String, Vec<f32>> {
        self.slots.iter().filter(|s| s.trained).map(|s| (s.name.clone(), self.grad[s.off..s.off + s.len].to_vec())).collect()
    }

    pub(crate) fn forward_backward(&mut self, batch: &RawBatch) -> Result<LossRow, IgNetError> {
        let (b, d) = (batch.b, self.net.dim);
        if b == 0 || batch.cur.len() != b * d || batch.goal.len() != b * d {
            return Err(bad(format!("a batch of {b} needs {} embedding values per side, got {} and {}", b * d, batch.cur.len(), batch.goal.len())));
        }
        if self.acts.b != b {
            self.acts = Acts::new(&self.net, b);
        }
        self.forward(batch);
        let row = self.losses_and_output_grads(batch);
        self.backward();
        Ok(row)
    }

    fn forward(&mut self, batch: &RawBatch) {
        let (net, th, a) = (&self.net, &self.theta, &mut self.acts);
        let (b, w, d) = (a.b, net.w, net.dim);
        let r = b * T;
        a.emb[..b * d].copy_from_slice(&batch.cur);
        a.emb[b * d..].copy_from_slice(&batch.goal);
        // Tokens: [ACT, proj(cur) + type_cur, proj(goal) + type_goal], written in place.
        for s in 0..b {
            a.x[s * T * w..s * T * w + w].copy_from_slice(&th[net.act..net.act + w]);
            for (t, ty) in [(1, net.type_cur), (2, net.type_goal)] {
                let o = (s * T + t) * w;
                for i in 0..w {
                    a.x[o + i] = th[net.proj.b + i] + th[ty + i];
                }
            }
        }
        let pw = V::rm(net.proj.w, w, d).t();
        mm(&mut a.x, V::rows_every(w, b, w, T * w), true, &a.emb, V::rm(0, b, d), th, pw);
        mm(&mut a.x, V::rows_every(2 * w, b, w, T * w), true, &a.emb, V::rm(b * d, b, d), th, pw);
        for (bp, ba) in net.blocks.iter().zip(a.blocks.iter_mut()) {
            ln_fwd(&a.x, th, bp.ln1, w, &mut ba.xhat1, &mut ba.rstd1, &mut ba.h1);
            fill_rows(&mut ba.qkv, &th[bp.qkv.b..bp.qkv.b + 3 * w]);
            mm(&mut ba.qkv, V::rm(0, r, 3 * w), true, &ba.h1, V::rm(0, r, w), th, V::rm(bp.qkv.w, 3 * w, w).t());
            attn_fwd(&ba.qkv, b, w, net.heads_n, &mut ba.p, &mut ba.y);
            for row in a.x.chunks_exact_mut(w) {
                for (o, &bv) in row.iter_mut().zip(&th[bp.proj.b..bp.proj.b + w]) {
                    *o += bv;
                }
            }
            mm(&mut a.x, V::rm(0, r, w), true, &ba.y, V::rm(0, r, w), th, V::rm(bp.proj.w, w, w).t());
            ln_fwd(&a.x, th, bp.ln2, w, &mut ba.xhat2, &mut ba.rstd2, &mut ba.h2);
            let hid = bp.fc1.out;
            fill_rows(&mut ba.f1, &th[bp.fc1.b..bp.fc1.b + hid]);
            mm(&mut ba.f1, V::rm(0, r, hid), true, &ba.h2, V::rm(0, r, w), th, V::rm(bp.fc1.w, hid, w).t());
            gelu_slice(&ba.f1, &mut ba.g);
            for row in a.x.chunks_exact_mut(w) {
                for (o, &bv) in row.iter_mut().zip(&th[bp.fc2.b..bp.fc2.b + w]) {
                    *o += bv;
                }
            }
            mm(&mut a.x, V::rm(0, r, w), true, &ba.g, V::rm(0, r, hid), th, V::rm(bp.fc2.w, w, hid).t());
        }
        ln_fwd(&a.x, th, net.ln_f, w, &mut a.xhat_f, &mut a.rstd_f, &mut a.xf);
        for (k, (h1, h2)) in net.heads.iter().enumerate() {
            let input = head_view(HEADS[k].1, b, w);
            fill_rows(&mut a.z[k], &th[h1.b..h1.b + h1.out]);
            mm(&mut a.z[k], V::rm(0, b, h1.out), true, &a.xf, input, th, V::rm(h1.w, h1.out, h1.inp).t());
            gelu_slice(&a.z[k], &mut a.gz[k]);
            fill_rows(&mut a.o[k], &th[h2.b..h2.b + h2.out]);
            mm(&mut a.o[k], V::rm(0, b, h2.out), true, &a.gz[k], V::rm(0, b, h1.out), th, V::rm(h2.w, h2.out, h2.inp).t());
        }
    }

    /// The loss terms (as `losses::losses` defines them) and, in `acts.o`, their gradients with
    /// respect to each decoder's output (zero for a term that weighs nothing).
    fn losses_and_output_grads(&mut self, batch: &RawBatch) -> LossRow {
        let b = batch.b;
        let a = &mut self.acts;
        let n_nav: f32 = batch.nav_mask.iter().sum();
        let nav_den = n_nav.max(1.0) as f64;
        let w = self.weights;
        // Squared-difference terms: (decoder, targets, values per sample, weight, masked).
        let terms: [(usize, &[f32], usize, f64, bool); 5] = [
            (1, &batch.relative, 5, w[0], false),
            (2, &batch.absolute, 5, w[1], false),
            (3, &batch.distance, 1, w[2], true),
            (4, &batch.local_path, N_PATH * 5, w[3], true),
            (5, &batch.global_path, N_PATH * 5, w[4], true),
        ];
        let mut values = [0f64; 5];
        for (ti, &(k, target, per, weight, masked)) in terms.iter().enumerate() {
            let den = if masked { nav_den } else { b as f64 };
            let mut sum = 0f64;
            for s in 0..b {
                let mk = if masked { batch.nav_mask[s] } else { 1.0 };
                for j in 0..per {
                    let diff = a.o[k][s * per + j] - target[s * per + j];
                    sum += (mk * diff * diff) as f64;
                    // d/d out of weight * sum(mask diff^2) / den
                    a.o[k][s * per + j] = (weight * 2.0 * (mk * diff) as f64 / den) as f32;
                }
            }
            values[ti] = sum / den;
        }
        // Cross-entropy of the action logits, masked; its gradient softmax - onehot.
        let na = self.net.heads[0].1.out;
        let mut nll_sum = 0f64;
        for s in 0..b {
            let lg = &mut a.o[0][s * na..(s + 1) * na];
            let m = lg.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let se: f32 = lg.iter().map(|&v| (v - m).exp()).sum();
            let lse = m + se.ln();
            let act = batch.action[s] as usize;
            let mk = batch.nav_mask[s];
            nll_sum += (mk * (lse - lg[act.min(na - 1)])) as f64;
            for (j, v) in lg.iter_mut().enumerate() {
                let p = (*v - lse).exp();
                *v = (mk as f64 * (p as f64 - if j == act { 1.0 } else { 0.0 }) / nav_den) as f32;
            }
        }
        let action = nll_sum / nav_den;
        let mut total = action;
        for (wk, v) in w.iter().zip(values) {
            if *wk != 0.0 {
                total += wk * v;
            }
        }
        LossRow { total, action, relative: values[0], absolute: values[1], distance: values[2], local_path: values[3], global_path: values[4] }
    }

    fn backward(&mut self) {
        let (net, th, a, g) = (&self.net, &self.theta, &mut self.acts, &mut self.grad);
        let (b, w, d) = (a.b, net.w, net.dim);
        let r = b * T;
        let head_w = [1.0, self.weights[0], self.weights[1], self.weights[2], self.weights[3], self.weights[4]];
        a.dxf.fill(0.0);
        for (k, (h1, h2)) in net.heads.iter().enumerate() {
            if head_w[k] == 0.0 {
                continue;
            }
            let (hid, out) = (h1.out, h2.out);
            let d_o = &a.o[k];
            // fc2: dW = dO^T gz, db = colsum dO, dgz = dO W.
            mm(g, V::rm(h2.w, out, hid), false, d_o, V::rm(0, b, out).t(), &a.gz[k], V::rm(0, b, hid));
            colsum(d_o, V::rm(0, b, out), &mut g[h2.b..h2.b + out]);
            let dgz = &mut a.dgz[..b * hid];
            mm(dgz, V::rm(0, b, hid), false, d_o, V::rm(0, b, out), th, V::rm(h2.w, out, hid));
            let dz = &mut a.dz[..b * hid];
            gelu_bwd_slice(&a.z[k], dgz, dz);
            // fc1: dW = dz^T in, db = colsum dz, d in += dz W.
            let input = head_view(HEADS[k].1, b, w);
            mm(g, V::rm(h1.w, hid, h1.inp), false, dz, V::rm(0, b, hid).t(), &a.xf, input);
            colsum(dz, V::rm(0, b, hid), &mut g[h1.b..h1.b + hid]);
            mm(&mut a.dxf, input, true, dz, V::rm(0, b, hid), th, V::rm(h1.w, hid, h1.inp));
        }
        a.dx.fill(0.0);
        ln_bwd(&a.dxf, &a.xhat_f, &a.rstd_f, th, net.ln_f, w, &mut a.dx, g);
        for (bp, ba) in net.blocks.iter().zip(a.blocks.iter()).rev() {
            let hid = bp.fc1.out;
            // MLP: x_out = x1 + fc2(gelu(fc1(ln2(x1)))).
            mm(g, V::rm(bp.fc2.w, w, hid), false, &a.dx, V::rm(0, r, w).t(), &ba.g, V::rm(0, r, hid));
            colsum(&a.dx, V::rm(0, r, w), &mut g[bp.fc2.b..bp.fc2.b + w]);
            let dwide = &mut a.dwide[..r * hid];
            mm(dwide, V::rm(0, r, hid), false, &a.dx, V::rm(0, r, w), th, V::rm(bp.fc2.w, w, hid));
            let df1 = &mut a.df1[..r * hid];
            gelu_bwd_slice(&ba.f1, dwide, df1);
            mm(g, V::rm(bp.fc1.w, hid, w), false, df1, V::rm(0, r, hid).t(), &ba.h2, V::rm(0, r, w));
            colsum(df1, V::rm(0, r, hid), &mut g[bp.fc1.b..bp.fc1.b + hid]);
            mm(&mut a.dh, V::rm(0, r, w), false, df1, V::rm(0, r, hid), th, V::rm(bp.fc1.w, hid, w));
            ln_bwd(&a.dh, &ba.xhat2, &ba.rstd2, th, bp.ln2, w, &mut a.dx, g);
            // Attention: x1 = x + proj(attn(ln1(x))).
            mm(g, V::rm(bp.proj.w, w, w), false, &a.dx, V::rm(0, r, w).t(), &ba.y, V::rm(0, r, w));
            colsum(&a.dx, V::rm(0, r, w), &mut g[bp.proj.b..bp.proj.b + w]);
            mm(&mut a.dy, V::rm(0, r, w), false, &a.dx, V::rm(0, r, w), th, V::rm(bp.proj.w, w, w));
            attn_bwd(&a.dy, &ba.qkv, &ba.p, b, w, net.heads_n, &mut a.dqkv);
            mm(g, V::rm(bp.qkv.w, 3 * w, w), false, &a.dqkv, V::rm(0, r, 3 * w).t(), &ba.h1, V::rm(0, r, w));
            colsum(&a.dqkv, V::rm(0, r, 3 * w), &mut g[bp.qkv.b..bp.qkv.b + 3 * w]);
            mm(&mut a.dh, V::rm(0, r, w), false, &a.dqkv, V::rm(0, r, 3 * w), th, V::rm(bp.qkv.w, 3 * w, w));
            ln_bwd(&a.dh, &ba.xhat1, &ba.rstd1, th, bp.ln1, w, &mut a.dx, g);
        }
        // Tokens: the learned ones sum their rows; the projected ones go through proj (the
        // embeddings are frozen: no gradient for them).
        colsum(&a.dx, V::rows_every(0, b, w, T * w), &mut g[net.act..net.act + w]);
        colsum(&a.dx, V::rows_every(w, b, w, T * w), &mut g[net.type_cur..net.type_cur + w]);
        colsum(&a.dx, V::rows_every(2 * w, b, w, T * w), &mut g[net.type_goal..net.type_goal + w]);
        for s in 0..b {
            a.dp[s * w..(s + 1) * w].copy_from_slice(&a.dx[(s * T + 1) * w..(s * T + 2) * w]);
            a.dp[(b + s) * w..(b + s + 1) * w].copy_from_slice(&a.dx[(s * T + 2) * w..(s * T + 3) * w]);
        }
        mm(g, V::rm(net.proj.w, w, d), false, &a.dp, V::rm(0, 2 * b, w).t(), &a.emb, V::rm(0, 2 * b, d));
        colsum(&a.dp, V::rm(0, 2 * b, w), &mut g[net.proj.b..net.proj.b + w]);
    }

    pub(crate) fn adam(&mut self) {
        self.step_t += 1;
        let c = AdamConsts::at_step(self.lr, self.beta1, self.beta2, self.eps, self.step_t);
        for s in self.slots.iter().filter(|s| s.trained) {
            let r = s.off..s.off + s.len;
            adam_update(&mut self.theta[r.clone()], &self.grad[r.clone()], &mut self.m[r.clone()], &mut self.v[r], c);
        }
    }

    /// Put the parameters into `varmap` and the moments and step count into `opt`.
    pub(crate) fn write_back(&self, varmap: &VarMap, opt: &mut Adam) -> Result<(), IgNetError> {
        let data = varmap.data().lock().expect("varmap lock");
        let mut by_id = HashMap::new();
        for s in &self.slots {
            let var = data.get(&s.name).ok_or_else(|| bad(format!("parameter '{}' left the model", s.name)))?;
            var.set(&Tensor::from_slice(&self.theta[s.off..s.off + s.len], s.shape.as_slice(), &Device::Cpu)?)?;
            by_id.insert(var.as_tensor().id(), s);
        }
        opt.restore(self.step_t, |id| by_id.get(&id).map(|s| (self.m[s.off..s.off + s.len].to_vec(), self.v[s.off..s.off + s.len].to_vec())))
            .map_err(bad)
    }
}

/// The rows of the final tokens a decoder reads, as a view into `xf` (b T, w).
fn head_view(input: HeadInput, b: usize, w: usize) -> V {
    match input {
        HeadInput::Act => V::rows_every(0, b, w, T * w),
        HeadInput::Cur => V::rows_every(w, b, w, T * w),
        HeadInput::CurGoal => V::rows_every(w, b, 2 * w, T * w),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ignet::losses::losses;
    use crate::ignet::model::{seeded_init, IgNet};
    use crate::ignet::train::{synthetic_data, Sampler, TrainConfig};
    use candle_core::DType;
    use candle_nn::VarBuilder;

    fn model(cfg: &IgNetConfig, seed: u64) -> (VarMap, IgNet) {
        let vm = VarMap::new();
        let m = IgNet::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), cfg).unwrap();
        seeded_init(&vm, seed, &Device::Cpu).unwrap();
        (vm, m)
    }

    fn max_abs(v: &[f32]) -> f32 {
        v.iter().fold(0f32, |m, x| m.max(x.abs()))
    }

    /// The losses and every parameter's gradient equal candle's autograd of `IgNet::forward` +
    /// `losses` on the same batch, for every ablation and two shapes of model; the parameters
    /// the hand-written step trains are exactly those autograd gives a gradient.
    #[test]
    fn losses_and_gradients_match_autograd_for_every_ablation() {
        let dim = 24;
        let data = synthetic_data(dim, 12, 40, 4);
        let shapes = [IgNetConfig::tiny(dim), IgNetConfig { encoder: "test".into(), embed_dim: dim, width: 48, depth: 1, heads: 6, mlp_ratio: 3, n_actions: 3 }];
        for cfg in &shapes {
            for ablation in [Ablation::None, Ablation::Aux, Ablation::Position, Ablation::PathDist] {
                let tc = TrainConfig { ablation, pos_noise: 0.1, ..TrainConfig::paper() };
                let (vm, m) = model(cfg, 11);
                let mut sampler = Sampler::new(&data, &tc, &Device::Cpu).unwrap();
                let batch = sampler.batch_raw(12);
                let nav: f32 = batch.nav_mask.iter().sum();
                assert!(nav > 0.0 && nav < 12.0, "the batch mixes both kinds of sample");
                let (cur, goal, targets) = batch.clone().tensors(&Device::Cpu).unwrap();
                let l = losses(&m.forward(&cur, &goal).unwrap(), &targets, ablation).unwrap();
                let grads = l.total.backward().unwrap();
                let opt = Adam::new(vm.all_vars(), 1e-3).unwrap();
                let mut fused = FusedStep::new(&vm, cfg, ablation, &opt).unwrap();
                let row = fused.forward_backward(&batch).unwrap();
                for (name, (a, b)) in LossRow::NAMES.iter().zip(row.values().iter().zip(l.row().unwrap().values())) {
                    assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{ablation:?} {name}: {a} vs autograd {b}");
                }
                let ours = fused.gradients();
                let data = vm.data().lock().unwrap();
                let mut with_grad = 0;
                for (name, var) in data.iter() {
                    let Some(gc) = grads.get(var.as_tensor()) else {
                        assert!(!ours.contains_key(name), "{ablation:?}: {name} is trained here but gets no gradient from autograd");
                        continue;
                    };
                    with_grad += 1;
                    let gc: Vec<f32> = gc.flatten_all().unwrap().to_vec1().unwrap();
                    let gf = ours.get(name).unwrap_or_else(|| panic!("{ablation:?}: no gradient for {name}"));
                    let scale = max_abs(&gc).max(1e-3);
                    let diff = max_abs(&gc.iter().zip(gf).map(|(a, b)| a - b).collect::<Vec<_>>());
                    assert!(diff <= 2e-4 * scale, "{ablation:?} {name}: max difference {diff} for gradients up to {scale}");
                }
                assert_eq!(with_grad, ours.len(), "{ablation:?}");
            }
        }
    }

    /// Steps of the hand-written path and of autograd + Adam from the same start follow the
    /// same losses, and `write_back` hands the weights and moments to the `VarMap` and `Adam`
    /// (a fresh step built from them continues exactly where the first one stood).
    #[test]
    fn steps_follow_autograd_and_write_back_round_trips() {
        let dim = 16;
        let cfg = IgNetConfig::tiny(dim);
        let data = synthetic_data(dim, 10, 30, 2);
        let tc = TrainConfig { lr: 1e-3, ..TrainConfig::paper() };
        let (vm_a, m_a) = model(&cfg, 5);
        let (vm_f, _) = model(&cfg, 5);
        let mut opt_a = Adam::new(vm_a.all_vars(), tc.lr).unwrap();
        let mut opt_f = Adam::new(vm_f.all_vars(), tc.lr).unwrap();
        let mut s_a = Sampler::new(&data, &tc, &Device::Cpu).unwrap();
        let mut s_f = Sampler::new(&data, &tc, &Device::Cpu).unwrap();
        let mut fused = FusedStep::new(&vm_f, &cfg, tc.ablation, &opt_f).unwrap();
        for i in 0..8 {
            let (c, g, t) = s_a.batch(8).unwrap();
            let l = losses(&m_a.forward(&c, &g).unwrap(), &t, tc.ablation).unwrap();
            opt_a.step(&l.total.backward().unwrap()).unwrap();
            let ours = fused.step(&s_f.batch_raw(8)).unwrap();
            let theirs = l.row().unwrap().total;
            assert!((ours.total - theirs).abs() <= 1e-3 * theirs.abs().max(1.0), "step {i}: {} vs {theirs}", ours.total);
        }
        fused.write_back(&vm_f, &mut opt_f).unwrap();
        let again = FusedStep::new(&vm_f, &cfg, tc.ablation, &opt_f).unwrap();
        assert_eq!(again.theta, fused.theta);
        assert_eq!(again.m, fused.m);
        assert_eq!(again.v, fused.v);
        assert_eq!(again.step_t, 8);
        let w: Vec<f32> = vm_f.data().lock().unwrap()["blocks.0.attn.qkv.weight"].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let slot = fused.slots.iter().find(|s| s.name == "blocks.0.attn.qkv.weight").unwrap();
        assert_eq!(w, fused.theta[slot.off..slot.off + slot.len]);
    }

    #[test]
    fn a_model_of_another_shape_is_refused() {
        let (vm, _) = model(&IgNetConfig::tiny(16), 1);
        let opt = Adam::new(vm.all_vars(), 1e-3).unwrap();
        let e = FusedStep::new(&vm, &IgNetConfig { width: 64, ..IgNetConfig::tiny(16) }, Ablation::None, &opt).err().unwrap().to_string();
        assert!(e.contains("shape"), "{e}");
    }
}
