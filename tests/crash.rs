//! Crash consistency: `vloc index build`, `vloc doom export`, `vloc train ignet` and `vloc eval
//! nav` killed with SIGKILL (the whole process group, as a crash or the OOM killer would) at
//! seeded random points of their run. After every kill the artifact is the previous one, or
//! none, or the finished new one, read back with the loaders the other commands use (never a
//! half-written one they accept); the same command afterwards finishes with the same content
//! as a run never stopped.

use crate::fixtures::{have_venv, have_weights, repo, shared};
use crate::ignet::copy_dir;
use rand::{Rng, SeedableRng};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// What an artifact holds, made comparable: (relative file, bytes) with run-specific figures
/// (timings) taken out. `None`: no artifact at that path.
type Content = Option<Vec<(String, Vec<u8>)>>;

struct Subject {
    name: &'static str,
    /// The command writing `out`; `replace`: the form that replaces an existing artifact.
    args: Box<dyn Fn(&Path, bool) -> Vec<String>>,
    /// Read the artifact back as the commands that use it do; panics on one they would accept
    /// but that is not whole.
    read: fn(&Path) -> Content,
    /// Kill points tried (the runs take from ~1 s to ~40 s).
    kills: usize,
    /// The artifact's extension when it is a file.
    ext: &'static str,
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

/// A JSON value without the keys whose values are timings of the run.
fn without_timings(v: &mut serde_json::Value) {
    // `resumed`: a report says whether its run continued an interrupted one.
    const VOLATILE: [&str; 10] = ["seconds", "wall_ms", "cpu_ms", "elapsed_s", "ms_per_step", "wall_s", "episodes_per_s", "sampling_s", "timing", "resumed"];
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|k, _| !VOLATILE.contains(&k.as_str()));
            m.values_mut().for_each(without_timings);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(without_timings),
        _ => {}
    }
}

fn json_file(p: &Path) -> Vec<u8> {
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    without_timings(&mut v);
    serde_json::to_vec(&v).unwrap()
}

fn jsonl_file(p: &Path) -> Vec<u8> {
    let text = std::fs::read_to_string(p).unwrap();
    let mut out = Vec::new();
    for l in text.lines() {
        let mut v: serde_json::Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        without_timings(&mut v);
        out.extend(serde_json::to_vec(&v).unwrap());
        out.push(b'\n');
    }
    out
}

fn files_under(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files_under(root, &p, out);
        } else {
            out.push(p.strip_prefix(root).unwrap().to_path_buf());
        }
    }
}

fn read_index(dir: &Path) -> Content {
    if !dir.exists() {
        return None;
    }
    // The loader checks every file against the sizes and sha256 in meta.json.
    let idx = vloc::index::PlaceIndex::load(dir).unwrap_or_else(|e| panic!("an index at {} that does not load: {e}", dir.display()));
    // The HNSW graph is built by parallel insertion (not reproducible bit for bit); the
    // descriptors and poses are.
    let desc: Vec<u8> = idx.descriptors().iter().flat_map(|v| v.to_le_bytes()).collect();
    Some(vec![("descriptors".into(), desc), ("poses.csv".into(), std::fs::read(dir.join("poses.csv")).unwrap())])
}

fn read_export(dir: &Path) -> Content {
    if !dir.exists() {
        return None;
    }
    vloc::dataset::export::ExportDir::open(dir).unwrap_or_else(|e| panic!("an export at {} that does not open: {e}", dir.display()));
    let mut files = Vec::new();
    files_under(dir, dir, &mut files);
    files.sort();
    Some(
        files
            .into_iter()
            .map(|f| {
                let p = dir.join(&f);
                let bytes = if f.as_os_str() == "meta.json" { json_file(&p) } else { std::fs::read(&p).unwrap() };
                (f.display().to_string(), bytes)
            })
            .collect(),
    )
}

fn read_checkpoint(path: &Path) -> Content {
    if !path.exists() {
        return None;
    }
    vloc::ignet::IgNetAgent::load(path, Default::default()).unwrap_or_else(|e| panic!("a checkpoint at {} that does not load: {e}", path.display()));
    Some(vec![("checkpoint".into(), std::fs::read(path).unwrap())])
}

fn read_report(dir: &Path) -> Content {
    if !dir.exists() {
        return None;
    }
    for f in ["results.md", "episodes.json", "trajectories.jsonl"] {
        assert!(dir.join(f).is_file(), "a report at {} without {f}", dir.display());
    }
    Some(vec![("summary.json".into(), json_file(&dir.join("summary.json"))), ("episodes.jsonl".into(), jsonl_file(&dir.join("episodes.jsonl")))])
}

