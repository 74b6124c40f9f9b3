//! The driver: one agent through one episode, recorded as the report stores it.

use crate::eval::episodes::{Difficulty, Episode};
use crate::eval::metrics::EpisodeOutcome;
use crate::agents::{Goal, Percept};
use crate::env::GridEnv;
use crate::env::Env;
use crate::geometry::{Action, Pose};
use crate::plan::ReplanReason;
use super::roster::{Driven, NavAgent};
use super::settings::{NavSettings, Protocol};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// One re-plan as recorded: the step, the reason, the localizer's estimate and the true pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplanRecord {
    pub step: usize,
    pub reason: String,
    /// (x, y, yaw_deg) of the estimate, when the re-plan localized.
    pub estimate: Option<[f64; 3]>,
    /// (x, y, yaw_deg) of the true pose.
    pub truth: [f64; 3],
    pub error_m: Option<f64>,
    pub yaw_error_deg: Option<f64>,
}

/// Everything recorded of one agent on one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub episode_id: String,
    pub agent: String,
    pub difficulty: Option<Difficulty>,
    pub outcome: EpisodeOutcome,
    /// Steps of the protocol's episode (to arrival, or all executed).
    pub episode_steps: u32,
    /// First step at which the agent was at the goal (IG-Net: within the radius; Rosano: the goal state).
    pub reached_step: Option<u32>,
    /// First step after which the agent declared arrival.
    pub stop_step: Option<u32>,
    pub replans: Vec<ReplanRecord>,
    /// Planar error of the goal image's localization (LB agents).
    pub goal_loc_error_m: Option<f64>,
    /// True poses (x, y, yaw_deg) from the start, one per executed step (the run may continue
    /// past `episode_steps` until the agent declares arrival, for success-with-stop).
    pub trajectory: Vec<[f64; 3]>,
    pub actions: Vec<Action>,
    pub blocked: u32,
    pub error: Option<String>,
    pub wall_ms: f64,
    /// The agent's graph memory at the end of the run (VGM), nodes placed at the true poses of
    /// the steps whose views made them (pre-loaded ones at their recorded training poses).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub graph: Option<GraphRecord>,
}

/// An agent's graph memory as the report stores it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphRecord {
    pub th: f32,
    /// (x, y) of each node, in creation order.
    pub nodes: Vec<[f64; 2]>,
    /// Whether each node was pre-loaded (a training trajectory's view) rather than made here.
    pub loaded: Vec<bool>,
    pub edges: Vec<(u32, u32)>,
}

impl GraphRecord {
    /// Place the nodes of `g`: episode nodes at `trajectory[step]`, loaded ones at their poses.
    pub fn place(g: &crate::agents::MemoryGraph, trajectory: &[[f64; 3]]) -> GraphRecord {
        use crate::agents::NodeOrigin;
        let (mut nodes, mut loaded) = (Vec::with_capacity(g.nodes.len()), Vec::with_capacity(g.nodes.len()));
        for o in &g.nodes {
            let (p, l) = match *o {
                NodeOrigin::Step(t) => (trajectory.get(t as usize), false),
                NodeOrigin::Loaded(i) => (g.loaded_poses.get(i as usize), true),
            };
            let p = p.copied().unwrap_or([f64::NAN; 3]);
            nodes.push([p[0], p[1]]);
            loaded.push(l);
        }
        GraphRecord { th: g.th, nodes, loaded, edges: g.edges.clone() }
    }

    /// Distinct `cell`-sized squares holding an episode node (not a pre-loaded one).
    pub fn episode_cells(&self, cell: f64) -> usize {
        let mut c: Vec<(i64, i64)> = self
            .nodes
            .iter()
            .zip(&self.loaded)
            .filter(|(p, l)| !**l && p[0].is_finite())
            .map(|(p, _)| ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64))
            .collect();
        c.sort_unstable();
        c.dedup();
        c.len()
    }
}

