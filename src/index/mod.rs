//! The place index: global descriptors of posed database images, searchable exactly (a
//! SIMD matrix-vector scan) or approximately (HNSW), persisted as a checksummed directory.
//!
//! On disk, `index/<name>/`:
//! - `meta.json`: format, vloc version, model (name, weights sha256, preprocessing), dim,
//!   count, HNSW parameters, every file's name + size + sha256, the source dataset + hash;
//! - `descriptors.f32`: `count x dim` little-endian f32, row-major, rows L2-normalised;
//! - `poses.csv`: the posed-image format of `crate::dataset` (row i = descriptor i);
//! - `<basename>.hnsw.graph` / `.hnsw.data`: the hnsw_rs dump (basename recorded in meta).
//!
//! The directory is written in a temporary sibling and renamed into place, so a reader
//! sees a complete index or none. Loading checks sizes, checksums and counts before trusting
//! anything, and reports what is wrong with which file as an [`IndexError`].

mod build;
pub mod exact;
mod flat;
pub mod graph;
pub mod sq8;

pub use build::{build_from_set, load_rgb, resume_file, BuildOptions};
pub use graph::{HnswGraph, HnswParams, Quantization};
pub use sq8::Sq8;

use crate::dataset::{DatasetError, PosedImage, PosedImageSet};
use crate::features::{FeatureError, FeatureExtractor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::io::Write;
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "vloc-index/1";
pub const META_FILE: &str = "meta.json";
pub const DESCRIPTORS_FILE: &str = "descriptors.f32";
pub const POSES_FILE: &str = crate::dataset::POSES_FILE;
pub const HNSW_BASENAME: &str = "hnsw";
/// With `SearchMode::Auto`, databases up to this size are scanned (8-bit codes, then the best
/// [`AUTO_RESCORE`] re-scored in f32): at 8k x 1280 that reads 10 MB, well under a
/// millisecond, and HNSW would not be much faster.
pub const AUTO_EXACT_MAX: usize = 8192;
/// Candidates the 8-bit scan hands to the f32 re-scoring under `SearchMode::Auto` (at least
/// 4k). On the default map (1,994 Lite0 descriptors, the 7,976 grid views as queries) the
/// re-scored top 10 equals the f32 scan's for 7,975 queries and the top 1 for all, at 0.17 ms
/// instead of 0.74 per query.
pub const AUTO_RESCORE: usize = 64;
/// Unit-norm tolerance for stored descriptors (f32 rounding of a normalised 4096-d vector is ~1e-6).
const NORM_TOLERANCE: f32 = 1e-3;

#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a vloc index: {META_FILE} not found (build one with `vloc index build`)")]
    NotAnIndex { path: String },
    #[error("{path} already exists (pass --force to replace it)")]
    Exists { path: String },
    #[error("{path}: unsupported index format '{found}' (expected '{FORMAT}')")]
    UnsupportedFormat { path: String, found: String },
    #[error("{path}: corrupt: {message}")]
    Corrupt { path: String, message: String },
    #[error("{path}: truncated: {actual} bytes, expected {expected}")]
    Truncated { path: String, expected: u64, actual: u64 },
    #[error("{path}: checksum mismatch: sha256 {actual}, meta.json records {expected}")]
    ChecksumMismatch { path: String, expected: String, actual: String },
    #[error("model mismatch: the index was built with {field} = '{index}', the extractor has '{extractor}' (rebuild the index or pass the matching --model/--weights)")]
    ModelMismatch { field: String, index: String, extractor: String },
    #[error("{what}: dimension {actual}, expected {expected}")]
    Dimension { what: String, expected: usize, actual: usize },
    #[error("{what}: {message}")]
    BadVector { what: String, message: String },
    #[error("image {path}: {message}")]
    Image { path: String, message: String },
    #[error("HNSW {path}: {message}")]
    Hnsw { path: String, message: String },
    #[error("invalid parameter: {0}")]
    Param(String),
    #[error("the index is empty: a place index needs at least one image")]
    Empty,
    #[error(transparent)]
    Feature(#[from] FeatureError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

impl crate::util::Classify for IndexError {
    /// True for errors caused by the caller's input (files, parameters, model choice) rather
    /// than by the machine (I/O). The CLI maps these to exit code 2.
    fn is_bad_input(&self) -> bool {
        match self {
            // A file missing from an index or a dataset is the input's fault; other I/O is not.
            IndexError::Io { source, .. } => source.kind() == std::io::ErrorKind::NotFound,
            IndexError::NotAnIndex { .. }
            | IndexError::Exists { .. }
            | IndexError::UnsupportedFormat { .. }
            | IndexError::Corrupt { .. }
            | IndexError::Truncated { .. }
            | IndexError::ChecksumMismatch { .. }
            | IndexError::ModelMismatch { .. }
            | IndexError::Dimension { .. }
            | IndexError::BadVector { .. }
            | IndexError::Image { .. }
            | IndexError::Hnsw { .. }
            | IndexError::Param(_)
            | IndexError::Empty => true,
            IndexError::Feature(e) => crate::util::Classify::is_bad_input(e),
            IndexError::Dataset(e) => crate::util::Classify::is_bad_input(e),
        }
    }
}

impl IndexError {
    fn io(path: &Path, source: std::io::Error) -> Self {
        IndexError::Io { path: path.display().to_string(), source }
    }
    fn corrupt(path: &Path, message: impl Into<String>) -> Self {
        IndexError::Corrupt { path: path.display().to_string(), message: message.into() }
    }
}

/// Which extractor produced the descriptors: an index is only valid with the same one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub name: String,
    pub weights_sha256: String,
    pub preprocessing: String,
}

impl ModelInfo {
    pub fn of(extractor: &dyn FeatureExtractor) -> Self {
        Self {
            name: extractor.name().to_string(),
            weights_sha256: extractor.weights_sha256().to_string(),
            preprocessing: extractor.preprocessing(),
        }
    }
}

/// One stored file: name inside the index directory, size and sha256.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileInfo {
    pub name: String,
    pub bytes: u64,
    pub sha256: String,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct IndexFiles {
    pub descriptors: FileInfo,
    pub poses: FileInfo,
    pub hnsw_graph: Option<FileInfo>,
    pub hnsw_data: Option<FileInfo>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HnswMeta {
    pub params: HnswParams,
    pub max_layer: usize,
    /// Distance used inside the graph (on L2-normalised vectors, same ranking as the dot product).
    pub distance: String,
    /// The 8-bit quantizer of an `sq8` graph (absent for f32 graphs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quantizer: Option<Sq8>,
    /// The basename hnsw_rs wrote (`<basename>.hnsw.graph`, `.hnsw.data`).
    pub basename: String,
}

/// The database the index was built from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub path: String,
    /// sha256 of its poses.csv.
    pub poses_sha256: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexMeta {
    pub format: String,
    pub vloc_version: String,
    pub model: ModelInfo,
    pub dim: usize,
    pub count: usize,
    /// Similarity measure of the scores (cosine = dot product of unit vectors).
    pub similarity: String,
    /// Encoding of the descriptor file.
    pub descriptor_encoding: String,
    pub hnsw: Option<HnswMeta>,
    /// Filled in by `save` (None before the index was ever written).
    pub files: Option<IndexFiles>,
    pub dataset: Option<DatasetInfo>,
    pub created_unix_s: u64,
    /// Seconds spent per build stage (embedding, hnsw), for `index info`.
    #[serde(default)]
    pub build_seconds: std::collections::BTreeMap<String, f64>,
}

/// How to search.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SearchMode {
    /// Exact for small databases (<= [`AUTO_EXACT_MAX`]) or without a graph, HNSW otherwise.
    Auto,
    /// Brute force over all descriptors (parallel over rows for large databases).
    Exact,
    /// Brute force over 8-bit codes of the descriptors (a quarter of the bytes), then the best
    /// `rescore` (at least k) re-scored with the f32 descriptors.
    Scan8 { rescore: usize },
    /// HNSW with this candidate list size (>= k).
    Hnsw { ef: usize },
}

/// How many 8-bit-scan candidates are re-scored in f32 for `k` matches: [`AUTO_RESCORE`], at least 4k.
pub fn scan8_rescore(k: usize) -> usize {
    AUTO_RESCORE.max(4 * k)
}

impl SearchMode {
    /// The 8-bit scan for `k` matches (see [`scan8_rescore`]).
    pub fn scan8(k: usize) -> SearchMode {
        SearchMode::Scan8 { rescore: scan8_rescore(k) }
    }
}

/// The search a user picks (CLI `--search`, server settings); [`SearchKind::mode`] makes it a
/// [`SearchMode`] for a given k and index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum SearchKind {
    /// 8-bit scan + f32 re-scoring below 8192 entries or without a graph, HNSW above.
    #[default]
    Auto,
    /// f32 scan of every descriptor.
    Exact,
    /// 8-bit scan of every descriptor, the best 64 (at least 4k) re-scored in f32.
    Scan8,
    Hnsw,
}

