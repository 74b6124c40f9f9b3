//! The extractor speed benchmark (`vloc bench features`): candle forward passes at 224x224 per model
//! and batch size, next to onnxruntime on the same machine in the same run (the venv's python runs
//! `tests/reference/onnx_models.py serve`, the same graphs the agreement checks use, one session
//! per model whose blocks of passes alternate with vloc's).
//!
//! VGG16 and the ViT run on random weights (speed does not depend on the values); Lite0 on its
//! real weights when present. Timing: one warm-up pass, then the median of `iters` passes.

use crate::features::{efficientnet_lite0, mae, open_weights, vgg16, FeatureError};
use candle_core::{DType, Device, Module, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Hands out random tensors of whatever shape a model asks for: N(0, 1/fan_in) for weights,
/// ones for BatchNorm variances (so the folded scale stays finite), small noise for 1-d params.
struct RandomWeights;

impl candle_nn::var_builder::SimpleBackend for RandomWeights {
    fn get(&self, s: Shape, name: &str, _h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let dims = s.dims();
        let t = if name.ends_with("running_var") {
            Tensor::ones(dims, DType::F32, dev)?
        } else if dims.len() >= 2 {
            let fan_in: usize = dims[1..].iter().product();
            Tensor::randn(0f32, (1.0 / fan_in as f64).sqrt() as f32, dims, dev)?
        } else {
            Tensor::randn(0f32, 0.1, dims, dev)?
        };
        t.to_dtype(dtype)
    }
    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("random weights: no shape for {name}")
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        // Makes the loaders pick their first layout (torchvision for VGG16, `vit.` for the MAE).
        true
    }
}

pub fn random_weights() -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(RandomWeights), DType::F32, Device::Cpu)
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub model: String,
    pub batch: usize,
    pub weights: String,
    pub ms_per_image: f64,
    /// Process CPU time (all threads) per image over the timed passes: on shared cores the wall
    /// time includes waiting for other jobs, the CPU time does not.
    pub cpu_ms_per_image: f64,
    pub images_per_s: f64,
    pub gflop_per_s: f64,
    pub reference: String,
    pub ref_ms_per_image: Option<f64>,
    pub ref_gflop_per_s: Option<f64>,
    /// vloc images/s divided by the reference's (> 1: vloc is faster).
    pub speed_ratio: Option<f64>,
    /// vloc GFLOP/s over the fp32 FMA peak measured in the same run (`fp32_peak_gflops`).
    pub peak_fraction: Option<f64>,
    /// Per-layer spans of one extra pass (only with `profile`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub profile: Vec<crate::features::profile::Entry>,
}

pub struct BenchConfig {
    pub models: Vec<String>,
    pub batches: Vec<usize>,
    pub iters: usize,
    /// The venv python for onnxruntime; None skips the reference.
    pub python: Option<PathBuf>,
    /// Directory of `onnx_models.py`.
    pub reference_dir: PathBuf,
    /// One extra profiled pass per model and batch, its per-layer table printed to stderr
    /// (default: env `VLOC_PROFILE` set).
    pub profile: bool,
    /// Measure the fp32 FMA peak of the pool's threads first (for `peak_fraction`).
    pub peak: bool,
    /// Rounds of adjacent (vloc, onnxruntime) blocks per model and batch size (default: env `VLOC_BENCH_REPEAT`, else 1).
    pub repeats: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let local = Path::new(".venv/bin/python");
        let python = if local.is_file() { Some(local.to_path_buf()) } else { Some(root.join(".venv/bin/python")) }
            .filter(|p| p.is_file());
        let rd = Path::new("tests/reference");
        Self {
            models: crate::features::MODEL_NAMES.iter().map(|s| s.to_string()).collect(),
            batches: vec![1, 8],
            iters: 3,
            python,
            reference_dir: if rd.join("onnx_models.py").is_file() { rd.to_path_buf() } else { root.join("tests/reference") },
            profile: std::env::var_os("VLOC_PROFILE").is_some_and(|v| !v.is_empty() && v != "0"),
            peak: true,
            repeats: std::env::var("VLOC_BENCH_REPEAT").ok().and_then(|v| v.parse().ok()).unwrap_or(1),
        }
    }
}

/// Multiply-accumulates per 224x224 image.
pub fn macs(model: &str) -> Result<u64, FeatureError> {
    Ok(match model {
        "efficientnet-lite0" => efficientnet_lite0::Config::lite0().macs(224),
        "vgg16" => vgg16::Config::vgg16().macs(224),
        "mae-vit-b16" => mae::Config::vit_base_patch16_224().macs(),
        other => return Err(FeatureError::UnknownModel(other.to_string())),
    })
}

