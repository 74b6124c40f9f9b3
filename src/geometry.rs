//! Poses, angles, egocentric frames and the one world<->grid convention.
//!
//! Units: metres and radians inside the library; degrees only at the edges (CSV, JSON, CLI).
//! Yaw is counter-clockwise from +x with z up (the same as ROS yaw and the Doom ANGLE).

use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};
use std::fmt;

/// A camera / agent pose: position in metres, yaw in radians (CCW from +x, z up).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw: f64,
}

impl Pose {
    pub const fn new(x: f64, y: f64, z: f64, yaw: f64) -> Self {
        Self { x, y, z, yaw }
    }

    /// Build from the edge representation (yaw in degrees).
    pub fn from_degrees(x: f64, y: f64, z: f64, yaw_deg: f64) -> Self {
        Self::new(x, y, z, yaw_deg.to_radians())
    }

    /// Yaw in degrees, wrapped to (-180, 180].
    pub fn yaw_deg(&self) -> f64 {
        wrap_angle(self.yaw).to_degrees()
    }

    /// True when every component is finite (no NaN, no infinity).
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite() && self.yaw.is_finite()
    }

    /// Euclidean distance between positions in the ground plane (x, y).
    pub fn planar_distance(&self, other: &Pose) -> f64 {
        (self.x - other.x).hypot(self.y - other.y)
    }

    /// Euclidean distance between positions in 3-D.
    pub fn distance(&self, other: &Pose) -> f64 {
        let (dx, dy, dz) = (self.x - other.x, self.y - other.y, self.z - other.z);
        (dx * dx + dy * dy + dz * dz).sqrt()
    }

    /// Absolute yaw difference in radians, in [0, pi].
    pub fn yaw_error(&self, other: &Pose) -> f64 {
        angle_diff(self.yaw, other.yaw).abs()
    }
}

impl fmt::Display for Pose {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "({:.3}, {:.3}, {:.3}, {:.1} deg)",
            self.x,
            self.y,
            self.z,
            self.yaw_deg()
        )
    }
}

/// Wrap an angle in radians to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let mut r = a.rem_euclid(TAU); // [0, 2pi)
    if r > PI {
        r -= TAU;
    }
    r
}

/// Wrap an angle in degrees to (-180, 180].
pub fn wrap_degrees(a: f64) -> f64 {
    let mut r = a.rem_euclid(360.0);
    if r > 180.0 {
        r -= 360.0;
    }
    r
}

/// Signed smallest difference `a - b` in radians, in (-pi, pi].
pub fn angle_diff(a: f64, b: f64) -> f64 {
    wrap_angle(a - b)
}

/// Circular mean of angles (radians) with non-negative weights; `None` when the weighted
/// resultant vanishes (e.g. two opposite headings of equal weight) or no weight is positive.
pub fn circular_mean(angles: &[f64], weights: &[f64]) -> Option<f64> {
    assert_eq!(angles.len(), weights.len(), "circular_mean: one weight per angle");
    let (mut s, mut c) = (0.0, 0.0);
    for (&a, &w) in angles.iter().zip(weights) {
        s += w * a.sin();
        c += w * a.cos();
    }
    if s.hypot(c) < 1e-12 {
        None
    } else {
        Some(s.atan2(c))
    }
}

/// A pose relative to another: the offset expressed in `p1`'s egocentric frame and the yaw
/// difference, as IG-Net's eq. (2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RelativePose {
    pub dx: f64,
    pub dy: f64,
    pub dz: f64,
    /// yaw2 - yaw1 wrapped to (-pi, pi].
    pub dyaw: f64,
}

/// IG-Net eq. (2): `relative(p2, p1) = ((x2 - x1, y2 - y1, z2 - z1) R(-theta1)^T, theta2 - theta1)`.
///
/// `R(-theta1)` is the rotation about z by `-theta1`; multiplying the row vector by its transpose
/// applies `R(-theta1)` to the column offset, i.e. rotates the world offset into `p1`'s frame:
/// +x is "ahead of p1", +y is "to p1's left".
pub fn relative(p2: &Pose, p1: &Pose) -> RelativePose {
    let (dx, dy, dz) = (p2.x - p1.x, p2.y - p1.y, p2.z - p1.z);
    let (s, c) = p1.yaw.sin_cos();
    RelativePose {
        dx: c * dx + s * dy,
        dy: -s * dx + c * dy,
        dz,
        dyaw: angle_diff(p2.yaw, p1.yaw),
    }
}

