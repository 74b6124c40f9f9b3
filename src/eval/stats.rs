//! The statistics of the comparison reports: 95 % intervals beside every rate and paired tests
//! between two agents on the same episodes.
//!
//! - `wilson`: the Wilson score interval of a binomial proportion (SR, SR-stop). Unlike the
//!   normal approximation it stays inside [0, 1] and is not degenerate at 0/n or n/n, which
//!   the oracle and random rows hit all the time.
//! - `bootstrap_mean_ci`: the percentile bootstrap interval of a mean over episodes (SPL,
//!   SPL-geo, DDR: bounded, skewed, with a point mass at 0 from the failures, so no normal
//!   interval). Seeded, so a report is reproducible to the last digit.
//! - `mcnemar_exact`: the exact McNemar test of two paired success rates: under "no
//!   difference" each discordant episode (one agent succeeded, the other did not) is a fair
//!   coin, so the two-sided p-value is a binomial tail.
//! - `paired_bootstrap_diff`: the mean of per-episode differences (agent A minus agent B on
//!   the same episode) with its percentile-bootstrap interval and the two-sided p-value that
//!   inverts that interval.
//!
//! The formulas are a few lines each and checked against published values in the tests; a
//! statistics crate would bring a linear-algebra stack for them.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The standard normal quantile of a two-sided 95 % interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Bootstrap resamples of the reports' intervals and tests.
pub const BOOTSTRAP_RESAMPLES: usize = 10_000;

/// Seed of the reports' bootstraps (fixed: the same episodes give the same intervals).
pub const BOOTSTRAP_SEED: u64 = 20_240_607;

/// The significance level of the reports' sentences.
pub const ALPHA: f64 = 0.05;

/// A closed interval `[lo, hi]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    pub fn contains(&self, x: f64) -> bool {
        self.lo <= x && x <= self.hi
    }
}

/// Wilson score interval of `k` successes in `n` trials at normal quantile `z` (1.96 for 95 %):
/// `(p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n)`. `None` for `n = 0`.
pub fn wilson(k: usize, n: usize, z: f64) -> Option<Interval> {
    if n == 0 {
        return None;
    }
    let k = k.min(n);
    let (nf, p) = (n as f64, k as f64 / n as f64);
    let z2 = z * z;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = z / denom * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt();
    // At k = 0 or k = n one bound is exactly 0 or 1; rounding must not put it a hair outside.
    let lo = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if k == n { 1.0 } else { (centre + half).min(1.0) };
    Some(Interval { lo, hi })
}

use crate::util::quantile_sorted;

