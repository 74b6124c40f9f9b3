//! Image feature extractors (candle): one trait, one preprocessing function per model.
//!
//! The trait below is the contract the index, localization, server and IG-Net code are
//! written against. Get an extractor with [`load`]
//! (default weights from `models/manifest.json`) or [`load_with`] (descriptor options).
//!
//! Models: `efficientnet-lite0` (default, 1280-d, real ImageNet weights from PyPI), `vgg16`
//! (4096-d fc7 after ReLU, or pool5 + GeM), `mae-vit-b16` (768-d, CLS or mean of patch tokens).

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;
use serde::Deserialize;
use std::path::{Path, PathBuf};

pub mod efficientnet_lite0;
pub mod kernels;
pub mod mae;
pub mod memo;
pub mod preprocess;
pub mod profile;
pub mod vgg16;

/// Reusable scratch buffers for concurrent forward passes (one set per pass in flight): a fresh
/// set of activation buffers per pass cost page faults and zeroing comparable to a small layer.
/// A clone starts empty (buffers are never shared between model copies).
pub(crate) struct ScratchPool<T>(std::sync::Mutex<Vec<T>>);

impl<T: Default> ScratchPool<T> {
    pub(crate) fn take(&self) -> T {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).pop().unwrap_or_default()
    }
    pub(crate) fn put(&self, s: T) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).push(s);
    }
}

impl<T> Default for ScratchPool<T> {
    fn default() -> Self {
        Self(std::sync::Mutex::new(Vec::new()))
    }
}

impl<T> Clone for ScratchPool<T> {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl<T> std::fmt::Debug for ScratchPool<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ScratchPool")
    }
}

/// Images per pool thread when a batch of `n` splits evenly over two or more threads (the models
/// then run one group of images per thread, single-threaded inside); `None` otherwise (one image,
/// or e.g. 3 on 2 threads), where every kernel is shared across the pool to keep all threads busy.
pub(crate) fn images_per_thread(n: usize) -> Option<usize> {
    let threads = rayon::current_num_threads();
    (threads > 1 && n >= threads && n.is_multiple_of(threads)).then(|| n / threads)
}

/// `f` on a thread of the rayon pool (here when this is one already, or the pool has one thread).
///
/// A single image spreads each layer over the pool, dozens of fork-joins per pass. Started from
/// a thread outside the pool, every one of them queues a job and puts the caller to sleep until
/// the pool has finished it: on a 2-vCPU VM that wake-up per layer cost as much as the layers
/// gained from the second thread (Lite0 at batch 1: 1.25x over one thread). From inside the
/// pool a fork-join is a push onto this thread's deque that the other (spinning) worker steals,
/// and this thread works on its own half meanwhile.
pub(crate) fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() || rayon::current_num_threads() < 2 {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

pub use memo::{image_fingerprint, Memoized};
pub use preprocess::{for_model as preprocess_for, Preprocess};

/// The default extractor of the project (its weights are obtainable on every machine).
pub const DEFAULT_MODEL: &str = "efficientnet-lite0";
/// All model names, as used in the CLI, the manifest and index metadata.
pub const MODEL_NAMES: [&str; 3] = ["efficientnet-lite0", "vgg16", "mae-vit-b16"];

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
    #[error("model manifest {path}: {message}")]
    BadManifest { path: String, message: String },
    #[error("model error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{model} returned {actual} descriptors for {expected} images")]
    BatchSize { model: String, expected: usize, actual: usize },
}

impl crate::util::Classify for FeatureError {
    /// The model name, its weights file and the images are input; the manifest ships with
    /// the program and a candle failure is the machine's.
    fn is_bad_input(&self) -> bool {
        match self {
            FeatureError::MissingWeights { .. } | FeatureError::UnknownModel(_) | FeatureError::BadWeights { .. } | FeatureError::BadImage { .. } => true,
            FeatureError::BadManifest { .. } | FeatureError::Candle(_) | FeatureError::BatchSize { .. } => false,
        }
    }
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

/// One entry of `models/manifest.json`.
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq)]
pub struct ModelEntry {
    pub name: String,
    pub file: String,
    pub sha256: Option<String>,
    pub dim: usize,
    pub preprocessing: String,
    pub licence: String,
    pub source: String,
    /// The command (or action) that produces the weights file.
    pub make: String,
}

#[derive(Debug, Clone, Deserialize)]
struct ManifestFile {
    format: String,
    models: Vec<ModelEntry>,
}

/// The manifest compiled into the binary (the file in the repo is the source of truth).
const MANIFEST_JSON: &str = include_str!("../../models/manifest.json");

