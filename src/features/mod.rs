//! Image feature extractors (candle): one trait, one preprocessing function per model.
//!
//! Owned by the features work (issue #3). The trait below is the contract the index,
//! localization, server and IG-Net code are written against.

use image::RgbImage;

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("weights file {path} not found: {hint}")]
    MissingWeights { path: String, hint: String },
    #[error("unknown model '{0}': expected one of efficientnet-lite0, vgg16, mae-vit-b16")]
    UnknownModel(String),
    #[error("weights {path}: {message}")]
    BadWeights { path: String, message: String },
    #[error("image {what}: {message}")]
    BadImage { what: String, message: String },
    #[error("model error: {0}")]
    Candle(#[from] candle_core::Error),
}

/// A global image descriptor extractor. Descriptors are L2-normalised f32 vectors of `dim()`.
pub trait FeatureExtractor: Send + Sync {
    /// The model name used in the CLI, the manifest and index metadata (e.g. `efficientnet-lite0`).
    fn name(&self) -> &str;
    /// Descriptor dimension.
    fn dim(&self) -> usize;
    /// Human-readable preprocessing description, stored in index metadata.
    fn preprocessing(&self) -> String;
    /// sha256 of the weights the extractor was built from (recorded in index metadata).
    fn weights_sha256(&self) -> &str;
    /// Embed a batch of images (any size; preprocessing resizes/crops as the model needs).
    fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, FeatureError>;
}

/// Load an extractor by model name (optionally from an explicit weights file).
// replaced by the features branch
pub fn load(name: &str, weights: Option<&std::path::Path>) -> Result<Box<dyn FeatureExtractor>, FeatureError> {
    let _ = weights;
    Err(FeatureError::UnknownModel(name.to_string()))
}