impl SearchKind {
    /// `ef`: the HNSW candidate list size (default: the index's `ef_search`, else 64).
    pub fn mode(self, k: usize, ef: Option<usize>, index: &PlaceIndex) -> SearchMode {
        match self {
            SearchKind::Auto => SearchMode::Auto,
            SearchKind::Exact => SearchMode::Exact,
            SearchKind::Scan8 => SearchMode::scan8(k),
            SearchKind::Hnsw => SearchMode::Hnsw { ef: ef.or(index.meta.hnsw.as_ref().map(|h| h.params.ef_search)).unwrap_or(64) },
        }
    }
}

/// One search result: the database row and its cosine similarity with the query.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Hit {
    pub id: usize,
    pub similarity: f32,
}

/// Descriptors + poses + image names, with an optional HNSW graph over the descriptors.
#[derive(Debug)]
pub struct PlaceIndex {
    pub meta: IndexMeta,
    descriptors: Vec<f32>,
    entries: Vec<PosedImage>,
    graph: Option<HnswGraph>,
    /// 8-bit codes of `descriptors` for `SearchMode::Scan8`, made on first use.
    codes: std::sync::OnceLock<(Sq8, Vec<i8>)>,
}

/// Check that `v` is finite and non-zero and scale it to unit length in place.
pub fn normalize(v: &mut [f32], what: &str) -> Result<(), IndexError> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(IndexError::BadVector { what: what.into(), message: format!("component {i} is {}", v[i]) });
    }
    let n = exact::dot(v, v).sqrt();
    if !(n > 1e-20) || !n.is_finite() {
        return Err(IndexError::BadVector { what: what.into(), message: format!("norm {n} cannot be normalised") });
    }
    v.iter_mut().for_each(|x| *x /= n);
    Ok(())
}

