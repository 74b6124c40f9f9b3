//! VGG16 (Simonyan & Zisserman) as used by Rosano et al.: the ImageNet classifier with its last
//! layer removed, i.e. the 4096-d fc7 activation after ReLU. Option: pool5 + GeM (512-d).
//!
//! Two checkpoint layouts load:
//! - torchvision: `features.N.{weight,bias}` (convs at N = 0,2,5,7,10,12,14,17,19,21,24,26,28),
//!   `classifier.0` (4096 x 25088) and `classifier.3` (4096 x 4096), `classifier.6` (logits, unused);
//! - timm `vgg16.tv_in1k`: the same `features.N`, and `pre_logits.fc1` (a 7x7 conv, 4096x512x7x7,
//!   i.e. classifier.0 reshaped in the same C,H,W order as torchvision's flatten), `pre_logits.fc2`
//!   (1x1 conv), `head.fc` (unused).

use super::layers::{Act, BiasAct};
use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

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
    /// 3x3 conv, padding 1, then ReLU.
    Conv { weight: Tensor, bias: BiasAct },
    MaxPool,
}

#[derive(Debug, Clone)]
pub struct Vgg16 {
    layers: Vec<Layer>,
    fc6: Linear,
    fc7: Linear,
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
                    let weight = v.get((*cout, cin, 3, 3), "weight")?;
                    let bias = BiasAct::new(&v.get(*cout, "bias")?, Act::Relu)?;
                    layers.push(Layer::Conv { weight, bias });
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
            (Linear::new(w6, Some(b6)), Linear::new(w7, Some(b7)))
        } else if vb.contains_tensor("pre_logits.fc1.weight") {
            let p = vb.pp("pre_logits");
            let w6 = p.pp("fc1").get((fc, cin, 7, 7), "weight")?.reshape((fc, flat))?;
            let b6 = p.pp("fc1").get(fc, "bias")?;
            let w7 = p.pp("fc2").get((fc, fc, 1, 1), "weight")?.reshape((fc, fc))?;
            let b7 = p.pp("fc2").get(fc, "bias")?;
            (Linear::new(w6, Some(b6)), Linear::new(w7, Some(b7)))
        } else {
            candle_core::bail!(
                "no VGG16 classifier weights: expected classifier.0.weight (torchvision) or pre_logits.fc1.weight (timm)"
            )
        };
        Ok(Self { layers, fc6, fc7, output, last_channels: cin })
    }

    pub fn dim(&self) -> usize {
        match self.output {
            Output::Fc7 => self.fc7.weight().dim(0).unwrap_or(4096),
            Output::Pool5Gem { .. } => self.last_channels,
        }
    }

    /// `(n, 3, h, w)` -> pool5 `(n, 512, h/32, w/32)`.
    pub fn pool5(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for l in &self.layers {
            h = match l {
                Layer::Conv { weight, bias } => bias.forward(&h.conv2d(weight, 1, 1, 1, 1)?)?,
                Layer::MaxPool => h.max_pool2d(2)?,
            };
        }
        Ok(h)
    }

    /// pool5 -> fc7 after ReLU `(n, 4096)`; needs the 7x7 pool5 of a 224x224 input.
    pub fn fc7(&self, pool5: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = pool5.dims4()?;
        if (h, w) != (7, 7) {
            candle_core::bail!("VGG16 fc7 needs a 224x224 input (pool5 7x7), got pool5 {h}x{w}");
        }
        let x = self.fc6.forward(&pool5.flatten_from(1)?)?.relu()?;
        self.fc7.forward(&x)?.relu()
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
