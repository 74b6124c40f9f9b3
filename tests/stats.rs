//! The statistics of the comparison reports on a hand-made run (no environment, no agents):
//! intervals beside every rate, the "Agents" and "Held-out episodes" sections, and the paired
//! comparisons of `--compare` / `vloc eval compare` with their McNemar p-values.

use std::path::Path;
use vloc::eval::episodes::{yaw_to_quat, Difficulty, Episode, EpisodeInfo, EpisodeSet, Goal};
use vloc::eval::metrics::EpisodeOutcome;
use vloc::eval::nav::{AgentTiming, EpisodeResult, NavRun, NavSettings, Protocol};
use vloc::eval::provenance::{AgentDescription, OverlapBin, TrainingOverlap};
use vloc::eval::report;
use vloc::util::Classify;

/// A 10 m x 10 m free static map (the trajectory plots draw over it).
fn export_dir(dir: &Path) -> String {
    let sm = dir.join("export").join("static-map");
    std::fs::create_dir_all(&sm).unwrap();
    let mut pgm = String::from("P2\n20 20\n255\n");
    for _ in 0..400 {
        pgm.push_str("254\n");
    }
    std::fs::write(sm.join("map.pgm"), pgm).unwrap();
    std::fs::write(sm.join("map.yaml"), "image: map.pgm\nresolution: 0.5\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n").unwrap();
    dir.join("export").display().to_string()
}

fn episode(id: &str, d: Difficulty, dist: f64) -> Episode {
    Episode {
        episode_id: id.into(),
        scene_id: "hand-made".into(),
        start_position: [1.0, 1.0, 0.0],
        start_rotation: yaw_to_quat(0.0),
        goals: vec![Goal { position: [1.0 + dist, 1.0, 0.0], radius: 1.0 }],
        info: EpisodeInfo { geodesic_distance: Some(dist * 1.2), euclidean_distance: dist, difficulty: Some(d), target_distance: None },
        goal_yaw_deg: 0.0,
        goal_image: None,
        start_state: None,
        goal_state: None,
    }
}

fn result(ep: &Episode, agent: &str, success: bool) -> EpisodeResult {
    let d = ep.info.euclidean_distance;
    let path = if success { 1.5 * d } else { 3.0 * d };
    EpisodeResult {
        episode_id: ep.episode_id.clone(),
        agent: agent.into(),
        difficulty: ep.info.difficulty,
        outcome: EpisodeOutcome {
            success,
            success_stop: success,
            steps: path as u32,
            path_length_m: path,
            euclidean_distance: d,
            geodesic_distance: ep.info.geodesic_distance,
            min_distance: if success { 0.5 } else { d / 2.0 },
        },
        episode_steps: path as u32,
        reached_step: success.then_some(path as u32),
        stop_step: success.then_some(path as u32),
        replans: Vec::new(),
        goal_loc_error_m: None,
        trajectory: vec![[1.0, 1.0, 0.0], [1.0 + d, 1.0, 0.0]],
        actions: Vec::new(),
        blocked: 0,
        error: None,
        wall_ms: 1.0,
        graph: None,
    }
}

