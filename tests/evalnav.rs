//! `vloc eval nav`: the comparison harness on the small shared Freedoom export (60
//! cells of freedoom2 MAP01, about 10 m across, so the IG-Net bins are scaled with
//! `bin_edges_m` and the success radius is 1 m).
//!
//! Needs `.venv` (the export) and, for the LB agents, the EfficientNet-Lite0 weights.

use crate::fixtures::{have_venv, have_weights, shared};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use vloc::eval::nav::{run, EpisodeResult, NavConfig, NavSettings, Protocol};
use vloc::eval::prepare::{ensure_index, prepare, EnvSpec, PrepareOptions, PreparedEnv};


/// The shared export prepared once (its index built beside it), so that parallel tests do not
/// race to build the same cached index.
fn env() -> &'static PreparedEnv {
    static ENV: OnceLock<PreparedEnv> = OnceLock::new();
    ENV.get_or_init(|| {
        let spec = EnvSpec::Grid { dir: shared().to_path_buf() };
        let e = prepare(&spec, &PrepareOptions { progress: false, ..PrepareOptions::default() }).unwrap();
        if have_weights() {
            let export = vloc::dataset::export::ExportDir::open(&e.export_dir).unwrap();
            let (dir, user) = e.index.clone().unwrap();
            ensure_index(&export, &dir, vloc::features::DEFAULT_MODEL, user, false, &mut Vec::new()).unwrap();
        }
        e
    })
}

fn small_ignet() -> NavSettings {
    NavSettings { episodes: 3, max_steps: 60, success_radius: 1.0, bin_edges_m: [2.0, 4.0, 6.0], ..NavSettings::new(Protocol::Ignet) }
}

fn config(settings: NavSettings, agents: &[&str]) -> NavConfig {
    NavConfig::new(settings, agents.iter().map(|s| s.to_string()).collect())
}

/// Results without the wall times (the only field that may differ between identical runs).
fn timeless(r: &[EpisodeResult]) -> Vec<EpisodeResult> {
    r.iter().cloned().map(|mut r| {
        r.wall_ms = 0.0;
        r
    }).collect()
}

#[test]
fn same_seed_same_episodes_and_results_and_the_oracle_always_succeeds() {
    if !have_venv() || !have_weights() {
        return;
    }
    let cfg = config(small_ignet(), &["lb", "oracle", "random"]);
    let a = run(env(), &cfg).unwrap();
    let b = run(env(), &cfg).unwrap();
    assert_eq!(a.set, b.set, "same seed, same episode set");
    assert_eq!(a.set.episodes.len(), 9);
    assert_eq!(timeless(&a.results), timeless(&b.results), "same seed, same results for lb, oracle, random");
    assert_eq!(a.results.len(), 27);
    let oracle: Vec<_> = a.results.iter().filter(|r| r.agent == "oracle").collect();
    assert!(oracle.iter().all(|r| r.outcome.success && r.outcome.success_stop && r.error.is_none()), "oracle SR = 1.0");
    // The LB localized at every re-plan and its errors were measured against the true pose.
    let lb: Vec<_> = a.results.iter().filter(|r| r.agent == "lb").collect();
    assert!(lb.iter().all(|r| !r.replans.is_empty() && r.replans.iter().all(|p| p.error_m.is_some_and(|e| e.is_finite()))));
    assert!(lb.iter().all(|r| r.goal_loc_error_m.is_some()));
    assert!(a.timing.iter().find(|t| t.agent == "lb").unwrap().memo.is_some());
    // Another seed gives other episodes.
    let mut other = small_ignet();
    other.seed = 5;
    let c = run(env(), &config(other, &["oracle"])).unwrap();
    assert_ne!(c.set.episodes, a.set.episodes);
    // Every trajectory starts at its episode's start and moves by the protocol's actions only.
    for r in &a.results {
        let ep = a.set.episodes.iter().find(|e| e.episode_id == r.episode_id).unwrap();
        assert!((r.trajectory[0][0] - ep.start_position[0]).abs() < 1e-9);
        assert!(r.actions.iter().all(|x| Protocol::Ignet.actions().contains(x)));
        assert_eq!(r.trajectory.len(), r.actions.len() + 1);
    }
}

