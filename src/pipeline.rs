//! The stages every job starts with, written once: the artifact layout (re-exported from
//! `dataset::layout`), a Freedoom export made or reused (`ensure_export`), a place index made
//! or reused (`ensure_index`), and a seeded sample of queries (`sample_queries`). `vloc demo`,
//! `vloc eval ...`, `vloc serve`, `vloc plan` and `vloc localize` reach their artifacts through
//! these, so a reused artifact is checked the same way everywhere: an export by its settings,
//! an index by its model (weights sha256, preprocessing) and its database (poses.csv sha256).

pub use crate::dataset::layout::*;

use crate::dataset::export::{ExportDir, ExportError};
use crate::dataset::PosedImageSet;
use crate::env::doom::{ExportOptions, ExportSummary};
use crate::env::EnvError;
use crate::features::FeatureError;
use crate::index::{BuildOptions, IndexError, PlaceIndex};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A user-named artifact that does not fit (other model, other database): never overwritten.
    #[error("{path}: {message}")]
    Mismatch { path: String, message: String },
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Export(#[from] ExportError),
    #[error(transparent)]
    Index(#[from] IndexError),
    #[error(transparent)]
    Features(#[from] FeatureError),
}

impl crate::util::Classify for PipelineError {
    fn is_bad_input(&self) -> bool {
        use crate::util::Classify as C;
        match self {
            PipelineError::Mismatch { .. } => true,
            PipelineError::Env(e) => e.is_bad_input(),
            PipelineError::Export(e) => e.is_bad_input(),
            PipelineError::Index(e) => C::is_bad_input(e),
            PipelineError::Features(e) => e.is_bad_input(),
        }
    }
}

/// What a stage did: reused its artifact, or made it in `seconds`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Made {
    Reused,
    Built { seconds: f64 },
}

/// The export settings that define a Freedoom export for the evaluations (the rest are the
/// exporter's defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ExportSettings {
    pub cell_m: f64,
    pub loc_density: f64,
    pub seed: u64,
    /// 0 = the whole map.
    pub max_cells: usize,
}

impl Default for ExportSettings {
    fn default() -> Self {
        let d = ExportOptions::default();
        ExportSettings { cell_m: d.cell_m, loc_density: d.loc_density, seed: d.seed, max_cells: d.max_cells }
    }
}

impl ExportSettings {
    /// A short stable key of the settings (cache directory names).
    pub fn key(&self) -> String {
        let json = serde_json::to_vec(self).expect("settings serialise");
        crate::util::sha256_bytes(&json)[..12].to_string()
    }

    /// Does an existing export carry these settings (and the grid images the evaluations use)?
    pub fn matches(&self, e: &ExportDir) -> bool {
        let opt = |k: &str| e.meta.options.get(k).and_then(|v| v.as_f64());
        (e.meta.cell_m - self.cell_m).abs() < 1e-9
            && e.meta.seed == self.seed
            && opt("loc_density").is_some_and(|v| (v - self.loc_density).abs() < 1e-9)
            && opt("max_cells").is_some_and(|v| v as usize == self.max_cells)
            && e.has_grid_images()
    }
}

/// One Freedoom export to make or reuse.
#[derive(Debug, Clone)]
pub struct ExportRequest {
    pub wad: String,
    pub map: String,
    pub out: PathBuf,
    pub settings: ExportSettings,
    /// Where its static map goes (`static-maps/` for the default layout).
    pub static_maps: PathBuf,
    /// Redo it even when a matching export exists.
    pub force: bool,
    pub progress: bool,
}

/// The export at `r.out` when it exists with `r.settings` (and not `force`), else a new one
/// (with the exporter's summary).
pub fn ensure_export(r: &ExportRequest) -> Result<(ExportDir, Made, Option<ExportSummary>), PipelineError> {
    if let Some(e) = reusable_export(r) {
        return Ok((e, Made::Reused, None));
    }
    let t = std::time::Instant::now();
    let summary = export_with(r, None)?;
    Ok((ExportDir::open(&r.out)?, Made::Built { seconds: t.elapsed().as_secs_f64() }, Some(summary)))
}