fn now_unix() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

impl PlaceIndex {
    /// Assemble an index from row-major descriptors (normalised here) and their posed images.
    pub fn from_parts(
        model: ModelInfo,
        dim: usize,
        mut descriptors: Vec<f32>,
        entries: Vec<PosedImage>,
        dataset: Option<DatasetInfo>,
    ) -> Result<Self, IndexError> {
        if entries.is_empty() {
            return Err(IndexError::Empty);
        }
        if dim == 0 {
            return Err(IndexError::Param("descriptor dimension 0".into()));
        }
        if descriptors.len() != entries.len() * dim {
            return Err(IndexError::Dimension {
                what: "descriptor matrix".into(),
                expected: entries.len() * dim,
                actual: descriptors.len(),
            });
        }
        for (i, row) in descriptors.chunks_exact_mut(dim).enumerate() {
            normalize(row, &format!("descriptor of '{}'", entries[i].image))?;
        }
        if let Some(e) = entries.iter().find(|e| !e.pose.is_finite()) {
            return Err(IndexError::BadVector { what: format!("pose of '{}'", e.image), message: "not finite".into() });
        }
        let meta = IndexMeta {
            format: FORMAT.into(),
            vloc_version: env!("CARGO_PKG_VERSION").into(),
            model,
            dim,
            count: entries.len(),
            similarity: "cosine (dot product of L2-normalised descriptors)".into(),
            descriptor_encoding: "f32 little-endian, row-major count x dim".into(),
            hnsw: None,
            files: None,
            dataset,
            created_unix_s: now_unix(),
            build_seconds: Default::default(),
        };
        Ok(Self { meta, descriptors, entries, graph: None, codes: Default::default() })
    }