/// A benchmark model, its weights label ("real"/"random") and the real weights' path if used.
type Built = (Box<dyn Module>, String, Option<PathBuf>);

fn build(model: &str) -> Result<Built, FeatureError> {
    Ok(match model {
        "efficientnet-lite0" => {
            let path = crate::features::default_weights_path(model)?;
            let (vb, label) = if path.is_file() {
                (open_weights(&path, &Device::Cpu)?.0, "real".to_string())
            } else {
                (random_weights(), "random".to_string())
            };
            let m = efficientnet_lite0::EfficientNetLite::new(vb, efficientnet_lite0::Config::lite0())?;
            (Box::new(m), label, Some(path).filter(|p| p.is_file()))
        }
        "vgg16" => (Box::new(vgg16::Vgg16::new(random_weights(), vgg16::Config::vgg16(), vgg16::Output::Fc7)?), "random".into(), None),
        "mae-vit-b16" => (
            Box::new(mae::MaeEncoder::new(random_weights(), mae::Config::vit_base_patch16_224(), mae::Pool::Cls)?),
            "random".into(),
            None,
        ),
        other => return Err(FeatureError::UnknownModel(other.to_string())),
    })
}

/// onnxruntime in one python process kept for the model's whole benchmark
/// (`onnx_models.py serve`): its passes run in blocks right beside vloc's, so both sides of a
/// pair see the same host (the shared cores here swing by up to 2x within minutes).
struct RefWorker {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::io::BufReader<std::process::ChildStdout>,
}

#[derive(serde::Deserialize)]
struct RefReply {
    #[serde(default)]
    times: Vec<f64>,
    #[serde(default)]
    error: Option<String>,
}

