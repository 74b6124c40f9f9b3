//! Navigation agents: the localization baseline (LB), the oracle (OR) and the random walker (RW)
//! of Rosano et al.'s Table 3, behind one `Agent` trait that the evaluation drives.

pub mod belief;

pub use belief::{MarkovBelief, MarkovParams};

use crate::geometry::{Action, Pose};
use crate::map::{NavGraph, StateId};
use crate::plan::{PlanError, Planner, ReplanConfig, ReplanEvent, ReplanReason, Replanner};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;

/// What the agent sees at a step (and what the goal is given as). `pose` is the true pose: the
/// environment fills it for everyone, only the oracle reads it (LB and the random walker never do).
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    pub image: &'a RgbImage,
    pub pose: Option<Pose>,
}

/// An image -> pose localizer. The index/localize module implements it for its `Localizer`.
pub trait PoseSource {
    /// The single best pose estimate.
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose>;
    /// Ranked pose hypotheses, best first: the estimate, then the poses of the other retrieved
    /// places. The LB falls back on them when the best one contradicts its odometry or led it
    /// round a loop. The default is the estimate alone.
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        Ok(vec![Hypothesis { pose: self.localize(image)?, weight: 1.0 }])
    }
}

/// One ranked localization hypothesis: a pose and a non-negative weight (higher = likelier).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hypothesis {
    pub pose: Pose,
    pub weight: f64,
}

/// The real localizer: embed, retrieve, estimate (the configured k and estimator); the
/// hypotheses are the estimate followed by the top-k matches' poses.
impl PoseSource for crate::localize::Localizer {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        let mut e = self.localize_images(std::slice::from_ref(image))?;
        Ok(e.remove(0).pose)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        Ok(hypotheses_of(&self.localize_images(std::slice::from_ref(image))?.remove(0)))
    }
}

/// The ranked hypotheses of a localization: the estimate, then every top-k match. Weights: the
/// similarity margin to the best match on a 0.05 scale (cosine similarities of neighbouring
/// places differ by a few hundredths); the estimate weighs as much as the best match.
pub fn hypotheses_of(e: &crate::localize::PoseEstimate) -> Vec<Hypothesis> {
    let best = e.matches.first().map_or(1.0, |m| m.similarity as f64);
    let w = |sim: f64| ((sim - best) / 0.05).exp();
    std::iter::once(Hypothesis { pose: e.pose, weight: 1.0 })
        .chain(e.matches.iter().map(|m| Hypothesis { pose: m.pose, weight: w(m.similarity as f64) }))
        .collect()
}

impl<T: PoseSource + ?Sized> PoseSource for &T {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        (**self).localize(image)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        (**self).hypotheses(image)
    }
}
impl<T: PoseSource + ?Sized> PoseSource for Box<T> {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        (**self).localize(image)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        (**self).hypotheses(image)
    }
}
impl<T: PoseSource + ?Sized> PoseSource for Arc<T> {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        (**self).localize(image)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        (**self).hypotheses(image)
    }
}

