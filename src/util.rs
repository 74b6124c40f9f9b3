//! Small shared utilities: atomic writes, hashing, progress bars.

use indicatif::{ProgressBar, ProgressStyle};
use sha2::{Digest, Sha256};
use std::io::{self, Read, Write};
use std::path::Path;

/// Write `bytes` to `path` atomically: a temp file in the same directory, fsync, rename.
/// A crash leaves either the old file or the new one, never half of either.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    // NamedTempFile is created 0600; artifacts are meant to be shared like any written file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file().set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// `safetensors::serialize` with a reproducible header. The crate takes the header metadata as a
/// `HashMap`, whose order changes from process to process, so the same weights and settings gave
/// different bytes on every run (and a different sha256 for the same checkpoint). The header is
/// re-serialised with its keys sorted (`serde_json`'s map is ordered) and padded with spaces to its
/// former length, as the format pads it; the tensors' offsets are unchanged.
pub fn safetensors_bytes<V: safetensors::View>(
    views: impl IntoIterator<Item = (String, V)>,
    meta: Option<std::collections::HashMap<String, String>>,
) -> Result<Vec<u8>, safetensors::SafeTensorError> {
    let mut bytes = safetensors::serialize(views, meta)?;
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8-byte length")) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).expect("safetensors writes JSON");
    let canon = serde_json::to_vec(&header).expect("JSON value serialises");
    if canon.len() <= n {
        bytes[8..8 + canon.len()].copy_from_slice(&canon);
        bytes[8 + canon.len()..8 + n].fill(b' ');
    }
    Ok(bytes)
}

/// Named f32 tensors on their way to a safetensors file: the one writer of the checkpoints,
/// caches and resume states, whose bytes are reproducible (see [`safetensors_bytes`]).
#[derive(Default)]
pub struct F32Tensors(Vec<(String, Vec<usize>, Vec<u8>)>);

impl F32Tensors {
    pub fn new() -> Self {
        Self::default()
    }

    /// One tensor (a shape that does not hold `values` is refused by [`F32Tensors::to_bytes`]).
    pub fn push(&mut self, name: impl Into<String>, dims: Vec<usize>, values: &[f32]) {
        self.0.push((name.into(), dims, values.iter().flat_map(|x| x.to_le_bytes()).collect()));
    }

