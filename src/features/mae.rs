//! The MAE (He et al.) ViT encoder, as IG-Net uses it: Hugging Face `ViTMAEModel` /
//! `ViTMAEForPreTraining` key names (`vit.` prefix optional):
//! `embeddings.{cls_token, position_embeddings, patch_embeddings.projection}`,
//! `encoder.layer.N.{layernorm_before, attention.attention.{query,key,value},
//! attention.output.dense, layernorm_after, intermediate.dense, output.dense}`, `layernorm`.
//!
//! At inference there is no random masking: every patch is kept (the order of kept patches does not
//! matter for either pooling). The fixed sin-cos `position_embeddings` (1, 1 + patches, hidden) are
//! read from the checkpoint, or computed as MAE defines them when a checkpoint leaves them out. Pre-LN blocks, exact (erf) GELU, LayerNorm eps 1e-12 as in the HF config.
//! The encoder layers run on the fused kernels of [`super::kernels::fused`] (one qkv gemm, strided
//! attention without head copies, bias/GELU/residual fused into the gemms).

use rayon::prelude::*;
use super::profile;
use candle_core::{Module, Result, Tensor, D};
use super::kernels::fused::{LayerNorm, LinAct, Linear, VitBlock, VitScratch};
use candle_nn::{layer_norm, LayerNormConfig, VarBuilder};

/// Which token(s) make the descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Pool {
    /// The CLS token after the final LayerNorm.
    #[default]
    Cls,
    /// The mean of the patch tokens after the final LayerNorm.
    MeanPatch,
}

