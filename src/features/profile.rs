//! Per-layer profiling of the forward passes (`VLOC_PROFILE=1 vloc bench features`).
//!
//! Spans are named `(kind, layer)`: `kind` is the cost class the bench summarises (gemm, winograd
//! transforms, im2col, copy/layout, activation, softmax, gelu, layernorm, pool, ...), `layer` the
//! place in the network. candle's CPU ops are synchronous, so the wall time between two points of
//! the forward pass is the cost of the ops between them; where a batch runs as one group of images
//! per pool thread, the groups' spans overlap and their sum is thread time. When profiling is off
//! (the default) a span costs one relaxed atomic load and nothing is allocated.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static ENABLED: AtomicBool = AtomicBool::new(false);

#[derive(Default)]
struct Acc {
    order: Vec<(&'static str, String)>,
    stats: HashMap<(&'static str, String), (f64, u64)>,
}

static ACC: Mutex<Option<Acc>> = Mutex::new(None);

/// Turn span collection on or off (process-wide).
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// A running span; its time is added to `(kind, layer)` when dropped.
pub struct Span {
    kind: &'static str,
    layer: String,
    t0: Instant,
}

impl Drop for Span {
    fn drop(&mut self) {
        let dt = self.t0.elapsed().as_secs_f64();
        let mut g = ACC.lock().unwrap_or_else(|e| e.into_inner());
        let acc = g.get_or_insert_with(Acc::default);
        let key = (self.kind, std::mem::take(&mut self.layer));
        let e = acc.stats.entry(key.clone()).or_insert_with(|| (0.0, 0));
        if e.1 == 0 {
            acc.order.push(key);
        }
        e.0 += dt;
        e.1 += 1;
    }
}

/// Start a span when profiling is on; `layer` is only evaluated then.
#[inline]
pub fn span(kind: &'static str, layer: impl FnOnce() -> String) -> Option<Span> {
    if !enabled() {
        return None;
    }
    Some(Span { kind, layer: layer(), t0: Instant::now() })
}

/// One accumulated span.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Entry {
    pub kind: String,
    pub layer: String,
    pub seconds: f64,
    pub calls: u64,
}

/// The spans collected since the last call, in first-seen order; clears them.
pub fn take() -> Vec<Entry> {
    let mut g = ACC.lock().unwrap_or_else(|e| e.into_inner());
    let Some(acc) = g.take() else { return Vec::new() };
    acc.order
        .into_iter()
        .map(|k| {
            let (s, c) = acc.stats[&k];
            Entry { kind: k.0.to_string(), layer: k.1, seconds: s, calls: c }
        })
        .collect()
}

/// Per-kind totals of `entries`, largest first.
pub fn by_kind(entries: &[Entry]) -> Vec<(String, f64)> {
    let mut m: Vec<(String, f64)> = Vec::new();
    for e in entries {
        match m.iter_mut().find(|(k, _)| *k == e.kind) {
            Some(x) => x.1 += e.seconds,
            None => m.push((e.kind.clone(), e.seconds)),
        }
    }
    m.sort_by(|a, b| b.1.total_cmp(&a.1));
    m
}
