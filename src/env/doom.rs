//! `DoomEnv`: the live Freedoom/ViZDoom bridge, and `export`, which runs the sidecar's export.
//!
//! The sidecar `envs/doom/vloc_doom.py` is embedded in the binary and written to a temp file at
//! start, so only a Python with `vizdoom` is needed: `VLOC_PYTHON`, else `./.venv/bin/python`,
//! else the source checkout's `.venv/bin/python` (the one `./setup.sh` creates).
//!
//! Serve protocol (`vloc-doom-serve/1`, one JSON object per line; documented in
//! envs/doom/README.md): the sidecar first prints a `hello` line; requests are `{"cmd":"reset",
//! "x","y","yaw_deg"}`, `{"cmd":"step","action":"forward"}`, `{"cmd":"observe"}`, `{"cmd":"close"}`
//! (optional `"image": false` skips the render); answers are `{"ok":true,"x","y","z","yaw_deg",
//! "blocked","image":"<base64 PNG 224x224>"}` or `{"ok":false,"error":"..."}`.

use crate::dataset::layout;
use super::{Env, EnvError, Step};
use crate::geometry::{Action, Pose};
use base64::Engine as _;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex};

/// The sidecar's source, embedded so the binary works from any directory.
pub const SIDECAR_SOURCE: &str = include_str!("../../envs/doom/vloc_doom.py");
pub const SERVE_PROTOCOL: &str = "vloc-doom-serve/1";
const SETUP_HINT: &str = "run ./setup.sh in the vloc checkout (it creates .venv with envs/doom/requirements.txt), or set VLOC_PYTHON to a Python that has vizdoom";

/// The Python interpreter for the sidecar.
pub fn python_path() -> Result<PathBuf, EnvError> {
    if let Some(p) = std::env::var_os("VLOC_PYTHON") {
        return Ok(PathBuf::from(p));
    }
    let candidates = [PathBuf::from(".venv/bin/python"), Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python")];
    candidates.iter().find(|p| p.exists()).cloned().ok_or_else(|| {
        EnvError::SetUp(format!(
            "no Python venv for the Freedoom sidecar (looked for {}): {SETUP_HINT}",
            candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        ))
    })
}

struct Sidecar {
    child: Child,
    _dir: tempfile::TempDir,
    stderr: Arc<Mutex<Vec<String>>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

/// Start the sidecar with `role` and `args`; stderr lines go to `on_stderr` (kept, last 50, for errors).
fn spawn(role: &str, args: &[String], on_stderr: Box<dyn Fn(&str) + Send>) -> Result<Sidecar, EnvError> {
    let python = python_path()?;
    let dir = tempfile::tempdir()?;
    let script = dir.path().join("vloc_doom.py");
    std::fs::write(&script, SIDECAR_SOURCE)?;
    let mut child = Command::new(&python)
        .arg("-u")
        .arg(&script)
        .arg(role)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| EnvError::SetUp(format!("cannot start the Freedoom sidecar with {}: {e}: {SETUP_HINT}", python.display())))?;
    let stderr = Arc::new(Mutex::new(Vec::new()));
    let keep = stderr.clone();
    let pipe = child.stderr.take().expect("piped");
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(pipe).lines().map_while(Result::ok) {
            on_stderr(&line);
            let mut k = keep.lock().expect("stderr log");
            k.push(line);
            if k.len() > 50 {
                k.remove(0);
            }
        }
    });
    Ok(Sidecar { child, _dir: dir, stderr, reader: Some(reader) })
}

impl Sidecar {
    /// Wait for exit and turn a failure into an error carrying the sidecar's own message.
    fn finish(&mut self) -> Result<(), EnvError> {
        let status = self.child.wait()?;
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        if status.success() {
            return Ok(());
        }
        Err(self.failure(status.code()))
    }

