//! IG-Net training targets computed from poses (sec. 4.2, eqs. 2 and 5-10), in f64, independent
//! of the model. The training loop turns them into tensors.

use crate::geometry::{relative, Pose, RelativePose};

/// Number of path points predicted by the local and global path heads (`N_path`).
pub const N_PATH: usize = 5;

/// How eq. (5)'s navigation distance is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum NavDistance {
    /// Sum of step lengths (the path length in metres): what "total distance" means. Default.
    PathLength,
    /// Eq. (5) as printed: the sum of *squared* step lengths.
    AsPrinted,
}

/// Eq. (5): navigation distance from `poses[i]` to `poses[j]` (i <= j) along a trajectory.
pub fn nav_distance(poses: &[Pose], i: usize, j: usize, mode: NavDistance) -> f64 {
    assert!(i <= j && j < poses.len(), "nav_distance: need i <= j < len");
    (i..j)
        .map(|k| {
            let d = poses[k].distance(&poses[k + 1]);
            match mode {
                NavDistance::PathLength => d,
                NavDistance::AsPrinted => d * d,
            }
        })
        .sum()
}

/// Eq. (7): `S_local(t) = (min(t+1, T), ..., min(t+N_path, T))`.
pub fn local_steps(t: usize, big_t: usize) -> [usize; N_PATH] {
    std::array::from_fn(|k| (t + k + 1).min(big_t))
}

/// Eq. (8): `S_global(t) = (t + floor(k (T - t) / (N_path + 1)))_{k=1..N_path}`.
pub fn global_steps(t: usize, big_t: usize) -> [usize; N_PATH] {
    assert!(t <= big_t);
    std::array::from_fn(|k| t + ((k + 1) * (big_t - t)) / (N_PATH + 1))
}

/// Eqs. (9)/(10): the path points as poses relative to `poses[t]`.
pub fn path_targets(poses: &[Pose], t: usize, steps: [usize; N_PATH]) -> [RelativePose; N_PATH] {
    std::array::from_fn(|k| relative(&poses[steps[k]], &poses[t]))
}

/// The 5-vector `(x, y, z, cos, sin)` that the pose heads predict and `L^pos-angle` compares.
pub fn pos_angle(x: f64, y: f64, z: f64, yaw: f64) -> [f64; 5] {
    [x, y, z, yaw.cos(), yaw.sin()]
}

/// `L^pos-angle` of sec. 4.2 on plain numbers: the squared norm of the difference of the
/// `(x, y, z, cos, sin)` vectors (used by tests as the independent reference).
pub fn pos_angle_loss(pred: [f64; 5], target: [f64; 5]) -> f64 {
    pred.iter().zip(target).map(|(p, t)| (p - t) * (p - t)).sum()
}

/// Position normalisation: zero mean and unit variance per axis for absolute positions (as the
/// paper says); relative offsets, path points and distances are divided by one planar scale, so
/// that an egocentric rotation does not mix differently scaled axes.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalizer {
    pub mean: [f64; 3],
    pub std: [f64; 3],
    /// sqrt of the mean of the x and y variances.
    pub planar_scale: f64,
}

impl Normalizer {
    pub fn fit(poses: &[Pose]) -> Self {
        let n = poses.len().max(1) as f64;
        let mut mean = [0.0; 3];
        for p in poses {
            mean[0] += p.x / n;
            mean[1] += p.y / n;
            mean[2] += p.z / n;
        }
        let mut var = [0.0; 3];
        for p in poses {
            var[0] += (p.x - mean[0]).powi(2) / n;
            var[1] += (p.y - mean[1]).powi(2) / n;
            var[2] += (p.z - mean[2]).powi(2) / n;
        }
        // A flat map has no z variance: keep a unit std rather than dividing by zero.
        let std = var.map(|v| if v > 1e-12 { v.sqrt() } else { 1.0 });
        let planar = ((var[0] + var[1]) / 2.0).sqrt();
        Self { mean, std, planar_scale: if planar > 1e-9 { planar } else { 1.0 } }
    }

    pub fn absolute(&self, p: &Pose) -> [f64; 5] {
        pos_angle(
            (p.x - self.mean[0]) / self.std[0],
            (p.y - self.mean[1]) / self.std[1],
            (p.z - self.mean[2]) / self.std[2],
            p.yaw,
        )
    }

