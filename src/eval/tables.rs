//! The papers' tables as one command each (`vloc eval nav --table NAME`): which protocol, which
//! agents and which test set each table is, and the rows the paper printed, set beside ours in
//! `results.md` (marked as the paper's: measured on the paper's environment, without intervals).

use super::nav::Protocol;
use super::EvalError;

/// A table of one of the two papers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PaperTable {
    /// IG-Net Table 2: every seed agent, IG-Net and IG-Net (no auxiliary), the four VGM rows.
    Ignet2,
    /// IG-Net Table 3: IG-Net trained with position noise n = 0.1, 0.2, 0.4.
    Ignet3,
    /// IG-Net Table 4: the auxiliary-loss ablations.
    Ignet4,
    /// Rosano et al. Table 3: steps and success per distance of the test targets from the
    /// training targets.
    Rosano3,
}

impl std::str::FromStr for PaperTable {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        match s {
            "ignet2" => Ok(PaperTable::Ignet2),
            "ignet3" => Ok(PaperTable::Ignet3),
            "ignet4" => Ok(PaperTable::Ignet4),
            "rosano3" => Ok(PaperTable::Rosano3),
            _ => Err(EvalError::BadSettings(format!("--table {s}: expected ignet2, ignet3, ignet4 or rosano3"))),
        }
    }
}

/// One printed row: SR, SPL and DDR per difficulty bin (easy, medium, hard).
#[derive(Debug, Clone, Copy)]
pub struct PaperRow {
    pub label: &'static str,
    /// The agent kind of ours that stands for it, when there is one.
    pub ours: Option<&'static str>,
    pub bins: [[f64; 3]; 3],
}

const fn row(label: &'static str, ours: Option<&'static str>, bins: [[f64; 3]; 3]) -> PaperRow {
    PaperRow { label, ours, bins }
}

/// IG-Net's printed rows (ShooterGame, 50 episodes per bin): Tables 2, 3 and 4 share the
/// IG-Net row.
const IGNET: PaperRow = row("IG-Net", Some("ignet"), [[0.54, 0.24, 0.75], [0.26, 0.17, 0.65], [0.24, 0.15, 0.75]]);
const IGNET_NOAUX: PaperRow = row("IG-Net (no auxiliary)", Some("ignet-noaux"), [[0.18, 0.09, 0.36], [0.14, 0.08, 0.42], [0.00, 0.00, 0.44]]);
const TABLE2: [PaperRow; 6] = [
    row("VGM", Some("vgm"), [[0.24, 0.09, 0.40], [0.00, 0.00, 0.30], [0.00, 0.00, 0.27]]),
    row("VGM-Tuned", Some("vgm-tuned"), [[0.20, 0.09, 0.39], [0.08, 0.05, 0.39], [0.00, 0.00, 0.32]]),
    row("VGM-Loaded", Some("vgm-loaded"), [[0.32, 0.14, 0.49], [0.04, 0.02, 0.26], [0.00, 0.00, 0.27]]),
    row("VGM-Tuned-Loaded", Some("vgm-tuned-loaded"), [[0.20, 0.08, 0.32], [0.04, 0.02, 0.36], [0.08, 0.05, 0.42]]),
    IGNET,
    IGNET_NOAUX,
];
const TABLE3: [PaperRow; 4] = [
    IGNET,
    row("IG-Net (n = 0.1)", Some("ignet-noise0.1"), [[0.26, 0.13, 0.47], [0.22, 0.14, 0.61], [0.16, 0.11, 0.64]]),
    row("IG-Net (n = 0.2)", Some("ignet-noise0.2"), [[0.42, 0.18, 0.58], [0.16, 0.09, 0.58], [0.30, 0.20, 0.74]]),
    row("IG-Net (n = 0.4)", Some("ignet-noise0.4"), [[0.26, 0.12, 0.52], [0.18, 0.09, 0.61], [0.20, 0.12, 0.70]]),
];
const TABLE4: [PaperRow; 4] = [
    IGNET,
    row("IG-Net (no position)", Some("ignet-nopos"), [[0.30, 0.14, 0.43], [0.28, 0.14, 0.59], [0.12, 0.07, 0.55]]),
    row("IG-Net (no path and dist)", Some("ignet-nopathdist"), [[0.38, 0.17, 0.58], [0.26, 0.14, 0.62], [0.30, 0.20, 0.66]]),
    IGNET_NOAUX,
];

