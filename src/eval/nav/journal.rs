//! The journal of a comparison run, so that an interrupted run continues where it stopped: each
//! finished episode x agent result is appended to `<out>.partial/episodes.jsonl` (one JSON line,
//! written whole and flushed), beside the run's episode set (`episodes.json`, written first) and
//! its key (`key.json`: everything the results depend on). The same command after an
//! interruption reads the finished results back and runs only the others; a partial run whose
//! key differs is refused, naming the differing fields, unless `--force` discards it. A line cut
//! by a kill, and any after it, are dropped on reading. These are the rules of the export's
//! render journal (`vloc doom export`). The run writing a journal holds an exclusive lock on its
//! results file: a second run of the same `--out` is refused instead of interleaving with it.

use super::driver::EpisodeResult;
use super::memo::MemoStats;
use crate::eval::EvalError;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::{BTreeMap, HashSet};
use std::io::{Read as _, Write as _};
use std::path::{Path, PathBuf};

/// The key file's format tag (a journal of another format is another key).
pub const JOURNAL_FORMAT: &str = "vloc-eval-nav-journal/1";

const KEY: &str = "key.json";
const EPISODES: &str = "episodes.json";
const RESULTS: &str = "episodes.jsonl";

/// The journal directory of a report directory: `<out>.partial`, beside it (`reports/x/` too:
/// the trailing separator is dropped, so the journal never lands inside the report).
pub fn journal_dir(out: &Path) -> PathBuf {
    let mut p = out.components().as_path().as_os_str().to_owned();
    p.push(".partial");
    PathBuf::from(p)
}

/// One journal line: the result of agent `agent` (index in the run's agent list) on episode
/// `episode` (index in the set), with the localizer memo counts of that episode.
#[derive(Serialize, Deserialize)]
struct Line {
    agent: usize,
    episode: usize,
    memo: Option<MemoStats>,
    result: EpisodeResult,
}

/// A finished result read back from the journal.
pub struct Finished {
    pub agent: usize,
    pub episode: usize,
    pub memo: Option<MemoStats>,
    pub result: EpisodeResult,
}

/// An open journal: results are appended as they finish.
pub struct Journal {
    dir: PathBuf,
    file: std::fs::File,
}

/// Open (creating) the results file of `dir` and take its exclusive lock (released when the
/// run's process ends, however it ends).
fn lock_results(dir: &Path) -> Result<std::fs::File, EvalError> {
    let p = dir.join(RESULTS);
    let f = std::fs::OpenOptions::new().read(true).append(true).create(true).open(&p).map_err(|e| EvalError::io(&p, e))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => Err(EvalError::JournalBusy { dir: dir.display().to_string() }),
        Err(std::fs::TryLockError::Error(e)) => Err(EvalError::io(&p, e)),
    }
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(|e| EvalError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| EvalError::io(path, e))
}

/// `key` as dotted paths to its leaves (objects are walked into, arrays are leaves), so that a
/// refusal names the fields that differ (`settings.max_steps`, `checkpoints.ignet.sha256`).
fn flatten(prefix: &str, v: &Value, out: &mut BTreeMap<String, Value>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&p, x, out);
            }
        }
        _ => {
            out.insert(prefix.to_string(), v.clone());
        }
    }
}

/// The fields of two keys that differ (present in one only, or with other values).
pub fn differing_fields(old: &Value, new: &Value) -> Vec<String> {
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    flatten("", old, &mut a);
    flatten("", new, &mut b);
    let names: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    names.into_iter().filter(|k| a.get(*k) != b.get(*k)).cloned().collect()
}

impl Journal {
    /// Open the journal in `dir` for a run with `key`, whose episode set serialises to
    /// `episodes_json` and whose results are `agents` x `episode_ids`. Returns the journal and
    /// the results an interrupted run with the same key had finished (none for a new journal).
    /// A partial run with another key is an error naming the differing fields, unless `force`
    /// (then it is discarded); one without a key (stopped before its first result) is redone.
    pub fn open(dir: &Path, key: &Value, episodes_json: &[u8], agents: &[String], episode_ids: &[&str], force: bool) -> Result<(Journal, Vec<Finished>), EvalError> {
        if dir.exists() {
            // Taken before anything is read or removed: a journal another run is writing is left alone.
            let held = lock_results(dir)?;
            let saved: Option<Value> = std::fs::read(dir.join(KEY)).ok().and_then(|b| serde_json::from_slice(&b).ok());
            match saved {
                Some(old) if &old == key => return Self::resume(dir, held, agents, episode_ids),
                Some(old) if !force => {
                    return Err(EvalError::ResumeRefused { dir: dir.display().to_string(), fields: differing_fields(&old, key).join(", ") });
                }
                _ => std::fs::remove_dir_all(dir).map_err(|e| EvalError::io(dir, e))?,
            }
        }
        std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
        // The set first, then the key: a directory with a key always has its episodes.
        write_atomic(&dir.join(EPISODES), episodes_json)?;
        write_atomic(&dir.join(KEY), &serde_json::to_vec_pretty(key).expect("key serialises"))?;
        let file = lock_results(dir)?;
        Ok((Journal { dir: dir.to_path_buf(), file }, Vec::new()))
    }

