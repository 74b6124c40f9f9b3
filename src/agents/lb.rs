//! The localization baseline (LB) of Rosano et al. (VISAPP 2020, sec. 4.3), and our LB with a
//! Markov belief.
//!
//! The LB localizes the goal image once, then at every re-plan localizes the current view,
//! snaps the estimate to the navigation graph and follows the cheapest path to the goal state;
//! it re-plans every 5 steps, after an invalid action, or when a loop in the followed path is
//! detected (`plan::Replanner`).
//!
//! Two configurations, two report rows:
//! - [`LbConfig::printed`] (`lb`): the paper's LB exactly. The pose of the nearest neighbour
//!   (the localizer's top-1 estimate), no memory of earlier localizations, one goal estimate.
//!   When the snapped state has no path to the goal the agent turns in place, which changes
//!   the view and so the next localization (the plan is empty, so it re-plans at the next step):
//!   the paper gives no rule for this case, and a turn is the one action that cannot move the
//!   robot into anything.
//! - [`LbConfig::markov`] (`lb-markov`): what we add to the paper, each because the printed LB
//!   fails in a way the trajectories show. (1) Markov localization over the graph states
//!   (`belief`): retrieval is wrong in a repeatable way, so one wrong nearest neighbour can send
//!   the printed LB round the same loop for ever; a belief moved by every action and its
//!   outcome and weighed by every localization's top-k singles out the true state. (2) Goal
//!   hypotheses: a goal image is often retrieved far from the goal; the agent keeps the top-k
//!   of the goal image and heads for the place that holds most of their weight. (3) Learned
//!   blocked edges: a static map shows ledges as floor, so a move that the belief is sure of and
//!   that is blocked is removed from the agent's graph for the episode. (4) Random escape moves
//!   when no path exists. None of it uses anything but the robot's own percepts.

use super::{image_fingerprint, Agent, Goal, Hypothesis, MarkovBelief, MarkovParams, Percept, PoseSource};
use crate::geometry::{Action, Pose};
use crate::map::{NavGraph, StateId};
use crate::plan::{PlanError, Planner, ReplanConfig, ReplanEvent, ReplanReason, Replanner};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;

/// One LB re-plan with what the localizer said.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LbReplan {
    pub step: usize,
    pub reason: ReplanReason,
    /// The localizer's pose estimate.
    pub estimate: Pose,
    /// The graph state it was snapped to (or the belief's best state).
    pub state: StateId,
    /// Actions in the new plan (0 when no path was found or the goal is reached).
    pub plan_len: usize,
}

/// What the agent does when its believed state has no path to the goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoPathPolicy {
    /// Turn left in place and re-localize at the next step (the printed LB: see the module doc).
    TurnInPlace,
    /// A seeded random action (avoiding the action just found blocked).
    RandomEscape,
}

#[derive(Debug, Clone)]
pub struct LbConfig {
    pub replan: ReplanConfig,
    /// The actions the agent may take (the protocol's action set).
    pub actions: Vec<Action>,
    /// Seed of the escape moves (`NoPathPolicy::RandomEscape`).
    pub seed: u64,
    /// How the agent decides where it is at a re-plan.
    pub belief: BeliefMode,
    /// Break limit cycles (`Nearest`): a re-plan from an observation the agent already
    /// re-planned from in this episode takes the next-ranked hypothesis (the n-th revisit takes
    /// the n-th). Not in the paper.
    pub break_cycles: bool,
    /// How many of the goal image's ranked hypotheses the agent keeps as candidate goals (1 =
    /// the estimate alone, as printed).
    pub goal_hypotheses: usize,
    /// Candidate goals within this distance (metres) of one another pool their weight when the
    /// agent chooses where to head for.
    pub goal_cluster_m: f64,
    /// Correct the map where the world contradicts it: a blocked move tried from a state the
    /// belief holds with at least this probability is removed from the agent's graph for the
    /// episode. `None` = never (as printed). Needs the Markov belief.
    pub learn_blocked_p: Option<f64>,
    pub no_path: NoPathPolicy,
    /// After a blocked action, when the re-plan from the same state starts with the same action
    /// again, drop that plan and escape instead of bumping into the wall again. Not in the paper.
    pub avoid_repeated_block: bool,
    /// Check an arrival with the robot's own camera: when the agent believes it stands at the
    /// goal state, its view must look like the goal image (the cosine of their descriptors at
    /// least this; the goal image was taken at the goal state, so the true arrival shows the
    /// same picture). A mismatch is evidence that the agent is not there or the goal is not
    /// there (see `LbAgent::goal_not_here`), and no arrival is declared. `None` = never (as
    /// printed). Only with a goal given as an image.
    pub verify_goal: Option<f64>,
}

