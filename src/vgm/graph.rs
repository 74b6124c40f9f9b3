//! VGM's topological graph memory (Kwon et al. 2021, sec. 3.1), built online from embeddings.
//!
//! Each node holds the unit-length embedding of the view that created it and the step it was
//! last visited at. At every step the view's embedding is compared with every node by cosine
//! similarity: below the threshold `th` for all of them, the view becomes a new node; otherwise
//! the agent is localized at the most similar node (the first one on ties) and that node's visit
//! time is renewed. Edges follow the temporal order: the node of the previous step and the node
//! of this step are joined whenever they differ (undirected). The graph convolution reads the
//! symmetric normalisation `D^-1/2 (A + I) D^-1/2` of this adjacency (Kipf and Welling, as
//! VGM's `normalize_sparse_adj`).
//!
//! A higher `th` creates more nodes (a view must be more similar to a node to be localized at
//! it): the IG-Net paper's "tuned" 0.85 against the default 0.75 loosens node creation.

pub use crate::agents::NodeOrigin;

/// The outcome of one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observed {
    /// The node the view was localized at (or created as).
    pub node: usize,
    pub created: bool,
    /// Cosine similarity with the most similar node before the update (None: the graph was empty).
    pub best_similarity: Option<f32>,
}

#[derive(Debug, Clone)]
pub struct GraphMemory {
    th: f32,
    dim: usize,
    max_nodes: usize,
    /// Row-major (nodes x dim) unit-length embeddings.
    emb: Vec<f32>,
    last_visit: Vec<u32>,
    origin: Vec<NodeOrigin>,
    /// Undirected edges (a < b), in the order they were added.
    edges: Vec<(u32, u32)>,
    current: Option<usize>,
}

/// Unit-length copy of `e` (zero stays zero).
pub fn normalized(e: &[f32]) -> Vec<f32> {
    let n = e.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        e.iter().map(|x| x / n).collect()
    } else {
        e.to_vec()
    }
}

impl GraphMemory {
    /// An empty graph over `dim`-d embeddings; at most `max_nodes` nodes (past it a view is
    /// always localized at its most similar node, so the model's input stays bounded).
    pub fn new(th: f32, dim: usize, max_nodes: usize) -> Self {
        GraphMemory { th, dim, max_nodes: max_nodes.max(1), emb: Vec::new(), last_visit: Vec::new(), origin: Vec::new(), edges: Vec::new(), current: None }
    }

    pub fn threshold(&self) -> f32 {
        self.th
    }
    pub fn len(&self) -> usize {
        self.last_visit.len()
    }
    pub fn is_empty(&self) -> bool {
        self.last_visit.is_empty()
    }
    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn node_embedding(&self, i: usize) -> &[f32] {
        &self.emb[i * self.dim..(i + 1) * self.dim]
    }
    pub fn last_visit(&self) -> &[u32] {
        &self.last_visit
    }
    pub fn origins(&self) -> &[NodeOrigin] {
        &self.origin
    }
    pub fn edges(&self) -> &[(u32, u32)] {
        &self.edges
    }
    /// The node the last observation was localized at.
    pub fn current(&self) -> Option<usize> {
        self.current
    }

    /// Forget where the agent is (the next view is not linked to the last one): a pre-loaded
    /// graph starts the episode this way.
    pub fn clear_current(&mut self) {
        self.current = None;
    }

    /// Set every node's visit time to `step` (a pre-loaded graph: all its nodes as of the start).
    pub fn set_visit_times(&mut self, step: u32) {
        self.last_visit.iter_mut().for_each(|t| *t = step);
    }

    fn add_edge(&mut self, a: usize, b: usize) {
        if a == b {
            return;
        }
        let e = (a.min(b) as u32, a.max(b) as u32);
        if !self.edges.contains(&e) {
            self.edges.push(e);
        }
    }

    /// Observe the view with embedding `e` at `step` (see the module doc for the rule).
    pub fn observe(&mut self, e: &[f32], step: u32, origin: NodeOrigin) -> Observed {
        assert_eq!(e.len(), self.dim, "embedding dimension");
        let u = normalized(e);
        let mut best: Option<(usize, f32)> = None;
        for i in 0..self.len() {
            let s: f32 = self.node_embedding(i).iter().zip(&u).map(|(a, b)| a * b).sum();
            if best.is_none_or(|(_, b)| s > b) {
                best = Some((i, s));
            }
        }
        let (node, created) = match best {
            Some((i, s)) if s >= self.th || self.len() >= self.max_nodes => {
                self.last_visit[i] = step;
                (i, false)
            }
            _ => {
                self.emb.extend_from_slice(&u);
                self.last_visit.push(step);
                self.origin.push(origin);
                (self.len() - 1, true)
            }
        };
        if let Some(c) = self.current {
            self.add_edge(c, node);
        }
        self.current = Some(node);
        Observed { node, created, best_similarity: best.map(|b| b.1) }
    }