    /// Every variable of `varmap` under its own name, in name order.
    pub fn push_varmap(&mut self, varmap: &candle_nn::VarMap) -> candle_core::Result<()> {
        let data = varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for n in names {
            let t = data[n].as_tensor();
            self.push(n.clone(), t.dims().to_vec(), &t.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(())
    }

    /// The safetensors file with `meta` in its header.
    pub fn to_bytes(&self, meta: std::collections::HashMap<String, String>) -> Result<Vec<u8>, String> {
        let views: Vec<(String, safetensors::tensor::TensorView)> = self
            .0
            .iter()
            .map(|(n, s, b)| Ok((n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).map_err(|e| format!("tensor '{n}': {e}"))?)))
            .collect::<Result<_, String>>()?;
        safetensors_bytes(views, Some(meta)).map_err(|e| e.to_string())
    }
}

/// Hex sha256 of a file's contents, streamed.
/// A CPU-time clock in milliseconds (NaN if unavailable).
fn clock_ms(clock: libc::clockid_t) -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let rc = unsafe { libc::clock_gettime(clock, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
}

/// This thread's CPU time in milliseconds (NaN if the clock is unavailable). Benchmarks report
/// it beside wall time: on a shared machine, wall time also counts the other jobs' slices.
pub fn thread_cpu_ms() -> f64 {
    clock_ms(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time of the whole process (all threads, user + system) in milliseconds.
pub fn process_cpu_ms() -> f64 {
    clock_ms(libc::CLOCK_PROCESS_CPUTIME_ID)
}

/// A `kB` field of `/proc/self/status` (`VmRSS:`, `VmHWM:`, ...), `None` where unreadable.
pub fn proc_status_kib(name: &str) -> Option<f64> {
    status_kib("/proc/self/status", name)
}

/// A `kB` field of another process's `/proc/PID/status` (`None` once it has exited).
pub fn pid_status_kib(pid: u32, name: &str) -> Option<f64> {
    status_kib(&format!("/proc/{pid}/status"), name)
}

fn status_kib(path: &str, name: &str) -> Option<f64> {
    std::fs::read_to_string(path)
        .ok()?
        .lines()
        .find(|l| l.starts_with(name))
        .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
}

/// Peak resident set size of this process so far in MiB (`VmHWM`; NaN where unreadable).
pub fn peak_rss_mib() -> f64 {
    proc_status_kib("VmHWM:").map_or(f64::NAN, |kib| kib / 1024.0)
}

/// Resident set size of this process now in MiB (`VmRSS`; NaN where unreadable).
pub fn rss_mib() -> f64 {
    proc_status_kib("VmRSS:").map_or(f64::NAN, |kib| kib / 1024.0)
}

/// The machine's 1-, 5- and 15-minute load averages (`/proc/loadavg`; NaN where unreadable).
/// Benchmarks print them: on a shared machine they say how much of the cores a figure had.
pub fn loadavg() -> [f64; 3] {
    let mut out = [f64::NAN; 3];
    if let Ok(s) = std::fs::read_to_string("/proc/loadavg") {
        for (o, w) in out.iter_mut().zip(s.split_whitespace()) {
            *o = w.parse().unwrap_or(f64::NAN);
        }
    }
    out
}

/// What an error means for whoever called: the input was wrong (a file, a field, a parameter,
/// a model choice; the CLI exits 2, the service answers 4xx) or the task failed (exit 1, 5xx).
/// Every module error implements it, each with an exhaustive match over its variants, so a new
/// variant cannot be left unclassified; the CLI's exit codes come from it alone.
pub trait Classify {
    fn is_bad_input(&self) -> bool;
}

/// The project's one quantile (and so its one median): linear interpolation between order
/// statistics (Hyndman and Fan's type 7, the default of R and NumPy), of values in any order
/// (total order, `f64::total_cmp`); NaN when empty. `q` is clamped to 0..=1.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    quantile_sorted(&v, q)
}

/// [`quantile`] of an ascending slice (no copy).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let (i, frac) = (h.floor() as usize, h - h.floor());
    match sorted.get(i + 1) {
        // An exact order statistic stays itself (also when it is infinite: 0 * inf is NaN).
        Some(&next) if frac > 0.0 && next != sorted[i] => sorted[i] + frac * (next - sorted[i]),
        _ => sorted[i],
    }
}

/// The median: [`quantile`] at 0.5 (the middle value, or the mean of the middle two; with an
/// infinite value among those two it is infinite).
pub fn median(values: &[f64]) -> f64 {
    quantile(values, 0.5)
}

/// Distinct contents in first-seen order: `(unique, slot)` where `unique[u]` is the index of the
/// first item with the u-th distinct key and `slot[i]` the distinct key item i has (so work done
/// once per distinct content, e.g. embedding an image file stored several times, is spread back
/// by `slot`).
pub fn distinct_first_seen<K: std::hash::Hash + Eq>(keys: impl IntoIterator<Item = K>) -> (Vec<usize>, Vec<usize>) {
    let mut first: std::collections::HashMap<K, usize> = std::collections::HashMap::new();
    let mut unique = Vec::new();
    let slot = keys
        .into_iter()
        .enumerate()
        .map(|(i, k)| {
            *first.entry(k).or_insert_with(|| {
                unique.push(i);
                unique.len() - 1
            })
        })
        .collect();
    (unique, slot)
}

pub fn sha256_file(path: &Path) -> io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// Hex sha256 of bytes.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// The progress bar every long job uses: a bar with its ETA on a terminal; when stderr is a log
/// (a file, a pipe, CI), one plain line every `VLOC_PROGRESS_SECS` seconds (default 5) and a
/// last one when a stage that printed any ends, so a long run's log shows how far it got.
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:>12} [{bar:30}] {pos}/{len} ({per_sec}, ETA {eta}) {elapsed_precise}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    if !io::IsTerminal::is_terminal(&io::stderr()) {
        let every = std::env::var("VLOC_PROGRESS_SECS").ok().and_then(|v| v.parse::<f64>().ok()).filter(|s| *s > 0.0).unwrap_or(5.0);
        pb.set_draw_target(indicatif::ProgressDrawTarget::term_like(Box::new(LogLines::new(
            std::time::Duration::from_secs_f64(every),
            Box::new(io::stderr()),
        ))));
    }
    pb
}

