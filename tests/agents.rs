//! The agents on a hand-made grid world: the LB (as printed and ours) in closed loop with
//! fake localizers, the oracle and the random walker; what they may know and what they do.

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::{Arc, Mutex};
use vloc::agents::{Agent, Goal, LbAgent, LbConfig, OracleAgent, Percept, PoseSource, PrivilegedAgent, RandomAgent};
use vloc::env::{Env, EnvError, Step};
use vloc::geometry::{Action, Cell, Pose};
use vloc::map::{
    from_transitions, ActionCosts, StateRecord,
};
use vloc::plan::{shortest_path, ReplanReason};

#[allow(unused_imports)]
use crate::plan::{unit_frame, world_graph, world_table, write_world_map, WORLD};

// ---------------------------------------------------------------- closed loop

/// The state's synthetic observation: a distinct colour pattern per state id.
fn render(id: usize) -> RgbImage {
    RgbImage::from_fn(8, 8, |x, y| Rgb([(id % 251) as u8, (id / 251) as u8, (x * 8 + y) as u8]))
}

/// A tiny environment over the hand-made transition table.
struct TableEnv {
    states: Vec<StateRecord>,
    table: Vec<[i64; 4]>,
    images: Vec<RgbImage>,
    at: usize,
}

impl TableEnv {
    fn new(states: Vec<StateRecord>, table: Vec<[i64; 4]>) -> Self {
        let images = (0..states.len()).map(render).collect();
        TableEnv { states, table, images, at: 0 }
    }
    fn step_out(&self, blocked: bool) -> Step {
        Step { observation: self.images[self.at].clone(), pose: self.states[self.at].pose, blocked }
    }
}

impl Env for TableEnv {
    fn reset(&mut self, pose: Pose) -> Result<Step, EnvError> {
        self.at = self
            .states
            .iter()
            .position(|s| s.pose.planar_distance(&pose) < 1e-9 && s.pose.yaw_error(&pose) < 1e-9)
            .ok_or_else(|| EnvError::Dataset { path: "table".into(), message: format!("no state at {pose}") })?;
        Ok(self.step_out(false))
    }
    fn step(&mut self, action: Action) -> Result<Step, EnvError> {
        let t = self.table[self.at][action.index()];
        if t < 0 {
            return Ok(self.step_out(true));
        }
        self.at = t as usize;
        Ok(self.step_out(false))
    }
    fn observation(&self) -> &RgbImage {
        &self.images[self.at]
    }
    fn true_pose(&self) -> Pose {
        self.states[self.at].pose
    }
}

/// A fake localizer: the true pose of the image (looked up by its pixels) plus seeded sub-cell
/// noise, except for "aliased" images (perceptual aliasing, as image retrieval suffers): those
/// always come back as the pose of another, fixed state far away.
struct NoisyLookup {
    table: Vec<(RgbImage, Pose)>,
    sigma_m: f64,
    aliased: fn(usize) -> Option<usize>,
    rng: Mutex<ChaCha8Rng>,
}

impl PoseSource for NoisyLookup {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        let k = self.table.iter().position(|(im, _)| im == image).ok_or_else(|| anyhow::anyhow!("unknown image"))?;
        if let Some(j) = (self.aliased)(k) {
            return Ok(self.table[j].1);
        }
        let truth = self.table[k].1;
        let mut rng = self.rng.lock().unwrap();
        let n = |r: &mut ChaCha8Rng| r.random_range(-1.0..1.0) * self.sigma_m;
        let (dx, dy) = (n(&mut rng), n(&mut rng));
        Ok(Pose::new(truth.x + dx, truth.y + dy, 0.0, truth.yaw + rng.random_range(-0.3..0.3)))
    }
}

/// States 2, 9, 16, ... are mistaken for a state 31 ids further on.
fn alias_every_7th(k: usize) -> Option<usize> {
    (k % 7 == 2).then_some((k + 31) % 84)
}

