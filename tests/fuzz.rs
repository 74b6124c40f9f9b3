//! Structured-mutation fuzzing of every parser that reads outside input, on stable Rust
//! (proptest: no nightly toolchain for cargo-fuzz, and cargo-afl needs its own LLVM pass).
//!
//! Each target starts from valid seeds and applies a few mutations: byte flips, truncation,
//! inserted or deleted runs, duplicated spans, and field-aware ones (a field of the text
//! replaced by a token such as `NaN`, `-1`, `1e999`, `18446744073709551616`, a quote, an empty
//! string). The property: the parser returns `Ok` or a typed error with a message, and never
//! panics (for the HTTP routes: every answer is a 4xx with the error envelope or a 2xx, never a
//! 5xx, and the server still answers afterwards).
//!
//! The suite runs a bounded number of cases per target; a longer run:
//! `VLOC_FUZZ_CASES=100000 cargo test --release --test tests fuzz:: -- --nocapture`
//! (each target prints its executions and crashes).

use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};
use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::time::Instant;

/// Field values that break naive parsers.
const TOKENS: &[&str] = &[
    "", "0", "-0", "-1", "1", "2", "3", "NaN", "nan", "inf", "-inf", "1e999", "-1e999", "1e-320", "4294967296",
    "18446744073709551616", "-9223372036854775809", "99999999", "0.5", "null", "true", "[]", "{}", "\"", "\\", ",", ",,",
    "\n", "\r\n", " ", "\t", "#", ":", "[", "]", "{", "}", "../x", "/abs", "é", "\u{0}", "P5", "P2", "65536", "100000",
];

#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Set(usize, u8),
    Insert(usize, Vec<u8>),
    Delete(usize, usize),
    Truncate(usize),
    Duplicate(usize, usize, usize),
    /// Replace the k-th field (text between separators) with a token.
    Field(usize, usize),
    /// Insert a token at a position.
    Token(usize, usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let pos = any::<usize>();
    prop_oneof![
        (pos.clone(), 1u8..=255).prop_map(|(p, b)| Mutation::Flip(p, b)),
        (pos.clone(), any::<u8>()).prop_map(|(p, b)| Mutation::Set(p, b)),
        (pos.clone(), proptest::collection::vec(any::<u8>(), 1..16)).prop_map(|(p, v)| Mutation::Insert(p, v)),
        (pos.clone(), 1usize..64).prop_map(|(p, n)| Mutation::Delete(p, n)),
        pos.clone().prop_map(Mutation::Truncate),
        (pos.clone(), 1usize..64, pos.clone()).prop_map(|(a, n, b)| Mutation::Duplicate(a, n, b)),
        (pos.clone(), 0..TOKENS.len()).prop_map(|(k, t)| Mutation::Field(k, t)),
        (pos.clone(), 0..TOKENS.len()).prop_map(|(p, t)| Mutation::Token(p, t)),
        (pos, 0..TOKENS.len()).prop_map(|(k, t)| Mutation::Field(k, t)),
    ]
}

fn is_sep(b: u8) -> bool {
    matches!(b, b',' | b'\n' | b' ' | b':' | b'[' | b']' | b'{' | b'}' | b'"' | b'\t')
}

fn apply(seed: &[u8], muts: &[Mutation]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for m in muts {
        let n = v.len().max(1);
        match m {
            Mutation::Flip(p, b) if !v.is_empty() => v[p % n] ^= b,
            Mutation::Set(p, b) if !v.is_empty() => v[p % n] = *b,
            Mutation::Insert(p, bytes) => {
                let at = p % (v.len() + 1);
                v.splice(at..at, bytes.iter().copied());
            }
            Mutation::Delete(p, k) if !v.is_empty() => {
                let at = p % n;
                let end = (at + k).min(v.len());
                v.drain(at..end);
            }
            Mutation::Truncate(p) => v.truncate(p % (v.len() + 1)),
            Mutation::Duplicate(a, k, b) if !v.is_empty() => {
                let at = a % n;
                let span: Vec<u8> = v[at..(at + k).min(v.len())].to_vec();
                let to = b % (v.len() + 1);
                v.splice(to..to, span);
            }
            Mutation::Field(k, t) => {
                // Field boundaries: positions just after a separator (and 0).
                let starts: Vec<usize> = std::iter::once(0).chain((0..v.len()).filter(|&i| is_sep(v[i])).map(|i| i + 1)).filter(|&i| i <= v.len()).collect();
                let s = starts[k % starts.len()];
                let e = (s..v.len()).find(|&i| is_sep(v[i])).unwrap_or(v.len());
                v.splice(s..e, TOKENS[*t].bytes());
            }
            Mutation::Token(p, t) => {
                let at = p % (v.len() + 1);
                v.splice(at..at, TOKENS[*t].bytes());
            }
            _ => {}
        }
    }
    v
}