impl EpisodeResult {
    /// The record of an episode before its first step: nothing executed, `outcome` as given.
    pub fn unstarted(episode_id: &str, agent: &str, difficulty: Option<Difficulty>, outcome: EpisodeOutcome) -> Self {
        EpisodeResult {
            episode_id: episode_id.to_string(),
            agent: agent.to_string(),
            difficulty,
            outcome,
            episode_steps: 0,
            reached_step: None,
            stop_step: None,
            replans: Vec::new(),
            goal_loc_error_m: None,
            trajectory: Vec::new(),
            actions: Vec::new(),
            blocked: 0,
            error: None,
            wall_ms: 0.0,
            graph: None,
        }
    }

    /// Re-plans inside the protocol's episode.
    pub fn episode_replans(&self) -> impl Iterator<Item = &ReplanRecord> {
        self.replans.iter().filter(move |r| r.step <= self.episode_steps as usize)
    }
    pub fn replan_count(&self) -> usize {
        self.episode_replans().count()
    }
    pub fn loop_count(&self) -> usize {
        self.episode_replans().filter(|r| r.reason == ReplanReason::Loop.as_str()).count()
    }
    /// Mean planar localization error over the episode's re-plans (None without localizations).
    pub fn mean_loc_error_m(&self) -> Option<f64> {
        let e: Vec<f64> = self.episode_replans().filter_map(|r| r.error_m).collect();
        (!e.is_empty()).then(|| e.iter().sum::<f64>() / e.len() as f64)
    }
}

fn xyd(p: &Pose) -> [f64; 3] {
    [p.x, p.y, p.yaw_deg()]
}

struct Drive {
    reached: Option<u32>,
    stop: Option<u32>,
    stop_at_goal: bool,
}

/// When the harness ends an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndRule {
    /// As the protocol says (IG-Net: once the agent is within the radius and has declared
    /// arrival; Rosano: at the goal state), or at the step limit.
    Protocol,
    /// Only at the step limit: a harness that never ends an episode early. An agent must act
    /// the same under both (it is told nothing of the success test); the tests check it.
    StepLimit,
}

/// Run one agent on one episode (the loop of both protocols).
#[allow(clippy::too_many_arguments)]
fn drive(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings, end: EndRule, r: &mut EpisodeResult, d: &mut Drive) -> anyhow::Result<()> {
    let goal_step = env.reset_state(goal)?;
    let goal_pose = goal_step.pose;
    let goal_xy = Pose::new(ep.goals[0].position[0], ep.goals[0].position[1], 0.0, 0.0);
    let radius = ep.goals[0].radius;
    if let Some(p) = &a.probe {
        p.drain();
    }
    // The goal as the protocol gives it: IG-Net a goal image only; Rosano et al. a target state.
    let state_pose = (st.protocol == Protocol::Rosano).then_some(goal_pose);
    match &mut a.agent {
        Driven::Robot(agent) => agent.reset(&Goal { image: &goal_step.observation, state_pose })?,
        Driven::Privileged(agent) => agent.reset(goal_pose)?,
    }
    if let Some(p) = &a.probe {
        r.goal_loc_error_m = p.drain().last().map(|e| e.planar_distance(&goal_pose));
    }
    env.reset_state(start)?;
    let mut pose = env.true_pose();
    r.trajectory.push(xyd(&pose));
    let at_goal = |env: &GridEnv, pose: &Pose| match st.protocol {
        Protocol::Ignet => pose.planar_distance(&goal_xy) <= radius,
        Protocol::Rosano => env.state() == goal,
    };
    if at_goal(env, &pose) {
        d.reached = Some(0);
        return Ok(());
    }
    let (mut ok, mut seen) = (true, 0usize);
    for t in 0..st.max_steps {
        let action = match &mut a.agent {
            Driven::Robot(agent) => agent.act(&Percept { image: env.observation(), moved: ok })?,
            Driven::Privileged(agent) => agent.act(pose)?,
        };
        let events = a.agent.replans();
        if events.len() > seen {
            let est = a.probe.as_ref().map(|p| p.drain()).unwrap_or_default();
            for (i, e) in events[seen..].iter().enumerate() {
                let estimate = est.get(i);
                r.replans.push(ReplanRecord {
                    step: e.step,
                    reason: e.reason.as_str().to_string(),
                    estimate: estimate.map(xyd),
                    truth: xyd(&pose),
                    error_m: estimate.map(|p| p.planar_distance(&pose)),
                    yaw_error_deg: estimate.map(|p| p.yaw_error(&pose).to_degrees()),
                });
            }
            seen = events.len();
        } else if let Some(p) = &a.probe {
            p.drain();
        }
        let (p, blocked) = env.step_state(action)?;
        pose = p;
        ok = !blocked;
        r.blocked += u32::from(blocked);
        r.actions.push(action);
        r.trajectory.push(xyd(&pose));
        let n = t + 1;
        let here = at_goal(env, &pose);
        if d.reached.is_none() && here {
            d.reached = Some(n);
        }
        if d.stop.is_none() && a.agent.declares_arrival() {
            d.stop = Some(n);
            d.stop_at_goal = here;
        }
        // IG-Net: the paper's episode ends on arrival; the run goes on until the agent also
        // declares arrival (success with stop). Rosano: the episode ends at the goal state.
        let done = match st.protocol {
            Protocol::Ignet => d.reached.is_some() && d.stop.is_some(),
            Protocol::Rosano => d.reached.is_some(),
        };
        if done && end == EndRule::Protocol {
            break;
        }
    }
    Ok(())
}