/// The export at `r.out` when it may be reused: not `force`, and made with `r.settings`.
fn reusable_export(r: &ExportRequest) -> Option<ExportDir> {
    if r.force {
        return None;
    }
    ExportDir::open(&r.out).ok().filter(|e| r.settings.matches(e))
}

/// The exporter run for `r` (no reuse check), telling `loc_ready` when `loc/` is written.
fn export_with(r: &ExportRequest, loc_ready: Option<std::sync::mpsc::Sender<PathBuf>>) -> Result<ExportSummary, PipelineError> {
    let o = ExportOptions {
        wad: r.wad.clone(),
        map: r.map.clone(),
        out: r.out.clone(),
        cell_m: r.settings.cell_m,
        seed: r.settings.seed,
        max_cells: r.settings.max_cells,
        loc_density: r.settings.loc_density,
        static_maps: r.static_maps.clone(),
        force: true,
        progress: r.progress,
        ..ExportOptions::default()
    };
    Ok(crate::env::doom::export_notify(&o, loc_ready)?)
}

/// The index at `dir` when it was built from `set` (same poses.csv) with `model`'s extractor
/// (same weights and preprocessing), else a new one built and saved there. A `user`-named
/// index is never overwritten: a mismatch is an error. `force` rebuilds it regardless (the old
/// one is replaced only once the new one is saved). Returns the index and a line for the log.
pub fn ensure_index(set: &PosedImageSet, dir: &Path, model: &str, user: bool, force: bool, progress: bool) -> Result<(PlaceIndex, Made, String), PipelineError> {
    let want = crate::index::dataset_info(set)?;
    let extractor = crate::features::load(model, None)?;
    let mismatch = |message: String| PipelineError::Mismatch { path: format!("--index {}", dir.display()), message };
    let mut stale = None;
    match PlaceIndex::load(dir) {
        _ if force => {}
        Ok(idx) => {
            let same_data = idx.meta.dataset.as_ref().is_some_and(|d| d.poses_sha256 == want.poses_sha256);
            match (idx.check_model(extractor.as_ref()), same_data) {
                (Ok(()), true) => {
                    let note = format!("reusing the index {} ({} images)", dir.display(), idx.len());
                    return Ok((idx, Made::Reused, note));
                }
                (Err(e), _) if user => return Err(mismatch(e.to_string())),
                (_, false) if user => {
                    return Err(mismatch(format!("built from another database than {} (poses.csv sha256 differs)", set.root.display())));
                }
                _ => stale = Some(format!("the index {} is stale (other model or database): rebuilding; ", dir.display())),
            }
        }
        Err(e) if user => return Err(mismatch(e.to_string())),
        Err(_) => {}
    }
    let t = std::time::Instant::now();
    let mut idx = crate::index::build_from_set(set, extractor.as_ref(), &BuildOptions { progress, resume: Some(crate::index::resume_file(dir)), ..BuildOptions::default() })?;
    idx.save(dir, true)?;
    let seconds = t.elapsed().as_secs_f64();
    let note = format!("{}indexed {} images of {} into {} in {seconds:.0} s", stale.unwrap_or_default(), idx.len(), set.root.display(), dir.display());
    Ok((idx, Made::Built { seconds }, note))
}