/// 10 easy and 10 medium episodes. lb succeeds on easy 0-7 and medium 0-4; random on easy 0
/// and medium 3-5; oracle on all. So lb vs random has 7 / 0 discordant easy episodes, 3 / 1
/// medium ones and 10 / 1 over all.
fn hand_run(dir: &Path, provenance: bool) -> NavRun {
    let settings = NavSettings { bin_edges_m: [2.0, 4.0, 6.0], ..NavSettings::new(Protocol::Ignet) };
    let mut episodes = Vec::new();
    for i in 0..10 {
        episodes.push(episode(&format!("easy-{i}"), Difficulty::Easy, 3.0));
    }
    for i in 0..10 {
        episodes.push(episode(&format!("medium-{i}"), Difficulty::Medium, 5.0));
    }
    let agents = vec!["lb".to_string(), "random".to_string(), "oracle".to_string()];
    let mut results = Vec::new();
    for a in &agents {
        for (k, ep) in episodes.iter().enumerate() {
            let (easy, i) = (k < 10, k % 10);
            let success = match a.as_str() {
                "lb" => (easy && i < 8) || (!easy && i < 5),
                "random" => (easy && i == 0) || (!easy && (3..6).contains(&i)),
                _ => true,
            };
            results.push(result(ep, a, success));
        }
    }
    let timing = agents
        .iter()
        .map(|a| AgentTiming { agent: a.clone(), episodes: 20, steps: 100, wall_s: 1.0, episodes_per_s: 20.0, memo: None })
        .collect();
    let descriptions = if provenance {
        vec![
            AgentDescription { agent: "lb".into(), uses: "the LB: static map graph, localization database".into(), estimator: Some("consensus".into()), privileged: false },
            AgentDescription { agent: "random".into(), uses: "seeded uniform actions".into(), estimator: None, privileged: false },
            AgentDescription { agent: "oracle".into(), uses: "shortest path on the true graph".into(), estimator: None, privileged: true },
        ]
    } else {
        Vec::new()
    };
    let overlap = provenance.then(|| TrainingOverlap {
        rule: "no start and goal on one training trajectory".into(),
        excluded_pairs: 17,
        per_bin: vec![
            OverlapBin { bin: "easy".into(), episodes: 10, start_states_in_training: 1, goal_states_in_training: 2, start_cells_in_training: 3, goal_cells_in_training: 4 },
            OverlapBin { bin: "medium".into(), episodes: 10, start_states_in_training: 0, goal_states_in_training: 1, start_cells_in_training: 5, goal_cells_in_training: 6 },
        ],
    });
    NavRun {
        settings,
        env_spec: "grid:hand-made".into(),
        export_dir: export_dir(dir),
        index_dir: None,
        episodes_source: "hand-made".into(),
        set: EpisodeSet {
            protocol: "ignet".into(),
            seed: 0,
            max_steps: 200,
            episodes,
            rejected_by_oracle: Default::default(),
            bin_edges_m: Some([2.0, 4.0, 6.0]),
            impossible_bins: Default::default(),
        },
        agents,
        results,
        timing,
        memo: None,
        descriptor_memo: None,
        sampling_s: 0.0,
        notes: Vec::new(),
        descriptions,
        overlap,
        table: None,
        command: None,
        git_head: None,
        wall_s: 0.0,
        jobs: 1,
        resumed: None,
        paper_env: None,
        env_states: 0,
    }
}

/// Two-sided exact McNemar p by the binomial formula: 2 sum_{i <= min} C(n, i) / 2^n.
fn mcnemar_formula(b: u64, c: u64) -> f64 {
    let n = b + c;
    let choose = |n: u64, k: u64| (0..k).fold(1u64, |acc, i| acc * (n - i) / (i + 1));
    ((2 * (0..=b.min(c)).map(|i| choose(n, i)).sum::<u64>()) as f64 / 2f64.powi(n as i32)).min(1.0)
}

fn pairs(v: &[(&str, &str)]) -> Vec<(String, String)> {
    v.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect()
}

