//! Generated training data for tests and benchmarks.

use super::{NavTrajectory, TrainData};
use crate::geometry::{Action, Pose};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Synthetic data for tests and benchmarks: embeddings are a fixed random projection of the
/// pose (so that position is recoverable from the embedding); `n_traj` trajectories walk east,
/// turn left once and walk on; `n_pos` posed images on a small grid.
pub fn synthetic_data(dim: usize, n_traj: usize, n_pos: usize, seed: u64) -> TrainData {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let proj: Vec<f32> = (0..dim * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut embeddings = Vec::new();
    let mut push = |p: &Pose| {
        let f = [p.x as f32 / 10.0, p.y as f32 / 10.0, p.yaw.cos() as f32, p.yaw.sin() as f32];
        let row = embeddings.len() / dim;
        for i in 0..dim {
            embeddings.push((0..4).map(|k| proj[i * 4 + k] * f[k]).sum());
        }
        row
    };
    let mut positions = Vec::new();
    for i in 0..n_pos {
        let p = Pose::new((i % 8) as f64, (i / 8) as f64, 0.0, (i % 4) as f64 * std::f64::consts::FRAC_PI_2);
        positions.push((push(&p), p));
    }
    let mut trajectories = Vec::new();
    for s in 0..n_traj {
        let mut poses = vec![Pose::new(0.0, s as f64, 0.0, 0.0)];
        let mut actions = Vec::new();
        for k in 0..(3 + s % 6) {
            let last = *poses.last().expect("non-empty");
            if k == 2 {
                actions.push(Action::TurnLeft);
                poses.push(Pose::new(last.x, last.y, 0.0, std::f64::consts::FRAC_PI_2));
            } else {
                actions.push(Action::Forward);
                let (s, c) = last.yaw.sin_cos();
                poses.push(Pose::new(last.x + c, last.y + s, 0.0, last.yaw));
            }
        }
        let emb = poses.iter().map(&mut push).collect();
        trajectories.push(NavTrajectory { emb, poses, actions });
    }
    TrainData { embeddings, dim, positions, trajectories }
}
