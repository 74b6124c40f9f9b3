//! Markov localization on the navigation graph (Fox, Burgard and Thrun, 1999): a histogram
//! belief over graph states, moved by each executed action and its outcome (moved or
//! blocked), and weighed at each re-plan by the localizer's ranked hypotheses.
//!
//! Why: image retrieval is wrong in a repeatable way (the same view always retrieves the same
//! wrong place), so an agent that trusts each nearest neighbour alone can be sent round the
//! same loop for ever. The graph's motion model is nearly exact (a forward either moves one
//! cell or is blocked), so a few observations along a path single out the true state even
//! when most of them are wrong; a blocked move alone rules out every state where it is free.

use super::Hypothesis;
use crate::map::{NavGraph, StateId};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkovParams {
    /// Position spread (metres, standard deviation) of one localization hypothesis.
    pub sigma_m: f64,
    /// Von Mises concentration of a hypothesis' heading (1 = broad: retrieval yaw errors are
    /// large; 0 ignores the heading).
    pub heading_kappa: f64,
    /// Likelihood floor relative to a perfect match: the localizer can be wholly wrong.
    pub floor: f64,
    /// Probability that the outcome contradicts the graph (a free move blocked, a forbidden
    /// move taken): the graph may come from a static map or sparse offline data.
    pub mismatch: f64,
    /// Mass spread uniformly over all states at each step (model error, kidnapping).
    pub mix: f64,
}

impl Default for MarkovParams {
    fn default() -> Self {
        MarkovParams { sigma_m: 2.0, heading_kappa: 1.0, floor: 0.02, mismatch: 0.05, mix: 1e-4 }
    }
}

/// A probability per graph state.
#[derive(Debug, Clone)]
pub struct MarkovBelief {
    p: Vec<f64>,
    scratch: Vec<f64>,
    params: MarkovParams,
}

impl MarkovBelief {
    /// Uniform over the states of `graph` (no information yet).
    pub fn uniform(graph: &NavGraph, params: MarkovParams) -> Self {
        let n = graph.state_count().max(1);
        MarkovBelief { p: vec![1.0 / n as f64; graph.state_count()], scratch: vec![0.0; graph.state_count()], params }
    }

    pub fn probabilities(&self) -> &[f64] {
        &self.p
    }

    /// A belief with these probabilities over the states of `graph` (one saved with
    /// [`probabilities`](Self::probabilities)); `None` when the count does not match the graph.
    pub fn from_probabilities(graph: &NavGraph, params: MarkovParams, p: Vec<f64>) -> Option<Self> {
        (p.len() == graph.state_count()).then(|| MarkovBelief { scratch: vec![0.0; p.len()], p, params })
    }

    /// Motion update: `action` was executed and `moved` says whether it changed the view.
    pub fn predict(&mut self, graph: &NavGraph, action: crate::geometry::Action, moved: bool) {
        let m = self.params.mismatch;
        self.scratch.iter_mut().for_each(|v| *v = 0.0);
        for (s, &ps) in self.p.iter().enumerate() {
            if ps == 0.0 {
                continue;
            }
            match (graph.next_state(s as StateId, action), moved) {
                (Some(n), true) => self.scratch[n as usize] += ps,
                (None, false) => self.scratch[s] += ps,
                // The outcome contradicts the graph here: unlikely, and where it went is unknown.
                (Some(_), false) | (None, true) => self.scratch[s] += ps * m,
            }
        }
        std::mem::swap(&mut self.p, &mut self.scratch);
        self.normalize();
    }

    /// Measurement update with ranked, weighted pose hypotheses.
    pub fn observe(&mut self, graph: &NavGraph, hyps: &[Hypothesis]) {
        let wsum: f64 = hyps.iter().map(|h| h.weight.max(0.0)).sum();
        if hyps.is_empty() || !(wsum > 0.0) {
            return;
        }
        let inv2s2 = 1.0 / (2.0 * self.params.sigma_m * self.params.sigma_m);
        let k = self.params.heading_kappa;
        // Positions farther than 4 sigma contribute nothing measurable: skip the exp.
        let cut2 = 16.0 * self.params.sigma_m * self.params.sigma_m;
        for (s, ps) in self.p.iter_mut().enumerate() {
            let st = graph.state(s as StateId).pose;
            let mut l = 0.0;
            for h in hyps {
                let (dx, dy) = (st.x - h.pose.x, st.y - h.pose.y);
                let d2 = dx * dx + dy * dy;
                if d2 > cut2 {
                    continue;
                }
                let dyaw = crate::geometry::angle_diff(st.yaw, h.pose.yaw);
                l += h.weight.max(0.0) / wsum * (-d2 * inv2s2 + k * (dyaw.cos() - 1.0)).exp();
            }
            *ps *= self.params.floor + l;
        }
        self.normalize();
    }

    fn normalize(&mut self) {
        let n = self.p.len() as f64;
        let sum: f64 = self.p.iter().sum();
        let mix = self.params.mix;
        if !(sum > 0.0) || !sum.is_finite() {
            self.p.iter_mut().for_each(|v| *v = 1.0 / n);
            return;
        }
        self.p.iter_mut().for_each(|v| *v = (1.0 - mix) * *v / sum + mix / n);
    }

