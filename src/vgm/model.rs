//! The VGM network (Kwon et al. 2021, sec. 3.2-3.3, Figure 2) over frozen-encoder embeddings.
//!
//! Data flow as published: every node's embedding, with a sinusoidal encoding of the time since
//! the node was last visited added, is concatenated with the goal embedding and projected
//! (`feature_embedding`); graph convolutions over `D^-1/2 (A + I) D^-1/2` mix the nodes (3
//! layers, ReLU); the time encoding is added again; two attention blocks (a transformer decoder
//! layer each: multi-head attention over the nodes, residual, LayerNorm, feed-forward, residual,
//! LayerNorm) read the graph with the current view's embedding and with the goal's as queries;
//! the two contexts feed the policy head (3 logits: forward, turn left, turn right).
//!
//! Differences from the published model, all forced by the setting or the CPU budget:
//! - embeddings: the frozen EfficientNet-Lite0 (1280-d) of the rest of vloc, projected by one
//!   learned linear layer (`embed`) to the width, instead of VGM's own ResNet-18 trained
//!   unsupervised (64x64 RGB-D; IG-Net masks the depth). Node creation compares the frozen
//!   embeddings themselves (unit length, cosine), as VGM compares its encoder's;
//! - width 64 (VGM: 512), 4 heads, feed-forward 2 x width;
//! - the policy is a two-layer MLP over the two contexts: VGM's recurrent policy (an LSTM fed
//!   the contexts and the previous action), trained by imitation and then PPO, is replaced by
//!   offline imitation of the expert's actions without recurrence (the graph is the memory);
//! - the time encoding is added after `embed` (at the width) instead of to the 512-d embedding.

use crate::ignet::ops::{layer_norm, softmax_last_dim, LayerNorm};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VgmConfig {
    /// Name of the frozen encoder whose embeddings the model reads.
    pub encoder: String,
    pub embed_dim: usize,
    pub width: usize,
    pub heads: usize,
    pub gcn_layers: usize,
    pub n_actions: usize,
    /// Node creation threshold the model was trained with (cosine similarity).
    pub th: f32,
    /// Node cap of the graph memory.
    pub max_nodes: usize,
}

impl VgmConfig {
    pub const DEFAULT_WIDTH: usize = 64;
    /// IG-Net A.2: VGM's default `th`.
    pub const DEFAULT_TH: f32 = 0.75;
    /// IG-Net A.2: the tuned `th` (looser node creation).
    pub const PAPER_TUNED_TH: f32 = 0.85;
    pub const DEFAULT_MAX_NODES: usize = 400;

    pub fn vloc_default(encoder: &str, embed_dim: usize, th: f32) -> Self {
        VgmConfig { encoder: encoder.into(), embed_dim, width: Self::DEFAULT_WIDTH, heads: 4, gcn_layers: 3, n_actions: 3, th, max_nodes: Self::DEFAULT_MAX_NODES }
    }

    pub fn tiny(embed_dim: usize, th: f32) -> Self {
        VgmConfig { encoder: "test".into(), embed_dim, width: 16, heads: 2, gcn_layers: 2, n_actions: 3, th, max_nodes: 64 }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.width == 0 || self.heads == 0 || self.width % self.heads != 0 || self.width % 2 != 0 {
            return Err(format!("width {} and heads {}: both positive, the width even and a multiple of the heads", self.width, self.heads));
        }
        if self.embed_dim == 0 || self.n_actions == 0 || self.gcn_layers == 0 || self.max_nodes == 0 {
            return Err("embedding dimension, actions, graph layers and the node cap must be positive".into());
        }
        if !(self.th.is_finite() && (-1.0..=1.0).contains(&self.th)) {
            return Err(format!("th {}: expected a cosine similarity in [-1, 1]", self.th));
        }
        Ok(())
    }
}

/// One batch of graph snapshots. `rows` are the distinct embeddings the batch reads; nodes,
/// current and goal views index into them. Shapes: B samples, N nodes (padded).
pub struct GraphBatch {
    /// (U, embed_dim) frozen embeddings.
    pub rows: Tensor,
    /// (B * N) u32 row of each node slot (padding: any valid row).
    pub node_rows: Tensor,
    /// (B) u32.
    pub cur_rows: Tensor,
    /// (B) u32.
    pub goal_rows: Tensor,
    /// (B, N, width) time encoding of each node (zero on padding).
    pub time_enc: Tensor,
    /// (B, N, N) normalised adjacency (zero rows and columns on padding).
    pub adj: Tensor,
    /// (B, 1, 1, N): 0 on nodes, -1e9 on padding (added to the attention scores).
    pub mask_bias: Tensor,
    pub b: usize,
    pub n: usize,
}