    fn failure(&self, code: Option<i32>) -> EnvError {
        let log = self.stderr.lock().expect("stderr log").clone();
        let tail: Vec<&String> = log.iter().filter(|l| !l.starts_with("progress ")).collect();
        let msg = tail.iter().rev().find(|l| l.starts_with("error: ")).map(|l| l["error: ".len()..].to_string());
        match (code, msg) {
            (Some(3), _) => EnvError::SetUp(format!("the Freedoom sidecar's Python has no vizdoom: {SETUP_HINT}")),
            (Some(2), Some(m)) => EnvError::BadInput(m),
            (_, Some(m)) => EnvError::Sidecar(format!("Freedoom sidecar: {m}")),
            (c, None) => EnvError::Sidecar(format!(
                "Freedoom sidecar exited with {c:?}; its last output:\n{}",
                tail.iter().rev().take(15).rev().map(|s| s.as_str()).collect::<Vec<_>>().join("\n")
            )),
        }
    }
}

/// Options of `vloc doom export` (mirrors the sidecar's `export` flags).
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub wad: String,
    pub map: String,
    pub out: PathBuf,
    pub cell_m: f64,
    pub seed: u64,
    pub max_cells: usize,
    pub monsters: bool,
    pub original: bool,
    pub no_grid_images: bool,
    pub loc_density: f64,
    pub trajectories: usize,
    pub positions: usize,
    pub static_maps: PathBuf,
    pub name: Option<String>,
    pub force: bool,
    /// Game processes for the transitions stage's probes (0 = one per CPU this process may use).
    /// The export is the same for every value; only the static copy is probed in parallel.
    pub engines: usize,
    /// Show indicatif progress bars (else the sidecar's progress lines are dropped).
    pub progress: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            wad: layout::DEFAULT_WAD.into(),
            map: layout::DEFAULT_MAP.into(),
            out: PathBuf::from(layout::DATA_DIR).join(layout::DEFAULT_SCENE),
            cell_m: 1.0,
            seed: 0,
            max_cells: 0,
            monsters: false,
            original: false,
            no_grid_images: false,
            loc_density: 1.0,
            trajectories: 200,
            positions: 2000,
            static_maps: PathBuf::from(layout::STATIC_MAPS_DIR),
            name: None,
            force: false,
            engines: 0,
            progress: true,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExportSummary {
    pub out: String,
    pub static_map: String,
    pub counts: serde_json::Map<String, serde_json::Value>,
    pub walkable_area_m2: f64,
    pub seconds: serde_json::Map<String, serde_json::Value>,
}

impl ExportSummary {
    /// Total images written.
    pub fn images(&self) -> u64 {
        ["loc_images", "grid_images", "trajectory_images", "positions"]
            .iter()
            .filter_map(|k| self.counts.get(*k).and_then(|v| v.as_u64()))
            .sum()
    }
}

/// `n` engines, or one per CPU this process may use for 0.
pub fn engines(n: usize) -> usize {
    if n > 0 {
        n
    } else {
        std::thread::available_parallelism().map_or(1, |c| c.get())
    }
}

/// Run the sidecar's export; its progress lines drive progress bars on stderr.
pub fn export(o: &ExportOptions) -> Result<ExportSummary, EnvError> {
    export_notify(o, None)
}

