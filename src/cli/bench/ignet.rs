//! `vloc bench ignet`: milliseconds per IG-Net training step by phase.

use clap::Args;

#[derive(Debug, Args)]
pub struct BenchIgnetArgs {
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Timed steps (median reported).
    #[arg(long, default_value_t = 100)]
    steps: usize,
    #[arg(long, default_value_t = 10)]
    warmup: usize,
    /// Embedding dimension (1280 = EfficientNet-Lite0, 768 = MAE ViT-B/16).
    #[arg(long, default_value_t = 1280)]
    embed_dim: usize,
    /// Also compare one linear layer's product, candle's x W^T vs our (W x^T)^T.
    #[arg(long)]
    linear: bool,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    size: crate::cli::train::ModelSizeArgs,
}

pub fn run(a: BenchIgnetArgs) -> anyhow::Result<()> {
    if a.batch == 0 || a.steps == 0 || a.embed_dim == 0 {
        return Err(crate::cli::BadInput("--batch, --steps and --embed-dim must be positive".into()).into());
    }
    let cfg = a.size.config("bench", a.embed_dim)?;
    // Both steps in one run, on the same data and model, so that the ratio is measured under
    // the same load.
    let t = crate::bench::ignet::bench_step(&cfg, a.batch, a.steps, a.warmup)?;
    let f = crate::bench::ignet::bench_fused_step(&cfg, a.batch, a.steps, a.warmup)?;
    let lin = if a.linear { crate::bench::ignet::bench_linear(a.steps.max(10))? } else { Vec::new() };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({"step": t, "fused": f, "linear": lin}))?);
    } else {
        println!(
            "IG-Net training step, batch {}, width {} depth {} heads {} mlp ratio {}, {} parameters, {} thread(s), median of {} steps:",
            t.batch_size, a.size.width, a.size.depth, a.size.heads, a.size.mlp_ratio, t.parameters, t.threads, t.steps
        );
        println!("candle autograd (the reference):");
        println!("  batch      {:7.2} ms", t.batch_ms);
        println!("  forward    {:7.2} ms (model + losses)", t.forward_ms);
        println!("  backward   {:7.2} ms", t.backward_ms);
        println!("  optimizer  {:7.2} ms", t.optimizer_ms);
        println!("  total      {:7.2} ms/step (wall); {:.2} ms CPU/step (all threads)", t.total_ms, t.cpu_ms_per_step);
        println!("hand-written step (what `vloc train ignet` runs):");
        println!("  batch      {:7.2} ms", f.batch_ms);
        println!("  fwd + bwd  {:7.2} ms (model, losses, gradients)", f.forward_backward_ms);
        println!("  optimizer  {:7.2} ms", f.optimizer_ms);
        println!("  total      {:7.2} ms/step (wall); {:.2} ms CPU/step (all threads)", f.total_ms, f.cpu_ms_per_step);
        println!("  speed-up   {:.2}x CPU per step", t.cpu_ms_per_step / f.cpu_ms_per_step.max(1e-9));
        if !lin.is_empty() {
            println!("one linear product, CPU ms per call (this thread): candle x W^T vs ours (W x^T)^T");
            for l in &lin {
                println!(
                    "  ({}, {}) x ({}, {})^T: forward {:.3} vs {:.3}, forward+backward {:.3} vs {:.3}, max |diff| {}",
                    l.rows, l.input, l.output, l.input, l.candle_forward_ms, l.ours_forward_ms, l.candle_fwd_bwd_ms, l.ours_fwd_bwd_ms, l.max_abs_diff
                );
            }
        }
    }
    Ok(())
}
