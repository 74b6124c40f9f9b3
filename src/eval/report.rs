//! The reports of a comparison run, in the layout of the two papers: `results.md` (IG-Net's
//! Table 2: rows = agents, column groups = bins x SR/SPL/DDR; Rosano's Table 3: steps and
//! success rate per agent; every rate with its 95 % interval; what each agent row uses; how much
//! of the episodes the training data holds; optional paired comparisons), `episodes.jsonl` (one
//! row per episode x agent), `trajectories.jsonl` (poses, actions, re-plans with localization
//! errors, errors), `summary.json`, `episodes.json` (the set used, replayable with
//! `--episodes-file`) and PNG plots. Everything is written into a temp directory beside `--out`,
//! then renamed into place.

use super::compare::{check_pairs, compare, rows_of_run, Comparison};
use super::episodes::Difficulty;
use super::metrics::Aggregate;
use super::nav::{EpisodeResult, NavRun, Protocol};
use super::stats::{Interval, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED};
use super::EvalError;
pub use super::summary::{file_stem, summarize, AgentSummary};
use super::summary::mean;
use serde::Serialize;
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

/// The row label: Rosano's OR / RW names beside the spec.
fn label(agent: &str) -> String {
    match agent {
        "oracle" => "oracle (OR)".into(),
        "random" => "random (RW)".into(),
        a => a.into(),
    }
}

fn opt(v: Option<f64>, prec: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.prec$}"))
}

/// A rate with its interval, compactly: `0.82 [0.69, 0.90]`.
fn with_ci(v: f64, ci: Option<Interval>) -> String {
    match ci {
        Some(i) => format!("{v:.2} [{:.2}, {:.2}]", i.lo, i.hi),
        None => format!("{v:.2}"),
    }
}

/// The markdown anchor of every agent's entry in the "Agents" section, unique within the run.
fn anchors(agents: &[String]) -> HashMap<String, String> {
    let mut out = HashMap::new();
    let mut used: Vec<String> = Vec::new();
    for a in agents {
        let mut slug = String::from("agent-");
        for c in a.chars().flat_map(char::to_lowercase) {
            if c.is_ascii_alphanumeric() {
                slug.push(c);
            } else if !slug.ends_with('-') {
                slug.push('-');
            }
        }
        let base = slug.trim_end_matches('-').to_string();
        let (mut id, mut k) = (base.clone(), 2);
        while used.contains(&id) {
            id = format!("{base}-{k}");
            k += 1;
        }
        used.push(id.clone());
        out.insert(a.clone(), id);
    }
    out
}

/// The paper-layout tables of the run (the CLI and the demo print them; plain row names),
/// followed by what each agent uses and the held-out counts.
pub fn tables_markdown(run: &NavRun, sums: &[AgentSummary]) -> String {
    let mut s = tables(run, sums, None);
    s.push_str(&plain_agents(run));
    if run.overlap.is_some() {
        s.push_str(&overlap_markdown(run));
    }
    s
}

/// What each agent uses, one line each, for a terminal.
fn plain_agents(run: &NavRun) -> String {
    let mut s = String::from("\nAgents:\n");
    for a in &run.agents {
        match run.descriptions.iter().find(|d| &d.agent == a) {
            Some(d) => {
                let est = d.estimator.as_ref().map_or(String::new(), |e| format!(" [estimator {e}]"));
                let privileged = if d.privileged { " [privileged: reads the true pose]" } else { "" };
                let _ = writeln!(s, "- {a}: {}{est}{privileged}", d.uses);
            }
            None => {
                let _ = writeln!(s, "- {a}: no description recorded");
            }
        }
    }
    s
}

