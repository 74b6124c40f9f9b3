//! The planner a server shares between requests: a graph, a goal-tree cache bounded by bytes,
//! and the rule deciding when a goal earns a tree.
//!
//! A goal tree costs one full reverse Dijkstra (about a second and ~60 MB on a 6.6-million-state
//! lattice) and then answers every re-plan toward its goal in well under a millisecond; a
//! point-to-point search (A* by default) answers one query in tens of milliseconds. So a goal's
//! first request is searched, and a goal asked for again (a robot re-planning toward it) gets its
//! tree built in the background, one build at a time, while its requests keep being searched
//! until the tree is there.

use super::{shortest_path_landmarks, GoalTree, GoalTreeCache, Plan, PlanError, Search};
use crate::map::{Landmarks, NavGraph, StateId};
use serde::Serialize;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

/// How a plan was answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum PlanRoute {
    /// A walk down the cached goal tree.
    Tree,
    /// A point-to-point search.
    Search,
}

/// How many goals without a tree are remembered (a second request within them builds one).
const RECENT_GOALS: usize = 64;

/// Landmarks of the A* bound (see `NavGraph::landmarks`).
pub const LANDMARKS: usize = 8;

#[derive(Debug)]
pub struct SharedPlanner {
    graph: Arc<NavGraph>,
    search: Search,
    /// Landmark distances raising A*'s bound on a lattice (built with the planner).
    landmarks: Option<Landmarks>,
    cache: Mutex<GoalTreeCache>,
    recent: Mutex<VecDeque<StateId>>,
    building: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl SharedPlanner {
    /// `max_tree_bytes` bounds the cached trees (least recently used evicted first). With A*
    /// on a lattice, `LANDMARKS` landmark distances are computed first (2 bytes per free cell
    /// each; a few hundred milliseconds on a 1.6-million-cell map).
    pub fn new(graph: Arc<NavGraph>, search: Search, max_tree_bytes: usize) -> Arc<Self> {
        let landmarks = if search == Search::AStar { graph.landmarks(LANDMARKS) } else { None };
        Arc::new(SharedPlanner {
            graph,
            search,
            landmarks,
            cache: Mutex::new(GoalTreeCache::with_budget(usize::MAX, max_tree_bytes)),
            recent: Mutex::new(VecDeque::new()),
            building: AtomicBool::new(false),
        })
    }

    pub fn graph(&self) -> &Arc<NavGraph> {
        &self.graph
    }

    /// The cheapest path from `from` to `to` and how it was found (see the module notes).
    pub fn plan(self: &Arc<Self>, from: StateId, to: StateId) -> Result<(Plan, PlanRoute), PlanError> {
        let cached = lock(&self.cache).lookup(to);
        if let Some(tree) = cached {
            return Ok((tree.path_from(&self.graph, from)?, PlanRoute::Tree));
        }
        let plan = shortest_path_landmarks(&self.graph, from, to, self.search, self.landmarks.as_ref())?;
        let again = {
            let mut recent = lock(&self.recent);
            let again = recent.contains(&to);
            if !again {
                if recent.len() == RECENT_GOALS {
                    recent.pop_front();
                }
                recent.push_back(to);
            }
            again
        };
        if again && !self.building.swap(true, Ordering::AcqRel) {
            let me = self.clone();
            let spawned = std::thread::Builder::new().name("goal-tree".into()).spawn(move || {
                if let Ok(t) = GoalTree::build(&me.graph, to) {
                    lock(&me.cache).insert(Arc::new(t));
                    lock(&me.recent).retain(|&g| g != to);
                }
                me.building.store(false, Ordering::Release);
            });
            if spawned.is_err() {
                self.building.store(false, Ordering::Release);
            }
        }
        Ok((plan, PlanRoute::Search))
    }

    /// The tree toward `goal`, built now when not cached (and then cached).
    pub fn prepare(&self, goal: StateId) -> Result<Arc<GoalTree>, PlanError> {
        if let Some(t) = lock(&self.cache).lookup(goal) {
            return Ok(t);
        }
        let t = Arc::new(GoalTree::build(&self.graph, goal)?);
        lock(&self.cache).insert(t.clone());
        Ok(t)
    }

    /// Whether a tree toward `goal` is cached.
    pub fn is_cached(&self, goal: StateId) -> bool {
        lock(&self.cache).trees_goal(goal)
    }

    /// Whether a background tree build is running.
    pub fn is_building(&self) -> bool {
        self.building.load(Ordering::Acquire)
    }

    /// Heap bytes of the landmark distances.
    pub fn landmark_bytes(&self) -> usize {
        self.landmarks.as_ref().map_or(0, |l| l.heap_bytes())
    }

    /// Bytes and count of the cached trees.
    pub fn cache_usage(&self) -> (usize, usize) {
        let c = lock(&self.cache);
        (c.bytes(), c.len())
    }
}

impl GoalTreeCache {
    /// Whether a tree toward `goal` is held (the recency order is left alone).
    pub fn trees_goal(&self, goal: StateId) -> bool {
        self.trees.iter().any(|t| t.goal() == goal)
    }
}