    /// Read back the finished results of a journal with the same key from its locked results
    /// file, cut after the whole lines kept (in place: the lock stays on the file appended to).
    fn resume(dir: &Path, mut file: std::fs::File, agents: &[String], episode_ids: &[&str]) -> Result<(Journal, Vec<Finished>), EvalError> {
        let p = dir.join(RESULTS);
        let mut text = Vec::new();
        file.read_to_end(&mut text).map_err(|e| EvalError::io(&p, e))?;
        let mut kept = Vec::new();
        let mut seen = HashSet::new();
        // Bytes of the whole lines kept, and whether the last of them lacks its newline.
        let (mut len, mut open_line) = (0usize, false);
        for raw in text.split(|b| *b == b'\n') {
            if !raw.is_empty() {
                let Ok(l) = serde_json::from_slice::<Line>(raw) else { break };
                // A line naming another agent or episode than its indices is not this run's.
                let fits = agents.get(l.agent).is_some_and(|a| *a == l.result.agent) && episode_ids.get(l.episode).is_some_and(|e| *e == l.result.episode_id);
                if !fits || !seen.insert((l.agent, l.episode)) {
                    break;
                }
                kept.push(Finished { agent: l.agent, episode: l.episode, memo: l.memo, result: l.result });
                open_line = len + raw.len() == text.len();
            }
            len = (len + raw.len() + 1).min(text.len());
        }
        file.set_len(len as u64).map_err(|e| EvalError::io(&p, e))?;
        if open_line && len > 0 {
            file.write_all(b"\n").map_err(|e| EvalError::io(&p, e))?;
        }
        Ok((Journal { dir: dir.to_path_buf(), file }, kept))
    }

    /// Append one finished result (a single write of the whole line, so a kill leaves it whole
    /// or cut, never interleaved).
    pub fn append(&mut self, agent: usize, episode: usize, memo: Option<MemoStats>, result: &EpisodeResult) -> Result<(), EvalError> {
        #[derive(Serialize)]
        struct LineRef<'a> {
            agent: usize,
            episode: usize,
            memo: Option<MemoStats>,
            result: &'a EpisodeResult,
        }
        let mut buf = serde_json::to_vec(&LineRef { agent, episode, memo, result }).expect("results serialise");
        buf.push(b'\n');
        let p = self.dir.join(RESULTS);
        self.file.write_all(&buf).and_then(|_| self.file.flush()).map_err(|e| EvalError::io(&p, e))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

/// Remove a finished run's journal (once its report is in place).
pub fn remove_journal(dir: &Path) -> Result<(), EvalError> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(EvalError::io(dir, e)),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::metrics::EpisodeOutcome;

    fn result(agent: &str, ep: &str, steps: u32) -> EpisodeResult {
        let o = EpisodeOutcome { success: true, success_stop: false, steps, path_length_m: 0.1 + 0.2, euclidean_distance: 1.0 / 3.0, geodesic_distance: Some(2.0_f64.sqrt()), min_distance: 0.7 };
        let mut r = EpisodeResult::unstarted(ep, agent, None, o);
        r.wall_ms = 12.5;
        r.trajectory = vec![[0.1, 0.2, 90.0], [std::f64::consts::PI, -0.3, 180.0]];
        r
    }

