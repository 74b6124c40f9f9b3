//! VGG16 (Simonyan & Zisserman) as used by Rosano et al.: the ImageNet classifier with its last
//! layer removed, i.e. the 4096-d fc7 activation after ReLU. Option: pool5 + GeM (512-d).
//!
//! Two checkpoint layouts load:
//! - torchvision: `features.N.{weight,bias}` (convs at N = 0,2,5,7,10,12,14,17,19,21,24,26,28),
//!   `classifier.0` (4096 x 25088) and `classifier.3` (4096 x 4096), `classifier.6` (logits, unused);
//! - timm `vgg16.tv_in1k`: the same `features.N`, and `pre_logits.fc1` (a 7x7 conv, 4096x512x7x7,
//!   i.e. classifier.0 reshaped in the same C,H,W order as torchvision's flatten), `pre_logits.fc2`
//!   (1x1 conv), `head.fc` (unused).

use super::kernels::layers::{Act, Dense};
use super::profile;
use super::kernels::winograd::{self, Conv3x3};
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// What the extractor outputs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Output {
    /// fc7 after ReLU, 4096-d (Rosano et al.).
    #[default]
    Fc7,
    /// Generalised-mean pooling of pool5 (Radenović et al.), 512-d; `p = 3` is the usual choice.
    Pool5Gem { p: f32 },
}

