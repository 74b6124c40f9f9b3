//! IG-Net's offline data from a Freedoom export (`vloc doom export`): the expert trajectories
//! of `offline/trajectories.csv` (the paper's N navigation trajectories, goal image last) and the
//! posed images of `offline/positions/` (the paper's M position data), embedded once by the
//! frozen encoder through the on-disk cache.

use super::cache::{embeddings, Embeddings};
use super::train::{NavTrajectory, TrainData};
use super::IgNetError;
use crate::dataset::export::ExportDir;
use crate::features::FeatureExtractor;
use std::collections::HashMap;
use std::path::Path;

/// Open `dir` as an export, embed (or read from the cache) every offline image, and build the
/// training data (the returned `Embeddings` has its matrix moved into `TrainData`). Errors name the file and what was expected.
pub fn load_export(dir: &Path, enc: &dyn FeatureExtractor, progress: bool) -> Result<(TrainData, Embeddings), IgNetError> {
    if !dir.is_dir() {
        return Err(IgNetError::Dataset { path: dir.display().to_string(), message: "not a directory: expected a Freedoom export (vloc doom export)".into() });
    }
    let ex = ExportDir::open(dir)?;
    let positions = ex.positions_set()?;
    let trajs = ex.trajectories()?;
    if trajs.is_empty() {
        return Err(IgNetError::Dataset {
            path: dir.join("offline/trajectories.csv").display().to_string(),
            message: "no trajectories: IG-Net needs expert navigation data".into(),
        });
    }
    // One row per distinct image path (relative to the export root), in first-seen order.
    let mut images: Vec<String> = Vec::new();
    let mut row_of: HashMap<String, usize> = HashMap::new();
    let mut row = |rel: String| -> usize {
        *row_of.entry(rel.clone()).or_insert_with(|| {
            images.push(rel);
            images.len() - 1
        })
    };
    let pos: Vec<(usize, crate::Pose)> =
        positions.entries.iter().map(|e| (row(format!("offline/positions/{}", e.image)), e.pose)).collect();
    let mut trajectories = Vec::with_capacity(trajs.len());
    for t in &trajs {
        let emb = t.steps.iter().map(|s| row(format!("offline/{}", s.image))).collect();
        let poses = t.steps.iter().map(|s| s.pose).collect();
        // The export guarantees an action on every row but the goal's.
        let actions = t.steps.iter().filter_map(|s| s.action).collect();
        trajectories.push(NavTrajectory { emb, poses, actions });
    }
    let mut e = embeddings(dir, &images, enc, progress)?;
    // The matrix moves into the training data; `Embeddings` keeps the key and the path.
    let data = TrainData { embeddings: std::mem::take(&mut e.data), dim: e.dim(), positions: pos, trajectories };
    data.validate().map_err(|err| match err {
        IgNetError::Data(m) => IgNetError::Dataset { path: dir.join("offline/trajectories.csv").display().to_string(), message: m },
        other => other,
    })?;
    Ok((data, e))
}
