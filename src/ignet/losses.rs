//! IG-Net losses (sec. 4.2, eqs. 3, 4, 6, 11, 12, 13) on tensors, with the position-data masks.

use super::model::IgNetOutput;
use candle_core::{Result, Tensor, D};
use serde::{Deserialize, Serialize};

/// A training batch's targets. Position samples (from the posed-image data) carry only the
/// relative and absolute targets: `nav_mask` is 0 for them, and the distance, path and action
/// terms are masked out (sec. 4.2, "Sampling in position and navigation dataset").
#[derive(Debug)]
pub struct Targets {
    /// (B, 5)
    pub relative: Tensor,
    /// (B, 5)
    pub absolute: Tensor,
    /// (B,)
    pub distance: Tensor,
    /// (B, N_path, 5)
    pub local_path: Tensor,
    /// (B, N_path, 5)
    pub global_path: Tensor,
    /// (B,) u32 action index (any value where `nav_mask` is 0).
    pub action: Tensor,
    /// (B,) f32: 1 for navigation samples, 0 for position samples.
    pub nav_mask: Tensor,
}

/// Which terms are trained (the rows of IG-Net's Table 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// All terms (IG-Net).
    None,
    /// Action loss only (IG-Net, no auxiliary).
    Aux,
    /// No relative / absolute position terms (IG-Net, no position).
    Position,
    /// No distance / path terms (IG-Net, no path and dist).
    PathDist,
}

impl Ablation {
    /// Weights of (relative, absolute, distance, local path, global path); the action weight is
    /// always 1. All kept terms weigh 1.0 as in the paper.
    pub fn weights(self) -> [f64; 5] {
        match self {
            Ablation::None => [1.0; 5],
            Ablation::Aux => [0.0; 5],
            Ablation::Position => [0.0, 0.0, 1.0, 1.0, 1.0],
            Ablation::PathDist => [1.0, 1.0, 0.0, 0.0, 0.0],
        }
    }
}

/// Every term's batch mean (scalars), and the weighted total that is optimised.
pub struct LossTerms {
    pub total: Tensor,
    pub action: Tensor,
    pub relative: Tensor,
    pub absolute: Tensor,
    pub distance: Tensor,
    pub local_path: Tensor,
    pub global_path: Tensor,
}

/// One value per loss term (a batch's, or an epoch's mean), named as in `losses.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct LossRow {
    pub total: f64,
    pub action: f64,
    pub relative: f64,
    pub absolute: f64,
    pub distance: f64,
    pub local_path: f64,
    pub global_path: f64,
}