impl LbConfig {
    /// Rosano et al.'s LB as printed (the `lb` row).
    pub fn printed() -> Self {
        LbConfig {
            replan: ReplanConfig::default(),
            actions: Action::ALL.to_vec(),
            seed: 0,
            belief: BeliefMode::Nearest,
            break_cycles: false,
            goal_hypotheses: 1,
            goal_cluster_m: 0.0,
            learn_blocked_p: None,
            no_path: NoPathPolicy::TurnInPlace,
            avoid_repeated_block: false,
            verify_goal: None,
        }
    }

    /// Our LB (the `lb-markov` row): the printed LB plus the Markov belief, goal hypotheses,
    /// learned blocked edges and escape moves (see the module doc); its loop check looks at the
    /// current plan's path only (`ReplanConfig::forget_at_replan`).
    pub fn markov() -> Self {
        LbConfig {
            replan: ReplanConfig { forget_at_replan: true, ..ReplanConfig::default() },
            belief: BeliefMode::Markov(MarkovParams::default()),
            break_cycles: true,
            goal_hypotheses: 10,
            goal_cluster_m: 8.0,
            learn_blocked_p: Some(0.3),
            no_path: NoPathPolicy::RandomEscape,
            avoid_repeated_block: true,
            verify_goal: Some(0.9),
            ..LbConfig::printed()
        }
    }
}

/// Where the LB believes it is when it re-plans.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BeliefMode {
    /// The localizer's estimate alone (Rosano et al.'s LB).
    Nearest,
    /// Markov localization over the graph states (`belief::MarkovBelief`): every action and
    /// its outcome moves the belief, every localization weighs it; plans start from the most
    /// probable state.
    Markov(MarkovParams),
}

impl BeliefMode {
    pub fn as_str(&self) -> &'static str {
        match self {
            BeliefMode::Nearest => "nearest",
            BeliefMode::Markov(_) => "markov",
        }
    }
}

/// The localization baseline (see the module doc).
pub struct LbAgent<P: PoseSource> {
    name: String,
    planner: Planner,
    /// The graph the agent was given (its planner's graph loses the edges learned blocked).
    map_graph: Arc<NavGraph>,
    /// Edges found blocked in this episode (`LbConfig::learn_blocked_p`).
    learned_blocked: HashSet<(StateId, Action)>,
    source: P,
    cfg: LbConfig,
    replanner: Replanner,
    rng: ChaCha8Rng,
    goal: Option<StateId>,
    goal_estimate: Option<Pose>,
    /// Candidate goal states with their weights (one, weight 1, for a goal given as a state).
    goals: Vec<(StateId, f64)>,
    plan: VecDeque<Action>,
    /// The believed state at the last re-plan.
    belief: Option<StateId>,
    last_action: Option<Action>,
    /// The (state, action) that was last found blocked (`avoid_repeated_block`).
    blocked: Option<(StateId, Action)>,
    arrived: bool,
    log: Vec<LbReplan>,
    episode: u64,
    /// The histogram belief (`BeliefMode::Markov`), made at the episode's first re-plan.
    markov: Option<MarkovBelief>,
    /// Re-plans so far at each observation fingerprint (see `LbConfig::break_cycles`).
    replan_visits: HashMap<u64, usize>,
    /// The goal image (kept for `LbConfig::verify_goal`).
    goal_image: Option<RgbImage>,
    /// Arrival checks that failed in this episode.
    goal_checks_failed: usize,
}