    /// Build (or rebuild) the HNSW graph over the descriptors.
    pub fn build_hnsw(&mut self, params: HnswParams, on_progress: &(dyn Fn(usize) + Sync)) -> Result<(), IndexError> {
        params.validate().map_err(IndexError::Param)?;
        let t = std::time::Instant::now();
        let g = HnswGraph::build(&self.descriptors, self.meta.dim, params, on_progress);
        let distance = match params.quantization {
            Quantization::None => "L2 on unit vectors (hnsw_rs DistL2)",
            Quantization::Sq8 => "squared L2 on 8-bit codes of the unit vectors (vloc DistSq8), re-scored by dot product",
        };
        self.meta.hnsw = Some(HnswMeta {
            params,
            max_layer: graph::MAX_LAYER,
            distance: distance.into(),
            quantizer: g.quantizer(),
            basename: HNSW_BASENAME.into(),
        });
        self.graph = Some(g);
        self.meta.build_seconds.insert("hnsw".into(), t.elapsed().as_secs_f64());
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn dim(&self) -> usize {
        self.meta.dim
    }
    pub fn entries(&self) -> &[PosedImage] {
        &self.entries
    }
    pub fn descriptors(&self) -> &[f32] {
        &self.descriptors
    }
    pub fn descriptor(&self, id: usize) -> &[f32] {
        &self.descriptors[id * self.meta.dim..(id + 1) * self.meta.dim]
    }
    /// The 8-bit codes `SearchMode::Scan8` scans (made on first use; a quarter of the
    /// descriptors' memory). Call once up front to keep the encoding off the first query.
    pub fn scan8_codes(&self) -> &(Sq8, Vec<i8>) {
        self.codes.get_or_init(|| {
            let quant = Sq8::fit(&self.descriptors);
            (quant, quant.encode_matrix(&self.descriptors, self.meta.dim))
        })
    }

    /// True when `SearchMode::Auto` scans (8-bit) rather than walking the graph.
    pub fn auto_scans(&self) -> bool {
        self.graph.is_none() || self.len() <= AUTO_EXACT_MAX
    }

    pub fn has_hnsw(&self) -> bool {
        self.graph.is_some()
    }

    /// Refuse an extractor other than the one the index was built with: descriptors of two
    /// models (or two weight files) are not comparable, and the answer would be silently wrong.
    pub fn check_model(&self, extractor: &dyn FeatureExtractor) -> Result<(), IndexError> {
        let m = &self.meta.model;
        let mismatch = |field: &str, index: &str, ext: &str| IndexError::ModelMismatch {
            field: field.into(),
            index: index.into(),
            extractor: ext.into(),
        };
        if m.name != extractor.name() {
            return Err(mismatch("model", &m.name, extractor.name()));
        }
        if m.weights_sha256 != extractor.weights_sha256() {
            return Err(mismatch("weights sha256", &m.weights_sha256, extractor.weights_sha256()));
        }
        if self.meta.dim != extractor.dim() {
            return Err(mismatch("dim", &self.meta.dim.to_string(), &extractor.dim().to_string()));
        }
        let pre = extractor.preprocessing();
        if m.preprocessing != pre {
            return Err(mismatch("preprocessing", &m.preprocessing, &pre));
        }
        Ok(())
    }

    /// Top-`k` database rows for the query descriptor (normalised here), best first.
    pub fn search(&self, query: &[f32], k: usize, mode: SearchMode) -> Result<Vec<Hit>, IndexError> {
        if query.len() != self.meta.dim {
            return Err(IndexError::Dimension { what: "query descriptor".into(), expected: self.meta.dim, actual: query.len() });
        }
        let mut q = query.to_vec();
        normalize(&mut q, "query descriptor")?;
        Ok(self.search_normalized(&q, k, mode))
    }

    /// As [`search`](Self::search) for an already validated unit-length query.
    pub fn search_normalized(&self, q: &[f32], k: usize, mode: SearchMode) -> Vec<Hit> {
        let mode = match (mode, &self.graph) {
            (SearchMode::Auto, Some(g)) if self.len() > AUTO_EXACT_MAX => SearchMode::Hnsw { ef: g.params.ef_search },
            (SearchMode::Auto, _) => SearchMode::scan8(k),
            (SearchMode::Hnsw { .. }, None) => SearchMode::Exact,
            (m, _) => m,
        };
        let dim = self.meta.dim;
        match (mode, &self.graph) {
            // Re-scored with the exact dot product so that similarities do not depend on the
            // search mode (the graph's distance carries its own rounding or quantization).
            (SearchMode::Hnsw { ef }, Some(g)) => {
                g.search_rescored(&self.descriptors, dim, q, k, ef).into_iter().map(|(id, similarity)| Hit { id, similarity }).collect()
            }
            (SearchMode::Scan8 { rescore }, _) => {
                let (quant, codes) = self.scan8_codes();
                let mut scores = vec![0i32; self.len()];
                sq8::scan_into(codes, dim, &quant.encode(q), &mut scores);
                let cand = sq8::top_k_i32(&scores, rescore.max(k));
                let mut hits: Vec<Hit> = cand.into_iter().map(|id| Hit { id, similarity: exact::dot(self.descriptor(id), q) }).collect();
                hits.sort_by(|a, b| b.similarity.total_cmp(&a.similarity).then(a.id.cmp(&b.id)));
                hits.truncate(k);
                hits
            }
            _ => {
                let scores = exact::scan(&self.descriptors, self.meta.dim, q, true);
                exact::top_k(&scores, k).into_iter().map(|(id, similarity)| Hit { id, similarity }).collect()
            }
        }
    }

    /// Write the index to `dir` (a new directory; with `overwrite` an existing index there is
    /// replaced). Everything is written into a temporary sibling first and renamed into place.
    pub fn save(&mut self, dir: &Path, overwrite: bool) -> Result<(), IndexError> {
        if dir.exists() && !overwrite {
            return Err(IndexError::Exists { path: dir.display().to_string() });
        }
        let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| IndexError::io(parent, e))?;
        let tmp = tempfile::Builder::new().prefix(".vloc-index-").tempdir_in(parent).map_err(|e| IndexError::io(parent, e))?;
        let t = tmp.path();

        let desc_path = t.join(DESCRIPTORS_FILE);
        let (bytes, sha) = write_f32_le(&desc_path, &self.descriptors)?;
        let descriptors = FileInfo { name: DESCRIPTORS_FILE.into(), bytes, sha256: sha };

        PosedImageSet::write_poses(t, &self.entries)?;
        let poses = file_info(&t.join(POSES_FILE))?;

        let (mut hnsw_graph, mut hnsw_data) = (None, None);
        if let (Some(g), Some(hm)) = (&self.graph, self.meta.hnsw.as_mut()) {
            let basename = g.dump(t, HNSW_BASENAME).map_err(|message| IndexError::Hnsw { path: t.display().to_string(), message })?;
            let (gn, dn) = HnswGraph::file_names(&basename);
            hnsw_graph = Some(file_info(&t.join(gn))?);
            hnsw_data = Some(file_info(&t.join(dn))?);
            hm.basename = basename;
        }
        self.meta.files = Some(IndexFiles { descriptors, poses, hnsw_graph, hnsw_data });
        let json = serde_json::to_vec_pretty(&self.meta).expect("meta serialises");
        let meta_path = t.join(META_FILE);
        crate::util::write_atomic(&meta_path, &json).map_err(|e| IndexError::io(&meta_path, e))?;

        let tmp_path = tmp.keep();
        let result = replace_dir(&tmp_path, dir);
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&tmp_path);
        }
        result
    }

    /// Read and verify an index directory (sizes, checksums, counts, format) without panicking
    /// on any file content.
    pub fn load(dir: &Path) -> Result<Self, IndexError> {
        let meta = read_meta(dir)?;
        let files = meta.files.clone().ok_or_else(|| IndexError::corrupt(&dir.join(META_FILE), "no 'files' section"))?;
        let meta_path = dir.join(META_FILE);
        if meta.count == 0 || meta.dim == 0 {
            return Err(IndexError::corrupt(&meta_path, format!("count {} and dim {} must be positive", meta.count, meta.dim)));
        }
        let expected = (meta.count as u64).checked_mul(meta.dim as u64 * 4);
        if expected != Some(files.descriptors.bytes) {
            return Err(IndexError::corrupt(
                &meta_path,
                format!(
                    "descriptors.bytes = {} but count x dim x 4 = {} x {} x 4",
                    files.descriptors.bytes, meta.count, meta.dim
                ),
            ));
        }
        let raw = read_verified(dir, &files.descriptors)?;
        let descriptors: Vec<f32> = raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        drop(raw);
        let desc_path = dir.join(&files.descriptors.name);
        for (i, row) in descriptors.chunks_exact(meta.dim).enumerate() {
            let n2 = exact::dot(row, row);
            if !n2.is_finite() || (n2.sqrt() - 1.0).abs() > NORM_TOLERANCE {
                return Err(IndexError::corrupt(&desc_path, format!("row {i} is not a finite unit vector (norm^2 = {n2})")));
            }
        }

        read_verified(dir, &files.poses)?;
        if files.poses.name != POSES_FILE {
            return Err(IndexError::corrupt(&meta_path, format!("poses file '{}': expected '{POSES_FILE}'", files.poses.name)));
        }
        let set = PosedImageSet::load(dir)?;
        if set.entries.len() != meta.count {
            return Err(IndexError::corrupt(
                &dir.join(POSES_FILE),
                format!("{} rows, meta.json count = {}", set.entries.len(), meta.count),
            ));
        }

        let graph = match (&meta.hnsw, &files.hnsw_graph, &files.hnsw_data) {
            (None, None, None) => None,
            (Some(hm), Some(gf), Some(df)) => {
                let (gn, dn) = HnswGraph::file_names(&hm.basename);
                if gf.name != gn || df.name != dn {
                    return Err(IndexError::corrupt(&meta_path, format!("hnsw files {}/{} do not match basename '{}'", gf.name, df.name, hm.basename)));
                }
                // hnsw_rs asserts on malformed dumps: only hand it files whose checksums match.
                verify_file(dir, gf)?;
                verify_file(dir, df)?;
                let g = HnswGraph::load(dir, &hm.basename, hm.params, hm.quantizer)
                    .map_err(|message| IndexError::Hnsw { path: dir.join(&gf.name).display().to_string(), message })?;
                if g.len() != meta.count {
                    return Err(IndexError::Hnsw {
                        path: dir.join(&gf.name).display().to_string(),
                        message: format!("{} points, expected {}", g.len(), meta.count),
                    });
                }
                Some(g)
            }
            _ => return Err(IndexError::corrupt(&meta_path, "hnsw parameters and hnsw files must be present together")),
        };
        Ok(Self { meta, descriptors, entries: set.entries, graph, codes: Default::default() })
    }
}

