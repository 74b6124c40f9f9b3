//! Freedoom environment: the export against the live engine.
//!
//! Needs the repo's `.venv` with vizdoom (`./setup.sh`). Without it these tests fail under CI
//! (the `CI` variable is set) and are skipped with a note otherwise.

use crate::fixtures::{have_venv, shared, small_export};
use vloc::dataset::export::ExportDir;
use vloc::dataset::PosedImageSet;
use vloc::env::{DoomEnv, DoomOptions, Env, EnvError, GridEnv};
use vloc::geometry::Action;

fn live() -> DoomEnv {
    DoomEnv::spawn(&DoomOptions::default()).expect("sidecar")
}

#[test]
fn small_export_is_complete_and_valid() {
    if !have_venv() {
        return;
    }
    let e = ExportDir::open(shared()).unwrap();
    assert_eq!(e.states.len(), 240);
    assert_eq!(e.meta.counts.states, 240);
    assert_eq!(e.meta.format, "vloc-doom-export/1");
    // Turns are always valid; forward/backward edges exist but not everywhere.
    let fwd = e.transitions.iter().filter(|t| t[0] >= 0).count();
    assert!(fwd > 100 && fwd < 240, "forward edges {fwd}");
    for (s, t) in e.transitions.iter().enumerate() {
        assert!(t[2] >= 0 && t[3] >= 0, "state {s}: turns must be valid");
    }
    let tr = e.trajectories().unwrap();
    assert_eq!(tr.len(), 4);
    for t in &tr {
        // Each expert step follows the transition table and reaches the goal cell.
        for w in t.steps.windows(2) {
            assert_eq!(e.next(w[0].state, w[0].action.unwrap()), Some(w[1].state));
        }
        assert!(t.goal().action.is_none());
        assert!(e.root.join("offline").join(&t.goal().image).is_file());
    }
    for dir in ["grid", "loc", "offline/positions"] {
        let (set, rep) = PosedImageSet::check(&e.root.join(dir)).unwrap();
        assert!(!set.entries.is_empty());
        assert_eq!((rep.min_width, rep.max_width, rep.min_height), (224, 224, 224), "{dir}");
    }
    assert_eq!(e.loc_set().unwrap().entries.len(), 30);
    let sm = std::fs::read_to_string(e.root.join("static-map/map.yaml")).unwrap();
    assert!(sm.contains("mode: trinary") && sm.contains("resolution: 1"), "{sm}");
    let pgm = std::fs::read(e.root.join("static-map/map.pgm")).unwrap();
    let free = pgm.iter().rev().take((e.meta.grid.cols * e.meta.grid.rows) as usize).filter(|&&v| v == 254).count();
    assert_eq!(free, 60);
}

#[test]
fn exported_transitions_replay_in_the_live_engine() {
    if !have_venv() {
        return;
    }
    let e = ExportDir::open(shared()).unwrap();
    // Every state, forward and backward.
    let rep = vloc::env::doom::replay_check(&e, 0, 0).unwrap();
    for m in &rep.mismatches {
        eprintln!("mismatch (state, action, table, live): {m:?}");
    }
    eprintln!("replay agreement {}/{} = {:.3}", rep.agree, rep.total, rep.rate());
    assert_eq!(rep.total, 480);
    assert!(rep.rate() >= 0.98, "replay agreement {}/{}", rep.agree, rep.total);
}