/// Everything an [`LbAgent`] carries from one action to the next, apart from what it is built
/// with (graph, pose source, configuration): what a service keeps outside the process between
/// the steps of an episode, so that another process goes on exactly where this one stopped
/// (same belief, plan, random draws). Every f64 is stored exactly: the Markov belief as the
/// bytes of its f64s (base64), the others as their bit patterns (a decimal rendering reads back
/// within an ulp, not always to the same bits, and the agent compares weights).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LbState {
    pub name: String,
    /// Sorted, so one state always serialises the same way.
    pub learned_blocked: Vec<(StateId, Action)>,
    pub replanner: crate::plan::ReplannerState,
    /// The escape-move generator: its seed (hex), stream and position in the stream (decimal:
    /// a u128).
    pub rng_seed: String,
    pub rng_stream: u64,
    pub rng_word_pos: String,
    pub goal: Option<StateId>,
    pub goal_estimate: Option<PoseBits>,
    pub goals: Vec<(StateId, u64)>,
    pub plan: Vec<Action>,
    pub belief: Option<StateId>,
    pub last_action: Option<Action>,
    pub blocked: Option<(StateId, Action)>,
    pub arrived: bool,
    pub log: Vec<LbReplanState>,
    pub episode: u64,
    #[serde(with = "f64_bytes")]
    pub markov: Option<Vec<f64>>,
    /// Sorted by fingerprint.
    pub replan_visits: Vec<(u64, usize)>,
    /// The goal image as (width, height, RGB bytes in base64).
    pub goal_image: Option<(u32, u32, String)>,
    pub goal_checks_failed: usize,
}

/// A pose as the bit patterns of x, y, z, yaw.
pub type PoseBits = [u64; 4];

fn pose_bits(p: &Pose) -> PoseBits {
    [p.x.to_bits(), p.y.to_bits(), p.z.to_bits(), p.yaw.to_bits()]
}

fn bits_pose(b: &PoseBits) -> Pose {
    Pose::new(f64::from_bits(b[0]), f64::from_bits(b[1]), f64::from_bits(b[2]), f64::from_bits(b[3]))
}

/// An [`LbReplan`] with its estimate stored exactly.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LbReplanState {
    pub step: usize,
    pub reason: ReplanReason,
    pub estimate: PoseBits,
    pub state: StateId,
    pub plan_len: usize,
}

/// `Option<Vec<f64>>` as base64 of the little-endian bytes (exact, and a third of the text).
mod f64_bytes {
    use base64::Engine;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<Vec<f64>>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            None => s.serialize_none(),
            Some(v) => {
                let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
                s.serialize_some(&base64::engine::general_purpose::STANDARD.encode(bytes))
            }
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f64>>, D::Error> {
        let Some(text) = Option::<String>::deserialize(d)? else { return Ok(None) };
        let bytes = base64::engine::general_purpose::STANDARD.decode(text).map_err(serde::de::Error::custom)?;
        if bytes.len() % 8 != 0 {
            return Err(serde::de::Error::custom(format!("belief of {} bytes: expected a multiple of 8", bytes.len())));
        }
        Ok(Some(bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()))
    }
}

impl<P: PoseSource> LbAgent<P> {
    /// The agent's state between two actions (see [`LbState`]).
    pub fn state(&self) -> LbState {
        use base64::Engine;
        let mut learned_blocked: Vec<(StateId, Action)> = self.learned_blocked.iter().copied().collect();
        learned_blocked.sort();
        let mut replan_visits: Vec<(u64, usize)> = self.replan_visits.iter().map(|(&k, &v)| (k, v)).collect();
        replan_visits.sort();
        LbState {
            name: self.name.clone(),
            learned_blocked,
            replanner: self.replanner.state(),
            rng_seed: hex::encode(self.rng.get_seed()),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            goal: self.goal,
            goal_estimate: self.goal_estimate.as_ref().map(pose_bits),
            goals: self.goals.iter().map(|&(g, w)| (g, w.to_bits())).collect(),
            plan: self.plan.iter().copied().collect(),
            belief: self.belief,
            last_action: self.last_action,
            blocked: self.blocked,
            arrived: self.arrived,
            log: self
                .log
                .iter()
                .map(|r| LbReplanState { step: r.step, reason: r.reason, estimate: pose_bits(&r.estimate), state: r.state, plan_len: r.plan_len })
                .collect(),
            episode: self.episode,
            markov: self.markov.as_ref().map(|b| b.probabilities().to_vec()),
            replan_visits,
            goal_image: self.goal_image.as_ref().map(|im| (im.width(), im.height(), base64::engine::general_purpose::STANDARD.encode(im.as_raw()))),
            goal_checks_failed: self.goal_checks_failed,
        }
    }