#[test]
fn rosano_protocol_oracle_reaches_every_goal_state_and_the_walker_is_seeded() {
    if !have_venv() {
        return;
    }
    let s = NavSettings { episodes: 6, max_steps: 400, ..NavSettings::new(Protocol::Rosano) };
    let a = run(env(), &config(s.clone(), &["oracle", "random"])).unwrap();
    let b = run(env(), &config(s, &["oracle", "random"])).unwrap();
    assert_eq!(timeless(&a.results), timeless(&b.results));
    let export = vloc::dataset::export::ExportDir::open(Path::new(&a.export_dir)).unwrap();
    for r in &a.results {
        let ep = a.set.episodes.iter().find(|e| e.episode_id == r.episode_id).unwrap();
        if r.agent == "oracle" {
            assert!(r.outcome.success, "{r:?}");
            // Ends exactly on the goal state (position and heading).
            let last = r.trajectory.last().unwrap();
            let s = export.state_of_pose(&vloc::Pose::from_degrees(last[0], last[1], 0.0, last[2])).unwrap();
            assert_eq!(Some(s as u32), ep.goal_state);
        }
        assert!(r.actions.len() <= 400);
    }
    assert!(a.results.iter().any(|r| r.agent == "random" && r.actions.contains(&vloc::Action::Backward)), "Rosano's walker uses backward");
}

use crate::fixtures::vloc as vloc_cmd;

fn grid_arg() -> String {
    format!("grid:{}", env().export_dir.display())
}

const SMALL: [&str; 10] = ["--episodes", "2", "--max-steps", "40", "--success-radius", "1", "--bin-edges", "2,4,6", "--protocol", "ignet"];

