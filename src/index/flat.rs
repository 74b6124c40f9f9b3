//! The search side of an 8-bit HNSW graph, over flat arrays.
//!
//! hnsw_rs builds and persists the graph; it searches it through `Arc<Point>`s whose codes
//! sit in one heap allocation each, takes a read lock per neighbour list, and loads each
//! neighbour's vector only when it gets to it. At d = 4096 a query is ~1,500 random 4 KB reads
//! and nothing else (measured: ~0.5 us per distance, the single-core DRAM rate), so the layout
//! is what matters. Here the codes are one row-major `N x dim` array (row = data id), level 0
//! is a CSR adjacency of u32 ids, the visited set is an epoch-stamped array, distances are
//! exact integers, and before each distance the *next* unvisited neighbour's row is
//! prefetched, so that one row's DRAM latency overlaps the previous row's arithmetic
//! (hnswlib does the same).
//!
//! The search is the standard HNSW one (Malkov and Yashunin, Algorithm 2 and 5): greedy
//! descent through the upper layers to a local minimum per layer, then a best-first beam of
//! width `ef` on level 0.

use super::sq8::l2sq_i8;
use hnsw_rs::prelude::Hnsw;
use std::cell::RefCell;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

pub struct FlatSq8 {
    dim: usize,
    codes: Vec<i8>,
    /// Level-0 neighbours of id i: `adj0[off0[i]..off0[i + 1]]`.
    off0: Vec<u32>,
    adj0: Vec<u32>,
    /// Neighbours on levels >= 1: `upper[l - 1]` maps an id to its list (few points: a map).
    upper: Vec<std::collections::HashMap<u32, Vec<u32>>>,
    entry: u32,
}

thread_local! {
    /// (epoch, stamps): id i is visited in this query iff stamps[i] == epoch.
    static VISITED: RefCell<(u32, Vec<u32>)> = const { RefCell::new((0, Vec::new())) };
}

