//! The approximate index: a thin wrapper over `hnsw_rs` that hides its sharp edges.
//!
//! - Distance is `DistL2` on L2-normalised vectors (ordering identical to the dot product;
//!   `DistDot` asserts `dot <= 1.000002` and panics on rounding, `DistCosine` is scalar f64).
//! - `file_dump` only works with `max_layer == 16` and may pick another basename than asked:
//!   we always create with 16 and return the basename it chose.
//! - A reloaded `Hnsw` borrows its `HnswIo` for its whole life. The loader holds only a path,
//!   a basename and options (no data: we do not reload with mmap), so it is leaked once per
//!   loaded index to give the graph a `'static` lifetime instead of threading a borrow
//!   through every user of `PlaceIndex`.
//! - Loading a corrupt dump trips `assert!`s inside hnsw_rs; callers verify the files' sha256
//!   first, and the load itself runs under `catch_unwind` as a second line of defence.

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
}

impl Default for HnswParams {
    fn default() -> Self {
        // Measured with `vloc bench index` on clustered 100k x 1280: M = 24 / ef_c = 200 gives
        // recall@1 1.000 at ef 64 with p50 0.9 ms; M = 16 / ef_c = 100 builds 3.5x faster but
        // needs ef 256 (1.4 ms) for 0.995. Databases up to 8192 images are searched exactly.
        Self { max_nb_connection: 24, ef_construction: 200, ef_search: 64 }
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

/// An HNSW graph over the rows of a descriptor matrix (row index = id).
pub struct HnswGraph {
    hnsw: Hnsw<'static, f32, DistL2>,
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
        let hnsw = Hnsw::<f32, DistL2>::new(params.max_nb_connection, n.max(1), MAX_LAYER, params.ef_construction, DistL2);
        // Chunks so that progress can be reported; each chunk is still inserted in parallel.
        let chunk = 2048usize;
        let mut done = 0;
        for start in (0..n).step_by(chunk) {
            let end = (start + chunk).min(n);
            let items: Vec<(&[f32], usize)> = (start..end).map(|i| (&matrix[i * dim..(i + 1) * dim], i)).collect();
            hnsw.parallel_insert_slice(&items);
            done = end;
            on_progress(done);
        }
        debug_assert_eq!(done, n);
        Self { hnsw, params }
    }

    pub fn len(&self) -> usize {
        self.hnsw.get_nb_point()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Approximate `k` nearest rows to `q` (L2-normalised): `(row, squared L2 distance)`, nearest first.
    pub fn search(&self, q: &[f32], k: usize, ef: usize) -> Vec<(usize, f32)> {
        if k == 0 || self.is_empty() {
            return Vec::new();
        }
        self.hnsw
            .search(q, k, ef.max(k))
            .into_iter()
            .map(|n| (n.d_id, n.distance * n.distance))
            .collect()
    }

    /// Dump into `dir` as `<basename>.hnsw.graph` + `<basename>.hnsw.data`; returns the basename
    /// actually used (hnsw_rs may add a suffix rather than overwrite).
    pub fn dump(&self, dir: &Path, basename: &str) -> Result<String, String> {
        self.hnsw.file_dump(dir, basename).map_err(|e| format!("{e:#}"))
    }

    /// Reload a dump written by [`HnswGraph::dump`]. The caller has verified the files' checksums.
    pub fn load(dir: &Path, basename: &str, params: HnswParams) -> Result<Self, String> {
        let dir = dir.to_path_buf();
        let basename = basename.to_string();
        let res = std::panic::catch_unwind(move || {
            let io: &'static mut HnswIo = Box::leak(Box::new(HnswIo::new(&dir, &basename)));
            io.load_hnsw::<f32, DistL2>()
        });
        match res {
            Ok(Ok(hnsw)) => Ok(Self { hnsw, params }),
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
