//! `GridEnv`: the pre-rendered environment over an export directory: grid-state images and the
//! engine-grounded transitions table. No Python needed.

use super::{Env, EnvError, Step};
use crate::dataset::export::ExportDir;
use crate::geometry::{Action, Pose};
use image::RgbImage;
use std::path::Path;

pub struct GridEnv {
    export: ExportDir,
    images: Vec<String>,
    state: usize,
    obs: RgbImage,
}

impl GridEnv {
    /// Open an export that has grid-state images (not `--no-grid-images`).
    pub fn open(dir: &Path) -> Result<Self, EnvError> {
        let export = ExportDir::open(dir)?;
        let images = export.grid_images()?;
        let mut env = Self { export, images, state: 0, obs: RgbImage::new(1, 1) };
        env.load(0)?;
        Ok(env)
    }

    pub fn export(&self) -> &ExportDir {
        &self.export
    }

    /// The current grid state id.
    pub fn state(&self) -> usize {
        self.state
    }

    fn load(&mut self, s: usize) -> Result<(), EnvError> {
        let p = self.export.root.join("grid").join(&self.images[s]);
        self.obs = image::open(&p)
            .map_err(|e| EnvError::Dataset { path: p.display().to_string(), message: format!("cannot decode: {e}") })?
            .to_rgb8();
        self.state = s;
        Ok(())
    }

    fn here(&self, blocked: bool) -> Step {
        Step { observation: self.obs.clone(), pose: self.true_pose(), blocked }
    }

    /// Reset to a state by id.
    pub fn reset_state(&mut self, s: usize) -> Result<Step, EnvError> {
        if s >= self.export.states.len() {
            return Err(EnvError::BadInput(format!("state {s}: expected 0..{}", self.export.states.len() - 1)));
        }
        self.load(s)?;
        Ok(self.here(false))
    }
}

impl Env for GridEnv {
    /// Snap to the state whose cell contains the pose and whose heading is nearest its yaw.
    fn reset(&mut self, pose: Pose) -> Result<Step, EnvError> {
        let s = self.export.state_of_pose(&pose).ok_or_else(|| {
            EnvError::BadInput(format!("reset: pose {pose} is not in an exported cell of {}", self.export.root.display()))
        })?;
        self.reset_state(s)
    }

    fn step(&mut self, action: Action) -> Result<Step, EnvError> {
        match self.export.next(self.state, action) {
            Some(t) => {
                self.load(t)?;
                Ok(self.here(false))
            }
            None => Ok(self.here(true)),
        }
    }

    fn observation(&self) -> &RgbImage {
        &self.obs
    }

    fn true_pose(&self) -> Pose {
        self.export.states[self.state].pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_follow_the_table_and_block_on_minus_one() {
        let d = tempfile::tempdir().unwrap();
        crate::dataset::export::tests::write_tiny(d.path());
        let mut env = GridEnv::open(d.path()).unwrap();
        let s = env.reset(Pose::from_degrees(0.4, 0.6, 0.0, 3.0)).unwrap();
        assert_eq!(env.state(), 0);
        assert_eq!(s.observation.get_pixel(0, 0).0, [0, 0, 0]);
        assert!(env.step(Action::Backward).unwrap().blocked);
        let s = env.step(Action::Forward).unwrap();
        assert!(!s.blocked && env.state() == 4 && (s.pose.x - 1.5).abs() < 1e-12);
        assert_eq!(env.observation().get_pixel(1, 1).0, [120, 0, 0]);
        assert!(env.step(Action::Forward).unwrap().blocked);
        assert_eq!(env.step(Action::TurnLeft).unwrap().pose.yaw_deg().round(), 90.0);
        assert!(env.reset(Pose::from_degrees(5.0, 0.5, 0.0, 0.0)).is_err());
    }
}
