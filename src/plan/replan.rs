//! The re-planning policy of the localization baseline (Rosano et al., sec. 4.3): "repeat
//! localization and computation of the minimum path every 5 steps, when an invalid action is
//! performed or when a loop in the followed path is detected".
//!
//! The policy sees, at every decision, a fingerprint of the current observation (for LB a hash
//! of the image: in a pre-rendered grid one state always gives the same image, so a repeated
//! fingerprint is a revisited state, found without localizing) and the previous action with its
//! outcome. A loop is either a fingerprint seen again since the last re-plan or an oscillating
//! action cycle (turn left/turn right or forward/backward alternating), which also catches
//! loops when renders of one state differ (animated textures in the live game).

use crate::geometry::Action;
use serde::Serialize;
use std::collections::VecDeque;

/// Why a re-plan happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ReplanReason {
    /// The first plan of an episode.
    Initial,
    /// N steps since the last re-plan (or the plan ran out before that).
    Periodic,
    /// The previous action was blocked.
    Invalid,
    /// A state revisit or an oscillating action cycle.
    Loop,
}

impl ReplanReason {
    pub fn as_str(&self) -> &'static str {
        match self {
            ReplanReason::Initial => "initial",
            ReplanReason::Periodic => "periodic",
            ReplanReason::Invalid => "invalid",
            ReplanReason::Loop => "loop",
        }
    }
}

impl std::fmt::Display for ReplanReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplanConfig {
    /// Re-plan every `every` steps (the paper: 5).
    pub every: usize,
    /// Detect loops (revisits and oscillations).
    pub loops: bool,
    /// Length of the alternating action run that counts as an oscillation (>= 2; 4 = two
    /// back-and-forth periods, e.g. left, right, left, right).
    pub oscillation_len: usize,
}

impl Default for ReplanConfig {
    fn default() -> Self {
        ReplanConfig { every: 5, loops: true, oscillation_len: 4 }
    }
}

/// One re-plan: the number of actions executed before it, and why.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReplanEvent {
    pub step: usize,
    pub reason: ReplanReason,
}

/// The re-planning trigger state of one episode.
#[derive(Debug, Clone)]
pub struct Replanner {
    cfg: ReplanConfig,
    started: bool,
    /// Actions executed in the episode.
    step: usize,
    steps_since: usize,
    keys_since: Vec<u64>,
    recent: VecDeque<Action>,
    events: Vec<ReplanEvent>,
}

fn inverse(a: Action) -> Action {
    match a {
        Action::Forward => Action::Backward,
        Action::Backward => Action::Forward,
        Action::TurnLeft => Action::TurnRight,
        Action::TurnRight => Action::TurnLeft,
    }
}

impl Replanner {
    pub fn new(cfg: ReplanConfig) -> Self {
        assert!(cfg.every >= 1, "re-plan period must be >= 1");
        Replanner { cfg, started: false, step: 0, steps_since: 0, keys_since: Vec::new(), recent: VecDeque::new(), events: Vec::new() }
    }

    pub fn config(&self) -> &ReplanConfig {
        &self.cfg
    }

    /// Start a new episode: the next `check` returns `Initial`.
    pub fn reset(&mut self) {
        *self = Replanner::new(self.cfg);
    }

    /// The re-plans of this episode so far.
    pub fn events(&self) -> &[ReplanEvent] {
        &self.events
    }

    /// Call once per decision, before choosing the action. `key` fingerprints the current
    /// observation; `last` is the previously executed action and whether it succeeded (`None`
    /// at the episode start); `plan_exhausted` says the current plan has no actions left.
    /// Returns the reason to re-plan now (and then assumes the caller does), or `None`.
    /// Priority when several hold: invalid, loop, periodic.
    pub fn check(&mut self, key: u64, last: Option<(Action, bool)>, plan_exhausted: bool) -> Option<ReplanReason> {
        if let Some((a, ok)) = last {
            self.step += 1;
            self.steps_since += 1;
            if ok {
                self.recent.push_back(a);
                while self.recent.len() > self.cfg.oscillation_len.max(2) {
                    self.recent.pop_front();
                }
            }
        }
        let reason = if !self.started {
            self.started = true;
            Some(ReplanReason::Initial)
        } else if matches!(last, Some((_, false))) {
            Some(ReplanReason::Invalid)
        } else if self.cfg.loops && (self.keys_since.contains(&key) || self.oscillating()) {
            Some(ReplanReason::Loop)
        } else if self.steps_since >= self.cfg.every || plan_exhausted {
            Some(ReplanReason::Periodic)
        } else {
            None
        };
        if let Some(r) = reason {
            self.steps_since = 0;
            self.keys_since.clear();
            if r == ReplanReason::Loop {
                // The cycle is dealt with; do not fire again on the same actions.
                self.recent.clear();
            }
            self.events.push(ReplanEvent { step: self.step, reason: r });
        }
        self.keys_since.push(key);
        reason
    }

    fn oscillating(&self) -> bool {
        let n = self.cfg.oscillation_len.max(2);
        self.recent.len() >= n && self.recent.iter().zip(self.recent.iter().skip(1)).all(|(&a, &b)| b == inverse(a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Action::*;

    /// Run a script of (observation key, previous action, ok) and return the reasons.
    fn run(cfg: ReplanConfig, script: &[(u64, Option<(Action, bool)>)]) -> Vec<Option<ReplanReason>> {
        let mut r = Replanner::new(cfg);
        script.iter().map(|&(k, last)| r.check(k, last, false)).collect()
    }

    #[test]
    fn periodic_every_n() {
        let mut script = vec![(0, None)];
        script.extend((1..=11).map(|k| (k, Some((Forward, true)))));
        let got = run(ReplanConfig::default(), &script);
        let fired: Vec<usize> = got.iter().enumerate().filter(|(_, r)| r.is_some()).map(|(i, _)| i).collect();
        assert_eq!(fired, vec![0, 5, 10]);
        assert_eq!(got[0], Some(ReplanReason::Initial));
        assert_eq!(got[5], Some(ReplanReason::Periodic));
    }

    #[test]
    fn invalid_resets_the_period() {
        let script = [(0, None), (1, Some((Forward, true))), (1, Some((Forward, false))), (2, Some((Forward, true))), (3, Some((Forward, true))), (4, Some((Forward, true))), (5, Some((Forward, true))), (6, Some((Forward, true)))];
        let got = run(ReplanConfig::default(), &script);
        // The blocked forward leaves the observation unchanged: invalid wins over the revisit.
        assert_eq!(got[2], Some(ReplanReason::Invalid));
        assert!(got[3..7].iter().all(|r| r.is_none()));
        assert_eq!(got[7], Some(ReplanReason::Periodic)); // 5 steps after the invalid re-plan
    }
}