/// Read and validate `meta.json` only (for `vloc index info`, no heavy files read).
pub fn read_meta(dir: &Path) -> Result<IndexMeta, IndexError> {
    let meta_path = dir.join(META_FILE);
    if !meta_path.is_file() {
        return Err(IndexError::NotAnIndex { path: dir.display().to_string() });
    }
    let bytes = std::fs::read(&meta_path).map_err(|e| IndexError::io(&meta_path, e))?;
    // Check the format tag first so an index from a future version gets a precise message.
    let v: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| IndexError::corrupt(&meta_path, format!("not valid JSON: {e}")))?;
    match v.get("format").and_then(|f| f.as_str()) {
        Some(FORMAT) => {}
        Some(other) => return Err(IndexError::UnsupportedFormat { path: meta_path.display().to_string(), found: other.into() }),
        None => return Err(IndexError::corrupt(&meta_path, "no 'format' field")),
    }
    let meta: IndexMeta = serde_json::from_value(v).map_err(|e| IndexError::corrupt(&meta_path, format!("{e}")))?;
    if let Some(f) = &meta.files {
        for fi in [Some(&f.descriptors), Some(&f.poses), f.hnsw_graph.as_ref(), f.hnsw_data.as_ref()].into_iter().flatten() {
            // Names come from a file on disk: never let them escape the index directory.
            if fi.name.is_empty() || fi.name.contains(['/', '\\']) || fi.name == ".." || fi.name == "." {
                return Err(IndexError::corrupt(&meta_path, format!("file name '{}' is not a plain file name", fi.name)));
            }
        }
    }
    Ok(meta)
}