impl Output {
    pub fn describe(&self) -> String {
        match self {
            Output::Fc7 => "fc7 after ReLU (4096-d)".into(),
            Output::Pool5Gem { p } => format!("pool5 GeM p={p} (512-d)"),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Conv output channels; `None` is a 2x2 max pool.
    pub layers: Vec<Option<usize>>,
    pub fc: usize,
}

impl Config {
    /// VGG16 (configuration "D").
    pub fn vgg16() -> Self {
        let (c, m) = (Some, None);
        Self {
            layers: vec![
                c(64), c(64), m, c(128), c(128), m, c(256), c(256), c(256), m,
                c(512), c(512), c(512), m, c(512), c(512), c(512), m,
            ],
            fc: 4096,
        }
    }

    /// Multiply-accumulates per image at `size` x `size` (features + fc6 + fc7).
    pub fn macs(&self, size: usize) -> u64 {
        let (mut h, mut cin, mut macs) = (size, 3usize, 0u64);
        for l in &self.layers {
            match l {
                Some(cout) => {
                    macs += (h * h * cin * cout * 9) as u64;
                    cin = *cout;
                }
                None => h /= 2,
            }
        }
        macs + (cin * 49 * self.fc + self.fc * self.fc) as u64
    }
}

#[derive(Debug, Clone)]
enum Layer {
    /// 3x3 conv, padding 1, then ReLU (Winograd F(4,3) on NHWC, weights transformed at load).
    Conv(Box<Conv3x3>),
    MaxPool,
}

#[derive(Debug, Clone)]
pub struct Vgg16 {
    layers: Vec<Layer>,
    fc6: Dense,
    fc7: Dense,
    output: Output,
    last_channels: usize,
}

impl Vgg16 {
    pub fn new(vb: VarBuilder, config: Config, output: Output) -> Result<Self> {
        let mut layers = Vec::new();
        let (mut idx, mut cin) = (0usize, 3usize);
        for l in &config.layers {
            match l {
                Some(cout) => {
                    let v = vb.pp("features").pp(idx);
                    let weight: Vec<f32> = v.get((*cout, cin, 3, 3), "weight")?.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
                    let bias: Vec<f32> = v.get(*cout, "bias")?.to_dtype(DType::F32)?.to_vec1()?;
                    layers.push(Layer::Conv(Box::new(Conv3x3::new(&weight, &bias, cin, *cout, Act::Relu))));
                    cin = *cout;
                    idx += 2; // conv, ReLU
                }
                None => {
                    layers.push(Layer::MaxPool);
                    idx += 1;
                }
            }
        }
        let fc = config.fc;
        let flat = cin * 7 * 7;
        let (fc6, fc7) = if vb.contains_tensor("classifier.0.weight") {
            let c = vb.pp("classifier");
            let w6 = c.pp(0).get((fc, flat), "weight")?;
            let b6 = c.pp(0).get(fc, "bias")?;
            let w7 = c.pp(3).get((fc, fc), "weight")?;
            let b7 = c.pp(3).get(fc, "bias")?;
            (Dense::new(&w6, &b6, Act::Relu)?, Dense::new(&w7, &b7, Act::Relu)?)
        } else if vb.contains_tensor("pre_logits.fc1.weight") {
            let p = vb.pp("pre_logits");
            let w6 = p.pp("fc1").get((fc, cin, 7, 7), "weight")?.reshape((fc, flat))?;
            let b6 = p.pp("fc1").get(fc, "bias")?;
            let w7 = p.pp("fc2").get((fc, fc, 1, 1), "weight")?.reshape((fc, fc))?;
            let b7 = p.pp("fc2").get(fc, "bias")?;
            (Dense::new(&w6, &b6, Act::Relu)?, Dense::new(&w7, &b7, Act::Relu)?)
        } else {
            candle_core::bail!(
                "no VGG16 classifier weights: expected classifier.0.weight (torchvision) or pre_logits.fc1.weight (timm)"
            )
        };
        Ok(Self { layers, fc6, fc7, output, last_channels: cin })
    }

    pub fn dim(&self) -> usize {
        match self.output {
            Output::Fc7 => self.fc7.dout(),
            Output::Pool5Gem { .. } => self.last_channels,
        }
    }

    /// `(n, 3, h, w)` -> pool5 `(n, 512, h/32, w/32)`.
    ///
    /// The convolutions run on NHWC buffers (one layout change in, one out, both tiny next to the
    /// convolutions); a max pool right after a convolution is fused into its output transform.
    pub fn pool5(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        if c != 3 {
            candle_core::bail!("VGG16 expects (n, 3, h, w) input, got {:?}", x.dims());
        }
        let device = x.device().clone();
        let mut buf = {
            let _s = profile::span("layout", || "input NCHW->NHWC".into());
            let v: Vec<f32> = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            winograd::nchw_to_nhwc(&v, (n, c, h, w))
        };
        let (mut hh, mut ww, mut ch) = (h, w, c);
        let mut i = 0;
        let mut block = (1, 1);
        while i < self.layers.len() {
            match &self.layers[i] {
                Layer::Conv(conv) => {
                    let pool = matches!(self.layers.get(i + 1), Some(Layer::MaxPool));
                    let name = format!("conv{}_{} {hh}x{ww} {}->{}{}", block.0, block.1, conv.cin(), conv.cout(), if pool { " +pool" } else { "" });
                    buf = conv.forward(&buf, (n, hh, ww), pool, &name);
                    ch = conv.cout();
                    block.1 += 1;
                    if pool {
                        (hh, ww) = (hh / 2, ww / 2);
                        block = (block.0 + 1, 1);
                        i += 1;
                    }
                }
                Layer::MaxPool => {
                    let _s = profile::span("pool", || format!("pool {hh}x{ww}"));
                    buf = winograd::max_pool2_nhwc(&buf, (n, hh, ww), ch);
                    (hh, ww) = (hh / 2, ww / 2);
                    block = (block.0 + 1, 1);
                }
            }
            i += 1;
        }
        let _s = profile::span("layout", || "pool5 NHWC->NCHW".into());
        Tensor::from_vec(winograd::nhwc_to_nchw(&buf, (n, hh, ww, ch)), (n, ch, hh, ww), &device)
    }

    /// pool5 -> fc7 after ReLU `(n, 4096)`; needs the 7x7 pool5 of a 224x224 input.
    pub fn fc7(&self, pool5: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = pool5.dims4()?;
        if (h, w) != (7, 7) {
            candle_core::bail!("VGG16 fc7 needs a 224x224 input (pool5 7x7), got pool5 {h}x{w}");
        }
        let n = pool5.dim(0)?;
        let x: Vec<f32> = pool5.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let x = {
            let _s = profile::span("dense", || "fc6".into());
            self.fc6.forward_rows(&x, n)
        };
        let _s = profile::span("dense", || "fc7".into());
        let y = self.fc7.forward_rows(&x, n);
        Tensor::from_vec(y, (n, self.fc7.dout()), pool5.device())
    }
}

/// GeM: `(mean over pixels of max(x, eps)^p)^(1/p)`, `(n, c, h, w) -> (n, c)`.
pub fn gem(x: &Tensor, p: f32) -> Result<Tensor> {
    x.clamp(1e-6f32, f32::MAX)?.powf(p as f64)?.flatten_from(2)?.mean(2)?.powf(1.0 / p as f64)
}

impl Module for Vgg16 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let p5 = self.pool5(x)?;
        match self.output {
            Output::Fc7 => self.fc7(&p5),
            Output::Pool5Gem { p } => gem(&p5, p),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vgg16_is_15_5_gmac() {
        let g = Config::vgg16().macs(224) as f64 / 1e9;
        assert!((15.4..15.5).contains(&g), "{g}");
    }

    #[test]
    fn gem_p1_is_mean_and_large_p_tends_to_max() {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::new(&[[[[1f32, 2.], [3., 6.]]]], &dev).unwrap();
        let m: Vec<Vec<f32>> = gem(&x, 1.0).unwrap().to_vec2().unwrap();
        assert!((m[0][0] - 3.0).abs() < 1e-5);
        let g: Vec<Vec<f32>> = gem(&x, 20.0).unwrap().to_vec2().unwrap();
        assert!(g[0][0] > 5.5 && g[0][0] <= 6.0, "{}", g[0][0]);
    }
}
