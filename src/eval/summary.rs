//! The per-agent figures of a comparison run (what the report's tables, `summary.json` and the
//! plots are made of), computed once from the run's episode results.

use super::episodes::Difficulty;
use super::metrics::{aggregate, rosano_cell, Aggregate, EpisodeOutcome, RosanoCell};
use super::nav::{EpisodeResult, NavRun, Protocol};
use serde::Serialize;
use std::collections::BTreeMap;

/// One agent's figures of a run.
#[derive(Debug, Clone, Serialize)]
pub struct AgentSummary {
    pub agent: String,
    /// Per IG-Net bin (empty under the Rosano protocol).
    pub bins: BTreeMap<String, Aggregate>,
    pub all: Aggregate,
    /// Rosano's Table 3 figures (Rosano protocol only).
    pub rosano: Option<RosanoCell>,
    /// Mean steps of the successful episodes.
    pub mean_steps_success: Option<f64>,
    pub errors: usize,
    pub replans_per_episode: f64,
    pub loops_per_episode: f64,
    /// Mean over the episodes that localized of their mean re-plan localization error.
    pub mean_loc_error_m: Option<f64>,
    pub mean_goal_loc_error_m: Option<f64>,
    pub wall_s: f64,
    pub episodes_per_s: f64,
    pub memo_hit_rate: Option<f64>,
    pub localizer_runs: Option<u64>,
}

pub(super) fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Per-agent figures, in the run's agent order.
pub fn summarize(run: &NavRun) -> Vec<AgentSummary> {
    run.agents
        .iter()
        .map(|agent| {
            let rows: Vec<&EpisodeResult> = run.results.iter().filter(|r| &r.agent == agent).collect();
            let outcomes: Vec<&EpisodeOutcome> = rows.iter().map(|r| &r.outcome).collect();
            let mut bins = BTreeMap::new();
            if run.settings.protocol == Protocol::Ignet {
                for b in Difficulty::ALL {
                    let o: Vec<&EpisodeOutcome> = rows.iter().filter(|r| r.difficulty == Some(b)).map(|r| &r.outcome).collect();
                    bins.insert(b.as_str().to_string(), aggregate(&o));
                }
            }
            let rosano = (run.settings.protocol == Protocol::Rosano).then(|| {
                let steps: Vec<Option<u32>> = rows.iter().map(|r| r.reached_step).collect();
                rosano_cell(&steps, run.settings.max_steps, run.settings.success_steps)
            });
            let t = run.timing.iter().find(|t| &t.agent == agent);
            let n = rows.len().max(1) as f64;
            AgentSummary {
                agent: agent.clone(),
                bins,
                all: aggregate(&outcomes),
                rosano,
                mean_steps_success: mean(rows.iter().filter(|r| r.outcome.success).map(|r| r.outcome.steps as f64)),
                errors: rows.iter().filter(|r| r.error.is_some()).count(),
                replans_per_episode: rows.iter().map(|r| r.replan_count()).sum::<usize>() as f64 / n,
                loops_per_episode: rows.iter().map(|r| r.loop_count()).sum::<usize>() as f64 / n,
                mean_loc_error_m: mean(rows.iter().filter_map(|r| r.mean_loc_error_m())),
                mean_goal_loc_error_m: mean(rows.iter().filter_map(|r| r.goal_loc_error_m)),
                wall_s: t.map_or(0.0, |t| t.wall_s),
                episodes_per_s: t.map_or(0.0, |t| t.episodes_per_s),
                memo_hit_rate: t.and_then(|t| t.memo).map(|m| m.hit_rate),
                localizer_runs: t.and_then(|t| t.memo).map(|m| m.misses),
            }
        })
        .collect()
}

/// File-name-safe form of an agent spec.
pub fn file_stem(agent: &str) -> String {
    agent.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}
