//! The approximate index: a thin wrapper over `hnsw_rs` that hides its sharp edges.
//!
//! - Two storages: f32 vectors with `DistL2` on L2-normalised vectors (ordering identical to
//!   the dot product; `DistDot` asserts `dot <= 1.000002` and panics on rounding, `DistCosine`
//!   is scalar f64), or 8-bit codes ([`super::sq8`]) with squared L2 in code units. With codes
//!   the graph only proposes its whole candidate list (`ef` entries) and
//!   [`HnswGraph::search_rescored`] re-ranks it with the f32 descriptors.
//! - `file_dump` only works with `max_layer == 16` and may pick another basename than asked:
//!   we always create with 16 and return the basename it chose.
//! - A reloaded `Hnsw` borrows its `HnswIo` for its whole life. The loader holds only a path,
//!   a basename and options (no data: we do not reload with mmap), so it is leaked once per
//!   loaded index to give the graph a `'static` lifetime instead of threading a borrow
//!   through every user of `PlaceIndex`.
//! - Loading a corrupt dump trips `assert!`s inside hnsw_rs; callers verify the files' sha256
//!   first, and the load itself runs under `catch_unwind` as a second line of defence.

use super::flat::FlatSq8;
use super::sq8::{DistSq8, Sq8};
use hnsw_rs::prelude::{AnnT, DistL2, Hnsw, HnswIo};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `file_dump` refuses any other value (hnsw_rs 0.3.5 `NB_LAYER_MAX`).
pub const MAX_LAYER: usize = 16;

/// HNSW construction and default search parameters, recorded in the index metadata.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HnswParams {
    /// Neighbours kept per node and layer (hnsw_rs `max_nb_connection`, "M"); 2..=256.
    pub max_nb_connection: usize,
    /// Candidate list size while inserting.
    pub ef_construction: usize,
    /// Default candidate list size when searching (raised to k when smaller).
    pub ef_search: usize,
    /// What the graph stores and measures distances on. Indexes written before this field
    /// existed hold f32 vectors.
    #[serde(default)]
    pub quantization: Quantization,
}

/// Vector storage inside the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Quantization {
    /// f32 vectors, hnsw_rs `DistL2`.
    #[default]
    None,
    /// 8-bit codes (4x fewer bytes per distance), candidates re-scored in f32.
    Sq8,
}

impl Quantization {
    pub fn as_str(&self) -> &'static str {
        match self {
            Quantization::None => "none",
            Quantization::Sq8 => "sq8",
        }
    }
}

impl Default for HnswParams {
    fn default() -> Self {
        // Measured with `vloc bench index` on clustered 100k vectors: M = 24 / ef_c = 200 with
        // f32 vectors gives recall@1 1.000 at ef 64 with p50 0.9 ms at d = 1280; M = 16 / ef_c
        // = 100 builds 3.5x faster but needs ef 256 for 0.995. With 8-bit codes (the searches
        // and the build are memory-bound, see `super::sq8`) ef 96 gives recall@1 1.000 in 0.27
        // ms at d = 1280 and 0.992 in 0.72 ms at d = 4096. Databases up to 8192 images are
        // scanned instead (`SearchMode::Auto`).
        Self { max_nb_connection: 24, ef_construction: 200, ef_search: 96, quantization: Quantization::Sq8 }
    }
}

impl HnswParams {
    pub fn validate(&self) -> Result<(), String> {
        // hnsw_rs calls process::exit for M > 256: check before it can.
        if !(2..=256).contains(&self.max_nb_connection) {
            return Err(format!("max_nb_connection = {}: expected 2..=256", self.max_nb_connection));
        }
        if self.ef_construction == 0 || self.ef_search == 0 {
            return Err("ef_construction and ef_search must be positive".into());
        }
        Ok(())
    }
}

enum Store {
    F32(Hnsw<'static, f32, DistL2>),
    /// hnsw_rs builds and dumps the graph; `flat` (a copy of its structure and codes in flat
    /// arrays) answers the searches, ~2x faster at d = 4096 (see `super::flat`).
    Sq8 { hnsw: Hnsw<'static, i8, DistSq8>, quant: Sq8, flat: FlatSq8 },
}

/// An HNSW graph over the rows of a descriptor matrix (row index = id).
pub struct HnswGraph {
    store: Store,
    pub params: HnswParams,
}

impl std::fmt::Debug for HnswGraph {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HnswGraph").field("points", &self.len()).field("params", &self.params).finish()
    }
}

impl HnswGraph {
    /// Build over `matrix` (row-major, `dim` columns, rows L2-normalised), inserting in parallel
    /// on the rayon pool. `on_progress` is called with the number of rows inserted so far.
    pub fn build(matrix: &[f32], dim: usize, params: HnswParams, on_progress: &(dyn Fn(usize) + Sync)) -> Self {
        let n = matrix.len() / dim.max(1);
        let store = match params.quantization {
            Quantization::None => {
                let hnsw = Hnsw::<f32, DistL2>::new(params.max_nb_connection, n.max(1), MAX_LAYER, params.ef_construction, DistL2);
                insert_all(&hnsw, matrix, dim, on_progress);
                Store::F32(hnsw)
            }
            Quantization::Sq8 => {
                let quant = Sq8::fit(matrix);
                let codes = quant.encode_matrix(matrix, dim);
                let hnsw = Hnsw::<i8, DistSq8>::new(params.max_nb_connection, n.max(1), MAX_LAYER, params.ef_construction, DistSq8);
                insert_all(&hnsw, &codes, dim, on_progress);
                drop(codes);
                // Ids 0..n inserted once each with `dim` codes: the copy cannot fail.
                let flat = FlatSq8::from_hnsw(&hnsw, dim).expect("a freshly built graph has ids 0..n");
                Store::Sq8 { hnsw, quant, flat }
            }
        };
        Self { store, params }
    }

