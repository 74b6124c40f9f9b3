//! Place index and localization: persistence, corruption handling, HNSW vs exact, and the
//! localizer end to end on a small synthetic posed-image set.

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use vloc::dataset::{PosedImage, PosedImageSet};
use vloc::features::{FeatureError, FeatureExtractor};
use vloc::geometry::Pose;
use vloc::index::{self, BuildOptions, HnswParams, IndexError, ModelInfo, PlaceIndex, Quantization, SearchMode};
use vloc::localize::{eval, Estimator, LocalizeError, Localizer};

/// Deterministic test extractor: the image downsampled to 8x8 RGB, centred on mid-grey
/// (so cosine similarity is not dominated by the all-positive mean), 192-d.
struct PixelExtractor {
    name: String,
    sha: String,
}

impl PixelExtractor {
    fn new() -> Self {
        Self { name: "test-pixels".into(), sha: "0".repeat(64) }
    }
}

impl FeatureExtractor for PixelExtractor {
    fn name(&self) -> &str {
        &self.name
    }
    fn dim(&self) -> usize {
        192
    }
    fn preprocessing(&self) -> String {
        "resize 8x8 triangle, (x - 128) / 128".into()
    }
    fn weights_sha256(&self) -> &str {
        &self.sha
    }
    fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, FeatureError> {
        Ok(images
            .iter()
            .map(|im| {
                let s = image::imageops::resize(im, 8, 8, image::imageops::FilterType::Triangle);
                s.pixels().flat_map(|p| p.0).map(|v| (v as f32 - 128.0) / 128.0).collect()
            })
            .collect())
    }
}

/// A view that changes smoothly with the pose: nearby poses give similar images.
fn render(p: &Pose) -> RgbImage {
    let (c, s) = (p.yaw.cos(), p.yaw.sin());
    RgbImage::from_fn(32, 32, |u, v| {
        let (u, v) = (u as f64 / 32.0 - 0.5, v as f64 / 32.0 - 0.5);
        let a = (0.9 * p.x + 2.0 * (c * u - s * v)).sin();
        let b = (0.7 * p.y + 2.0 * (s * u + c * v) + p.yaw).cos();
        let d = (0.5 * (p.x - p.y) + 3.0 * u * v + 2.0 * p.yaw.sin()).sin();
        let q = |t: f64| (128.0 + 110.0 * t).round().clamp(0.0, 255.0) as u8;
        Rgb([q(a), q(b), q(d)])
    })
}

fn write_set(dir: &Path, poses: &[Pose]) -> PosedImageSet {
    std::fs::create_dir_all(dir.join("img")).unwrap();
    let entries: Vec<PosedImage> = poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let name = format!("img/{i:04}.png");
            render(p).save(dir.join(&name)).unwrap();
            PosedImage { image: name, pose: *p, line: 0 }
        })
        .collect();
    PosedImageSet::write_poses(dir, &entries).unwrap();
    PosedImageSet::load(dir).unwrap()
}

/// Database: a 6 x 6 m grid at 0.5 m, four headings (including 180 deg, on the wrap).
fn database_poses() -> Vec<Pose> {
    let mut v = Vec::new();
    for i in 0..12 {
        for j in 0..12 {
            for k in 0..4 {
                v.push(Pose::from_degrees(i as f64 * 0.5, j as f64 * 0.5, 0.0, 90.0 * k as f64));
            }
        }
    }
    v
}

fn quick_opts() -> BuildOptions {
    BuildOptions { batch: 32, hnsw: Some(HnswParams { max_nb_connection: 16, ef_construction: 100, ef_search: 64, ..HnswParams::default() }), progress: false, resume: None }
}

fn build_small(dir: &Path) -> (PosedImageSet, PlaceIndex) {
    let set = write_set(&dir.join("db"), &database_poses());
    let idx = index::build_from_set(&set, &PixelExtractor::new(), &quick_opts()).unwrap();
    (set, idx)
}

