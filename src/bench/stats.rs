//! The benchmarks' timing figures: one measured time (wall and thread CPU) and its summaries.
//! Medians and quantiles are the library's one definition (`util::quantile`, type 7).

use serde::Serialize;
use std::time::Instant;

/// A measured time: wall clock and this thread's CPU time (the latter excludes the time the
/// thread was descheduled, which on shared cores is the stable figure), in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Timing {
    pub wall_ms: f64,
    pub cpu_ms: f64,
}

impl Timing {
    /// The time of one of `n` calls measured together.
    pub fn per(self, n: usize) -> Timing {
        Timing { wall_ms: self.wall_ms / n as f64, cpu_ms: self.cpu_ms / n as f64 }
    }
}

/// Run `f` once and time it.
pub fn timed<T>(f: impl FnOnce() -> T) -> (T, Timing) {
    let (w, c) = (Instant::now(), crate::util::thread_cpu_ms());
    let out = f();
    let t = Timing { wall_ms: w.elapsed().as_secs_f64() * 1e3, cpu_ms: crate::util::thread_cpu_ms() - c };
    (out, t)
}

/// Wall and CPU medians of several timings, each taken on its own.
pub fn median_timing(v: &[Timing]) -> Timing {
    let w: Vec<f64> = v.iter().map(|t| t.wall_ms).collect();
    let c: Vec<f64> = v.iter().map(|t| t.cpu_ms).collect();
    Timing { wall_ms: crate::util::median(&w), cpu_ms: crate::util::median(&c) }
}

/// Latency quantiles of a list of times in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Latency {
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
}

impl Latency {
    pub fn of(ms: &[f64]) -> Latency {
        let mut v = ms.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p| crate::util::quantile_sorted(&v, p);
        Latency { p50_ms: q(0.5), p90_ms: q(0.9), p99_ms: q(0.99) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timings_summarise_per_field() {
        let t = [Timing { wall_ms: 3.0, cpu_ms: 1.0 }, Timing { wall_ms: 1.0, cpu_ms: 2.0 }, Timing { wall_ms: 2.0, cpu_ms: 9.0 }];
        assert_eq!(median_timing(&t), Timing { wall_ms: 2.0, cpu_ms: 2.0 });
        assert_eq!(t[2].per(4), Timing { wall_ms: 0.5, cpu_ms: 2.25 });
        let l = Latency::of(&[4.0, 1.0, 3.0, 2.0, 10.0]);
        assert!(l.p50_ms == 3.0 && (l.p90_ms - 7.6).abs() < 1e-12, "{l:?}");
        let ((), t) = timed(|| std::thread::sleep(std::time::Duration::from_millis(2)));
        assert!(t.wall_ms >= 2.0 && t.cpu_ms < t.wall_ms, "{t:?}");
    }
}