fn no_alias(_: usize) -> Option<usize> {
    None
}

/// Run one episode of a robot agent; returns (reached the goal state, steps). With
/// `goal_as_state` the goal is given as the target state (Rosano et al.'s protocol), else as
/// its image only.
fn episode(env: &mut TableEnv, agent: &mut dyn Agent, start: usize, goal: usize, max_steps: usize, goal_as_state: bool) -> (bool, usize) {
    let goal_img = env.images[goal].clone();
    let state_pose = goal_as_state.then_some(env.states[goal].pose);
    agent.reset(&Goal { image: &goal_img, state_pose }).unwrap();
    let mut step = env.reset(env.states[start].pose).unwrap();
    let mut moved = true;
    for t in 0..max_steps {
        if env.at == goal {
            return (true, t);
        }
        let a = agent.act(&Percept { image: &step.observation, moved }).unwrap();
        step = env.step(a).unwrap();
        moved = !step.blocked;
    }
    (env.at == goal, max_steps)
}

/// The oracle's episode: it reads the true pose.
fn oracle_episode(env: &mut TableEnv, oracle: &mut OracleAgent, start: usize, goal: usize, max_steps: usize) -> (bool, usize) {
    oracle.reset(env.states[goal].pose).unwrap();
    let mut step = env.reset(env.states[start].pose).unwrap();
    for t in 0..max_steps {
        if env.at == goal {
            return (true, t);
        }
        let a = oracle.act(step.pose).unwrap();
        step = env.step(a).unwrap();
    }
    (env.at == goal, max_steps)
}