/// Mutated versions of the seeds (one to five mutations each; the seeds themselves too).
fn inputs(seeds: Vec<Vec<u8>>) -> impl Strategy<Value = Vec<u8>> {
    (proptest::sample::select(seeds), proptest::collection::vec(mutation(), 0..6)).prop_map(|(s, m)| apply(&s, &m))
}

/// Cases per target: `VLOC_FUZZ_CASES`, else the target's bounded default.
fn cases(default: u32) -> u32 {
    std::env::var("VLOC_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Run `f` on mutated inputs: a panic is a crash (the run fails with the shrunk input), an
/// error must carry a message.
fn fuzz<S: Strategy>(name: &str, default_cases: u32, strategy: S, f: impl Fn(&S::Value) -> Result<(), String>)
where
    S::Value: std::fmt::Debug,
{
    let n = cases(default_cases);
    let t0 = Instant::now();
    let (execs, oks) = (std::cell::Cell::new(0u64), std::cell::Cell::new(0u64));
    let mut runner = TestRunner::new(Config { cases: n, failure_persistence: None, max_shrink_iters: 2000, ..Config::default() });
    let r = runner.run(&strategy, |input| {
        execs.set(execs.get() + 1);
        match std::panic::catch_unwind(AssertUnwindSafe(|| f(&input))) {
            Ok(Ok(())) => {
                oks.set(oks.get() + 1);
                Ok(())
            }
            Ok(Err(m)) if !m.trim().is_empty() => Ok(()),
            Ok(Err(_)) => Err(TestCaseError::fail("an error with an empty message")),
            Err(p) => {
                let msg = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
                Err(TestCaseError::fail(format!("panicked: {msg}")))
            }
        }
    });
    let crashes = u64::from(r.is_err());
    let (e, ok) = (execs.get(), oks.get());
    eprintln!("fuzz {name}: {n} cases, {e} executions (with shrinking): {ok} accepted, {} refused with a typed error, {crashes} crashes, {:.2} s", e - ok - crashes, t0.elapsed().as_secs_f64());
    if let Err(e) = r {
        panic!("fuzz target {name}: {e}");
    }
}

fn text(v: &[u8]) -> String {
    String::from_utf8_lossy(v).into_owned()
}

const POSES: &str = "image,x,y,z,yaw_deg\na.png,1,2,0,45\nb.png,-3.5,0.25,1.5,-179.9\n";
const POSES_DEPTH: &str = "image,x,y,z,yaw_deg,depth\na.png,1,2,0,45,a.depth.png\n";
const CAMERA: &str = r#"{"width": 16, "height": 12, "fx": 10.0, "fy": 10.0, "cx": 8.0, "cy": 6.0, "depth_scale": 0.001}"#;

#[test]
fn poses_csv_and_camera_json() {
    let d = tempfile::tempdir().unwrap();
    let seeds = vec![POSES.as_bytes().to_vec(), POSES_DEPTH.as_bytes().to_vec()];
    let strategy = (inputs(seeds), inputs(vec![CAMERA.as_bytes().to_vec()]), any::<bool>());
    fuzz("poses.csv + camera.json", 256, strategy, |(csv, cam, with_cam)| {
        std::fs::write(d.path().join("poses.csv"), csv).unwrap();
        let cp = d.path().join("camera.json");
        if *with_cam {
            std::fs::write(&cp, cam).unwrap();
        } else {
            let _ = std::fs::remove_file(&cp);
        }
        vloc::dataset::camera::Camera::parse(&text(cam), &cp).map_err(|e| e.to_string()).ok();
        vloc::dataset::PosedImageSet::load(d.path()).map(|_| ()).map_err(|e| e.to_string())
    });
}

#[test]
fn colmap_text() {
    let d = tempfile::tempdir().unwrap();
    let cams = vec![b"# comment\n1 SIMPLE_PINHOLE 16 12 10 8 6\n2 PINHOLE 640 480 500 500 320 240\n".to_vec()];
    let imgs = vec![b"1 0.5 0.5 -0.5 0.5 2 1.5 -1 1 a.png\n\n2 1 0 0 0 0 0 0 2 b.png\n1.0 2.0 -1\n".to_vec()];
    fuzz("COLMAP cameras.txt + images.txt", 256, (inputs(cams), inputs(imgs)), |(c, i)| {
        let (cp, ip) = (d.path().join("cameras.txt"), d.path().join("images.txt"));
        std::fs::write(&cp, c).unwrap();
        std::fs::write(&ip, i).unwrap();
        let a = vloc::dataset::colmap::read_cameras(&cp).map(|_| ()).map_err(|e| e.to_string());
        let b = vloc::dataset::colmap::read_images(&ip).map(|_| ()).map_err(|e| e.to_string());
        a.and(b)
    });
}

const YAML: &str = "image: m.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n";

#[test]
fn ros_yaml_and_pgm() {
    let d = tempfile::tempdir().unwrap();
    let mut p5 = b"P5\n# a comment\n4 3\n255\n".to_vec();
    p5.extend_from_slice(&[254, 254, 0, 254, 205, 254, 254, 0, 254, 254, 254, 254]);
    let mut p5_16 = b"P5 2 2 65535\n".to_vec();
    p5_16.extend_from_slice(&[0xff, 0xfe, 0, 0, 0x80, 0, 0xff, 0xff]);
    let p2 = b"P2\n3 2\n15\n0 15 7\n15 15 0\n".to_vec();
    let strategy = (inputs(vec![YAML.as_bytes().to_vec()]), inputs(vec![p5, p5_16, p2]));
    fuzz("ROS map YAML + PGM", 256, strategy, |(y, pgm)| {
        let _ = vloc::map::ros::parse_pgm(pgm);
        let _ = vloc::map::ros::parse_yaml(Path::new("m.yaml"), &text(y));
        std::fs::write(d.path().join("m.yaml"), y).unwrap();
        std::fs::write(d.path().join("m.pgm"), pgm).unwrap();
        vloc::map::StaticMap::load(&d.path().join("m.yaml")).map(|_| ()).map_err(|e| e.to_string())
    });
}

#[test]
fn habitat_episode_json() {
    let d = tempfile::tempdir().unwrap();
    let seed = serde_json::json!({
        "protocol": "ignet", "seed": 7, "max_steps": 200,
        "episodes": [{
            "episode_id": "0", "scene_id": "MAP01", "start_position": [1.0, 2.0, 0.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
            "goals": [{"position": [5.0, 2.0, 0.0], "radius": 8.0}],
            "info": {"geodesic_distance": 4.0, "euclidean_distance": 4.0, "difficulty": "easy"},
            "goal_yaw_deg": 90.0, "goal_image": "goal.png", "start_state": 3, "goal_state": 9
        }],
        "rejected_by_oracle": {"hard": 2}, "bin_edges_m": [15.0, 40.0, 80.0]
    });
    let seeds = vec![serde_json::to_vec_pretty(&seed).unwrap(), serde_json::to_vec(&seed).unwrap()];
    let p = d.path().join("episodes.json");
    fuzz("habitat episode JSON", 256, inputs(seeds), |b| {
        std::fs::write(&p, b).unwrap();
        vloc::eval::episodes::EpisodeSet::load(&p).map(|_| ()).map_err(|e| e.to_string())
    });
}

#[test]
fn zhu_transitions_json() {
    let d = tempfile::tempdir().unwrap();
    let seed = br#"{"location": [[0.0, 0.0], [0.5, 0.0], [0.5, 0.5]], "rotation": [0, 90, 180], "graph": [[1, -1, 2, 2], [-1, 0, 0, 2], [-1, -1, 0, 1]]}"#.to_vec();
    let p = d.path().join("zhu.json");
    fuzz("transitions (Zhu JSON) -> graph", 256, inputs(vec![seed]), |b| {
        std::fs::write(&p, b).unwrap();
        let (states, trans) = vloc::map::build::load_zhu_json(&p, 0.5).map_err(|e| e.to_string())?;
        let costs = vloc::map::build::ActionCosts::for_cell(0.5);
        vloc::map::build::from_transitions(&states, &trans, 4, &vloc::geometry::Action::IGNET, costs, None, "zhu.json").map(|_| ()).map_err(|e| e.to_string())
    });
}

/// A hand-made 2-cell export (the layout `vloc doom export` writes): meta.json, states.csv,
/// transitions.csv, the offline trajectories.
fn tiny_export(dir: &Path) -> [(String, Vec<u8>); 4] {
    let meta = serde_json::json!({
        "format": "vloc-doom-export/1", "wad": "freedoom2", "map": "MAP01", "cell_m": 1.0, "seed": 1,
        "static_map": "tiny", "units": "1 m = 32 map units",
        "grid": {"origin_x": 0.0, "origin_y": 0.0, "resolution": 1.0, "cols": 2, "rows": 1},
        "headings": 4,
        "counts": {"cells": 2, "states": 8, "edges": 2, "loc_images": 1, "grid_images": 8, "trajectories": 1, "positions": 1},
        "walkable_area_m2": 2.0, "seconds": {"total": 0.1}, "options": {"monsters": false}, "vizdoom_version": "1.3.2"
    });
    let mut s = String::from("state,col,row,heading,x,y,z,yaw_deg\n");
    let mut t = String::from("state,forward,backward,turn_left,turn_right\n");
    for c in 0..2 {
        for h in 0..4 {
            let id = c * 4 + h;
            s += &format!("{id},{c},0,{h},{c}.5,0.5,0,{}\n", 90 * h);
            let fwd = match (c, h) {
                (0, 0) => 4,
                (1, 2) => 2,
                _ => -1,
            };
            let bwd = match (c, h) {
                (1, 0) => 0,
                (0, 2) => 6,
                _ => -1,
            };
            t += &format!("{id},{fwd},{bwd},{},{}\n", c * 4 + (h + 1) % 4, c * 4 + (h + 3) % 4);
        }
    }
    let traj = "trajectory,step,image,x,y,z,yaw_deg,state,action\n0,0,traj/0000/0000.jpg,0.5,0.5,0,0,0,forward\n0,1,traj/0000/0001.jpg,1.5,0.5,0,0,4,\n";
    std::fs::create_dir_all(dir.join("offline")).unwrap();
    [
        ("meta.json".into(), serde_json::to_vec_pretty(&meta).unwrap()),
        ("states.csv".into(), s.into_bytes()),
        ("transitions.csv".into(), t.into_bytes()),
        ("offline/trajectories.csv".into(), traj.as_bytes().to_vec()),
    ]
}

#[test]
fn export_meta_states_and_transitions_table() {
    let d = tempfile::tempdir().unwrap();
    let files = tiny_export(d.path());
    for (name, bytes) in &files {
        std::fs::write(d.path().join(name), bytes).unwrap();
    }
    let e = vloc::dataset::export::ExportDir::open(d.path()).expect("the seed export opens");
    vloc::map::from_export(&e, &vloc::geometry::Action::IGNET).expect("the seed export's graph builds");
    // One file of the four mutated per case, the others as written.
    let seeds: Vec<Vec<u8>> = files.iter().map(|f| f.1.clone()).collect();
    let strategy = (0..files.len()).prop_flat_map(move |k| (Just(k), inputs(vec![seeds[k].clone()])));
    fuzz("export meta.json + states.csv + transitions.csv", 192, strategy, |(k, bytes)| {
        for (i, (name, orig)) in files.iter().enumerate() {
            std::fs::write(d.path().join(name), if i == *k { bytes } else { orig }).unwrap();
        }
        let e = vloc::dataset::export::ExportDir::open(d.path()).map_err(|e| e.to_string())?;
        e.trajectories().map_err(|e| e.to_string())?;
        vloc::map::from_export(&e, &vloc::geometry::Action::IGNET).map(|_| ()).map_err(|e| e.to_string())
    });
}

#[test]
fn index_meta_and_files() {
    let d = tempfile::tempdir().unwrap();
    let out = crate::index::saved_tiny_index(d.path());
    let mut files: Vec<(std::path::PathBuf, Vec<u8>)> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| {
            let b = std::fs::read(&p).unwrap();
            (p, b)
        })
        .collect();
    files.sort();
    assert!(files.iter().any(|(p, _)| p.ends_with("meta.json")), "{files:?}");
    let seeds: Vec<(usize, Vec<u8>)> = files.iter().enumerate().map(|(i, (_, b))| (i, b.clone())).collect();
    // Mostly meta.json (the structure), sometimes one of the data files.
    let meta = files.iter().position(|(p, _)| p.ends_with("meta.json")).unwrap();
    let n = files.len();
    let strategy = prop_oneof![3 => Just(meta), 1 => 0..n].prop_flat_map(move |k| (Just(k), inputs(vec![seeds[k].1.clone()])));
    fuzz("index meta.json + files", 64, strategy, |(k, bytes)| {
        for (i, (p, orig)) in files.iter().enumerate() {
            std::fs::write(p, if i == *k { bytes } else { orig }).unwrap();
        }
        vloc::index::read_meta(&out).map_err(|e| e.to_string())?;
        vloc::index::PlaceIndex::load(&out).map(|_| ()).map_err(|e| e.to_string())
    });
}

/// A safetensors file with its header JSON replaced (the 8-byte length fixed), so a mutated
/// header reaches the metadata checks instead of failing at the length.
fn with_header(file: &[u8], header: &[u8]) -> Vec<u8> {
    let n = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header);
    out.extend_from_slice(&file[8 + n..]);
    out
}

#[test]
fn checkpoint_safetensors_header() {
    let d = tempfile::tempdir().unwrap();
    let data = vloc::ignet::train::synthetic_data(16, 3, 10, 1);
    let cfg = vloc::ignet::TrainConfig { epochs: 1, ..vloc::ignet::TrainConfig::paper() };
    let trained = vloc::ignet::train(&data, &vloc::ignet::IgNetConfig::tiny(16), &cfg, &mut ()).unwrap();
    let p = d.path().join("ignet.safetensors");
    trained.save(&p).unwrap();
    let file = std::fs::read(&p).unwrap();
    vloc::ignet::IgNetPolicy::load(&p).expect("the seed checkpoint loads");
    let n = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let header = file[8..8 + n].to_vec();
    // The metadata values are JSON inside JSON: mutate them as text too, re-escaped.
    let strategy = prop_oneof![
        1 => inputs(vec![file.clone()]),
        3 => inputs(vec![header.clone()]).prop_map({
            let file = file.clone();
            move |h| with_header(&file, &h)
        }),
    ];
    fuzz("IG-Net checkpoint (safetensors header)", 128, strategy, |b| {
        std::fs::write(&p, b).unwrap();
        vloc::ignet::IgNetPolicy::load(&p).map(|_| ()).map_err(|e| e.to_string())
    });
}

fn encode(img: image::DynamicImage, f: image::ImageFormat) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, f).unwrap();
    out.into_inner()
}

