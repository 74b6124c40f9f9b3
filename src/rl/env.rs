//! The training environment of the RL agents: the grid environment as a table of state ids
//! (Rosano et al. sec. 4.1: states, the four actions, a state-transition matrix), with features
//! by state id. No image is read here: one step is an array lookup, so millions of steps cost
//! milliseconds and the training time is the networks'.

use super::RlError;
use crate::dataset::export::ExportDir;
use crate::geometry::Action;
use std::collections::VecDeque;

/// Blocked transition in [`TableEnv::next`].
pub const BLOCKED: u32 = u32::MAX;

/// Rewards and episode end of Rosano et al. sec. 4.2.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardSpec {
    /// Reward on reaching the target state (20).
    pub target: f32,
    /// Reward of every other step, moved or blocked (-0.1).
    pub step: f32,
    /// An episode fails after this many steps (5000).
    pub max_steps: u32,
}

impl RewardSpec {
    pub const PAPER: RewardSpec = RewardSpec { target: 20.0, step: -0.1, max_steps: 5000 };
}

/// States `0..n` and, per state, the next state of each action in `Action::ALL` order
/// (forward, backward, turn left, turn right; `BLOCKED` = collision, the agent stays).
#[derive(Debug, Clone, PartialEq)]
pub struct TableEnv {
    pub next: Vec<[u32; 4]>,
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub state: u32,
    pub reward: f32,
    /// The target was reached (the episode ends, nothing to bootstrap).
    pub arrived: bool,
    pub blocked: bool,
}

impl TableEnv {
    /// The export's transitions table (state ids = the export's).
    pub fn from_export(e: &ExportDir) -> Self {
        let next = e.transitions.iter().map(|t| t.map(|v| if v < 0 { BLOCKED } else { v as u32 })).collect();
        TableEnv { next }
    }

    pub fn len(&self) -> usize {
        self.next.len()
    }

    pub fn is_empty(&self) -> bool {
        self.next.is_empty()
    }

    /// Check that every transition names a state of the table.
    pub fn validate(&self) -> Result<(), RlError> {
        let n = self.next.len() as u32;
        for (s, t) in self.next.iter().enumerate() {
            if let Some(a) = t.iter().position(|&v| v != BLOCKED && v >= n) {
                return Err(RlError::Data(format!("transition table: state {s} action {}: next state {} outside 0..{n}", Action::ALL[a].as_str(), t[a])));
            }
        }
        Ok(())
    }

    /// One step from `s` toward `target`.
    pub fn step(&self, s: u32, action: usize, target: u32, r: &RewardSpec) -> Transition {
        let t = self.next[s as usize][action];
        let (state, blocked) = if t == BLOCKED { (s, true) } else { (t, false) };
        let arrived = state == target;
        Transition { state, reward: if arrived { r.target } else { r.step }, arrived, blocked }
    }

    /// Steps of the shortest path from every state to `target` (`u32::MAX` = cannot reach it):
    /// a breadth-first search over the reversed table.
    pub fn steps_to(&self, target: u32) -> Vec<u32> {
        let n = self.next.len();
        let mut rev: Vec<Vec<u32>> = vec![Vec::new(); n];
        for (s, t) in self.next.iter().enumerate() {
            for &v in t {
                if v != BLOCKED && v as usize != s {
                    rev[v as usize].push(s as u32);
                }
            }
        }
        let mut d = vec![u32::MAX; n];
        let mut q = VecDeque::from([target]);
        d[target as usize] = 0;
        while let Some(u) = q.pop_front() {
            for &p in &rev[u as usize] {
                if d[p as usize] == u32::MAX {
                    d[p as usize] = d[u as usize] + 1;
                    q.push_back(p);
                }
            }
        }
        d
    }

