//! Feature extractors against independent references (numpy / onnxruntime, run by
//! tests/reference/reference.py into a temp dir), batched-vs-single agreement, the loader API.
//!
//! The Python checks need `.venv` (made by ./setup.sh). Without it they skip with a note, except
//! under CI (env `CI` set), where a missing venv or missing Lite0 weights is a failure.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use crate::fixtures::{lite0_weights, python, repo};
use std::path::Path;
use std::process::Command;
use vloc::features::{self, efficientnet_lite0, mae, vgg16};

const REL_TOL: f32 = 1e-4;

/// Run `reference.py <cmd> --out DIR [extra]`; returns the temp dir holding its outputs.
fn reference(py: &Path, cmd: &str, extra: &[&str]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let status = Command::new(py)
        .arg(repo().join("tests/reference/reference.py"))
        .arg(cmd)
        .arg("--out")
        .arg(dir.path())
        .args(extra)
        .status()
        .expect("run reference.py");
    assert!(status.success(), "reference.py {cmd} failed: {status}");
    dir
}

fn load_st(path: &Path) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

fn vb(path: &Path) -> VarBuilder<'static> {
    features::open_weights(path, &Device::Cpu).unwrap().0
}

/// Max abs difference and max abs difference relative to the reference's largest magnitude.
fn compare(what: &str, got: &Tensor, want: &Tensor) -> (f32, f32) {
    assert_eq!(got.dims(), want.dims(), "{what}: shape");
    let g: Vec<f32> = got.flatten_all().unwrap().to_dtype(DType::F32).unwrap().to_vec1().unwrap();
    let w: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
    let abs = g.iter().zip(&w).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let scale = w.iter().map(|v| v.abs()).fold(0f32, f32::max);
    assert!(scale > 0.0, "{what}: reference is all zeros");
    let rel = abs / scale;
    eprintln!("{what}: max abs diff {abs:.3e}, relative {rel:.3e} (scale {scale:.3})");
    assert!(rel <= REL_TOL, "{what}: relative difference {rel:.3e} > {REL_TOL:e} (max abs {abs:.3e})");
    (abs, rel)
}

#[test]
fn lite0_real_weights_match_numpy_reference() {
    let (Some(py), Some(w)) = (python(), lite0_weights()) else { return };
    let dir = reference(&py, "lite0", &["--weights", w.to_str().unwrap()]);
    let r = load_st(&dir.path().join("lite0.safetensors"));
    let model = efficientnet_lite0::EfficientNetLite::new(vb(&w), efficientnet_lite0::Config::lite0()).unwrap();
    let pooled = model.pooled(&r["input"]).unwrap();
    compare("lite0 pooled (1280)", &pooled, &r["pooled"]);
    compare("lite0 logits (1000)", &model.logits(&pooled).unwrap(), &r["logits"]);
}

#[test]
fn vgg16_torchvision_and_timm_layouts_match_onnxruntime() {
    let Some(py) = python() else { return };
    let dir = reference(&py, "vgg16", &[]);
    let d = dir.path();
    let r = load_st(&d.join("vgg16.safetensors"));
    // Real size: torchvision keys, fc 4096, safetensors.
    let m = vgg16::Vgg16::new(vb(&d.join("vgg16_tv.safetensors")), vgg16::Config::vgg16(), vgg16::Output::Fc7).unwrap();
    let p5 = m.pool5(&r["input"]).unwrap();
    compare("vgg16 pool5", &p5, &r["pool5"]);
    compare("vgg16 fc7 (torchvision safetensors)", &m.fc7(&p5).unwrap(), &r["fc7"]);
    // GeM on pool5 = the documented option; checked against the reference pool5 directly.
    let gem_want = vgg16::gem(&r["pool5"], 3.0).unwrap();
    let gm = vgg16::Vgg16::new(vb(&d.join("vgg16_tv.safetensors")), vgg16::Config::vgg16(), vgg16::Output::Pool5Gem { p: 3.0 }).unwrap();
    compare("vgg16 pool5 GeM", &gm.forward(&r["input"]).unwrap(), &gem_want);
    drop((m, gm));
    // Key layouts on a narrow fc (512): timm safetensors and a torchvision zip .pth.
    let small = vgg16::Config { fc: 512, ..vgg16::Config::vgg16() };
    for f in ["vgg16_timm_small.safetensors", "vgg16_tv_small.pth"] {
        let m = vgg16::Vgg16::new(vb(&d.join(f)), small.clone(), vgg16::Output::Fc7).unwrap();
        compare(&format!("vgg16 fc7 ({f})"), &m.forward(&r["input_small"]).unwrap(), &r["fc7_small"]);
    }
}

