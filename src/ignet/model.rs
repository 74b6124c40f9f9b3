//! The IG-Net fusion transformer and its decoders (sec. 4.3, Figure 3).
//!
//! The paper fixes the data flow (frozen encoder on the current and goal images, embeddings
//! concatenated, transformer, position / path / distance / action decoders) but not the sizes.
//! Our choices, recorded in every checkpoint's config:
//! - tokens: `[ACT, cur, goal]`: a learned action/query token, then each frozen embedding
//!   projected to `width` plus a learned type embedding (current / goal);
//! - a pre-LayerNorm transformer encoder, `depth` 3, `width` 192, 8 heads, MLP ratio 2, GELU
//!   (tanh form). Sized for the 30-minute budget of 100 epochs on one core: 1.41 M parameters,
//!   16.4 ms of CPU per training step against 36.1 ms for width 256 / depth 4 / ratio 4 (3.96 M)
//!   once every layer is trained (`vloc bench ignet --width 256 --depth 4 --mlp-ratio 4`);
//!   three tokens carry little that a wider model would need;
//! - heads (two-layer MLPs): action (3 logits), distance (1), local path and global path
//!   (`N_path` x (x, y, z, cos, sin)) read the ACT token; relative pose reads the current and
//!   goal tokens concatenated; absolute pose reads the current token.

use super::targets::N_PATH;
use candle_core::{DType, Device, Module, Result, Tensor, D};
use super::ops::{gelu, layer_norm, softmax_last_dim, LayerNorm};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IgNetConfig {
    /// Name of the frozen encoder whose embeddings the model reads (e.g. `efficientnet-lite0`).
    pub encoder: String,
    /// Dimension of the encoder's embeddings.
    pub embed_dim: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
    pub n_actions: usize,
}

impl IgNetConfig {
    pub const DEFAULT_WIDTH: usize = 192;
    pub const DEFAULT_DEPTH: usize = 3;
    pub const DEFAULT_HEADS: usize = 8;
    pub const DEFAULT_MLP_RATIO: usize = 2;

    /// The configuration used for the comparison runs (see the module docs for why).
    pub fn vloc_default(encoder: &str, embed_dim: usize) -> Self {
        Self {
            encoder: encoder.to_string(),
            embed_dim,
            width: Self::DEFAULT_WIDTH,
            depth: Self::DEFAULT_DEPTH,
            heads: Self::DEFAULT_HEADS,
            mlp_ratio: Self::DEFAULT_MLP_RATIO,
            n_actions: 3,
        }
    }

    /// A small configuration for tests.
    pub fn tiny(embed_dim: usize) -> Self {
        Self { encoder: "test".into(), embed_dim, width: 32, depth: 2, heads: 4, mlp_ratio: 2, n_actions: 3 }
    }
}

/// A linear layer computed as `y = (W x^T)^T + b` instead of candle's `x W^T + b`.
///
/// Same weights (`weight` (out, in), `bias` (out)), same products, bit-identical outputs. Why:
/// gemm makes a row-major destination column-major by swapping the operands, so `x W^T` becomes
/// `W x^T` with `W` as its left operand in row-major order, which gemm re-packs (a strided
/// copy of the whole weight matrix) on every call. With only B x 3 = 48 rows of activations,
/// that packing cost more than the multiply. Written as `(W x^T)^T`, the swap hands gemm `x`
/// as the operand to pack: 48 rows instead of 256-1280. Measured per 48x256 @ 256x768 product
/// (1 thread, forward + backward): 3.0 -> 1.8 ms of CPU.
struct Linear {
    weight: Tensor,
    bias: Tensor,
}

fn linear(input: usize, out: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear(input, out, vb)?;
    let bias = l.bias().cloned().ok_or_else(|| candle_core::Error::Msg("linear without bias".into()))?;
    Ok(Linear { weight: l.weight().clone(), bias })
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let k = *dims.last().expect("linear input has a feature dim");
        let rows = x.elem_count() / k.max(1);
        let x2 = if x.is_contiguous() { x.reshape((rows, k))? } else { x.contiguous()?.reshape((rows, k))? };
        let y = self.weight.matmul(&x2.t()?)?.t()?.broadcast_add(&self.bias)?;
        let mut out = dims;
        *out.last_mut().expect("non-empty") = self.weight.dim(0)?;
        y.reshape(out)
    }
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl Attention {
    fn new(vb: VarBuilder, width: usize, heads: usize) -> Result<Self> {
        Ok(Self { qkv: linear(width, 3 * width, vb.pp("qkv"))?, proj: linear(width, width, vb.pp("proj"))?, heads })
    }
}

impl Module for Attention {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, w) = x.dims3()?;
        let dh = w / self.heads;
        // (b, t, 3, heads, dh) -> (3, b, heads, t, dh)
        let qkv = self.qkv.forward(x)?.reshape((b, t, 3, self.heads, dh))?.permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let att = (q.matmul(&k.t()?)? / (dh as f64).sqrt())?;
        let att = softmax_last_dim(&att)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, t, w))?;
        self.proj.forward(&y)
    }
}

