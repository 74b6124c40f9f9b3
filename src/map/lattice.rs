//! The grid lattice behind a map-built `NavGraph`: every free cell x every heading is a state,
//! numbered `rank(cell) * headings + heading` (rank = index among the free cells in row-major
//! order), and its edges follow from the grid: forward/backward to the neighbour in the heading
//! direction when that cell is free (diagonals also need both side cells free: no corner
//! cutting), turns always. Nothing per state or per edge is stored; only the free bits with
//! their rank index and the cell index of each free cell.

use super::{NavState, PlanningGrid, StateId};
use crate::geometry::{heading_to_yaw, Action, Cell, Pose};

#[derive(Debug)]
pub(crate) struct Lattice {
    grid: PlanningGrid,
    /// Cell index (`row * cols + col`) of each free cell, by rank.
    cells: Vec<u32>,
    headings: u32,
    backward: bool,
    turn: f64,
    /// Per heading: the grid step and its cost (the cell size, or its diagonal).
    steps: Vec<(i64, i64)>,
    step_cost: Vec<f64>,
    /// `turns[((k * n + goal) * 3 + xneed) * 3 + yneed]`: the fewest turns from heading `k` that
    /// end in heading `goal` and pass through headings able to move in the needed x and y
    /// directions (0 none, 1 +, 2 -). A lower bound for A*, see `lower_bound`.
    turns: Vec<u8>,
}

/// A decoded state (see `Lattice::here`).
struct Here {
    n: u32,
    r: u32,
    k: u32,
    col: i64,
    row: i64,
    dx: i64,
    dy: i64,
    cost: f64,
}

/// Unit step of heading `k` of `n` on the grid (8 headings include the diagonals).
pub(crate) fn heading_step(k: u32, n: u32) -> (i64, i64) {
    let yaw = heading_to_yaw(k, n);
    (yaw.cos().round() as i64, yaw.sin().round() as i64)
}

impl Lattice {
    /// `grid` must have at most `super::MAX_STATES / headings` free cells and fewer than 2^32 cells.
    pub(crate) fn new(grid: PlanningGrid, headings: u32, backward: bool, turn: f64) -> Lattice {
        let mut cells = Vec::with_capacity(grid.free_count());
        for i in 0..grid.cols * grid.rows {
            if grid.free_at(i) {
                cells.push(i as u32);
            }
        }
        let cell = grid.frame.resolution;
        let steps: Vec<(i64, i64)> = (0..headings).map(|k| heading_step(k, headings)).collect();
        let step_cost = steps.iter().map(|&(dx, dy)| cell * ((dx * dx + dy * dy) as f64).sqrt()).collect();
        let turns = turn_table(&steps, backward);
        Lattice { grid, cells, headings, backward, turn, steps, step_cost, turns }
    }

    pub(crate) fn grid(&self) -> &PlanningGrid {
        &self.grid
    }
    pub(crate) fn headings(&self) -> u32 {
        self.headings
    }
    pub(crate) fn cell_m(&self) -> f64 {
        self.grid.frame.resolution
    }
    pub(crate) fn state_count(&self) -> usize {
        self.cells.len() * self.headings as usize
    }
    pub(crate) fn heap_bytes(&self) -> usize {
        self.grid.heap_bytes() + self.cells.capacity() * 4 + self.turns.capacity()
    }

    #[inline]
    fn col_row(&self, rank: u32) -> (i64, i64) {
        let i = self.cells[rank as usize] as usize;
        ((i % self.grid.cols) as i64, (i / self.grid.cols) as i64)
    }

    #[inline]
    fn free(&self, col: i64, row: i64) -> bool {
        col >= 0 && row >= 0 && (col as usize) < self.grid.cols && (row as usize) < self.grid.rows && self.grid.free_at(row as usize * self.grid.cols + col as usize)
    }

    #[inline]
    fn rank(&self, col: i64, row: i64) -> u32 {
        self.grid.rank(row as usize * self.grid.cols + col as usize)
    }