#[test]
fn closed_loop_lb_agent_reaches_its_goals() {
    let (states, table) = world_table(&unit_frame());
    let graph = Arc::new(from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap());
    assert_eq!(states.len(), 84, "alias_every_7th assumes 84 states");
    let mut env = TableEnv::new(states.clone(), table.clone());
    let lookup = NoisyLookup {
        table: env.images.iter().cloned().zip(states.iter().map(|s| s.pose)).collect(),
        sigma_m: 0.45,
        aliased: alias_every_7th,
        rng: Mutex::new(ChaCha8Rng::seed_from_u64(5)),
    };
    let mut lb = LbAgent::new(graph.clone(), lookup, LbConfig { seed: 1, ..LbConfig::markov() });
    let mut oracle = OracleAgent::new(graph.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut reasons = std::collections::HashSet::new();
    let (mut lb_steps, mut or_steps) = (0, 0);
    for _ in 0..12 {
        let (start, goal) = loop {
            let (a, b) = (rng.random_range(0..states.len()), rng.random_range(0..states.len()));
            // A goal whose image is aliased cannot be localized by any retrieval: not a goal.
            if states[a].cell != states[b].cell && alias_every_7th(b).is_none() {
                break (a, b);
            }
        };
        // The LB agent never sees a true pose: it navigates by its localizer only.
        let (ok, steps) = episode(&mut env, &mut lb, start, goal, 300, false);
        assert!(ok, "LB did not reach {goal} from {start} in 300 steps: goal localized as {:?}; {:?}", lb.goal_state(), &lb.replan_log()[..lb.replan_log().len().min(12)]);
        lb_steps += steps;
        reasons.extend(lb.replans().iter().map(|e| e.reason));
        assert_eq!(lb.replans()[0].reason, ReplanReason::Initial);
        assert_eq!(lb.replan_log().len(), lb.replans().len());
        let (ok, steps) = oracle_episode(&mut env, &mut oracle, start, goal, 300);
        assert!(ok);
        let optimal = shortest_path(&graph, start as u32, goal as u32).unwrap().actions.len();
        assert_eq!(steps, optimal, "the oracle follows a shortest path");
        or_steps += steps;
    }
    assert!(lb_steps >= or_steps);
    eprintln!("closed loop: LB {lb_steps} steps, oracle {or_steps}; re-plan reasons {reasons:?}");
    assert!(reasons.contains(&ReplanReason::Periodic) && reasons.contains(&ReplanReason::Invalid), "{reasons:?}");
    // The random walker is seeded: the same seed gives the same walk.
    let walk = |seed| {
        let mut r = RandomAgent::new(&Action::IGNET, seed);
        let img = render(0);
        r.reset(&Goal { image: &img, state_pose: None }).unwrap();
        (0..20).map(|_| r.act(&Percept { image: &img, moved: true }).unwrap()).collect::<Vec<_>>()
    };
    assert_eq!(walk(4), walk(4));
    assert_ne!(walk(4), walk(5));
    assert!(walk(4).iter().all(|a| *a != Action::Backward));
}

/// States 1, 4, 7, ... are mistaken for a state 40 ids further on: a third of all views.
fn alias_every_3rd(k: usize) -> Option<usize> {
    (k % 3 == 1).then_some((k + 40) % 84)
}

/// Heavy, repeatable perceptual aliasing (a third of all views retrieve a place far away):
/// the Markov belief over the graph combines the evidence along the path and reaches every
/// goal within twice the shortest path. (This small world is forgiving for the printed LB
/// too; the real map is not: see nav::closed_loop_on_the_real_export.)
#[test]
fn markov_belief_survives_aliasing_that_traps_the_printed_lb() {
    let (states, table) = world_table(&unit_frame());
    let graph = Arc::new(from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap());
    let mut env = TableEnv::new(states.clone(), table.clone());
    let lookup = || NoisyLookup {
        table: env.images.iter().cloned().zip(states.iter().map(|s| s.pose)).collect(),
        sigma_m: 0.45,
        aliased: alias_every_3rd,
        rng: Mutex::new(ChaCha8Rng::seed_from_u64(5)),
    };
    let mut markov = LbAgent::new(graph.clone(), lookup(), LbConfig { seed: 1, ..LbConfig::markov() });
    let mut printed = LbAgent::new(graph.clone(), lookup(), LbConfig { seed: 1, ..LbConfig::printed() });
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut ok_markov, mut ok_printed) = (0, 0);
    let n = 16;
    for _ in 0..n {
        let (start, goal) = loop {
            let (a, b) = (rng.random_range(0..states.len()), rng.random_range(0..states.len()));
            if states[a].cell != states[b].cell && alias_every_3rd(b).is_none() {
                break (a, b);
            }
        };
        // A budget of twice the shortest path (+ 10 for the initial turns of a lost agent).
        let budget = 2 * shortest_path(&graph, start as u32, goal as u32).unwrap().actions.len() + 10;
        let (m, _) = episode(&mut env, &mut markov, start, goal, budget, false);
        let (p, _) = episode(&mut env, &mut printed, start, goal, budget, false);
        ok_markov += usize::from(m);
        ok_printed += usize::from(p);
    }
    eprintln!("aliasing 1/3: markov {ok_markov}/{n}, printed LB {ok_printed}/{n}");
    assert_eq!(ok_markov, n, "the Markov belief must reach every goal within twice the shortest path");
}

#[test]
fn lb_with_an_exact_localizer_follows_the_shortest_path_and_stops() {
    let (states, table) = world_table(&unit_frame());
    let graph = Arc::new(from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap());
    let mut env = TableEnv::new(states.clone(), table);
    let lookup = NoisyLookup {
        table: env.images.iter().cloned().zip(states.iter().map(|s| s.pose)).collect(),
        sigma_m: 0.0,
        aliased: no_alias,
        rng: Mutex::new(ChaCha8Rng::seed_from_u64(0)),
    };
    let mut lb = LbAgent::new(graph.clone(), lookup, LbConfig::markov());
    let (start, goal) = (0usize, states.len() - 1);
    let (ok, steps) = episode(&mut env, &mut lb, start, goal, 100, false);
    assert!(ok);
    let plan = shortest_path(&graph, start as u32, goal as u32).unwrap();
    assert_eq!(steps, plan.actions.len());
    assert!(lb.declares_arrival());
    // Re-plans: the initial one, then one every 5 steps.
    let expect: Vec<usize> = (0..steps).step_by(5).collect();
    assert_eq!(lb.replans().iter().map(|e| e.step).collect::<Vec<_>>(), expect);
}