#[test]
fn persistence_round_trip_keeps_everything() {
    let d = tempfile::tempdir().unwrap();
    let (set, mut idx) = build_small(d.path());
    let out = d.path().join("index/small");
    idx.save(&out, false).unwrap();
    // Nothing but the index is left in index/ (the temp dir was renamed, not copied).
    assert_eq!(std::fs::read_dir(d.path().join("index")).unwrap().count(), 1);
    let back = PlaceIndex::load(&out).unwrap();
    assert_eq!(back.meta, idx.meta);
    assert_eq!(back.descriptors(), idx.descriptors());
    assert_eq!(back.len(), set.entries.len());
    for (a, b) in back.entries().iter().zip(&set.entries) {
        assert_eq!(a.image, b.image);
        assert!(a.pose.distance(&b.pose) < 1e-12 && a.pose.yaw_error(&b.pose) < 1e-12);
    }
    assert!(back.has_hnsw());
    let m = &back.meta;
    assert_eq!((m.model.name.as_str(), m.dim, m.count), ("test-pixels", 192, 576));
    assert_eq!(m.hnsw.as_ref().unwrap().basename, "hnsw");
    assert!(m.dataset.as_ref().unwrap().poses_sha256.len() == 64);
    // The reloaded graph answers exactly like the one that was dumped.
    for q in [0usize, 17, 300, 575] {
        let a = idx.search(idx.descriptor(q), 5, SearchMode::Hnsw { ef: 64 }).unwrap();
        let b = back.search(back.descriptor(q), 5, SearchMode::Hnsw { ef: 64 }).unwrap();
        assert_eq!(a, b);
        assert_eq!(b[0].id, q, "a database image finds itself");
        assert!((b[0].similarity - 1.0).abs() < 1e-5);
    }
    // Refuses to overwrite unless asked; with overwrite the old index is replaced whole.
    assert!(matches!(idx.save(&out, false), Err(IndexError::Exists { .. })));
    idx.save(&out, true).unwrap();
    PlaceIndex::load(&out).unwrap();
    assert_eq!(std::fs::read_dir(d.path().join("index")).unwrap().count(), 1);
}

fn saved_index(d: &Path) -> std::path::PathBuf {
    let (_, mut idx) = build_small(d);
    let out = d.join("index/x");
    idx.save(&out, false).unwrap();
    out
}