/// Means of `resamples` bootstrap resamples (with replacement, the size of `values`), sorted.
fn bootstrap_means(values: &[f64], resamples: usize, seed: u64) -> Vec<f64> {
    let n = values.len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut means: Vec<f64> = (0..resamples.max(1))
        .map(|_| (0..n).map(|_| values[rng.random_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    means
}

/// 95 % percentile-bootstrap interval of the mean of `values` (episodes resampled with
/// replacement, `resamples` times, from `seed`). `None` for no values. The same inputs give
/// the same interval.
pub fn bootstrap_mean_ci(values: &[f64], resamples: usize, seed: u64) -> Option<Interval> {
    if values.is_empty() {
        return None;
    }
    let means = bootstrap_means(values, resamples, seed);
    Some(Interval { lo: quantile_sorted(&means, 0.025), hi: quantile_sorted(&means, 0.975) })
}

/// Two-sided exact McNemar p-value for `b` and `c` discordant pairs (pairs where only the
/// first, or only the second, of the two succeeded): `min(1, 2 P[X <= min(b, c)])` with
/// `X ~ Binomial(b + c, 1/2)`. 1 when there is no discordant pair.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    // Binomial(n, 1/2) pmf in log space: ln C(n, i+1) = ln C(n, i) + ln((n - i) / (i + 1)), so
    // large n neither overflows the coefficients nor underflows 2^-n.
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_c = 0.0;
    let mut tail = 0.0;
    for i in 0..=b.min(c) {
        if i > 0 {
            ln_c += ((n - i + 1) as f64 / i as f64).ln();
        }
        tail += (ln_c + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// A paired difference of means: agent A minus agent B over the same episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairedDiff {
    /// Mean of the per-episode differences (= mean of A minus mean of B).
    pub mean_diff: f64,
    /// 95 % percentile-bootstrap interval of `mean_diff` (pairs resampled together).
    pub ci: Interval,
    /// Two-sided p-value of "mean difference 0": the smallest level at which the percentile
    /// interval would still contain 0, `min(1, 2 (1 + min(#{d* <= 0}, #{d* >= 0})) / (B + 1))`
    /// over the B resampled mean differences d*. It agrees with the interval: p < 0.05 exactly
    /// when 0 lies outside (up to the +1 correction, which keeps p above 0).
    pub p: f64,
}

/// Paired bootstrap of the mean difference `a[i] - b[i]` (episode `i` of both agents): the
/// episodes are resampled with replacement, pairs kept together, `resamples` times from `seed`.
/// `None` when the slices are empty; panics when their lengths differ (a pairing bug).
pub fn paired_bootstrap_diff(a: &[f64], b: &[f64], resamples: usize, seed: u64) -> Option<PairedDiff> {
    assert_eq!(a.len(), b.len(), "paired samples of different lengths");
    if a.is_empty() {
        return None;
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let mean_diff = d.iter().sum::<f64>() / d.len() as f64;
    let means = bootstrap_means(&d, resamples, seed);
    let le = means.iter().filter(|m| **m <= 0.0).count();
    let ge = means.iter().filter(|m| **m >= 0.0).count();
    let p = (2.0 * (1 + le.min(ge)) as f64 / (means.len() + 1) as f64).min(1.0);
    Some(PairedDiff { mean_diff, ci: Interval { lo: quantile_sorted(&means, 0.025), hi: quantile_sorted(&means, 0.975) }, p })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn wilson_matches_published_values() {
        // Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score, z = 1.96).
        for (k, n, lo, hi) in [(81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718)] {
            let w = wilson(k, n, 1.96).unwrap();
            assert!(close(w.lo, lo, 5e-5) && close(w.hi, hi, 5e-5), "{k}/{n}: {w:?}, expected [{lo}, {hi}]");
        }
        // 8/10 by hand: centre (0.8 + 0.19208) / 1.38416 = 0.716738, half 1.41602 * sqrt(0.025604).
        let w = wilson(8, 10, 1.96).unwrap();
        assert!(close(w.lo, 0.4902, 5e-5) && close(w.hi, 0.9433, 5e-5), "{w:?}");
        // 0/n and n/n: the open bound is z²/(n + z²) away from the edge.
        let w = wilson(0, 50, Z95).unwrap();
        assert_eq!(w.lo, 0.0);
        assert!(close(w.hi, Z95 * Z95 / (50.0 + Z95 * Z95), 1e-12) && close(w.hi, 0.0713, 5e-5), "{w:?}");
        let w = wilson(50, 50, Z95).unwrap();
        assert_eq!(w.hi, 1.0);
        assert!(close(w.lo, 50.0 / (50.0 + Z95 * Z95), 1e-12) && close(w.lo, 0.9287, 5e-5), "{w:?}");
        assert_eq!(wilson(0, 0, Z95), None);
        // Symmetric: k/n mirrors (n-k)/n.
        let (a, b) = (wilson(3, 17, Z95).unwrap(), wilson(14, 17, Z95).unwrap());
        assert!(close(a.lo, 1.0 - b.hi, 1e-12) && close(a.hi, 1.0 - b.lo, 1e-12));
    }

    /// Binomial(n, 1/2) two-sided tail by the textbook formula with exact integer coefficients.
    fn binom_two_sided(b: u64, c: u64) -> f64 {
        let n = b + c;
        let choose = |n: u64, k: u64| (0..k).fold(1u128, |acc, i| acc * (n - i) as u128 / (i + 1) as u128);
        let tail: u128 = (0..=b.min(c)).map(|i| choose(n, i)).sum();
        (2.0 * tail as f64 / 2f64.powi(n as i32)).min(1.0)
    }

    #[test]
    fn mcnemar_exact_is_the_binomial_tail() {
        // By hand: 1 vs 6 discordant, 2 (1 + 7) / 128 = 0.125; 0 vs 5, 2 / 32; 2 vs 10, 2 * 79 / 4096.
        assert!(close(mcnemar_exact(1, 6), 0.125, 1e-15));
        assert!(close(mcnemar_exact(6, 1), 0.125, 1e-15));
        assert!(close(mcnemar_exact(0, 5), 0.0625, 1e-15));
        assert!(close(mcnemar_exact(2, 10), 158.0 / 4096.0, 1e-15));
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(4, 4), 1.0);
        for b in 0..20 {
            for c in 0..20 {
                let (p, q) = (mcnemar_exact(b, c), binom_two_sided(b as u64, c as u64));
                assert!(close(p, q, 1e-12 * q.max(1e-300)), "{b}, {c}: {p} vs {q}");
            }
        }
        // Large counts: no overflow, a tiny but positive p; 2^-1100 underflows to 0 cleanly.
        let p = mcnemar_exact(400, 600);
        assert!(p > 0.0 && p < 1e-9, "{p}");
        assert_eq!(mcnemar_exact(0, 1100), 0.0);
        assert!(close(mcnemar_exact(500, 500), 1.0, 1e-12));
    }

    #[test]
    fn bootstrap_is_deterministic_and_sane() {
        let v: Vec<f64> = (0..40).map(|i| ((i * 37) % 11) as f64 / 10.0).collect();
        let a = bootstrap_mean_ci(&v, 2000, 7).unwrap();
        assert_eq!(Some(a), bootstrap_mean_ci(&v, 2000, 7), "same seed, same interval");
        assert_ne!(Some(a), bootstrap_mean_ci(&v, 2000, 8));
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        assert!(a.lo < mean && mean < a.hi, "{a:?} around {mean}");
        // Constant values: a zero-width interval; no values: none.
        assert_eq!(bootstrap_mean_ci(&[0.5; 9], 500, 1), Some(Interval { lo: 0.5, hi: 0.5 }));
        assert_eq!(bootstrap_mean_ci(&[], 500, 1), None);
    }

    #[test]
    fn bootstrap_interval_width_and_coverage() {
        // Bernoulli(0.3) samples of 100: the interval should be about +-1.96 sqrt(0.21 / 100) =
        // +-0.09 wide and cover 0.3 in about 95 % of repetitions (percentile intervals run a
        // little short at this n; 200 repetitions put +-3 % of noise on the rate).
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let (mut covered, reps) = (0, 200);
        let mut width = 0.0;
        for r in 0..reps {
            let v: Vec<f64> = (0..100).map(|_| f64::from(u8::from(rng.random_bool(0.3)))).collect();
            let ci = bootstrap_mean_ci(&v, 1000, r).unwrap();
            covered += usize::from(ci.contains(0.3));
            width += (ci.hi - ci.lo) / reps as f64;
        }
        let rate = covered as f64 / reps as f64;
        assert!((0.89..=0.99).contains(&rate), "coverage {rate}");
        assert!(close(width, 2.0 * 1.96 * (0.21f64 / 100.0).sqrt(), 0.02), "mean width {width}");
    }

    #[test]
    fn paired_bootstrap_difference() {
        // Identical agents: difference 0, p = 1.
        let a = [0.5, 0.0, 0.8, 0.3, 0.0, 1.0];
        let d = paired_bootstrap_diff(&a, &a, 2000, 3).unwrap();
        assert_eq!(d.mean_diff, 0.0);
        assert_eq!(d.p, 1.0);
        assert_eq!(d.ci, Interval { lo: 0.0, hi: 0.0 });
        // A always 0.4 above B: the interval is the point 0.4 and p is the floor 2 / (B + 1).
        let b: Vec<f64> = a.iter().map(|x| x - 0.4).collect();
        let d = paired_bootstrap_diff(&a, &b, 999, 3).unwrap();
        assert!(close(d.mean_diff, 0.4, 1e-12) && close(d.ci.lo, 0.4, 1e-12) && close(d.ci.hi, 0.4, 1e-12));
        assert!(close(d.p, 2.0 / 1000.0, 1e-15));
        // Noisy differences around 0 are not significant; pairing removes the shared part.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let base: Vec<f64> = (0..60).map(|_| rng.random::<f64>()).collect();
        let noisy: Vec<f64> = base.iter().map(|x| x + 0.01 * (rng.random::<f64>() - 0.5)).collect();
        let d = paired_bootstrap_diff(&base, &noisy, 2000, 11).unwrap();
        assert!(d.ci.contains(d.mean_diff) && d.ci.hi - d.ci.lo < 0.01, "{d:?}");
        let shifted: Vec<f64> = noisy.iter().map(|y| y - 0.02).collect();
        let s = paired_bootstrap_diff(&base, &shifted, 2000, 11).unwrap();
        assert!(s.p < ALPHA && !s.ci.contains(0.0), "{s:?}");
        assert_eq!(Some(s), paired_bootstrap_diff(&base, &shifted, 2000, 11), "deterministic");
        assert_eq!(paired_bootstrap_diff(&[], &[], 10, 0), None);
    }
}