impl FlatSq8 {
    /// Copy the graph structure and the codes out of an hnsw_rs graph over i8 codes whose data
    /// ids are 0..n.
    pub fn from_hnsw<D: hnsw_rs::prelude::Distance<i8> + Send + Sync>(hnsw: &Hnsw<'_, i8, D>, dim: usize) -> Result<Self, String> {
        let n = hnsw.get_nb_point();
        let mut codes = vec![0i8; n * dim];
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); n];
        let mut upper: Vec<std::collections::HashMap<u32, Vec<u32>>> = Vec::new();
        let (mut entry, mut entry_level) = (None, 0usize);
        let mut seen = vec![false; n];
        for p in hnsw.get_point_indexation() {
            let id = p.get_origin_id();
            if id >= n || seen[id] {
                return Err(format!("data id {id} out of range or repeated (expected 0..{n} once each)"));
            }
            seen[id] = true;
            let v = p.get_v();
            if v.len() != dim {
                return Err(format!("point {id}: {} components, expected {dim}", v.len()));
            }
            codes[id * dim..(id + 1) * dim].copy_from_slice(v);
            let level = p.get_point_id().0 as usize;
            for (l, nb) in p.get_neighborhood_id().into_iter().enumerate().take(level + 1) {
                let ids: Vec<u32> = nb.iter().map(|x| x.d_id as u32).collect();
                if l == 0 {
                    lists[id] = ids;
                } else {
                    if upper.len() < l {
                        upper.resize_with(l, Default::default);
                    }
                    upper[l - 1].insert(id as u32, ids);
                }
            }
            if entry.is_none() || level > entry_level {
                entry = Some(id as u32);
                entry_level = level;
            }
        }
        if seen.iter().any(|s| !s) {
            return Err("some data ids have no point".into());
        }
        upper.truncate(entry_level);
        let mut off0 = Vec::with_capacity(n + 1);
        let mut adj0 = Vec::with_capacity(lists.iter().map(Vec::len).sum());
        off0.push(0u32);
        for l in &lists {
            adj0.extend_from_slice(l);
            off0.push(adj0.len() as u32);
        }
        Ok(Self { dim, codes, off0, adj0, upper, entry: entry.unwrap_or(0) })
    }

    fn row(&self, id: u32) -> &[i8] {
        let i = id as usize * self.dim;
        &self.codes[i..i + self.dim]
    }

    #[inline(always)]
    fn prefetch(&self, id: u32) {
        #[cfg(target_arch = "x86_64")]
        {
            let r = self.row(id);
            for off in (0..r.len()).step_by(64) {
                // SAFETY: prefetching is a hint; the address lies inside `r`.
                unsafe { std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(r.as_ptr().add(off)) };
            }
        }
    }

    /// The `m` nearest ids to the code vector `q` in code distance, nearest first, from a beam
    /// of width `ef` (>= m).
    pub fn search(&self, q: &[i8], m: usize, ef: usize) -> Vec<(u32, u32)> {
        let n = self.off0.len() - 1;
        if n == 0 || m == 0 {
            return Vec::new();
        }
        let ef = ef.max(m);
        // Greedy descent through the upper layers.
        let mut cur = self.entry;
        let mut dcur = l2sq_i8(q, self.row(cur));
        for layer in self.upper.iter().rev() {
            loop {
                let mut changed = false;
                if let Some(nb) = layer.get(&cur) {
                    for &x in nb {
                        let d = l2sq_i8(q, self.row(x));
                        if d < dcur {
                            (dcur, cur, changed) = (d, x, true);
                        }
                    }
                }
                if !changed {
                    break;
                }
            }
        }
        VISITED.with(|v| {
            let mut v = v.borrow_mut();
            let (epoch, stamps) = &mut *v;
            if stamps.len() < n {
                stamps.clear();
                stamps.resize(n, 0);
                *epoch = 0;
            }
            *epoch = epoch.wrapping_add(1);
            if *epoch == 0 {
                stamps.iter_mut().for_each(|s| *s = 0);
                *epoch = 1;
            }
            let e = *epoch;
            let mut cand: BinaryHeap<Reverse<(u32, u32)>> = BinaryHeap::with_capacity(ef * 4);
            let mut best: BinaryHeap<(u32, u32)> = BinaryHeap::with_capacity(ef + 1);
            stamps[cur as usize] = e;
            cand.push(Reverse((dcur, cur)));
            best.push((dcur, cur));
            let mut todo: Vec<u32> = Vec::with_capacity(64);
            while let Some(Reverse((d, c))) = cand.pop() {
                if best.len() >= ef && d > best.peek().map_or(u32::MAX, |b| b.0) {
                    break;
                }
                todo.clear();
                let (a, b) = (self.off0[c as usize] as usize, self.off0[c as usize + 1] as usize);
                for &x in &self.adj0[a..b] {
                    if stamps[x as usize] != e {
                        stamps[x as usize] = e;
                        todo.push(x);
                    }
                }
                if let Some(&first) = todo.first() {
                    self.prefetch(first);
                }
                for (i, &x) in todo.iter().enumerate() {
                    if let Some(&next) = todo.get(i + 1) {
                        self.prefetch(next);
                    }
                    let dx = l2sq_i8(q, self.row(x));
                    if best.len() < ef || dx < best.peek().map_or(u32::MAX, |b| b.0) {
                        cand.push(Reverse((dx, x)));
                        best.push((dx, x));
                        if best.len() > ef {
                            best.pop();
                        }
                    }
                }
            }
            let mut out = best.into_sorted_vec();
            out.truncate(m);
            out.into_iter().map(|(d, id)| (id, d)).collect()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::sq8::DistSq8;
    use rand::{Rng, SeedableRng};

    fn graph(n: usize, dim: usize) -> (Vec<i8>, Hnsw<'static, i8, DistSq8>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let codes: Vec<i8> = (0..n * dim).map(|_| rng.random_range(-100i32..=100) as i8).collect();
        let h = Hnsw::<i8, DistSq8>::new(16, n, 16, 100, DistSq8);
        for i in 0..n {
            h.insert_slice((&codes[i * dim..(i + 1) * dim], i));
        }
        (codes, h)
    }

    #[test]
    fn a_beam_as_wide_as_the_database_finds_the_exact_nearest() {
        let (n, dim) = (400, 24);
        let (codes, h) = graph(n, dim);
        let flat = FlatSq8::from_hnsw(&h, dim).unwrap();
        assert_eq!(flat.codes, codes);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..20 {
            let q: Vec<i8> = (0..dim).map(|_| rng.random_range(-100i32..=100) as i8).collect();
            let mut truth: Vec<(u32, u32)> = (0..n as u32).map(|i| (i, l2sq_i8(&q, &codes[i as usize * dim..(i as usize + 1) * dim]))).collect();
            truth.sort_by_key(|&(i, d)| (d, i));
            truth.truncate(10);
            assert_eq!(flat.search(&q, 10, n), truth);
        }
        // A narrow beam still returns m sorted results, mostly the true ones.
        let q = &codes[..dim];
        let r = flat.search(q, 10, 16);
        assert_eq!(r.len(), 10);
        assert_eq!(r[0], (0, 0), "a database row finds itself");
        assert!(r.windows(2).all(|w| w[0].1 <= w[1].1));
        assert!(flat.search(q, 0, 16).is_empty());
    }

    #[test]
    fn a_corrupt_graph_is_refused() {
        // Ids must be 0..n: a graph whose ids skip one is not searchable as a flat array.
        let dim = 8;
        let h = Hnsw::<i8, DistSq8>::new(16, 4, 16, 50, DistSq8);
        for i in [0usize, 1, 3] {
            h.insert_slice((&[i as i8; 8][..], i));
        }
        assert!(FlatSq8::from_hnsw(&h, dim).is_err());
    }
}