/// The tables, with each row name linked to its "Agents" entry when `links` is given.
fn tables(run: &NavRun, sums: &[AgentSummary], links: Option<&HashMap<String, String>>) -> String {
    let mut s = String::new();
    let edges = run.settings.bin_edges_m;
    let row = |agent: &str| match links.and_then(|l| l.get(agent)) {
        Some(id) => format!("[{}](#{id})", label(agent)),
        None => label(agent),
    };
    let method = format!(
        "95 % intervals in brackets: Wilson score for SR and SR-stop, percentile bootstrap over the episodes ({BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}) for SPL, SPL-geo and DDR."
    );
    match run.settings.protocol {
        Protocol::Ignet => {
            let head = |b: Difficulty| {
                let (lo, hi) = b.range_in(edges);
                if hi.is_finite() {
                    format!("{} {lo:.0} < D0 < {hi:.0} m", b.as_str())
                } else {
                    format!("{} D0 > {lo:.0} m", b.as_str())
                }
            };
            let _ = writeln!(s, "IG-Net Table 2 layout: SR / SPL (Euclidean d0, the paper's) / DDR per difficulty bin. {method}\n");
            let _ = write!(s, "| Agent |");
            for b in Difficulty::ALL {
                let _ = write!(s, " {} SR | SPL | DDR |", head(b));
            }
            let _ = writeln!(s, "\n|---|{}", "---:|".repeat(9));
            for a in sums {
                let _ = write!(s, "| {} |", row(&a.agent));
                for b in Difficulty::ALL {
                    let g = &a.bins[b.as_str()];
                    if g.episodes == 0 {
                        let _ = write!(s, " n/a | n/a | n/a |");
                    } else {
                        let _ = write!(s, " {} | {} | {} |", with_ci(g.sr, g.sr_ci), with_ci(g.spl, g.spl_ci), with_ci(g.ddr, g.ddr_ci));
                    }
                }
                let _ = writeln!(s);
            }
            for (b, why) in &run.set.impossible_bins {
                let _ = writeln!(s, "\nn/a: the {b} bin is impossible on this map: {why}.");
            }
            if let Some(t) = run.table {
                s.push_str(&t.paper_markdown());
            }
            let _ = writeln!(
                s,
                "\nSuccess with stop (the agent declared arrival within the radius), SPL-geo (habitat-lab's SPL: d0 = the geodesic distance from the start \
                 to the nearest state inside the success region) and all episodes together, SPL (Euclidean d0) beside SPL-geo.\n"
            );
            let _ = write!(s, "| Agent |");
            for b in Difficulty::ALL {
                let _ = write!(s, " {} SR-stop | SPL-geo |", b.as_str());
            }
            let _ = writeln!(s, " all SR | all SR-stop | all SPL | all SPL-geo | all DDR |\n|---|{}", "---:|".repeat(11));
            for a in sums {
                let _ = write!(s, "| {} |", row(&a.agent));
                for b in Difficulty::ALL {
                    let g = &a.bins[b.as_str()];
                    if g.episodes == 0 {
                        let _ = write!(s, " n/a | n/a |");
                    } else {
                        let _ = write!(s, " {} | {} |", with_ci(g.sr_stop, g.sr_stop_ci), geo(g));
                    }
                }
                let g = &a.all;
                let _ = writeln!(
                    s,
                    " {} | {} | {} | {} | {} |",
                    with_ci(g.sr, g.sr_ci),
                    with_ci(g.sr_stop, g.sr_stop_ci),
                    with_ci(g.spl, g.spl_ci),
                    geo(g),
                    with_ci(g.ddr, g.ddr_ci)
                );
            }
        }
        Protocol::Rosano => {
            let st = &run.settings;
            let (k, n) = (st.success_steps, st.max_steps);
            let _ = writeln!(
                s,
                "Rosano Table 3 layout: SR = the goal state reached within {k} steps, with its 95 % Wilson interval. The paper's average steps \
                 is neither capped at 5000 nor a mean over its successes (several of its averages exceed 5000 and its test budget is not \
                 stated), so both readings are given at this run's budget of {n} steps: the capped mean (a failure counts {n} steps) and the \
                 mean over the episodes that reached the goal.\n"
            );
            let _ = writeln!(
                s,
                "| Agent | SR (within {k} steps) | capped mean steps (failures count {n}) | mean steps, reached within {n} (reached / N) | mean steps, successes (successes / N) |\n|---|---:|---:|---:|---:|"
            );
            for a in sums {
                let c = a.rosano.clone().unwrap_or_default();
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.1} | {} ({} / {}) | {} ({} / {}) |",
                    row(&a.agent),
                    with_ci(c.sr, c.sr_ci),
                    c.capped_mean_steps,
                    opt(c.mean_steps_reached, 1),
                    c.reached,
                    c.episodes,
                    opt(c.mean_steps_successes, 1),
                    c.successes,
                    c.episodes
                );
            }
        }
    }
    s.push_str(&distance_markdown(run));
    s
}

