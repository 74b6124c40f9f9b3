//! The RL rows end to end on the small shared export: a region cut out of it, `vloc train a2c`
//! and `vloc train a2c-multi` with small budgets, and `vloc eval nav --targets-from` with
//! Rosano et al.'s table by target distance. Needs `.venv` (the export) and the
//! EfficientNet-Lite0 weights (the state features).

use crate::fixtures::{have_venv, have_weights, shared, vloc_text};

#[test]
fn train_and_evaluate_the_rl_agents_on_a_region() {
    if !have_venv() || !have_weights() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let s = |p: &std::path::Path| p.display().to_string();
    let region = d.path().join("region");
    let e = vloc::dataset::export::ExportDir::open(shared()).unwrap();
    let at = format!("{},{}", e.states[0].pose.x, e.states[0].pose.y);
    let (code, out, err) = vloc_text(&["dataset", "region", "--data", &s(shared()), "--at", &at, "--states", "80", "--out", &s(&region)]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("states in"), "{out}");
    let sub = vloc::dataset::export::ExportDir::open(&region).unwrap();
    assert!(sub.states.len() >= 40 && sub.states.len() <= 120, "{} states", sub.states.len());

    let a2c = d.path().join("a2c.safetensors");
    let multi = d.path().join("multi.safetensors");
    let common = ["--data", &s(&region), "--targets", "2", "--episodes", "300", "--check-every", "100"];
    let (code, out, err) = vloc_text(&[&["train", "a2c"][..], &common, &["--out", &s(&a2c)]].concat());
    assert_eq!(code, 0, "{err}");
    assert_eq!(out.matches("stopped:").count(), 2, "one line per target: {out}");
    assert!(d.path().join("a2c.curve.png").is_file() && d.path().join("a2c.curve.csv").is_file());
    let (code, out, err) = vloc_text(&[&["train", "a2c-multi"][..], &common, &["--out", &s(&multi)]].concat());
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("A2C-multi on 2 targets"), "{out}");
    // Both trained on the same two targets (same count and seed).
    let t1: Vec<u32> = vloc::rl::training_targets(&a2c).unwrap().iter().map(|t| t.0).collect();
    let t2: Vec<u32> = vloc::rl::training_targets(&multi).unwrap().iter().map(|t| t.0).collect();
    assert_eq!(t1, t2);

    // The honest name: a3c is refused with a pointer to a2c-multi.
    let (code, _, err) = vloc_text(&[&["train", "a3c"][..], &common, &["--out", &s(&multi)]].concat());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("a2c-multi"), "{err}");

    let rep = d.path().join("rep");
    let agents = format!("a2c:{},a2c-multi:{},oracle,random", s(&a2c), s(&multi));
    let env = format!("grid:{}", s(&region));
    let (code, _, err) = vloc_text(&[
        "eval", "nav", "--env", &env, "--protocol", "rosano", "--targets-from", &s(&multi), "--trials", "2", "--max-steps", "300", "--agents", &agents, "--out", &s(&rep),
    ]);
    assert_eq!(code, 0, "{err}");
    let md = std::fs::read_to_string(rep.join("results.md")).unwrap();
    assert!(md.contains("By target distance"), "{md}");
    let row = |d: u32| md.lines().find(|l| l.starts_with(&format!("| {d} ("))).map(|l| l.split('|').map(|c| c.trim().to_string()).collect::<Vec<_>>());
    let d0 = row(0).expect("distance 0 row");
    // Cells (after the empty one before the first bar): distance, a2c, a2c-multi, oracle,
    // random, then the paper's five.
    assert!(d0[2] != "-", "A2C has models for the training targets: {d0:?}");
    assert!(d0[4].ends_with("(100)"), "the oracle reaches every goal: {d0:?}");
    let d1 = row(1).expect("distance 1 row");
    assert_eq!(d1[2], "-", "A2C has no model for other targets: {d1:?}");
    // 80 states: beside ours the rows of the paper's environment nearest in size, RSE (148).
    assert!(md.contains("Paper: RSE (148 states, 3 training targets x 3 trials"), "{md}");
    assert_eq!(d1[6], "1725.2 (44)", "the paper's RSE A3C figure beside: {d1:?}");
    assert_eq!((d1[8].as_str(), d1[9].as_str()), ("-", "653.0 (11)"), "the paper ran no LB on RSE; its RW figure beside: {d1:?}");
    let (code, _, err) = vloc_text(&["eval", "nav", "--env", &env, "--protocol", "rosano", "--agents", "a3c", "--out", &s(&d.path().join("x"))]);
    assert_eq!(code, 2, "{err}");
}