impl LossRow {
    /// The terms' names, in the column order of `losses.csv` and of [`LossRow::values`].
    pub const NAMES: [&'static str; 7] = ["total", "action", "relative", "absolute", "distance", "local_path", "global_path"];

    pub fn values(&self) -> [f64; 7] {
        [self.total, self.action, self.relative, self.absolute, self.distance, self.local_path, self.global_path]
    }

    pub fn from_values(v: [f64; 7]) -> Self {
        let [total, action, relative, absolute, distance, local_path, global_path] = v;
        LossRow { total, action, relative, absolute, distance, local_path, global_path }
    }

    pub fn add(&self, o: &LossRow) -> LossRow {
        let (a, b) = (self.values(), o.values());
        LossRow::from_values(std::array::from_fn(|i| a[i] + b[i]))
    }

    pub fn scale(&self, k: f64) -> LossRow {
        LossRow::from_values(self.values().map(|v| v * k))
    }
}

impl LossTerms {
    /// The terms as f64.
    pub fn row(&self) -> Result<LossRow> {
        let v = |t: &Tensor| -> Result<f64> { Ok(t.to_scalar::<f32>()? as f64) };
        Ok(LossRow {
            total: v(&self.total)?,
            action: v(&self.action)?,
            relative: v(&self.relative)?,
            absolute: v(&self.absolute)?,
            distance: v(&self.distance)?,
            local_path: v(&self.local_path)?,
            global_path: v(&self.global_path)?,
        })
    }
}

/// Mean of per-sample values over the samples where `mask` is 1 (0 when none is).
fn masked_mean(per_sample: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let n = mask.sum_all()?.to_scalar::<f32>()?;
    (per_sample * mask)?.sum_all()? / (n.max(1.0) as f64)
}

/// `L^pos-angle` per sample: squared norm of the (x, y, z, cos, sin) difference over the last dim.
pub fn pos_angle(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    (pred - target)?.sqr()?.sum(D::Minus1)
}

pub fn losses(out: &IgNetOutput, t: &Targets, ablation: Ablation) -> Result<LossTerms> {
    let ones = t.nav_mask.ones_like()?;
    let relative = masked_mean(&pos_angle(&out.relative, &t.relative)?, &ones)?;
    let absolute = masked_mean(&pos_angle(&out.absolute, &t.absolute)?, &ones)?;
    let distance = masked_mean(&(&out.distance - &t.distance)?.sqr()?, &t.nav_mask)?;
    // Eqs. (11)/(12): the sum over the N_path points of L^pos-angle.
    let local_path = masked_mean(&pos_angle(&out.local_path, &t.local_path)?.sum(D::Minus1)?, &t.nav_mask)?;
    let global_path = masked_mean(&pos_angle(&out.global_path, &t.global_path)?.sum(D::Minus1)?, &t.nav_mask)?;
    // Eq. (13): cross-entropy of the action logits, per sample, masked.
    let logp = candle_nn::ops::log_softmax(&out.action, D::Minus1)?;
    let nll = logp.gather(&t.action.unsqueeze(1)?, 1)?.squeeze(1)?.neg()?;
    let action = masked_mean(&nll, &t.nav_mask)?;
    let w = ablation.weights();
    let mut total = action.clone();
    for (wk, term) in w.iter().zip([&relative, &absolute, &distance, &local_path, &global_path]) {
        if *wk != 0.0 {
            total = (total + (term * *wk)?)?;
        }
    }
    Ok(LossTerms { total, action, relative, absolute, distance, local_path, global_path })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// A hand-made batch of two samples: sample 0 from navigation data, sample 1 from position
    /// data. Every expected value below is computed by hand from the definitions.
    #[test]
    fn each_term_on_a_hand_made_batch() {
        let dev = Device::Cpu;
        let out = IgNetOutput {
            action: Tensor::new(&[[0f32, 0.0, 0.0], [5.0, 0.0, 0.0]], &dev).unwrap(),
            relative: Tensor::new(&[[1f32, 0.0, 0.0, 1.0, 0.0], [0.0; 5]], &dev).unwrap(),
            absolute: Tensor::new(&[[0f32; 5], [1.0, 1.0, 0.0, 0.0, 0.0]], &dev).unwrap(),
            distance: Tensor::new(&[3f32, 100.0], &dev).unwrap(),
            local_path: Tensor::from_vec([1f32, 0.0, 0.0, 0.0, 0.0].repeat(10), (2, 5, 5), &dev).unwrap(),
            global_path: Tensor::zeros((2, 5, 5), candle_core::DType::F32, &dev).unwrap(),
        };
        let t = Targets {
            relative: Tensor::new(&[[0f32, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 2.0]], &dev).unwrap(),
            absolute: Tensor::zeros((2, 5), candle_core::DType::F32, &dev).unwrap(),
            distance: Tensor::new(&[1f32, 0.0], &dev).unwrap(),
            local_path: Tensor::zeros((2, 5, 5), candle_core::DType::F32, &dev).unwrap(),
            global_path: Tensor::ones((2, 5, 5), candle_core::DType::F32, &dev).unwrap(),
            action: Tensor::new(&[2u32, 0], &dev).unwrap(),
            nav_mask: Tensor::new(&[1f32, 0.0], &dev).unwrap(),
        };
        let l = losses(&out, &t, Ablation::None).unwrap().row().unwrap().values();
        let [total, action, relative, absolute, distance, local, global] = l;
        // relative: sample 0 -> 1, sample 1 -> 4; mean over both = 2.5
        assert!((relative - 2.5).abs() < 1e-6, "{relative}");
        // absolute: 0 and 2 -> 1
        assert!((absolute - 1.0).abs() < 1e-6);
        // distance: nav sample only: (3 - 1)^2 = 4 (the position sample's 100 is masked)
        assert!((distance - 4.0).abs() < 1e-6);
        // local: 5 points x 1 = 5; global: 5 points x 5 = 25
        assert!((local - 5.0).abs() < 1e-6 && (global - 25.0).abs() < 1e-6);
        // action: uniform logits -> ln 3 for the nav sample; the position sample is masked
        assert!((action - 3f64.ln()).abs() < 1e-6, "{action}");
        assert!((total - (action + 2.5 + 1.0 + 4.0 + 5.0 + 25.0)).abs() < 1e-5);
        // Ablations drop exactly their terms from the total.
        let aux = losses(&out, &t, Ablation::Aux).unwrap().row().unwrap().values();
        assert!((aux[0] - action).abs() < 1e-6);
        let pd = losses(&out, &t, Ablation::PathDist).unwrap().row().unwrap().values();
        assert!((pd[0] - (action + 2.5 + 1.0)).abs() < 1e-5);
        let pos = losses(&out, &t, Ablation::Position).unwrap().row().unwrap().values();
        assert!((pos[0] - (action + 4.0 + 5.0 + 25.0)).abs() < 1e-5);
    }

    #[test]
    fn all_position_batch_masks_to_zero_not_nan() {
        let dev = Device::Cpu;
        let out = IgNetOutput {
            action: Tensor::zeros((1, 3), candle_core::DType::F32, &dev).unwrap(),
            relative: Tensor::zeros((1, 5), candle_core::DType::F32, &dev).unwrap(),
            absolute: Tensor::zeros((1, 5), candle_core::DType::F32, &dev).unwrap(),
            distance: Tensor::new(&[7f32], &dev).unwrap(),
            local_path: Tensor::zeros((1, 5, 5), candle_core::DType::F32, &dev).unwrap(),
            global_path: Tensor::zeros((1, 5, 5), candle_core::DType::F32, &dev).unwrap(),
        };
        let t = Targets {
            relative: Tensor::zeros((1, 5), candle_core::DType::F32, &dev).unwrap(),
            absolute: Tensor::zeros((1, 5), candle_core::DType::F32, &dev).unwrap(),
            distance: Tensor::zeros(1, candle_core::DType::F32, &dev).unwrap(),
            local_path: Tensor::zeros((1, 5, 5), candle_core::DType::F32, &dev).unwrap(),
            global_path: Tensor::zeros((1, 5, 5), candle_core::DType::F32, &dev).unwrap(),
            action: Tensor::new(&[0u32], &dev).unwrap(),
            nav_mask: Tensor::zeros(1, candle_core::DType::F32, &dev).unwrap(),
        };
        let v = losses(&out, &t, Ablation::None).unwrap().row().unwrap().values();
        assert!(v.iter().all(|x| x.is_finite()));
        assert_eq!(v[4], 0.0);
        assert_eq!(v[1], 0.0);
    }
}