    /// From free cell (col, row), the rank of the cell one step (dx, dy) away when the move is
    /// allowed: the target free and, on a diagonal, both side cells free.
    #[inline]
    fn step_from(&self, col: i64, row: i64, dx: i64, dy: i64) -> Option<u32> {
        let (tc, tr) = (col + dx, row + dy);
        if !self.free(tc, tr) {
            return None;
        }
        if dx != 0 && dy != 0 && !(self.free(col + dx, row) && self.free(col, row + dy)) {
            return None;
        }
        Some(self.rank(tc, tr))
    }

    pub(crate) fn state(&self, id: StateId) -> NavState {
        let (r, k) = (id / self.headings, id % self.headings);
        let (col, row) = self.col_row(r);
        let cell = Cell { col, row };
        let (x, y) = self.grid.frame.cell_center(cell);
        NavState { cell, heading: k, pose: Pose::new(x, y, 0.0, heading_to_yaw(k, self.headings)) }
    }

    pub(crate) fn position_xy(&self, rank: usize) -> (f64, f64) {
        let (col, row) = self.col_row(rank as u32);
        self.grid.frame.cell_center(Cell { col, row })
    }

    pub(crate) fn find(&self, c: Cell, heading: u32) -> Option<StateId> {
        (heading < self.headings && self.grid.is_free(c)).then(|| self.rank(c.col, c.row) * self.headings + heading)
    }

    /// A state decoded: headings, cell rank, heading, cell, the heading's step and its cost.
    #[inline]
    fn here(&self, s: StateId) -> Here {
        let n = self.headings;
        let (r, k) = (s / n, s % n);
        let (col, row) = self.col_row(r);
        let (dx, dy) = self.steps[k as usize];
        Here { n, r, k, col, row, dx, dy, cost: self.step_cost[k as usize] }
    }

    #[inline]
    pub(crate) fn for_each_out(&self, s: StateId, mut f: impl FnMut(Action, StateId, f64)) {
        let Here { n, r, k, col, row, dx, dy, cost } = self.here(s);
        if let Some(t) = self.step_from(col, row, dx, dy) {
            f(Action::Forward, t * n + k, cost);
        }
        if self.backward {
            if let Some(t) = self.step_from(col, row, -dx, -dy) {
                f(Action::Backward, t * n + k, cost);
            }
        }
        f(Action::TurnLeft, r * n + (k + 1) % n, self.turn);
        f(Action::TurnRight, r * n + (k + n - 1) % n, self.turn);
    }

    /// In-edges of `t` as (source, action, cost), sorted by (source, action) as an explicit
    /// reverse index would hold them (so ties resolve as they did with materialised edges).
    #[inline]
    pub(crate) fn for_each_in(&self, t: StateId, mut f: impl FnMut(StateId, Action, f64)) {
        let Here { n, r, k, col, row, dx, dy, cost } = self.here(t);
        let mut v: [(StateId, Action, f64); 4] = [(0, Action::Forward, 0.0); 4];
        let mut len = 0;
        // Forward from (col - dx, row - dy) facing k, and backward from (col + dx, row + dy).
        if self.free(col - dx, row - dy) && self.step_from(col - dx, row - dy, dx, dy).is_some() {
            v[len] = (self.rank(col - dx, row - dy) * n + k, Action::Forward, cost);
            len += 1;
        }
        if self.backward && self.free(col + dx, row + dy) && self.step_from(col + dx, row + dy, -dx, -dy).is_some() {
            v[len] = (self.rank(col + dx, row + dy) * n + k, Action::Backward, cost);
            len += 1;
        }
        v[len] = (r * n + (k + n - 1) % n, Action::TurnLeft, self.turn);
        v[len + 1] = (r * n + (k + 1) % n, Action::TurnRight, self.turn);
        len += 2;
        let v = &mut v[..len];
        // Insertion sort of at most four.
        for i in 1..v.len() {
            let mut j = i;
            while j > 0 && (v[j - 1].0, v[j - 1].1.index()) > (v[j].0, v[j].1.index()) {
                v.swap(j - 1, j);
                j -= 1;
            }
        }
        for &(s, a, c) in v.iter() {
            f(s, a, c);
        }
    }

