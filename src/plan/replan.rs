//! The re-planning policy of the localization baseline (Rosano et al., sec. 4.3): "repeat
//! localization and computation of the minimum path every 5 steps, when an invalid action is
//! performed or when a loop in the followed path is detected".
//!
//! The policy sees, at every decision, a fingerprint of the current observation (for LB a hash
//! of the image: in a pre-rendered grid one state always gives the same image, so a repeated
//! fingerprint is a revisited state, found without localizing) and the previous action with its
//! outcome.
//!
//! **A loop** is detected when the current observation repeats one of the observations of the
//! episode's last `loop_window` steps (20 by default), whatever re-plans happened in between,
//! or when the executed actions oscillate (turn left/turn right or forward/backward
//! alternating), which also catches loops when renders of one state differ (animated textures
//! in the live game). Why 20 steps: the shortest cycles on a four-heading grid are four turns in
//! place and eight steps round one cell, and a window of four re-plan periods holds any cycle
//! round an obstacle a few cells wide; longer cycles are cut by the periodic re-plan. The window
//! is not cleared at a re-plan: a cycle spanning several re-plans (each re-plan sending the
//! agent back the same way) is exactly the loop the paper's rule is for.

use crate::geometry::Action;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Why a re-plan happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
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
    /// Steps of observation history a revisit is looked for in (see the module doc).
    pub loop_window: usize,
    /// Forget the history at every re-plan: only a revisit along the current plan's path is a
    /// loop. Our LB with a Markov belief uses it: its belief already integrates the whole
    /// history, and re-planning at every step of a repeated stretch would weigh the same views
    /// again as if they were new evidence. Off for the printed LB (the paper's rule).
    pub forget_at_replan: bool,
}

impl Default for ReplanConfig {
    fn default() -> Self {
        ReplanConfig { every: 5, loops: true, oscillation_len: 4, loop_window: 20, forget_at_replan: false }
    }
}

/// One re-plan: the number of actions executed before it, and why.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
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
    /// Fingerprints of the last `loop_window` observations, oldest first.
    recent_keys: VecDeque<u64>,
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

/// Everything a [`Replanner`] carries from one decision to the next but its configuration (an
/// episode's state kept outside the process between steps).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplannerState {
    pub started: bool,
    pub step: usize,
    pub steps_since: usize,
    pub recent_keys: Vec<u64>,
    pub recent: Vec<Action>,
    pub events: Vec<ReplanEvent>,
}

impl Replanner {
    /// The trigger state (see [`ReplannerState`]).
    pub fn state(&self) -> ReplannerState {
        ReplannerState {
            started: self.started,
            step: self.step,
            steps_since: self.steps_since,
            recent_keys: self.recent_keys.iter().copied().collect(),
            recent: self.recent.iter().copied().collect(),
            events: self.events.clone(),
        }
    }

    /// A replanner that goes on from `state` as the one that produced it would.
    pub fn restore(cfg: ReplanConfig, state: ReplannerState) -> Self {
        assert!(cfg.every >= 1, "re-plan period must be >= 1");
        Replanner {
            cfg,
            started: state.started,
            step: state.step,
            steps_since: state.steps_since,
            recent_keys: state.recent_keys.into(),
            recent: state.recent.into(),
            events: state.events,
        }
    }

    pub fn new(cfg: ReplanConfig) -> Self {
        assert!(cfg.every >= 1, "re-plan period must be >= 1");
        Replanner { cfg, started: false, step: 0, steps_since: 0, recent_keys: VecDeque::new(), recent: VecDeque::new(), events: Vec::new() }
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
        } else if self.cfg.loops && (self.recent_keys.contains(&key) || self.oscillating()) {
            Some(ReplanReason::Loop)
        } else if self.steps_since >= self.cfg.every || plan_exhausted {
            Some(ReplanReason::Periodic)
        } else {
            None
        };
        if let Some(r) = reason {
            self.steps_since = 0;
            if self.cfg.forget_at_replan {
                self.recent_keys.clear();
            }
            if r == ReplanReason::Loop {
                // The oscillation is dealt with; do not fire again on the same actions.
                self.recent.clear();
            }
            self.events.push(ReplanEvent { step: self.step, reason: r });
        }
        self.recent_keys.push_back(key);
        while self.recent_keys.len() > self.cfg.loop_window.max(1) {
            self.recent_keys.pop_front();
        }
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
    fn a_revisit_across_re_plans_is_a_loop_and_old_ones_are_forgotten() {
        // Observations 1..=7 then 2 again: seven steps later, past one periodic re-plan.
        let mut script = vec![(0, None)];
        script.extend((1..=7).map(|k| (k, Some((Forward, true)))));
        script.push((2, Some((Forward, true))));
        let got = run(ReplanConfig::default(), &script);
        assert_eq!(got[5], Some(ReplanReason::Periodic));
        assert_eq!(got[8], Some(ReplanReason::Loop), "{got:?}");
        // With a window of 3 steps the same revisit is too old to count.
        let got = run(ReplanConfig { loop_window: 3, ..ReplanConfig::default() }, &script);
        assert_ne!(got[8], Some(ReplanReason::Loop), "{got:?}");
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
