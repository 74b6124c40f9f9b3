//! Localization accuracy against ground truth: `vloc eval localization`.
//!
//! Errors: translation = 3-D distance between estimated and true position (m), yaw = absolute
//! wrapped difference (deg). A query that could not be localized (undecodable image, extractor
//! failure) counts as infinitely wrong, so failures can only make the figures worse. Medians
//! are then `inf` (JSON `null`) when at least half the queries failed.

use super::{estimate, refine_or_prior, Estimator, LocalizeError, Localizer, Match};
use crate::dataset::PosedImageSet;
use crate::geometry::Pose;
use crate::index::{load_rgb, SearchMode};
use rayon::prelude::*;
use serde::Serialize;
use std::fmt::Write as _;

/// (translation m, yaw deg) accuracy bands reported.
pub const BANDS: [(f64, f64); 4] = [(0.25, 2.0), (0.5, 5.0), (1.0, 10.0), (5.0, 45.0)];
/// (top-N, within metres) retrieval recalls reported.
pub const RECALLS: [(usize, f64); 4] = [(1, 1.0), (5, 1.0), (1, 25.0), (5, 25.0)];

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Band {
    pub translation_m: f64,
    pub yaw_deg: f64,
    pub percent: f64,
}

/// Accuracy of one estimator over a query set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Accuracy {
    pub estimator: String,
    pub queries: usize,
    pub failures: usize,
    /// `inf` (JSON null) when half or more of the queries failed.
    pub median_translation_m: f64,
    pub median_yaw_deg: f64,
    pub mean_translation_m: f64,
    pub within: Vec<Band>,
}

/// Median error: [`crate::util::median`], with `inf` for no values (nothing to be accurate about).
pub fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::INFINITY;
    }
    crate::util::median(values)
}

/// Summarise per-query errors `(translation m, yaw rad)`; `None` = failure (infinite error).
pub fn accuracy(estimator: &str, errors: &[Option<(f64, f64)>]) -> Accuracy {
    let t: Vec<f64> = errors.iter().map(|e| e.map_or(f64::INFINITY, |e| e.0)).collect();
    let y: Vec<f64> = errors.iter().map(|e| e.map_or(f64::INFINITY, |e| e.1.to_degrees())).collect();
    let n = errors.len();
    let pct = |c: usize| if n == 0 { 0.0 } else { 100.0 * c as f64 / n as f64 };
    let within = BANDS
        .iter()
        .map(|&(tm, yd)| Band {
            translation_m: tm,
            yaw_deg: yd,
            percent: pct(t.iter().zip(&y).filter(|(a, b)| **a <= tm && **b <= yd).count()),
        })
        .collect();
    Accuracy {
        estimator: estimator.into(),
        queries: n,
        failures: errors.iter().filter(|e| e.is_none()).count(),
        median_translation_m: median(&t),
        median_yaw_deg: median(&y),
        mean_translation_m: if n == 0 { f64::INFINITY } else { t.iter().sum::<f64>() / n as f64 },
        within,
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RetrievalRecall {
    pub top_n: usize,
    pub within_m: f64,
    pub percent: f64,
}

/// Recall@N within d: share of queries with at least one of the first N retrieved images
/// within d metres (3-D) of the true position. `None` = failed query (counts as a miss).
pub fn retrieval_recall(truth: &[Pose], retrieved: &[Option<Vec<Pose>>]) -> Vec<RetrievalRecall> {
    assert_eq!(truth.len(), retrieved.len());
    let n = truth.len();
    RECALLS
        .iter()
        .map(|&(top_n, d)| {
            let hits = truth
                .iter()
                .zip(retrieved)
                .filter(|(t, r)| r.as_ref().is_some_and(|r| r.iter().take(top_n).any(|p| p.distance(t) <= d)))
                .count();
            RetrievalRecall { top_n, within_m: d, percent: if n == 0 { 0.0 } else { 100.0 * hits as f64 / n as f64 } }
        })
        .collect()
}

/// HNSW vs exact search on the real query descriptors.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AnnRecall {
    pub k: usize,
    pub ef: usize,
    /// Share of queries whose HNSW top-1 is the exact top-1.
    pub recall_at_1: f64,
    /// Mean |HNSW top-k ∩ exact top-k| / k.
    pub recall_at_k: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LocalizationReport {
    pub index: String,
    pub queries_dir: String,
    pub model: String,
    pub database_images: usize,
    pub queries: usize,
    pub k: usize,
    pub search: String,
    pub consensus_radius_m: f64,
    pub consensus_yaw_tolerance_deg: f64,
    pub accuracy: Vec<Accuracy>,
    pub retrieval: Vec<RetrievalRecall>,
    /// Absent when the index has no HNSW graph.
    pub ann: Option<AnnRecall>,
    /// The 8-bit scan (`ef` = candidates re-scored) vs the exact f32 scan; present when the
    /// index is small enough for `auto` to scan (<= 8,192 entries or no graph).
    pub scan8: Option<AnnRecall>,
    /// Query images that failed (decode or extractor errors), with the reason.
    pub failed: Vec<(String, String)>,
    /// Per band, the % of queries with at least one database image inside it: the ceiling of
    /// any estimator that answers with a database pose (top1 can do no better, whatever the
    /// descriptor), so it separates what the database allows from what retrieval achieves.
    pub database_ceiling: Vec<Band>,
    /// Pose refinement (present when the localizer has a refiner: a database with depth).
    pub refine: Option<RefineStats>,
    /// Per-query refine details (CSV via [`LocalizationReport::refine_csv`]; not in the JSON).
    #[serde(skip)]
    pub refine_rows: Vec<RefineRow>,
    pub seconds: f64,
}

/// One query's refinement, for error analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineRow {
    pub image: String,
    pub truth: Pose,
    pub top1: Pose,
    pub refined: Pose,
    pub score: f64,
    /// Rank of the match that gave the pose (None = fallback to top1).
    pub rank: Option<usize>,
    /// The top-k match nearest the truth (planar m) and its yaw difference (rad).
    pub nearest_match_m: f64,
    pub nearest_match_yaw: f64,
    pub cpu_ms: f64,
}

/// Cost and behaviour of the refine estimator over the query set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefineStats {
    pub params: super::refine::RefineParams,
    /// Per-query CPU time of the refinement on its thread (ms): median and 90th percentile
    /// (includes decoding and preparing uncached database images).
    pub cpu_ms_median: f64,
    pub cpu_ms_p90: f64,
    /// Queries where no candidate could be aligned (answered with the top1 pose).
    pub fallbacks: usize,
    /// Share of queries whose refined pose came from the rank-1 match.
    pub from_rank1_percent: f64,
}