#[test]
fn grid_and_live_env_agree_on_blocked_moves() {
    if !have_venv() {
        return;
    }
    let mut grid = GridEnv::open(shared()).unwrap();
    let mut doom = live();
    let start = grid.export().states[0].pose;
    grid.reset(start).unwrap();
    let s = doom.reset(start).unwrap();
    assert_eq!((s.observation.width(), s.observation.height()), (224, 224));
    use Action::*;
    // Runs into walls in every direction, with turns in between.
    let mut script = Vec::new();
    for turn in [TurnLeft, TurnLeft, TurnRight, TurnLeft, TurnRight, TurnRight, TurnLeft, TurnLeft] {
        script.push(turn);
        script.extend([Forward; 10]);
        script.push(Backward);
    }
    let (mut compared, mut agree, mut blocked) = (0, 0, 0);
    for a in script {
        let g = grid.step(a).unwrap();
        let d = doom.step(a).unwrap();
        // Moves that leave the exported region have no grid counterpart: not compared.
        let left_region = !d.blocked && grid.export().state_of_pose(&d.pose).is_none();
        if !left_region {
            compared += 1;
            agree += usize::from(g.blocked == d.blocked);
            blocked += usize::from(g.blocked);
            if g.blocked != d.blocked {
                eprintln!("{a}: grid blocked {} live blocked {} at {}", g.blocked, d.blocked, d.pose);
            }
        }
        // The live agent drifts ~2.4 cm per step (the engine's rest point): re-sync when apart.
        if left_region || d.pose.planar_distance(&g.pose) > 0.1 || d.pose.yaw_error(&g.pose) > 1e-3 {
            doom.reset(g.pose).unwrap();
        }
    }
    eprintln!("blocked agreement {agree}/{compared} ({blocked} blocked in the grid)");
    assert!(compared >= 30 && blocked >= 3, "the script must exercise blocked moves: {compared} compared, {blocked} blocked");
    assert_eq!(agree, compared, "grid and live disagree on blocked moves");
    // Observations are real renders: a turn changes the picture.
    let before = doom.observation().clone();
    doom.step(TurnLeft).unwrap();
    assert_ne!(before.as_raw(), doom.observation().as_raw());
}