    #[test]
    fn finished_results_come_back_bit_for_bit_and_a_cut_line_is_dropped() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("r.partial");
        let key = serde_json::json!({"format": JOURNAL_FORMAT, "settings": {"max_steps": 60, "seed": 0}, "agents": ["a", "b"]});
        let agents = vec!["a".to_string(), "b".to_string()];
        let eps = ["e0", "e1"];
        let (mut j, done) = Journal::open(&dir, &key, b"{}", &agents, &eps, false).unwrap();
        assert!(done.is_empty());
        let r0 = result("a", "e0", 3);
        let r1 = result("a", "e1", 4);
        j.append(0, 0, Some(MemoStats::new(2, 1)), &r0).unwrap();
        j.append(0, 1, None, &r1).unwrap();
        drop(j);
        // A kill in the middle of the third line.
        let mut f = std::fs::OpenOptions::new().append(true).open(dir.join(RESULTS)).unwrap();
        f.write_all(br#"{"agent":1,"episode":0,"memo":null,"res"#).unwrap();
        drop(f);
        let (mut j, done) = Journal::open(&dir, &key, b"{}", &agents, &eps, false).unwrap();
        assert_eq!(done.len(), 2);
        assert_eq!((done[0].agent, done[0].episode, done[0].memo), (0, 0, Some(MemoStats::new(2, 1))));
        assert_eq!(done[0].result, r0, "every float read back exactly");
        assert_eq!(done[1].result, r1);
        // The cut line is gone: a line appended now is whole and read back.
        j.append(1, 0, None, &result("b", "e0", 5)).unwrap();
        drop(j);
        let (_, done) = Journal::open(&dir, &key, b"{}", &agents, &eps, false).unwrap();
        assert_eq!(done.len(), 3);
        assert_eq!(std::fs::read(dir.join(EPISODES)).unwrap(), b"{}");
        // A whole last line without its newline is kept, and the next one starts on a line of its own.
        let text = std::fs::read(dir.join(RESULTS)).unwrap();
        std::fs::write(dir.join(RESULTS), &text[..text.len() - 1]).unwrap();
        let (mut j, done) = Journal::open(&dir, &key, b"{}", &agents, &eps, false).unwrap();
        assert_eq!(done.len(), 3);
        j.append(1, 1, None, &result("b", "e1", 6)).unwrap();
        drop(j);
        let (_, done) = Journal::open(&dir, &key, b"{}", &agents, &eps, false).unwrap();
        assert_eq!(done.len(), 4);
        let text = std::fs::read_to_string(dir.join(RESULTS)).unwrap();
        assert!(text.ends_with('\n') && !text.contains("\n\n") && text.lines().count() == 4, "{text}");
    }

    #[test]
    fn a_journal_another_run_is_writing_is_left_alone() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("r.partial");
        let agents = vec!["a".to_string()];
        let key = serde_json::json!({"agents": ["a"]});
        let (mut j, _) = Journal::open(&dir, &key, b"{}", &agents, &["e0"], false).unwrap();
        for force in [false, true] {
            let e = Journal::open(&dir, &serde_json::json!({"agents": ["b"]}), b"{}", &agents, &["e0"], force).err().expect("refused while locked");
            assert!(e.to_string().contains("another"), "{e}");
            assert!(dir.join(KEY).is_file(), "nothing removed");
        }
        j.append(0, 0, None, &result("a", "e0", 1)).unwrap();
        drop(j);
        let (_, done) = Journal::open(&dir, &key, b"{}", &agents, &["e0"], false).unwrap();
        assert_eq!(done.len(), 1);
    }

    #[test]
    fn the_journal_sits_beside_the_report() {
        assert_eq!(journal_dir(Path::new("reports/x")), PathBuf::from("reports/x.partial"));
        assert_eq!(journal_dir(Path::new("reports/x/")), PathBuf::from("reports/x.partial"));
        assert_eq!(journal_dir(Path::new("x")), PathBuf::from("x.partial"));
    }

    #[test]
    fn another_key_is_refused_naming_the_fields_unless_forced() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("r.partial");
        let agents = vec!["a".to_string()];
        let key = serde_json::json!({"settings": {"max_steps": 60, "seed": 0}, "agents": ["a"], "model": "m"});
        let (mut j, _) = Journal::open(&dir, &key, b"{}", &agents, &["e0"], false).unwrap();
        j.append(0, 0, None, &result("a", "e0", 1)).unwrap();
        drop(j);
        let other = serde_json::json!({"settings": {"max_steps": 40, "seed": 0}, "agents": ["a"], "model": "m", "index": "x"});
        let e = Journal::open(&dir, &other, b"{}", &agents, &["e0"], false).err().expect("refused");
        let msg = e.to_string();
        assert!(msg.contains("settings.max_steps, index") || msg.contains("index, settings.max_steps"), "{msg}");
        assert!(msg.contains("--force") && msg.contains("r.partial"), "{msg}");
        assert!(crate::util::Classify::is_bad_input(&e));
        // Still there, untouched; --force starts over.
        let (_, done) = Journal::open(&dir, &key, b"{}", &agents, &["e0"], false).unwrap();
        assert_eq!(done.len(), 1);
        let (_, done) = Journal::open(&dir, &other, b"{}", &agents, &["e0"], true).unwrap();
        assert!(done.is_empty());
        let (_, done) = Journal::open(&dir, &other, b"{}", &agents, &["e0"], false).unwrap();
        assert!(done.is_empty(), "the forced journal is the new run's");
        remove_journal(&dir).unwrap();
        assert!(!dir.exists());
        remove_journal(&dir).unwrap();
    }
}