    /// A consistent lower bound on the cost from `s` to `t`: the translation (Manhattan cells
    /// with 4 headings, octile with 8, at the step costs) plus the fewest turns that face every
    /// direction the move needs and end in `t`'s heading. Each edge lowers it by at most its
    /// cost: a move keeps the heading and a turn changes the turn count by at most one. Scaled
    /// down by 1e-9 against rounding in the path sums.
    #[inline]
    pub(crate) fn lower_bound(&self, s: StateId, t: StateId) -> f64 {
        let (cs, rs) = self.col_row(s / self.headings);
        self.bound(cs, rs, s % self.headings, &self.goal(t))
    }

    /// `lower_bound` from `s` with the landmark bound of its cell.
    pub(crate) fn lower_bound_alt(&self, s: StateId, g: &Goal, lm: Option<&Active<'_>>) -> f64 {
        let (c, r) = self.col_row(s / self.headings);
        self.bound_alt(c, r, s % self.headings, g, lm.map_or(0.0, |a| a.bound(s / self.headings)))
    }

    /// The goal's cell and heading, for `bound`.
    pub(crate) fn goal(&self, t: StateId) -> Goal {
        let (col, row) = self.col_row(t / self.headings);
        Goal { col, row, heading: t % self.headings }
    }

    #[inline]
    fn bound(&self, col: i64, row: i64, k: u32, g: &Goal) -> f64 {
        self.bound_alt(col, row, k, g, 0.0)
    }

    /// `bound` with the translation part raised to `alt` (a landmark bound on the translation
    /// cost): the translation and the turns bound separate parts of a path's cost, and a move
    /// changes neither the turn count's lower bound downward nor `alt` by more than its cost.
    #[inline]
    fn bound_alt(&self, col: i64, row: i64, k: u32, g: &Goal, alt: f64) -> f64 {
        let n = self.headings;
        let (dx, dy) = (g.col - col, g.row - row);
        let (ax, ay) = (dx.unsigned_abs() as f64, dy.unsigned_abs() as f64);
        let straight = self.step_cost[0];
        let trans = if n == 8 {
            let (lo, hi) = if ax < ay { (ax, ay) } else { (ay, ax) };
            straight * (hi - lo) + self.step_cost[1] * lo
        } else {
            straight * (ax + ay)
        };
        let trans = trans.max(alt);
        let need = |d: i64| (d > 0) as usize + 2 * ((d < 0) as usize);
        let idx = ((k * n + g.heading) as usize * 3 + need(dx)) * 3 + need(dy);
        (trans + self.turns[idx] as f64 * self.turn) * (1.0 - 1e-9)
    }

    /// `for_each_out` with each target's `lower_bound` to `goal` (computed from the coordinates
    /// the move already has, for A*), raised to the landmark bound when `lm` is given.
    #[inline]
    pub(crate) fn for_each_out_bounded(&self, s: StateId, goal: &Goal, lm: Option<&Active<'_>>, mut f: impl FnMut(Action, StateId, f64, f64)) {
        let Here { n, r, k, col, row, dx, dy, cost } = self.here(s);
        let alt = |rank: u32| lm.map_or(0.0, |a| a.bound(rank));
        if let Some(t) = self.step_from(col, row, dx, dy) {
            f(Action::Forward, t * n + k, cost, self.bound_alt(col + dx, row + dy, k, goal, alt(t)));
        }
        if self.backward {
            if let Some(t) = self.step_from(col, row, -dx, -dy) {
                f(Action::Backward, t * n + k, cost, self.bound_alt(col - dx, row - dy, k, goal, alt(t)));
            }
        }
        let (kl, kr) = ((k + 1) % n, (k + n - 1) % n);
        let here = alt(r);
        f(Action::TurnLeft, r * n + kl, self.turn, self.bound_alt(col, row, kl, goal, here));
        f(Action::TurnRight, r * n + kr, self.turn, self.bound_alt(col, row, kr, goal, here));
    }

