//! Training-step timing of IG-Net at the comparison configuration (`vloc bench ignet`): batch
//! preparation, forward (model + losses), backward and optimizer step, each timed separately on
//! synthetic data of the real shapes (default: 1280-d embeddings and the training default model).

use crate::ignet::losses::losses;
use crate::ignet::model::{seeded_init, IgNet, IgNetConfig};
use crate::ignet::train::{synthetic_data, Adam, Sampler, TrainConfig};
use crate::ignet::IgNetError;
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct StepTimes {
    pub batch_size: usize,
    pub steps: usize,
    /// Median milliseconds per step of each phase.
    pub batch_ms: f64,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
    pub total_ms: f64,
    /// Process CPU time (all threads) per step: stable on a shared machine where wall time is not.
    pub cpu_ms_per_step: f64,
    /// candle's matmul thread count during the run.
    pub threads: usize,
    pub parameters: usize,
}

use crate::util::median;

/// Time `steps` training steps (after `warmup` untimed ones) at `batch_size`.
pub fn bench_step(model_cfg: &IgNetConfig, batch_size: usize, steps: usize, warmup: usize) -> Result<StepTimes, IgNetError> {
    crate::ignet::ops::keep_freed_memory();
    let embed_dim = model_cfg.embed_dim;
    let dev = Device::Cpu;
    let data = synthetic_data(embed_dim, 200, 40, 7);
    let cfg = TrainConfig { batch_size, ..TrainConfig::paper() };
    let varmap = VarMap::new();
    let model = IgNet::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), model_cfg)?;
    seeded_init(&varmap, cfg.seed, &dev)?;
    let parameters = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    let mut opt = Adam::new(varmap.all_vars(), cfg.lr)?;
    let mut sampler = Sampler::new(&data, &cfg, &dev)?;
    let (mut tb, mut tf, mut tbw, mut to) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut cpu0 = 0.0;
    for i in 0..warmup + steps {
        if i == warmup {
            cpu0 = crate::util::process_cpu_ms();
        }
        let t0 = Instant::now();
        let (cur, goal, t) = sampler.batch(batch_size)?;
        let t1 = Instant::now();
        let out = model.forward(&cur, &goal)?;
        let l = losses(&out, &t, cfg.ablation)?;
        let t2 = Instant::now();
        let grads = l.total.backward()?;
        let t3 = Instant::now();
        opt.step(&grads)?;
        let t4 = Instant::now();
        if i >= warmup {
            tb.push((t1 - t0).as_secs_f64() * 1e3);
            tf.push((t2 - t1).as_secs_f64() * 1e3);
            tbw.push((t3 - t2).as_secs_f64() * 1e3);
            to.push((t4 - t3).as_secs_f64() * 1e3);
        }
    }
    let cpu_ms_per_step = (crate::util::process_cpu_ms() - cpu0) / steps.max(1) as f64;
    let (batch_ms, forward_ms, backward_ms, optimizer_ms) = (median(&mut tb), median(&mut tf), median(&mut tbw), median(&mut to));
    Ok(StepTimes {
        batch_size,
        steps,
        batch_ms,
        forward_ms,
        backward_ms,
        optimizer_ms,
        total_ms: batch_ms + forward_ms + backward_ms + optimizer_ms,
        cpu_ms_per_step,
        threads: candle_core::utils::get_num_threads(),
        parameters,
    })
}

/// The hand-written training step (`ignet::train::FusedStep`, what `vloc train ignet` runs) on
/// the same synthetic data and model.
#[derive(Debug, Clone, Serialize)]
pub struct FusedTimes {
    pub steps: usize,
    pub batch_ms: f64,
    /// Forward, losses and backward.
    pub forward_backward_ms: f64,
    pub optimizer_ms: f64,
    pub total_ms: f64,
    pub cpu_ms_per_step: f64,
}

