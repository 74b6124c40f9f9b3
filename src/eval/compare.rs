//! Paired comparisons of two agents on the same episodes: per difficulty bin and over all
//! episodes, the SR and SR-stop differences with the exact McNemar test and the SPL difference
//! with a paired-bootstrap interval and p-value, as a table and as sentences that call a
//! difference significant only when its test says so at 5 %.
//!
//! The input is one row per episode x agent: the results of a run (`rows_of_run`) or the
//! `episodes.jsonl` of a written report (`read_episodes_jsonl`), so a finished report can be
//! compared again without running the agents (`compare_report`).

use super::episodes::Difficulty;
use super::nav::NavRun;
use super::stats::{mcnemar_exact, paired_bootstrap_diff, PairedDiff, ALPHA, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED};
use super::EvalError;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;
use std::path::Path;

/// One agent on one episode, as far as a paired comparison needs it (the matching fields of an
/// `episodes.jsonl` row; the others are ignored).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct PairRow {
    pub episode_id: String,
    pub agent: String,
    pub difficulty: Option<Difficulty>,
    pub success: bool,
    pub success_stop: bool,
    pub spl: f64,
}

/// The rows of a finished run.
pub fn rows_of_run(run: &NavRun) -> Vec<PairRow> {
    run.results
        .iter()
        .map(|r| PairRow {
            episode_id: r.episode_id.clone(),
            agent: r.agent.clone(),
            difficulty: r.difficulty,
            success: r.outcome.success,
            success_stop: r.outcome.success_stop,
            spl: r.outcome.spl(),
        })
        .collect()
}

/// The rows of a report's `episodes.jsonl`, checked: every line a row, no (agent, episode)
/// twice, a finite SPL.
pub fn read_episodes_jsonl(path: &Path) -> Result<Vec<PairRow>, EvalError> {
    let p = path.display().to_string();
    let bad = |message: String| EvalError::EpisodeFile { path: p.clone(), message };
    let text = std::fs::read_to_string(path)
        .map_err(|e| bad(format!("cannot read it ({e}); expected the episodes.jsonl of a `vloc eval nav` report")))?;
    let mut rows = Vec::new();
    let mut seen = HashSet::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let row: PairRow = serde_json::from_str(line).map_err(|e| {
            bad(format!("line {}: not an episodes.jsonl row ({e}); expected episode_id, agent, difficulty, success, success_stop, spl", i + 1))
        })?;
        if !row.spl.is_finite() {
            return Err(bad(format!("line {}: spl {} is not a finite number", i + 1, row.spl)));
        }
        if !seen.insert((row.agent.clone(), row.episode_id.clone())) {
            return Err(bad(format!("line {}: agent '{}' has episode '{}' twice", i + 1, row.agent, row.episode_id)));
        }
        rows.push(row);
    }
    if rows.is_empty() {
        return Err(bad("no rows".into()));
    }
    Ok(rows)
}

/// The agents of the rows, in order of first appearance (the report's agent order).
pub fn agents_of(rows: &[PairRow]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for r in rows {
        if !out.contains(&r.agent) {
            out.push(r.agent.clone());
        }
    }
    out
}

/// Parse `--compare` values, each `A,B` (two different agent specs; specs hold no comma).
pub fn parse_pairs(values: &[String]) -> Result<Vec<(String, String)>, EvalError> {
    values
        .iter()
        .map(|v| {
            let parts: Vec<&str> = v.split(',').map(str::trim).collect();
            match parts[..] {
                [a, b] if !a.is_empty() && !b.is_empty() && a != b => Ok((a.to_string(), b.to_string())),
                [a, b] if a == b && !a.is_empty() => Err(EvalError::BadSettings(format!("--compare {v}: an agent compared with itself; expected two different agents A,B"))),
                _ => Err(EvalError::BadSettings(format!("--compare {v}: expected two agent names A,B (repeat --compare for more pairs)"))),
            }
        })
        .collect()
}

/// Every agent of `pairs` must be one of `agents` (the run's or the report's).
pub fn check_pairs(pairs: &[(String, String)], agents: &[String]) -> Result<(), EvalError> {
    for (a, b) in pairs {
        for x in [a, b] {
            if !agents.contains(x) {
                return Err(EvalError::BadSettings(format!(
                    "--compare {a},{b}: unknown agent '{x}'; the agents of this report are: {}",
                    agents.join(", ")
                )));
            }
        }
    }
    Ok(())
}

