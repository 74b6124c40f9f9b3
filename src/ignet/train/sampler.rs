//! The training batches: position samples and navigation steps (sec. 4.2), seeded.

use super::{action_index, TrainConfig, TrainData};
use crate::ignet::losses::Targets;
use crate::ignet::targets::{global_steps, local_steps, nav_distance, path_targets, Normalizer, N_PATH};
use crate::geometry::relative;
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One batch as flat row-major vectors: embeddings (b x dim) and the targets of
/// [`crate::ignet::losses::Targets`] in the same layout.
#[derive(Clone)]
pub(crate) struct RawBatch {
    pub b: usize,
    pub cur: Vec<f32>,
    pub goal: Vec<f32>,
    pub relative: Vec<f32>,
    pub absolute: Vec<f32>,
    pub distance: Vec<f32>,
    pub local_path: Vec<f32>,
    pub global_path: Vec<f32>,
    pub action: Vec<u32>,
    pub nav_mask: Vec<f32>,
}

pub(crate) struct Sampler<'a> {
    data: &'a TrainData,
    pub(crate) norm: Normalizer,
    cfg: &'a TrainConfig,
    dev: Device,
    /// Cumulative navigation step counts, for uniform sampling over steps.
    cum_steps: Vec<usize>,
    rng: ChaCha8Rng,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl<'a> Sampler<'a> {
    pub(crate) fn new(data: &'a TrainData, cfg: &'a TrainConfig, dev: &Device) -> candle_core::Result<Self> {
        let mut cum = Vec::with_capacity(data.trajectories.len());
        let mut acc = 0;
        for t in &data.trajectories {
            acc += t.actions.len();
            cum.push(acc);
        }
        Ok(Self {
            data,
            norm: Normalizer::fit(&data.all_poses()),
            cfg,
            dev: dev.clone(),
            cum_steps: cum,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x9e37_79b9),
        })
    }

    /// Where the sampler's random stream stands (a resumed run continues from it).
    pub(crate) fn stream_pos(&self) -> u128 {
        self.rng.get_word_pos()
    }

    pub(crate) fn set_stream_pos(&mut self, pos: u128) {
        self.rng.set_word_pos(pos);
    }

    fn noisy(&mut self, mut v: [f64; 5]) -> [f64; 5] {
        if self.cfg.pos_noise > 0.0 {
            for x in v.iter_mut().take(3) {
                *x += self.cfg.pos_noise * gauss(&mut self.rng);
            }
        }
        v
    }

    /// Draw one batch as flat vectors (what the hand-written step reads; [`Sampler::batch`]
    /// makes tensors of the same draw).
    pub(crate) fn batch_raw(&mut self, b: usize) -> RawBatch {
        let d = self.data.dim;
        let (mut cur, mut goal) = (Vec::with_capacity(b * d), Vec::with_capacity(b * d));
        let (mut rel, mut abs, mut dist, mut lp, mut gp, mut act, mut mask) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let row = |r: usize| &self.data.embeddings[r * d..(r + 1) * d];
        for _ in 0..b {
            if self.rng.random::<f64>() < self.cfg.p_pos {
                let n = self.data.positions.len();
                let (i, j) = (self.rng.random_range(0..n), self.rng.random_range(0..n));
                let (r1, p1) = self.data.positions[i];
                let (r2, p2) = self.data.positions[j];
                cur.extend_from_slice(row(r1));
                goal.extend_from_slice(row(r2));
                let r = self.noisy(self.norm.relative(&relative(&p2, &p1)));
                let a = self.noisy(self.norm.absolute(&p1));
                rel.extend(r);
                abs.extend(a);
                dist.push(0.0);
                lp.extend([0.0; N_PATH * 5]);
                gp.extend([0.0; N_PATH * 5]);
                act.push(0u32);
                mask.push(0f32);
            } else {
                let k = self.rng.random_range(0..*self.cum_steps.last().expect("validated: trajectories"));
                let ti = self.cum_steps.partition_point(|&c| c <= k);
                let tr = &self.data.trajectories[ti];
                let t = k - if ti == 0 { 0 } else { self.cum_steps[ti - 1] };
                // Paper's indexing: steps 0..=T carry actions, o_{T+1} is the goal image.
                let big_t = tr.actions.len() - 1;
                let g = tr.poses.len() - 1;
                cur.extend_from_slice(row(tr.emb[t]));
                goal.extend_from_slice(row(tr.emb[g]));
                let r = self.noisy(self.norm.relative(&relative(&tr.poses[g], &tr.poses[t])));
                let a = self.noisy(self.norm.absolute(&tr.poses[t]));
                rel.extend(r);
                abs.extend(a);
                dist.push(self.norm.distance(nav_distance(&tr.poses, t, g, self.cfg.nav_distance)));
                for (steps, out) in [(local_steps(t, big_t), &mut lp), (global_steps(t, big_t), &mut gp)] {
                    for p in &path_targets(&tr.poses, t, steps) {
                        let v = self.noisy(self.norm.relative(p));
                        out.extend(v);
                    }
                }
                act.push(action_index(tr.actions[t]).expect("validated action set"));
                mask.push(1f32);
            }
        }
        let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
        RawBatch { b, cur, goal, relative: f(rel), absolute: f(abs), distance: f(dist), local_path: f(lp), global_path: f(gp), action: act, nav_mask: mask }
    }

    /// Build one batch: (current rows, goal rows, targets).
    pub(crate) fn batch(&mut self, b: usize) -> candle_core::Result<(Tensor, Tensor, Targets)> {
        let dev = self.dev.clone();
        self.batch_raw(b).tensors(&dev)
    }
}

impl RawBatch {
    /// The batch as the autograd path's tensors: (current rows, goal rows, targets).
    pub(crate) fn tensors(self, dev: &Device) -> candle_core::Result<(Tensor, Tensor, Targets)> {
        let r = self;
        let (b, d) = (r.b, r.cur.len() / r.b.max(1));
        let targets = Targets {
            relative: Tensor::from_vec(r.relative, (b, 5), dev)?,
            absolute: Tensor::from_vec(r.absolute, (b, 5), dev)?,
            distance: Tensor::from_vec(r.distance, b, dev)?,
            local_path: Tensor::from_vec(r.local_path, (b, N_PATH, 5), dev)?,
            global_path: Tensor::from_vec(r.global_path, (b, N_PATH, 5), dev)?,
            action: Tensor::from_vec(r.action, b, dev)?,
            nav_mask: Tensor::from_vec(r.nav_mask, b, dev)?,
        };
        Ok((Tensor::from_vec(r.cur, (b, d), dev)?, Tensor::from_vec(r.goal, (b, d), dev)?, targets))
    }
}