/// The table by target distance of a run sampled with `--targets-from` (empty otherwise): per
/// distance and agent, the capped mean steps / the mean steps over the episodes that reached the
/// goal (SR within the threshold, %), `-` where every episode of the agent failed with an error
/// (A2C has no model for a target it was not trained on: the paper's "-"); beside it the paper's
/// rows of its environment nearest in size to this one.
fn distance_markdown(run: &NavRun) -> String {
    let dist: HashMap<&str, u32> = run.set.episodes.iter().filter_map(|e| e.info.target_distance.map(|d| (e.episode_id.as_str(), d))).collect();
    if dist.is_empty() {
        return String::new();
    }
    let st = &run.settings;
    let paper = run.paper_env.as_deref().and_then(|n| crate::eval::tables::ROSANO_ENVS.iter().find(|e| e.name == n));
    let mut ds: Vec<u32> = dist.values().copied().collect();
    ds.sort_unstable();
    ds.dedup();
    let mut s = String::new();
    let _ = writeln!(
        s,
        "
### By target distance (Rosano et al. Table 3)

Goals at each distance in steps from the learned agents' training targets. Cell: capped mean steps (a failure counts {}) / mean steps over the episodes that reached the goal (SR %, the goal within {} steps); episodes per distance in the header. Paper: {}, average steps (SR %) as printed (\"-\": no figure printed; LB was run on RBE only).
",
        st.max_steps,
        st.success_steps,
        paper.map_or("none".to_string(), |e| format!("{} ({} states, {} training targets x {} trials; the paper's environment nearest in size to this one's {} states)", e.name, e.states, e.targets, e.trials, run.env_states))
    );
    let per_d = |d: u32| run.set.episodes.iter().filter(|e| e.info.target_distance == Some(d)).count();
    let mut head = String::from("| distance (episodes) |");
    let mut rule = String::from("|---|");
    for a in &run.agents {
        let _ = write!(head, " {} |", label(a));
        rule.push_str("---:|");
    }
    head.push_str(" paper A3C | paper A2C | paper LB | paper RW | paper OR |");
    rule.push_str("---:|---:|---:|---:|---:|");
    let _ = writeln!(s, "{head}
{rule}");
    for d in ds {
        let _ = write!(s, "| {d} ({}) |", per_d(d));
        for a in &run.agents {
            let rows: Vec<&EpisodeResult> = run.results.iter().filter(|r| &r.agent == a && dist.get(r.episode_id.as_str()) == Some(&d)).collect();
            if rows.iter().all(|r| r.error.is_some()) {
                s.push_str(" - |");
                continue;
            }
            let steps: Vec<Option<u32>> = rows.iter().map(|r| r.reached_step).collect();
            let c = super::metrics::rosano_cell(&steps, st.max_steps, st.success_steps);
            let _ = write!(s, " {:.1} / {} ({:.0}) |", c.capped_mean_steps, opt(c.mean_steps_reached, 1), 100.0 * c.sr);
        }
        match paper.and_then(|e| e.rows.iter().find(|p| p.0 == d)) {
            Some(p) => {
                let _ = writeln!(s, " {} | {} | {} | {} | {} |", p.1, p.2, p.3, p.4, p.5);
            }
            None => s.push_str(" | | | | |\n"),
        }
    }
    s
}

/// The "Failures" table: per agent, its failed episodes by kind (`metrics::failure_kind`), so
/// that every failure is counted under one reason.
fn failures_markdown(run: &NavRun) -> String {
    use super::metrics::{failure_kind, FailureKind};
    let st = &run.settings;
    let mut s = String::new();
    let mut rows = Vec::new();
    for a in &run.agents {
        let mut n = std::collections::BTreeMap::new();
        for r in run.results.iter().filter(|r| &r.agent == a) {
            let succeeded = match st.protocol {
                Protocol::Ignet => r.outcome.success,
                Protocol::Rosano => r.reached_step.is_some_and(|k| k <= st.success_steps),
            };
            if let Some(k) = failure_kind(succeeded, r.error.is_some(), r.episode_steps, r.blocked, r.reached_step.is_some(), &r.trajectory) {
                *n.entry(k).or_insert(0usize) += 1;
            }
        }
        rows.push((a, n));
    }
    if rows.iter().all(|(_, n)| n.is_empty()) {
        return s;
    }
    let _ = writeln!(s, "\nFailures by kind (from the recorded true poses and refused moves; the agents see none of it):\n");
    let mut head = String::from("| Agent | failures |");
    for k in FailureKind::ALL {
        let _ = write!(head, " {} |", k.as_str());
    }
    let _ = writeln!(s, "{head}\n|---|---:|{}", "---:|".repeat(FailureKind::ALL.len()));
    for (a, n) in rows {
        let _ = write!(s, "| {} | {} |", label(a), n.values().sum::<usize>());
        for k in FailureKind::ALL {
            let _ = write!(s, " {} |", n.get(&k).copied().unwrap_or(0));
        }
        let _ = writeln!(s);
    }
    s
}

/// How far each localizing agent placed the goal image, and how its success depends on it
/// (IG-Net protocol: the goal is an image the agent must localize; Rosano's gives the state).
fn goal_localization_markdown(run: &NavRun) -> String {
    let st = &run.settings;
    let mut s = String::new();
    if st.protocol != Protocol::Ignet {
        return s;
    }
    let mut rows = Vec::new();
    for a in &run.agents {
        let eps: Vec<_> = run.results.iter().filter(|r| &r.agent == a).filter_map(|r| r.goal_loc_error_m.map(|e| (e, r.outcome.success))).collect();
        if !eps.is_empty() {
            rows.push((a, eps));
        }
    }
    if rows.is_empty() {
        return s;
    }
    let r = st.success_radius;
    let _ = writeln!(
        s,
        "\nGoal-image localization (the agent's estimate of the goal image's pose against the goal's true pose; the agents never see the error), and SR split by it:\n"
    );
    let _ = writeln!(s, "| Agent | goal images | median error (m) | 75th percentile (m) | within 1 m | within {r} m | SR, goal within {r} m | SR, goal beyond {r} m |\n|---|---:|---:|---:|---:|---:|---:|---:|");
    for (a, eps) in rows {
        let mut e: Vec<f64> = eps.iter().map(|x| x.0).collect();
        e.sort_by(f64::total_cmp);
        let q = |p: f64| crate::util::quantile_sorted(&e, p);
        let n = e.len() as f64;
        let share = |lim: f64| 100.0 * e.iter().filter(|&&x| x <= lim).count() as f64 / n;
        let sr = |near: bool| {
            let g: Vec<bool> = eps.iter().filter(|x| (x.0 <= r) == near).map(|x| x.1).collect();
            if g.is_empty() {
                "-".to_string()
            } else {
                let k = g.iter().filter(|&&x| x).count();
                let ci = super::stats::wilson(k, g.len(), 1.96).expect("a non-empty group");
                format!("{:.2} [{:.2}, {:.2}] of {}", k as f64 / g.len() as f64, ci.lo, ci.hi, g.len())
            }
        };
        let _ = writeln!(s, "| {} | {} | {:.2} | {:.2} | {:.0} % | {:.0} % | {} | {} |", label(a), e.len(), q(0.5), q(0.75), share(1.0), share(r), sr(true), sr(false));
    }
    s
}

/// SPL-geo with its interval, `-` when no episode of the group has a geodesic distance.
fn geo(g: &Aggregate) -> String {
    g.spl_geodesic.map_or("-".into(), |v| with_ci(v, g.spl_geodesic_ci))
}

/// The "Agents" section: every row's anchor and what it uses.
fn agents_markdown(run: &NavRun, links: &HashMap<String, String>) -> String {
    let mut s = String::from("\n## Agents\n\n");
    for a in &run.agents {
        let id = &links[a];
        match run.descriptions.iter().find(|d| &d.agent == a) {
            Some(d) => {
                let est = d.estimator.as_ref().map_or(String::new(), |e| format!("; estimator: {e}"));
                let privileged = if d.privileged { " (privileged: reads the true pose)" } else { "" };
                let _ = writeln!(s, "- <a id=\"{id}\"></a>**{}**: {}{est}{privileged}", label(a), d.uses);
            }
            None => {
                let _ = writeln!(s, "- <a id=\"{id}\"></a>**{}**: no description recorded for this run", label(a));
            }
        }
    }
    s
}

/// The "Held-out episodes" section: how much of the episodes the training data holds.
fn overlap_markdown(run: &NavRun) -> String {
    let mut s = String::from("\n## Held-out episodes\n\n");
    let Some(o) = &run.overlap else {
        let _ = writeln!(s, "No training-data overlap was recorded for this run.");
        return s;
    };
    let _ = writeln!(s, "Rule: {}. Sampled pairs refused by it: {}.\n", o.rule.trim_end_matches('.'), o.excluded_pairs);
    let _ = writeln!(
        s,
        "Episodes whose start or goal appears in the training data (a state is a cell and a heading; a cell is any heading):\n"
    );
    let _ = writeln!(s, "| bin | episodes | start state | goal state | start cell | goal cell |\n|---|---:|---:|---:|---:|---:|");
    for b in &o.per_bin {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} |",
            b.bin, b.episodes, b.start_states_in_training, b.goal_states_in_training, b.start_cells_in_training, b.goal_cells_in_training
        );
    }
    s
}