    /// Landmark distances (ALT): `count` free cells spread by farthest-point selection over the
    /// largest component, each with its step distance to every free cell by breadth-first
    /// search over the moves of the lattice (4- or 8-connected without corner cutting). By the
    /// triangle inequality `|d(L, t) - d(L, u)|` steps, at the straight step's cost, bound the
    /// translation from `u` to `t`, and a move changes it by at most one step: a consistent A*
    /// heuristic that sees walls the straight-line bound cannot.
    pub(crate) fn landmarks(&self, count: usize) -> Landmarks {
        let m = self.cells.len();
        let mut dist: Vec<Vec<u16>> = Vec::new();
        if m == 0 || count == 0 {
            return Landmarks { dist, step: self.step_cost[0] };
        }
        // Start from the middle free cell; its farthest cell is the first landmark.
        let mut far = self.bfs_steps((m / 2) as u32);
        let mut min_d: Vec<u16> = vec![u16::MAX; m];
        for _ in 0..count {
            let next = (0..m).filter(|&i| far[i] != u16::MAX).max_by_key(|&i| (far[i], std::cmp::Reverse(i))).map(|i| i as u32);
            let Some(l) = next else { break };
            let d = self.bfs_steps(l);
            for (md, &x) in min_d.iter_mut().zip(&d) {
                *md = (*md).min(x);
            }
            dist.push(d);
            // The next landmark is the reachable cell farthest from all chosen ones.
            far = min_d.iter().zip(&dist[0]).map(|(&md, &d0)| if d0 == u16::MAX { u16::MAX } else { md }).collect();
            if far.iter().all(|&x| x == 0 || x == u16::MAX) {
                break;
            }
        }
        Landmarks { dist, step: self.step_cost[0] }
    }

    /// Steps from free cell `rank` to every free cell (u16::MAX = unreachable or farther than
    /// 65534 steps, which then bounds nothing).
    fn bfs_steps(&self, from: u32) -> Vec<u16> {
        let m = self.cells.len();
        let mut d = vec![u16::MAX; m];
        let mut q = std::collections::VecDeque::with_capacity(4096);
        d[from as usize] = 0;
        q.push_back(from);
        let n = self.headings;
        while let Some(r) = q.pop_front() {
            let dr = d[r as usize];
            if dr == u16::MAX - 1 {
                continue;
            }
            let (col, row) = self.col_row(r);
            // Moves are reversible (turn around, or move backward), so the step graph is
            // symmetric and one search serves both directions.
            for k in 0..n {
                if let Some(t) = self.step_from(col, row, self.steps[k as usize].0, self.steps[k as usize].1) {
                    if d[t as usize] == u16::MAX {
                        d[t as usize] = dr + 1;
                        q.push_back(t);
                    }
                }
            }
        }
        d
    }
}

/// Landmark step distances per free cell (by rank); see `Lattice::landmarks`.
#[derive(Debug, Clone)]
pub struct Landmarks {
    dist: Vec<Vec<u16>>,
    step: f64,
}

impl Landmarks {
    pub fn count(&self) -> usize {
        self.dist.len()
    }
    pub fn heap_bytes(&self) -> usize {
        self.dist.iter().map(|d| d.capacity() * 2).sum()
    }
    /// The landmarks that bound most between the cells of ranks `s` and `t` (at most `k`).
    pub(crate) fn active(&self, s: u32, t: u32, k: usize) -> Active<'_> {
        let mut v: Vec<(u32, &[u16])> = self
            .dist
            .iter()
            .filter(|d| d[t as usize] != u16::MAX)
            .map(|d| ((d[t as usize] as i64 - d[s as usize] as i64).unsigned_abs() as u32, d.as_slice()))
            .collect();
        v.sort_by_key(|&(b, _)| std::cmp::Reverse(b));
        v.truncate(k);
        Active { to: v.iter().map(|&(_, d)| (d[t as usize], d)).collect(), step: self.step * (1.0 - 1e-9) }
    }
}