/// One of Rosano et al.'s six environments: its size (Table 1), training targets and test
/// trials per target (Table 2: "a number of targets proportional to the environment size") and
/// its Table 3 rows per target distance: (distance, A3C, A2C, LB, RW, OR), average steps (SR %)
/// as printed ("-" where the paper has no figure: A2C has no model for a target it was not
/// trained on; LB was run on RBE only).
#[derive(Debug)]
pub struct RosanoEnv {
    pub name: &'static str,
    pub states: usize,
    pub targets: usize,
    pub trials: usize,
    pub rows: [(u32, &'static str, &'static str, &'static str, &'static str, &'static str); 5],
}

/// Rosano et al. Tables 1-3 (bedroom_04's A2C cell at distance 0 is printed without its SR).
pub const ROSANO_ENVS: [RosanoEnv; 6] = [
    RosanoEnv {
        name: "RSE",
        states: 148,
        targets: 3,
        trials: 3,
        rows: [
            (0, "7.1 (100)", "7.3 (100)", "-", "263.3 (11)", "6.0 (100)"),
            (1, "1725.2 (44)", "-", "-", "653.0 (11)", "8.3 (100)"),
            (2, "1805.7 (33)", "-", "-", "813.8 (0)", "7.8 (100)"),
            (4, "2864.4 (33)", "-", "-", "598.2 (0)", "7.6 (100)"),
            (8, "4331.7 (0)", "-", "-", "961.3 (11)", "7.8 (100)"),
        ],
    },
    RosanoEnv {
        name: "bathroom_02",
        states: 180,
        targets: 3,
        trials: 3,
        rows: [
            (0, "8.4 (100)", "10 (100)", "-", "661.1 (11)", "7.8 (100)"),
            (1, "85.4 (66)", "-", "-", "1348.4 (33)", "8 (100)"),
            (2, "1921 (44)", "-", "-", "353.8 (33)", "5.8 (100)"),
            (4, "2273.4 (11)", "-", "-", "409.1 (22)", "5.6 (100)"),
            (8, "3561.6 (22)", "-", "-", "478.3 (33)", "7.4 (100)"),
        ],
    },
    RosanoEnv {
        name: "bedroom_04",
        states: 408,
        targets: 5,
        trials: 5,
        rows: [
            (0, "12.9 (100)", "13.1", "-", "2221.7 (8)", "11.8 (100)"),
            (1, "1961.5 (52)", "-", "-", "2052.1 (4)", "12.8 (100)"),
            (2, "1068.4 (60)", "-", "-", "2149.6 (12)", "12.4 (100)"),
            (4, "4210.1 (8)", "-", "-", "2229.4 (8)", "14.2 (100)"),
            (8, "2961.1 (4)", "-", "-", "1723.2 (12)", "13.4 (100)"),
        ],
    },
    RosanoEnv {
        name: "living_room_08",
        states: 468,
        targets: 5,
        trials: 5,
        rows: [
            (0, "15.8 (100)", "19.2 (100)", "-", "2836 (8)", "14.2 (100)"),
            (1, "504.9 (64)", "-", "-", "3780.6 (4)", "15.8 (100)"),
            (2, "3950 (0)", "-", "-", "2766.3 (4)", "15.4 (100)"),
            (4, "3117.4 (28)", "-", "-", "3117.4 (4)", "15.4 (100)"),
            (8, "2563.2 (20)", "-", "-", "4322.9 (16)", "15.6 (100)"),
        ],
    },
    RosanoEnv {
        name: "kitchen_02",
        states: 676,
        targets: 7,
        trials: 7,
        rows: [
            (0, "19.9 (100)", "21.5 (100)", "-", "5912.9 (4)", "18 (100)"),
            (1, "1449.1 (61)", "-", "-", "6056 (8)", "19.3 (100)"),
            (2, "1704.1 (38)", "-", "-", "3947.4 (6)", "16.8 (100)"),
            (4, "2213 (22)", "-", "-", "4560.2 (8)", "18.1 (100)"),
            (8, "3272.4 (6)", "-", "-", "5031.9 (8)", "18.2 (100)"),
        ],
    },
    RosanoEnv {
        name: "RBE",
        states: 979,
        targets: 10,
        trials: 10,
        rows: [
            (0, "23 (100)", "36.7 (100)", "39.8 (98)", "5672.7 (7)", "19 (100)"),
            (1, "1987.6 (32)", "-", "40.2 (95)", "6246.7 (3)", "17.9 (100)"),
            (2, "2317.9 (15)", "-", "38.6 (97)", "6434 (3)", "21.1 (100)"),
            (4, "3454.2 (19)", "-", "38.7 (96)", "7549.9 (5)", "17.3 (100)"),
            (8, "2650.5 (32)", "-", "55 (95)", "4586.1 (7)", "18.6 (100)"),
        ],
    },
];

/// The paper's environment nearest in size (by ratio of state counts) to one of `states`: the
/// one whose targets, trials and printed rows a room-scale region is compared with.
pub fn rosano_env_nearest(states: usize) -> &'static RosanoEnv {
    let gap = |e: &RosanoEnv| (states.max(1) as f64 / e.states as f64).ln().abs();
    ROSANO_ENVS.iter().min_by(|a, b| gap(a).total_cmp(&gap(b))).expect("six environments")
}

impl PaperTable {
    pub fn as_str(self) -> &'static str {
        match self {
            PaperTable::Ignet2 => "ignet2",
            PaperTable::Ignet3 => "ignet3",
            PaperTable::Ignet4 => "ignet4",
            PaperTable::Rosano3 => "rosano3",
        }
    }

