//! `CachedGridEnv`: `env::GridEnv`'s semantics (the export's grid-state images and transition
//! table) with a bounded cache of decoded images. A comparison run revisits states constantly
//! (a random walk of 5000 steps, the same episodes for every agent) and decoding a 224x224 JPEG
//! costs about a millisecond, which made the Rosano random walker alone take minutes.

use crate::dataset::export::ExportDir;
use crate::env::{Env, EnvError, Step};
use crate::geometry::{Action, Pose};
use image::RgbImage;
use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::Arc;

pub struct CachedGridEnv {
    export: ExportDir,
    images: Vec<String>,
    cache: HashMap<usize, Arc<RgbImage>>,
    /// Insertion order for FIFO eviction (cheap, and revisits are mostly recent).
    order: VecDeque<usize>,
    capacity: usize,
    state: usize,
    obs: Arc<RgbImage>,
    pub hits: u64,
    pub misses: u64,
}

impl CachedGridEnv {
    /// Open an export with grid images, caching up to `capacity` decoded images.
    pub fn open(dir: &Path, capacity: usize) -> Result<Self, EnvError> {
        let export = ExportDir::open(dir)?;
        let images = export.grid_images()?;
        let mut env = CachedGridEnv {
            export,
            images,
            cache: HashMap::new(),
            order: VecDeque::new(),
            capacity: capacity.max(1),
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

    /// The current grid state id.
    pub fn state(&self) -> usize {
        self.state
    }

    fn load(&mut self, s: usize) -> Result<(), EnvError> {
        if let Some(img) = self.cache.get(&s) {
            self.hits += 1;
            self.obs = img.clone();
            self.state = s;
            return Ok(());
        }
        let p = self.export.root.join("grid").join(&self.images[s]);
        let img = image::open(&p)
            .map_err(|e| EnvError::Dataset { path: p.display().to_string(), message: format!("cannot decode: {e}") })?
            .to_rgb8();
        self.misses += 1;
        let img = Arc::new(img);
        if self.cache.len() >= self.capacity {
            if let Some(old) = self.order.pop_front() {
                self.cache.remove(&old);
            }
        }
        self.cache.insert(s, img.clone());
        self.order.push_back(s);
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

impl Env for CachedGridEnv {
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