#[test]
fn export_is_deterministic_under_a_fixed_seed() {
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    // One seed, one engine or three (the transitions' probes and the renders at known poses
    // split over three games): the same export, byte for byte, images included.
    let run = |sub: &str, seed, engines, grid| {
        let mut o = small_export(&d.path().join(sub), seed, 40, grid);
        o.engines = engines;
        vloc::env::doom::export(&o).unwrap();
        o.out
    };
    let (a, b, c) = (run("a", 5, 1, true), run("b", 5, 3, true), run("c", 6, 1, false));
    fn files(root: &std::path::Path, dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                files(root, &p, out);
            } else if p.file_name().unwrap() != "meta.json" {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    let (mut fa, mut fb) = (Vec::new(), Vec::new());
    files(&a, &a, &mut fa);
    files(&b, &b, &mut fb);
    fa.sort();
    fb.sort();
    assert_eq!(fa, fb, "the same files");
    let jpegs = fa.iter().filter(|f| f.extension().is_some_and(|e| e == "jpg")).count();
    assert!(jpegs >= 160 + 10, "grid, trajectory and position images compared: {jpegs}");
    for f in &fa {
        assert_eq!(std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap(), "{} differs under one seed", f.display());
    }
    let engines = |dir: &std::path::Path| -> serde_json::Value {
        let m: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
        m["engines"].clone()
    };
    assert_eq!(engines(&a), serde_json::json!({"transitions": 1, "rendering": 1}));
    assert_eq!(engines(&b), serde_json::json!({"transitions": 3, "rendering": 3}));
    // The seed matters (so the comparison above can fail).
    assert_ne!(std::fs::read(a.join("loc/poses.csv")).unwrap(), std::fs::read(c.join("loc/poses.csv")).unwrap());
    assert!(!c.join("grid").exists(), "--no-grid-images");
}

#[test]
fn bad_export_input_is_a_clear_error() {
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let mut o = small_export(d.path(), 0, 5, false);
    o.map = "MAP99".into();
    let e = vloc::env::doom::export(&o).unwrap_err();
    assert!(matches!(e, EnvError::BadInput(_)) && e.to_string().contains("no map 'MAP99'"), "{e}");
    assert!(!o.out.exists(), "nothing half-written");
    let mut o = small_export(d.path(), 0, 5, false);
    o.cell_m = 0.3;
    let e = vloc::env::doom::export(&o).unwrap_err();
    assert!(e.to_string().contains("--cell 0.3"), "{e}");
    // The live bridge refuses a pose in the void.
    let mut env = live();
    let e = env.reset(vloc::Pose::from_degrees(-500.0, -500.0, 0.0, 0.0)).unwrap_err();
    assert!(e.to_string().contains("not a standing position"), "{e}");
}

#[test]
fn an_interrupted_export_resumes_to_the_same_export() {
    use std::os::unix::process::CommandExt;
    use std::path::{Path, PathBuf};
    let Some(py) = crate::fixtures::python() else { return };
    let d = tempfile::tempdir().unwrap();
    let script = crate::fixtures::repo().join("envs/doom/vloc_doom.py");
    let cmd = |out: &Path| {
        let mut c = std::process::Command::new(&py);
        c.arg("-u").arg(&script).arg("export").arg("--out").arg(out);
        for a in ["--max-cells", "40", "--seed", "3", "--loc-density", "0.5", "--trajectories", "12", "--positions", "200", "--engines", "2"] {
            c.arg(a);
        }
        c.arg("--static-maps").arg(d.path().join("static-maps"));
        // Small render chunks, so that a kill can fall between two of them (160 grid renders in 5).
        c.env("VLOC_EXPORT_RENDER_CHUNK", "32");
        c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped());
        c
    };
    let a = d.path().join("a");
    let o = cmd(&a).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Killed with SIGKILL (the sidecar with its games, as a crash would) at a point given by its
    // transitions checkpoint (written after every BFS level here) and the journal of finished
    // render chunks; the finished part stays in the hidden directory.
    let chunks_done = |partial: &Path| std::fs::read_to_string(partial.join("rendered.jsonl")).map(|t| t.lines().filter(|l| l.contains("grid_images")).count()).unwrap_or(0);
    let interrupt = |name: &str, done: bool, rendering: bool| -> PathBuf {
        let out = d.path().join(name);
        let partial = d.path().join(format!(".vloc-export-{name}.partial"));
        let mut c = cmd(&out);
        c.env("VLOC_EXPORT_CHECKPOINT_SECS", "0");
        let mut child = c.process_group(0).spawn().unwrap();
        let t0 = std::time::Instant::now();
        loop {
            let ck = std::fs::read(partial.join("transitions.json")).ok().and_then(|v| serde_json::from_slice::<serde_json::Value>(&v).ok());
            if ck.is_some_and(|v| v["done"] == done) && (!rendering || chunks_done(&partial) >= 2) {
                break;
            }
            assert!(t0.elapsed().as_secs() < 300 && child.try_wait().unwrap().is_none(), "{name}: no checkpoint with done = {done}");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        unsafe {
            libc::kill(-(child.id() as i32), libc::SIGKILL);
        }
        child.wait().unwrap();
        assert!(!out.exists() && partial.is_dir(), "{name}: the kill left the partial export, and no export");
        if rendering {
            // Other settings do not discard it unasked.
            let mut other = cmd(&out);
            other.arg("--trajectories").arg("13");
            let o = other.output().unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(!o.status.success() && err.contains("an interrupted export with other settings (trajectories)") && err.contains("--force"), "{name}: {err}");
            assert!(partial.join("transitions.json").is_file() && chunks_done(&partial) >= 2, "{name}: the refused run left the partial export as it was");
        }
        // The same command resumes.
        let kept = chunks_done(&partial);
        let o = cmd(&out).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        let said = if done { "resuming MAP01: the transitions of" } else { "resuming MAP01: the transitions from" };
        assert!(o.status.success() && err.contains(said), "{name}: {err}");
        if rendering {
            let said = format!("resuming grid_images: {kept} of 5 chunks of 32 renders kept");
            assert!(err.contains(&said), "{name}: no '{said}' in {err}");
        }
        assert!(!partial.exists());
        out
    };
    // b: between the transitions and what follows; c: in the middle of the transitions; d: once
    // some grid images are rendered (the resumed run keeps the finished chunks).
    let (b, c, dd) = (interrupt("b", true, false), interrupt("c", false, false), interrupt("d", true, true));
    fn files(root: &Path) -> Vec<PathBuf> {
        let mut v = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(p) = stack.pop() {
            for e in std::fs::read_dir(&p).unwrap() {
                let e = e.unwrap().path();
                if e.is_dir() {
                    stack.push(e);
                } else {
                    v.push(e.strip_prefix(root).unwrap().to_path_buf());
                }
            }
        }
        v.sort();
        v
    }
    let fa = files(&a);
    assert!(fa.iter().filter(|f| f.extension().is_some_and(|x| x == "jpg")).count() > 160, "grid, walk and trajectory images");
    for (f, other) in fa.iter().flat_map(|f| [(f, &b), (f, &c), (f, &dd)]) {
        assert_eq!(files(other), fa);
        let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(other.join(f)).unwrap());
        if f == Path::new("meta.json") {
            // The same but for the stage times.
            let strip = |v: &[u8]| {
                let mut m: serde_json::Value = serde_json::from_slice(v).unwrap();
                m.as_object_mut().unwrap().remove("seconds");
                m
            };
            assert_eq!(strip(&x), strip(&y));
        } else {
            assert!(x == y, "{} differs after the resume in {}", f.display(), other.display());
        }
    }
}