/// Two paired success rates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RateComparison {
    pub a: f64,
    pub b: f64,
    /// `a - b`.
    pub diff: f64,
    /// Episodes where only A succeeded / only B did (the discordant pairs).
    pub only_a: usize,
    pub only_b: usize,
    /// Exact McNemar two-sided p-value.
    pub p: f64,
}

/// Two paired means (SPL) with the paired bootstrap of their difference.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MeanComparison {
    pub a: f64,
    pub b: f64,
    pub diff: PairedDiff,
}

/// A comparison within one group of episodes (a bin or all).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroupComparison {
    /// `easy`, `medium`, `hard` or `all`.
    pub group: String,
    /// Paired episodes in the group.
    pub episodes: usize,
    pub sr: RateComparison,
    pub sr_stop: RateComparison,
    pub spl: MeanComparison,
    /// The findings in words.
    pub sentences: Vec<String>,
}

/// Agent A against agent B on their common episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    pub a: String,
    pub b: String,
    /// Episodes that only one of the two has (left out of the pairing).
    pub unpaired: usize,
    pub groups: Vec<GroupComparison>,
}

fn rate(pairs: &[(&PairRow, &PairRow)], f: impl Fn(&PairRow) -> bool) -> RateComparison {
    let n = pairs.len().max(1) as f64;
    let ka = pairs.iter().filter(|(a, _)| f(a)).count();
    let kb = pairs.iter().filter(|(_, b)| f(b)).count();
    let only_a = pairs.iter().filter(|(a, b)| f(a) && !f(b)).count();
    let only_b = pairs.iter().filter(|(a, b)| !f(a) && f(b)).count();
    RateComparison { a: ka as f64 / n, b: kb as f64 / n, diff: (ka as f64 - kb as f64) / n, only_a, only_b, p: mcnemar_exact(only_a, only_b) }
}

/// A p-value as a table cell: three decimals, or "< 0.001".
pub fn p_cell(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".into()
    } else {
        format!("{p:.3}")
    }
}

/// A p-value in a sentence: "p = 0.125", "p < 0.001".
pub fn fmt_p(p: f64) -> String {
    let c = p_cell(p);
    if c.starts_with('<') {
        format!("p {c}")
    } else {
        format!("p = {c}")
    }
}

/// One finding in words. "higher" / "lower" only with a significant test; otherwise the
/// difference is given with "not significant".
pub fn sentence(group: &str, metric: &str, a: &str, b: &str, va: f64, vb: f64, diff: f64, test: &str, p: f64) -> String {
    if p < ALPHA && diff != 0.0 {
        let dir = if diff > 0.0 { "higher" } else { "lower" };
        format!("{group}: {a} has a {dir} {metric} than {b} ({va:.2} vs {vb:.2}, difference {diff:+.2}; {test}, {}): significant at 5 %.", fmt_p(p))
    } else {
        format!("{group}: {metric} of {a} {va:.2} vs {b} {vb:.2}, difference {diff:+.2} ({test}, {}): not significant at 5 %.", fmt_p(p))
    }
}