#[test]
fn report_has_intervals_agents_heldout_and_paired_comparisons() {
    let d = tempfile::tempdir().unwrap();
    let run = hand_run(d.path(), true);
    let out = d.path().join("report");
    let md = report::write_with_comparisons(&run, &out, &pairs(&[("lb", "random")])).unwrap();
    assert_eq!(md, std::fs::read_to_string(out.join("results.md")).unwrap());
    // SR 8/10 with its Wilson interval (0.4902, 0.9433); oracle 10/10 -> [0.72, 1.00].
    assert!(md.contains("| [lb](#agent-lb) | 0.80 [0.49, 0.94] | "), "{md}");
    assert!(md.contains("| [oracle (OR)](#agent-oracle) | 1.00 [0.72, 1.00] | "), "{md}");
    // SPL of the oracle: d / 1.5 d on every episode, a zero-width bootstrap interval; SPL-geo 1.2 / 1.5.
    assert!(md.contains("0.67 [0.67, 0.67]") && md.contains("0.80 [0.80, 0.80]"), "{md}");
    // Agents section with anchors, estimator and the privileged mark.
    assert!(md.contains("## Agents"));
    assert!(md.contains("- <a id=\"agent-lb\"></a>**lb**: the LB: static map graph, localization database; estimator: consensus\n"), "{md}");
    assert!(md.contains("- <a id=\"agent-oracle\"></a>**oracle (OR)**: shortest path on the true graph (privileged: reads the true pose)\n"), "{md}");
    assert!(!md.contains("random (RW)**: seeded uniform actions (privileged"));
    // Held-out episodes.
    assert!(md.contains("## Held-out episodes") && md.contains("Rule: no start and goal on one training trajectory. Sampled pairs refused by it: 17."), "{md}");
    assert!(md.contains("| easy | 10 | 1 | 2 | 3 | 4 |") && md.contains("| medium | 10 | 0 | 1 | 5 | 6 |"), "{md}");
    // Paired comparisons: the exact McNemar p of 7 / 0, 3 / 1 and 10 / 1 discordant episodes.
    assert!(md.contains("## Paired comparisons") && md.contains("### lb vs random"), "{md}");
    let (pe, pm, pa) = (mcnemar_formula(7, 0), mcnemar_formula(3, 1), mcnemar_formula(10, 1));
    assert!((pe - 0.015625).abs() < 1e-15 && (pm - 0.625).abs() < 1e-15);
    assert!(md.contains(&format!("| easy | 10 | 0.80 / 0.10 | +0.70 | 7 / 0 | {pe:.3} |")), "{md}");
    assert!(md.contains(&format!("| medium | 10 | 0.50 / 0.30 | +0.20 | 3 / 1 | {pm:.3} |")), "{md}");
    assert!(md.contains(&format!("| all | 20 | 0.65 / 0.20 | +0.45 | 10 / 1 | {pa:.3} |")), "{md}");
    assert!(md.contains("- easy: lb has a higher SR than random (0.80 vs 0.10, difference +0.70; 7 vs 0 discordant episodes, McNemar exact, p = 0.016): significant at 5 %."), "{md}");
    assert!(md.contains("- medium: SR of lb 0.50 vs random 0.30, difference +0.20 (3 vs 1 discordant episodes, McNemar exact, p = 0.625): not significant at 5 %."), "{md}");
    // summary.json carries the same figures.
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    let lb = &s["agents"][0];
    assert_eq!(lb["agent"], "lb");
    assert!((lb["bins"]["easy"]["sr_ci"]["lo"].as_f64().unwrap() - 0.4902).abs() < 1e-4);
    assert!((lb["bins"]["easy"]["sr_ci"]["hi"].as_f64().unwrap() - 0.9433).abs() < 1e-4);
    for k in ["spl_ci", "spl_geodesic_ci", "ddr_ci", "sr_stop_ci"] {
        assert!(lb["all"][k]["lo"].as_f64().unwrap() <= lb["all"][k]["hi"].as_f64().unwrap(), "{k}");
    }
    assert_eq!(s["agent_descriptions"][2]["privileged"], true);
    assert_eq!(s["training_overlap"]["excluded_pairs"], 17);
    let groups = &s["paired_comparisons"][0]["groups"];
    assert_eq!(groups[2]["group"], "all");
    assert!((groups[2]["sr"]["p"].as_f64().unwrap() - pa).abs() < 1e-12);
    assert!((groups[1]["sr"]["p"].as_f64().unwrap() - pm).abs() < 1e-12);
    assert_eq!(s["intervals"]["bootstrap_resamples"], 10_000);
    // The same run again: identical files (seeded bootstraps).
    let out2 = d.path().join("report2");
    report::write_with_comparisons(&run, &out2, &pairs(&[("lb", "random")])).unwrap();
    assert_eq!(std::fs::read(out.join("summary.json")).unwrap(), std::fs::read(out2.join("summary.json")).unwrap());
    // An unknown agent in a pair: a clear error, nothing written.
    let e = report::write_with_comparisons(&run, &d.path().join("r3"), &pairs(&[("lb", "ignet")])).unwrap_err();
    assert!(e.is_bad_input() && e.to_string().contains("unknown agent 'ignet'") && e.to_string().contains("lb, random, oracle"), "{e}");
    assert!(!d.path().join("r3").exists());
}

/// The goal-image localization table: error quantiles and SR split at the success radius.
#[test]
fn goal_localization_splits_success_at_the_radius() {
    let d = tempfile::tempdir().unwrap();
    let mut run = hand_run(d.path(), true);
    // lb placed the goal image of easy-i i m off and of medium-i 10 + i m off.
    for r in run.results.iter_mut().filter(|r| r.agent == "lb") {
        let (bin, i) = r.episode_id.split_once('-').unwrap();
        let i: f64 = i.parse().unwrap();
        r.goal_loc_error_m = Some(if bin == "easy" { i } else { 10.0 + i });
    }
    let md = report::write_with_comparisons(&run, &d.path().join("report"), &[]).unwrap();
    // 20 errors 0..9 and 10..19: median 9.5, 75th percentile 14.25; within 1 m: 0 and 1; within
    // 8 m: 0..8. lb succeeds on easy 0-7 and medium 0-4: 8 of the 9 within 8 m, 5 of the 11
    // beyond (easy 9, medium 0-9), with their Wilson intervals.
    let row = "| lb | 20 | 9.50 | 14.25 | 10 % | 45 % | 0.89 [0.56, 0.98] of 9 | 0.45 [0.21, 0.72] of 11 |";
    assert!(md.contains("Goal-image localization") && md.contains(row), "{md}");
    // Agents that do not localize the goal image have no row.
    assert!(!md.contains("| random (RW) | 20 |"), "{md}");
}