    pub fn relative(&self, r: &RelativePose) -> [f64; 5] {
        pos_angle(r.dx / self.planar_scale, r.dy / self.planar_scale, r.dz / self.std[2], r.dyaw)
    }

    pub fn distance(&self, d: f64) -> f64 {
        d / self.planar_scale
    }

    /// Undo `distance` (a predicted path length back to metres).
    pub fn distance_to_metres(&self, v: f64) -> f64 {
        v * self.planar_scale
    }

    /// Undo `absolute` on a predicted 5-vector (for reporting predicted positions).
    pub fn denormalize_absolute(&self, v: [f64; 5]) -> Pose {
        Pose::new(
            v[0] * self.std[0] + self.mean[0],
            v[1] * self.std[1] + self.mean[1],
            v[2] * self.std[2] + self.mean[2],
            v[4].atan2(v[3]),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line() -> Vec<Pose> {
        // 0 -> 1 -> 3 along x (steps of 1 and 2 m), then the goal 1 m north of the last.
        vec![
            Pose::new(0.0, 0.0, 0.0, 0.0),
            Pose::new(1.0, 0.0, 0.0, 0.0),
            Pose::new(3.0, 0.0, 0.0, 0.0),
            Pose::new(3.0, 1.0, 0.0, std::f64::consts::FRAC_PI_2),
        ]
    }

    #[test]
    fn nav_distance_both_forms() {
        let p = line();
        assert_eq!(nav_distance(&p, 0, 3, NavDistance::PathLength), 4.0);
        assert_eq!(nav_distance(&p, 0, 3, NavDistance::AsPrinted), 1.0 + 4.0 + 1.0);
        assert_eq!(nav_distance(&p, 2, 2, NavDistance::PathLength), 0.0);
    }

    #[test]
    fn steps_follow_eqs_7_and_8() {
        assert_eq!(local_steps(2, 4), [3, 4, 4, 4, 4]);
        assert_eq!(local_steps(0, 10), [1, 2, 3, 4, 5]);
        // T - t = 12: floor(12k/6) = 2k.
        assert_eq!(global_steps(0, 12), [2, 4, 6, 8, 10]);
        assert_eq!(global_steps(5, 7), [5, 5, 6, 6, 6]);
        assert_eq!(global_steps(7, 7), [7; 5]);
    }

    #[test]
    fn path_targets_are_egocentric() {
        let p = line();
        let r = path_targets(&p, 0, [1, 2, 3, 3, 3]);
        assert_eq!((r[0].dx, r[0].dy), (1.0, 0.0));
        assert_eq!((r[2].dx, r[2].dy), (3.0, 1.0));
        assert!((r[2].dyaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn pos_angle_loss_by_hand() {
        let t = pos_angle(1.0, 2.0, 0.0, 0.0); // (1, 2, 0, 1, 0)
        assert_eq!(pos_angle_loss([1.0, 2.0, 0.0, 1.0, 0.0], t), 0.0);
        assert_eq!(pos_angle_loss([0.0, 0.0, 1.0, 0.0, 1.0], t), 1.0 + 4.0 + 1.0 + 1.0 + 1.0);
    }

    #[test]
    fn normalizer_zero_mean_unit_variance() {
        let poses: Vec<Pose> = (0..10).map(|i| Pose::new(i as f64 * 2.0, 5.0 - i as f64, 1.0, 0.3)).collect();
        let n = Normalizer::fit(&poses);
        let abs: Vec<[f64; 5]> = poses.iter().map(|p| n.absolute(p)).collect();
        for axis in 0..2 {
            let m: f64 = abs.iter().map(|v| v[axis]).sum::<f64>() / 10.0;
            let v: f64 = abs.iter().map(|a| (a[axis] - m).powi(2)).sum::<f64>() / 10.0;
            assert!(m.abs() < 1e-12 && (v - 1.0).abs() < 1e-12);
        }
        assert_eq!(n.std[2], 1.0, "flat z keeps a unit std");
        let back = n.denormalize_absolute(abs[3]);
        assert!(back.distance(&poses[3]) < 1e-9 && (back.yaw - 0.3).abs() < 1e-12);
    }
}