pub fn bench_fused_step(model_cfg: &IgNetConfig, batch_size: usize, steps: usize, warmup: usize) -> Result<FusedTimes, IgNetError> {
    crate::ignet::ops::keep_freed_memory();
    let dev = Device::Cpu;
    let data = synthetic_data(model_cfg.embed_dim, 200, 40, 7);
    let cfg = TrainConfig { batch_size, ..TrainConfig::paper() };
    let varmap = VarMap::new();
    let model = IgNet::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), model_cfg)?;
    seeded_init(&varmap, cfg.seed, &dev)?;
    let opt = Adam::new(varmap.all_vars(), cfg.lr)?;
    let mut step = crate::ignet::train::FusedStep::new(&varmap, &model.config, cfg.ablation, &opt)?;
    let mut sampler = Sampler::new(&data, &cfg, &dev)?;
    let (mut tb, mut tf, mut to) = (Vec::new(), Vec::new(), Vec::new());
    let mut cpu0 = 0.0;
    for i in 0..warmup + steps {
        if i == warmup {
            cpu0 = crate::util::process_cpu_ms();
        }
        let t0 = Instant::now();
        let batch = sampler.batch_raw(batch_size);
        let t1 = Instant::now();
        step.forward_backward(&batch)?;
        let t2 = Instant::now();
        step.adam();
        let t3 = Instant::now();
        if i >= warmup {
            tb.push((t1 - t0).as_secs_f64() * 1e3);
            tf.push((t2 - t1).as_secs_f64() * 1e3);
            to.push((t3 - t2).as_secs_f64() * 1e3);
        }
    }
    let cpu_ms_per_step = (crate::util::process_cpu_ms() - cpu0) / steps.max(1) as f64;
    let (batch_ms, forward_backward_ms, optimizer_ms) = (median(&mut tb), median(&mut tf), median(&mut to));
    Ok(FusedTimes { steps, batch_ms, forward_backward_ms, optimizer_ms, total_ms: batch_ms + forward_backward_ms + optimizer_ms, cpu_ms_per_step })
}

/// One linear layer's product at IG-Net's shapes, candle's `x W^T` vs `ignet::model::Linear`'s
/// `(W x^T)^T`: CPU ms (this thread) per call, forward and forward + backward, and the largest
/// output difference (0: the same products).
#[derive(Debug, Clone, Serialize)]
pub struct LinearTimes {
    pub rows: usize,
    pub input: usize,
    pub output: usize,
    pub candle_forward_ms: f64,
    pub ours_forward_ms: f64,
    pub candle_fwd_bwd_ms: f64,
    pub ours_fwd_bwd_ms: f64,
    pub max_abs_diff: f32,
}

fn per_call(n: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<f64> {
    for _ in 0..3 {
        f()?;
    }
    let t = crate::util::thread_cpu_ms();
    for _ in 0..n {
        f()?;
    }
    Ok((crate::util::thread_cpu_ms() - t) / n as f64)
}

pub fn bench_linear(iters: usize) -> Result<Vec<LinearTimes>, IgNetError> {
    use candle_core::{Tensor, Var};
    let d = Device::Cpu;
    let mut out = Vec::new();
    for (m, k, n) in [(48usize, 256usize, 768usize), (48, 256, 1024), (48, 1024, 256), (32, 1280, 256)] {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (m, k), &d)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (n, k), &d)?)?;
        let a = x.matmul(&w.t()?)?;
        let c = w.matmul(&x.t()?)?.t()?;
        out.push(LinearTimes {
            rows: m,
            input: k,
            output: n,
            candle_forward_ms: per_call(iters, || x.matmul(&w.t()?).map(|_| ()))?,
            ours_forward_ms: per_call(iters, || w.matmul(&x.t()?)?.t()?.contiguous().map(|_| ()))?,
            candle_fwd_bwd_ms: per_call(iters, || x.matmul(&w.t()?)?.sum_all()?.backward().map(|_| ()))?,
            ours_fwd_bwd_ms: per_call(iters, || w.matmul(&x.t()?)?.t()?.sum_all()?.backward().map(|_| ()))?,
            max_abs_diff: (&a - &c)?.abs()?.max_all()?.to_scalar::<f32>()?,
        });
    }
    Ok(out)
}