#[test]
fn cli_writes_every_report_file_and_replays_its_episode_file() {
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let out1 = d.path().join("r1");
    let g = grid_arg();
    let mut args = vec!["eval", "nav", "--env", &g, "--agents", "oracle,random", "--out", out1.to_str().unwrap(), "--compare", "oracle,random"];
    args.extend(SMALL);
    let o = vloc_cmd(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    // 2 of 2 easy episodes: SR 1.00 with its Wilson interval [0.34, 1.00].
    assert!(stdout.contains("| oracle (OR) | 1.00 [0.34, 1.00] |"), "{stdout}");
    assert!(stdout.contains("## Paired comparisons") && stdout.contains("### oracle vs random"), "{stdout}");
    let md = std::fs::read_to_string(out1.join("results.md")).unwrap();
    assert!(md.contains("### oracle vs random") && md.contains("## Agents") && md.contains("## Held-out episodes"), "{md}");
    for f in ["results.md", "episodes.jsonl", "trajectories.jsonl", "summary.json", "episodes.json", "sr_spl.png", "trajectories-oracle.png", "trajectories-random.png"] {
        let p = out1.join(f);
        assert!(p.is_file() && std::fs::metadata(&p).unwrap().len() > 0, "{f} missing");
    }
    let rows: Vec<serde_json::Value> =
        std::fs::read_to_string(out1.join("episodes.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 12);
    let keys: Vec<&str> = rows[0].as_object().unwrap().keys().map(|k| k.as_str()).collect();
    let mut want = vec![
        "episode_id", "agent", "difficulty", "success", "success_stop", "spl", "ddr", "steps", "path_length_m",
        "euclidean_distance", "geodesic_distance", "replans", "loops", "mean_loc_error_m", "wall_ms",
    ];
    let mut got = keys.clone();
    got.sort();
    want.sort();
    assert_eq!(got, want, "the documented episodes.jsonl fields");
    let png = image::open(out1.join("sr_spl.png")).unwrap();
    assert!(png.width() > 100);
    // Replay the saved set: same episodes, same results; the report directory is replaced whole.
    let out2 = d.path().join("r2");
    let ep_file = out1.join("episodes.json");
    let mut args = vec!["eval", "nav", "--env", &g, "--agents", "oracle,random", "--protocol", "ignet", "--out", out2.to_str().unwrap()];
    args.extend(["--episodes-file", ep_file.to_str().unwrap()]);
    let o = vloc_cmd(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let strip = |p: PathBuf| -> Vec<serde_json::Value> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("wall_ms");
                v
            })
            .collect()
    };
    assert_eq!(strip(out1.join("episodes.jsonl")), strip(out2.join("episodes.jsonl")));
    assert_eq!(std::fs::read(out1.join("episodes.json")).unwrap(), std::fs::read(out2.join("episodes.json")).unwrap());
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out2.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["episodes"]["source"], ep_file.display().to_string());
    // No temp or backup directories left beside the reports.
    let names: Vec<String> = std::fs::read_dir(d.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

#[test]
fn cli_bad_env_agent_and_episode_file_exit_2_with_clear_errors() {
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("r");
    let out_s = out.to_str().unwrap();
    let g = grid_arg();
    let check = |extra: &[&str], env: &str, needle: &str| {
        let mut args = vec!["eval", "nav", "--env", env, "--out", out_s];
        args.extend(SMALL);
        args.extend(extra);
        let o = vloc_cmd(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: expected '{needle}' in: {err}");
    };
    check(&["--agents", "oracle"], "foo:bar", "expected doom:WAD:MAP");
    check(&["--agents", "oracle"], "grid:/nonexistent/export", "/nonexistent/export");
    check(&["--agents", "oracle,bogus"], &g, "agent spec 'bogus': unknown agent kind");
    check(&["--agents", "oracle:x"], &g, "takes no argument");
    check(&["--agents", "oracle,oracle"], &g, "listed twice");
    check(&["--agents", "oracle,random", "--compare", "oracle,lb"], &g, "unknown agent 'lb'; the agents of this report are: oracle, random");
    let bad = d.path().join("bad.json");
    std::fs::write(&bad, b"{\"episodes\": 3}").unwrap();
    check(&["--agents", "oracle", "--episodes-file", bad.to_str().unwrap()], &g, "not a vloc episode set");
    // A set from another map: its start is on no exported state of this one.
    let mut set: serde_json::Value = serde_json::json!({
        "protocol": "ignet", "seed": 0, "max_steps": 40,
        "episodes": [{
            "episode_id": "far", "scene_id": "x", "start_position": [500.0, 500.0, 0.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
            "goals": [{"position": [1.0, 1.0, 0.0], "radius": 1.0}],
            "info": {"geodesic_distance": null, "euclidean_distance": 700.0, "difficulty": "easy"},
            "goal_yaw_deg": 0.0, "goal_image": null, "start_state": null, "goal_state": null
        }]
    });
    std::fs::write(&bad, serde_json::to_vec(&set).unwrap()).unwrap();
    check(&["--agents", "oracle", "--episodes-file", bad.to_str().unwrap()], &g, "episode 'far': start");
    set["protocol"] = "rosano".into();
    std::fs::write(&bad, serde_json::to_vec(&set).unwrap()).unwrap();
    check(&["--agents", "oracle", "--episodes-file", bad.to_str().unwrap()], &g, "protocol 'rosano', but --protocol ignet");
    // Bad settings.
    for (flag, value, needle) in [("--bin-edges", "5,4,6", "three increasing distances"), ("--success-radius", "0", "expected a positive number")] {
        let o = vloc_cmd(&["eval", "nav", "--env", &g, "--protocol", "ignet", "--agents", "oracle", flag, value, "--out", out_s]);
        assert_eq!(o.status.code(), Some(2));
        assert!(String::from_utf8_lossy(&o.stderr).contains(needle), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert!(!out.exists(), "nothing written on bad input");
}

/// `--table`: a table's agents come with their checkpoints' default paths and training
/// commands; rosano3 draws its own training targets (seeded), tests at 0/1/2/4/8 steps from
/// them, and the report names the table, the command and the code.
#[test]
fn paper_tables_name_their_checkpoints_and_rosano3_runs_from_its_own_targets() {
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let g = grid_arg();
    let out = d.path().join("t4");
    let o = vloc_cmd(&["eval", "nav", "--env", &g, "--table", "ignet4", "--out", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("no IG-Net checkpoint at models/ignet-") && err.contains("vloc train ignet --data"), "{err}");
    let o = vloc_cmd(&["eval", "nav", "--env", &g, "--table", "ignet3", "--protocol", "rosano", "--out", out.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--table ignet3 is the ignet protocol's"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = vloc_cmd(&["eval", "nav", "--env", &g, "--table", "ignet5", "--out", out.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected ignet2, ignet3, ignet4 or rosano3"));
    assert!(!out.exists());

    let run = |name: &str| -> (PathBuf, String) {
        let out = d.path().join(name);
        let args = ["eval", "nav", "--env", &g, "--table", "rosano3", "--agents", "oracle,random", "--targets", "2", "--trials", "2", "--max-steps", "60", "--out", out.to_str().unwrap()];
        let o = vloc_cmd(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let md = std::fs::read_to_string(out.join("results.md")).unwrap();
        (out, md)
    };
    let (out1, md) = run("r3a");
    assert!(md.contains("- table: Rosano et al. Table 3"), "{md}");
    assert!(md.contains("- command: `vloc eval nav --env grid:") && md.contains("--table rosano3"), "{md}");
    assert!(md.contains("- code: git HEAD of the working directory"), "{md}");
    assert!(md.contains("from 2 training targets drawn uniformly among the states (seed 1)"), "{md}");
    // Every failure is counted under one kind; the oracle has none.
    assert!(md.contains("Failures by kind") && md.contains("| oracle (OR) | 0 | 0 | 0 | 0 | 0 | 0 |"), "{md}");
    let set: serde_json::Value = serde_json::from_slice(&std::fs::read(out1.join("episodes.json")).unwrap()).unwrap();
    let ids: Vec<&str> = set["episodes"].as_array().unwrap().iter().map(|e| e["episode_id"].as_str().unwrap()).collect();
    // 2 trials per (distance, training target) that has a state at that distance.
    assert!(ids.iter().any(|i| i.starts_with("d0-")) && ids.iter().any(|i| i.starts_with("d8-")), "{ids:?}");
    assert!(ids.len() % 2 == 0 && ids.len() <= 5 * 2 * 2, "{ids:?}");
    // Seeded: the same command draws the same targets and episodes.
    let (out2, _) = run("r3b");
    assert_eq!(std::fs::read(out1.join("episodes.json")).unwrap(), std::fs::read(out2.join("episodes.json")).unwrap());
    // Without --targets / --trials the table takes those of the paper's environment nearest in
    // size (Rosano et al. Table 2) and sets that environment's printed rows beside ours.
    let states = vloc::dataset::export::ExportDir::open(&env().export_dir).unwrap().states.len();
    let paper = vloc::eval::tables::rosano_env_nearest(states);
    let out3 = d.path().join("r3c");
    let o = vloc_cmd(&["eval", "nav", "--env", &g, "--table", "rosano3", "--agents", "oracle", "--max-steps", "60", "--out", out3.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(out3.join("results.md")).unwrap();
    assert!(md.contains(&format!("from {} training targets drawn uniformly", paper.targets)), "{md}");
    assert!(md.contains(&format!("Paper: {} ({} states, {} training targets x {} trials; the paper's environment nearest in size to this one's {states} states)", paper.name, paper.states, paper.targets, paper.trials)), "{md}");
    let set: serde_json::Value = serde_json::from_slice(&std::fs::read(out3.join("episodes.json")).unwrap()).unwrap();
    let n = set["episodes"].as_array().unwrap().len();
    assert!(n % paper.trials == 0 && n <= 5 * paper.targets * paper.trials && n >= paper.targets * paper.trials, "{n} episodes");
    let o = vloc_cmd(&["eval", "nav", "--env", &g, "--protocol", "ignet", "--targets", "2", "--agents", "oracle", "--out", d.path().join("x").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--targets: the test at distances from training targets is Rosano"));
}

/// The harness tells an agent nothing of its success test: every agent, driven over the same
/// episodes once by a harness that ends them as the protocol says and once by one that runs
/// them all to the step limit, takes the same actions wherever both ran. Agents are made fresh
/// for each harness so that nothing carries over.
#[test]
fn agents_act_the_same_whether_or_not_the_harness_would_end_the_episode() {
    use vloc::eval::nav::{build_agent, run_episode_with, AgentContext, EndRule};
    if !have_venv() || !have_weights() {
        return;
    }
    let settings = small_ignet();
    let sampled = run(env(), &config(settings.clone(), &["oracle"])).unwrap();
    let export = vloc::dataset::export::ExportDir::open(&env().export_dir).unwrap();
    let mut grid = vloc::env::GridEnv::open(&env().export_dir).unwrap();
    let mut cx = AgentContext::new(&export, &settings, env(), vloc::features::DEFAULT_MODEL, false);
    let states: Vec<(usize, usize)> = sampled
        .set
        .episodes
        .iter()
        .map(|ep| (export.state_of_pose(&ep.start_pose()).unwrap(), export.state_of_pose(&ep.goal_pose()).unwrap()))
        .collect();
    // A small IG-Net checkpoint (one epoch on a copy of the export: training writes its
    // embedding cache beside the data).
    let d = tempfile::tempdir().unwrap();
    crate::ignet::copy_dir(&env().export_dir, &d.path().join("export"));
    let ck = d.path().join("ignet-tiny.safetensors");
    let o = vloc_cmd(&["train", "ignet", "--data", d.path().join("export").to_str().unwrap(), "--out", ck.to_str().unwrap(), "--epochs", "1", "--seed", "4"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ignet = format!("ignet:{}", ck.display());
    // The estimators by default: the printed LB's top-1; ours the best measured for the
    // database: refine where it has depth (loc/), consensus where not (the offline images).
    for (spec, want) in [("lb", "top1"), ("lb-markov", "refine"), ("lb-offline", "top1"), ("lb-markov-offline", "consensus"), ("lb-markov:top1", "top1")] {
        assert_eq!(build_agent(spec, &mut cx).unwrap().description.estimator.as_deref(), Some(want), "{spec}");
    }
    // A printed row with another estimator says it is not the LB as printed.
    for (spec, printed) in [("lb", true), ("lb:top1", true), ("lb:refine", false), ("lb-offline", true), ("lb-offline:consensus", false)] {
        let uses = build_agent(spec, &mut cx).unwrap().description.uses;
        assert_eq!(!uses.contains("not as printed"), printed, "{spec}: {uses}");
    }
    for spec in ["lb", "lb-markov", "lb-offline", "lb-markov-offline", ignet.as_str(), "random", "oracle"] {
        let mut ends = build_agent(spec, &mut cx).unwrap();
        let mut runs_on = build_agent(spec, &mut cx).unwrap();
        let mut ended_early = 0;
        for (ep, &(s, g)) in sampled.set.episodes.iter().zip(&states) {
            let a = run_episode_with(&mut grid, &mut ends, ep, s, g, &settings, EndRule::Protocol);
            let b = run_episode_with(&mut grid, &mut runs_on, ep, s, g, &settings, EndRule::StepLimit);
            assert!(a.error.is_none() && b.error.is_none(), "{spec}: {:?} {:?}", a.error, b.error);
            assert_eq!(b.actions.len(), settings.max_steps as usize, "{spec}: the second harness runs to the limit");
            assert_eq!(a.actions[..], b.actions[..a.actions.len()], "{spec} on {}: the actions differ", ep.episode_id);
            assert_eq!(a.outcome, b.outcome, "{spec} on {}: the same walk scores the same", ep.episode_id);
            ended_early += usize::from(a.actions.len() < b.actions.len());
        }
        // The comparison means something only where the first harness did end early.
        if spec == "oracle" || spec == "lb-markov" {
            assert!(ended_early > 0, "{spec}: no episode ended early");
        }
        if spec == ignet.as_str() {
            // IG-Net embedding with its own encoder walks as the one sharing the run's
            // descriptor memo with the LB agents.
            let own = vloc::ignet::IgNetAgent::load(&ck, Default::default()).unwrap();
            let mut own = vloc::eval::nav::NavAgent { spec: spec.into(), agent: vloc::eval::nav::Driven::Robot(Box::new(own)), description: runs_on.description.clone(), probe: None, checkpoint: None };
            for (ep, &(s, g)) in sampled.set.episodes.iter().zip(&states) {
                let a = run_episode_with(&mut grid, &mut own, ep, s, g, &settings, EndRule::StepLimit);
                let b = run_episode_with(&mut grid, &mut runs_on, ep, s, g, &settings, EndRule::StepLimit);
                assert_eq!(a.actions, b.actions, "{spec} on {}: own encoder vs the shared memo", ep.episode_id);
            }
        }
    }
    // One descriptor memo for the run: the LB localizers and IG-Net embedded with the same
    // model, so the views the LB agents saw first (every start view, every goal image) cost
    // IG-Net no forward pass.
    let (hits, passes) = cx.encoder_counts();
    assert!(passes > 0 && hits > 0, "descriptor memo: {hits} hits, {passes} forward passes");
}

/// `vloc eval nav` with an environment variable set (the resume hook).
fn vloc_with(args: &[&str], env: &[(&str, &str)]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_vloc")).args(args).envs(env.iter().copied()).output().expect("run vloc")
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(|s| s.as_str()).collect()
}

/// A report file's JSON lines without their wall times.
fn rows_without_wall(p: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("wall_ms");
            v
        })
        .collect()
}

/// results.md without its "Run figures" section (wall times, memo counts, the resume line).
fn results_without_figures(out: &Path) -> String {
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    let (head, rest) = md.split_once("## Run figures").expect("a Run figures section");
    let (_, tail) = rest.split_once("## Episode set").expect("an Episode set section");
    // The command (its --out) and the run's wall time are the run's own.
    let head: String = head.lines().filter(|l| !l.starts_with("- command: ") && !l.starts_with("- code: ")).map(|l| format!("{l}\n")).collect();
    format!("{head}{tail}")
}

/// A run stopped after 7 of its 18 results (as an interruption would stop it) and run again
/// with the same command reads those 7 back, runs the other 11 and ends with the report of a
/// run never stopped (apart from wall times and the line saying it was resumed); the worker
/// count may differ between the two parts.
#[test]
fn an_interrupted_run_resumes_to_the_report_of_an_uninterrupted_one() {
    if !have_venv() || !have_weights() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let g = grid_arg();
    let args = |out: &Path, jobs: &'static str| -> Vec<String> {
        let mut a: Vec<String> = ["eval", "nav", "--env", &g, "--agents", "lb,oracle,random", "--jobs", jobs, "--out", out.to_str().unwrap()].iter().map(|s| s.to_string()).collect();
        a.extend(SMALL.iter().map(|s| s.to_string()));
        a
    };
    let reference = d.path().join("ref");
    let o = vloc_cmd(&strs(&args(&reference, "1")));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(rows_without_wall(&reference.join("episodes.jsonl")).len(), 18);

    let out = d.path().join("r");
    let partial = d.path().join("r.partial");
    let o = vloc_with(&strs(&args(&out, "2")), &[("VLOC_EVAL_STOP_AFTER", "7")]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("stopped after 7 results") && err.contains("r.partial"), "{err}");
    assert!(!out.exists(), "no report before the run ends");
    for f in ["key.json", "episodes.json", "episodes.jsonl"] {
        assert!(partial.join(f).is_file(), "{f} missing in the journal");
    }
    assert_eq!(std::fs::read_to_string(partial.join("episodes.jsonl")).unwrap().lines().count(), 7);
    assert_eq!(std::fs::read(partial.join("episodes.json")).unwrap(), std::fs::read(reference.join("episodes.json")).unwrap(), "the set is journaled first");

    let o = vloc_cmd(&strs(&args(&out, "1")));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("resuming: 7 of 18 results already done"), "{err}");
    assert!(!partial.exists(), "the journal is removed once the report is in place");
    for f in ["episodes.jsonl", "trajectories.jsonl"] {
        assert_eq!(rows_without_wall(&out.join(f)), rows_without_wall(&reference.join(f)), "{f}");
    }
    assert_eq!(std::fs::read(out.join("episodes.json")).unwrap(), std::fs::read(reference.join("episodes.json")).unwrap());
    assert_eq!(results_without_figures(&out), results_without_figures(&reference));
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("Resumed: 7 of the 18 results were read back"), "{md}");
    let summary = |p: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p.join("summary.json")).unwrap()).unwrap() };
    let (a, b) = (summary(&out), summary(&reference));
    assert_eq!(a["resumed"], serde_json::json!({"results": 7, "of": 18}));
    assert!(b["resumed"].is_null());
    assert_eq!(a["agents"].as_array().unwrap().len(), 3);
    for k in ["settings", "episodes", "training_overlap", "agent_descriptions", "notes"] {
        let (mut x, mut y) = (a[k].clone(), b[k].clone());
        for v in [&mut x, &mut y] {
            if let Some(m) = v.as_object_mut() {
                m.remove("sampling_s");
            }
        }
        assert_eq!(x, y, "summary.json {k}");
    }
}

/// A partial run with other settings is kept and refused (exit 2, naming the field), and
/// `--force` discards it and starts over.
#[test]
fn a_partial_run_with_other_settings_is_refused_and_force_starts_over() {
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let g = grid_arg();
    let out = d.path().join("r");
    let partial = d.path().join("r.partial");
    let out_s = out.to_str().unwrap().to_string();
    let args = |steps: &'static str, agents: &'static str, extra: &[&'static str]| -> Vec<String> {
        let mut a: Vec<String> = ["eval", "nav", "--env", &g, "--agents", agents, "--protocol", "ignet", "--episodes", "2", "--success-radius", "1", "--bin-edges", "2,4,6"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.extend(["--max-steps", steps, "--out", &out_s].iter().map(|s| s.to_string()));
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let o = vloc_with(&strs(&args("40", "oracle,random", &[])), &[("VLOC_EVAL_STOP_AFTER", "3")]);
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
    let journal = std::fs::read(partial.join("episodes.jsonl")).unwrap();
    assert_eq!(String::from_utf8_lossy(&journal).lines().count(), 3);
    for (steps, agents, field) in [("30", "oracle,random", "settings.max_steps"), ("40", "random,oracle", "agents")] {
        let o = vloc_cmd(&strs(&args(steps, agents, &[])));
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(field) && err.contains("--force") && err.contains("r.partial"), "expected '{field}' in: {err}");
        assert_eq!(std::fs::read(partial.join("episodes.jsonl")).unwrap(), journal, "the partial run is kept untouched");
        assert!(!out.exists());
    }
    let o = vloc_cmd(&strs(&args("30", "oracle,random", &["--force"])));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("resuming"), "{err}");
    assert!(!partial.exists());
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["settings"]["max_steps"], 30);
    assert!(summary["resumed"].is_null(), "a forced run starts over");
    assert!(rows_without_wall(&out.join("episodes.jsonl")).iter().all(|r| r["steps"].as_u64().unwrap() <= 30));
}

/// Episodes on several workers (each with its own environment and agents, the localizer memo
/// shared) give the results of one worker, result for result, in the same order.
#[test]
fn several_workers_give_the_results_of_one() {
    if !have_venv() || !have_weights() {
        return;
    }
    let agents = ["lb", "lb-markov", "oracle", "random"];
    let mut one = config(small_ignet(), &agents);
    one.jobs = 1;
    let mut three = config(small_ignet(), &agents);
    three.jobs = 3;
    let a = run(env(), &one).unwrap();
    let b = run(env(), &three).unwrap();
    assert_eq!(a.results.len(), 36);
    assert_eq!((a.jobs, b.jobs), (1, 3));
    assert_eq!(timeless(&a.results), timeless(&b.results), "--jobs 3 differs from --jobs 1");
    // The random walker's walks differ between episodes (seeded per episode, not per run).
    let walks: Vec<_> = a.results.iter().filter(|r| r.agent == "random").map(|r| r.actions.clone()).collect();
    assert!(walks.windows(2).any(|w| w[0] != w[1]));
    let lb = |r: &vloc::eval::nav::NavRun| r.timing.iter().find(|t| t.agent == "lb").unwrap().memo.unwrap();
    let (ma, mb) = (lb(&a), lb(&b));
    assert_eq!(ma.hits + ma.misses, mb.hits + mb.misses, "the same localizer calls, wherever they ran");
}