    /// The agent that [`state`](Self::state) was taken from, built again on the same graph,
    /// pose source and configuration: it takes the same actions from here on. A state that does
    /// not fit the graph or configuration is an error naming the field.
    pub fn restore(graph: Arc<NavGraph>, source: P, cfg: LbConfig, st: LbState) -> anyhow::Result<Self> {
        use base64::Engine;
        let n = graph.state_count();
        let check = |what: &str, s: StateId| -> anyhow::Result<()> {
            anyhow::ensure!((s as usize) < n, "agent state: {what} = {s}: the graph has {n} states");
            Ok(())
        };
        for &(s, _) in &st.learned_blocked {
            check("learned_blocked", s)?;
        }
        for (what, s) in [("goal", st.goal), ("belief", st.belief), ("blocked", st.blocked.map(|b| b.0))] {
            if let Some(s) = s {
                check(what, s)?;
            }
        }
        for &(s, _) in &st.goals {
            check("goals", s)?;
        }
        let seed: [u8; 32] = hex::decode(&st.rng_seed)
            .ok()
            .and_then(|b| b.try_into().ok())
            .ok_or_else(|| anyhow::anyhow!("agent state: rng_seed {:?}: expected 64 hex digits", st.rng_seed))?;
        let word_pos: u128 = st.rng_word_pos.parse().map_err(|_| anyhow::anyhow!("agent state: rng_word_pos {:?}: expected a non-negative integer", st.rng_word_pos))?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(st.rng_stream);
        rng.set_word_pos(word_pos);
        let markov = match (st.markov, cfg.belief) {
            (None, _) => None,
            (Some(p), BeliefMode::Markov(params)) => {
                let len = p.len();
                Some(MarkovBelief::from_probabilities(&graph, params, p).ok_or_else(|| anyhow::anyhow!("agent state: markov holds {len} probabilities: the graph has {n} states"))?)
            }
            (Some(_), BeliefMode::Nearest) => anyhow::bail!("agent state: markov: a belief for an agent configured without one"),
        };
        let goal_image = match st.goal_image {
            None => None,
            Some((w, h, b64)) => {
                let raw = base64::engine::general_purpose::STANDARD.decode(b64).map_err(|e| anyhow::anyhow!("agent state: goal_image: {e}"))?;
                Some(RgbImage::from_raw(w, h, raw).ok_or_else(|| anyhow::anyhow!("agent state: goal_image: not {w} x {h} RGB bytes"))?)
            }
        };
        let learned_blocked: HashSet<(StateId, Action)> = st.learned_blocked.into_iter().collect();
        let planner = if learned_blocked.is_empty() { Planner::new(graph.clone()) } else { Planner::new(Arc::new(graph.without_edges(&learned_blocked))) };
        Ok(LbAgent {
            name: st.name,
            planner,
            map_graph: graph,
            learned_blocked,
            source,
            replanner: Replanner::restore(cfg.replan, st.replanner),
            cfg,
            rng,
            goal: st.goal,
            goal_estimate: st.goal_estimate.as_ref().map(bits_pose),
            goals: st.goals.into_iter().map(|(g, w)| (g, f64::from_bits(w))).collect(),
            plan: st.plan.into(),
            belief: st.belief,
            last_action: st.last_action,
            blocked: st.blocked,
            arrived: st.arrived,
            log: st
                .log
                .into_iter()
                .map(|r| LbReplan { step: r.step, reason: r.reason, estimate: bits_pose(&r.estimate), state: r.state, plan_len: r.plan_len })
                .collect(),
            episode: st.episode,
            markov,
            replan_visits: st.replan_visits.into_iter().collect(),
            goal_image,
            goal_checks_failed: st.goal_checks_failed,
        })
    }

    pub fn new(graph: Arc<NavGraph>, source: P, cfg: LbConfig) -> Self {
        let replanner = Replanner::new(cfg.replan);
        let name = match cfg.belief {
            BeliefMode::Nearest => "lb",
            BeliefMode::Markov(_) => "lb-markov",
        };
        LbAgent {
            name: name.to_string(),
            map_graph: graph.clone(),
            learned_blocked: HashSet::new(),
            planner: Planner::new(graph),
            source,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            replanner,
            goal: None,
            goal_estimate: None,
            goals: Vec::new(),
            plan: VecDeque::new(),
            belief: None,
            last_action: None,
            blocked: None,
            arrived: false,
            log: Vec::new(),
            episode: 0,
            markov: None,
            replan_visits: HashMap::new(),
            goal_image: None,
            goal_checks_failed: 0,
        }
    }