fn fmt_m(v: f64) -> String {
    if v.is_finite() { format!("{v:.3}") } else { "inf".into() }
}

impl LocalizationReport {
    /// Per-query refinement rows as CSV (degrees at the edge).
    pub fn refine_csv(&self) -> String {
        let mut s = String::from("image,x,y,yaw_deg,top1_x,top1_y,top1_yaw_deg,refined_x,refined_y,refined_yaw_deg,error_m,error_deg,score,rank,nearest_match_m,nearest_match_deg,cpu_ms\n");
        for r in &self.refine_rows {
            let _ = writeln!(
                s,
                "{},{:.4},{:.4},{:.2},{:.4},{:.4},{:.2},{:.4},{:.4},{:.2},{:.4},{:.2},{:.4},{},{:.3},{:.2},{:.2}",
                r.image, r.truth.x, r.truth.y, r.truth.yaw_deg(), r.top1.x, r.top1.y, r.top1.yaw_deg(), r.refined.x, r.refined.y, r.refined.yaw_deg(),
                r.refined.planar_distance(&r.truth), r.refined.yaw_error(&r.truth).to_degrees(), r.score,
                r.rank.map_or(String::new(), |k| k.to_string()), r.nearest_match_m, r.nearest_match_yaw.to_degrees(), r.cpu_ms
            );
        }
        s
    }

    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "Localization: index `{}` ({} images, model {}), queries `{}` ({}), k = {}, search {}\n",
            self.index, self.database_images, self.model, self.queries_dir, self.queries, self.k, self.search
        );
        let _ = write!(s, "| estimator | median m | median deg | mean m | failures |");
        for b in BANDS {
            let _ = write!(s, " <= {} m, {} deg |", b.0, b.1);
        }
        let _ = writeln!(s);
        let _ = writeln!(s, "|---|---|---|---|---|{}", "---|".repeat(BANDS.len()));
        for a in &self.accuracy {
            let _ = write!(
                s,
                "| {} | {} | {} | {} | {} |",
                a.estimator,
                fmt_m(a.median_translation_m),
                if a.median_yaw_deg.is_finite() { format!("{:.2}", a.median_yaw_deg) } else { "inf".into() },
                fmt_m(a.mean_translation_m),
                a.failures
            );
            for b in &a.within {
                let _ = write!(s, " {:.1}% |", b.percent);
            }
            let _ = writeln!(s);
        }
        let _ = write!(s, "| database ceiling | | | | |");
        for b in &self.database_ceiling {
            let _ = write!(s, " {:.1}% |", b.percent);
        }
        let _ = writeln!(s);
        let _ = writeln!(s, "\n| retrieval | {} |", self.retrieval.iter().map(|r| format!("R@{} <= {} m", r.top_n, r.within_m)).collect::<Vec<_>>().join(" | "));
        let _ = writeln!(s, "|---|{}", "---|".repeat(self.retrieval.len()));
        let _ = writeln!(s, "| % queries | {} |", self.retrieval.iter().map(|r| format!("{:.1}%", r.percent)).collect::<Vec<_>>().join(" | "));
        match &self.ann {
            Some(a) => {
                let _ = writeln!(
                    s,
                    "\nHNSW (ef = {}) vs exact: recall@1 {:.4}, recall@{} {:.4}",
                    a.ef, a.recall_at_1, a.k, a.recall_at_k
                );
            }
            None => {
                let _ = writeln!(s, "\nHNSW vs exact: the index has no HNSW graph (exact search only).");
            }
        }
        if let Some(a) = &self.scan8 {
            let _ = writeln!(
                s,
                "8-bit scan (best {} re-scored; what `auto` runs here) vs exact: recall@1 {:.4}, recall@{} {:.4}",
                a.ef, a.recall_at_1, a.k, a.recall_at_k
            );
        }
        if let Some(r) = &self.refine {
            let _ = writeln!(
                s,
                "\nrefine: {} candidates per query; per-query CPU time (one thread) median {:.1} ms, p90 {:.1} ms; {} fallbacks to top1; pose from the rank-1 match in {:.1}% of queries",
                r.params.candidates, r.cpu_ms_median, r.cpu_ms_p90, r.fallbacks, r.from_rank1_percent
            );
        }
        if !self.failed.is_empty() {
            let _ = writeln!(s, "\n{} failed queries (counted as infinite error), first: {} ({})", self.failed.len(), self.failed[0].0, self.failed[0].1);
        }
        let _ = writeln!(s, "\n{:.1} s", self.seconds);
        s
    }
}