/// The inverse of [`relative`]: the world pose whose relative pose to `p1` is `rel`.
pub fn compose(p1: &Pose, rel: &RelativePose) -> Pose {
    let (s, c) = p1.yaw.sin_cos();
    Pose {
        x: p1.x + c * rel.dx - s * rel.dy,
        y: p1.y + s * rel.dx + c * rel.dy,
        z: p1.z + rel.dz,
        yaw: wrap_angle(p1.yaw + rel.dyaw),
    }
}

/// A grid cell index: column (along +x) and row (along +y) counted from the grid origin.
/// Note the ROS image convention (row 0 at the top) is handled by `map`, not here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Cell {
    pub col: i64,
    pub row: i64,
}

/// The one world<->grid convention: cell `(col, row)` covers
/// `[origin_x + col*res, origin_x + (col+1)*res) x [origin_y + row*res, origin_y + (row+1)*res)`
/// and its centre is `origin + (index + 0.5) * res`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridFrame {
    pub origin_x: f64,
    pub origin_y: f64,
    pub resolution: f64,
}

impl GridFrame {
    pub fn new(origin_x: f64, origin_y: f64, resolution: f64) -> Self {
        assert!(resolution > 0.0 && resolution.is_finite(), "grid resolution must be positive");
        Self { origin_x, origin_y, resolution }
    }

    /// The cell containing a world point (floor of the scaled offset).
    pub fn world_to_cell(&self, x: f64, y: f64) -> Cell {
        Cell {
            col: ((x - self.origin_x) / self.resolution).floor() as i64,
            row: ((y - self.origin_y) / self.resolution).floor() as i64,
        }
    }

    /// The centre of a cell in world coordinates.
    pub fn cell_center(&self, c: Cell) -> (f64, f64) {
        (
            self.origin_x + (c.col as f64 + 0.5) * self.resolution,
            self.origin_y + (c.row as f64 + 0.5) * self.resolution,
        )
    }
}

/// A discrete heading index `k` meaning yaw = k * 360/n degrees, for n headings.
pub fn heading_to_yaw(k: u32, n: u32) -> f64 {
    (k as f64) * TAU / (n as f64)
}

/// The nearest discrete heading index (0..n) to a yaw in radians.
pub fn yaw_to_heading(yaw: f64, n: u32) -> u32 {
    let step = TAU / n as f64;
    ((yaw.rem_euclid(TAU) / step).round() as u32) % n
}

/// The discrete actions of the grid navigation protocols (Rosano et al. and IG-Net).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    Forward,
    Backward,
    TurnLeft,
    TurnRight,
}

impl Action {
    pub const ALL: [Action; 4] = [Action::Forward, Action::Backward, Action::TurnLeft, Action::TurnRight];
    /// The IG-Net protocol's action set (no backward).
    pub const IGNET: [Action; 3] = [Action::Forward, Action::TurnLeft, Action::TurnRight];