struct Block {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Block {
    fn new(vb: VarBuilder, c: &IgNetConfig) -> Result<Self> {
        Ok(Self {
            ln1: layer_norm(c.width, 1e-5, vb.pp("ln1"))?,
            attn: Attention::new(vb.pp("attn"), c.width, c.heads)?,
            ln2: layer_norm(c.width, 1e-5, vb.pp("ln2"))?,
            fc1: linear(c.width, c.width * c.mlp_ratio, vb.pp("mlp.fc1"))?,
            fc2: linear(c.width * c.mlp_ratio, c.width, vb.pp("mlp.fc2"))?,
        })
    }
}

impl Module for Block {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.ln1.forward(x)?)?)?;
        let h = self.fc2.forward(&gelu(&self.fc1.forward(&self.ln2.forward(&x)?)?)?)?;
        x + h
    }
}

/// A two-layer MLP decoder.
struct Head {
    fc1: Linear,
    fc2: Linear,
}

impl Head {
    fn new(vb: VarBuilder, input: usize, hidden: usize, out: usize) -> Result<Self> {
        Ok(Self { fc1: linear(input, hidden, vb.pp("fc1"))?, fc2: linear(hidden, out, vb.pp("fc2"))? })
    }
}

impl Module for Head {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu(&self.fc1.forward(x)?)?)
    }
}

/// Everything IG-Net predicts for a batch of (current, goal) pairs.
#[derive(Debug)]
pub struct IgNetOutput {
    /// (B, n_actions) logits: forward, turn left, turn right.
    pub action: Tensor,
    /// (B, 5): goal relative to current, (x, y, z, cos, sin).
    pub relative: Tensor,
    /// (B, 5): absolute pose of the current image.
    pub absolute: Tensor,
    /// (B,): navigation distance.
    pub distance: Tensor,
    /// (B, N_path, 5).
    pub local_path: Tensor,
    /// (B, N_path, 5).
    pub global_path: Tensor,
}

pub struct IgNet {
    pub config: IgNetConfig,
    proj: Linear,
    act_token: Tensor,
    type_cur: Tensor,
    type_goal: Tensor,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    head_action: Head,
    head_relative: Head,
    head_absolute: Head,
    head_distance: Head,
    head_local: Head,
    head_global: Head,
}

impl IgNet {
    pub fn new(vb: VarBuilder, config: &IgNetConfig) -> Result<Self> {
        let w = config.width;
        if config.heads == 0 || w % config.heads != 0 {
            candle_core::bail!("IG-Net width {w} must be a multiple of heads {}", config.heads);
        }
        let tok = |name: &str| vb.get_with_hints((1, 1, w), name, candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 });
        Ok(Self {
            config: config.clone(),
            proj: linear(config.embed_dim, w, vb.pp("proj"))?,
            act_token: tok("act_token")?,
            type_cur: tok("type_cur")?,
            type_goal: tok("type_goal")?,
            blocks: (0..config.depth).map(|i| Block::new(vb.pp("blocks").pp(i), config)).collect::<Result<_>>()?,
            ln_f: layer_norm(w, 1e-5, vb.pp("ln_f"))?,
            head_action: Head::new(vb.pp("head_action"), w, w, config.n_actions)?,
            head_relative: Head::new(vb.pp("head_relative"), 2 * w, w, 5)?,
            head_absolute: Head::new(vb.pp("head_absolute"), w, w, 5)?,
            head_distance: Head::new(vb.pp("head_distance"), w, w, 1)?,
            head_local: Head::new(vb.pp("head_local_path"), w, w, N_PATH * 5)?,
            head_global: Head::new(vb.pp("head_global_path"), w, w, N_PATH * 5)?,
        })
    }

    /// `current`, `goal`: (B, embed_dim) frozen encoder embeddings.
    pub fn forward(&self, current: &Tensor, goal: &Tensor) -> Result<IgNetOutput> {
        let (b, d) = current.dims2()?;
        if d != self.config.embed_dim || goal.dims2()? != (b, d) {
            candle_core::bail!(
                "IG-Net expects (B, {}) current and goal embeddings, got {:?} and {:?}",
                self.config.embed_dim,
                current.dims(),
                goal.dims()
            );
        }
        let w = self.config.width;
        let cur = self.proj.forward(current)?.unsqueeze(1)?.broadcast_add(&self.type_cur)?;
        let gl = self.proj.forward(goal)?.unsqueeze(1)?.broadcast_add(&self.type_goal)?;
        let act = self.act_token.broadcast_as((b, 1, w))?;
        let mut x = Tensor::cat(&[&act, &cur, &gl], 1)?;
        for blk in &self.blocks {
            x = blk.forward(&x)?;
        }
        let x = self.ln_f.forward(&x)?;
        let t_act = x.get_on_dim(1, 0)?;
        let t_cur = x.get_on_dim(1, 1)?;
        let t_goal = x.get_on_dim(1, 2)?;
        Ok(IgNetOutput {
            action: self.head_action.forward(&t_act)?,
            relative: self.head_relative.forward(&Tensor::cat(&[&t_cur, &t_goal], D::Minus1)?)?,
            absolute: self.head_absolute.forward(&t_cur)?,
            distance: self.head_distance.forward(&t_act)?.squeeze(1)?,
            local_path: self.head_local.forward(&t_act)?.reshape((b, N_PATH, 5))?,
            global_path: self.head_global.forward(&t_act)?.reshape((b, N_PATH, 5))?,
        })
    }
}