/// Parse the model manifest (the one compiled in from `models/manifest.json`).
pub fn manifest() -> Result<Vec<ModelEntry>, FeatureError> {
    parse_manifest(MANIFEST_JSON, "models/manifest.json")
}

fn parse_manifest(text: &str, path: &str) -> Result<Vec<ModelEntry>, FeatureError> {
    let m: ManifestFile = serde_json::from_str(text)
        .map_err(|e| FeatureError::BadManifest { path: path.into(), message: e.to_string() })?;
    if m.format != "vloc-models/1" {
        return Err(FeatureError::BadManifest {
            path: path.into(),
            message: format!("format '{}', expected 'vloc-models/1'", m.format),
        });
    }
    Ok(m.models)
}

/// The manifest entry of a model.
pub fn model_entry(name: &str) -> Result<ModelEntry, FeatureError> {
    manifest()?
        .into_iter()
        .find(|m| m.name == name)
        .ok_or_else(|| FeatureError::UnknownModel(name.to_string()))
}

/// Directory holding the weight files: `$VLOC_MODELS_DIR`, else `./models` when it exists, else
/// the `models/` of the source tree this binary was built from.
pub fn models_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("VLOC_MODELS_DIR") {
        return PathBuf::from(d);
    }
    let local = PathBuf::from("models");
    if local.join("manifest.json").is_file() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models")
}

/// Where a model's default weights live.
pub fn default_weights_path(name: &str) -> Result<PathBuf, FeatureError> {
    Ok(models_dir().join(model_entry(name)?.file))
}

/// Decode an image file to RGB; the error names the file.
pub fn read_image(path: &Path) -> Result<RgbImage, FeatureError> {
    crate::imageio::read_image_file(path).map_err(|e| FeatureError::BadImage { what: path.display().to_string(), message: e.to_string() })
}

/// One model of the manifest and whether its default weights file is present.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelStatus {
    #[serde(flatten)]
    pub entry: ModelEntry,
    pub path: String,
    pub present: bool,
}

/// Every manifest model with the state of its default weights (for `vloc models list`).
pub fn models_status() -> Result<Vec<ModelStatus>, FeatureError> {
    let dir = models_dir();
    Ok(manifest()?
        .into_iter()
        .map(|entry| {
            let path = dir.join(&entry.file);
            ModelStatus { present: path.is_file(), path: path.display().to_string(), entry }
        })
        .collect())
}

/// Descriptor options that change what a model outputs (not which weights it uses).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Options {
    pub vgg_output: vgg16::Output,
    pub mae_pool: mae::Pool,
    /// Images per forward pass inside `embed` (bounds memory); 0 means the default (8).
    pub batch: usize,
}

/// Load a model by name with its default options; `weights` overrides the manifest's file.
pub fn load(name: &str, weights: Option<&Path>) -> Result<Box<dyn FeatureExtractor>, FeatureError> {
    load_with(name, weights, &Options::default())
}

/// Load a model by name with descriptor options.
pub fn load_with(name: &str, weights: Option<&Path>, opts: &Options) -> Result<Box<dyn FeatureExtractor>, FeatureError> {
    Ok(Box::new(CandleExtractor::load(name, weights, opts)?))
}

/// Read a weights file (`.safetensors`, or a zip `.pth`/`.pt`/`.bin` torch state dict) and hash it once.
pub fn open_weights(path: &Path, device: &Device) -> Result<(VarBuilder<'static>, String), FeatureError> {
    let bad = |message: String| FeatureError::BadWeights { path: path.display().to_string(), message };
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "safetensors" => {
            let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
            let sha = crate::util::sha256_bytes(&bytes);
            let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, device)
                .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
            Ok((vb, sha))
        }
        "pth" | "pt" | "bin" => {
            let sha = crate::util::sha256_file(path).map_err(|e| bad(format!("cannot read: {e}")))?;
            let vb = VarBuilder::from_pth(path, DType::F32, device)
                .map_err(|e| bad(format!("not a zip torch state dict (legacy .pth files need converting): {e}")))?;
            Ok((vb, sha))
        }
        other => Err(bad(format!("unsupported extension '{other}': expected .safetensors, .pth, .pt or .bin"))),
    }
}

/// A candle model behind the [`FeatureExtractor`] trait.
pub struct CandleExtractor {
    name: String,
    dim: usize,
    preprocess: Preprocess,
    description: String,
    sha256: String,
    model: Box<dyn Module + Send + Sync>,
    device: Device,
    batch: usize,
}