/// The sinusoidal encoding of `t` at `width` dims (Vaswani et al.; VGM's time embedding).
pub fn time_encoding(t: f32, width: usize, out: &mut [f32]) {
    for k in 0..width / 2 {
        let f = t / 10000f32.powf(2.0 * k as f32 / width as f32);
        out[2 * k] = f.sin();
        out[2 * k + 1] = f.cos();
    }
}

/// A linear layer over the last dim of any input, as one 2-d product: candle's `Linear` on a
/// 3-d input multiplies B small matrices against a broadcast weight (a batched gemm of B calls
/// forward and backward), which cost more than the arithmetic at VGM's sizes.
fn lin(l: &Linear, x: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let k = *dims.last().expect("linear input has a feature dim");
    let rows = x.elem_count() / k.max(1);
    let y = l.forward(&x.reshape((rows, k))?)?;
    let mut out = dims;
    *out.last_mut().expect("non-empty") = y.dim(1)?;
    y.reshape(out)
}

/// A graph convolution layer (Kipf and Welling): `H' = ReLU((A_hat H) W^T + b)`.
pub struct GraphConv {
    lin: Linear,
}

impl GraphConv {
    pub fn new(vb: VarBuilder, width: usize) -> Result<Self> {
        Ok(GraphConv { lin: candle_nn::linear(width, width, vb)? })
    }
    /// `adj` (B, N, N), `h` (B, N, width).
    pub fn forward(&self, adj: &Tensor, h: &Tensor) -> Result<Tensor> {
        lin(&self.lin, &adj.matmul(h)?)?.relu()
    }
}

/// A transformer decoder layer with one query (post-LayerNorm, as PyTorch's default that VGM's
/// `Attblock` uses).
struct AttBlock {
    q: Linear,
    k: Linear,
    v: Linear,
    proj: Linear,
    ln1: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ln2: LayerNorm,
    heads: usize,
}

impl AttBlock {
    fn new(vb: VarBuilder, width: usize, heads: usize) -> Result<Self> {
        Ok(AttBlock {
            q: candle_nn::linear(width, width, vb.pp("q"))?,
            k: candle_nn::linear(width, width, vb.pp("k"))?,
            v: candle_nn::linear(width, width, vb.pp("v"))?,
            proj: candle_nn::linear(width, width, vb.pp("proj"))?,
            ln1: layer_norm(width, 1e-5, vb.pp("ln1"))?,
            fc1: candle_nn::linear(width, 2 * width, vb.pp("fc1"))?,
            fc2: candle_nn::linear(2 * width, width, vb.pp("fc2"))?,
            ln2: layer_norm(width, 1e-5, vb.pp("ln2"))?,
            heads,
        })
    }

    /// `query` (B, w), `ctx` (B, N, w), `mask_bias` (B, 1, 1, N) -> (B, w).
    fn forward(&self, query: &Tensor, ctx: &Tensor, mask_bias: &Tensor) -> Result<Tensor> {
        let (b, n, w) = ctx.dims3()?;
        let (h, dh) = (self.heads, w / self.heads);
        let q = self.q.forward(query)?.reshape((b, h, 1, dh))?;
        let k = lin(&self.k, ctx)?.reshape((b, n, h, dh))?.transpose(1, 2)?.contiguous()?;
        let v = lin(&self.v, ctx)?.reshape((b, n, h, dh))?.transpose(1, 2)?.contiguous()?;
        let scores = (q.matmul(&k.t()?)? / (dh as f64).sqrt())?.broadcast_add(mask_bias)?;
        let att = softmax_last_dim(&scores)?;
        let y = att.matmul(&v)?.reshape((b, w))?;
        let x = self.ln1.forward(&(query + self.proj.forward(&y)?)?)?;
        let f = self.fc2.forward(&self.fc1.forward(&x)?.relu()?)?;
        self.ln2.forward(&(x + f)?)
    }
}

pub struct Vgm {
    pub config: VgmConfig,
    embed: Linear,
    fe1: Linear,
    fe2: Linear,
    gcn: Vec<GraphConv>,
    curr_dec: AttBlock,
    goal_dec: AttBlock,
    pi1: Linear,
    pi2: Linear,
}