    pub fn title(self) -> &'static str {
        match self {
            PaperTable::Ignet2 => "IG-Net Table 2 (main results)",
            PaperTable::Ignet3 => "IG-Net Table 3 (position noise)",
            PaperTable::Ignet4 => "IG-Net Table 4 (auxiliary-loss ablations)",
            PaperTable::Rosano3 => "Rosano et al. Table 3 (test targets at distances from the training targets)",
        }
    }

    pub fn protocol(self) -> Protocol {
        match self {
            PaperTable::Rosano3 => Protocol::Rosano,
            _ => Protocol::Ignet,
        }
    }

    /// The table's agents (checkpoints at their default paths, models/KIND-<scene>.safetensors).
    /// Table 2 has every seed row besides the paper's: the printed LB, ours, both given only
    /// IG-Net's data, the oracle and the random walker. Rosano's Table 3 has the LB, OR and RW
    /// rows and ours beside the printed LB; A2C and A3C (`a2c`, `a2c-multi`) are added with
    /// `--agents` when trained.
    pub fn agents(self) -> &'static [&'static str] {
        match self {
            PaperTable::Ignet2 => &[
                "lb",
                "lb-markov",
                "lb-offline",
                "lb-markov-offline",
                "ignet",
                "ignet-noaux",
                "vgm",
                "vgm-tuned",
                "vgm-loaded",
                "vgm-tuned-loaded",
                "oracle",
                "random",
            ],
            PaperTable::Ignet3 => &["ignet", "ignet-noise0.1", "ignet-noise0.2", "ignet-noise0.4"],
            PaperTable::Ignet4 => &["ignet", "ignet-nopos", "ignet-nopathdist", "ignet-noaux"],
            PaperTable::Rosano3 => &["lb", "lb-markov", "oracle", "random"],
        }
    }

    /// The paired comparisons the table's text argues from.
    pub fn comparisons(self) -> &'static [(&'static str, &'static str)] {
        match self {
            PaperTable::Ignet2 => &[("ignet", "ignet-noaux"), ("lb-markov", "lb"), ("ignet", "lb-offline"), ("ignet", "vgm"), ("lb-markov", "lb-markov-offline")],
            PaperTable::Ignet3 => &[("ignet", "ignet-noise0.1"), ("ignet", "ignet-noise0.2"), ("ignet", "ignet-noise0.4")],
            PaperTable::Ignet4 => &[("ignet", "ignet-nopos"), ("ignet", "ignet-nopathdist"), ("ignet", "ignet-noaux")],
            PaperTable::Rosano3 => &[("lb", "random"), ("lb-markov", "lb")],
        }
    }

    /// The IG-Net paper's printed rows of this table (none for Rosano's: the rows of the
    /// environment nearest in size are printed per distance by the Rosano layout itself).
    pub fn paper_rows(self) -> &'static [PaperRow] {
        match self {
            PaperTable::Ignet2 => &TABLE2,
            PaperTable::Ignet3 => &TABLE3,
            PaperTable::Ignet4 => &TABLE4,
            PaperTable::Rosano3 => &[],
        }
    }

    /// The printed rows as a markdown table in the layout of ours (empty without rows).
    pub fn paper_markdown(self) -> String {
        use std::fmt::Write as _;
        let rows = self.paper_rows();
        if rows.is_empty() {
            return String::new();
        }
        let mut s = format!(
            "\nThe paper's rows ({}, as printed: ShooterGame, 10,421 m2, 50 episodes per bin of 1500 < D < 4000, 4000 < D < 8000 and D > 8000 \
             in Unreal units (cm, i.e. the same metres as ours); no intervals were published):\n\n",
            self.title()
        );
        let _ = writeln!(s, "| Paper row | ours | easy SR | SPL | DDR | medium SR | SPL | DDR | hard SR | SPL | DDR |");
        let _ = writeln!(s, "|---|---|{}", "---:|".repeat(9));
        for r in rows {
            let _ = write!(s, "| *{}* | {} |", r.label, r.ours.unwrap_or("-"));
            for b in &r.bins {
                let _ = write!(s, " *{:.2}* | *{:.2}* | *{:.2}* |", b[0], b[1], b[2]);
            }
            let _ = writeln!(s);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_are_refused() {
        for t in [PaperTable::Ignet2, PaperTable::Ignet3, PaperTable::Ignet4, PaperTable::Rosano3] {
            assert_eq!(t.as_str().parse::<PaperTable>().unwrap(), t);
            // Every row of ours the paper rows name is an agent of the table, and every pair
            // compared is too.
            for r in t.paper_rows() {
                assert!(t.agents().contains(&r.ours.unwrap()), "{t:?}: {}", r.label);
            }
            for (a, b) in t.comparisons() {
                assert!(t.agents().contains(a) && t.agents().contains(b), "{t:?}: {a},{b}");
            }
        }
        let e = "table2".parse::<PaperTable>().unwrap_err().to_string();
        assert!(e.contains("ignet2, ignet3, ignet4 or rosano3"), "{e}");
    }

    /// A region is compared with the paper's environment nearest in size, whose training
    /// targets and trials grow with it as in the paper's Table 2.
    #[test]
    fn regions_meet_the_paper_environment_nearest_in_size() {
        let name = |n| rosano_env_nearest(n).name;
        assert_eq!(name(980), "RBE");
        assert_eq!(name(5000), "RBE");
        assert_eq!(name(200), "bathroom_02");
        assert_eq!(name(100), "RSE");
        assert_eq!(name(468), "living_room_08");
        assert_eq!(name(420), "bedroom_04");
        assert_eq!(name(700), "kitchen_02");
        assert!(ROSANO_ENVS.windows(2).all(|w| w[0].states < w[1].states && w[0].targets <= w[1].targets));
        let rbe = rosano_env_nearest(979);
        assert_eq!((rbe.targets, rbe.trials, rbe.rows[4].3), (10, 10, "55 (95)"));
        assert!(ROSANO_ENVS.iter().all(|e| e.rows.iter().map(|r| r.0).eq(crate::eval::nav::TARGET_DISTANCES)));
        assert!(ROSANO_ENVS[..5].iter().all(|e| e.rows.iter().all(|r| r.3 == "-")), "LB was run on RBE only");
    }

    #[test]
    fn the_printed_rows_are_the_papers() {
        let md = PaperTable::Ignet2.paper_markdown();
        assert!(md.contains("| *VGM-Tuned-Loaded* | vgm-tuned-loaded | *0.20* | *0.08* | *0.32* | *0.04* | *0.02* | *0.36* | *0.08* | *0.05* | *0.42* |"), "{md}");
        assert!(md.contains("| *IG-Net* | ignet | *0.54* | *0.24* | *0.75* | *0.26* | *0.17* | *0.65* | *0.24* | *0.15* | *0.75* |"));
        let md = PaperTable::Ignet3.paper_markdown();
        assert!(md.contains("| *IG-Net (n = 0.2)* | ignet-noise0.2 | *0.42* | *0.18* | *0.58* | *0.16* | *0.09* | *0.58* | *0.30* | *0.20* | *0.74* |"));
        let md = PaperTable::Ignet4.paper_markdown();
        assert!(md.contains("| *IG-Net (no position)* | ignet-nopos | *0.30* | *0.14* | *0.43* | *0.28* | *0.14* | *0.59* | *0.12* | *0.07* | *0.55* |"));
        assert!(PaperTable::Rosano3.paper_markdown().is_empty());
    }
}
