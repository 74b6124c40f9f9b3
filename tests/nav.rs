//! Navigation on a real Freedoom export: the graphs built from the export (transition table and
//! offline-only), and the closed loop of the LB agent with the real localizer in `GridEnv`.
//!
//! Needs `.venv` (the export) and the EfficientNet-Lite0 weights (`./setup.sh`).

use crate::fixtures::{have_venv, have_weights, nav_export, shared};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashSet;
use std::sync::Arc;
use vloc::agents::{Agent, Goal, Hypothesis, LbAgent, LbConfig, OracleAgent, Percept, PoseSource, PrivilegedAgent};
use vloc::dataset::export::ExportDir;
use vloc::env::{Env, GridEnv};
use vloc::geometry::Action;
use vloc::index::{build_from_set, BuildOptions};
use vloc::localize::Localizer;
use vloc::map::{from_export, from_export_offline, NavGraph};
use vloc::plan::shortest_path;


#[test]
fn export_graph_follows_the_transition_table() {
    if !have_venv() {
        return;
    }
    let e = ExportDir::open(shared()).unwrap();
    for (actions, name) in [(&Action::ALL[..], "all"), (&Action::IGNET[..], "ignet")] {
        let g = from_export(&e, actions).unwrap();
        assert_eq!(g.state_count(), e.states.len(), "{name}");
        let mut edges = 0;
        for (s, st) in e.states.iter().enumerate() {
            let ns = g.state(s as u32);
            assert_eq!((ns.cell, ns.heading), (st.cell, st.heading), "state ids are the export's");
            for a in Action::ALL {
                let want = if actions.contains(&a) { e.next(s, a) } else { None };
                assert_eq!(g.next_state(s as u32, a).map(|t| t as usize), want, "{name}: state {s} {a}");
                edges += usize::from(want.is_some());
            }
        }
        assert_eq!(g.edge_count(), edges, "{name}");
        // Snapping a state's own pose gives the state back (the frame is meta.grid).
        for st in e.states.iter().step_by(7) {
            assert_eq!(g.snap(&st.pose).unwrap() as usize, st.id);
        }
    }
}

#[test]
fn offline_graph_holds_only_observed_moves() {
    if !have_venv() {
        return;
    }
    let e = ExportDir::open(shared()).unwrap();
    let g = from_export_offline(&e).unwrap();
    let full = from_export(&e, &Action::IGNET).unwrap();
    let tr = e.trajectories().unwrap();
    let pos = e.positions_set().unwrap();
    // Nodes: every heading of every observed cell, nothing else.
    let frame = e.meta.frame();
    let mut cells: HashSet<_> = tr.iter().flat_map(|t| t.steps.iter().map(|s| e.states[s.state].cell)).collect();
    cells.extend(pos.entries.iter().map(|p| frame.world_to_cell(p.pose.x, p.pose.y)));
    assert_eq!(g.state_count(), cells.len() * 4);
    assert!(g.state_count() < e.states.len(), "4 trajectories and 10 positions do not cover 60 cells");
    // Every observed expert move is an edge of the offline graph.
    let id = |s: usize| g.find(e.states[s].cell, e.states[s].heading).unwrap();
    let mut observed = HashSet::new();
    for t in &tr {
        for w in t.steps.windows(2) {
            let a = w[0].action.unwrap();
            assert_eq!(g.next_state(id(w[0].state), a), Some(id(w[1].state)));
            if a == Action::Forward {
                observed.insert(id(w[0].state));
            }
        }
    }
    // Every forward edge of the offline graph was observed, and is a move of the export's table.
    let g2e = |s: u32| e.state_at(g.state(s).cell, g.state(s).heading).unwrap();
    let mut forward = 0;
    for s in 0..g.state_count() as u32 {
        assert!(g.next_state(s, Action::Backward).is_none(), "no backward in the offline data");
        if let Some(t) = g.next_state(s, Action::Forward) {
            forward += 1;
            assert!(observed.contains(&s), "state {s}: forward edge not observed");
            assert_eq!(full.next_state(g2e(s) as u32, Action::Forward), Some(g2e(t) as u32));
        }
        assert!(g.next_state(s, Action::TurnLeft).is_some() && g.next_state(s, Action::TurnRight).is_some());
    }
    assert_eq!(forward, observed.len());
}

/// One episode in `GridEnv`; returns (reached the goal cell, steps). The goal is given as its
/// state (Rosano et al.'s protocol: target states); a robot agent gets percepts only.
fn episode(env: &mut GridEnv, agent: &mut dyn Agent, start: usize, goal: usize, max_steps: usize) -> (bool, usize) {
    let goal_cell = env.export().states[goal].cell;
    let goal_img = env.reset_state(goal).unwrap().observation;
    let goal_pose = env.export().states[goal].pose;
    agent.reset(&Goal { image: &goal_img, state_pose: Some(goal_pose) }).unwrap();
    let mut step = env.reset_state(start).unwrap();
    let mut moved = true;
    for t in 0..max_steps {
        if env.export().states[env.state()].cell == goal_cell {
            return (true, t);
        }
        let a = agent.act(&Percept { image: &step.observation, moved }).unwrap();
        step = env.step(a).unwrap();
        moved = !step.blocked;
    }
    (env.export().states[env.state()].cell == goal_cell, max_steps)
}

