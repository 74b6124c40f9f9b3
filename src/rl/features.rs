//! The RL agents' state features: one frozen-encoder embedding per grid state, computed once and
//! cached (the IG-Net embedding cache, over the export's `grid/` directory), standardised per
//! dimension; and the agents' side of the same function: embed the camera image, standardise.
//!
//! Rosano et al. feed 2048-d ResNet-50 ImageNet features (400x300 input). The ImageNet model
//! vloc ships is EfficientNet-Lite0 (1280-d, 224x224): the only change of input the RL rows have.
//!
//! Standardisation (our choice; the papers do not say): the encoders' descriptors are
//! L2-normalised, so a component is ~0.03 and neighbouring views differ in the third decimal.
//! Subtracting the mean over the environment's states and dividing by the standard deviation
//! puts the differences between states on the scale He initialisation expects.

use super::RlError;
use crate::agents::image_fingerprint;
use crate::dataset::export::ExportDir;
use crate::features::FeatureExtractor;
use image::RgbImage;
use std::collections::HashMap;

/// Per-dimension mean and standard deviation (stored in the checkpoints).
#[derive(Debug, Clone, PartialEq)]
pub struct Standardizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Standardizer {
    /// Statistics of the rows of `x (n x dim)`; a constant dimension gets std 1.
    pub fn fit(x: &[f32], dim: usize) -> Self {
        let n = (x.len() / dim).max(1) as f64;
        let mut mean = vec![0f64; dim];
        for row in x.chunks_exact(dim) {
            for (m, &v) in mean.iter_mut().zip(row) {
                *m += v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0f64; dim];
        for row in x.chunks_exact(dim) {
            for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (v as f64 - m).powi(2);
            }
        }
        let std = var.iter().map(|&s| (s / n).sqrt()).map(|s| if s > 1e-8 { s as f32 } else { 1.0 }).collect();
        Standardizer { mean: mean.into_iter().map(|m| m as f32).collect(), std }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    pub fn apply(&self, v: &mut [f32]) {
        for ((x, m), s) in v.iter_mut().zip(&self.mean).zip(&self.std) {
            *x = (*x - m) / s;
        }
    }
}

/// Standardised features of every state, row-major `(states, dim)`.
#[derive(Debug, Clone)]
pub struct StateFeatures {
    pub dim: usize,
    pub data: Vec<f32>,
    pub standardizer: Standardizer,
    /// The encoder's name and weights sha256 (the agents check theirs against them).
    pub encoder: String,
    pub encoder_sha256: String,
}

impl StateFeatures {
    /// Standardise raw embeddings (row i = state i).
    pub fn from_raw(raw: Vec<f32>, dim: usize, encoder: &str, encoder_sha256: &str) -> Self {
        let standardizer = Standardizer::fit(&raw, dim);
        let mut data = raw;
        for row in data.chunks_exact_mut(dim) {
            standardizer.apply(row);
        }
        StateFeatures { dim, data, standardizer, encoder: encoder.into(), encoder_sha256: encoder_sha256.into() }
    }

    pub fn row(&self, s: u32) -> &[f32] {
        &self.data[s as usize * self.dim..(s as usize + 1) * self.dim]
    }

    pub fn states(&self) -> usize {
        self.data.len() / self.dim.max(1)
    }

    /// The export's grid-state embeddings under `enc`, from the cache in `grid/cache/` (computed
    /// and cached on the first call). Returns the features and whether they came from the cache.
    pub fn of_export(export: &ExportDir, enc: &dyn FeatureExtractor, progress: bool) -> Result<(Self, bool), RlError> {
        let images = export.grid_images()?;
        let grid = export.root.join("grid");
        let e = crate::ignet::cache::embeddings(&grid, &images, enc, progress)?;
        Ok((Self::from_raw(e.data, e.key.dim, enc.name(), enc.weights_sha256()), e.from_cache))
    }
}

/// Embeddings kept per agent before the memo is cleared (1280 f32 each: 16k = ~80 MB).
const MEMO_MAX: usize = 16_384;

/// The agents' feature function: the encoder the checkpoint names, the checkpoint's
/// standardisation, and a memo by image fingerprint (equal pixels give equal features, and an
/// episode revisits its views constantly).
pub struct PerceptFeatures {
    encoder: Box<dyn FeatureExtractor>,
    standardizer: Standardizer,
    memo: HashMap<u64, std::sync::Arc<Vec<f32>>>,
}

impl PerceptFeatures {
    pub fn new(encoder: Box<dyn FeatureExtractor>, standardizer: Standardizer, want_encoder: &str) -> anyhow::Result<Self> {
        if encoder.name() != want_encoder || encoder.dim() != standardizer.dim() {
            anyhow::bail!("the model reads {}-d '{want_encoder}' features, the encoder is {}-d '{}'", standardizer.dim(), encoder.dim(), encoder.name());
        }
        Ok(PerceptFeatures { encoder, standardizer, memo: HashMap::new() })
    }

    pub fn encoder_sha256(&self) -> &str {
        self.encoder.weights_sha256()
    }

    pub fn of(&mut self, img: &RgbImage) -> anyhow::Result<std::sync::Arc<Vec<f32>>> {
        let k = image_fingerprint(img);
        if let Some(v) = self.memo.get(&k) {
            return Ok(v.clone());
        }
        let mut v = self.encoder.embed(std::slice::from_ref(img))?.remove(0);
        self.standardizer.apply(&mut v);
        let v = std::sync::Arc::new(v);
        if self.memo.len() >= MEMO_MAX {
            self.memo.clear();
        }
        self.memo.insert(k, v.clone());
        Ok(v)
    }
}

/// Features for the tests' synthetic environments: a fixed random vector per state, seeded.
pub fn synthetic(states: usize, dim: usize, seed: u64) -> StateFeatures {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let raw: Vec<f32> = (0..states * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
    StateFeatures::from_raw(raw, dim, "synthetic", "none")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standardised_columns_have_zero_mean_and_unit_spread() {
        let raw = vec![1.0, 5.0, 3.0, 5.0, 5.0, 5.0];
        let f = StateFeatures::from_raw(raw, 2, "x", "y");
        let col0: Vec<f32> = (0..3).map(|s| f.row(s)[0]).collect();
        assert!(col0.iter().sum::<f32>().abs() < 1e-6);
        assert!((col0.iter().map(|v| v * v).sum::<f32>() / 3.0 - 1.0).abs() < 1e-5);
        // A constant column becomes zeros, not NaN.
        assert!((0..3).all(|s| f.row(s)[1] == 0.0));
    }
}