/// A localizer that knows every view exactly (by its pixels), except that the goal view's
/// ranked hypotheses put a wrong place first: the goal image looks more like `decoy`.
struct DecoyGoal {
    table: Vec<(RgbImage, Pose)>,
    goal: usize,
    decoy: usize,
}

impl PoseSource for DecoyGoal {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        Ok(self.hypotheses(image)?[0].pose)
    }
    fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<vloc::agents::Hypothesis>> {
        let k = self.table.iter().position(|(im, _)| im == image).ok_or_else(|| anyhow::anyhow!("unknown image"))?;
        let h = |i: usize, weight: f64| vloc::agents::Hypothesis { pose: self.table[i].1, weight };
        Ok(if k == self.goal { vec![h(self.decoy, 1.0), h(self.goal, 0.6)] } else { vec![h(k, 1.0)] })
    }
}

/// Run until the environment is at `goal` (the harness decides arrival, as IG-Net's protocol
/// does: an arrival the agent declares elsewhere does not end the episode).
fn run_to(env: &mut TableEnv, agent: &mut dyn Agent, start: usize, goal: usize, max_steps: usize) -> Option<usize> {
    let goal_img = env.images[goal].clone();
    agent.reset(&Goal { image: &goal_img, state_pose: None }).unwrap();
    let mut step = env.reset(env.states[start].pose).unwrap();
    let mut moved = true;
    for t in 0..max_steps {
        if env.at == goal {
            return Some(t);
        }
        let a = agent.act(&Percept { image: &step.observation, moved }).unwrap();
        step = env.step(a).unwrap();
        moved = !step.blocked;
    }
    (env.at == goal).then_some(max_steps)
}

/// The agent is told nothing of the success test: with the goal image's best match on a decoy,
/// the LB heads for the decoy, declares arrival there and stays, whether or not the harness
/// would have ended the episode. (An earlier LB took "still being asked to act" as evidence
/// against its arrival: harness feedback no robot has.)
#[test]
fn a_decoy_goal_keeps_the_lb_there_since_nothing_tells_it_otherwise() {
    let (states, table) = world_table(&unit_frame());
    let graph = Arc::new(from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap());
    let mut env = TableEnv::new(states.clone(), table.clone());
    let find = |c: i64, r: i64, k: u32| states.iter().position(|s| s.cell == Cell { col: c, row: r } && s.heading == k).unwrap();
    // Start bottom-left, true goal top-right, the goal image's best match bottom-right.
    let (start, goal, decoy) = (find(1, 1, 0), find(7, 4, 1), find(7, 1, 0));
    let table_px: Vec<(RgbImage, Pose)> = env.images.iter().cloned().zip(states.iter().map(|s| s.pose)).collect();
    let src = || DecoyGoal { table: table_px.clone(), goal, decoy };
    for cfg in [LbConfig::printed(), LbConfig::markov()] {
        let mut lb = LbAgent::new(graph.clone(), src(), LbConfig { seed: 1, ..cfg });
        assert_eq!(run_to(&mut env, &mut lb, start, goal, 120), None, "nothing may send the agent on to the true goal");
        assert_eq!(lb.goal_state(), Some(decoy as u32));
        assert_eq!(env.states[env.at].cell, states[decoy].cell, "it stays at the decoy it believes is the goal");
        assert!(lb.declares_arrival());
    }
}

/// A localizer that says the same pose, whatever it is shown: the trap in which one wrong,
/// repeatable localization holds the printed LB.
struct Constant(Pose);

