//! Navigation agents behind two traits that the evaluation and the server drive.
//!
//! - [`Agent`]: everything a robot could run. It is given the goal as the protocol states it
//!   ([`Goal`]: the goal image, and the goal state's pose only where the protocol gives a target
//!   state) and, at every step, a [`Percept`]: the camera image and whether its last action
//!   moved it (the bump it feels). Nothing else reaches it: no true pose, no success test, no
//!   sign of whether the episode goes on. The LB of Rosano et al. ([`LbAgent`] with
//!   [`LbConfig::printed`]), our LB with a Markov belief ([`LbConfig::markov`]), IG-Net and the
//!   random walker are `Agent`s.
//! - [`PrivilegedAgent`]: a reference that reads the ground truth (the oracle, OR). It is a
//!   separate trait on purpose: the type of what an `Agent` receives has no field for the true
//!   pose, so no robot agent can read it by accident.

pub mod baselines;
pub mod belief;
pub mod lb;

pub use baselines::{OracleAgent, RandomAgent};
pub use belief::{MarkovBelief, MarkovParams};
pub use lb::{BeliefMode, LbAgent, LbConfig, LbReplan, LbState, NoPathPolicy};

use crate::geometry::{Action, Pose};
use crate::plan::ReplanEvent;
use image::RgbImage;
use std::sync::Arc;

/// What a robot senses at a step: its camera image and whether its last action moved it
/// (`true` on the first step of an episode). By construction there is no pose here.
#[derive(Debug, Clone, Copy)]
pub struct Percept<'a> {
    pub image: &'a RgbImage,
    pub moved: bool,
}

/// The goal as the protocol gives it: always an image (IG-Net: a view of the goal; Rosano: the
/// target state's view), and the target state's pose only where the protocol samples target
/// states and gives them to the agent (Rosano et al.'s grid protocol).
#[derive(Debug, Clone, Copy)]
pub struct Goal<'a> {
    pub image: &'a RgbImage,
    pub state_pose: Option<Pose>,
}

/// A robot agent (see the module doc for what it may know).
pub trait Agent {
    fn name(&self) -> &str;
    /// Start an episode toward `goal`.
    fn reset(&mut self, goal: &Goal<'_>) -> anyhow::Result<()>;
    /// Number the episode the next `reset` starts (1-based: its place in the run's episode set).
    /// An agent that draws random numbers seeds them per episode from its seed and this number,
    /// so an episode's draws do not depend on which episodes the same agent ran before it (a run
    /// spread over workers gives the walks of one run in order). Without a call, episodes are
    /// numbered in the order they are reset.
    fn number_next_episode(&mut self, _n: u64) {}
    /// The next action given what the robot senses now.
    fn act(&mut self, percept: &Percept<'_>) -> anyhow::Result<Action>;
    /// True when the agent believes it has reached the goal (its "stop" decision: what
    /// SR-stop scores). An agent keeps acting if asked to; it learns nothing from being asked.
    fn declares_arrival(&self) -> bool {
        false
    }
    /// The re-plans of the current episode (empty for agents that do not re-plan).
    fn replans(&self) -> &[ReplanEvent] {
        &[]
    }
    /// The topological memory the agent built this episode (VGM), for the report's plot; the
    /// harness places the nodes at the true poses of the steps that made them.
    fn memory_graph(&self) -> Option<MemoryGraph> {
        None
    }
}

/// Where a node of an agent's graph memory came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NodeOrigin {
    /// Created by the view of this step of the episode.
    Step(u32),
    /// Pre-loaded: the view of this step of a training trajectory.
    Loaded(u32),
}

/// An agent's graph memory at the end of an episode: the nodes in creation order, the edges
/// between them, and the recorded poses (x, y, yaw_deg) of the pre-loaded training views.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryGraph {
    pub th: f32,
    pub nodes: Vec<NodeOrigin>,
    pub edges: Vec<(u32, u32)>,
    pub loaded_poses: Vec<[f64; 3]>,
}

/// A reference agent that reads the ground truth (the oracle): the true goal pose at reset and
/// the true pose at every step. Reported as privileged, never as a competitor.
pub trait PrivilegedAgent {
    fn name(&self) -> &str;
    fn reset(&mut self, goal_pose: Pose) -> anyhow::Result<()>;
    fn act(&mut self, true_pose: Pose) -> anyhow::Result<Action>;
    fn declares_arrival(&self) -> bool {
        false
    }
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
    /// How alike two views look, in [-1, 1] (the cosine of their descriptors; 1 = the same
    /// picture), or `None` when this source cannot compare views. Our LB compares its view with
    /// the goal image when it believes it has arrived.
    fn view_similarity(&self, _a: &RgbImage, _b: &RgbImage) -> anyhow::Result<Option<f64>> {
        Ok(None)
    }
}

/// The cosine of two descriptors (the extractors' descriptors are L2-normalised; this divides
/// by the norms anyway so that any source may use it).
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for (&x, &y) in a.iter().zip(b) {
        ab += x as f64 * y as f64;
        aa += x as f64 * x as f64;
        bb += y as f64 * y as f64;
    }
    if aa > 0.0 && bb > 0.0 {
        ab / (aa.sqrt() * bb.sqrt())
    } else {
        0.0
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
    fn view_similarity(&self, a: &RgbImage, b: &RgbImage) -> anyhow::Result<Option<f64>> {
        let d = self.embed(&[a.clone(), b.clone()])?;
        Ok(Some(cosine(&d[0], &d[1])))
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

/// A shared or boxed pose source is one (the agents hold theirs in any of these).
macro_rules! forward_pose_source {
    ($($ptr:ty),*) => {$(
        impl<T: PoseSource + ?Sized> PoseSource for $ptr {
            fn localize(&self, image: &RgbImage) -> anyhow::Result<Pose> {
                (**self).localize(image)
            }
            fn hypotheses(&self, image: &RgbImage) -> anyhow::Result<Vec<Hypothesis>> {
                (**self).hypotheses(image)
            }
            fn view_similarity(&self, a: &RgbImage, b: &RgbImage) -> anyhow::Result<Option<f64>> {
                (**self).view_similarity(a, b)
            }
        }
    )*};
}
forward_pose_source!(&T, Box<T>, Arc<T>);

/// The image fingerprint every memo of the agents keys on (defined with the extractors' memo).
pub use crate::features::image_fingerprint;
