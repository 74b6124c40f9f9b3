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
    /// Keep the descriptors embedded so far in this file (see [`resume_file`]) so that an
    /// interrupted build resumes from them; removed when the embedding stage ends.
    pub resume: Option<std::path::PathBuf>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self { batch: 16, hnsw: Some(HnswParams::default()), progress: true, resume: None }
    }
}

/// The resume file of an index directory: `<dir>.partial-embeddings`, beside it.
pub fn resume_file(out: &Path) -> std::path::PathBuf {
    let mut p = out.as_os_str().to_owned();
    p.push(".partial-embeddings");
    std::path::PathBuf::from(p)
}

/// Descriptors embedded so far, kept across an interruption: a JSON header line (what they
/// were made by and from, the batch size, since batches bound the kernels' work) and then the
/// f32 rows, appended a batch at a time. Only the rows counted in `<file>.done` (written
/// atomically after the rows are synced) are trusted.
struct Partial {
    file: std::fs::File,
    path: std::path::PathBuf,
    done_path: std::path::PathBuf,
    header_len: u64,
    synced: Instant,
}

impl Partial {
    /// Open (or start) the file for this build; returns it with the rows already done.
    fn open(path: &Path, key: &str, dim: usize, batch: usize, n: usize) -> Result<(Self, Vec<f32>), IndexError> {
        use std::io::{Read, Seek, Write};
        let io = |e| IndexError::io(path, e);
        let mut done_path = path.as_os_str().to_owned();
        done_path.push(".done");
        let done_path = std::path::PathBuf::from(done_path);
        let header = format!("{key}\n");
        let done_rows = std::fs::read_to_string(&done_path).ok().and_then(|s| s.trim().parse::<usize>().ok());
        if let (Some(rows), Ok(mut f)) = (done_rows, std::fs::OpenOptions::new().read(true).write(true).open(path)) {
            let mut head = vec![0u8; header.len()];
            let ok = f.read_exact(&mut head).is_ok() && head == header.as_bytes() && rows <= n && rows % batch == 0;
            let need = header.len() as u64 + (rows * dim * 4) as u64;
            if ok && f.metadata().map_err(io)?.len() >= need {
                let mut buf = vec![0u8; rows * dim * 4];
                f.read_exact(&mut buf).map_err(io)?;
                f.set_len(need).map_err(io)?;
                f.seek(std::io::SeekFrom::End(0)).map_err(io)?;
                let rows_f32 = buf.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                return Ok((Self { file: f, path: path.to_path_buf(), done_path, header_len: header.len() as u64, synced: Instant::now() }, rows_f32));
            }
        }
        // The file sits beside the index directory, whose parent may not exist yet (a new
        // `--index-dir`): the save would create it, the first batch comes before that.
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let mut f = std::fs::File::create(path).map_err(io)?;
        f.write_all(header.as_bytes()).map_err(io)?;
        crate::util::write_atomic(&done_path, b"0").map_err(io)?;
        Ok((Self { file: f, path: path.to_path_buf(), done_path, header_len: header.len() as u64, synced: Instant::now() }, Vec::new()))
    }

    /// Append rows; every few seconds sync them and record how many are safe.
    fn append(&mut self, rows: &[f32], total_rows: usize, dim: usize) -> Result<(), IndexError> {
        use std::io::Write;
        let io = |e| IndexError::io(&self.path, e);
        let bytes: Vec<u8> = rows.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.file.write_all(&bytes).map_err(io)?;
        // Every 5 s (VLOC_RESUME_SYNC_SECS): a sync per batch would cost more than the batch.
        let every = std::env::var("VLOC_RESUME_SYNC_SECS").ok().and_then(|v| v.parse::<f64>().ok()).unwrap_or(5.0);
        if self.synced.elapsed().as_secs_f64() >= every {
            self.file.sync_data().map_err(io)?;
            debug_assert_eq!(self.file.metadata().map(|m| m.len()).ok(), Some(self.header_len + (total_rows * dim * 4) as u64));
            crate::util::write_atomic(&self.done_path, total_rows.to_string().as_bytes()).map_err(io)?;
            self.synced = Instant::now();
        }
        Ok(())
    }

    fn remove(self) {
        let _ = std::fs::remove_file(&self.done_path);
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Decode an image file (PNG/JPEG) to RGB8, naming the file on failure.
pub fn load_rgb(path: &Path) -> Result<RgbImage, IndexError> {
    crate::imageio::read_image_file(path).map_err(|e| IndexError::Image { path: path.display().to_string(), message: e.to_string() })
}

/// Embed every image of `set` with `extractor` and build the index (not yet saved). Files with
/// the same bytes are embedded once (IG-Net's trajectories pass the same grid state's view many
/// times: 30,785 frames of 13,264 distinct images on MAP12), their rows copied.
pub fn build_from_set(set: &PosedImageSet, extractor: &dyn FeatureExtractor, opts: &BuildOptions) -> Result<PlaceIndex, IndexError> {
    if opts.batch == 0 {
        return Err(IndexError::Param("batch size 0".into()));
    }
    if let Some(p) = &opts.hnsw {
        p.validate().map_err(IndexError::Param)?;
    }
    let dim = extractor.dim();
    let n = set.entries.len();
    let hashes: Vec<String> = set
        .entries
        .par_iter()
        .map(|e| {
            let p = set.image_path(e);
            crate::util::sha256_file(&p).map_err(|err| IndexError::Image { path: p.display().to_string(), message: err.to_string() })
        })
        .collect::<Result<_, _>>()?;
    // Distinct contents in first-seen order; `slot[i]` = the distinct image entry i shows.
    let (unique, slot) = crate::util::distinct_first_seen(hashes.iter());
    let m = unique.len();
    let pb = crate::util::progress(m as u64, "embedding");
    if !opts.progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let t0 = Instant::now();
    let mut descriptors = Vec::with_capacity(m * dim);
    let mut partial = None;
    if let Some(path) = &opts.resume {
        let info = dataset_info(set)?;
        let model = ModelInfo::of(extractor);
        let key = serde_json::json!({"model": model.name, "weights_sha256": model.weights_sha256, "dim": dim, "images": n,
            "distinct": m, "poses_sha256": info.poses_sha256, "root": info.path, "batch": opts.batch})
        .to_string();
        let (p, done) = Partial::open(path, &key, dim, opts.batch, m)?;
        if !done.is_empty() {
            eprintln!("resuming the embedding from {}: {} of {m} distinct images done", path.display(), done.len() / dim);
        }
        descriptors.extend_from_slice(&done);
        partial = Some(p);
    }
    let skip = descriptors.len() / dim.max(1);
    pb.inc(skip as u64);
    for chunk in unique[skip..].chunks(opts.batch) {
        let chunk: Vec<&crate::dataset::PosedImage> = chunk.iter().map(|&i| &set.entries[i]).collect();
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
        if let Some(p) = &mut partial {
            let rows = descriptors.len() / dim;
            p.append(&descriptors[(rows - chunk.len()) * dim..], rows, dim)?;
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    if let Some(p) = partial {
        p.remove();
    }
    if m < n {
        let distinct = std::mem::take(&mut descriptors);
        descriptors = Vec::with_capacity(n * dim);
        for &u in &slot {
            descriptors.extend_from_slice(&distinct[u * dim..(u + 1) * dim]);
        }
    }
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
