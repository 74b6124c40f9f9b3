//! The local search: per candidate the coarse grid, its best cells re-scored one level finer,
//! pattern search down the pyramid; per query the candidates, the pruning between them and
//! the verification against database images near the best hypotheses.

use super::cylinder::{coarse_grid_with, Cylinder};
use super::pyramid::{Intrinsics, Keyframe, QueryPyramid};
use super::kernels::{score, Hyp};
use super::{choose, Refined, RefineError, RefineParams, Refiner, COARSE, LEVELS};
use crate::geometry::{compose, relative, Pose, RelativePose};
use crate::localize::Match;
use image::RgbImage;
use serde::Serialize;

/// Thread CPU time per stage of one refinement (ms): where a query's time goes, for
/// `vloc bench refine`. The clock is read a few times per candidate (~0.5 us a read).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageCpu {
    /// Query pyramid and cylinder.
    pub query: f64,
    /// Keyframe look-ups (decoding on a cache miss).
    pub keyframes: f64,
    /// The coarse grids.
    pub grid: f64,
    /// Re-scoring the best grid cells at 1/4 resolution and the seeds' pattern search at 1/8 and 1/4.
    pub seeds: f64,
    /// The 1/2-resolution searches of the retrieved candidates.
    pub fine: f64,
    /// Verification against database images near the best hypotheses (1/4 and 1/2).
    pub verify: f64,
}

/// A stopwatch on the thread's CPU clock: `lap` returns the ms since the previous lap.
struct Laps(f64);

impl Laps {
    fn start() -> Self {
        Self(crate::util::thread_cpu_ms())
    }
    fn lap(&mut self) -> f64 {
        let t = crate::util::thread_cpu_ms();
        let d = t - self.0;
        self.0 = t;
        d
    }
}

/// Pattern search from `start` over the pyramid indices `levels` (coarse first): coordinate
/// steps of half the grid step (scaled with the level), halved when no step improves, down to
/// a quarter of the level's first step. Returns (hypothesis, score at the last level, evaluations).
fn local_search(kf: &Keyframe, q: &QueryPyramid, ks: &[Intrinsics], p: &RefineParams, start: Hyp, levels: &[usize]) -> (Hyp, f64, usize) {
    let mut h = start;
    let mut cur = f64::NEG_INFINITY;
    let mut evals = 0;
    for &li in levels {
        let scale = 0.5f64.powi((COARSE - li) as i32);
        let mut step = [0.5 * p.grid_step_m * scale, 0.5 * p.grid_step_m * scale, 0.5 * p.grid_yaw_step * scale, 0.5 * p.grid_dz_step_m * scale];
        let min_step = step[0] / 4.0;
        evals += 1;
        cur = score(kf, q, &ks[li], li, h, p.min_overlap, p.simd).unwrap_or(f64::NEG_INFINITY);
        let mut iters = 0;
        while step[0] >= min_step && iters < 60 {
            iters += 1;
            let mut best_move = (cur, h);
            for d in 0..4 {
                for sign in [-1.0, 1.0] {
                    let mut t = h;
                    t[d] += sign * step[d];
                    evals += 1;
                    if let Some(s) = score(kf, q, &ks[li], li, t, p.min_overlap, p.simd) {
                        if s > best_move.0 + 1e-9 {
                            best_move = (s, t);
                        }
                    }
                }
            }
            if best_move.1 != h {
                (cur, h) = best_move;
            } else {
                for s in step.iter_mut() {
                    *s *= 0.5;
                }
            }
        }
    }
    (h, cur, evals)
}

fn rel_of_hyp(h: Hyp) -> RelativePose {
    RelativePose { dx: h[0], dy: h[1], dz: h[3], dyaw: crate::geometry::wrap_angle(h[2]) }
}

/// The alignment down to 1/4 resolution: coarse grid, re-scoring, pattern search of each seed
/// at 1/8 and 1/4. Returns the best seed's (hypothesis, 1/4-resolution score, evaluations);
/// the 1/2-resolution search (the most expensive: 2,500 points) is left to the caller, which
/// runs it for the best seed only and only for candidates that can still win.
fn coarse_align(kf: &Keyframe, q: &QueryPyramid, cyl: &Cylinder, ks: &[Intrinsics], p: &RefineParams, cpu: &mut StageCpu, laps: &mut Laps) -> Option<(Hyp, f64, usize)> {
    let mut grid: Vec<(f64, Hyp)> = Vec::new();
    let mut evals = coarse_grid_with(kf, cyl, &ks[COARSE], p, &mut grid, p.simd);
    cpu.grid += laps.lap();
    if grid.is_empty() {
        return None;
    }
    // Only the best `rescore` cells matter: partial selection, then those sorted.
    let keep = p.rescore.min(grid.len());
    if keep < grid.len() {
        grid.select_nth_unstable_by(keep - 1, |a, b| b.0.total_cmp(&a.0));
        grid.truncate(keep);
    }
    grid.sort_by(|a, b| b.0.total_cmp(&a.0));
    // The coarse level alone is a poor judge between nearby cells: the best `rescore` cells
    // are re-scored at 1/4 resolution and the seeds taken in that order, skipping neighbours.
    let mut top: Vec<(f64, Hyp)> = grid
        .iter()
        .map(|&(_, h)| {
            evals += 1;
            (score(kf, q, &ks[COARSE - 1], COARSE - 1, h, p.min_overlap, p.simd).unwrap_or(f64::NEG_INFINITY), h)
        })
        .collect();
    top.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut seeds: Vec<Hyp> = Vec::new();
    for (_, h) in &top {
        if seeds.len() >= p.seeds {
            break;
        }
        let near = seeds.iter().any(|s| {
            (s[0] - h[0]).abs() <= p.grid_step_m * 1.01 && (s[1] - h[1]).abs() <= p.grid_step_m * 1.01 && (s[2] - h[2]).abs() <= p.grid_yaw_step * 1.01
        });
        if !near {
            seeds.push(*h);
        }
    }
    let mut best: Option<(Hyp, f64)> = None;
    for seed in seeds {
        let (h, cur, n) = local_search(kf, q, ks, p, seed, &[2, 1]);
        evals += n;
        if cur.is_finite() && best.is_none_or(|b| cur > b.1) {
            best = Some((h, cur));
        }
    }
    cpu.seeds += laps.lap();
    let (h, s) = best?;
    Some((h, s, evals))
}