/// An indicatif target for logs: keeps the latest drawn line, writes it out at most once per
/// interval (cursor moves and clears are dropped), and the latest one when the bar goes away
/// if anything was written (the stage's end state).
struct LogLines {
    state: std::sync::Mutex<LogState>,
}

struct LogState {
    every: std::time::Duration,
    out: Box<dyn Write + Send>,
    /// The line being drawn and the last complete one.
    drawing: String,
    latest: String,
    written: Option<std::time::Instant>,
    latest_written: bool,
    started: std::time::Instant,
}

impl std::fmt::Debug for LogLines {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LogLines")
    }
}

impl LogLines {
    fn new(every: std::time::Duration, out: Box<dyn Write + Send>) -> Self {
        let now = std::time::Instant::now();
        LogLines {
            state: std::sync::Mutex::new(LogState {
                every,
                out,
                drawing: String::new(),
                latest: String::new(),
                written: None,
                latest_written: false,
                started: now,
            }),
        }
    }
    fn with<R>(&self, f: impl FnOnce(&mut LogState) -> R) -> R {
        f(&mut self.state.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

impl LogState {
    fn end_line(&mut self) {
        let line = std::mem::take(&mut self.drawing);
        if !line.trim().is_empty() {
            if line != self.latest {
                self.latest_written = false;
            }
            self.latest = line;
        }
    }
    fn emit(&mut self) -> io::Result<()> {
        writeln!(self.out, "{}", self.latest.trim_end())?;
        self.out.flush()?;
        self.written = Some(std::time::Instant::now());
        self.latest_written = true;
        Ok(())
    }
}

impl indicatif::TermLike for LogLines {
    fn width(&self) -> u16 {
        100
    }
    fn move_cursor_up(&self, _: usize) -> io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> io::Result<()> {
        self.with(|st| {
            st.drawing.push_str(s);
            st.end_line();
            Ok(())
        })
    }
    fn write_str(&self, s: &str) -> io::Result<()> {
        self.with(|st| {
            st.drawing.push_str(s);
            Ok(())
        })
    }
    fn clear_line(&self) -> io::Result<()> {
        self.with(|st| {
            st.drawing.clear();
            Ok(())
        })
    }
    fn flush(&self) -> io::Result<()> {
        self.with(|st| {
            st.end_line();
            let since = st.written.unwrap_or(st.started).elapsed();
            if !st.latest_written && !st.latest.is_empty() && since >= st.every {
                st.emit()?;
            }
            Ok(())
        })
    }
}

impl Drop for LogLines {
    fn drop(&mut self) {
        self.with(|st| {
            st.end_line();
            if st.written.is_some() && !st.latest_written && !st.latest.is_empty() {
                let _ = st.emit();
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distinct_contents_keep_first_seen_order() {
        let (unique, slot) = distinct_first_seen(["b", "a", "b", "c", "a"]);
        assert_eq!(unique, vec![0, 1, 3]);
        assert_eq!(slot, vec![0, 1, 0, 2, 1]);
        let (u, s) = distinct_first_seen(Vec::<u8>::new());
        assert!(u.is_empty() && s.is_empty());
    }

    /// A shared buffer standing in for stderr.
    #[derive(Clone, Default)]
    struct Sink(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);
    impl Write for Sink {
        fn write(&mut self, b: &[u8]) -> io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn progress_in_a_log_is_a_line_per_interval_and_the_end_state() {
        use indicatif::TermLike;
        let sink = Sink::default();
        let t = LogLines::new(std::time::Duration::from_millis(40), Box::new(sink.clone()));
        let draw = |s: &str| {
            t.clear_line().unwrap();
            t.write_str(s).unwrap();
            t.flush().unwrap();
        };
        draw("stage 1/10"); // before the first interval: nothing
        std::thread::sleep(std::time::Duration::from_millis(60));
        draw("stage 2/10"); // an interval passed: written
        draw("stage 3/10"); // too soon after it: kept, not written
        std::thread::sleep(std::time::Duration::from_millis(60));
        draw("stage 4/10");
        draw("stage 10/10");
        drop(t); // the end state, once
        let text = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
        assert_eq!(text, "stage 2/10\nstage 4/10\nstage 10/10\n");
        // A stage shorter than the interval prints nothing at all.
        let sink = Sink::default();
        let t = LogLines::new(std::time::Duration::from_secs(60), Box::new(sink.clone()));
        t.write_str("quick 5/5").unwrap();
        t.flush().unwrap();
        drop(t);
        assert!(sink.0.lock().unwrap().is_empty());
    }

    #[test]
    fn safetensors_headers_are_reproducible() {
        // Many metadata keys: two HashMaps with different seeds iterate them in different orders.
        let data = [1.0f32, 2.0, 3.0].iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let write = || {
            let meta: std::collections::HashMap<String, String> = (0..32).map(|i| (format!("key{i}"), format!("v{i}"))).collect();
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![3], &data).unwrap();
            safetensors_bytes([("w".to_string(), view)], Some(meta)).unwrap()
        };
        let first = write();
        for _ in 0..8 {
            assert_eq!(write(), first);
        }
        let st = safetensors::SafeTensors::deserialize(&first).unwrap();
        assert_eq!(st.tensor("w").unwrap().data(), &data[..]);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&first).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["key7"], "v7");
    }

    #[test]
    fn atomic_write_replaces_whole_file() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("sub/a.json");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(sha256_file(&p).unwrap(), sha256_bytes(b"second"));
        // Only the target remains: no stray temp files.
        assert_eq!(std::fs::read_dir(p.parent().unwrap()).unwrap().count(), 1);
    }

    #[test]
    fn median_is_the_middle_or_the_mean_of_the_middle_two() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&[1.0, f64::INFINITY]), f64::INFINITY);
        assert_eq!(median(&[1.0, 2.0, f64::INFINITY]), 2.0);
        assert_eq!(median(&[f64::INFINITY; 3]), f64::INFINITY);
        assert_eq!(median(&[f64::INFINITY; 2]), f64::INFINITY);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn quantiles_interpolate_like_numpy() {
        // numpy.quantile([1, 2, 3, 4, 10], [0, .5, .75, .9, .99, 1]) (type 7, linear).
        let v = [10.0, 1.0, 3.0, 2.0, 4.0];
        for (q, want) in [(0.0, 1.0), (0.5, 3.0), (0.75, 4.0), (0.9, 7.6), (0.99, 9.76), (1.0, 10.0)] {
            assert!((quantile(&v, q) - want).abs() < 1e-12, "q {q}: {} vs {want}", quantile(&v, q));
        }
        assert_eq!(quantile(&v, 0.5), median(&v));
        assert!(quantile(&[], 0.5).is_nan());
    }
}

// Image decoding lives in `imageio` (the one place bytes become pixels); these names stay here
// for the callers that have always used them.
pub use crate::imageio::{decode_image, read_image_header, ImageDecodeError, ImageHeader};

/// The working directory's git HEAD (12 hex digits, "+ uncommitted changes" when tracked files
/// differ from it), for reports to name the code that made them; None outside a git checkout
/// or without git. It is the checkout's, not necessarily the binary's: a report says so.
pub fn git_head() -> Option<String> {
    let run = |args: &[&str]| -> Option<String> {
        let o = std::process::Command::new("git").args(args).stderr(std::process::Stdio::null()).output().ok()?;
        o.status.success().then(|| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let head = run(&["rev-parse", "--short=12", "HEAD"]).filter(|h| !h.is_empty())?;
    let dirty = run(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    Some(if dirty { format!("{head} + uncommitted changes") } else { head })
}