/// The oracle's episode: it reads the true pose.
fn oracle_episode(env: &mut GridEnv, oracle: &mut OracleAgent, start: usize, goal: usize, max_steps: usize) -> (bool, usize) {
    let goal_cell = env.export().states[goal].cell;
    oracle.reset(env.export().states[goal].pose).unwrap();
    let mut step = env.reset_state(start).unwrap();
    for t in 0..max_steps {
        if env.export().states[env.state()].cell == goal_cell {
            return (true, t);
        }
        let a = oracle.act(step.pose).unwrap();
        step = env.step(a).unwrap();
    }
    (env.export().states[env.state()].cell == goal_cell, max_steps)
}

#[test]
fn closed_loop_lb_agent_with_the_real_localizer_reaches_its_goals() {
    if !have_venv() || !have_weights() {
        return;
    }
    let mut env = GridEnv::open(nav_export()).unwrap();
    let e = env.export().clone();
    let graph: Arc<NavGraph> = Arc::new(from_export(&e, &Action::IGNET).unwrap());
    // The real localizer: EfficientNet-Lite0 (ImageNet weights) over the export's loc/ walk
    // images (off-grid poses); the queries are GridEnv's grid-state renders.
    let extractor = vloc::features::load("efficientnet-lite0", None).unwrap();
    let index = build_from_set(&e.loc_set().unwrap(), extractor.as_ref(), &BuildOptions { progress: false, ..Default::default() }).unwrap();
    let loc = Memo { inner: Localizer::new(index, extractor).unwrap(), cache: Default::default() };
    let mut lb = LbAgent::new(graph.clone(), &loc, LbConfig { actions: Action::IGNET.to_vec(), seed: 3, ..LbConfig::markov() });
    let mut printed = LbAgent::new(graph.clone(), &loc, LbConfig { actions: Action::IGNET.to_vec(), seed: 3, ..LbConfig::printed() });
    let mut printed_reached = 0;
    let mut oracle = OracleAgent::new(graph.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (episodes, mut reached, mut lb_steps, mut or_steps) = (EPISODES, 0, 0, 0);
    for _ in 0..episodes {
        let (start, goal, optimal) = loop {
            let (a, b) = (rng.random_range(0..e.states.len()), rng.random_range(0..e.states.len()));
            if e.states[a].cell == e.states[b].cell {
                continue;
            }
            if let Ok(p) = shortest_path(&graph, a as u32, b as u32) {
                break (a, b, p.actions.len());
            }
        };
        let (ok, steps) = episode(&mut env, &mut lb, start, goal, MAX_STEPS);
        eprintln!("LB {start} -> {goal}: reached {ok} in {steps} steps (optimal {optimal}), {} re-plans", lb.replans().len());
        reached += usize::from(ok);
        lb_steps += steps;
        let (ok, steps) = episode(&mut env, &mut printed, start, goal, MAX_STEPS);
        eprintln!("printed LB {start} -> {goal}: reached {ok} in {steps} steps");
        printed_reached += usize::from(ok);
        let (ok, steps) = oracle_episode(&mut env, &mut oracle, start, goal, MAX_STEPS);
        assert!(ok, "the oracle must reach {goal} from {start}");
        assert!(steps <= optimal, "the oracle reaches the goal cell no later than the goal state");
        or_steps += steps;
    }
    let rate = reached as f64 / episodes as f64;
    eprintln!("closed loop on the export: LB (Markov belief) reached {reached}/{episodes} ({rate:.2}), {lb_steps} steps; printed LB {printed_reached}/{episodes}; oracle {or_steps} steps");
    assert!(rate >= MIN_LB_SUCCESS, "LB success rate {rate:.2} < {MIN_LB_SUCCESS}");
}

/// The localizer with a memo: GridEnv shows one image per state, so a revisit (or the second
/// agent on the same episodes) costs no forward pass. Same answers as the localizer.
struct Memo {
    inner: Localizer,
    cache: std::sync::Mutex<std::collections::HashMap<u64, Vec<Hypothesis>>>,
}

impl PoseSource for Memo {
    fn localize(&self, image: &image::RgbImage) -> anyhow::Result<vloc::geometry::Pose> {
        Ok(self.hypotheses(image)?[0].pose)
    }
    fn hypotheses(&self, image: &image::RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
        let key = vloc::agents::image_fingerprint(image);
        if let Some(h) = self.cache.lock().unwrap().get(&key) {
            return Ok(h.clone());
        }
        let h = self.inner.hypotheses(image)?;
        self.cache.lock().unwrap().insert(key, h.clone());
        Ok(h)
    }
}

/// Seeded start/goal pairs of the closed loop.
const EPISODES: usize = 10;
/// Step budget of an episode (optimal paths here are 5..16 actions).
const MAX_STEPS: usize = 100;
/// Measured (goal given as its state, Rosano et al.'s protocol): the LB with its Markov belief
/// 1.00 (10/10, 172 steps against the oracle's 86); the LB as printed (nearest neighbour at
/// each re-plan) 0.50: its failures run out of steps in cycles of wrong re-localizations (the
/// median localization error on MAP01 is 2.0..3.7 m, docs/localization.md). Asserted with a
/// margin of one episode.
const MIN_LB_SUCCESS: f64 = 0.9;