/// Mutate the data of the k-th chunk of a PNG and write it back with a correct length and CRC.
fn mutate_png_chunk(png: &[u8], k: usize, muts: &[Mutation]) -> Vec<u8> {
    let mut chunks: Vec<(Vec<u8>, Vec<u8>)> = Vec::new();
    let mut i = 8;
    while i + 12 <= png.len() {
        let len = u32::from_be_bytes(png[i..i + 4].try_into().unwrap()) as usize;
        chunks.push((png[i + 4..i + 8].to_vec(), png[i + 8..i + 8 + len].to_vec()));
        i += 12 + len;
    }
    let k = k % chunks.len();
    chunks[k].1 = apply(&chunks[k].1, muts);
    let mut out = png[..8].to_vec();
    for (kind, data) in &chunks {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let mut c = flate2::Crc::new();
        c.update(kind);
        c.update(data);
        out.extend_from_slice(&c.sum().to_be_bytes());
    }
    out
}

#[test]
fn image_headers_and_data() {
    let rgb = image::RgbImage::from_fn(24, 16, |x, y| image::Rgb([(x * 10) as u8, (y * 15) as u8, (x ^ y) as u8]));
    let grey = image::GrayImage::from_fn(9, 7, |x, y| image::Luma([(x * y * 3) as u8]));
    let seeds = vec![
        encode(image::DynamicImage::ImageRgb8(rgb.clone()), image::ImageFormat::Png),
        encode(image::DynamicImage::ImageRgb8(rgb), image::ImageFormat::Jpeg),
        encode(image::DynamicImage::ImageLuma8(grey.clone()), image::ImageFormat::Jpeg),
        encode(image::DynamicImage::ImageLuma16(image::ImageBuffer::from_fn(9, 7, |x, _| image::Luma([x as u16 * 7000]))), image::ImageFormat::Png),
        encode(image::DynamicImage::ImageLuma8(grey), image::ImageFormat::Png),
    ];
    let pngs: Vec<Vec<u8>> = seeds.iter().filter(|s| s.starts_with(b"\x89PNG")).cloned().collect();
    // Byte-level mutations of a PNG mostly stop at the first bad CRC; the chunk-aware ones mutate
    // one chunk's data (or type) and recompute its CRC, so the decoder behind the checks is reached.
    let chunk_aware = (proptest::sample::select(pngs), any::<usize>(), proptest::collection::vec(mutation(), 1..4))
        .prop_map(|(png, k, muts)| mutate_png_chunk(&png, k, &muts));
    let strategy = prop_oneof![1 => inputs(seeds), 1 => chunk_aware];
    fuzz("PNG/JPEG decoding", 512, strategy, |b| {
        let _ = vloc::imageio::read_image_header(b, 1 << 20).map(|h| h.dimensions());
        vloc::imageio::decode_image_dynamic(b, 1 << 20).map(|_| ()).map_err(|e| e.to_string())
    });
}