impl PoseSource for Constant {
    fn localize(&self, _image: &RgbImage) -> anyhow::Result<Pose> {
        Ok(self.0)
    }
}

/// The printed LB in a hand-made loop: it believes it is one turn from the goal, so it turns,
/// re-localizes (the same wrong answer) and turns again; after four turns it sees its first view
/// again, and the loop rule fires (a revisit within the episode's last `loop_window` steps).
#[test]
fn the_printed_lb_detects_the_loop_of_a_wrong_repeatable_localization() {
    let (states, table) = world_table(&unit_frame());
    let graph = Arc::new(from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap());
    let mut env = TableEnv::new(states.clone(), table.clone());
    let find = |c: i64, r: i64, k: u32| states.iter().position(|s| s.cell == Cell { col: c, row: r } && s.heading == k).unwrap();
    // Truly at (1, 1); the localizer always says (7, 4) facing east; the goal is (7, 4) north.
    let (start, goal, believed) = (find(1, 1, 0), find(7, 4, 1), find(7, 4, 0));
    let run = |cfg: LbConfig, env: &mut TableEnv| {
        let mut lb = LbAgent::new(graph.clone(), Constant(states[believed].pose), cfg);
        assert_eq!(run_to(env, &mut lb, start, goal, 13), None);
        lb.replans().iter().map(|e| (e.step, e.reason)).collect::<Vec<_>>()
    };
    let events = run(LbConfig::printed(), &mut env);
    use ReplanReason::*;
    // Initial, then a re-plan after every turn (the one-action plan ran out); from the fourth
    // turn on, every view is a revisit.
    let want: Vec<(usize, ReplanReason)> = (0..13).map(|s| (s, match s { 0 => Initial, 1..=3 => Periodic, _ => Loop })).collect();
    assert_eq!(events, want);
    // The rule is what finds it: without loop detection the same walk has no loop re-plan.
    let no_loops = LbConfig { replan: vloc::plan::ReplanConfig { loops: false, ..Default::default() }, ..LbConfig::printed() };
    assert!(run(no_loops, &mut env).iter().all(|e| e.1 != Loop));
}

#[test]
fn the_lb_removes_map_edges_the_world_blocks() {
    let (states, table) = world_table(&unit_frame());
    // The agent's map: the world as drawn. The world itself: cell (3, 1) cannot be entered
    // from the west (a ledge the map shows as floor).
    let graph = Arc::new(from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap());
    let find = |c: i64, r: i64, k: u32| states.iter().position(|s| s.cell == Cell { col: c, row: r } && s.heading == k).unwrap();
    let ledge_from = find(2, 1, 0);
    let mut world = table.clone();
    world[ledge_from][Action::Forward.index()] = -1;
    let world_graph = from_transitions(&states, &world, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap();
    let (start, goal) = (find(1, 1, 0), find(3, 1, 0));
    let map_len = shortest_path(&graph, start as u32, goal as u32).unwrap().actions.len();
    let world_len = shortest_path(&world_graph, start as u32, goal as u32).unwrap().actions.len();
    assert!(world_len > map_len + 2, "the ledge must force a detour ({map_len} vs {world_len})");
    let mut env = TableEnv::new(states.clone(), world);
    let exact = || NoisyLookup {
        table: env.images.iter().cloned().zip(states.iter().map(|s| s.pose)).collect(),
        sigma_m: 0.0,
        aliased: no_alias,
        rng: Mutex::new(ChaCha8Rng::seed_from_u64(5)),
    };
    let mut lb = LbAgent::new(graph.clone(), exact(), LbConfig { seed: 1, ..LbConfig::markov() });
    let steps = run_to(&mut env, &mut lb, start, goal, 100).expect("the learning LB reaches the goal");
    assert!(lb.learned_blocked().contains(&(ledge_from as u32, Action::Forward)), "{:?}", lb.learned_blocked());
    // One bump, then the detour. The bump also makes the goal's own dead end (its forward is a
    // wall) likelier, and localizations one cell apart weigh little against it (sigma 2 m), so
    // the belief needs a few re-plans at the ledge before it lets go: measured 32 steps here.
    assert!(steps <= world_len + 30, "{steps} steps vs the detour's {world_len}: {:?}", lb.replan_log());
    // A new episode starts from the map as given.
    run_to(&mut env, &mut lb, goal, start, 100);
    assert!(!lb.learned_blocked().contains(&(ledge_from as u32, Action::Forward)));
}

/// A pose source used through a reference, so that one source (and its noise stream) outlives
/// the agents built on it.
struct ByRef<'a>(&'a NoisyLookup);