/// Deterministic initialisation: candle's CPU RNG cannot be seeded, so every variable of a
/// freshly built model is overwritten from a seeded generator, in name order. Linear weights
/// get PyTorch's default U(-1/sqrt(fan_in), 1/sqrt(fan_in)); linear biases 0; LayerNorms 1 and 0;
/// learned tokens N(0, 0.02).
pub fn seeded_init(varmap: &candle_nn::VarMap, seed: u64, device: &Device) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let data = varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let is_norm = name.contains("ln");
        let values: Vec<f32> = if name.ends_with("_token") || name.contains("type_") {
            (0..n)
                .map(|_| {
                    // Box-Muller
                    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
                    (0.02 * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
                })
                .collect()
        } else if is_norm {
            vec![if name.ends_with("weight") { 1.0 } else { 0.0 }; n]
        } else if name.ends_with("weight") {
            let fan_in = *shape.dims().last().unwrap_or(&1) as f64;
            let bound = 1.0 / fan_in.sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
        } else {
            vec![0.0; n]
        };
        var.set(&Tensor::from_vec(values, shape, device)?.to_dtype(DType::F32)?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(seed: u64) -> (candle_nn::VarMap, IgNet) {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let m = IgNet::new(vb, &IgNetConfig::tiny(12)).unwrap();
        seeded_init(&vm, seed, &dev).unwrap();
        (vm, m)
    }

    #[test]
    fn shapes_and_batch_independence() {
        let (_, m) = build(1);
        let dev = Device::Cpu;
        let cur = Tensor::randn(0f32, 1.0, (4, 12), &dev).unwrap();
        let goal = Tensor::randn(0f32, 1.0, (4, 12), &dev).unwrap();
        let o = m.forward(&cur, &goal).unwrap();
        assert_eq!(o.action.dims(), &[4, 3]);
        assert_eq!(o.relative.dims(), &[4, 5]);
        assert_eq!(o.distance.dims(), &[4]);
        assert_eq!(o.global_path.dims(), &[4, 5, 5]);
        // Row 2 alone gives the same outputs as row 2 of the batch.
        let one = m.forward(&cur.narrow(0, 2, 1).unwrap(), &goal.narrow(0, 2, 1).unwrap()).unwrap();
        let a: Vec<f32> = o.relative.get(2).unwrap().to_vec1().unwrap();
        let b: Vec<f32> = one.relative.get(0).unwrap().to_vec1().unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
        assert!(m.forward(&cur, &goal.narrow(1, 0, 6).unwrap()).is_err());
    }

    /// Every parameter gets a non-zero gradient from the outputs (candle-nn's fused layer norm
    /// and softmax have no backward: with them only the heads were trained).
    #[test]
    fn every_parameter_receives_a_gradient() {
        let (vm, m) = build(3);
        let dev = Device::Cpu;
        let cur = Tensor::randn(0f32, 1.0, (4, 12), &dev).unwrap();
        let goal = Tensor::randn(0f32, 1.0, (4, 12), &dev).unwrap();
        let o = m.forward(&cur, &goal).unwrap();
        // A loss that depends on every output, with non-symmetric weights.
        let c = |t: &Tensor| -> Tensor {
            let n = t.elem_count();
            let w = Tensor::arange(0f32, n as f32, &dev).unwrap().affine(0.37, -1.0).unwrap().sin().unwrap();
            (t.flatten_all().unwrap() * w).unwrap().sum_all().unwrap()
        };
        let loss = [&o.action, &o.relative, &o.absolute, &o.distance, &o.local_path, &o.global_path]
            .iter()
            .map(|t| c(t))
            .reduce(|a, b| (a + b).unwrap())
            .unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        let mut missing = Vec::new();
        for (name, var) in data.iter() {
            let ok = grads
                .get(var.as_tensor())
                .map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)
                .unwrap_or(false);
            if !ok {
                missing.push(name.clone());
            }
        }
        missing.sort();
        assert!(missing.is_empty(), "parameters without gradient: {missing:?}");
    }

    #[test]
    fn seeded_init_is_deterministic() {
        let (a, _) = build(7);
        let (b, _) = build(7);
        let (c, _) = build(8);
        let get = |vm: &candle_nn::VarMap, k: &str| -> Vec<f32> {
            vm.data().lock().unwrap()[k].as_tensor().flatten_all().unwrap().to_vec1().unwrap()
        };
        let k = "blocks.0.attn.qkv.weight";
        assert_eq!(get(&a, k), get(&b, k));
        assert_ne!(get(&a, k), get(&c, k));
        assert!(get(&a, "blocks.1.ln2.weight").iter().all(|&v| v == 1.0));
    }
}