/// The text of results.md (with the "Paired comparisons" section when `comparisons` has any).
pub fn results_markdown(run: &NavRun, sums: &[AgentSummary], comparisons: &[Comparison]) -> String {
    let st = &run.settings;
    let mut s = String::new();
    let scene = run.set.episodes.first().map_or("-", |e| e.scene_id.as_str());
    let _ = writeln!(s, "# Comparison run: {} protocol on {scene}\n", st.protocol.as_str());
    let _ = writeln!(s, "- env: `{}` (export `{}`, index `{}`)", run.env_spec, run.export_dir, run.index_dir.as_deref().unwrap_or("-"));
    let acts: Vec<&str> = st.protocol.actions().iter().map(|a| a.as_str()).collect();
    let success = match st.protocol {
        Protocol::Ignet => format!("within {} m of the goal regardless of heading", st.success_radius),
        Protocol::Rosano => format!("the goal state within {} steps", st.success_steps),
    };
    let _ = writeln!(s, "- episodes: {} ({} episodes), at most {} steps, success = {success}, actions {}", run.episodes_source, run.set.episodes.len(), st.max_steps, acts.join(" / "));
    let _ = writeln!(s, "- agents: {} (see [Agents](#agents))", run.agents.join(", "));
    if let Some(t) = run.table {
        let _ = writeln!(s, "- table: {} (`--table {}`)", t.title(), t.as_str());
    }
    if let Some(c) = &run.command {
        let _ = writeln!(s, "- command: `{c}`");
    }
    let _ = writeln!(
        s,
        "- code: git HEAD of the working directory {}; wall time of the run {:.0} s\n",
        run.git_head.as_deref().unwrap_or("unknown (not run in a git checkout)"),
        run.wall_s
    );
    let links = anchors(&run.agents);
    s.push_str(&tables(run, sums, Some(&links)));
    s.push_str(&agents_markdown(run, &links));
    s.push_str(&overlap_markdown(run));
    let _ = writeln!(s, "\n## Run figures\n");
    let _ = writeln!(s, "| Agent | episodes | errors | mean steps | re-plans / ep | loops / ep | mean loc. error (m) | goal loc. error (m) | wall (s) | episodes/s | memo hit rate | localizer runs |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for a in sums {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.1} | {:.2} | {} | {} | {:.1} | {:.2} | {} | {} |",
            format_args!("[{}](#{})", label(&a.agent), links[&a.agent]),
            a.all.episodes,
            a.errors,
            a.all.mean_steps,
            a.replans_per_episode,
            a.loops_per_episode,
            opt(a.mean_loc_error_m, 2),
            opt(a.mean_goal_loc_error_m, 2),
            a.wall_s,
            a.episodes_per_s,
            a.memo_hit_rate.map_or("-".into(), |h| format!("{:.0} %", 100.0 * h)),
            a.localizer_runs.map_or("-".into(), |n| n.to_string()),
        );
    }
    s.push_str(&failures_markdown(run));
    s.push_str(&goal_localization_markdown(run));
    let workers = if run.jobs == 1 { "1 worker".to_string() } else { format!("{} workers", run.jobs) };
    let _ = writeln!(s, "\nEpisodes ran on {workers}; an agent's wall time is the sum of its episodes' wall times.");
    if let Some(r) = run.resumed {
        let _ = writeln!(
            s,
            "\nResumed: {} of the {} results were read back from the journal of an interrupted run; their wall times and memo counts are the recorded ones (the memo started empty for the others).",
            r.results, r.of
        );
    }
    if let Some(m) = run.memo {
        let _ = writeln!(
            s,
            "\nLocalizer memo (shared by the LB agents, keyed by image fingerprint; GridEnv shows one image per state): {} hits, {} searches ({:.0} % hits).",
            m.hits,
            m.misses,
            100.0 * m.hit_rate
        );
    }
    if let Some(m) = run.descriptor_memo {
        let _ = writeln!(
            s,
            "\nDescriptor memo (one per model, shared by every agent that embeds with it: the LB localizers, IG-Net, VGM; keyed by image fingerprint; this process only): {} hits, {} forward passes ({:.0} % hits).",
            m.hits,
            m.misses,
            100.0 * m.hit_rate
        );
    }
    let _ = writeln!(s, "\n## Episode set\n");
    let _ = writeln!(s, "| bin | episodes | mean D0 (m) | mean geodesic (m) | rejected |\n|---|---:|---:|---:|---:|");
    let groups: Vec<(String, Option<Difficulty>)> = match st.protocol {
        Protocol::Ignet => Difficulty::ALL.iter().map(|b| (b.as_str().to_string(), Some(*b))).collect(),
        Protocol::Rosano => vec![("all".into(), None)],
    };
    for (name, b) in &groups {
        let eps: Vec<_> = run.set.episodes.iter().filter(|e| b.is_none() || e.info.difficulty == *b).collect();
        let rej = match st.protocol {
            Protocol::Ignet => run.set.rejected_by_oracle.get(name).copied(),
            Protocol::Rosano => run.set.rejected_by_oracle.get("unreachable").copied(),
        };
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} |",
            eps.len(),
            opt(mean(eps.iter().map(|e| e.info.euclidean_distance)), 1),
            opt(mean(eps.iter().filter_map(|e| e.info.geodesic_distance)), 1),
            rej.map_or("-".into(), |r| r.to_string())
        );
    }
    let _ = writeln!(
        s,
        "\n{}",
        match st.protocol {
            Protocol::Ignet => "Rejected: candidate pairs in the bin that the oracle cannot complete within the step limit (so the oracle row is the ceiling).",
            Protocol::Rosano => "Rejected: start/goal draws whose goal state is unreachable from the start (one-way drop-offs).",
        }
    );
    let errs: Vec<&EpisodeResult> = run.results.iter().filter(|r| r.error.is_some()).collect();
    if !errs.is_empty() {
        let _ = writeln!(s, "\n## Episode errors (counted as failures)\n");
        for r in errs.iter().take(20) {
            let _ = writeln!(s, "- {} / {}: {}", r.agent, r.episode_id, r.error.as_deref().unwrap_or(""));
        }
        if errs.len() > 20 {
            let _ = writeln!(s, "- ... {} more in trajectories.jsonl", errs.len() - 20);
        }
    }
    if !run.notes.is_empty() {
        let _ = writeln!(s, "\n## Preparation\n");
        for n in &run.notes {
            let _ = writeln!(s, "- {n}");
        }
    }
    let _ = writeln!(s, "\nFiles: episodes.jsonl (episode x agent), trajectories.jsonl (poses, actions, re-plans), summary.json, episodes.json (replay with --episodes-file), trajectories-<agent>.png, sr_spl.png.");
    if !comparisons.is_empty() {
        let _ = writeln!(s);
        s.push_str(&super::compare::markdown(comparisons));
    }
    s
}