impl PoseSource for ByRef<'_> {
    fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
        self.0.localize(image)
    }
}

/// What a service does between the steps of an episode kept outside the process: the agent's
/// state is taken after every action, written as JSON, read back and a new agent built from it.
/// That chain of agents takes exactly the actions of one agent kept alive, through aliasing
/// (Markov belief, goal hypotheses), blocked moves (learned edges) and escape moves (random
/// draws), over several episodes.
#[test]
fn an_agent_rebuilt_from_its_state_at_every_step_acts_as_the_one_kept_alive() {
    let (states, table) = world_table(&unit_frame());
    let graph = Arc::new(from_transitions(&states, &table, 4, &Action::ALL, ActionCosts::for_cell(1.0), Some(unit_frame()), "world").unwrap());
    let mut env = TableEnv::new(states.clone(), table.clone());
    let lookup = |seed| NoisyLookup {
        table: env.images.iter().cloned().zip(states.iter().map(|s| s.pose)).collect(),
        sigma_m: 0.45,
        aliased: alias_every_3rd,
        rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
    };
    let (a, b) = (lookup(5), lookup(5));
    let cfg = || LbConfig { seed: 7, ..LbConfig::markov() };
    let mut alive = LbAgent::new(graph.clone(), ByRef(&a), cfg());
    let mut rebuilt = LbAgent::new(graph.clone(), ByRef(&b), cfg());
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut actions, mut blocked_moves, mut learned) = (0, 0, 0);
    for _ in 0..6 {
        let (start, goal) = (rng.random_range(0..states.len()), rng.random_range(0..states.len()));
        let goal_img = env.images[goal].clone();
        alive.reset(&Goal { image: &goal_img, state_pose: None }).unwrap();
        rebuilt.reset(&Goal { image: &goal_img, state_pose: None }).unwrap();
        let mut step = env.reset(env.states[start].pose).unwrap();
        let mut moved = true;
        for _ in 0..80 {
            let want = alive.act(&Percept { image: &step.observation, moved }).unwrap();
            let got = rebuilt.act(&Percept { image: &step.observation, moved }).unwrap();
            assert_eq!(got, want, "action {actions}");
            let json = serde_json::to_string(&rebuilt.state()).unwrap();
            let st: vloc::agents::LbState = serde_json::from_str(&json).unwrap();
            assert_eq!(st, alive.state(), "the state reads back as it was written");
            rebuilt = LbAgent::restore(graph.clone(), ByRef(&b), cfg(), st).unwrap();
            actions += 1;
            step = env.step(want).unwrap();
            moved = !step.blocked;
            blocked_moves += step.blocked as usize;
        }
        learned += alive.learned_blocked().len();
    }
    assert!(blocked_moves > 0 && learned > 0, "the episodes must exercise blocked moves ({blocked_moves}) and learned edges ({learned})");
    // A state that does not fit the graph is refused with the field named.
    let mut st = alive.state();
    st.goal = Some(10_000);
    let e = LbAgent::restore(graph.clone(), ByRef(&b), cfg(), st).err().expect("an out-of-graph goal is refused");
    assert!(e.to_string().contains("goal = 10000"), "{e}");
}