impl Vgm {
    pub fn new(vb: VarBuilder, c: &VgmConfig) -> Result<Self> {
        c.validate().map_err(candle_core::Error::Msg)?;
        let w = c.width;
        Ok(Vgm {
            config: c.clone(),
            embed: candle_nn::linear(c.embed_dim, w, vb.pp("embed"))?,
            fe1: candle_nn::linear(2 * w, w, vb.pp("feature_embedding.fc1"))?,
            fe2: candle_nn::linear(w, w, vb.pp("feature_embedding.fc2"))?,
            gcn: (0..c.gcn_layers).map(|i| GraphConv::new(vb.pp("gcn").pp(i), w)).collect::<Result<_>>()?,
            curr_dec: AttBlock::new(vb.pp("curr_decoder"), w, c.heads)?,
            goal_dec: AttBlock::new(vb.pp("goal_decoder"), w, c.heads)?,
            pi1: candle_nn::linear(2 * w, w, vb.pp("policy.fc1"))?,
            pi2: candle_nn::linear(w, c.n_actions, vb.pp("policy.fc2"))?,
        })
    }

    /// (B, n_actions) action logits.
    pub fn forward(&self, g: &GraphBatch) -> Result<Tensor> {
        let w = self.config.width;
        let e = self.embed.forward(&g.rows)?;
        let nodes = e.index_select(&g.node_rows, 0)?.reshape((g.b, g.n, w))?;
        let cur = e.index_select(&g.cur_rows, 0)?;
        let goal = e.index_select(&g.goal_rows, 0)?;
        let x = (nodes + &g.time_enc)?;
        let goal_b = goal.unsqueeze(1)?.broadcast_as((g.b, g.n, w))?;
        let mut h = lin(&self.fe2, &lin(&self.fe1, &Tensor::cat(&[&x, &goal_b], D::Minus1)?)?.relu()?)?;
        for l in &self.gcn {
            h = l.forward(&g.adj, &h)?;
        }
        let ctx = (h + &g.time_enc)?;
        let c = self.curr_dec.forward(&cur, &ctx, &g.mask_bias)?;
        let gc = self.goal_dec.forward(&goal, &ctx, &g.mask_bias)?;
        self.pi2.forward(&self.pi1.forward(&Tensor::cat(&[&c, &gc], D::Minus1)?)?.relu()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// One graph convolution on a 3-node path with hand-set weights, against the product
    /// computed by hand.
    #[test]
    fn graph_convolution_matches_a_hand_computed_graph() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let conv = GraphConv::new(VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("g"), 2).unwrap();
        {
            let data = vm.data().lock().unwrap();
            // W = [[1, 0], [1, -1]] (out x in), b = [0, 0.5].
            data["g.weight"].set(&Tensor::new(&[[1f32, 0.0], [1.0, -1.0]], &dev).unwrap()).unwrap();
            data["g.bias"].set(&Tensor::new(&[0f32, 0.5], &dev).unwrap()).unwrap();
        }
        // Path 0-1-2, H = [[1, 0], [0, 1], [2, 2]].
        let adj = crate::vgm::graph::normalized_adjacency(3, &[(0, 1), (1, 2)]);
        let adj = Tensor::from_vec(adj, (1, 3, 3), &dev).unwrap();
        let h = Tensor::new(&[[[1f32, 0.0], [0.0, 1.0], [2.0, 2.0]]], &dev).unwrap();
        let out: Vec<Vec<f32>> = conv.forward(&adj, &h).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
        // A_hat = [[1/2, 1/sqrt6, 0], [1/sqrt6, 1/3, 1/sqrt6], [0, 1/sqrt6, 1/2]].
        let s = 1.0 / 6f32.sqrt();
        let ah = [[0.5 * 1.0, 0.5 * 0.0 + s], [s + 2.0 * s, 1.0 / 3.0 + 2.0 * s], [1.0, s + 1.0]];
        // A_hat H rows: [0.5, s], [3s, 1/3 + 2s], [1, 1 + s]; then W, b, ReLU.
        let want: Vec<[f32; 2]> = ah.iter().map(|r| [r[0].max(0.0), (r[0] - r[1] + 0.5).max(0.0)]).collect();
        for (o, w) in out.iter().zip(&want) {
            assert!((o[0] - w[0]).abs() < 1e-6 && (o[1] - w[1]).abs() < 1e-6, "{out:?} vs {want:?}");
        }
        // Row 2: 1 - (1 + s) + 0.5 = 0.5 - s > 0; row 1: 3s - 1/3 - 2s + 0.5 = s + 1/6.
        assert!((out[2][1] - (0.5 - s)).abs() < 1e-6 && (out[1][1] - (s + 1.0 / 6.0)).abs() < 1e-6);
    }

    #[test]
    fn time_encoding_is_sinusoidal() {
        let mut v = [0f32; 4];
        time_encoding(3.0, 4, &mut v);
        assert!((v[0] - 3f32.sin()).abs() < 1e-6 && (v[1] - 3f32.cos()).abs() < 1e-6);
        assert!((v[2] - (3.0f32 / 100.0).sin()).abs() < 1e-6 && (v[3] - (0.03f32).cos()).abs() < 1e-6);
    }
}