fn mae_small() -> mae::Config {
    mae::Config { hidden: 64, layers: 2, heads: 4, mlp: 128, ..mae::Config::vit_base_patch16_224() }
}

#[test]
fn mae_encoder_matches_numpy_reference() {
    let Some(py) = python() else { return };
    let dir = reference(&py, "mae", &[]);
    let d = dir.path();
    let r = load_st(&d.join("mae.safetensors"));
    for f in ["mae_small.safetensors", "mae_small_noprefix.safetensors"] {
        for (pool, key) in [(mae::Pool::Cls, "cls"), (mae::Pool::MeanPatch, "mean")] {
            let m = mae::MaeEncoder::new(vb(&d.join(f)), mae_small(), pool).unwrap();
            compare(&format!("mae {key} ({f})"), &m.forward(&r["input"]).unwrap(), &r[key]);
        }
    }
    // The fixed sin-cos position embeddings computed in Rust equal the checkpoint's (numpy MAE formula).
    let ck = load_st(&d.join("mae_small.safetensors"));
    let pos = mae::sincos_position_embeddings(64, 14, &Device::Cpu).unwrap();
    let diff = (pos - &ck["vit.embeddings.position_embeddings"]).unwrap().abs().unwrap().max_all().unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() < 1e-6, "sin-cos position embeddings differ by {diff}");
    // Batched and single-image forward passes agree.
    let m = mae::MaeEncoder::new(vb(&d.join("mae_small.safetensors")), mae_small(), mae::Pool::Cls).unwrap();
    let both = m.forward(&r["input"]).unwrap();
    let one = m.forward(&r["input"].narrow(0, 1, 1).unwrap()).unwrap();
    compare("mae batch vs single", &one, &both.narrow(0, 1, 1).unwrap());
}

fn test_images() -> Vec<image::RgbImage> {
    // Three different synthetic scenes of different sizes (preprocessing resizes them).
    vec![
        image::RgbImage::from_fn(320, 240, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 256) as u8])),
        image::RgbImage::from_fn(256, 256, |x, y| image::Rgb([if (x / 32 + y / 32) % 2 == 0 { 230 } else { 20 }, 90, 160])),
        image::RgbImage::from_fn(200, 300, |x, y| image::Rgb([((x + 2 * y) % 256) as u8, 255 - (y % 256) as u8, 40])),
    ]
}

