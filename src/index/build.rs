//! Building an index from a posed-image set: parallel decoding, batched embedding, HNSW.

use super::{dataset_info, HnswParams, IndexError, ModelInfo, PlaceIndex};
use crate::dataset::PosedImageSet;
use crate::features::FeatureExtractor;
use image::RgbImage;
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// Images decoded (in parallel) and embedded per extractor call.
    pub batch: usize,
    /// HNSW graph parameters; `None` builds an exact-only index.
    pub hnsw: Option<HnswParams>,
    /// Show progress bars (images/s, ETA).
    pub progress: bool,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self { batch: 16, hnsw: Some(HnswParams::default()), progress: true }
    }
}

/// Decode an image file (PNG/JPEG) to RGB8, naming the file on failure.
pub fn load_rgb(path: &Path) -> Result<RgbImage, IndexError> {
    crate::imageio::read_image_file(path).map_err(|e| IndexError::Image { path: path.display().to_string(), message: e.to_string() })
}

/// Embed every image of `set` with `extractor` and build the index (not yet saved).
pub fn build_from_set(set: &PosedImageSet, extractor: &dyn FeatureExtractor, opts: &BuildOptions) -> Result<PlaceIndex, IndexError> {
    if opts.batch == 0 {
        return Err(IndexError::Param("batch size 0".into()));
    }
    if let Some(p) = &opts.hnsw {
        p.validate().map_err(IndexError::Param)?;
    }
    let dim = extractor.dim();
    let n = set.entries.len();
    let pb = crate::util::progress(n as u64, "embedding");
    if !opts.progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let t0 = Instant::now();
    let mut descriptors = Vec::with_capacity(n * dim);
    for chunk in set.entries.chunks(opts.batch) {
        // Decoding is independent per image: spread it over the pool; the extractor then
        // parallelises the forward pass itself.
        let images: Vec<RgbImage> = chunk.par_iter().map(|e| load_rgb(&set.image_path(e))).collect::<Result<_, _>>()?;
        let out = extractor.embed(&images)?;
        if out.len() != images.len() {
            return Err(IndexError::Dimension { what: format!("{} output batch", extractor.name()), expected: images.len(), actual: out.len() });
        }
        for (e, d) in chunk.iter().zip(out) {
            if d.len() != dim {
                return Err(IndexError::Dimension { what: format!("descriptor of '{}'", e.image), expected: dim, actual: d.len() });
            }
            descriptors.extend_from_slice(&d);
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    let embed_s = t0.elapsed().as_secs_f64();
    let mut index = PlaceIndex::from_parts(ModelInfo::of(extractor), dim, descriptors, set.entries.clone(), Some(dataset_info(set)?))?;
    index.meta.build_seconds.insert("embedding".into(), embed_s);
    if let Some(params) = opts.hnsw {
        let pb = crate::util::progress(n as u64, "hnsw");
        if !opts.progress {
            pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        index.build_hnsw(params, &|done| pb.set_position(done as u64))?;
        pb.finish_and_clear();
    }
    Ok(index)
}