/// [`ensure_export`], then [`ensure_index`] of its localization images (`loc/`) into
/// `index_dir`, the two overlapped when the export is made: the index is built from the
/// localization set as soon as the exporter reports it written, while the trajectories and
/// positions still render, then saved with the export's final path once the export is in place
/// (its `poses.csv` checked to be the one indexed). A reused export, an exporter that never
/// reports the set, or an early build that failed fall back to [`ensure_index`] after it.
/// Returns the export, how each was made, the exporter's summary, the index, and whether the
/// index was built during the export.
pub fn ensure_export_and_index(r: &ExportRequest, index_dir: &Path, model: &str, force: bool) -> Result<ExportAndIndex, PipelineError> {
    if let Some(export) = reusable_export(r) {
        let (index, index_made, _) = ensure_index(&export.loc_set()?, index_dir, model, false, force, r.progress)?;
        return Ok(ExportAndIndex { export, made: Made::Reused, summary: None, index, index_made, overlapped: false });
    }
    let (tx, rx) = std::sync::mpsc::channel::<PathBuf>();
    let (exported, early) = std::thread::scope(|s| {
        let early = s.spawn(move || -> Option<Result<(PlaceIndex, f64), PipelineError>> {
            let loc = rx.recv().ok()?;
            let t = std::time::Instant::now();
            Some((|| {
                let set = PosedImageSet::load(&loc).map_err(ExportError::from)?;
                let extractor = crate::features::load(model, None)?;
                // No bars: the exporter's bars own the terminal meanwhile.
                let opts = BuildOptions { progress: false, resume: Some(crate::index::resume_file(index_dir)), ..BuildOptions::default() };
                let idx = crate::index::build_from_set(&set, extractor.as_ref(), &opts)?;
                Ok((idx, t.elapsed().as_secs_f64()))
            })())
        });
        let t = std::time::Instant::now();
        let exported = export_with(r, Some(tx)).map(|summary| (summary, t.elapsed().as_secs_f64()));
        // An export that failed after the set was reported waits here for its index build.
        (exported, early.join().unwrap_or(None))
    });
    let (summary, seconds) = exported?;
    let export = ExportDir::open(&r.out)?;
    let set = export.loc_set()?;
    if let Some(Ok((mut idx, build_s))) = early {
        let want = crate::index::dataset_info(&set)?;
        if idx.meta.dataset.as_ref().is_some_and(|d| d.poses_sha256 == want.poses_sha256) {
            idx.meta.dataset = Some(want);
            idx.save(index_dir, true)?;
            return Ok(ExportAndIndex {
                export,
                made: Made::Built { seconds },
                summary: Some(summary),
                index: idx,
                index_made: Made::Built { seconds: build_s },
                overlapped: true,
            });
        }
    }
    let (index, index_made, _) = ensure_index(&set, index_dir, model, false, true, r.progress)?;
    Ok(ExportAndIndex { export, made: Made::Built { seconds }, summary: Some(summary), index, index_made, overlapped: false })
}

/// What [`ensure_export_and_index`] made.
pub struct ExportAndIndex {
    pub export: ExportDir,
    pub made: Made,
    pub summary: Option<ExportSummary>,
    pub index: PlaceIndex,
    pub index_made: Made,
    /// The index was built while the export's last stages ran.
    pub overlapped: bool,
}

/// A seeded random sample of `n` entries of `set` (0 or at least its size: all of them, in
/// their order). The one sampler of queries: the same seed picks the same queries in every
/// command.
pub fn sample_queries(set: &mut PosedImageSet, n: usize, seed: u64) {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    if n > 0 && n < set.entries.len() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        set.entries.shuffle(&mut rng);
        set.entries.truncate(n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_keys_are_stable_and_distinct() {
        let a = ExportSettings::default();
        let mut b = a.clone();
        b.loc_density = 4.0;
        assert_eq!(a.key(), ExportSettings::default().key());
        assert_ne!(a.key(), b.key());
        assert_eq!(a.key().len(), 12);
    }

    #[test]
    fn query_samples_are_seeded_subsets() {
        let set = |n: usize| PosedImageSet {
            root: PathBuf::from("q"),
            entries: (0..n)
                .map(|i| crate::dataset::PosedImage { image: format!("{i}.png"), pose: crate::geometry::Pose::new(i as f64, 0.0, 0.0, 0.0), line: i as u64 + 2 })
                .collect(),
            rgbd: None,
        };
        let (mut a, mut b, mut c) = (set(50), set(50), set(50));
        sample_queries(&mut a, 10, 7);
        sample_queries(&mut b, 10, 7);
        sample_queries(&mut c, 10, 8);
        assert_eq!(a.entries, b.entries);
        assert_ne!(a.entries, c.entries);
        assert_eq!(a.entries.len(), 10);
        let mut all = set(5);
        sample_queries(&mut all, 0, 1);
        assert_eq!(all.entries, set(5).entries, "0 = all, in order");
    }
}