/// A new export is indexed while it renders its trajectories and positions; the index is saved
/// with the final path of the database (not the hidden build directory's), is the one a later
/// run reuses, and equals an index built from the finished export.
#[test]
fn a_new_export_is_indexed_while_its_last_stages_render() {
    use vloc::pipeline::{ensure_export_and_index, ensure_index, ExportRequest, ExportSettings, Made};
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let req = ExportRequest {
        wad: "freedoom2".into(),
        map: "MAP01".into(),
        out: d.path().join("export"),
        settings: ExportSettings { max_cells: 24, seed: 3, loc_density: 0.5, ..ExportSettings::default() },
        static_maps: d.path().join("static-maps"),
        force: false,
        progress: false,
    };
    // Under a directory that does not exist yet (as `vloc demo --index-dir NEW`).
    let dir = d.path().join("indexes").join("freedoom2-map01");
    let model = vloc::features::DEFAULT_MODEL;
    let r = ensure_export_and_index(&req, &dir, model, false).unwrap();
    assert!(r.overlapped, "built during the export");
    assert!(matches!(r.made, Made::Built { .. }) && matches!(r.index_made, Made::Built { .. }));
    let loc = std::fs::canonicalize(req.out.join("loc")).unwrap();
    let info = r.index.meta.dataset.clone().unwrap();
    assert_eq!(info.path, loc.display().to_string());
    let set = r.export.loc_set().unwrap();
    assert_eq!(r.index.len(), set.entries.len());
    // What a later command finds: the same index, recognised as built from this export.
    let (again, made, _) = ensure_index(&set, &dir, model, true, false, false).unwrap();
    assert_eq!(made, Made::Reused);
    assert_eq!(again.descriptors(), r.index.descriptors());
    // The same descriptors as an index built from the finished export.
    let extractor = vloc::features::load(model, None).unwrap();
    let fresh = vloc::index::build_from_set(&set, extractor.as_ref(), &vloc::index::BuildOptions { progress: false, ..Default::default() }).unwrap();
    assert_eq!(fresh.descriptors(), r.index.descriptors());
    assert_eq!(fresh.entries().iter().map(|e| &e.image).collect::<Vec<_>>(), r.index.entries().iter().map(|e| &e.image).collect::<Vec<_>>());
    // Run again: both reused, nothing rebuilt.
    let r2 = ensure_export_and_index(&req, &dir, model, false).unwrap();
    assert!(!r2.overlapped && r2.made == Made::Reused && r2.index_made == Made::Reused);
}