pub trait Agent {
    fn name(&self) -> &str;
    /// Start an episode toward the goal shown by `goal` (its image; its pose for the oracle).
    fn reset(&mut self, goal: &Observation<'_>) -> anyhow::Result<()>;
    /// The next action given the current observation and whether the previous action moved the
    /// agent (ignored on the first call after `reset`).
    fn act(&mut self, obs: &Observation<'_>, last_action_ok: bool) -> anyhow::Result<Action>;
    /// True when the agent believes it has reached the goal (the "stop" decision).
    fn declares_arrival(&self) -> bool {
        false
    }
    /// The re-plans of the current episode (empty for agents that do not re-plan).
    fn replans(&self) -> &[ReplanEvent] {
        &[]
    }
}

/// A fast 64-bit fingerprint of an image (size + pixels): equal renders give equal keys.
pub fn image_fingerprint(img: &RgbImage) -> u64 {
    const K: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut h = (img.width() as u64) << 32 | img.height() as u64;
    let raw = img.as_raw();
    let mut chunks = raw.chunks_exact(8);
    for c in &mut chunks {
        let w = u64::from_le_bytes(c.try_into().expect("8 bytes"));
        h = (h ^ w).wrapping_mul(K).rotate_left(29);
    }
    for &b in chunks.remainder() {
        h = (h ^ b as u64).wrapping_mul(K).rotate_left(29);
    }
    h ^ (h >> 31)
}

/// One LB re-plan with what the localizer said.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LbReplan {
    pub step: usize,
    pub reason: ReplanReason,
    /// The localizer's pose estimate.
    pub estimate: Pose,
    /// The graph state it was snapped to.
    pub state: StateId,
    /// Actions in the new plan (0 when no path was found or the goal is reached).
    pub plan_len: usize,
}

#[derive(Debug, Clone)]
pub struct LbConfig {
    pub replan: ReplanConfig,
    /// The actions the agent may take (for escapes when no plan exists).
    pub actions: Vec<Action>,
    /// Seed of the escape moves.
    pub seed: u64,
    /// How the agent decides where it is at a re-plan.
    pub belief: BeliefMode,
    /// Break limit cycles (`Nearest`): a re-plan from an observation the agent
    /// already re-planned from in this episode means the last plans led round a loop, so it
    /// takes the next-ranked hypothesis (the n-th revisit takes the n-th). Without it one
    /// wrong, repeatable localization can trap the agent in a cycle spanning several
    /// re-plans for ever.
    pub break_cycles: bool,
    /// Take the goal from its pose instead of localizing its image: Rosano et al.'s protocol
    /// samples target *states* of the grid, so their LB plans to a known state; IG-Net's
    /// protocol gives the goal as an image only.
    pub goal_from_pose: bool,
    /// How many of the goal image's ranked hypotheses the agent keeps as candidate goals (1 =
    /// the estimate alone, as printed). With more, an arrival that the episode refutes moves the
    /// goal weight off the places the agent believes it stood at, and the agent heads for the
    /// next candidate instead of returning to a wrongly localized goal for ever.
    pub goal_hypotheses: usize,
    /// What a refuted arrival tells (metres): the agent is not within this distance of the
    /// goal. 0 = not in the goal's cell; an evaluation that ends an episode as soon as the agent
    /// declares arrival within R of the goal sets R (IG-Net's protocol: 8 m).
    pub arrival_radius_m: f64,
    /// Correct the map where the world contradicts it: when a move the graph allows is
    /// blocked and the belief puts at least this probability on the state it was tried from,
    /// that edge is removed from the agent's graph for the rest of the episode (a static map
    /// shows ledges and steps as free floor; without this the plan keeps running into them).
    /// `None` = never (the LB as printed). Needs the Markov belief.
    pub learn_blocked_p: Option<f64>,
}

impl Default for LbConfig {
    fn default() -> Self {
        LbConfig {
            replan: ReplanConfig::default(),
            actions: Action::ALL.to_vec(),
            seed: 0,
            belief: BeliefMode::Markov(MarkovParams::default()),
            break_cycles: true,
            goal_from_pose: false,
            goal_hypotheses: 10,
            arrival_radius_m: 0.0,
            learn_blocked_p: Some(0.3),
        }
    }
}

impl LbConfig {
    /// Rosano et al.'s LB as printed: the nearest neighbour's pose at every re-plan, no
    /// odometry, no cycle breaking (re-plan every 5 steps, after an invalid action, on a loop).
    pub fn rosano() -> Self {
        LbConfig { belief: BeliefMode::Nearest, break_cycles: false, goal_hypotheses: 1, learn_blocked_p: None, ..LbConfig::default() }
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

/// The localization baseline: localize the goal image once; at each re-plan localize the current
/// observation, snap it to the graph and take the cheapest path from the goal tree; execute the
/// planned actions between re-plans.
pub struct LbAgent<P: PoseSource> {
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
    /// The believed state at the last re-plan and the plan's first action then.
    belief: Option<StateId>,
    last_action: Option<Action>,
    /// The (state, action) that was last found blocked, to escape a wrong belief.
    blocked: Option<(StateId, Action)>,
    arrived: bool,
    log: Vec<LbReplan>,
    episode: u64,
    /// The histogram belief (`BeliefMode::Markov`), made at the episode's first re-plan.
    markov: Option<MarkovBelief>,
    /// Re-plans so far at each observation fingerprint (see `LbConfig::break_cycles`).
    replan_visits: HashMap<u64, usize>,
}

impl<P: PoseSource> LbAgent<P> {
    pub fn new(graph: Arc<NavGraph>, source: P, cfg: LbConfig) -> Self {
        let replanner = Replanner::new(cfg.replan);
        LbAgent {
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
        }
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

    /// The candidate to head for: the one whose arrival would succeed for the most goal weight
    /// (the weight of the candidates within `arrival_radius_m` of it), ties to the heavier one.
    fn choose_goal(&self) -> Option<StateId> {
        let graph = self.planner.graph();
        let r = self.cfg.arrival_radius_m + 1e-9;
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

    /// The episode went on after the agent declared arrival: it is not within
    /// `arrival_radius_m` of the goal. With the belief `b` over where it stands and the goal
    /// weights `w` over where the goal is (independent), that evidence multiplies each goal
    /// candidate by the belief mass farther than R from it, and each state by the goal weight
    /// farther than R from it (both floored at the model-mismatch probability: the graph or
    /// the harness may disagree). Then the agent heads for the best remaining candidate.
    fn refuted_arrival(&mut self) {
        let graph = self.planner.graph().clone();
        let r = self.cfg.arrival_radius_m;
        let wsum: f64 = self.goals.iter().map(|g| g.1).sum();
        let places: Vec<(Pose, f64)> = self.goals.iter().map(|&(g, w)| (graph.state(g).pose, w / wsum.max(f64::MIN_POSITIVE))).collect();
        match self.markov.as_mut() {
            Some(b) => {
                let floor = b.params().mismatch;
                for (g, w) in self.goals.iter_mut() {
                    let m = b.mass_within(&graph, &graph.state(*g).pose, r);
                    *w *= (1.0 - m).max(floor);
                }
                b.refute_near(&graph, &places, r);
            }
            None => {
                // No belief: trust the state of the last re-plan.
                if let Some(s) = self.belief {
                    let here = graph.state(s).pose;
                    for (g, w) in self.goals.iter_mut() {
                        if graph.state(*g).pose.planar_distance(&here) <= r + 1e-9 {
                            *w *= MarkovParams::default().mismatch;
                        }
                    }
                }
            }
        }
        let next = self.choose_goal();
        if next != self.goal {
            self.goal = next;
            self.plan.clear();
            self.arrived = false;
        }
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
            _ => self.pick_hypothesis(&graph, &hyps, key)?,
        };
        self.plan.clear();
        match self.planner.plan(state, goal) {
            Ok(p) => self.plan.extend(p.actions),
            // The estimate sits where the goal cannot be reached from: move and look again.
            Err(PlanError::NoPath { .. }) => {}
            Err(e) => return Err(e.into()),
        }
        if reason == ReplanReason::Invalid {
            if let (Some(last), Some(&first)) = (self.last_action, self.plan.front()) {
                // The same belief and the same blocked action again: the localization is
                // wrong here, so try another action instead of bumping into the wall forever.
                if self.blocked == Some((state, last)) && first == last {
                    self.plan.clear();
                }
                self.blocked = Some((state, last));
            }
        }
        self.arrived = state == goal;
        self.belief = Some(state);
        self.log.push(LbReplan { step: self.replanner.events().last().map_or(0, |e| e.step), reason, estimate, state, plan_len: self.plan.len() });
        Ok(())
    }

    /// `Nearest`: the graph state of the best hypothesis, or of the n-th best at the n-th
    /// re-plan from the same observation (`break_cycles`).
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

    fn escape(&mut self, avoid: Option<Action>) -> Action {
        let choices: Vec<Action> = self.cfg.actions.iter().copied().filter(|&a| Some(a) != avoid).collect();
        let pool = if choices.is_empty() { &self.cfg.actions } else { &choices };
        pool[self.rng.random_range(0..pool.len())]
    }
}

impl<P: PoseSource> LbAgent<P> {
    /// Start an episode toward a known goal state (a goal given as a pose or a state id, e.g.
    /// over HTTP) instead of a goal image to localize.
    pub fn reset_to_state(&mut self, goal: StateId) {
        self.goal = Some(goal);
        self.goals = vec![(goal, 1.0)];
        self.goal_estimate = Some(self.planner.graph().state(goal).pose);
        self.start_episode();
    }

    /// Planned actions not executed yet.
    pub fn remaining_actions(&self) -> usize {
        self.plan.len()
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
        self.episode += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    }
}

impl<P: PoseSource> Agent for LbAgent<P> {
    fn name(&self) -> &str {
        "lb"
    }

    fn reset(&mut self, goal: &Observation<'_>) -> anyhow::Result<()> {
        if self.cfg.goal_from_pose {
            let pose = goal.pose.ok_or_else(|| anyhow::anyhow!("the LB was configured to take the goal's pose, but none was given"))?;
            let g = self.planner.graph().snap(&pose)?;
            self.reset_to_state(g);
            return Ok(());
        }
        if self.cfg.goal_hypotheses <= 1 {
            let estimate = self.source.localize(goal.image)?;
            let g = self.planner.graph().snap(&estimate)?;
            self.goal = Some(g);
            self.goals = vec![(g, 1.0)];
            self.goal_estimate = Some(estimate);
            self.start_episode();
            return Ok(());
        }
        let hyps = self.source.hypotheses(goal.image)?;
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
        self.start_episode();
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>, last_action_ok: bool) -> anyhow::Result<Action> {
        let key = image_fingerprint(obs.image);
        if let (Some(b), Some(a)) = (self.markov.as_ref(), self.last_action) {
            if let (false, Some(min_p)) = (last_action_ok, self.cfg.learn_blocked_p) {
                let (s, p) = b.best();
                if p >= min_p && self.planner.graph().next_state(s, a).is_some() && self.learned_blocked.insert((s, a)) {
                    // The new planner starts with an empty goal-tree cache: the trees of the
                    // old graph would route through the removed edge.
                    self.planner = Planner::new(Arc::new(self.map_graph.without_edges(&self.learned_blocked)));
                }
            }
        }
        if let (Some(b), Some(a)) = (self.markov.as_mut(), self.last_action) {
            b.predict(self.planner.graph(), a, last_action_ok);
        }
        // Asked to act again after declaring arrival: the episode went on, so the agent is not
        // at the goal (episodes end on arrival). Without this negative evidence a confident but
        // wrong belief keeps it turning on the spot, and a wrongly localized goal keeps
        // drawing it back.
        if self.last_action.is_some() && self.arrived && self.plan.is_empty() {
            self.refuted_arrival();
        }
        let last = self.last_action.map(|a| (a, last_action_ok));
        if let Some(reason) = self.replanner.check(key, last, self.plan.is_empty()) {
            self.replan(reason, obs.image, key)?;
        }
        let action = match self.plan.pop_front() {
            Some(a) => {
                // Executing the last planned action: the agent believes it then stands at the goal.
                self.arrived = self.plan.is_empty();
                a
            }
            // At the believed goal: turning in place keeps the position (the eval stops on
            // `declares_arrival`); with no plan at all, an escape move.
            None if self.arrived => Action::TurnLeft,
            None => {
                let avoid = self.blocked.map(|(_, a)| a);
                self.escape(avoid)
            }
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

/// The oracle: plans from the true state at every step (the OR row).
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

impl Agent for OracleAgent {
    fn name(&self) -> &str {
        "oracle"
    }
    fn reset(&mut self, goal: &Observation<'_>) -> anyhow::Result<()> {
        let pose = goal.pose.ok_or_else(|| anyhow::anyhow!("the oracle needs the goal's true pose"))?;
        self.goal = Some(self.planner.graph().snap(&pose)?);
        self.arrived = false;
        Ok(())
    }
    fn act(&mut self, obs: &Observation<'_>, _last_action_ok: bool) -> anyhow::Result<Action> {
        let goal = self.goal.ok_or_else(|| anyhow::anyhow!("OracleAgent::act before reset"))?;
        let pose = obs.pose.ok_or_else(|| anyhow::anyhow!("the oracle needs the true pose"))?;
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
    fn reset(&mut self, _goal: &Observation<'_>) -> anyhow::Result<()> {
        // Reseed per episode so the same episode order gives the same walks.
        self.episode += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        Ok(())
    }
    fn act(&mut self, _obs: &Observation<'_>, _ok: bool) -> anyhow::Result<Action> {
        Ok(self.actions[self.rng.random_range(0..self.actions.len())])
    }
}