impl CandleExtractor {
    pub fn load(name: &str, weights: Option<&Path>, opts: &Options) -> Result<Self, FeatureError> {
        let entry = model_entry(name)?;
        let path = match weights {
            Some(p) => p.to_path_buf(),
            None => models_dir().join(&entry.file),
        };
        if !path.is_file() {
            return Err(FeatureError::MissingWeights { path: path.display().to_string(), hint: format!("make it with: {}", entry.make) });
        }
        let device = Device::Cpu;
        let (vb, sha256) = open_weights(&path, &device)?;
        if weights.is_none() {
            if let Some(want) = &entry.sha256 {
                if *want != sha256 {
                    tracing::warn!(path = %path.display(), want, got = %sha256, "weights differ from the manifest's sha256");
                }
            }
        }
        let bad = |e: candle_core::Error| FeatureError::BadWeights { path: path.display().to_string(), message: e.to_string() };
        let preprocess = preprocess::for_model(name)?;
        let (model, dim, extra): (Box<dyn Module + Send + Sync>, usize, String) = match name {
            "efficientnet-lite0" => {
                let m = efficientnet_lite0::EfficientNetLite::new(vb, efficientnet_lite0::Config::lite0()).map_err(bad)?;
                (Box::new(m), 1280, "global average pool of the 1280-d head".into())
            }
            "vgg16" => {
                let m = vgg16::Vgg16::new(vb, vgg16::Config::vgg16(), opts.vgg_output).map_err(bad)?;
                let dim = m.dim();
                (Box::new(m), dim, opts.vgg_output.describe())
            }
            "mae-vit-b16" => {
                let m = mae::MaeEncoder::new(vb, mae::Config::vit_base_patch16_224(), opts.mae_pool).map_err(bad)?;
                (Box::new(m), 768, opts.mae_pool.describe())
            }
            other => return Err(FeatureError::UnknownModel(other.to_string())),
        };
        let description = format!("{}; descriptor: {extra}, L2-normalised", preprocess.describe());
        Ok(Self {
            name: name.to_string(),
            dim,
            preprocess,
            description,
            sha256,
            model,
            device,
            batch: if opts.batch == 0 { 8 } else { opts.batch },
        })
    }

    /// The model's raw (un-normalised) descriptors of an already preprocessed `(n, 3, h, w)` batch.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, FeatureError> {
        Ok(self.model.forward(x)?)
    }

    pub fn preprocess(&self) -> &Preprocess {
        &self.preprocess
    }
}

impl FeatureExtractor for CandleExtractor {
    fn name(&self) -> &str {
        &self.name
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn preprocessing(&self) -> String {
        self.description.clone()
    }
    fn weights_sha256(&self) -> &str {
        &self.sha256
    }
    fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, FeatureError> {
        let mut out = Vec::with_capacity(images.len());
        for chunk in images.chunks(self.batch) {
            let x = self.preprocess.tensor(chunk, &self.device)?;
            out.extend(kernels::layers::l2_rows(&self.forward(&x)?)?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manifest_lists_every_model_once() {
        let m = manifest().unwrap();
        let names: Vec<&str> = m.iter().map(|e| e.name.as_str()).collect();
        assert_eq!(names, MODEL_NAMES);
        assert_eq!(model_entry("vgg16").unwrap().dim, 4096);
        // The manifest's text and the code's preprocessing agree.
        for e in &m {
            assert_eq!(e.preprocessing, preprocess_for(&e.name).unwrap().describe(), "{}", e.name);
        }
        assert!(matches!(model_entry("resnet50"), Err(FeatureError::UnknownModel(_))));
        assert!(parse_manifest("{\"format\": \"x\", \"models\": []}", "m.json").is_err());
    }

    #[test]
    fn missing_weights_names_file_and_command() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("nope.safetensors");
        let err = load("efficientnet-lite0", Some(&p)).err().expect("must fail");
        let msg = err.to_string();
        assert!(msg.contains("nope.safetensors") && msg.contains("convert_efficientnet_lite0.py"), "{msg}");
        let err = load("vgg16", Some(Path::new("x.onnx"))).err().unwrap().to_string();
        assert!(err.contains("x.onnx"), "{err}");
    }

    #[test]
    fn bad_weights_file_is_a_clear_error() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("junk.safetensors");
        std::fs::write(&p, b"not safetensors").unwrap();
        let msg = load("efficientnet-lite0", Some(&p)).err().unwrap().to_string();
        assert!(msg.contains("junk.safetensors") && msg.contains("safetensors"), "{msg}");
    }
}