/// Per-query retrieval for the evaluation: matches from the configured search, plus the
/// exact and HNSW id lists when the index has a graph.
struct QueryResult {
    matches: Vec<Match>,
    ann: Option<(Vec<usize>, Vec<usize>)>,
    /// Exact and 8-bit-scan id lists when `auto` scans.
    scan8: Option<(Vec<usize>, Vec<usize>)>,
    /// Refine estimator: Ok((pose, thread CPU ms, rank of the chosen candidate or None =
    /// fallback to top1, oracle pose = the aligned candidate closest to the truth)).
    refined: Option<Result<RefineOutcome, String>>,
}

struct RefineOutcome {
    score: f64,
    pose: Pose,
    cpu_ms: f64,
    rank: Option<usize>,
    oracle: Option<Pose>,
}

/// Localize every image of `queries` with both estimators and compare with the ground truth.
pub fn evaluate(loc: &Localizer, index_name: &str, queries: &PosedImageSet, batch: usize, progress: bool) -> Result<LocalizationReport, LocalizeError> {
    if batch == 0 {
        return Err(LocalizeError::Param { name: "batch".into(), value: "0".into(), expected: "at least 1".into() });
    }
    let t0 = std::time::Instant::now();
    let pb = crate::util::progress(queries.entries.len() as u64, "localizing");
    if !progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let ann_ef = loc.index.meta.hnsw.as_ref().map(|h| h.params.ef_search);
    let scan8_rescore = loc.index.auto_scans().then(|| crate::index::scan8_rescore(loc.k));
    let mut results: Vec<Result<QueryResult, String>> = Vec::with_capacity(queries.entries.len());
    for chunk in queries.entries.chunks(batch) {
        let decoded: Vec<Result<image::RgbImage, String>> =
            chunk.par_iter().map(|e| load_rgb(&queries.image_path(e)).map_err(|e| e.to_string())).collect();
        let ok: Vec<image::RgbImage> = decoded.iter().filter_map(|r| r.as_ref().ok().cloned()).collect();
        // One failing image must not sink the batch: fall back to one-by-one embedding.
        let descs: Vec<Result<Vec<f32>, String>> = match loc.embed(&ok) {
            Ok(d) => d.into_iter().map(Ok).collect(),
            Err(_) => ok.iter().map(|im| loc.embed(std::slice::from_ref(im)).map(|mut d| d.remove(0)).map_err(|e| e.to_string())).collect(),
        };
        let mut descs = descs.into_iter();
        let items: Vec<(Result<image::RgbImage, String>, Option<Result<Vec<f32>, String>>)> =
            decoded.into_iter().map(|d| { let e = d.as_ref().ok().map(|_| descs.next().expect("one descriptor per decoded image")); (d, e) }).collect();
        let chunk_results: Vec<Result<QueryResult, String>> = items
            .par_iter()
            .zip(chunk.par_iter())
            .map(|((img, desc), entry)| {
                let img = img.as_ref().map_err(|e| e.clone())?;
                let desc = desc.as_ref().expect("decoded images have a descriptor").as_ref().map_err(|e| e.clone())?;
                let matches = loc.matches(desc, loc.k, loc.mode).map_err(|e| e.to_string())?;
                let ids = |mode| loc.matches(desc, loc.k, mode).map(|m| m.iter().map(|m| m.id).collect::<Vec<usize>>()).map_err(|e| e.to_string());
                let exact = if ann_ef.is_some() || scan8_rescore.is_some() { Some(ids(SearchMode::Exact)?) } else { None };
                let ann = match (ann_ef, &exact) {
                    (Some(ef), Some(ex)) => Some((ex.clone(), ids(SearchMode::Hnsw { ef })?)),
                    _ => None,
                };
                let scan8 = match (scan8_rescore, &exact) {
                    (Some(rescore), Some(ex)) => Some((ex.clone(), ids(SearchMode::Scan8 { rescore })?)),
                    _ => None,
                };
                let refined = loc.refiner.as_ref().map(|r| {
                    let c0 = crate::util::thread_cpu_ms();
                    let out = refine_or_prior(r, img, &matches).map_err(|e| e.to_string())?;
                    let cpu_ms = crate::util::thread_cpu_ms() - c0;
                    let (rank, oracle) = match &out.3 {
                        Some(x) => (
                            Some(x.candidate),
                            x.alignments.iter().map(|a| a.1).min_by(|a, b| a.distance(&entry.pose).total_cmp(&b.distance(&entry.pose))),
                        ),
                        None => (None, None),
                    };
                    Ok(RefineOutcome { score: out.1, pose: out.0, cpu_ms, rank, oracle })
                });
                Ok(QueryResult { matches, ann, scan8, refined })
            })
            .collect();
        results.extend(chunk_results);
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();

    let truth: Vec<Pose> = queries.entries.iter().map(|e| e.pose).collect();
    let accuracy = Estimator::ALL
        .iter()
        .map(|&est| {
            let errors: Vec<Option<(f64, f64)>> = results
                .iter()
                .zip(&truth)
                .map(|(r, t)| {
                    let r = r.as_ref().ok()?;
                    let (p, _, _) = estimate(&r.matches, est, &loc.consensus)?;
                    Some((p.distance(t), p.yaw_error(t)))
                })
                .collect();
            accuracy(est.as_str(), &errors)
        })
        .collect::<Vec<_>>();
    let mut accuracy = accuracy;
    let mut refine_stats = None;
    if let Some(r) = &loc.refiner {
        let err = |p: Pose, t: &Pose| Some((p.distance(t), p.yaw_error(t)));
        let errors: Vec<Option<(f64, f64)>> = results.iter().zip(&truth).map(|(q, t)| err(outcome(q)?.pose, t)).collect();
        accuracy.push(self::accuracy(Estimator::Refine.as_str(), &errors));
        // Diagnostic, not an estimator: the aligned candidate nearest the truth (what a perfect
        // choice among the refined candidates would give; the gap to `refine` is the choice).
        let oracle: Vec<Option<(f64, f64)>> =
            results.iter().zip(&truth).map(|(q, t)| { let o = outcome(q)?; err(o.oracle.unwrap_or(o.pose), t) }).collect();
        accuracy.push(self::accuracy("refine (oracle choice)", &oracle));
        let outs: Vec<&RefineOutcome> = results.iter().filter_map(outcome).collect();
        let mut ms: Vec<f64> = outs.iter().map(|o| o.cpu_ms).collect();
        ms.sort_by(f64::total_cmp);
        let n = outs.len().max(1) as f64;
        refine_stats = Some(RefineStats {
            params: r.params.clone(),
            cpu_ms_median: median(&ms),
            cpu_ms_p90: ms.get(((ms.len() as f64 * 0.9) as usize).min(ms.len().saturating_sub(1))).copied().unwrap_or(f64::INFINITY),
            fallbacks: outs.iter().filter(|o| o.rank.is_none()).count(),
            from_rank1_percent: 100.0 * outs.iter().filter(|o| o.rank == Some(0)).count() as f64 / n,
        });
    }
    let retrieved: Vec<Option<Vec<Pose>>> =
        results.iter().map(|r| r.as_ref().ok().map(|r| r.matches.iter().map(|m| m.pose).collect())).collect();
    let ann = ann_ef.map(|ef| {
        let pairs: Vec<&(Vec<usize>, Vec<usize>)> = results.iter().filter_map(|r| r.as_ref().ok()?.ann.as_ref()).collect();
        ann_recall(&pairs, loc.k, ef)
    });
    let scan8 = scan8_rescore.map(|rescore| {
        let pairs: Vec<&(Vec<usize>, Vec<usize>)> = results.iter().filter_map(|r| r.as_ref().ok()?.scan8.as_ref()).collect();
        ann_recall(&pairs, loc.k, rescore)
    });
    let failed = queries
        .entries
        .iter()
        .zip(&results)
        .filter_map(|(e, r)| r.as_ref().err().map(|m| (e.image.clone(), m.clone())))
        .collect();
    Ok(LocalizationReport {
        index: index_name.into(),
        queries_dir: queries.root.display().to_string(),
        model: loc.index.meta.model.name.clone(),
        database_images: loc.index.len(),
        queries: queries.entries.len(),
        k: loc.k,
        search: format!("{:?}", loc.mode).to_lowercase(),
        consensus_radius_m: loc.consensus.radius_m,
        consensus_yaw_tolerance_deg: loc.consensus.yaw_tolerance.to_degrees(),
        accuracy,
        retrieval: retrieval_recall(&truth, &retrieved),
        ann,
        scan8,
        failed,
        database_ceiling: database_ceiling(&loc.index.entries().iter().map(|e| e.pose).collect::<Vec<_>>(), &truth),
        refine: refine_stats,
        refine_rows: queries
            .entries
            .iter()
            .zip(&results)
            .filter_map(|(e, q)| {
                let o = outcome(q)?;
                let m = &q.as_ref().ok()?.matches;
                let near = m.iter().min_by(|a, b| a.pose.planar_distance(&e.pose).total_cmp(&b.pose.planar_distance(&e.pose)))?;
                Some(RefineRow {
                    image: e.image.clone(),
                    truth: e.pose,
                    top1: m.first()?.pose,
                    refined: o.pose,
                    score: o.score,
                    rank: o.rank,
                    nearest_match_m: near.pose.planar_distance(&e.pose),
                    nearest_match_yaw: near.pose.yaw_error(&e.pose),
                    cpu_ms: o.cpu_ms,
                })
            })
            .collect(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// For each of `BANDS`, the % of queries with some database pose within it (translation by
/// `Pose::distance`, yaw by `Pose::yaw_error`, as the errors above).
pub fn database_ceiling(database: &[Pose], queries: &[Pose]) -> Vec<Band> {
    let hits: Vec<[bool; BANDS.len()]> = queries
        .par_iter()
        .map(|q| {
            let mut hit = [false; BANDS.len()];
            for d in database {
                let (t, y) = (d.distance(q), d.yaw_error(q).to_degrees());
                for (h, b) in hit.iter_mut().zip(BANDS) {
                    *h |= t <= b.0 && y <= b.1;
                }
            }
            hit
        })
        .collect();
    let n = queries.len().max(1) as f64;
    BANDS
        .iter()
        .enumerate()
        .map(|(i, b)| Band { translation_m: b.0, yaw_deg: b.1, percent: 100.0 * hits.iter().filter(|h| h[i]).count() as f64 / n })
        .collect()
}

fn outcome(q: &Result<QueryResult, String>) -> Option<&RefineOutcome> {
    q.as_ref().ok()?.refined.as_ref()?.as_ref().ok()
}

/// recall@1 and recall@k of approximate id lists against exact ones.
pub fn ann_recall(pairs: &[&(Vec<usize>, Vec<usize>)], k: usize, ef: usize) -> AnnRecall {
    let n = pairs.len().max(1) as f64;
    let r1 = pairs.iter().filter(|(e, a)| e.first().is_some() && e.first() == a.first()).count() as f64 / n;
    let rk = pairs
        .iter()
        .map(|(e, a)| {
            let kk = e.len().max(1);
            e.iter().filter(|id| a.contains(id)).count() as f64 / kk as f64
        })
        .sum::<f64>()
        / n;
    AnnRecall { k, ef, recall_at_1: r1, recall_at_k: rk }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_handles_infinity_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[1.0, f64::INFINITY, f64::INFINITY]), f64::INFINITY);
        assert_eq!(median(&[1.0, 2.0, f64::INFINITY]), 2.0);
        assert_eq!(median(&[]), f64::INFINITY);
    }

    #[test]
    fn database_ceiling_counts_queries_with_a_close_enough_image() {
        let db = [Pose::from_degrees(0.0, 0.0, 0.0, 0.0), Pose::from_degrees(10.0, 0.0, 0.0, 90.0)];
        let q = [
            Pose::from_degrees(0.2, 0.0, 0.0, 1.0),   // every band (0.2 m, 1 deg)
            Pose::from_degrees(10.0, 0.9, 0.0, 99.0), // 1 m / 10 deg and up
            Pose::from_degrees(0.0, 0.0, 0.0, 180.0), // in place but facing away: none
            Pose::from_degrees(5.0, 0.0, 0.0, 0.0),   // 5 m away: only 5 m / 45 deg
        ];
        let c = database_ceiling(&db, &q);
        assert_eq!(c.iter().map(|b| b.percent).collect::<Vec<_>>(), vec![25.0, 25.0, 50.0, 75.0]);
        assert!(database_ceiling(&db, &[]).iter().all(|b| b.percent == 0.0));
    }

    #[test]
    fn accuracy_bands_count_failures_as_misses() {
        let e = [
            Some((0.1, 1f64.to_radians())),  // inside every band
            Some((0.4, 4f64.to_radians())),  // from 0.5 m / 5 deg
            Some((0.4, 20f64.to_radians())), // only 5 m / 45 deg
            None,                            // failure: nowhere
        ];
        let a = accuracy("x", &e);
        assert_eq!(a.failures, 1);
        let p: Vec<f64> = a.within.iter().map(|b| b.percent).collect();
        assert_eq!(p, vec![25.0, 50.0, 50.0, 75.0]);
        assert!((a.median_translation_m - 0.4).abs() < 1e-12);
        assert!((a.median_yaw_deg - 12.0).abs() < 1e-9, "{}", a.median_yaw_deg);
        assert!(a.mean_translation_m.is_infinite());
    }

    #[test]
    fn retrieval_recall_top_n_and_radius() {
        let t = [Pose::new(0.0, 0.0, 0.0, 0.0), Pose::new(10.0, 0.0, 0.0, 0.0), Pose::new(0.0, 0.0, 0.0, 0.0)];
        let far = Pose::new(40.0, 0.0, 0.0, 0.0);
        let r = [
            Some(vec![Pose::new(0.5, 0.0, 0.0, 0.0)]),                   // R@1 1 m
            Some(vec![far, far, Pose::new(10.0, 3.0, 0.0, 0.0), far]), // R@5 25 m only
            None,
        ];
        let rec: Vec<f64> = retrieval_recall(&t, &r).iter().map(|x| x.percent).collect();
        let third = 100.0 / 3.0;
        assert_eq!(rec, vec![third, third, third, 2.0 * third]);
    }

    #[test]
    fn ann_recall_counts_overlap() {
        let a = (vec![1, 2, 3], vec![1, 3, 9]);
        let b = (vec![4, 5, 6], vec![5, 4, 6]);
        let r = ann_recall(&[&a, &b], 3, 64);
        assert_eq!(r.recall_at_1, 0.5);
        assert!((r.recall_at_k - (2.0 / 3.0 + 1.0) / 2.0).abs() < 1e-12);
    }
}