/// The paired comparisons of `pairs` (agent specs of the run) on the run's episodes.
pub fn comparisons(run: &NavRun, pairs: &[(String, String)]) -> Result<Vec<Comparison>, EvalError> {
    check_pairs(pairs, &run.agents)?;
    let rows = rows_of_run(run);
    Ok(pairs.iter().map(|(a, b)| compare(&rows, a, b)).collect())
}

/// The content of summary.json.
pub fn summary_json(run: &NavRun, sums: &[AgentSummary], comparisons: &[Comparison]) -> serde_json::Value {
    serde_json::json!({
        "format": "vloc-eval-nav/1",
        "protocol": run.settings.protocol,
        "settings": run.settings,
        "env": run.env_spec,
        "export": run.export_dir,
        "index": run.index_dir,
        "episodes": {
            "source": run.episodes_source,
            "count": run.set.episodes.len(),
            "rejected": run.set.rejected_by_oracle,
            "sampling_s": run.sampling_s,
        },
        "intervals": {
            "level": 0.95,
            "sr": "Wilson score",
            "spl_ddr": "percentile bootstrap over episodes",
            "bootstrap_resamples": BOOTSTRAP_RESAMPLES,
            "bootstrap_seed": BOOTSTRAP_SEED,
        },
        "agents": sums,
        "agent_descriptions": run.descriptions,
        "training_overlap": run.overlap,
        "paired_comparisons": comparisons,
        "timing": run.timing,
        "jobs": run.jobs,
        "resumed": run.resumed,
        "memo": run.memo,
        "notes": run.notes,
    })
}