/// Align `query` with each of the first `candidates` matches, keep the best (see the module
/// docs for the phases).
pub(super) fn refine_query(r: &Refiner, query: &RgbImage, matches: &[Match]) -> Result<Option<Refined>, RefineError> {
    let mut cpu = StageCpu::default();
    let mut laps = Laps::start();
    let q = QueryPyramid::new(query);
    let p = &r.params;
    let intr = r.intrinsics();
    let cyl = Cylinder::new(&q, &intr.level(LEVELS[COARSE]), p);
    let ks: Vec<Intrinsics> = LEVELS.iter().map(|&l| intr.level(l)).collect();
    cpu.query += laps.lap();
    let mut alignments = Vec::new();
    let mut used: Vec<usize> = Vec::new();
    // Phase 1, every candidate down to 1/4 resolution.
    let mut coarse = Vec::new();
    for (rank, m) in matches.iter().take(p.candidates).enumerate() {
        let kf = r.keyframe(m.id)?;
        cpu.keyframes += laps.lap();
        used.push(m.id);
        if let Some((h, s1, _)) = coarse_align(&kf, &q, &cyl, &ks, p, &mut cpu, &mut laps) {
            coarse.push((rank, m.pose, kf, h, s1));
            if s1 >= p.stop {
                break;
            }
        }
    }
    // Phase 2, at 1/2 resolution only the candidates whose 1/4-resolution score is within
    // `prune` of the best: the final score is the 1/2-resolution one, and a candidate that far
    // behind at 1/4 does not overtake (the 1/2-resolution search only moves the pose by a few cm).
    let best1 = coarse.iter().map(|c| c.4).fold(f64::NEG_INFINITY, f64::max);
    let mut best1_all = best1;
    for (rank, db, kf, h, s1) in &coarse {
        if *s1 < best1 - p.prune {
            continue;
        }
        let (h, s, _) = local_search(kf, &q, &ks, p, *h, &[0]);
        if s.is_finite() {
            alignments.push((*rank, compose(db, &rel_of_hyp(h)), s));
        }
    }
    cpu.fine += laps.lap();
    // Verification: the best distinct hypotheses, re-aligned from database images near
    // them. A true pose is seen by its neighbours too, and the nearest one warps with the
    // least distortion; an aliased one finds no support.
    let mut order: Vec<usize> = (0..alignments.len()).collect();
    order.sort_by(|&a, &b| alignments[b].2.total_cmp(&alignments[a].2));
    let mut hyps: Vec<(usize, Pose)> = Vec::new();
    for i in order {
        let (rank, pose, _) = alignments[i];
        if hyps.len() >= p.expand {
            break;
        }
        if hyps.iter().all(|(_, h)| h.planar_distance(&pose) > 1.0 || h.yaw_error(&pose) > 20f64.to_radians()) {
            hyps.push((rank, pose));
        }
    }
    for (rank, h) in hyps {
        let mut near: Vec<(f64, usize)> = r
            .poses
            .iter()
            .enumerate()
            .filter(|(id, dp)| !used.contains(id) && dp.planar_distance(&h) <= p.expand_radius_m && dp.yaw_error(&h) <= p.expand_yaw)
            // 1 rad of heading counts as 2 m: a view facing the same way shares more.
            .map(|(id, dp)| (dp.planar_distance(&h) + 2.0 * dp.yaw_error(&h), id))
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(_, id) in near.iter().take(p.expand_images) {
            used.push(id);
            cpu.verify += laps.lap();
            let kf = r.keyframe(id)?;
            cpu.keyframes += laps.lap();
            let db = r.poses[id];
            let rel = relative(&h, &db);
            let (h1, s1, _) = local_search(&kf, &q, &ks, p, [rel.dx, rel.dy, rel.dyaw, rel.dz], &[1]);
            // The same pruning rule, against the best 1/4-resolution score seen so far.
            if !s1.is_finite() || s1 < best1_all - p.prune {
                continue;
            }
            best1_all = best1_all.max(s1);
            let (h0, s0, _) = local_search(&kf, &q, &ks, p, h1, &[0]);
            if s0.is_finite() {
                alignments.push((rank, compose(&db, &rel_of_hyp(h0)), s0));
            }
        }
    }
    cpu.verify += laps.lap();
    Ok(choose(alignments, cpu))
}