/// [`export`], sending `loc_ready` the path of the finished localization set (`loc/` inside the
/// export's hidden build directory, renamed into place when the export ends) as soon as its
/// last image and `poses.csv` are written, while the trajectories and positions still render.
pub fn export_notify(o: &ExportOptions, loc_ready: Option<std::sync::mpsc::Sender<PathBuf>>) -> Result<ExportSummary, EnvError> {
    let mut args: Vec<String> = vec![
        "--wad".into(),
        o.wad.clone(),
        "--map".into(),
        o.map.clone(),
        "--out".into(),
        o.out.display().to_string(),
        "--cell".into(),
        o.cell_m.to_string(),
        "--seed".into(),
        o.seed.to_string(),
        "--max-cells".into(),
        o.max_cells.to_string(),
        "--loc-density".into(),
        o.loc_density.to_string(),
        "--trajectories".into(),
        o.trajectories.to_string(),
        "--positions".into(),
        o.positions.to_string(),
        "--static-maps".into(),
        o.static_maps.display().to_string(),
        "--engines".into(),
        engines(o.engines).to_string(),
    ];
    for (flag, on) in [("--monsters", o.monsters), ("--original", o.original), ("--no-grid-images", o.no_grid_images), ("--force", o.force)] {
        if on {
            args.push(flag.into());
        }
    }
    if let Some(n) = &o.name {
        args.extend(["--name".into(), n.clone()]);
    }
    let show = o.progress;
    let bar: Mutex<Option<(String, indicatif::ProgressBar)>> = Mutex::new(None);
    let loc_ready = Mutex::new(loc_ready);
    let on_line = move |line: &str| {
        if let Some(path) = line.strip_prefix("stage-done loc ") {
            if let Some(tx) = loc_ready.lock().expect("sender").take() {
                // A receiver that has gone away only means nobody waits for it.
                let _ = tx.send(PathBuf::from(path.trim_end()));
            }
            return;
        }
        let mut it = line.split_whitespace();
        if it.next() == Some("progress") {
            if !show {
                return;
            }
            let (Some(stage), Some(done), Some(total)) = (it.next(), it.next(), it.next()) else { return };
            let (Ok(done), Ok(total)) = (done.parse::<u64>(), total.parse::<u64>()) else { return };
            let mut b = bar.lock().expect("bar");
            if b.as_ref().is_none_or(|(s, _)| s != stage) {
                if let Some((_, old)) = b.take() {
                    old.finish();
                }
                *b = Some((stage.to_string(), crate::util::progress(total, stage)));
            }
            let (_, pb) = b.as_ref().expect("set");
            pb.set_length(total.max(done));
            pb.set_position(done);
        } else if !line.starts_with("error: ") {
            // The error line comes back as the returned error: do not print it twice.
            eprintln!("{line}");
        }
    };
    let mut sc = spawn("export", &args, Box::new(on_line))?;
    drop(sc.child.stdin.take());
    let mut out = String::new();
    std::io::Read::read_to_string(&mut sc.child.stdout.take().expect("piped"), &mut out)?;
    sc.finish()?;
    let last = out.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("");
    let summary = serde_json::from_str(last).map_err(|e| EnvError::Sidecar(format!("export summary '{last}': {e}")))?;
    // The localization database is an RGB-D set: its camera file comes from meta.json.
    crate::dataset::export::ExportDir::open(&o.out)?.write_loc_camera()?;
    Ok(summary)
}

/// Options of the live bridge.
#[derive(Debug, Clone)]
pub struct DoomOptions {
    pub wad: String,
    pub map: String,
    /// The untouched map (closed doors, specials) instead of the static copy.
    pub original: bool,
    pub monsters: bool,
    /// Forward/backward step length (metres): MOVE_FORWARD held for the tics of this distance.
    pub step_m: f64,
    pub turn_deg: f64,
    /// A step is `blocked` unless it rests within this of the nominal target (default step/2).
    pub tol_m: Option<f64>,
    pub seed: u64,
}

impl Default for DoomOptions {
    fn default() -> Self {
        Self { wad: "freedoom2".into(), map: "MAP01".into(), original: false, monsters: false, step_m: 1.0, turn_deg: 90.0, tol_m: None, seed: 0 }
    }
}

#[derive(Deserialize)]
struct Reply {
    ok: bool,
    #[serde(default)]
    error: Option<String>,
    #[serde(default)]
    x: f64,
    #[serde(default)]
    y: f64,
    #[serde(default)]
    z: f64,
    #[serde(default)]
    yaw_deg: f64,
    #[serde(default)]
    blocked: bool,
    #[serde(default)]
    image: Option<String>,
}

/// The live ViZDoom environment (continuous motion with the engine's physics).
pub struct DoomEnv {
    sc: Sidecar,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    /// The sidecar's hello line (versions, step, turn, image size).
    pub hello: serde_json::Value,
    obs: RgbImage,
    pose: Pose,
    closed: bool,
}