    /// The row name (`lb`, `lb-markov`, or the evaluation's spec).
    pub fn with_name(mut self, name: &str) -> Self {
        self.name = name.to_string();
        self
    }

    pub fn config(&self) -> &LbConfig {
        &self.cfg
    }

    /// The localized goal state of the episode.
    pub fn goal_state(&self) -> Option<StateId> {
        self.goal
    }
    pub fn goal_estimate(&self) -> Option<Pose> {
        self.goal_estimate
    }
    /// The re-plans of the episode with their localizations.
    pub fn replan_log(&self) -> &[LbReplan] {
        &self.log
    }

    /// The (state, action) edges this episode found blocked and removed from the agent's graph.
    pub fn learned_blocked(&self) -> &HashSet<(StateId, Action)> {
        &self.learned_blocked
    }

    /// The candidate goal states and their (unnormalised) weights.
    pub fn goal_candidates(&self) -> &[(StateId, f64)] {
        &self.goals
    }

    /// Planned actions not executed yet.
    pub fn remaining_actions(&self) -> usize {
        self.plan.len()
    }

    /// Arrival checks (`LbConfig::verify_goal`) that failed in this episode.
    pub fn goal_checks_failed(&self) -> usize {
        self.goal_checks_failed
    }

    /// The robot's view at the believed goal state `g` does not look like the goal image: it is
    /// not both standing at `g` and the goal being at `g`. With the belief `b` over where it
    /// stands and the goal weights `w` over where the goal is (independent), that multiplies the
    /// belief at `g` by the goal weight elsewhere and the goal candidate `g` by the belief
    /// elsewhere, both floored at the model-mismatch probability (the check itself can be
    /// wrong). Then the agent heads for the best remaining candidate.
    fn goal_not_here(&mut self, g: StateId) {
        self.goal_checks_failed += 1;
        let floor = MarkovParams::default().mismatch;
        let wsum: f64 = self.goals.iter().map(|c| c.1).sum();
        let w_here = self.goals.iter().filter(|c| c.0 == g).map(|c| c.1).sum::<f64>() / wsum.max(f64::MIN_POSITIVE);
        let b_here = match self.markov.as_mut() {
            Some(b) => {
                let p = b.probabilities()[g as usize];
                b.scale_state(g, (1.0 - w_here).max(floor));
                p
            }
            // No belief: trust the state of the re-plan.
            None => 1.0,
        };
        for c in self.goals.iter_mut().filter(|c| c.0 == g) {
            c.1 *= (1.0 - b_here).max(floor);
        }
        self.goal = self.choose_goal();
    }

    /// The candidate to head for: the one with the most goal weight within `goal_cluster_m`
    /// of it, ties to the heavier one.
    fn choose_goal(&self) -> Option<StateId> {
        let graph = self.planner.graph();
        let r = self.cfg.goal_cluster_m + 1e-9;
        let cover = |g: StateId| {
            let p = graph.state(g).pose;
            self.goals.iter().filter(|&&(h, _)| graph.state(h).pose.planar_distance(&p) <= r).map(|&(_, w)| w).sum::<f64>()
        };
        let mut best: Option<(StateId, f64, f64)> = None;
        for &(g, w) in &self.goals {
            let c = cover(g);
            if best.is_none_or(|(_, bc, bw)| c > bc || (c == bc && w > bw)) {
                best = Some((g, c, w));
            }
        }
        best.map(|(g, _, _)| g)
    }