#[test]
fn lite0_batched_and_single_embeddings_agree_and_are_unit() {
    let Some(w) = lite0_weights() else { return };
    let ex = features::load("efficientnet-lite0", Some(&w)).unwrap();
    assert_eq!((ex.name(), ex.dim()), ("efficientnet-lite0", 1280));
    assert_eq!(ex.weights_sha256(), vloc::util::sha256_file(&w).unwrap());
    assert!(ex.preprocessing().contains("(x - 127) / 128"));
    let imgs = test_images();
    let batch = ex.embed(&imgs).unwrap();
    assert_eq!(batch.len(), 3);
    for (i, img) in imgs.iter().enumerate() {
        let single = ex.embed(std::slice::from_ref(img)).unwrap().remove(0);
        let norm: f32 = single.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
        let diff = single.iter().zip(&batch[i]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(diff < 1e-5, "image {i}: batched vs single differ by {diff}");
    }
    // An even batch (one group of images per pool thread) agrees with the uneven one above
    // (early blocks per image, then the tail over the whole batch) and with single images.
    let four: Vec<_> = imgs.iter().chain(&imgs[..1]).cloned().collect();
    let even = ex.embed(&four).unwrap();
    for (i, b) in batch.iter().chain(&batch[..1]).enumerate() {
        let diff = even[i].iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(diff < 1e-5, "image {i}: batch of 4 vs batch of 3 differ by {diff}");
    }
    // Different scenes give different descriptors (cosine well below 1).
    let cos: f32 = batch[0].iter().zip(&batch[1]).map(|(a, b)| a * b).sum();
    assert!(cos < 0.99, "cosine {cos}");
    // The trait's embed is exactly preprocess_for(name) + forward + L2: one preprocessing function.
    let x = features::preprocess_for("efficientnet-lite0").unwrap().tensor(&imgs[..1], &Device::Cpu).unwrap();
    let m = efficientnet_lite0::EfficientNetLite::new(vb(&w), efficientnet_lite0::Config::lite0()).unwrap();
    let raw: Vec<f32> = m.forward(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let raw = features::kernels::layers::l2_normalise(raw);
    let diff = raw.iter().zip(&batch[0]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(diff < 1e-6, "embed vs preprocess+forward: {diff}");
}

#[test]
fn loader_errors_name_the_file() {
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("vgg16.safetensors");
    let msg = features::load("vgg16", Some(&missing)).err().unwrap().to_string();
    assert!(msg.contains("vgg16.safetensors") && msg.contains("--weights"), "{msg}");
    assert!(matches!(features::load("resnet", None), Err(features::FeatureError::UnknownModel(_))));
    // Weights of the wrong model: a clear error naming a missing tensor, not a panic.
    let Some(w) = lite0_weights() else { return };
    let msg = features::load("vgg16", Some(&w)).err().unwrap().to_string();
    assert!(msg.contains("efficientnet-lite0.safetensors"), "{msg}");
}

#[test]
fn cli_embed_json_and_models_list() {
    let Some(w) = lite0_weights() else { return };
    let d = tempfile::tempdir().unwrap();
    let mut paths = Vec::new();
    for (i, img) in test_images().into_iter().take(2).enumerate() {
        let p = d.path().join(format!("img{i}.png"));
        img.save(&p).unwrap();
        paths.push(p);
    }
    let out = Command::new(env!("CARGO_BIN_EXE_vloc"))
        .args(["features", "embed", "--model", "efficientnet-lite0", "--json", "--weights"])
        .arg(&w)
        .args(&paths)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2);
    // The CLI's descriptors are the library's (same preprocessing function, same model).
    let ex = features::load("efficientnet-lite0", Some(&w)).unwrap();
    let lib = ex.embed(&[features::read_image(&paths[1]).unwrap()]).unwrap().remove(0);
    let o = &lines[1];
    assert_eq!(o["image"], paths[1].display().to_string());
    assert_eq!((o["model"].as_str(), o["dim"].as_u64()), (Some("efficientnet-lite0"), Some(1280)));
    let cli: Vec<f32> = o["descriptor"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    let diff = cli.iter().zip(&lib).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(diff < 1e-6, "CLI vs library descriptor: {diff}");
    // Bad input exits 2 and names the file.
    let out = Command::new(env!("CARGO_BIN_EXE_vloc"))
        .args(["features", "embed", "--weights"])
        .arg(&w)
        .arg(d.path().join("missing.jpg"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.jpg"));
    let out = Command::new(env!("CARGO_BIN_EXE_vloc")).args(["models", "list", "--json"]).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 3);
}

/// The real Lite0 weights with the documented preprocessing ((x - 127) / 128) classify real photos:
/// chelsea (a tabby cat) into the ImageNet cat classes 281-285, coffee (a cup of espresso) as 967.
/// Also prints the ImageNet-mean/std alternative's confidence, which the checkpoint was not trained for.
#[test]
fn lite0_classifies_real_photos_with_its_preprocessing() {
    let (Some(py), Some(w)) = (python(), lite0_weights()) else { return };
    let dir = reference(&py, "photos", &[]);
    let m = efficientnet_lite0::EfficientNetLite::new(vb(&w), efficientnet_lite0::Config::lite0()).unwrap();
    let imagenet = features::Preprocess {
        mean: features::preprocess::IMAGENET_MEAN.map(|v| v * 255.0),
        std: features::preprocess::IMAGENET_STD.map(|v| v * 255.0),
        description: "ImageNet mean/std (not what Lite0 was trained with)",
        ..features::Preprocess::efficientnet_lite0()
    };
    let top = |p: &features::Preprocess, img: &image::RgbImage| -> (usize, f32) {
        let x = p.tensor(std::slice::from_ref(img), &Device::Cpu).unwrap();
        let logits = m.logits(&m.pooled(&x).unwrap()).unwrap();
        let probs: Vec<f32> = candle_nn::ops::softmax_last_dim(&logits).unwrap().squeeze(0).unwrap().to_vec1().unwrap();
        let (i, p) = probs.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        (i, *p)
    };
    for (file, classes) in [("chelsea.png", 281..=285usize), ("coffee.png", 967..=967)] {
        let img = features::read_image(&dir.path().join(file)).unwrap();
        let (cls, p) = top(&features::preprocess_for("efficientnet-lite0").unwrap(), &img);
        let (alt_cls, alt_p) = top(&imagenet, &img);
        eprintln!("{file}: top-1 class {cls} p={p:.3} with (x-127)/128; ImageNet mean/std would give {alt_cls} p={alt_p:.3}");
        assert!(classes.contains(&cls), "{file}: top-1 class {cls} (p={p:.3}), expected {classes:?}");
        // The checkpoint's own normalisation is the more confident one on both photos.
        assert!(p > alt_p, "{file}: (x-127)/128 p={p:.3} <= ImageNet mean/std p={alt_p:.3}");
    }
}

/// `vloc bench features` pairs each block of its own passes with a block of onnxruntime's from
/// one kept session (`onnx_models.py serve`): every row names onnxruntime, has its ms and a
/// ratio; the serving script answers a malformed request with an error line and goes on.
#[test]
fn bench_features_pairs_blocks_with_one_onnxruntime_session() {
    let (Some(py), Some(_)) = (python(), lite0_weights()) else { return };
    let out = Command::new(env!("CARGO_BIN_EXE_vloc"))
        .current_dir(repo())
        .env("VLOC_BENCH_REPEAT", "2")
        .args(["bench", "features", "--models", "efficientnet-lite0", "--batch", "1,2", "--iters", "2", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for (r, b) in rows.iter().zip([1, 2]) {
        assert_eq!((r["batch"].as_u64(), r["reference"].as_str()), (Some(b), Some("onnxruntime")), "{r}");
        assert!(r["ref_ms_per_image"].as_f64().unwrap() > 0.0 && r["speed_ratio"].as_f64().unwrap() > 0.0, "{r}");
    }
    assert!(String::from_utf8_lossy(&out.stderr).contains("2 rounds of adjacent (vloc, onnxruntime) blocks"));

    use std::io::{BufRead, Write};
    let mut child = Command::new(&py)
        .arg(repo().join("tests/reference/onnx_models.py"))
        .args(["serve", "--model", "efficientnet-lite0", "--threads", "1", "--weights"])
        .arg(lite0_weights().unwrap())
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let mut next = || -> serde_json::Value { serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap() };
    assert_eq!(next()["ready"], "efficientnet-lite0");
    writeln!(stdin, "one 2").unwrap();
    assert!(next()["error"].as_str().unwrap().contains("BATCH ITERS"));
    writeln!(stdin, "1 3").unwrap();
    let r = next();
    assert_eq!((r["batch"].as_u64(), r["times"].as_array().map(|t| t.len())), (Some(1), Some(3)), "{r}");
    drop(stdin);
    assert!(child.wait().unwrap().success());
}