    /// The dense `D^-1/2 (A + I) D^-1/2` (row-major, len x len).
    pub fn normalized_adjacency(&self) -> Vec<f32> {
        normalized_adjacency(self.len(), &self.edges)
    }
}

/// `D^-1/2 (A + I) D^-1/2` of an undirected graph on `n` nodes (row-major n x n); edges with an
/// end at or past `n` are ignored (a snapshot of a growing graph).
pub fn normalized_adjacency(n: usize, edges: &[(u32, u32)]) -> Vec<f32> {
    let mut a = vec![0f32; n * n];
    for i in 0..n {
        a[i * n + i] = 1.0;
    }
    for &(x, y) in edges {
        let (x, y) = (x as usize, y as usize);
        if x < n && y < n && x != y {
            a[x * n + y] = 1.0;
            a[y * n + x] = 1.0;
        }
    }
    let d: Vec<f32> = (0..n).map(|i| a[i * n..(i + 1) * n].iter().sum::<f32>().sqrt().recip()).collect();
    for i in 0..n {
        for j in 0..n {
            a[i * n + j] *= d[i] * d[j];
        }
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-made 2-d embeddings at known angles: cos(angle) against th decides every step.
    #[test]
    fn nodes_follow_the_threshold() {
        let at = |deg: f32| [deg.to_radians().cos(), deg.to_radians().sin()];
        // th = 0.75: cos 30 = 0.866 localizes, cos 45 = 0.707 does not.
        let mut g = GraphMemory::new(0.75, 2, 100);
        let o = g.observe(&at(0.0), 0, NodeOrigin::Step(0));
        assert!(o.created && o.node == 0 && o.best_similarity.is_none());
        let o = g.observe(&at(30.0), 1, NodeOrigin::Step(1));
        assert!(!o.created && o.node == 0, "{o:?}");
        assert!((o.best_similarity.unwrap() - 30f32.to_radians().cos()).abs() < 1e-6);
        let o = g.observe(&at(45.0), 2, NodeOrigin::Step(2));
        assert!(o.created && o.node == 1, "{o:?}");
        // 80 deg: 35 deg from node 1 (0.819 >= 0.75) -> node 1, no new edge.
        let o = g.observe(&at(80.0), 3, NodeOrigin::Step(3));
        assert!(!o.created && o.node == 1);
        // Back near node 0: localized there, the edge 0-1 exists once.
        let o = g.observe(&at(-10.0), 4, NodeOrigin::Step(4));
        assert!(!o.created && o.node == 0);
        assert_eq!(g.len(), 2);
        assert_eq!(g.edges(), &[(0, 1)]);
        assert_eq!(g.last_visit(), &[4, 3]);
        // Scale does not matter (cosine), and th = 0.9 turns the 30-degree view into a node.
        let mut tight = GraphMemory::new(0.9, 2, 100);
        tight.observe(&[2.0, 0.0], 0, NodeOrigin::Step(0));
        assert!(tight.observe(&[0.5 * at(30.0)[0], 0.5 * at(30.0)[1]], 1, NodeOrigin::Step(1)).created);
        // Exactly at th: localized (a new node needs a similarity below th).
        let th = normalized(&[3.0, 4.0])[0];
        let mut eq = GraphMemory::new(th, 2, 100);
        eq.observe(&[1.0, 0.0], 0, NodeOrigin::Step(0));
        assert!(!eq.observe(&[3.0, 4.0], 1, NodeOrigin::Step(1)).created);
        // The node cap: past it every view is localized.
        let mut capped = GraphMemory::new(0.99, 2, 2);
        for (i, d) in [0.0, 90.0, 180.0].iter().enumerate() {
            capped.observe(&at(*d), i as u32, NodeOrigin::Step(i as u32));
        }
        assert_eq!(capped.len(), 2);
        assert_eq!(capped.origins(), &[NodeOrigin::Step(0), NodeOrigin::Step(1)]);
    }

    #[test]
    fn adjacency_is_symmetrically_normalised() {
        // Path 0-1-2: degrees with self loops 2, 3, 2.
        let a = normalized_adjacency(3, &[(0, 1), (1, 2)]);
        let s6 = 1.0 / 6f32.sqrt();
        let want = [0.5, s6, 0.0, s6, 1.0 / 3.0, s6, 0.0, s6, 0.5];
        for (x, y) in a.iter().zip(want) {
            assert!((x - y).abs() < 1e-6, "{a:?}");
        }
        // A snapshot with 2 nodes ignores the edge to node 2.
        let b = normalized_adjacency(2, &[(0, 1), (1, 2)]);
        assert!(b.iter().all(|v| (v - 0.5).abs() < 1e-6));
    }
}