/// The HTTP routes: JSON bodies, multipart bodies and query strings, mutated, against one
/// server on loopback. No answer may be a 5xx; 4xx answers carry the envelope.
#[test]
fn http_json_multipart_and_queries() {
    if !crate::server::weights_present() {
        return;
    }
    let s = crate::server::start(|cfg| {
        cfg.max_episodes = 4;
        cfg.body_limit = 1 << 20;
    });
    let c = crate::server::client();
    let good = crate::server::png(&crate::server::view(2));
    let b64 = crate::server::base64_png(&crate::server::view(2));
    let plan = vec![
        br#"{"from": {"pose": {"x": 0.5, "y": 0.5, "yaw_deg": 0}}, "to": {"pose": {"x": 4.5, "y": 2.5, "yaw_deg": 90}}}"#.to_vec(),
        br#"{"from": {"state": 0}, "to": {"state": 5}}"#.to_vec(),
    ];
    let episodes = vec![br#"{"goal": {"state": 3}, "replan_every": 5, "estimator": "top1"}"#.to_vec(), br#"{"goal": {"pose": {"x": 1.5, "y": 0.5, "yaw_deg": 180}}}"#.to_vec()];
    let mut multipart = b"--XyZ\r\nContent-Disposition: form-data; name=\"image\"; filename=\"q.png\"\r\nContent-Type: image/png\r\n\r\n".to_vec();
    multipart.extend_from_slice(&good);
    multipart.extend_from_slice(b"\r\n--XyZ\r\nContent-Disposition: form-data; name=\"last_action_ok\"\r\n\r\ntrue\r\n--XyZ--\r\n");
    let queries = vec![b"k=3&estimator=top1".to_vec(), b"k=5&estimator=consensus".to_vec()];
    let place = format!(r#"{{"from": {{"state": 0}}, "to": {{"image": "{b64}"}}}}"#).into_bytes();
    let plan_seeds = [plan, vec![place]].concat();
    let strategy = prop_oneof![
        (Just(0usize), inputs(plan_seeds)),
        (Just(1usize), inputs(episodes)),
        (Just(2usize), inputs(vec![multipart])),
        (Just(3usize), inputs(queries)),
    ];
    let ep: serde_json::Value = c.post(s.url("/episodes")).json(&serde_json::json!({"goal": {"state": 3}})).send().unwrap().json().unwrap();
    let step_url = s.url(&format!("/episodes/{}/step", ep["id"].as_str().unwrap()));
    fuzz("HTTP JSON bodies, multipart, query strings", 64, strategy, |(route, body)| {
        let req = match route {
            0 => c.post(s.url("/plan")).header("content-type", "application/json").body(body.clone()),
            1 => c.post(s.url("/episodes")).header("content-type", "application/json").body(body.clone()),
            2 => {
                // Alternate between /localize and an episode's step.
                let url = if body.len() % 2 == 0 { s.url("/localize") } else { step_url.clone() };
                c.post(url).header("content-type", "multipart/form-data; boundary=XyZ").body(body.clone())
            }
            _ => {
                let q: String = text(body).chars().filter(|c| !c.is_control() && *c != '#' && *c != ' ').collect();
                c.post(s.url(&format!("/localize?{q}"))).header("content-type", "image/png").body(good.clone())
            }
        };
        let r = match req.send() {
            Ok(r) => r,
            // A query the client itself cannot put in a URL never reaches the server.
            Err(e) if e.is_builder() => return Ok(()),
            Err(e) => panic!("route {route}: the request failed: {e}"),
        };
        let status = r.status().as_u16();
        let created = status == 201 && *route == 1;
        let body_text = r.text().unwrap();
        if created {
            // Keep the episode table from filling: delete what was created.
            let v: serde_json::Value = serde_json::from_str(&body_text).unwrap();
            c.delete(s.url(&format!("/episodes/{}", v["id"].as_str().unwrap()))).send().unwrap();
        }
        assert!(status < 500, "route {route}: {status} {body_text}");
        if status >= 400 {
            let v: serde_json::Value = serde_json::from_str(&body_text).unwrap_or_else(|e| panic!("route {route}: {status} without an envelope ({e}): {body_text}"));
            assert!(v["error"]["code"].is_string() && v["error"]["message"].is_string(), "{v}");
            // Counted as refused (the property held).
            return Err(format!("{status} {}", v["error"]["code"]));
        }
        Ok(())
    });
    // Still serving.
    assert_eq!(c.get(s.url("/healthz")).send().unwrap().status(), 200);
    let v: serde_json::Value = c.post(s.url("/localize")).header("content-type", "image/png").body(good).send().unwrap().json().unwrap();
    assert_eq!(v["state"], 2, "{v}");
}

#[test]
fn mrpt_gridmap() {
    let d = tempfile::tempdir().unwrap();
    let mut plain = vec![0x80 | 19u8];
    plain.extend_from_slice(b"COccupancyGridMap2D");
    plain.extend([3u8, 8]);
    plain.extend(3u32.to_le_bytes());
    plain.extend(2u32.to_le_bytes());
    for v in [-1.0f32, 1.0, 2.0, 4.0, 0.5] {
        plain.extend(v.to_le_bytes());
    }
    plain.extend([100u8, 156, 0, 30, 7, 200]);
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut gz, &plain).unwrap();
    let seeds = vec![plain, gz.finish().unwrap()];
    let p = d.path().join("m.gridmap");
    fuzz("MRPT .gridmap (plain and gzipped) -> ROS map", 256, inputs(seeds), |b| {
        std::fs::write(&p, b).unwrap();
        let g = vloc::map::mrpt::read_gridmap(&p).map_err(|e| e.to_string())?;
        let _ = (g.to_pgm(), g.yaml("m.pgm"));
        Ok(())
    });
}