fn check_size(path: &Path, info: &FileInfo) -> Result<(), IndexError> {
    let actual = std::fs::metadata(path).map_err(|e| IndexError::io(path, e))?.len();
    if actual < info.bytes {
        return Err(IndexError::Truncated { path: path.display().to_string(), expected: info.bytes, actual });
    }
    if actual > info.bytes {
        return Err(IndexError::corrupt(path, format!("{actual} bytes, meta.json records {}", info.bytes)));
    }
    Ok(())
}

/// Read a whole file after checking its size, and verify its sha256.
fn read_verified(dir: &Path, info: &FileInfo) -> Result<Vec<u8>, IndexError> {
    let path = dir.join(&info.name);
    check_size(&path, info)?;
    let bytes = std::fs::read(&path).map_err(|e| IndexError::io(&path, e))?;
    let actual = crate::util::sha256_bytes(&bytes);
    if actual != info.sha256 {
        return Err(IndexError::ChecksumMismatch { path: path.display().to_string(), expected: info.sha256.clone(), actual });
    }
    Ok(bytes)
}

/// Size + sha256 check streamed (no copy kept in memory).
fn verify_file(dir: &Path, info: &FileInfo) -> Result<(), IndexError> {
    let path = dir.join(&info.name);
    check_size(&path, info)?;
    let actual = crate::util::sha256_file(&path).map_err(|e| IndexError::io(&path, e))?;
    if actual != info.sha256 {
        return Err(IndexError::ChecksumMismatch { path: path.display().to_string(), expected: info.sha256.clone(), actual });
    }
    Ok(())
}