    pub fn params(&self) -> &MarkovParams {
        &self.params
    }

    /// Negative evidence about one state: its probability is multiplied by `factor` (in
    /// [0, 1]), then the whole is normalised.
    pub fn scale_state(&mut self, s: StateId, factor: f64) {
        if let Some(p) = self.p.get_mut(s as usize) {
            *p *= factor.clamp(0.0, 1.0);
        }
        self.normalize();
    }

    /// The most probable state and its probability.
    pub fn best(&self) -> (StateId, f64) {
        let (i, &p) = self.p.iter().enumerate().fold((0, &f64::MIN), |a, b| if *b.1 > *a.1 { b } else { a });
        (i as StateId, p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Action, Cell, GridFrame, Pose};
    use crate::map::NavGraphBuilder;

    /// A corridor of `n` cells facing east (heading 0): forward moves one cell, the last
    /// cell's forward is blocked.
    fn corridor(n: i64) -> NavGraph {
        let f = GridFrame::new(0.0, 0.0, 1.0);
        let mut b = NavGraphBuilder::new(4, 1.0);
        for c in 0..n {
            b.grid_state(&f, Cell { col: c, row: 0 }, 0);
        }
        for c in 0..n - 1 {
            b.edge(c as u32, c as u32 + 1, Action::Forward, 1.0);
        }
        b.finish(None, Some(f))
    }

    fn exact() -> MarkovParams {
        MarkovParams { mix: 0.0, ..MarkovParams::default() }
    }

    #[test]
    fn a_blocked_move_singles_out_the_dead_end() {
        let g = corridor(6);
        let mut b = MarkovBelief::uniform(&g, exact());
        b.predict(&g, Action::Forward, false);
        let p = b.probabilities();
        // Free everywhere but at the end: the end holds 1 / (1 + 5 * mismatch).
        let want = 1.0 / (1.0 + 5.0 * 0.05);
        assert!((p[5] - want).abs() < 1e-12, "{p:?}");
        assert_eq!(b.best().0, 5);
        assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn moves_shift_the_belief_along_the_graph() {
        let g = corridor(14);
        let mut b = MarkovBelief::uniform(&g, exact());
        for _ in 0..2 {
            b.observe(&g, &[Hypothesis { pose: Pose::new(0.5, 0.5, 0.0, 0.0), weight: 1.0 }]);
        }
        assert_eq!(b.best().0, 0);
        for k in 1..=3 {
            b.predict(&g, Action::Forward, true);
            assert_eq!(b.best().0, k);
        }
        // A wrong observation far from the dead-reckoned state does not win at once: the
        // belief is the product of all evidence, not the latest estimate.
        b.observe(&g, &[Hypothesis { pose: Pose::new(13.5, 0.5, 0.0, 0.0), weight: 1.0 }]);
        assert_eq!(b.best().0, 3);
        // More agreeing far observations do move it: evidence accumulates.
        for _ in 0..3 {
            b.observe(&g, &[Hypothesis { pose: Pose::new(13.5, 0.5, 0.0, 0.0), weight: 1.0 }]);
        }
        assert_eq!(b.best().0, 13);
    }

    #[test]
    fn observation_likelihood_matches_the_formula() {
        let g = corridor(3);
        let prm = exact();
        let mut b = MarkovBelief::uniform(&g, prm);
        // One hypothesis at cell 1 facing north (90 deg off every state's heading).
        let h = Hypothesis { pose: Pose::new(1.5, 0.5, 0.0, std::f64::consts::FRAC_PI_2), weight: 2.0 };
        b.observe(&g, &[h]);
        let l = |d: f64| prm.floor + (-d * d / (2.0 * prm.sigma_m * prm.sigma_m) - prm.heading_kappa).exp();
        let (l0, l1, l2) = (l(1.0), l(0.0), l(1.0));
        let z = l0 + l1 + l2;
        let p = b.probabilities();
        for (got, want) in p.iter().zip([l0 / z, l1 / z, l2 / z]) {
            assert!((got - want).abs() < 1e-12, "{p:?}");
        }
        // No hypotheses, or weightless ones, leave the belief as it was.
        let before = p.to_vec();
        b.observe(&g, &[]);
        b.observe(&g, &[Hypothesis { pose: Pose::new(0.5, 0.5, 0.0, 0.0), weight: 0.0 }]);
        assert_eq!(b.probabilities(), &before[..]);
    }

    #[test]
    fn scaling_a_state_is_bayes_with_that_likelihood() {
        let g = corridor(4);
        let mut b = MarkovBelief::uniform(&g, exact());
        b.scale_state(1, 0.2);
        let z = 3.0 + 0.2;
        let p = b.probabilities();
        assert!((p[1] - 0.2 / z).abs() < 1e-12 && (p[0] - 1.0 / z).abs() < 1e-12, "{p:?}");
    }

    #[test]
    fn mixing_keeps_every_state_possible() {
        let g = corridor(4);
        let mut b = MarkovBelief::uniform(&g, MarkovParams::default());
        for _ in 0..50 {
            b.observe(&g, &[Hypothesis { pose: Pose::new(0.5, 0.5, 0.0, 0.0), weight: 1.0 }]);
        }
        assert!(b.probabilities().iter().all(|&v| v > 0.0 && v.is_finite()));
    }
}
