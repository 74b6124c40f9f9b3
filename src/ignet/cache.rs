//! On-disk cache of frozen-encoder embeddings, so training never re-runs the CNN.
//!
//! One safetensors file per dataset directory and encoder:
//! `DIR/cache/ignet-embeddings-<model>-<sha256[..12]>.safetensors`, holding one `(n, dim)` f32
//! tensor `embeddings` (row i = image i) and, in the header metadata, the encoder name, its
//! weights' sha256, the dimension, and the image list (paths relative to `DIR`, with each file's
//! sha256). Loading checks all of them against the request; any mismatch (another encoder,
//! other weights, images added, removed, reordered or re-rendered) rebuilds the file. Written
//! atomically (temp file + rename): a stopped run leaves no half cache.
//!
//! Images with identical bytes are embedded once: an expert trajectory on the grid shows the
//! same rendered state image as other trajectories through that state (on freedoom2 MAP01,
//! 13942 offline images hold 5082 distinct files), and equal bytes decode to equal pixels, so
//! this changes no value and cuts the CNN work 2.7x.

use super::IgNetError;
use crate::features::FeatureExtractor;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

const FORMAT: &str = "vloc-ignet-embeddings/1";
const META_KEY: &str = "vloc.ignet.embeddings";
/// Images decoded and embedded per progress tick.
const CHUNK: usize = 32;

/// The identity the cache is validated against.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CacheKey {
    pub format: String,
    pub encoder: String,
    pub encoder_sha256: String,
    pub dim: usize,
    /// (path relative to the dataset dir, sha256 of the file), in row order.
    pub images: Vec<(String, String)>,
}

/// Embeddings of a dataset's images, row-major `(images.len(), dim)`.
#[derive(Debug, Clone)]
pub struct Embeddings {
    pub key: CacheKey,
    pub data: Vec<f32>,
    /// Where the cache file is.
    pub path: PathBuf,
    /// True when read from an existing, valid cache file (false: computed now).
    pub from_cache: bool,
}

impl Embeddings {
    pub fn dim(&self) -> usize {
        self.key.dim
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.key.dim..(i + 1) * self.key.dim]
    }
}

/// The cache file of a dataset directory for an encoder.
pub fn cache_path(dataset: &Path, encoder: &str, encoder_sha256: &str) -> PathBuf {
    let short = &encoder_sha256[..encoder_sha256.len().min(12)];
    dataset.join("cache").join(format!("ignet-embeddings-{encoder}-{short}.safetensors"))
}

fn key_for(dataset: &Path, images: &[String], enc: &dyn FeatureExtractor) -> Result<CacheKey, IgNetError> {
    use rayon::prelude::*;
    let list = images
        .par_iter()
        .map(|im| {
            let p = dataset.join(im);
            let sha = crate::util::sha256_file(&p).map_err(|e| IgNetError::Dataset {
                path: p.display().to_string(),
                message: format!("image listed by the dataset cannot be read: {e}"),
            })?;
            Ok((im.clone(), sha))
        })
        .collect::<Result<Vec<_>, IgNetError>>()?;
    Ok(CacheKey {
        format: FORMAT.into(),
        encoder: enc.name().to_string(),
        encoder_sha256: enc.weights_sha256().to_string(),
        dim: enc.dim(),
        images: list,
    })
}