/// Run one agent on one episode and score it.
pub fn run_episode(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings) -> EpisodeResult {
    run_episode_with(env, a, ep, start, goal, st, EndRule::Protocol)
}

/// `run_episode` with a chosen end rule (`EndRule::StepLimit` runs every episode to the step
/// limit; its scores then count the first arrival and the first stop as usual).
pub fn run_episode_with(env: &mut GridEnv, a: &mut NavAgent, ep: &Episode, start: usize, goal: usize, st: &NavSettings, end: EndRule) -> EpisodeResult {
    let t0 = Instant::now();
    let outcome = EpisodeOutcome {
        success: false,
        success_stop: false,
        steps: 0,
        path_length_m: 0.0,
        euclidean_distance: ep.info.euclidean_distance,
        geodesic_distance: ep.info.geodesic_distance,
        min_distance: ep.info.euclidean_distance,
    };
    let mut r = EpisodeResult::unstarted(&ep.episode_id, &a.spec, ep.info.difficulty, outcome);
    let mut d = Drive { reached: None, stop: None, stop_at_goal: false };
    if let Err(e) = drive(env, a, ep, start, goal, st, end, &mut r, &mut d) {
        r.error = Some(format!("{e:#}"));
    }
    if let Driven::Robot(agent) = &a.agent {
        r.graph = agent.memory_graph().map(|g| GraphRecord::place(&g, &r.trajectory));
    }
    let executed = r.actions.len() as u32;
    let end = d.reached.unwrap_or(executed);
    let goal_xy = Pose::new(ep.goals[0].position[0], ep.goals[0].position[1], 0.0, 0.0);
    let prefix = &r.trajectory[..r.trajectory.len().min(end as usize + 1)];
    let pose = |p: &[f64; 3]| Pose::new(p[0], p[1], 0.0, 0.0);
    r.outcome.path_length_m = prefix.windows(2).map(|w| pose(&w[0]).planar_distance(&pose(&w[1]))).sum();
    r.outcome.min_distance = prefix.iter().map(|p| pose(p).planar_distance(&goal_xy)).fold(ep.info.euclidean_distance, f64::min);
    r.outcome.steps = end;
    r.outcome.success = match st.protocol {
        Protocol::Ignet => d.reached.is_some(),
        Protocol::Rosano => d.reached.is_some_and(|s| s <= st.success_steps),
    };
    r.outcome.success_stop = d.stop_at_goal && d.stop.is_some_and(|s| s <= st.max_steps) && r.outcome.success;
    r.episode_steps = end;
    r.reached_step = d.reached;
    r.stop_step = d.stop;
    r.wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    r
}