    fn replan(&mut self, reason: ReplanReason, image: &RgbImage, key: u64) -> anyhow::Result<()> {
        let goal = self.goal.ok_or_else(|| anyhow::anyhow!("LbAgent::act before reset"))?;
        let graph = self.planner.graph().clone();
        let hyps = self.source.hypotheses(image)?;
        if hyps.is_empty() {
            anyhow::bail!("the localizer returned no pose hypothesis");
        }
        let (state, estimate) = match self.cfg.belief {
            BeliefMode::Markov(params) => {
                for h in &hyps {
                    if !(h.pose.x.is_finite() && h.pose.y.is_finite() && h.pose.yaw.is_finite()) {
                        anyhow::bail!("the localizer returned a non-finite pose {}", h.pose);
                    }
                }
                let b = self.markov.get_or_insert_with(|| MarkovBelief::uniform(&graph, params));
                b.observe(&graph, &hyps);
                let (s, _) = b.best();
                (s, hyps[0].pose)
            }
            BeliefMode::Nearest => self.pick_hypothesis(&graph, &hyps, key)?,
        };
        let mut state = state;
        let mut goal = goal;
        let mut checked = true;
        if let (Some(tau), true) = (self.cfg.verify_goal, state == goal) {
            if let Some(goal_img) = self.goal_image.as_ref() {
                if let Some(sim) = self.source.view_similarity(image, goal_img)? {
                    if sim < tau {
                        checked = false;
                        self.goal_not_here(goal);
                        goal = self.goal.unwrap_or(goal);
                        if let Some(b) = self.markov.as_ref() {
                            state = b.best().0;
                        }
                    }
                }
            }
        }
        self.plan.clear();
        match self.planner.plan(state, goal) {
            Ok(p) => self.plan.extend(p.actions),
            // The estimate sits where the goal cannot be reached from: see `NoPathPolicy`.
            Err(PlanError::NoPath { .. }) => {}
            Err(e) => return Err(e.into()),
        }
        if reason == ReplanReason::Invalid && self.cfg.avoid_repeated_block {
            if let (Some(last), Some(&first)) = (self.last_action, self.plan.front()) {
                if self.blocked == Some((state, last)) && first == last {
                    self.plan.clear();
                }
                self.blocked = Some((state, last));
            }
        }
        // An arrival the camera contradicted is not declared; the next re-plan looks again.
        self.arrived = state == goal && checked;
        self.belief = Some(state);
        self.log.push(LbReplan { step: self.replanner.events().last().map_or(0, |e| e.step), reason, estimate, state, plan_len: self.plan.len() });
        Ok(())
    }

    /// `Nearest`: the graph state of the best hypothesis (the estimate), or of the n-th best at
    /// the n-th re-plan from the same observation (`break_cycles`).
    fn pick_hypothesis(&mut self, graph: &NavGraph, hyps: &[Hypothesis], key: u64) -> anyhow::Result<(StateId, Pose)> {
        if !self.cfg.break_cycles {
            return Ok((graph.snap(&hyps[0].pose)?, hyps[0].pose));
        }
        // Ranked distinct graph states of the hypotheses (several matches snap to one state).
        let mut ranked: Vec<(StateId, Pose)> = Vec::with_capacity(hyps.len());
        for (i, h) in hyps.iter().enumerate() {
            let st = match graph.snap(&h.pose) {
                Ok(st) => st,
                Err(e) if i == 0 => return Err(e.into()),
                Err(_) => continue,
            };
            if !ranked.iter().any(|&(r, _)| r == st) {
                ranked.push((st, h.pose));
            }
        }
        let visits = self.replan_visits.entry(key).or_insert(0);
        let pick = *visits % ranked.len();
        *visits += 1;
        Ok(ranked[pick])
    }

    fn no_path_action(&mut self) -> Action {
        match self.cfg.no_path {
            NoPathPolicy::TurnInPlace => {
                if self.cfg.actions.contains(&Action::TurnLeft) {
                    Action::TurnLeft
                } else {
                    self.cfg.actions[0]
                }
            }
            NoPathPolicy::RandomEscape => {
                let avoid = self.blocked.map(|(_, a)| a);
                let choices: Vec<Action> = self.cfg.actions.iter().copied().filter(|&a| Some(a) != avoid).collect();
                let pool = if choices.is_empty() { &self.cfg.actions } else { &choices };
                pool[self.rng.random_range(0..pool.len())]
            }
        }
    }

    /// Start an episode toward a known goal state (a goal given as a state, e.g. Rosano et al.'s
    /// target states or a pose over HTTP).
    pub fn reset_to_state(&mut self, goal: StateId) {
        self.goal = Some(goal);
        self.goals = vec![(goal, 1.0)];
        self.goal_estimate = Some(self.planner.graph().state(goal).pose);
        self.start_episode();
    }