/// Read a cache file; `Ok(None)` when it is absent or does not match `want` (the reason is logged).
fn read(path: &Path, want: &CacheKey) -> Result<Option<Vec<f32>>, IgNetError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(IgNetError::Checkpoint { path: path.display().to_string(), message: format!("cannot read: {e}") }),
    };
    let stale = |why: &str| {
        tracing::info!(path = %path.display(), why, "embedding cache is stale: recomputing");
        Ok(None)
    };
    let Ok(st) = safetensors::SafeTensors::deserialize(&bytes) else { return stale("not a safetensors file") };
    let Ok((_, header)) = safetensors::SafeTensors::read_metadata(&bytes) else { return stale("unreadable header") };
    let Some(meta) = header.metadata().as_ref().and_then(|m| m.get(META_KEY)) else { return stale("no cache metadata") };
    let Ok(key) = serde_json::from_str::<CacheKey>(meta) else { return stale("bad cache metadata") };
    if key.format != want.format || key.encoder != want.encoder || key.encoder_sha256 != want.encoder_sha256 || key.dim != want.dim {
        return stale("other encoder or weights");
    }
    if key.images != want.images {
        return stale("the image list differs");
    }
    let Ok(t) = st.tensor("embeddings") else { return stale("no embeddings tensor") };
    if t.dtype() != safetensors::Dtype::F32 || t.shape() != [want.images.len(), want.dim] {
        return stale("embeddings tensor has the wrong shape");
    }
    let data: Vec<f32> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if data.iter().any(|v| !v.is_finite()) {
        return stale("non-finite values");
    }
    Ok(Some(data))
}

fn write(path: &Path, key: &CacheKey, data: &[f32]) -> Result<(), IgNetError> {
    let bad = |message: String| IgNetError::Checkpoint { path: path.display().to_string(), message };
    let mut tensors = crate::util::F32Tensors::new();
    tensors.push("embeddings", vec![key.images.len(), key.dim], data);
    let meta = HashMap::from([(META_KEY.to_string(), serde_json::to_string(key).expect("json"))]);
    let out = tensors.to_bytes(meta).map_err(bad)?;
    crate::util::write_atomic(path, &out).map_err(|e| bad(format!("cannot write: {e}")))
}

/// The embeddings of `images` (paths relative to `dataset`) under `enc`: read from the cache
/// when it is valid, otherwise computed (with a progress bar when `progress`) and cached.
pub fn embeddings(dataset: &Path, images: &[String], enc: &dyn FeatureExtractor, progress: bool) -> Result<Embeddings, IgNetError> {
    let key = key_for(dataset, images, enc)?;
    let path = cache_path(dataset, enc.name(), enc.weights_sha256());
    if let Some(data) = read(&path, &key)? {
        return Ok(Embeddings { key, data, path, from_cache: true });
    }
    // Distinct contents in first-seen order; `slot[i]` = the distinct image row i shows.
    let (first, slot) = crate::util::distinct_first_seen(key.images.iter().map(|(_, sha)| sha.as_str()));
    let unique: Vec<&str> = first.iter().map(|&i| images[i].as_str()).collect();
    let pb = if progress { crate::util::progress(unique.len() as u64, "embedding") } else { indicatif::ProgressBar::hidden() };
    let log_lines = progress && pb.is_hidden();
    let mut distinct = Vec::with_capacity(unique.len() * key.dim);
    for (c, chunk) in unique.chunks(CHUNK).enumerate() {
        let imgs = chunk
            .iter()
            .map(|im| crate::features::read_image(&dataset.join(im)))
            .collect::<Result<Vec<_>, _>>()?;
        for e in enc.embed(&imgs)? {
            if e.len() != key.dim {
                return Err(IgNetError::Data(format!("encoder {} returned a {}-d embedding, expected {}", enc.name(), e.len(), key.dim)));
            }
            distinct.extend(e);
        }
        pb.inc(chunk.len() as u64);
        // No terminal (a background run): a line every ~500 images instead of the bar.
        if log_lines && (c + 1) % (500 / CHUNK) == 0 {
            eprintln!("embedding: {}/{} distinct images", pb.position(), unique.len());
        }
    }
    let mut data = Vec::with_capacity(images.len() * key.dim);
    for &u in &slot {
        data.extend_from_slice(&distinct[u * key.dim..(u + 1) * key.dim]);
    }
    pb.finish_and_clear();
    write(&path, &key, &data)?;
    Ok(Embeddings { key, data, path, from_cache: false })
}