/// The landmarks chosen for one query and their distances to its goal cell.
pub(crate) struct Active<'a> {
    to: Vec<(u16, &'a [u16])>,
    step: f64,
}

impl Active<'_> {
    /// Lower bound on the translation cost from the cell of rank `r` to the goal cell. A cell
    /// a landmark cannot reach (another component) bounds nothing through it.
    #[inline]
    pub(crate) fn bound(&self, r: u32) -> f64 {
        let mut best = 0u16;
        for &(dt, d) in &self.to {
            let du = d[r as usize];
            if du != u16::MAX {
                best = best.max(dt.abs_diff(du));
            }
        }
        best as f64 * self.step
    }
}

/// A goal cell and heading (see `Lattice::for_each_out_bounded`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Goal {
    col: i64,
    row: i64,
    heading: u32,
}

/// The turn table of `Lattice::turns`, by breadth-first search over (heading, x served, y served).
fn turn_table(steps: &[(i64, i64)], backward: bool) -> Vec<u8> {
    let n = steps.len();
    // serves(h, need) on one axis component `c` of the step: forward moves along sign(c),
    // backward against it.
    let serves = |c: i64, need: usize| -> bool {
        match need {
            0 => true,
            1 => c > 0 || (backward && c < 0),
            _ => c < 0 || (backward && c > 0),
        }
    };
    let mut table = vec![u8::MAX; n * n * 9];
    for k in 0..n {
        for goal in 0..n {
            for xn in 0..3 {
                for yn in 0..3 {
                    let start = (k, serves(steps[k].0, xn), serves(steps[k].1, yn));
                    let mut dist = vec![u8::MAX; n * 4];
                    let key = |(h, gx, gy): (usize, bool, bool)| h * 4 + gx as usize * 2 + gy as usize;
                    let mut queue = std::collections::VecDeque::from([start]);
                    dist[key(start)] = 0;
                    let mut best = u8::MAX;
                    while let Some(st @ (h, gx, gy)) = queue.pop_front() {
                        let d = dist[key(st)];
                        if h == goal && gx && gy {
                            best = d;
                            break;
                        }
                        for h2 in [(h + 1) % n, (h + n - 1) % n] {
                            let nx = (h2, gx || serves(steps[h2].0, xn), gy || serves(steps[h2].1, yn));
                            if dist[key(nx)] == u8::MAX {
                                dist[key(nx)] = d + 1;
                                queue.push_back(nx);
                            }
                        }
                    }
                    table[((k * n + goal) * 3 + xn) * 3 + yn] = best;
                }
            }
        }
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turn_table_counts_turns() {
        let steps: Vec<(i64, i64)> = (0..4).map(|k| heading_step(k, 4)).collect();
        let t = turn_table(&steps, true);
        let at = |k: usize, g: usize, x: usize, y: usize| t[((k * 4 + g) * 3 + x) * 3 + y];
        assert_eq!(at(0, 0, 0, 0), 0);
        assert_eq!(at(0, 2, 0, 0), 2);
        // Facing east, the goal north-east and facing east: must turn to a y heading and back.
        assert_eq!(at(0, 0, 1, 1), 2);
        // Facing east, the goal west with backward moves: no turn needed.
        assert_eq!(at(0, 0, 2, 0), 0);
        let f = turn_table(&steps, false);
        assert_eq!(f[((0 * 4 + 0) * 3 + 2) * 3], 4, "west then back east without backward: four turns");
    }
}
