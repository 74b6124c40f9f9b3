//! What a comparison row is made of: the one-line description of what each agent uses (map,
//! localization database, offline data, ground truth), and how much of the evaluation episodes
//! appears in a learned agent's training data. The run fills them; the report prints them beside
//! the tables so that every row says what it is.

use serde::{Deserialize, Serialize};

/// What one agent row uses, in one line.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AgentDescription {
    /// The row's name (the `--agents` spec).
    pub agent: String,
    /// One line: what the agent is and what it uses (map, database, data, ground truth).
    pub uses: String,
    /// The localization estimator of a localizing agent (`top1`, `consensus`, `refine`).
    pub estimator: Option<String>,
    /// True for agents that read the true pose (the oracle): a reference, not a competitor.
    pub privileged: bool,
}

/// How much of the evaluation episodes the training data of the learned agents holds
/// (IG-Net's 200 offline trajectories and position samples of the export's `offline/`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingOverlap {
    /// The held-out rule the episode sampler applied, in words.
    pub rule: String,
    /// Sampled pairs refused because the start and the goal lie on one training trajectory.
    pub excluded_pairs: usize,
    /// Per difficulty bin (IG-Net) or one row `all` (Rosano).
    pub per_bin: Vec<OverlapBin>,
}

/// Overlap counts of one bin. A state is a grid cell and a heading; a cell ignores the heading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OverlapBin {
    pub bin: String,
    pub episodes: usize,
    /// Episodes whose start state (cell and heading) appears in the training data.
    pub start_states_in_training: usize,
    /// Episodes whose goal state (cell and heading: the goal image's view) appears in it.
    pub goal_states_in_training: usize,
    /// Episodes whose start cell (any heading) appears in it.
    pub start_cells_in_training: usize,
    /// Episodes whose goal cell (any heading) appears in it.
    pub goal_cells_in_training: usize,
}