#[test]
fn corruption_truncation_and_format_errors_are_typed() {
    let d = tempfile::tempdir().unwrap();
    let out = saved_index(d.path());
    let desc = out.join(index::DESCRIPTORS_FILE);
    let orig = std::fs::read(&desc).unwrap();

    // One flipped bit -> checksum mismatch naming the file.
    let mut bad = orig.clone();
    bad[1000] ^= 0x10;
    std::fs::write(&desc, &bad).unwrap();
    match PlaceIndex::load(&out) {
        Err(IndexError::ChecksumMismatch { path, .. }) => assert!(path.ends_with("descriptors.f32"), "{path}"),
        other => panic!("expected checksum mismatch, got {other:?}"),
    }
    // Truncated.
    std::fs::write(&desc, &orig[..orig.len() - 7]).unwrap();
    match PlaceIndex::load(&out) {
        Err(IndexError::Truncated { expected, actual, .. }) => assert_eq!(expected - actual, 7),
        other => panic!("expected truncation, got {other:?}"),
    }
    std::fs::write(&desc, &orig).unwrap();
    PlaceIndex::load(&out).unwrap();

    // The HNSW dump is verified before hnsw_rs (which asserts on bad input) reads it.
    let graph = out.join("hnsw.hnsw.graph");
    let g = std::fs::read(&graph).unwrap();
    let mut bad = g.clone();
    let mid = bad.len() / 2;
    bad[mid] = bad[mid].wrapping_add(1);
    std::fs::write(&graph, &bad).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::ChecksumMismatch { .. })));
    std::fs::write(&graph, &g[..g.len() / 3]).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::Truncated { .. })));
    std::fs::write(&graph, &g).unwrap();

    // Poses edited after the build.
    let poses = out.join("poses.csv");
    let p = std::fs::read_to_string(&poses).unwrap();
    std::fs::write(&poses, p.replacen("0,0,0", "0,9,0", 1)).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::ChecksumMismatch { .. })));
    std::fs::write(&poses, &p).unwrap();

    // meta.json: garbage, truncated, other format, count inconsistent with the file size.
    let meta = out.join(index::META_FILE);
    let m = std::fs::read_to_string(&meta).unwrap();
    std::fs::write(&meta, &m[..m.len() / 2]).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::Corrupt { .. })));
    std::fs::write(&meta, m.replace("vloc-index/1", "vloc-index/9")).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::UnsupportedFormat { .. })));
    std::fs::write(&meta, m.replace("\"count\": 576", "\"count\": 575")).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::Corrupt { .. })));
    std::fs::write(&meta, m.replace("\"name\": \"descriptors.f32\"", "\"name\": \"../descriptors.f32\"")).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::Corrupt { .. })));
    std::fs::write(&meta, &m).unwrap();
    PlaceIndex::load(&out).unwrap();

    // Missing files.
    std::fs::remove_file(&graph).unwrap();
    assert!(matches!(PlaceIndex::load(&out), Err(IndexError::Io { .. })));
    assert!(matches!(PlaceIndex::load(d.path()), Err(IndexError::NotAnIndex { .. })));
}

#[test]
fn model_mismatch_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let out = saved_index(d.path());
    let idx = PlaceIndex::load(&out).unwrap();
    let mut other = PixelExtractor::new();
    other.sha = "f".repeat(64);
    match Localizer::new(idx, Box::new(other)) {
        Err(LocalizeError::Index(IndexError::ModelMismatch { field, .. })) => assert_eq!(field, "weights sha256"),
        Err(e) => panic!("expected a model mismatch, got {e}"),
        Ok(_) => panic!("expected a model mismatch"),
    }
    let idx = PlaceIndex::load(&out).unwrap();
    let mut other = PixelExtractor::new();
    other.name = "vgg16".into();
    assert!(matches!(idx.check_model(&other), Err(IndexError::ModelMismatch { .. })));
    // Wrong query dimension and non-finite queries are errors, not panics.
    assert!(matches!(idx.search(&[0.5; 10], 3, SearchMode::Auto), Err(IndexError::Dimension { .. })));
    let mut q = vec![0.1f32; 192];
    q[3] = f32::NAN;
    assert!(matches!(idx.search(&q, 3, SearchMode::Hnsw { ef: 32 }), Err(IndexError::BadVector { .. })));
    assert!(matches!(idx.search(&[0.0; 192], 3, SearchMode::Exact), Err(IndexError::BadVector { .. })));
}

/// Vectors near one fixed 2-D manifold (a smooth map of positions), as place descriptors
/// are; queries come from the same manifold, as query images come from the same place.
fn clustered(n: usize, dim: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut frng = ChaCha8Rng::seed_from_u64(99);
    let freqs: Vec<(f64, f64, f64)> = (0..dim).map(|_| (frng.random_range(-3.0..3.0), frng.random_range(-3.0..3.0), frng.random_range(0.0..6.3))).collect();
    let mut v = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let (a, b): (f64, f64) = (rng.random_range(0.0..4.0), rng.random_range(0.0..4.0));
        for &(fa, fb, ph) in &freqs {
            v.push(((fa * a + fb * b + ph).sin() + 0.05 * rng.random_range(-1.0..1.0)) as f32);
        }
    }
    v
}