impl Pool {
    pub fn describe(&self) -> String {
        match self {
            Pool::Cls => "CLS token after the final LayerNorm (768-d)".into(),
            Pool::MeanPatch => "mean of patch tokens after the final LayerNorm (768-d)".into(),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub image_size: usize,
    pub patch: usize,
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp: usize,
    pub ln_eps: f64,
}

impl Config {
    /// `facebook/vit-mae-base`: ViT-B/16 at 224.
    pub fn vit_base_patch16_224() -> Self {
        Self { image_size: 224, patch: 16, hidden: 768, layers: 12, heads: 12, mlp: 3072, ln_eps: 1e-12 }
    }

    /// `facebook/vit-mae-large`: ViT-L/16 at 224.
    pub fn vit_large_patch16_224() -> Self {
        Self { image_size: 224, patch: 16, hidden: 1024, layers: 24, heads: 16, mlp: 4096, ln_eps: 1e-12 }
    }

    pub fn patches(&self) -> usize {
        (self.image_size / self.patch).pow(2)
    }

    /// Multiply-accumulates per image (patch embedding, attention projections, scores, MLP).
    pub fn macs(&self) -> u64 {
        let (n, t, d) = (self.patches() as u64, self.patches() as u64 + 1, self.hidden as u64);
        let per_layer = 4 * t * d * d + 2 * t * t * d + 2 * t * d * self.mlp as u64;
        n * 3 * (self.patch * self.patch) as u64 * d + self.layers as u64 * per_layer
    }
}

/// MAE's fixed 2-D sin-cos position embeddings (`get_2d_sincos_pos_embed` with a CLS row of zeros):
/// `(1, 1 + grid^2, hidden)`; for patch (row i, column j) the first half of the vector encodes j and
/// the second half i, each half `[sin(pos * w_k)..., cos(pos * w_k)...]` with `w_k = 10000^(-k / (hidden/4))`.
pub fn sincos_position_embeddings(hidden: usize, grid: usize, device: &candle_core::Device) -> Result<Tensor> {
    if hidden % 4 != 0 {
        candle_core::bail!("sin-cos position embeddings need hidden % 4 == 0, got {hidden}");
    }
    let quarter = hidden / 4;
    let omega: Vec<f64> = (0..quarter).map(|k| 1.0 / 10000f64.powf(k as f64 / quarter as f64)).collect();
    let mut data = vec![0f32; hidden]; // CLS
    for m in 0..grid * grid {
        for pos in [m % grid, m / grid] {
            data.extend(omega.iter().map(|w| (pos as f64 * w).sin() as f32));
            data.extend(omega.iter().map(|w| (pos as f64 * w).cos() as f32));
        }
    }
    Tensor::from_vec(data, (1, grid * grid + 1, hidden), device)
}

/// One pre-LN encoder layer, loaded into the fused kernels (q, k, v stacked into one projection).
fn load_block(vb: VarBuilder, c: &Config) -> Result<VitBlock> {
    let (d, m) = (c.hidden, c.mlp);
    let wb = |vb: VarBuilder, dout: usize, din: usize| -> Result<(Vec<f32>, Vec<f32>)> {
        Ok((vb.get((dout, din), "weight")?.flatten_all()?.to_vec1()?, vb.get(dout, "bias")?.to_vec1()?))
    };
    let ln = |vb: VarBuilder| -> Result<LayerNorm> {
        Ok(LayerNorm::new(vb.get(d, "weight")?.to_vec1()?, vb.get(d, "bias")?.to_vec1()?, c.ln_eps))
    };
    let a = vb.pp("attention").pp("attention");
    let (wq, bq) = wb(a.pp("query"), d, d)?;
    let (wk, bk) = wb(a.pp("key"), d, d)?;
    let (wv, bv) = wb(a.pp("value"), d, d)?;
    let (wo, bo) = wb(vb.pp("attention").pp("output").pp("dense"), d, d)?;
    let (w1, b1) = wb(vb.pp("intermediate").pp("dense"), m, d)?;
    let (w2, b2) = wb(vb.pp("output").pp("dense"), d, m)?;
    Ok(VitBlock {
        ln1: ln(vb.pp("layernorm_before"))?,
        qkv: Linear::stacked(&[wq, wk, wv], &[bq, bk, bv], d),
        proj: Linear::stacked(&[wo], &[bo], d),
        ln2: ln(vb.pp("layernorm_after"))?,
        fc1: Linear::stacked(&[w1], &[b1], d),
        fc2: Linear::stacked(&[w2], &[b2], m),
        heads: c.heads,
    })
}

#[derive(Debug, Clone)]
pub struct MaeEncoder {
    /// The 16x16 stride-16 patch convolution as a linear layer over patch rows `[c][ky][kx]`.
    patch: Linear,
    /// `cls_token + pos[0]`, then `pos[1..]`: `(1 + patches) * hidden`.
    cls_pos: Vec<f32>,
    blocks: Vec<VitBlock>,
    norm: candle_nn::LayerNorm,
    pool: Pool,
    /// Activation buffers of concurrent forwards (one set per pass in flight).
    scratch: super::ScratchPool<VitScratch>,
    pub config: Config,
}


impl MaeEncoder {
    pub fn new(vb: VarBuilder, config: Config, pool: Pool) -> Result<Self> {
        let vb = if vb.contains_tensor("vit.embeddings.cls_token") { vb.pp("vit") } else { vb };
        let c = &config;
        let e = vb.pp("embeddings");
        let proj = e.pp("patch_embeddings").pp("projection");
        let patch_weight: Vec<f32> = proj.get((c.hidden, 3, c.patch, c.patch), "weight")?.flatten_all()?.to_vec1()?;
        let patch_bias: Vec<f32> = proj.get(c.hidden, "bias")?.to_vec1()?;
        let patch = Linear::stacked(&[patch_weight], &[patch_bias], 3 * c.patch * c.patch);
        let cls = e.get((1, 1, c.hidden), "cls_token")?;
        let pos = if e.contains_tensor("position_embeddings") {
            e.get((1, c.patches() + 1, c.hidden), "position_embeddings")?
        } else {
            sincos_position_embeddings(c.hidden, c.image_size / c.patch, e.device())?
        };
        let blocks = (0..c.layers)
            .map(|i| load_block(vb.pp("encoder").pp("layer").pp(i), c))
            .collect::<Result<Vec<_>>>()?;
        let norm = layer_norm(c.hidden, LayerNormConfig { eps: c.ln_eps, ..Default::default() }, vb.pp("layernorm"))?;
        let mut cls_pos: Vec<f32> = pos.flatten_all()?.to_vec1()?;
        for (v, c) in cls_pos.iter_mut().zip(cls.flatten_all()?.to_vec1::<f32>()?) {
            *v += c;
        }
        Ok(Self { patch, cls_pos, blocks, norm, pool, scratch: Default::default(), config })
    }

    /// `(n, 3, s, s)` -> the final-LayerNorm tokens `(n, 1 + patches, hidden)`, CLS first.
    pub fn tokens(&self, x: &Tensor) -> Result<Tensor> {
        let (n, ch, h, w) = x.dims4()?;
        if ch != 3 {
            candle_core::bail!("MAE encoder expects 3-channel input, got {ch}");
        }
        if h != self.config.image_size || w != self.config.image_size {
            candle_core::bail!(
                "MAE encoder expects {0}x{0} input (fixed position embeddings), got {h}x{w}",
                self.config.image_size
            );
        }
        let (p, d) = (self.config.patch, self.config.hidden);
        let _s = profile::span("patch-embed", || "patch embed + pos".into());
        // Non-overlapping patches: the im2col of the stride-16 convolution is a plain gather of
        // each patch's 3 x 16 x 16 pixels into one row (candle's conv2d took 2-4 % of the pass
        // here, with its NCHW->NHWC copies, a bias broadcast, a transpose and a concatenation).
        let g = h / p;
        let (np, k) = (g * g, 3 * p * p);
        let mut cols = vec![0f32; n * np * k];
        super::kernels::with_f32(x, |data| {
            for (b, img) in data.chunks_exact(3 * h * w).enumerate() {
                for m in 0..np {
                    let (py, px) = (m / g, m % g);
                    let row = &mut cols[(b * np + m) * k..][..k];
                    for c in 0..3 {
                        for ky in 0..p {
                            let src = &img[c * h * w + (py * p + ky) * w + px * p..][..p];
                            row[(c * p + ky) * p..][..p].copy_from_slice(src);
                        }
                    }
                }
            }
        })?;
        let emb = self.patch.forward(&cols, n * np, LinAct::None);
        let nt = np + 1;
        let mut buf = vec![0f32; n * nt * d];
        for b in 0..n {
            let out = &mut buf[b * nt * d..(b + 1) * nt * d];
            out.copy_from_slice(&self.cls_pos[..nt * d]);
            for (o, e) in out[d..].iter_mut().zip(&emb[b * np * d..(b + 1) * np * d]) {
                *o += e;
            }
        }
        drop(_s);
        let run = |x: &mut [f32], n: usize| {
            let mut s = self.scratch.take();
            for b in &self.blocks {
                b.forward(x, n, nt, &mut s);
            }
            self.scratch.put(s);
        };
        // A batch that splits evenly over the pool runs as one group of images per thread, each
        // group's layers single-threaded (see `fused::serial`); other batches (1 image, or 3 on
        // 2 threads) share every kernel across the pool, which keeps all threads busy.
        if let Some(per) = super::images_per_thread(n) {
            buf.par_chunks_mut(per * nt * d).for_each(|g| super::kernels::fused::serial(|| run(g, per)));
        } else {
            super::on_pool(|| run(&mut buf, n));
        }
        let _s = profile::span("layernorm", || "final ln".into());
        self.norm.forward(&Tensor::from_vec(buf, (n, nt, d), x.device())?)
    }
}

impl Module for MaeEncoder {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let t = self.tokens(x)?;
        match self.pool {
            Pool::Cls => t.narrow(1, 0, 1)?.squeeze(1),
            Pool::MeanPatch => {
                let np = t.dim(1)? - 1;
                t.narrow(1, 1, np)?.mean(D::Minus2)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vit_b16_is_17_6_gmac() {
        let g = Config::vit_base_patch16_224().macs() as f64 / 1e9;
        assert!((17.4..17.7).contains(&g), "{g}");
        assert_eq!(Config::vit_base_patch16_224().patches(), 196);
    }
}