impl DoomEnv {
    pub fn spawn(o: &DoomOptions) -> Result<Self, EnvError> {
        let mut args: Vec<String> = vec![
            "--wad".into(),
            o.wad.clone(),
            "--map".into(),
            o.map.clone(),
            "--step-m".into(),
            o.step_m.to_string(),
            "--turn-deg".into(),
            o.turn_deg.to_string(),
            "--seed".into(),
            o.seed.to_string(),
        ];
        if let Some(t) = o.tol_m {
            args.extend(["--tol-m".into(), t.to_string()]);
        }
        if o.original {
            args.push("--original".into());
        }
        if o.monsters {
            args.push("--monsters".into());
        }
        let mut sc = spawn("serve", &args, Box::new(|_| {}))?;
        let stdin = sc.child.stdin.take().expect("piped");
        let mut stdout = BufReader::new(sc.child.stdout.take().expect("piped"));
        let mut line = String::new();
        stdout.read_line(&mut line)?;
        if line.trim().is_empty() {
            let code = sc.child.wait()?.code();
            if let Some(r) = sc.reader.take() {
                let _ = r.join();
            }
            return Err(sc.failure(code));
        }
        let hello: serde_json::Value =
            serde_json::from_str(&line).map_err(|e| EnvError::Sidecar(format!("sidecar hello '{}': {e}", line.trim())))?;
        if hello.get("hello").and_then(|v| v.as_str()) != Some(SERVE_PROTOCOL) {
            return Err(EnvError::Sidecar(format!("sidecar hello '{}': expected protocol {SERVE_PROTOCOL}", line.trim())));
        }
        Ok(Self { sc, stdin, stdout, hello, obs: RgbImage::new(1, 1), pose: Pose::new(0.0, 0.0, 0.0, 0.0), closed: false })
    }

    fn call(&mut self, req: serde_json::Value) -> Result<Step, EnvError> {
        if self.closed {
            return Err(EnvError::Sidecar("the Freedoom sidecar is closed".into()));
        }
        writeln!(self.stdin, "{req}")?;
        self.stdin.flush()?;
        let mut line = String::new();
        self.stdout.read_line(&mut line)?;
        if line.trim().is_empty() {
            self.closed = true;
            let code = self.sc.child.wait()?.code();
            return Err(self.sc.failure(code));
        }
        let r: Reply = serde_json::from_str(&line).map_err(|e| EnvError::Sidecar(format!("sidecar reply: {e}")))?;
        if !r.ok {
            return Err(EnvError::BadInput(r.error.unwrap_or_else(|| "sidecar refused the request".into())));
        }
        self.pose = Pose::from_degrees(r.x, r.y, r.z, r.yaw_deg);
        if let Some(b64) = r.image {
            let png = base64::engine::general_purpose::STANDARD
                .decode(b64.as_bytes())
                .map_err(|e| EnvError::Sidecar(format!("sidecar image: bad base64: {e}")))?;
            self.obs = crate::imageio::decode_image(&png, crate::imageio::FILE_MAX_PIXELS)
                .map_err(|e| EnvError::Sidecar(format!("sidecar image: {e}")))?;
        }
        Ok(Step { observation: self.obs.clone(), pose: self.pose, blocked: r.blocked })
    }

    /// `reset` without rendering (the returned observation is the previous one): for replays.
    pub fn reset_pose_only(&mut self, pose: Pose) -> Result<Step, EnvError> {
        self.call(serde_json::json!({"cmd": "reset", "x": pose.x, "y": pose.y, "yaw_deg": pose.yaw_deg(), "image": false}))
    }

    /// `step` without rendering.
    pub fn step_pose_only(&mut self, action: Action) -> Result<Step, EnvError> {
        self.call(serde_json::json!({"cmd": "step", "action": action.as_str(), "image": false}))
    }

    /// Re-render the current pose.
    pub fn observe(&mut self) -> Result<Step, EnvError> {
        self.call(serde_json::json!({"cmd": "observe"}))
    }

    pub fn close(mut self) -> Result<(), EnvError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), EnvError> {
        if !self.closed {
            self.closed = true;
            let _ = writeln!(self.stdin, "{}", serde_json::json!({"cmd": "close"}));
            let _ = self.stdin.flush();
        }
        self.sc.finish()
    }
}

impl Drop for DoomEnv {
    fn drop(&mut self) {
        if !self.closed {
            let _ = self.shutdown();
        }
    }
}