    /// Steps of the shortest path from `s` to every state (`u32::MAX` = unreachable).
    pub fn steps_from(&self, s: u32) -> Vec<u32> {
        let mut d = vec![u32::MAX; self.next.len()];
        let mut q = VecDeque::from([s]);
        d[s as usize] = 0;
        while let Some(u) = q.pop_front() {
            for &v in &self.next[u as usize] {
                if v != BLOCKED && d[v as usize] == u32::MAX {
                    d[v as usize] = d[u as usize] + 1;
                    q.push_back(v);
                }
            }
        }
        d
    }

    /// The states that can reach `target`: the random starts of its training episodes (a start
    /// behind a one-way drop-off could never succeed and would only teach the value of failing).
    pub fn starts_for(&self, target: u32) -> Vec<u32> {
        self.steps_to(target).iter().enumerate().filter(|&(s, &d)| d != u32::MAX && s as u32 != target).map(|(s, _)| s as u32).collect()
    }

    /// A corridor of `cells` cells along x with four headings each (state = 4 * cell +
    /// heading; heading 0 faces +x, 1 +y, 2 -x, 3 -y): forward/backward move along the facing
    /// axis when it is +-x, turns rotate by 90 degrees. The tests' tiny environment.
    pub fn corridor(cells: usize) -> Self {
        let id = |c: usize, h: usize| (4 * c + h) as u32;
        let mut next = Vec::new();
        for c in 0..cells {
            for h in 0..4 {
                let ahead = match h {
                    0 if c + 1 < cells => id(c + 1, h),
                    2 if c > 0 => id(c - 1, h),
                    _ => BLOCKED,
                };
                let behind = match h {
                    0 if c > 0 => id(c - 1, h),
                    2 if c + 1 < cells => id(c + 1, h),
                    _ => BLOCKED,
                };
                next.push([ahead, behind, id(c, (h + 1) % 4), id(c, (h + 3) % 4)]);
            }
        }
        TableEnv { next }
    }
}

/// The trailing window of the last `k` visited states (Zhu et al.'s history of 4 frames),
/// filled with the start state at the beginning of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct History<const K: usize> {
    pub states: [u32; K],
}

impl<const K: usize> History<K> {
    pub fn start(s: u32) -> Self {
        History { states: [s; K] }
    }
    /// Oldest first, the current state last.
    pub fn push(&mut self, s: u32) {
        self.states.rotate_left(1);
        self.states[K - 1] = s;
    }
    pub fn current(&self) -> u32 {
        self.states[K - 1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corridor_steps_rewards_and_distances() {
        let e = TableEnv::corridor(5);
        e.validate().unwrap();
        let r = RewardSpec::PAPER;
        // Facing +x at cell 0: forward to cell 1, backward blocked (a collision costs a step).
        let t = e.step(0, 0, 19, &r);
        assert_eq!((t.state, t.blocked, t.arrived, t.reward), (4, false, false, -0.1));
        let t = e.step(0, 1, 19, &r);
        assert!(t.blocked && t.state == 0);
        assert_eq!(e.step(12, 0, 16, &r), Transition { state: 16, reward: 20.0, arrived: true, blocked: false });
        // From cell 0 heading 0 to cell 4 heading 0: four forwards.
        assert_eq!(e.steps_to(16)[0], 4);
        // Facing -x at cell 0 (state 2): backward four times, then two turns.
        assert_eq!(e.steps_to(16)[2], 6);
        assert_eq!(e.steps_to(18)[2], 4);
        // Facing +y (state 1): a turn, then four moves.
        assert_eq!(e.steps_to(16)[1], 5);
        assert_eq!(e.steps_from(0)[16], 4);
        assert_eq!(e.starts_for(16).len(), 19);
        let mut h = History::<4>::start(3);
        h.push(7);
        assert_eq!(h.states, [3, 3, 3, 7]);
        let bad = TableEnv { next: vec![[5, BLOCKED, 0, 0]] };
        assert!(bad.validate().unwrap_err().to_string().contains("state 0 action forward"));
    }
}