/// Run `args`; with `kill_after`, SIGKILL its process group then. Returns the run's wall time
/// and whether it finished by itself (with success).
fn run(args: &[String], kill_after: Option<Duration>) -> (Duration, bool) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_vloc"));
    c.args(args).current_dir(repo()).stdout(Stdio::null()).stderr(Stdio::piped());
    let t0 = Instant::now();
    let mut child = c.process_group(0).spawn().unwrap();
    let Some(limit) = kill_after else {
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        return (t0.elapsed(), true);
    };
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return (t0.elapsed(), st.success());
        }
        if t0.elapsed() >= limit {
            // SAFETY: a plain kill(2) of the child's own process group.
            unsafe {
                libc::kill(-(child.id() as i32), libc::SIGKILL);
            }
            child.wait().unwrap();
            return (t0.elapsed(), false);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Kill points per command: the subject's own, or `VLOC_CRASH_KILLS` for a longer campaign.
fn kills(subject: &Subject) -> usize {
    std::env::var("VLOC_CRASH_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(subject.kills)
}

fn campaign(d: &Path, subject: &Subject, seed: u64) -> usize {
    let path = |tag: &str| d.join(format!("{}-{tag}{}", subject.name, subject.ext));
    let reference = path("ref");
    let (t_ref, _) = run(&(subject.args)(&reference, false), None);
    let want = (subject.read)(&reference).expect("the uninterrupted run writes its artifact");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut killed = 0;
    for k in 0..kills(subject) {
        // Every other kill point with an artifact in place (the replacing form of the command).
        let replace = k % 2 == 1;
        let out = path(&k.to_string());
        if replace {
            if reference.is_dir() {
                copy_dir(&reference, &out);
            } else {
                std::fs::copy(&reference, &out).unwrap();
            }
        }
        let args = (subject.args)(&out, replace);
        let at = t_ref.mul_f64(rng.random_range(0.02..1.0));
        let (_, finished) = run(&args, Some(at));
        killed += usize::from(!finished);
        let what = format!("{} killed at {:.2} s of {:.2} s", subject.name, at.as_secs_f64(), t_ref.as_secs_f64());
        match (subject.read)(&out) {
            None => assert!(!finished, "{what}: finished without its artifact"),
            Some(got) => assert!(got == want, "{what}: an artifact that differs from the uninterrupted run's"),
        }
        // The same command again: it resumes or redoes, and the artifact is whole.
        let again = if out.exists() { (subject.args)(&out, true) } else { args };
        run(&again, None);
        assert!((subject.read)(&out).is_some_and(|got| got == want), "{what}: the run after it differs");
        eprintln!("{what}: ok");
    }
    eprintln!("{}: {} kill points, {killed} runs killed before they finished, 0 artifacts lost or half-written", subject.name, kills(subject));
    killed
}

#[test]
fn sigkill_at_seeded_points_leaves_the_previous_artifact_or_none() {
    if !have_venv() || !have_weights() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let dp = d.path().to_path_buf();
    let data = dp.join("export");
    copy_dir(shared(), &data);
    let grid = s(&data.join("grid"));
    let data_s = s(&data);
    let sm = s(&dp.join("static-maps"));
    let subjects = vec![
        Subject {
            name: "index",
            args: Box::new(move |out, replace| {
                let mut a = strings(&["index", "build", "--images", &grid, "--out", &s(out), "--batch", "8"]);
                if replace {
                    a.push("--force".into());
                }
                a
            }),
            read: read_index,
            kills: 3,
            ext: "",
        },
        Subject {
            name: "export",
            args: Box::new(move |out, replace| {
                let mut a = strings(&["doom", "export", "--out", &s(out), "--max-cells", "24", "--seed", "3", "--loc-density", "0.5"]);
                a.extend(strings(&["--trajectories", "3", "--positions", "20", "--engines", "2", "--static-maps", &sm]));
                if replace {
                    a.push("--force".into());
                }
                a
            }),
            read: read_export,
            kills: 2,
            ext: "",
        },
        Subject {
            name: "train",
            args: {
                let data_s = data_s.clone();
                Box::new(move |out, _| strings(&["train", "ignet", "--data", &data_s, "--out", &s(out), "--epochs", "3", "--seed", "2"]))
            },
            read: read_checkpoint,
            kills: 3,
            ext: ".safetensors",
        },
        Subject {
            name: "report",
            args: Box::new(move |out, _| {
                let env = format!("grid:{data_s}");
                strings(&["eval", "nav", "--env", &env, "--agents", "oracle,random", "--out", &s(out), "--episodes", "40", "--max-steps", "60", "--protocol", "ignet", "--bin-edges", "2,4,6"])
            }),
            read: read_report,
            kills: 4,
            ext: "",
        },
    ];
    let mut total = 0;
    let mut killed = 0;
    for (i, sub) in subjects.iter().enumerate() {
        killed += campaign(&dp, sub, 100 + i as u64);
        total += kills(sub);
    }
    eprintln!("all: {total} kill points, {killed} runs killed before they finished, 0 artifacts lost or half-written");
    assert!(killed * 2 >= total, "most kill points must land inside a run: {killed} of {total}");
}