    pub fn as_str(&self) -> &'static str {
        match self {
            Action::Forward => "forward",
            Action::Backward => "backward",
            Action::TurnLeft => "turn_left",
            Action::TurnRight => "turn_right",
        }
    }

    /// Column index in `transitions.csv` (`state,forward,backward,turn_left,turn_right`).
    pub fn index(&self) -> usize {
        match self {
            Action::Forward => 0,
            Action::Backward => 1,
            Action::TurnLeft => 2,
            Action::TurnRight => 3,
        }
    }

    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Action {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "forward" => Ok(Action::Forward),
            "backward" => Ok(Action::Backward),
            "turn_left" => Ok(Action::TurnLeft),
            "turn_right" => Ok(Action::TurnRight),
            other => Err(format!(
                "unknown action '{other}': expected forward, backward, turn_left or turn_right"
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn wrap_is_half_open() {
        assert!(close(wrap_angle(PI), PI));
        assert!(close(wrap_angle(-PI), PI));
        assert!(close(wrap_angle(3.0 * PI), PI));
        assert!(close(wrap_degrees(-180.0), 180.0));
        assert!(close(wrap_degrees(540.0), 180.0));
        assert!(close(wrap_degrees(-190.0), 170.0));
    }

    #[test]
    fn relative_matches_eq2_hand_cases() {
        // p1 at the origin facing +y (90 deg): a point 1 m north is 1 m straight ahead.
        let p1 = Pose::from_degrees(0.0, 0.0, 0.0, 90.0);
        let r = relative(&Pose::from_degrees(0.0, 1.0, 0.5, 90.0), &p1);
        assert!(close(r.dx, 1.0) && close(r.dy, 0.0) && close(r.dz, 0.5) && close(r.dyaw, 0.0));
        // A point 1 m east of p1 is on its right (-y in its frame).
        let r = relative(&Pose::from_degrees(1.0, 0.0, 0.0, 0.0), &p1);
        assert!(close(r.dx, 0.0) && close(r.dy, -1.0));
        assert!(close(r.dyaw, -PI / 2.0));
        // Yaw difference wraps across +-180: 170 - (-170) = -20 deg.
        let r = relative(&Pose::from_degrees(0.0, 0.0, 0.0, 170.0), &Pose::from_degrees(0.0, 0.0, 0.0, -170.0));
        assert!(close(r.dyaw, (-20.0f64).to_radians()));
        // p1 at (2, 3) facing 45 deg; p2 at (3, 4): sqrt(2) ahead.
        let r = relative(&Pose::from_degrees(3.0, 4.0, 0.0, 0.0), &Pose::from_degrees(2.0, 3.0, 0.0, 45.0));
        assert!(close(r.dx, 2f64.sqrt()) && close(r.dy, 0.0));
    }

    #[test]
    fn circular_mean_across_wrap() {
        let m = circular_mean(&[179f64.to_radians(), (-179f64).to_radians()], &[1.0, 1.0]).unwrap();
        assert!(close(wrap_angle(m).abs(), PI));
        let m = circular_mean(&[10f64.to_radians(), 350f64.to_radians()], &[1.0, 1.0]).unwrap();
        assert!(close(m, 0.0));
        assert!(circular_mean(&[0.0, PI], &[1.0, 1.0]).is_none());
    }

    #[test]
    fn actions_round_trip() {
        for a in Action::ALL {
            assert_eq!(a.as_str().parse::<Action>().unwrap(), a);
            assert_eq!(Action::from_index(a.index()), Some(a));
        }
        assert!("jump".parse::<Action>().is_err());
    }

    proptest! {
        #[test]
        fn cell_center_maps_back_to_its_cell(col in -10_000i64..10_000, row in -10_000i64..10_000,
                                             ox in -500.0f64..500.0, oy in -500.0f64..500.0,
                                             res in 0.05f64..5.0) {
            let g = GridFrame::new(ox, oy, res);
            let c = Cell { col, row };
            let (x, y) = g.cell_center(c);
            prop_assert_eq!(g.world_to_cell(x, y), c);
        }

        #[test]
        fn world_point_lies_within_half_a_cell_of_its_centre(x in -1000.0f64..1000.0, y in -1000.0f64..1000.0,
                                                            ox in -50.0f64..50.0, oy in -50.0f64..50.0,
                                                            res in 0.05f64..5.0) {
            let g = GridFrame::new(ox, oy, res);
            let (cx, cy) = g.cell_center(g.world_to_cell(x, y));
            prop_assert!((x - cx).abs() <= res / 2.0 + 1e-9);
            prop_assert!((y - cy).abs() <= res / 2.0 + 1e-9);
        }

        #[test]
        fn compose_inverts_relative(x1 in -100.0f64..100.0, y1 in -100.0f64..100.0, t1 in -4.0f64..4.0,
                                    x2 in -100.0f64..100.0, y2 in -100.0f64..100.0, t2 in -4.0f64..4.0) {
            let p1 = Pose::new(x1, y1, 0.0, t1);
            let p2 = Pose::new(x2, y2, 1.0, t2);
            let back = compose(&p1, &relative(&p2, &p1));
            prop_assert!((back.x - p2.x).abs() < 1e-9 && (back.y - p2.y).abs() < 1e-9);
            prop_assert!(angle_diff(back.yaw, p2.yaw).abs() < 1e-9);
            // The egocentric offset preserves length.
            let r = relative(&p2, &p1);
            prop_assert!((r.dx.hypot(r.dy) - p1.planar_distance(&p2)).abs() < 1e-9);
        }

        #[test]
        fn heading_round_trip(k in 0u32..8) {
            prop_assert_eq!(yaw_to_heading(heading_to_yaw(k, 8), 8), k);
            prop_assert_eq!(yaw_to_heading(heading_to_yaw(k % 4, 4) + 0.3, 4), k % 4);
        }
    }
}
