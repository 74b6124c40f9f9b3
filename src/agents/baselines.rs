//! The reference rows of Rosano et al.'s Table 3: the oracle (OR), which plans from the true
//! state at every step, and the random walker (RW).

use super::{Agent, Goal, Percept, PrivilegedAgent};
use crate::geometry::{Action, Pose};
use crate::map::{NavGraph, StateId};
use crate::plan::{PlanError, Planner};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// The oracle: plans from the true state at every step (the OR row). It reads the ground
/// truth, so it is a [`PrivilegedAgent`].
pub struct OracleAgent {
    planner: Planner,
    goal: Option<StateId>,
    arrived: bool,
}

impl OracleAgent {
    pub fn new(graph: Arc<NavGraph>) -> Self {
        OracleAgent { planner: Planner::new(graph), goal: None, arrived: false }
    }
}

impl PrivilegedAgent for OracleAgent {
    fn name(&self) -> &str {
        "oracle"
    }
    fn reset(&mut self, goal_pose: Pose) -> anyhow::Result<()> {
        self.goal = Some(self.planner.graph().snap(&goal_pose)?);
        self.arrived = false;
        Ok(())
    }
    fn act(&mut self, pose: Pose) -> anyhow::Result<Action> {
        let goal = self.goal.ok_or_else(|| anyhow::anyhow!("OracleAgent::act before reset"))?;
        let graph = self.planner.graph().clone();
        let s = graph.snap(&pose)?;
        let tree = self.planner.tree(goal)?;
        match tree.next(&graph, s) {
            Some((a, next)) => {
                self.arrived = next == goal;
                Ok(a)
            }
            None if s == goal => {
                self.arrived = true;
                Ok(Action::TurnLeft)
            }
            None => Err(PlanError::NoPath { from: s, to: goal, from_pose: graph.state(s).pose, to_pose: graph.state(goal).pose }.into()),
        }
    }
    fn declares_arrival(&self) -> bool {
        self.arrived
    }
}

/// The random walker: uniform random actions from a set, seeded per episode (the RW row).
pub struct RandomAgent {
    actions: Vec<Action>,
    seed: u64,
    episode: u64,
    rng: ChaCha8Rng,
}

impl RandomAgent {
    pub fn new(actions: &[Action], seed: u64) -> Self {
        assert!(!actions.is_empty(), "RandomAgent needs at least one action");
        RandomAgent { actions: actions.to_vec(), seed, episode: 0, rng: ChaCha8Rng::seed_from_u64(seed) }
    }
}

impl Agent for RandomAgent {
    fn name(&self) -> &str {
        "random"
    }
    fn reset(&mut self, _goal: &Goal<'_>) -> anyhow::Result<()> {
        // Reseed per episode so the same episode order gives the same walks.
        self.episode += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        Ok(())
    }
    fn number_next_episode(&mut self, n: u64) {
        // `reset` counts up to n.
        self.episode = n.saturating_sub(1);
    }
    fn act(&mut self, _percept: &Percept<'_>) -> anyhow::Result<Action> {
        Ok(self.actions[self.rng.random_range(0..self.actions.len())])
    }
}