impl Env for DoomEnv {
    fn reset(&mut self, pose: Pose) -> Result<Step, EnvError> {
        self.call(serde_json::json!({"cmd": "reset", "x": pose.x, "y": pose.y, "yaw_deg": pose.yaw_deg()}))
    }

    fn step(&mut self, action: Action) -> Result<Step, EnvError> {
        self.call(serde_json::json!({"cmd": "step", "action": action.as_str()}))
    }

    fn observation(&self) -> &RgbImage {
        &self.obs
    }

    fn true_pose(&self) -> Pose {
        self.pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_python_names_the_setup_command() {
        // A path that does not exist: spawning fails with the set-up hint.
        let err = {
            let _g = ENV_LOCK.lock().unwrap();
            std::env::set_var("VLOC_PYTHON", "/nonexistent/python-for-vloc");
            let r = DoomEnv::spawn(&DoomOptions::default());
            std::env::remove_var("VLOC_PYTHON");
            r.err().expect("spawn must fail")
        };
        let msg = err.to_string();
        assert!(matches!(err, EnvError::SetUp(_)) && msg.contains("./setup.sh"), "{msg}");
    }

    static ENV_LOCK: Mutex<()> = Mutex::new(());

    #[test]
    fn embedded_sidecar_is_the_source_file() {
        let on_disk = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("envs/doom/vloc_doom.py")).unwrap();
        assert_eq!(on_disk, SIDECAR_SOURCE);
        assert!(SIDECAR_SOURCE.contains(SERVE_PROTOCOL));
    }
}

/// The outcome of [`replay_check`].
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub total: usize,
    pub agree: usize,
    /// (state, action, table's next state, live next state) of each disagreement.
    pub mismatches: Vec<(usize, String, Option<usize>, Option<usize>)>,
    pub seconds: f64,
}

impl ReplayReport {
    pub fn rate(&self) -> f64 {
        if self.total == 0 { 1.0 } else { self.agree as f64 / self.total as f64 }
    }
}

/// Replay `samples` random (state, forward/backward) pairs of an export in the live engine
/// (warp to the state, one step, map the rest pose back to a state; `blocked` or a cell outside
/// the export = -1) and count how many land where the transitions table says. `samples = 0`
/// replays every state with both actions.
pub fn replay_check(
    export: &crate::dataset::export::ExportDir,
    samples: usize,
    seed: u64,
) -> Result<ReplayReport, EnvError> {
    use rand::{Rng, SeedableRng};
    let t0 = std::time::Instant::now();
    let o = DoomOptions {
        wad: export.meta.wad.clone(),
        map: export.meta.map.clone(),
        original: export.meta.options.get("original").and_then(|v| v.as_bool()).unwrap_or(false),
        step_m: export.meta.cell_m,
        tol_m: export.meta.options.get("tolerance_cells").and_then(|v| v.as_f64()).map(|t| t * export.meta.cell_m),
        ..DoomOptions::default()
    };
    let mut env = DoomEnv::spawn(&o)?;
    let pairs: Vec<(usize, Action)> = if samples == 0 {
        (0..export.states.len()).flat_map(|s| [(s, Action::Forward), (s, Action::Backward)]).collect()
    } else {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..samples)
            .map(|_| (rng.random_range(0..export.states.len()), if rng.random_bool(0.5) { Action::Forward } else { Action::Backward }))
            .collect()
    };
    let pb = crate::util::progress(pairs.len() as u64, "replay");
    let mut rep = ReplayReport { total: 0, agree: 0, mismatches: Vec::new(), seconds: 0.0 };
    for (s, a) in pairs {
        env.reset_pose_only(export.states[s].pose)?;
        let st = env.step_pose_only(a)?;
        let live = if st.blocked { None } else { export.state_of_pose(&st.pose) };
        let table = export.next(s, a);
        rep.total += 1;
        if live == table {
            rep.agree += 1;
        } else {
            rep.mismatches.push((s, a.as_str().to_string(), table, live));
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    env.close()?;
    rep.seconds = t0.elapsed().as_secs_f64();
    Ok(rep)
}