/// One `episodes.jsonl` row: the fields the README lists.
#[derive(Serialize)]
struct EpisodeRow<'a> {
    episode_id: &'a str,
    agent: &'a str,
    difficulty: Option<Difficulty>,
    success: bool,
    success_stop: bool,
    spl: f64,
    ddr: f64,
    steps: u32,
    path_length_m: f64,
    euclidean_distance: f64,
    geodesic_distance: Option<f64>,
    replans: usize,
    loops: usize,
    mean_loc_error_m: Option<f64>,
    wall_ms: f64,
}

fn jsonl<T: Serialize>(rows: impl Iterator<Item = T>) -> Vec<u8> {
    let mut out = Vec::new();
    for r in rows {
        serde_json::to_writer(&mut out, &r).expect("rows serialise");
        out.push(b'\n');
    }
    out
}


/// Write every report file of `run` into `out` atomically; returns the results.md text.
pub fn write(run: &NavRun, out: &Path) -> Result<String, EvalError> {
    write_with_comparisons(run, out, &[])
}

/// `write` with a "Paired comparisons" section for each pair of agents (`--compare A,B`).
pub fn write_with_comparisons(run: &NavRun, out: &Path, pairs: &[(String, String)]) -> Result<String, EvalError> {
    let comps = comparisons(run, pairs)?;
    let sums = summarize(run);
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| EvalError::io(parent, e))?;
    let name = out.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "report".into());
    let tmp = tempfile::Builder::new().prefix(&format!(".{name}.tmp-")).tempdir_in(parent).map_err(|e| EvalError::io(parent, e))?;
    let put = |file: &str, bytes: &[u8]| -> Result<(), EvalError> {
        let p = tmp.path().join(file);
        std::fs::write(&p, bytes).map_err(|e| EvalError::io(&p, e))
    };
    let md = results_markdown(run, &sums, &comps);
    put("results.md", md.as_bytes())?;
    put(
        "episodes.jsonl",
        &jsonl(run.results.iter().map(|r| EpisodeRow {
            episode_id: &r.episode_id,
            agent: &r.agent,
            difficulty: r.difficulty,
            success: r.outcome.success,
            success_stop: r.outcome.success_stop,
            spl: r.outcome.spl(),
            ddr: r.outcome.ddr(),
            steps: r.outcome.steps,
            path_length_m: r.outcome.path_length_m,
            euclidean_distance: r.outcome.euclidean_distance,
            geodesic_distance: r.outcome.geodesic_distance,
            replans: r.replan_count(),
            loops: r.loop_count(),
            mean_loc_error_m: r.mean_loc_error_m(),
            wall_ms: r.wall_ms,
        })),
    )?;
    put("trajectories.jsonl", &jsonl(run.results.iter()))?;
    let summary = summary_json(run, &sums, &comps);
    put("summary.json", &serde_json::to_vec_pretty(&summary).expect("summary serialises"))?;
    put("episodes.json", &serde_json::to_vec_pretty(&run.set).expect("episode set serialises"))?;
    super::plots::write_all(run, &sums, tmp.path())?;
    // Swap the finished directory in: the old report (if any) is moved aside first and removed
    // only once the new one is in place.
    let tmp_path = tmp.keep();
    let backup = parent.join(format!(".{name}.old-{}", std::process::id()));
    let had_old = out.exists();
    if had_old {
        std::fs::rename(out, &backup).map_err(|e| EvalError::io(out, e))?;
    }
    if let Err(e) = std::fs::rename(&tmp_path, out) {
        if had_old {
            let _ = std::fs::rename(&backup, out);
        }
        let _ = std::fs::remove_dir_all(&tmp_path);
        return Err(EvalError::io(out, e));
    }
    if had_old {
        std::fs::remove_dir_all(&backup).map_err(|e| EvalError::io(&backup, e))?;
    }
    Ok(md)
}
