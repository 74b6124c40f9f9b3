//! Choosing `th` on validation episodes (the "Tuned" rows): the checkpoint's validation
//! trajectories, which training held out, run as navigation episodes in the export's grid
//! environment: start at the trajectory's first state, the goal image its last view, success
//! within the protocol's radius of the goal within its step limit. Each candidate `th` drives
//! the same weights over the same episodes; the highest SR wins, then the higher mean DDR, then
//! the candidate nearer the training `th`. None of the evaluation episodes is used.

use super::agent::VgmAgent;
use super::policy::VgmPolicy;
use crate::agents::{Agent, Goal, Percept};
use crate::dataset::export::ExportDir;
use crate::env::{Env, GridEnv};
use crate::features::FeatureExtractor;
use crate::geometry::Pose;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The `th` values tried by default (around VGM's 0.75 and IG-Net's tuned 0.85).
pub const DEFAULT_CANDIDATES: [f32; 7] = [0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateScore {
    pub th: f32,
    pub sr: f64,
    pub ddr: f64,
    /// Mean node count at the end of the episodes.
    pub mean_nodes: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TuneResult {
    pub chosen: f32,
    pub episodes: usize,
    pub scores: Vec<CandidateScore>,
}

impl TuneResult {
    /// One line for the report: the chosen `th` and every candidate's SR.
    pub fn summary(&self) -> String {
        let s: Vec<String> = self.scores.iter().map(|c| format!("{:.2}: SR {:.2}, {:.0} nodes", c.th, c.sr, c.mean_nodes)).collect();
        format!("th {:.2} chosen on {} validation episodes ({})", self.chosen, self.episodes, s.join("; "))
    }
}

/// Run the candidates (see the module doc).
pub fn tune_threshold(
    policy: &Arc<VgmPolicy>,
    encoder: &Arc<dyn FeatureExtractor>,
    export: &ExportDir,
    memo: &super::agent::EmbeddingMemo,
    candidates: &[f32],
    max_steps: usize,
    radius: f64,
) -> anyhow::Result<TuneResult> {
    anyhow::ensure!(!candidates.is_empty(), "no th candidates");
    let trajs = export.trajectories()?;
    let mut episodes: Vec<(usize, usize)> = Vec::new();
    for &id in &policy.record.validation_trajectories {
        let t = trajs.iter().find(|t| t.id == id).ok_or_else(|| {
            anyhow::anyhow!("validation trajectory {id} of the checkpoint is not in {}: was it trained on this export?", export.root.display())
        })?;
        let (s, g) = (t.steps.first().expect("non-empty"), t.steps.last().expect("non-empty"));
        if s.pose.planar_distance(&g.pose) > radius {
            episodes.push((s.state, g.state));
        }
    }
    anyhow::ensure!(!episodes.is_empty(), "no validation trajectory starts outside the {radius} m radius of its goal");
    let mut env = GridEnv::open(&export.root)?;
    let mut scores = Vec::new();
    for &th in candidates {
        let mut agent = VgmAgent::new("tune", policy.clone(), encoder.clone(), th, false).with_memo(memo.clone());
        let (mut ok, mut ddr, mut nodes) = (0usize, 0.0, 0usize);
        for &(s, g) in &episodes {
            let goal_step = env.reset_state(g)?;
            let goal_xy = Pose::new(goal_step.pose.x, goal_step.pose.y, 0.0, 0.0);
            agent.reset(&Goal { image: &goal_step.observation, state_pose: None })?;
            env.reset_state(s)?;
            let d0 = env.true_pose().planar_distance(&goal_xy);
            let (mut dmin, mut moved) = (d0, true);
            for _ in 0..max_steps {
                let a = agent.act(&Percept { image: env.observation(), moved })?;
                let (p, blocked) = env.step_state(a)?;
                moved = !blocked;
                dmin = dmin.min(p.planar_distance(&goal_xy));
                if dmin <= radius {
                    break;
                }
            }
            ok += usize::from(dmin <= radius);
            ddr += if d0 > 0.0 { (d0 - dmin) / d0 } else { 0.0 };
            nodes += agent.graph().len();
        }
        let n = episodes.len() as f64;
        scores.push(CandidateScore { th, sr: ok as f64 / n, ddr: ddr / n, mean_nodes: nodes as f64 / n });
    }
    let train_th = policy.config().th;
    let best = scores
        .iter()
        .max_by(|a, b| {
            (a.sr, a.ddr)
                .partial_cmp(&(b.sr, b.ddr))
                .unwrap_or(std::cmp::Ordering::Equal)
                .then_with(|| (b.th - train_th).abs().partial_cmp(&(a.th - train_th).abs()).unwrap_or(std::cmp::Ordering::Equal))
        })
        .expect("non-empty");
    Ok(TuneResult { chosen: best.th, episodes: episodes.len(), scores })
}