    fn start_episode(&mut self) {
        if !self.learned_blocked.is_empty() {
            // Episodes are independent: each starts from the map as given.
            self.learned_blocked.clear();
            self.planner = Planner::new(self.map_graph.clone());
        }
        self.replanner.reset();
        self.plan.clear();
        self.belief = None;
        self.last_action = None;
        self.blocked = None;
        self.arrived = false;
        self.log.clear();
        self.markov = None;
        self.replan_visits.clear();
        self.goal_checks_failed = 0;
        self.episode += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    }

    /// Localize the goal image: one estimate (as printed) or the ranked candidates.
    fn localize_goal(&mut self, image: &RgbImage) -> anyhow::Result<()> {
        if self.cfg.goal_hypotheses <= 1 {
            let estimate = self.source.localize(image)?;
            let g = self.planner.graph().snap(&estimate)?;
            self.goal = Some(g);
            self.goals = vec![(g, 1.0)];
            self.goal_estimate = Some(estimate);
            return Ok(());
        }
        let hyps = self.source.hypotheses(image)?;
        let first = hyps.first().ok_or_else(|| anyhow::anyhow!("the localizer returned no hypothesis for the goal image"))?;
        let graph = self.planner.graph().clone();
        // The estimate must lie on the map (as with one hypothesis); other candidates that do
        // not are dropped. Several hypotheses snapping to one state add up.
        let mut goals: Vec<(StateId, f64)> = vec![(graph.snap(&first.pose)?, first.weight.max(0.0))];
        for h in hyps.iter().skip(1) {
            if goals.len() >= self.cfg.goal_hypotheses {
                break;
            }
            let Ok(g) = graph.snap(&h.pose) else { continue };
            match goals.iter_mut().find(|(s, _)| *s == g) {
                Some(e) => e.1 += h.weight.max(0.0),
                None => goals.push((g, h.weight.max(0.0))),
            }
        }
        self.goals = goals;
        self.goal_estimate = Some(first.pose);
        self.goal = self.choose_goal();
        Ok(())
    }
}

impl<P: PoseSource> Agent for LbAgent<P> {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, goal: &Goal<'_>) -> anyhow::Result<()> {
        match goal.state_pose {
            // The protocol gives the target state (Rosano et al.): plan to it.
            Some(pose) => {
                let g = self.planner.graph().snap(&pose)?;
                self.goal_image = None;
                self.reset_to_state(g);
            }
            None => {
                self.localize_goal(goal.image)?;
                self.goal_image = self.cfg.verify_goal.map(|_| goal.image.clone());
                self.start_episode();
            }
        }
        Ok(())
    }

    fn number_next_episode(&mut self, n: u64) {
        // `start_episode` counts up to n.
        self.episode = n.saturating_sub(1);
    }

    fn act(&mut self, percept: &Percept<'_>) -> anyhow::Result<Action> {
        let key = image_fingerprint(percept.image);
        let moved = percept.moved;
        if let (Some(b), Some(a)) = (self.markov.as_ref(), self.last_action) {
            if let (false, Some(min_p)) = (moved, self.cfg.learn_blocked_p) {
                let (s, p) = b.best();
                if p >= min_p && self.planner.graph().next_state(s, a).is_some() && self.learned_blocked.insert((s, a)) {
                    // The new planner starts with an empty goal-tree cache: the trees of the
                    // old graph would route through the removed edge.
                    self.planner = Planner::new(Arc::new(self.map_graph.without_edges(&self.learned_blocked)));
                }
            }
        }
        if let (Some(b), Some(a)) = (self.markov.as_mut(), self.last_action) {
            b.predict(self.planner.graph(), a, moved);
        }
        let last = self.last_action.map(|a| (a, moved));
        if let Some(reason) = self.replanner.check(key, last, self.plan.is_empty()) {
            self.replan(reason, percept.image, key)?;
        }
        let action = match self.plan.pop_front() {
            Some(a) => {
                // Executing the last planned action: the agent believes it then stands at the goal.
                self.arrived = self.plan.is_empty();
                a
            }
            // At the believed goal: turning in place keeps the position (and shows the next
            // view, which the next re-plan localizes).
            None if self.arrived => Action::TurnLeft,
            None => self.no_path_action(),
        };
        self.last_action = Some(action);
        Ok(action)
    }

    fn declares_arrival(&self) -> bool {
        self.arrived && self.plan.is_empty()
    }

    fn replans(&self) -> &[ReplanEvent] {
        self.replanner.events()
    }
}
