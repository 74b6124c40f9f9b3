//! `GridEnv`: the pre-rendered environment over an export directory: grid-state images and the
//! engine-grounded transitions table. No Python needed.
//!
//! Decoded images are kept in a bounded cache: a comparison run revisits states constantly (a
//! random walk of 5000 steps, the same episodes for every agent) and decoding a 224x224 JPEG
//! costs about a millisecond, which made the Rosano random walker alone take minutes. The
//! environments of a run's workers (`GridEnv::worker`) share the export and the cache.

use super::{Env, EnvError, Step};
use crate::dataset::export::ExportDir;
use crate::geometry::{Action, Pose};
use image::RgbImage;
use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Decoded images kept by `GridEnv::open` (about 150 KB each at 224x224).
pub const DEFAULT_CACHE: usize = 2048;

/// The decoded images, by state id.
struct Cache {
    images: HashMap<usize, Arc<RgbImage>>,
    /// Insertion order for FIFO eviction (cheap, and revisits are mostly recent).
    order: VecDeque<usize>,
    capacity: usize,
}

pub struct GridEnv {
    export: Arc<ExportDir>,
    images: Arc<Vec<String>>,
    cache: Arc<Mutex<Cache>>,
    state: usize,
    obs: Arc<RgbImage>,
    pub hits: u64,
    pub misses: u64,
}

impl GridEnv {
    /// Open an export that has grid-state images (not `--no-grid-images`), caching up to
    /// `DEFAULT_CACHE` decoded images.
    pub fn open(dir: &Path) -> Result<Self, EnvError> {
        Self::with_cache(dir, DEFAULT_CACHE)
    }

    /// Open an export with grid images, caching up to `capacity` decoded images.
    pub fn with_cache(dir: &Path, capacity: usize) -> Result<Self, EnvError> {
        let export = ExportDir::open(dir)?;
        let images = export.grid_images()?;
        let mut env = GridEnv {
            export: Arc::new(export),
            images: Arc::new(images),
            cache: Arc::new(Mutex::new(Cache { images: HashMap::new(), order: VecDeque::new(), capacity: capacity.max(1) })),
            state: 0,
            obs: Arc::new(RgbImage::new(1, 1)),
            hits: 0,
            misses: 0,
        };
        env.load(0)?;
        Ok(env)
    }

    pub fn export(&self) -> &ExportDir {
        &self.export
    }

    /// Another environment over the same export, sharing this one's decoded images (a run's
    /// workers: each steps its own state, an image decoded by one is there for all).
    pub fn worker(&self) -> GridEnv {
        GridEnv { export: self.export.clone(), images: self.images.clone(), cache: self.cache.clone(), state: self.state, obs: self.obs.clone(), hits: 0, misses: 0 }
    }

    /// The current grid state id.
    pub fn state(&self) -> usize {
        self.state
    }

    fn load(&mut self, s: usize) -> Result<(), EnvError> {
        let cached = self.cache.lock().expect("image cache").images.get(&s).cloned();
        if let Some(img) = cached {
            self.hits += 1;
            self.obs = img;
            self.state = s;
            return Ok(());
        }
        // Decoded outside the lock (two workers may both decode an image: the same pixels).
        let p = self.export.root.join("grid").join(&self.images[s]);
        let img = crate::imageio::read_image_file(&p)
            .map_err(|e| EnvError::Dataset { path: p.display().to_string(), message: format!("cannot decode: {e}") })?;
        self.misses += 1;
        let img = Arc::new(img);
        let mut c = self.cache.lock().expect("image cache");
        if !c.images.contains_key(&s) {
            if c.images.len() >= c.capacity {
                if let Some(old) = c.order.pop_front() {
                    c.images.remove(&old);
                }
            }
            c.images.insert(s, img.clone());
            c.order.push_back(s);
        }
        drop(c);
        self.obs = img;
        self.state = s;
        Ok(())
    }

    fn here(&self, blocked: bool) -> Step {
        Step { observation: (*self.obs).clone(), pose: self.true_pose(), blocked }
    }

    /// Reset to a state by id.
    pub fn reset_state(&mut self, s: usize) -> Result<Step, EnvError> {
        if s >= self.export.states.len() {
            return Err(EnvError::BadInput(format!("state {s}: expected 0..{}", self.export.states.len() - 1)));
        }
        self.load(s)?;
        Ok(self.here(false))
    }

    /// Step without copying the observation out (read it with `observation()`): the pose and
    /// whether the action was blocked.
    pub fn step_state(&mut self, action: Action) -> Result<(Pose, bool), EnvError> {
        match self.export.next(self.state, action) {
            Some(t) => {
                self.load(t)?;
                Ok((self.true_pose(), false))
            }
            None => Ok((self.true_pose(), true)),
        }
    }
}

impl Env for GridEnv {
    fn reset(&mut self, pose: Pose) -> Result<Step, EnvError> {
        let s = self.export.state_of_pose(&pose).ok_or_else(|| {
            EnvError::BadInput(format!("reset: pose {pose} is not in an exported cell of {}", self.export.root.display()))
        })?;
        self.reset_state(s)
    }

    fn step(&mut self, action: Action) -> Result<Step, EnvError> {
        let (_, blocked) = self.step_state(action)?;
        Ok(self.here(blocked))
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

    #[test]
    fn workers_step_their_own_states_over_one_cache() {
        let d = tempfile::tempdir().unwrap();
        crate::dataset::export::tests::write_tiny(d.path());
        let mut a = GridEnv::open(d.path()).unwrap();
        let mut b = a.worker();
        a.reset_state(0).unwrap();
        b.reset_state(4).unwrap();
        assert_eq!((a.state(), b.state()), (0, 4));
        assert_eq!(b.observation().get_pixel(1, 1).0, [120, 0, 0]);
        assert_eq!(a.observation().get_pixel(0, 0).0, [0, 0, 0]);
        // State 4 was decoded by `b`: `a` finds it in the shared cache.
        a.step_state(Action::Forward).unwrap();
        assert_eq!((a.state(), a.hits, a.misses), (4, 2, 1), "one miss: the image of state 0 at open");
    }
}
