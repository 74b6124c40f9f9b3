//! Graphs from a Freedoom export directory (`vloc doom export`, read by `crate::dataset::export`).
//!
//! Two settings: the full one (the engine-grounded transition table, `states.csv` +
//! `transitions.csv`, the LB of Rosano et al. with a map) and the offline-only one (the IG-Net
//! setting: only what the offline trajectories and position samples observed).

use super::{from_offline, from_transitions, ActionCosts, MapError, NavGraph, OfflineStep, StateRecord};
use crate::dataset::export::ExportDir;
use crate::geometry::{Action, Pose};

/// The navigability graph of an export's transition table, on the export's grid frame
/// (`meta.grid`), with the given action set (`Action::ALL`, or `Action::IGNET` without backward)
/// and the default costs for the export's cell size. State ids equal the export's state ids.
pub fn from_export(export: &ExportDir, actions: &[Action]) -> Result<NavGraph, MapError> {
    from_export_with(export, actions, ActionCosts::for_cell(export.meta.cell_m))
}

/// `from_export` with explicit action costs.
pub fn from_export_with(export: &ExportDir, actions: &[Action], costs: ActionCosts) -> Result<NavGraph, MapError> {
    let states: Vec<StateRecord> =
        export.states.iter().map(|s| StateRecord { cell: s.cell, heading: s.heading, pose: s.pose }).collect();
    let name = export.root.join("transitions.csv").display().to_string();
    from_transitions(&states, &export.transitions, export.meta.headings, actions, costs, Some(export.meta.frame()), &name)
}

/// The offline-only graph (IG-Net setting, no map): nodes and edges observed in
/// `offline/trajectories.csv` and the cells of `offline/positions/`, on the export's grid frame.
/// The export's state ids are not used (state ids of this graph are its own).
pub fn from_export_offline(export: &ExportDir) -> Result<NavGraph, MapError> {
    let offline = export.root.join("offline");
    let bad = |what: &str, e: crate::dataset::export::ExportError| MapError::BadTable {
        source_name: offline.join(what).display().to_string(),
        message: e.to_string(),
    };
    let trajectories = export.trajectories().map_err(|e| bad("trajectories.csv", e))?;
    let steps: Vec<OfflineStep> = trajectories
        .iter()
        .flat_map(|t| {
            t.steps.iter().map(move |s| OfflineStep { trajectory: t.id as u64, step: s.step as u64, pose: s.pose, action: s.action })
        })
        .collect();
    let positions: Vec<Pose> = export.positions_set().map_err(|e| bad("positions", e))?.entries.iter().map(|e| e.pose).collect();
    from_offline(&steps, &positions, export.meta.frame(), export.meta.headings, ActionCosts::for_cell(export.meta.cell_m))
}