fn file_info(path: &Path) -> Result<FileInfo, IndexError> {
    let bytes = std::fs::metadata(path).map_err(|e| IndexError::io(path, e))?.len();
    let sha256 = crate::util::sha256_file(path).map_err(|e| IndexError::io(path, e))?;
    let name = path.file_name().expect("file path").to_string_lossy().into_owned();
    Ok(FileInfo { name, bytes, sha256 })
}

/// Stream f32s to `path` as little-endian bytes, hashing on the way; fsync. Returns (bytes, sha256).
fn write_f32_le(path: &Path, data: &[f32]) -> Result<(u64, String), IndexError> {
    let f = std::fs::File::create(path).map_err(|e| IndexError::io(path, e))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    let mut h = Sha256::new();
    let mut buf = Vec::with_capacity(1 << 16);
    for chunk in data.chunks(1 << 14) {
        buf.clear();
        chunk.iter().for_each(|x| buf.extend_from_slice(&x.to_le_bytes()));
        h.update(&buf);
        w.write_all(&buf).map_err(|e| IndexError::io(path, e))?;
    }
    let f = w.into_inner().map_err(|e| IndexError::io(path, e.into_error()))?;
    f.sync_all().map_err(|e| IndexError::io(path, e))?;
    Ok((data.len() as u64 * 4, hex::encode(h.finalize())))
}

/// Move the finished temp dir to `dir`, replacing an existing directory via a backup rename so
/// that a failure leaves the old index in place.
fn replace_dir(tmp: &Path, dir: &Path) -> Result<(), IndexError> {
    if !dir.exists() {
        return std::fs::rename(tmp, dir).map_err(|e| IndexError::io(dir, e));
    }
    if !dir.join(META_FILE).is_file() {
        // Never delete a directory that is not an index.
        return Err(IndexError::Exists { path: format!("{} (not an index, refusing to replace it)", dir.display()) });
    }
    let mut backup = PathBuf::from(tmp);
    backup.set_extension("old");
    std::fs::rename(dir, &backup).map_err(|e| IndexError::io(dir, e))?;
    if let Err(e) = std::fs::rename(tmp, dir) {
        let _ = std::fs::rename(&backup, dir);
        return Err(IndexError::io(dir, e));
    }
    std::fs::remove_dir_all(&backup).map_err(|e| IndexError::io(&backup, e))
}

/// sha256 of a posed-image set's poses.csv (the dataset identity recorded in the index).
pub fn dataset_info(set: &PosedImageSet) -> Result<DatasetInfo, IndexError> {
    let p = set.root.join(crate::dataset::POSES_FILE);
    let sha = crate::util::sha256_file(&p).map_err(|e| IndexError::io(&p, e))?;
    let path = std::fs::canonicalize(&set.root).unwrap_or_else(|_| set.root.clone());
    Ok(DatasetInfo { path: path.display().to_string(), poses_sha256: sha })
}