#[test]
fn report_without_provenance_renders_placeholders() {
    let d = tempfile::tempdir().unwrap();
    let run = hand_run(d.path(), false);
    let sums = report::summarize(&run);
    let md = report::results_markdown(&run, &sums, &[]);
    assert!(md.contains("- <a id=\"agent-random\"></a>**random (RW)**: no description recorded for this run"), "{md}");
    assert!(md.contains("No training-data overlap was recorded for this run."), "{md}");
    assert!(!md.contains("## Paired comparisons"));
    let s = report::summary_json(&run, &sums, &[]);
    assert_eq!(s["agent_descriptions"], serde_json::json!([]));
    assert!(s["training_overlap"].is_null());
    // The printed tables have plain row names (no links).
    let t = report::tables_markdown(&run, &sums);
    assert!(t.contains("| lb | 0.80 [0.49, 0.94] |") && !t.contains("](#agent-"), "{t}");
}

#[test]
fn rosano_table_names_both_step_means() {
    let d = tempfile::tempdir().unwrap();
    let mut run = hand_run(d.path(), false);
    run.settings = NavSettings::new(Protocol::Rosano);
    run.set.protocol = "rosano".into();
    // lb: reached at 50, 150 and never on the other episodes of its first three.
    for (i, r) in run.results.iter_mut().filter(|r| r.agent == "lb").enumerate() {
        r.difficulty = None;
        r.reached_step = match i {
            0 => Some(50),
            1 => Some(150),
            _ => None,
        };
    }
    let sums = report::summarize(&run);
    let c = sums[0].rosano.clone().unwrap();
    assert_eq!((c.successes, c.reached, c.episodes), (1, 2, 20));
    assert!((c.capped_mean_steps - (50.0 + 150.0 + 18.0 * 5000.0) / 20.0).abs() < 1e-9);
    let t = report::tables_markdown(&run, &sums);
    assert!(t.contains("capped mean steps (failures count 5000)") && t.contains("mean steps, reached within 5000 (reached / N)"), "{t}");
    assert!(t.contains("| lb | 0.05 [0.01, 0.24] | 4510.0 | 100.0 (2 / 20) | 50.0 (1 / 20) |"), "{t}");
}

use crate::fixtures::vloc;

#[test]
fn eval_compare_reads_a_written_report() {
    let d = tempfile::tempdir().unwrap();
    let run = hand_run(d.path(), true);
    let out = d.path().join("report");
    let with = report::write_with_comparisons(&run, &d.path().join("with"), &pairs(&[("lb", "random")])).unwrap();
    report::write(&run, &out).unwrap();
    let dir = out.to_str().unwrap();
    let o = vloc(&["eval", "compare", "--report", dir, "--compare", "lb,random"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let section = &with[with.find("## Paired comparisons").unwrap()..];
    assert!(stdout.starts_with(section), "{stdout}\n---\n{section}");
    // Run twice, with another pair: the section is replaced, not repeated.
    let o = vloc(&["eval", "compare", "--report", dir, "--compare", "lb,random", "--compare", "oracle,lb"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert_eq!(md.matches("## Paired comparisons").count(), 1);
    assert!(md.contains("### lb vs random") && md.contains("### oracle vs lb"));
    assert!(md.contains("| all | 20 | 1.00 / 0.65 | +0.35 | 7 / 0 | 0.016 |"), "{md}");
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["paired_comparisons"].as_array().unwrap().len(), 2);
    assert_eq!(s["agents"][0]["agent"], "lb", "the rest of summary.json is kept");
    // Bad input: exit 2 with a clear message, files untouched.
    let before = std::fs::read(out.join("results.md")).unwrap();
    for (args, needle) in [
        (vec!["--compare", "lb,ignet"], "unknown agent 'ignet'; the agents of this report are: lb, random, oracle"),
        (vec!["--compare", "lb"], "expected two agent names A,B"),
        (vec!["--compare", "lb,lb"], "compared with itself"),
    ] {
        let mut a = vec!["eval", "compare", "--report", dir];
        a.extend(args);
        let o = vloc(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{a:?}: {err}");
        assert!(err.contains(needle), "{a:?}: {err}");
    }
    assert_eq!(std::fs::read(out.join("results.md")).unwrap(), before);
    let o = vloc(&["eval", "compare", "--report", d.path().join("nothing").to_str().unwrap(), "--compare", "lb,random"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("episodes.jsonl"), "{}", String::from_utf8_lossy(&o.stderr));
}
