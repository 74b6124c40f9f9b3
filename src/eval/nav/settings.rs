//! Protocol settings of a comparison run: the protocol and its step, success and bin rules.

use crate::eval::episodes::Difficulty;
use crate::eval::EvalError;
use crate::geometry::Action;
use serde::{Deserialize, Serialize};

/// The evaluation protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    Ignet,
    Rosano,
}

impl Protocol {
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::Ignet => "ignet",
            Protocol::Rosano => "rosano",
        }
    }
    /// The protocol's action set (the agents' graphs and walkers are built with it).
    pub fn actions(self) -> &'static [Action] {
        match self {
            Protocol::Ignet => &Action::IGNET,
            Protocol::Rosano => &Action::ALL,
        }
    }
}

impl std::str::FromStr for Protocol {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        match s {
            "ignet" => Ok(Protocol::Ignet),
            "rosano" => Ok(Protocol::Rosano),
            _ => Err(EvalError::BadSettings(format!("protocol '{s}': expected ignet or rosano"))),
        }
    }
}

/// Settings of a run. `NavSettings::new` gives each protocol's paper values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NavSettings {
    pub protocol: Protocol,
    /// Step limit of an episode (IG-Net 200, Rosano 5000).
    pub max_steps: u32,
    /// IG-Net: success radius around the goal position in metres (8 m = the paper's 800 units).
    pub success_radius: f64,
    /// Rosano: success = goal state reached within this many steps (100).
    pub success_steps: u32,
    /// Episodes per difficulty bin (IG-Net, 50) or in total (Rosano, 100).
    pub episodes: usize,
    /// Episode sampling seed (IG-Net 0, Rosano 1); also seeds the random walker and LB escapes.
    pub seed: u64,
    /// IG-Net bin edges in metres (the paper's 15/40/80 m by default).
    pub bin_edges_m: [f64; 3],
}

impl NavSettings {
    pub fn new(protocol: Protocol) -> Self {
        match protocol {
            Protocol::Ignet => NavSettings {
                protocol,
                max_steps: 200,
                success_radius: 8.0,
                success_steps: 200,
                episodes: 50,
                seed: 0,
                bin_edges_m: Difficulty::PAPER_EDGES_M,
            },
            Protocol::Rosano => NavSettings {
                protocol,
                max_steps: 5000,
                success_radius: 0.5,
                success_steps: 100,
                episodes: 100,
                seed: 1,
                bin_edges_m: Difficulty::PAPER_EDGES_M,
            },
        }
    }

    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |m: String| Err(EvalError::BadSettings(m));
        if self.max_steps == 0 {
            return bad("--max-steps 0: expected at least 1".into());
        }
        if !(self.success_radius > 0.0 && self.success_radius.is_finite()) {
            return bad(format!("--success-radius {}: expected a positive number of metres", self.success_radius));
        }
        if self.episodes == 0 {
            return bad("--episodes 0: expected at least 1".into());
        }
        let e = self.bin_edges_m;
        if !(e.iter().all(|v| v.is_finite() && *v >= 0.0) && e[0] < e[1] && e[1] < e[2]) {
            return bad(format!("--bin-edges {e:?}: expected three increasing distances in metres"));
        }
        Ok(())
    }
}