fn group_comparison(group: &str, a: &str, b: &str, pairs: &[(&PairRow, &PairRow)]) -> GroupComparison {
    let sr = rate(pairs, |r| r.success);
    let sr_stop = rate(pairs, |r| r.success_stop);
    let (sa, sb): (Vec<f64>, Vec<f64>) = pairs.iter().map(|(x, y)| (x.spl, y.spl)).unzip();
    let n = pairs.len().max(1) as f64;
    let diff = paired_bootstrap_diff(&sa, &sb, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
        .unwrap_or(PairedDiff { mean_diff: 0.0, ci: super::stats::Interval { lo: 0.0, hi: 0.0 }, p: 1.0 });
    let spl = MeanComparison { a: sa.iter().sum::<f64>() / n, b: sb.iter().sum::<f64>() / n, diff };
    let disc = |r: &RateComparison| format!("{} vs {} discordant episodes, McNemar exact", r.only_a, r.only_b);
    let ci = format!("95 % CI [{:+.2}, {:+.2}], paired bootstrap", spl.diff.ci.lo, spl.diff.ci.hi);
    let sentences = vec![
        sentence(group, "SR", a, b, sr.a, sr.b, sr.diff, &disc(&sr), sr.p),
        sentence(group, "SR-stop", a, b, sr_stop.a, sr_stop.b, sr_stop.diff, &disc(&sr_stop), sr_stop.p),
        sentence(group, "SPL", a, b, spl.a, spl.b, spl.diff.mean_diff, &ci, spl.diff.p),
    ];
    GroupComparison { group: group.to_string(), episodes: pairs.len(), sr, sr_stop, spl, sentences }
}

/// Compare agent `a` with agent `b` on the episodes both have: per IG-Net bin present in the
/// rows (none under the Rosano protocol), then over all.
pub fn compare(rows: &[PairRow], a: &str, b: &str) -> Comparison {
    let of_b: HashMap<&str, &PairRow> = rows.iter().filter(|r| r.agent == b).map(|r| (r.episode_id.as_str(), r)).collect();
    let pairs: Vec<(&PairRow, &PairRow)> =
        rows.iter().filter(|r| r.agent == a).filter_map(|r| of_b.get(r.episode_id.as_str()).map(|o| (r, *o))).collect();
    let count = |x: &str| rows.iter().filter(|r| r.agent == x).count();
    let unpaired = count(a) + count(b) - 2 * pairs.len();
    let mut by_bin: BTreeMap<Difficulty, Vec<(&PairRow, &PairRow)>> = BTreeMap::new();
    for p in &pairs {
        if let Some(d) = p.0.difficulty {
            by_bin.entry(d).or_default().push(*p);
        }
    }
    let mut groups: Vec<GroupComparison> = by_bin.iter().map(|(d, ps)| group_comparison(d.as_str(), a, b, ps)).collect();
    groups.push(group_comparison("all", a, b, &pairs));
    Comparison { a: a.to_string(), b: b.to_string(), unpaired, groups }
}

/// Heading of the comparisons section of results.md.
pub const SECTION: &str = "## Paired comparisons";

/// The "Paired comparisons" section: method, one table and the sentences per pair.
pub fn markdown(cs: &[Comparison]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{SECTION}\n");
    let _ = writeln!(
        s,
        "Two agents on the same episodes, paired by episode id. SR and SR-stop: the difference of the rates with the exact McNemar test \
         (a two-sided binomial test on the episodes where exactly one of the two succeeded). SPL (Euclidean d0): the mean per-episode \
         difference with its 95 % percentile-bootstrap interval ({BOOTSTRAP_RESAMPLES} resamples of the episodes, seed {BOOTSTRAP_SEED}) \
         and the two-sided p-value that inverts it. Each test is read at 5 % on its own, with no correction for the number of tests here."
    );
    for c in cs {
        let (a, b) = (&c.a, &c.b);
        let _ = writeln!(s, "\n### {a} vs {b}\n");
        let _ = writeln!(
            s,
            "| bin | episodes | SR {a} / {b} | SR diff | only {a} / only {b} | McNemar p | SR-stop {a} / {b} | SR-stop diff | only {a} / only {b} | McNemar p | SPL {a} / {b} | SPL diff [95 % CI] | bootstrap p |"
        );
        let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
        let p = p_cell;
        for g in &c.groups {
            let _ = writeln!(
                s,
                "| {} | {} | {:.2} / {:.2} | {:+.2} | {} / {} | {} | {:.2} / {:.2} | {:+.2} | {} / {} | {} | {:.2} / {:.2} | {:+.2} [{:+.2}, {:+.2}] | {} |",
                g.group,
                g.episodes,
                g.sr.a,
                g.sr.b,
                g.sr.diff,
                g.sr.only_a,
                g.sr.only_b,
                p(g.sr.p),
                g.sr_stop.a,
                g.sr_stop.b,
                g.sr_stop.diff,
                g.sr_stop.only_a,
                g.sr_stop.only_b,
                p(g.sr_stop.p),
                g.spl.a,
                g.spl.b,
                g.spl.diff.mean_diff,
                g.spl.diff.ci.lo,
                g.spl.diff.ci.hi,
                p(g.spl.diff.p),
            );
        }
        let _ = writeln!(s);
        if c.unpaired > 0 {
            let _ = writeln!(s, "{} episodes appear for only one of the two and are left out.\n", c.unpaired);
        }
        for g in &c.groups {
            for t in &g.sentences {
                let _ = writeln!(s, "- {t}");
            }
        }
    }
    s
}

/// `md` with its comparisons section replaced by `section` (appended when it has none).
pub fn with_section(md: &str, section: &str) -> String {
    let head = format!("\n{SECTION}\n");
    let Some(start) = md.find(&head) else {
        let sep = if md.ends_with('\n') { "\n" } else { "\n\n" };
        return format!("{md}{sep}{section}");
    };
    let rest = &md[start + head.len()..];
    // Up to the next second-level heading (a later section) or the end.
    let tail = rest.find("\n## ").map_or("", |i| &rest[i..]);
    format!("{}\n{}{}", &md[..start], section.trim_end_matches('\n'), if tail.is_empty() { "\n".to_string() } else { format!("\n{tail}") })
}

/// `vloc eval compare`: compare pairs of agents of the report in `dir` from its
/// `episodes.jsonl`, and put the section into its `results.md` and the figures into its
/// `summary.json` (each replaced atomically). Returns the comparisons and the section.
pub fn compare_report(dir: &Path, pair_values: &[String]) -> Result<(Vec<Comparison>, String), EvalError> {
    let pairs = parse_pairs(pair_values)?;
    if pairs.is_empty() {
        return Err(EvalError::BadSettings("--compare: expected at least one pair of agents A,B".into()));
    }
    let rows = read_episodes_jsonl(&dir.join("episodes.jsonl"))?;
    check_pairs(&pairs, &agents_of(&rows))?;
    let cs: Vec<Comparison> = pairs.iter().map(|(a, b)| compare(&rows, a, b)).collect();
    let section = markdown(&cs);
    // Read and prepare both files before writing either.
    let md_path = dir.join("results.md");
    let md = std::fs::read_to_string(&md_path)
        .map_err(|e| EvalError::EpisodeFile { path: md_path.display().to_string(), message: format!("cannot read it ({e}); expected the results.md of a `vloc eval nav` report") })?;
    let sum_path = dir.join("summary.json");
    let summary = match std::fs::read(&sum_path) {
        Ok(bytes) => {
            let mut v: serde_json::Value = serde_json::from_slice(&bytes)
                .map_err(|e| EvalError::EpisodeFile { path: sum_path.display().to_string(), message: format!("not JSON: {e}") })?;
            let obj = v
                .as_object_mut()
                .ok_or_else(|| EvalError::EpisodeFile { path: sum_path.display().to_string(), message: "expected a JSON object".into() })?;
            obj.insert("paired_comparisons".into(), serde_json::to_value(&cs).expect("comparisons serialise"));
            Some(serde_json::to_vec_pretty(&v).expect("summary serialises"))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(EvalError::io(&sum_path, e)),
    };
    crate::util::write_atomic(&md_path, with_section(&md, &section).as_bytes()).map_err(|e| EvalError::io(&md_path, e))?;
    if let Some(bytes) = summary {
        crate::util::write_atomic(&sum_path, &bytes).map_err(|e| EvalError::io(&sum_path, e))?;
    }
    Ok((cs, section))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(id: &str, agent: &str, d: Option<Difficulty>, success: bool, spl: f64) -> PairRow {
        PairRow { episode_id: id.into(), agent: agent.into(), difficulty: d, success, success_stop: success, spl }
    }

    #[test]
    fn pairs_parse_and_check() {
        let p = parse_pairs(&["lb,random".into(), " lb , oracle".into()]).unwrap();
        assert_eq!(p, vec![("lb".into(), "random".into()), ("lb".into(), "oracle".into())]);
        for bad in ["lb", "lb,random,oracle", "lb,", "lb,lb"] {
            assert!(matches!(parse_pairs(&[bad.into()]), Err(EvalError::BadSettings(_))), "{bad}");
        }
        let agents = vec!["lb".to_string(), "random".to_string()];
        let e = check_pairs(&[("lb".into(), "ignet".into())], &agents).unwrap_err().to_string();
        assert!(e.contains("unknown agent 'ignet'") && e.contains("lb, random"), "{e}");
        assert!(check_pairs(&[("random".into(), "lb".into())], &agents).is_ok());
    }

    #[test]
    fn mcnemar_on_the_discordant_episodes() {
        // 9 easy episodes: only A succeeds on 1, both on 2, only B on 6 -> 1 vs 6 discordant,
        // p = 2 (C(7,0) + C(7,1)) / 2^7 = 0.125.
        let mut rows = Vec::new();
        let e = Some(Difficulty::Easy);
        for i in 0..9 {
            let (sa, sb) = match i {
                0 => (true, false),
                1 | 2 => (true, true),
                _ => (false, true),
            };
            rows.push(row(&format!("e{i}"), "a", e, sa, if sa { 0.5 } else { 0.0 }));
            rows.push(row(&format!("e{i}"), "b", e, sb, if sb { 0.7 } else { 0.0 }));
        }
        // A medium episode only A has: unpaired.
        rows.push(row("m0", "a", Some(Difficulty::Medium), true, 1.0));
        let c = compare(&rows, "a", "b");
        assert_eq!(c.unpaired, 1);
        assert_eq!(c.groups.iter().map(|g| g.group.as_str()).collect::<Vec<_>>(), ["easy", "all"]);
        let g = &c.groups[0];
        assert_eq!((g.episodes, g.sr.only_a, g.sr.only_b), (9, 1, 6));
        assert!((g.sr.p - 0.125).abs() < 1e-12);
        assert!((g.sr.diff - (3.0 - 8.0) / 9.0).abs() < 1e-12);
        assert!(g.sentences[0].contains("not significant at 5 %") && !g.sentences[0].contains("higher"), "{}", g.sentences[0]);
        assert!(g.sentences[0].contains("p = 0.125"), "{}", g.sentences[0]);
        // SPL: B is ahead by 0.7 on 6 episodes, behind by 0.5 on 1 and ahead by 0.2 on 2; the
        // paired bootstrap is significant, so the sentence says lower.
        assert!((g.spl.diff.mean_diff - (1.5 - 5.6) / 9.0).abs() < 1e-12);
        assert!(g.spl.diff.p < ALPHA && g.spl.diff.ci.hi < 0.0, "{:?}", g.spl.diff);
        assert!(g.sentences[2].starts_with("easy: a has a lower SPL than b") && g.sentences[2].ends_with("): significant at 5 %."), "{}", g.sentences[2]);
        let md = markdown(&[c]);
        assert!(md.starts_with(SECTION) && md.contains("### a vs b") && md.contains("| easy | 9 | 0.33 / 0.89 | -0.56 | 1 / 6 | 0.125 |"), "{md}");
        assert!(md.contains("1 episodes appear for only one"));
    }

    #[test]
    fn sentences_never_say_higher_without_significance() {
        let s = sentence("all", "SR", "lb", "random", 0.6, 0.4, 0.2, "test", 0.2);
        assert!(s.contains("difference +0.20") && s.ends_with("not significant at 5 %.") && !s.contains("higher"), "{s}");
        let s = sentence("all", "SR", "lb", "random", 0.9, 0.1, 0.8, "test", 1e-6);
        assert!(s.contains("all: lb has a higher SR than random (0.90 vs 0.10, difference +0.80; test, p < 0.001)") && s.ends_with("): significant at 5 %."), "{s}");
        assert!(!sentence("all", "SR", "a", "b", 0.5, 0.5, 0.0, "t", 0.01).contains("higher"));
    }

    #[test]
    fn section_is_replaced_not_repeated() {
        let md = "# Run\n\ntext\n\nFiles: x.\n";
        let once = with_section(md, "## Paired comparisons\n\nfirst\n");
        assert_eq!(once, "# Run\n\ntext\n\nFiles: x.\n\n## Paired comparisons\n\nfirst\n");
        let twice = with_section(&once, "## Paired comparisons\n\nsecond\n");
        assert_eq!(twice, "# Run\n\ntext\n\nFiles: x.\n\n## Paired comparisons\n\nsecond\n");
        let middle = "# Run\n\n## Paired comparisons\n\nold\n\n## Later\n\nkept\n";
        assert_eq!(with_section(middle, "## Paired comparisons\n\nnew\n"), "# Run\n\n## Paired comparisons\n\nnew\n\n## Later\n\nkept\n");
    }
}