    /// The quantizer of an 8-bit graph (recorded in the index metadata).
    pub fn quantizer(&self) -> Option<Sq8> {
        match &self.store {
            Store::F32(_) => None,
            Store::Sq8 { quant, .. } => Some(*quant),
        }
    }

    pub fn len(&self) -> usize {
        match &self.store {
            Store::F32(h) => h.get_nb_point(),
            Store::Sq8 { hnsw, .. } => hnsw.get_nb_point(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Candidate rows for the `k` nearest to `q` (L2-normalised), in the graph's own distance,
    /// nearest first: `k` of them from an f32 graph, the whole `ef` beam from a quantized one
    /// (its order is only approximate: re-score before use, see [`Self::search_rescored`]).
    /// Re-scoring the whole beam costs ef f32 rows (1 MB at ef 64, d = 4096: ~0.1 ms) and buys
    /// recall: with only the best 2k re-scored, recall@1 at ef 64 fell from 0.99 to 0.97 on
    /// clustered 10k x 1280.
    pub fn candidates(&self, q: &[f32], k: usize, ef: usize) -> Vec<usize> {
        if k == 0 || self.is_empty() {
            return Vec::new();
        }
        let ef = ef.max(k);
        match &self.store {
            Store::F32(h) => h.search(q, k, ef).into_iter().map(|n| n.d_id).collect(),
            Store::Sq8 { quant, flat, .. } => {
                flat.search(&quant.encode(q), ef, ef).into_iter().map(|(id, _)| id as usize).collect()
            }
        }
    }

    /// Approximate `k` nearest rows to `q` (L2-normalised) with their exact dot products
    /// against `matrix` (the f32 rows the graph was built from), best first, ties by row.
    pub fn search_rescored(&self, matrix: &[f32], dim: usize, q: &[f32], k: usize, ef: usize) -> Vec<(usize, f32)> {
        let mut hits: Vec<(usize, f32)> =
            self.candidates(q, k, ef).into_iter().map(|id| (id, super::exact::dot(&matrix[id * dim..(id + 1) * dim], q))).collect();
        hits.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        hits.truncate(k);
        hits
    }

    /// Dump into `dir` as `<basename>.hnsw.graph` + `<basename>.hnsw.data`; returns the basename
    /// actually used (hnsw_rs may add a suffix rather than overwrite).
    pub fn dump(&self, dir: &Path, basename: &str) -> Result<String, String> {
        match &self.store {
            Store::F32(h) => h.file_dump(dir, basename),
            Store::Sq8 { hnsw, .. } => hnsw.file_dump(dir, basename),
        }
        .map_err(|e| format!("{e:#}"))
    }

    /// Reload a dump written by [`HnswGraph::dump`]; `quant` is the recorded quantizer of an
    /// 8-bit graph. The caller has verified the files' checksums.
    pub fn load(dir: &Path, basename: &str, params: HnswParams, quant: Option<Sq8>) -> Result<Self, String> {
        let quant = match (params.quantization, quant) {
            (Quantization::None, _) => None,
            (Quantization::Sq8, Some(q)) if q.scale.is_finite() && q.scale > 0.0 => Some(q),
            (Quantization::Sq8, q) => return Err(format!("an sq8 graph needs a positive finite quantizer scale, meta.json has {q:?}")),
        };
        let dir = dir.to_path_buf();
        let basename = basename.to_string();
        let res = std::panic::catch_unwind(move || {
            let io: &'static mut HnswIo = Box::leak(Box::new(HnswIo::new(&dir, &basename)));
            match quant {
                None => io.load_hnsw::<f32, DistL2>().map(Store::F32),
                Some(quant) => io.load_hnsw::<i8, DistSq8>().and_then(|hnsw| {
                    let dim = hnsw.get_point_indexation().get_data_dimension();
                    let flat = FlatSq8::from_hnsw(&hnsw, dim).map_err(|e| anyhow::anyhow!(e))?;
                    Ok(Store::Sq8 { hnsw, quant, flat })
                }),
            }
        });
        match res {
            Ok(Ok(store)) => Ok(Self { store, params }),
            Ok(Err(e)) => Err(format!("{e:#}")),
            Err(p) => {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "panic".into());
                Err(format!("hnsw_rs failed while reading the dump: {msg}"))
            }
        }
    }

    /// Hnsw file names for a basename (graph, data).
    pub fn file_names(basename: &str) -> (String, String) {
        (format!("{basename}.hnsw.graph"), format!("{basename}.hnsw.data"))
    }
}

/// Insert every row of `matrix`, in parallel on the rayon pool, in chunks so that progress can
/// be reported.
fn insert_all<T, D>(hnsw: &Hnsw<'static, T, D>, matrix: &[T], dim: usize, on_progress: &(dyn Fn(usize) + Sync))
where
    T: Clone + Send + Sync,
    D: hnsw_rs::prelude::Distance<T> + Send + Sync,
{
    let n = matrix.len() / dim.max(1);
    let chunk = 2048usize;
    for start in (0..n).step_by(chunk) {
        let end = (start + chunk).min(n);
        let items: Vec<(&[T], usize)> = (start..end).map(|i| (&matrix[i * dim..(i + 1) * dim], i)).collect();
        hnsw.parallel_insert_slice(&items);
        on_progress(end);
    }
}