#[test]
fn hnsw_and_the_8bit_scan_agree_with_exact_on_a_seeded_set() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (n, dim) = (3000, 64);
    let data = clustered(n, dim, &mut rng);
    let entries: Vec<PosedImage> = (0..n).map(|i| PosedImage { image: format!("{i}"), pose: Pose::new(i as f64, 0.0, 0.0, 0.0), line: 0 }).collect();
    let model = ModelInfo { name: "synthetic".into(), weights_sha256: String::new(), preprocessing: String::new() };
    let queries = clustered(200, dim, &mut rng);
    let d = tempfile::tempdir().unwrap();
    for quantization in [Quantization::None, Quantization::Sq8] {
        let mut idx = PlaceIndex::from_parts(model.clone(), dim, data.clone(), entries.clone(), None).unwrap();
        let params = HnswParams { max_nb_connection: 16, ef_construction: 100, ef_search: 64, quantization };
        idx.build_hnsw(params, &|_| {}).unwrap();
        assert_eq!(idx.meta.hnsw.as_ref().unwrap().quantizer.is_some(), quantization == Quantization::Sq8);
        let (mut r1, mut r10, mut s1, mut s10) = (0usize, 0usize, 0usize, 0usize);
        for q in queries.chunks_exact(dim) {
            let ex = idx.search(q, 10, SearchMode::Exact).unwrap();
            let hn = idx.search(q, 10, SearchMode::Hnsw { ef: 64 }).unwrap();
            let s8 = idx.search(q, 10, SearchMode::Scan8 { rescore: 64 }).unwrap();
            // Results are sorted and their similarities are the true dot products whatever
            // found them (re-scored in f32).
            for hits in [&ex, &hn, &s8] {
                assert_eq!(hits.len(), 10);
                assert!(hits.windows(2).all(|w| w[0].similarity >= w[1].similarity));
            }
            for h in hn.iter().chain(&s8) {
                if let Some(e) = ex.iter().find(|e| e.id == h.id) {
                    assert_eq!(e.similarity, h.similarity);
                }
            }
            r1 += (ex[0].id == hn[0].id) as usize;
            r10 += ex.iter().filter(|h| hn.iter().any(|a| a.id == h.id)).count();
            s1 += (ex[0].id == s8[0].id) as usize;
            s10 += ex.iter().filter(|h| s8.iter().any(|a| a.id == h.id)).count();
        }
        let (r1, r10) = (r1 as f64 / 200.0, r10 as f64 / 2000.0);
        assert!(r1 >= 0.98, "{quantization:?}: recall@1 {r1}");
        assert!(r10 >= 0.95, "{quantization:?}: recall@10 {r10}");
        let (s1, s10) = (s1 as f64 / 200.0, s10 as f64 / 2000.0);
        assert!(s1 >= 0.99 && s10 >= 0.99, "scan8 recall@1 {s1}, @10 {s10}");
        // A database this small is scanned (8-bit + re-scoring) by Auto.
        let q = &queries[..dim];
        assert_eq!(idx.search(q, 10, SearchMode::Auto).unwrap(), idx.search(q, 10, SearchMode::Scan8 { rescore: 64 }).unwrap());

        // Saved and reloaded, the graph (and its quantizer) answers the same.
        let out = d.path().join(quantization.as_str());
        idx.save(&out, false).unwrap();
        let back = PlaceIndex::load(&out).unwrap();
        assert_eq!(back.meta.hnsw, idx.meta.hnsw);
        for q in queries.chunks_exact(dim).take(20) {
            assert_eq!(back.search(q, 10, SearchMode::Hnsw { ef: 64 }).unwrap(), idx.search(q, 10, SearchMode::Hnsw { ef: 64 }).unwrap());
        }
    }

    // An index written before graphs could be quantized has no `quantization` / `quantizer`
    // in meta.json: it still loads, as an f32 graph.
    let out = d.path().join("none");
    let meta_path = out.join("meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path).unwrap()).unwrap();
    meta["hnsw"]["params"].as_object_mut().unwrap().remove("quantization");
    std::fs::write(&meta_path, serde_json::to_vec_pretty(&meta).unwrap()).unwrap();
    let old = PlaceIndex::load(&out).unwrap();
    assert_eq!(old.meta.hnsw.as_ref().unwrap().params.quantization, Quantization::None);
    assert_eq!(old.search(&queries[..dim], 10, SearchMode::Hnsw { ef: 64 }).unwrap().len(), 10);

    // An sq8 graph whose quantizer was removed from meta.json is refused with a clear error.
    let out = d.path().join("sq8");
    let meta_path = out.join("meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path).unwrap()).unwrap();
    meta["hnsw"].as_object_mut().unwrap().remove("quantizer");
    std::fs::write(&meta_path, serde_json::to_vec_pretty(&meta).unwrap()).unwrap();
    let err = PlaceIndex::load(&out).unwrap_err().to_string();
    assert!(err.contains("quantizer"), "{err}");
}

#[test]
fn localizer_and_eval_on_synthetic_views() {
    let d = tempfile::tempdir().unwrap();
    let (_, mut idx) = build_small(d.path());
    let out = d.path().join("index/loc");
    idx.save(&out, false).unwrap();
    let loc = Localizer::new(PlaceIndex::load(&out).unwrap(), Box::new(PixelExtractor::new())).unwrap().with_k(5).unwrap();

    // Queries between database poses (off-grid positions, on-grid headings incl. 180 deg).
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let qposes: Vec<Pose> = (0..24)
        .map(|i| Pose::from_degrees(rng.random_range(0.5..5.0), rng.random_range(0.5..5.0), 0.0, 90.0 * (i % 4) as f64))
        .collect();
    let qset = write_set(&d.path().join("queries"), &qposes);
    let ests = loc.localize_images(&qposes.iter().map(render).collect::<Vec<_>>()).unwrap();
    for e in &ests {
        assert_eq!(e.matches.len(), 5);
        assert!(e.score > 0.0 && e.score <= 1.0, "{}", e.score);
        assert!(e.matches.windows(2).all(|w| w[0].similarity >= w[1].similarity));
    }

    let rep = eval::evaluate(&loc, "loc", &qset, 8, false).unwrap();
    assert_eq!(rep.queries, 24);
    assert!(rep.failed.is_empty());
    let by = |e: Estimator| rep.accuracy.iter().find(|a| a.estimator == e.as_str()).unwrap();
    for e in Estimator::ALL {
        let a = by(e);
        // Database spacing is 0.5 m: a working retrieval lands within about a cell.
        assert!(a.median_translation_m < 0.6, "{e}: median {} m", a.median_translation_m);
        assert!(a.median_yaw_deg < 10.0, "{e}: median {} deg", a.median_yaw_deg);
    }
    let ann = rep.ann.as_ref().unwrap();
    assert!(ann.recall_at_1 >= 0.9, "{ann:?}");
    // A database this small is scanned by `auto`: the report says how the 8-bit scan agrees.
    let scan8 = rep.scan8.as_ref().unwrap();
    assert!(scan8.recall_at_1 >= 0.95 && scan8.ef >= 64, "{scan8:?}");
    let md = rep.to_markdown();
    assert!(md.contains("| consensus |") && md.contains("| top1 |"), "{md}");
    assert!(md.contains("8-bit scan (best"), "{md}");
    let json = serde_json::to_value(&rep).unwrap();
    assert_eq!(json["accuracy"].as_array().unwrap().len(), 2);

    // A query image that cannot be decoded is a failure with infinite error, not an abort.
    std::fs::write(qset.root.join("img/0000.png"), b"not a png").unwrap();
    let rep = eval::evaluate(&loc, "loc", &qset, 8, false).unwrap();
    assert_eq!(rep.failed.len(), 1);
    assert!(rep.accuracy.iter().all(|a| a.failures == 1));
}

#[test]
fn building_from_a_set_with_a_broken_image_names_it() {
    let d = tempfile::tempdir().unwrap();
    let set = write_set(&d.path().join("db"), &database_poses()[..10]);
    std::fs::write(set.root.join("img/0003.png"), b"garbage").unwrap();
    match index::build_from_set(&set, &PixelExtractor::new(), &quick_opts()) {
        Err(IndexError::Image { path, .. }) => assert!(path.ends_with("0003.png"), "{path}"),
        other => panic!("expected an image error, got {other:?}"),
    }
}

use crate::fixtures::vloc_text as vloc;

#[test]
fn cli_index_info_verify_and_errors() {
    let d = tempfile::tempdir().unwrap();
    let out = saved_index(d.path());
    let o = out.to_str().unwrap();
    let (code, stdout, err) = vloc(&["index", "info", o, "--verify", "--json"]);
    assert_eq!(code, 0, "{err}");
    let meta: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(meta["count"], 576);
    assert_eq!(meta["model"]["name"], "test-pixels");
    let (code, stdout, _) = vloc(&["index", "info", o]);
    assert_eq!(code, 0);
    assert!(stdout.contains("entries: 576"), "{stdout}");

    // A corrupted index is bad input (exit 2) with the file named.
    let desc = out.join(index::DESCRIPTORS_FILE);
    let mut b = std::fs::read(&desc).unwrap();
    b[5] ^= 1;
    std::fs::write(&desc, &b).unwrap();
    let (code, _, err) = vloc(&["index", "info", o, "--verify"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("checksum mismatch") && err.contains("descriptors.f32"), "{err}");
    b[5] ^= 1;
    std::fs::write(&desc, &b).unwrap();

    // The index's model must be loadable: a test-only model name is refused cleanly.
    let img = d.path().join("db/img/0000.png");
    let (code, _, err) = vloc(&["localize", "--index", o, img.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("test-pixels"), "{err}");
    let (code, _, err) = vloc(&["index", "build", "--images", d.path().join("nope").to_str().unwrap(), "--out", d.path().join("index/y").to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    let (code, _, err) = vloc(&["index", "info", d.path().to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("not a vloc index"), "{err}");
}

/// The 8-bit search from its definition (public pieces only): per-row integer dots of the codes,
/// the best `rescore` rows, re-scored in f32, sorted by similarity then id.
fn scan8_reference(idx: &PlaceIndex, q: &[f32], k: usize, rescore: usize) -> Vec<(usize, f32)> {
    let (quant, codes) = idx.scan8_codes();
    let qc = quant.encode(q);
    let scores: Vec<i32> = codes.chunks_exact(idx.dim()).map(|row| index::sq8::dot_i8(row, &qc)).collect();
    let mut hits: Vec<(usize, f32)> = index::sq8::top_k_i32(&scores, rescore.max(k)).into_iter().map(|id| (id, index::exact::dot(idx.descriptor(id), q))).collect();
    hits.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    hits.truncate(k);
    hits
}

// The scan kernels (VNNI / AVX-512BW, four rows per pass, masked tails) give the search exactly
// the hits of the per-row definition, at dimensions with every kind of tail and at row counts
// around the four-row blocks.
#[test]
fn the_8bit_scan_equals_its_per_row_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let model = ModelInfo { name: "synthetic".into(), weights_sha256: String::new(), preprocessing: String::new() };
    for dim in [3usize, 64, 100, 1280, 1283] {
        for n in [1usize, 3, 4, 5, 9, 130] {
            let data: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let entries: Vec<PosedImage> = (0..n).map(|i| PosedImage { image: format!("{i}"), pose: Pose::new(i as f64, 0.0, 0.0, 0.0), line: 0 }).collect();
            let idx = PlaceIndex::from_parts(model.clone(), dim, data, entries, None).unwrap();
            for _ in 0..4 {
                let mut q: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                index::normalize(&mut q, "query").unwrap();
                for (k, rescore) in [(1, 1), (3, 8), (10, 64)] {
                    let got: Vec<(usize, f32)> = idx.search_normalized(&q, k, SearchMode::Scan8 { rescore }).into_iter().map(|h| (h.id, h.similarity)).collect();
                    assert_eq!(got, scan8_reference(&idx, &q, k, rescore), "dim {dim}, n {n}, k {k}, rescore {rescore}");
                }
            }
        }
    }
}

/// An index build stopped in the middle of the embedding (the extractor failing, as an
/// interrupted process would leave it) resumes from the rows it kept: only the rest is
/// embedded, and the descriptors equal a build never stopped.
#[test]
fn an_interrupted_build_resumes_with_the_same_descriptors() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    struct Counting {
        inner: PixelExtractor,
        calls: AtomicUsize,
        fail_after: usize,
    }
    impl FeatureExtractor for Counting {
        fn name(&self) -> &str {
            self.inner.name()
        }
        fn dim(&self) -> usize {
            self.inner.dim()
        }
        fn preprocessing(&self) -> String {
            self.inner.preprocessing()
        }
        fn weights_sha256(&self) -> &str {
            self.inner.weights_sha256()
        }
        fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, FeatureError> {
            if self.calls.fetch_add(1, Ordering::SeqCst) >= self.fail_after {
                return Err(FeatureError::BadImage { what: "test".into(), message: "stopped".into() });
            }
            self.inner.embed(images)
        }
    }
    let d = tempfile::tempdir().unwrap();
    let set = write_set(&d.path().join("db"), &database_poses());
    let plain = BuildOptions { batch: 8, hnsw: None, progress: false, resume: None };
    let straight = index::build_from_set(&set, &PixelExtractor::new(), &plain).unwrap();
    // Sync after every batch here (the default is every 5 s).
    std::env::set_var("VLOC_RESUME_SYNC_SECS", "0");
    let rf = index::resume_file(&d.path().join("idx"));
    let opts = BuildOptions { resume: Some(rf.clone()), ..plain.clone() };
    let batches = set.entries.len().div_ceil(8);
    assert!(batches >= 4, "{batches}");
    let stop = Counting { inner: PixelExtractor::new(), calls: AtomicUsize::new(0), fail_after: 3 };
    assert!(index::build_from_set(&set, &stop, &opts).is_err());
    assert!(rf.is_file(), "the rows so far are kept");
    let rest = Counting { inner: PixelExtractor::new(), calls: AtomicUsize::new(0), fail_after: usize::MAX };
    let resumed = index::build_from_set(&set, &rest, &opts).unwrap();
    assert_eq!(rest.calls.load(Ordering::SeqCst), batches - 3, "only the batches not kept are embedded");
    assert_eq!(resumed.descriptors(), straight.descriptors());
    assert!(!rf.exists(), "removed when the embedding is done");
    // Another model's rows are not resumed from.
    assert!(index::build_from_set(&set, &Counting { inner: PixelExtractor::new(), calls: AtomicUsize::new(0), fail_after: 2 }, &opts).is_err());
    let other = Counting { inner: PixelExtractor { name: "other".into(), sha: "1".repeat(64) }, calls: AtomicUsize::new(0), fail_after: usize::MAX };
    index::build_from_set(&set, &other, &opts).unwrap();
    assert_eq!(other.calls.load(Ordering::SeqCst), batches);
}

/// A saved 10-image index of the test extractor (the fuzz targets' seed).
pub(crate) fn saved_tiny_index(d: &Path) -> std::path::PathBuf {
    let set = write_set(&d.join("db"), &database_poses()[..10]);
    let mut idx = index::build_from_set(&set, &PixelExtractor::new(), &quick_opts()).unwrap();
    let out = d.join("index/t");
    idx.save(&out, false).unwrap();
    out
}