impl RefWorker {
    fn spawn(cfg: &BenchConfig, model: &str, weights: Option<&Path>) -> Result<Self, String> {
        use std::process::Stdio;
        let py = cfg.python.as_ref().ok_or("no .venv (run ./setup.sh)")?;
        let mut cmd = std::process::Command::new(py);
        cmd.arg(cfg.reference_dir.join("onnx_models.py"))
            .args(["serve", "--model", model])
            .args(["--threads", &rayon::current_num_threads().to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(w) = weights {
            cmd.arg("--weights").arg(w);
        }
        let mut child = cmd.spawn().map_err(|e| format!("cannot run {}: {e}", py.display()))?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = std::io::BufReader::new(child.stdout.take().expect("piped stdout"));
        let mut w = RefWorker { child, stdin, stdout };
        // The first line says the InferenceSession is built (or the process died saying why).
        w.line()?;
        Ok(w)
    }

    fn line(&mut self) -> Result<String, String> {
        use std::io::{BufRead, Read};
        let mut l = String::new();
        let n = self.stdout.read_line(&mut l).map_err(|e| format!("onnx_models.py serve: {e}"))?;
        if n == 0 {
            let mut err = String::new();
            if let Some(e) = self.child.stderr.as_mut() {
                let _ = e.read_to_string(&mut err);
            }
            let _ = self.child.wait();
            let last: Vec<&str> = err.trim().lines().rev().take(3).collect();
            return Err(format!("onnx_models.py serve ended: {}", last.into_iter().rev().collect::<Vec<_>>().join(" / ")));
        }
        Ok(l)
    }

    /// Seconds per pass of `iters` timed passes at batch `b`.
    fn times(&mut self, b: usize, iters: usize) -> Result<Vec<f64>, String> {
        use std::io::Write;
        writeln!(self.stdin, "{b} {iters}").and_then(|_| self.stdin.flush()).map_err(|e| format!("onnx_models.py serve: {e}"))?;
        let l = self.line()?;
        let r: RefReply = serde_json::from_str(&l).map_err(|e| format!("bad line '{}': {e}", l.trim()))?;
        match r.error {
            Some(e) => Err(e),
            None if r.times.len() == iters => Ok(r.times),
            None => Err(format!("asked for {iters} passes, got {}", r.times.len())),
        }
    }
}

impl Drop for RefWorker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The fp32 FMA throughput of the rayon pool: every thread runs 12 independent chains of 16-lane
/// (AVX-512) fused multiply-adds; the best of 5 short runs. On shared cores this is what the
/// machine gives *now*, the honest denominator for "% of peak".
pub fn fp32_peak_gflops() -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if !is_x86_feature_detected!("avx512f") {
            return f64::NAN;
        }
        const ITERS: u64 = 4_000_000;
        let mut best = 0f64;
        for _ in 0..5 {
            let t0 = Instant::now();
            let sinks = rayon::broadcast(|_| {
                // SAFETY: avx512f was detected above.
                unsafe { fma_chains(ITERS) }
            });
            let dt = t0.elapsed().as_secs_f64();
            std::hint::black_box(sinks.iter().sum::<f32>());
            let flop = (sinks.len() as u64 * ITERS * 12 * 16 * 2) as f64;
            best = best.max(flop / dt / 1e9);
        }
        best
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        f64::NAN
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let a = _mm512_set1_ps(0.999_999);
    let b = _mm512_set1_ps(1e-7);
    let mut acc = [_mm512_set1_ps(1.0); 12];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm512_setzero_ps();
    for v in acc {
        s = _mm512_add_ps(s, v);
    }
    _mm512_reduce_add_ps(s)
}

/// Print one profiled pass: per layer (ms/img, share), then per kind.
fn print_profile(model: &str, batch: usize, entries: &[crate::features::profile::Entry]) {
    let total: f64 = entries.iter().map(|e| e.seconds).sum();
    // Batches split into one group of images per pool thread run their spans concurrently, so
    // the sum is thread time there (it can exceed the wall time per image).
    eprintln!("profile {model} batch {batch}: {:.1} ms/img in spans (summed over threads where groups of images run concurrently)", 1e3 * total / batch as f64);
    for e in entries {
        eprintln!("  {:<14} {:<34} {:>8.2} ms/img {:>5.1} %", e.kind, e.layer, 1e3 * e.seconds / batch as f64, 100.0 * e.seconds / total);
    }
    let kinds: Vec<String> = crate::features::profile::by_kind(entries)
        .into_iter()
        .map(|(k, s)| format!("{k} {:.1} ms ({:.0} %)", 1e3 * s / batch as f64, 100.0 * s / total))
        .collect();
    eprintln!("  by kind: {}", kinds.join(", "));
}

/// Run the benchmark; one row per model and batch size.
pub fn run(cfg: &BenchConfig) -> Result<Vec<BenchRow>, FeatureError> {
    let peak_before = if cfg.peak { Some(fp32_peak_gflops()).filter(|p| p.is_finite()) } else { None };
    let reps = cfg.repeats.max(1);
    let pb = crate::util::progress((cfg.models.len() * reps * (cfg.batches.len() + 1)) as u64, "bench");
    let mut rows = Vec::new();
    let median = |v: &mut Vec<f64>| crate::util::median(v);
    for model in &cfg.models {
        let flop = 2.0 * macs(model)? as f64;
        let (m, weights, wpath) = build(model)?;
        // Per batch size: vloc seconds per pass (all repeats), onnxruntime ms/img, ratios of each
        // adjacent (vloc, onnxruntime) pair of blocks, the profile.
        let nb = cfg.batches.len();
        let mut ours: Vec<Vec<f64>> = vec![Vec::new(); nb];
        let mut cpu_ms: Vec<(f64, usize)> = vec![(0.0, 0); nb];
        let mut theirs: Vec<Vec<f64>> = vec![Vec::new(); nb];
        let mut ratios: Vec<Vec<f64>> = vec![Vec::new(); nb];
        let mut profiles: Vec<Vec<crate::features::profile::Entry>> = vec![Vec::new(); nb];
        let mut ref_err = None;
        let mut worker = match RefWorker::spawn(cfg, model, wpath.as_deref()) {
            Ok(w) => Some(w),
            Err(e) => {
                ref_err = Some(e);
                None
            }
        };
        for rep in 0..reps {
            for (bi, &b) in cfg.batches.iter().enumerate() {
                let x = Tensor::randn(0f32, 1., (b, 3, 224, 224), &Device::Cpu)?;
                m.forward(&x)?; // warm-up
                let iters = cfg.iters.max(1);
                // One block of vloc passes and one of onnxruntime's, adjacent in time; which goes
                // first alternates by round, so a drift of the host's speed favours neither.
                let mut theirs_block = |worker: &mut Option<RefWorker>| -> Option<f64> {
                    let w = worker.as_mut()?;
                    match w.times(b, iters) {
                        Ok(mut t) => Some(1e3 * median(&mut t) / b as f64),
                        Err(e) => {
                            ref_err = Some(e);
                            *worker = None;
                            None
                        }
                    }
                };
                let ref_first = if rep % 2 == 1 { theirs_block(&mut worker) } else { None };
                let mut t = Vec::with_capacity(iters);
                let c0 = crate::util::process_cpu_ms();
                for _ in 0..iters {
                    let t0 = Instant::now();
                    m.forward(&x)?;
                    t.push(t0.elapsed().as_secs_f64());
                }
                cpu_ms[bi].0 += crate::util::process_cpu_ms() - c0;
                cpu_ms[bi].1 += b * t.len();
                ours[bi].extend(&t);
                let this = 1e3 * median(&mut t) / b as f64;
                let ref_ms = if rep % 2 == 1 { ref_first } else { theirs_block(&mut worker) };
                if let Some(r) = ref_ms {
                    theirs[bi].push(r);
                    ratios[bi].push(r / this);
                }
                if cfg.profile && rep == 0 {
                    crate::features::profile::set_enabled(true);
                    let r = m.forward(&x);
                    crate::features::profile::set_enabled(false);
                    r?;
                    profiles[bi] = crate::features::profile::take();
                    pb.suspend(|| print_profile(model, b, &profiles[bi]));
                }
                pb.inc(1);
            }
            pb.inc(1);
        }
        drop(worker);
        drop(m);
        for (bi, &b) in cfg.batches.iter().enumerate() {
            let ms = 1e3 * median(&mut ours[bi]) / b as f64;
            let ref_ms = (!theirs[bi].is_empty()).then(|| median(&mut theirs[bi]));
            let ratio = (!ratios[bi].is_empty()).then(|| median(&mut ratios[bi]));
            rows.push(BenchRow {
                model: model.clone(),
                batch: b,
                weights: weights.clone(),
                ms_per_image: ms,
                cpu_ms_per_image: cpu_ms[bi].0 / cpu_ms[bi].1.max(1) as f64,
                images_per_s: 1e3 / ms,
                gflop_per_s: flop / (ms * 1e-3) / 1e9,
                reference: match (&ref_err, ref_ms) {
                    (_, Some(_)) => "onnxruntime".into(),
                    (Some(e), None) => format!("n/a: {e}"),
                    (None, None) => "n/a: no line for this batch size".into(),
                },
                ref_ms_per_image: ref_ms,
                ref_gflop_per_s: ref_ms.map(|r| flop / (r * 1e-3) / 1e9),
                speed_ratio: ratio,
                // Set below, once the peak has been measured after the passes too.
                peak_fraction: None,
                profile: std::mem::take(&mut profiles[bi]),
            });
        }
    }
    pb.finish_and_clear();
    // The peak again after the passes, and the larger of the two as the denominator: on shared
    // cores a single measurement taken while a neighbour ran made some rows exceed 100 %.
    let peak_after = peak_before.map(|_| fp32_peak_gflops()).filter(|p| p.is_finite());
    let peak = match (peak_before, peak_after) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    };
    if let Some(p) = peak {
        eprintln!(
            "fp32 FMA peak on {} threads: {:.0} GFLOP/s before the passes, {:.0} after; {p:.0} used",
            rayon::current_num_threads(),
            peak_before.unwrap_or(f64::NAN),
            peak_after.unwrap_or(f64::NAN)
        );
        for r in rows.iter_mut() {
            r.peak_fraction = Some(r.gflop_per_s / p);
        }
        for r in &rows {
            eprintln!(
                "{} batch {}: {:.1} GFLOP/s = {:.0} % of the {p:.0} GFLOP/s fp32 peak measured in this run; {:.1} CPU ms/img",
                r.model,
                r.batch,
                r.gflop_per_s,
                100.0 * r.peak_fraction.unwrap_or(0.0),
                r.cpu_ms_per_image
            );
        }
    }
    if reps > 1 {
        eprintln!("{reps} rounds of adjacent (vloc, onnxruntime) blocks per batch size, the order alternating; ms = medians, ratio = median of the per-round ratios");
    }
    pb.finish_and_clear();
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_weights_build_every_model_shape() {
        // The benchmark's models load from the random backend (tiny forward on Lite0 only: cheap).
        let m = efficientnet_lite0::EfficientNetLite::new(random_weights(), efficientnet_lite0::Config::lite0()).unwrap();
        let y = m.forward(&Tensor::zeros((1, 3, 64, 64), DType::F32, &Device::Cpu).unwrap()).unwrap();
        assert_eq!(y.dims(), &[1, 1280]);
        assert!(macs("vgg16").unwrap() > macs("mae-vit-b16").unwrap() / 2);
        assert!(macs("nope").is_err());
    }
}
