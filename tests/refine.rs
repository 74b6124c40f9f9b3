//! Pose refinement: synthetic warp round trip, missing-depth errors, a real Freedoom check
//! where no database pose is close enough, an RGB-D set with its own (non-Freedoom) camera,
//! what tilted queries do to the level-camera model, and a 7-Scenes-format directory imported
//! and localized end to end.

use image::{ImageBuffer, Luma, RgbImage};
use std::path::Path;
use std::process::Command;
use vloc::dataset::camera::Camera;
use vloc::dataset::synthetic::{self, SynthSpec};
use vloc::dataset::{PosedImage, PosedImageSet};
use vloc::geometry::Pose;
use vloc::index::{ModelInfo, PlaceIndex};
use vloc::localize::refine::{Depth, Intrinsics, RefineError, RefineParams, Refiner};
use vloc::localize::{Estimator, LocalizeError, Match};
use vloc::util::Classify;

/// The refine estimator's median on Freedoom MAP01 (1 image/m2, all 7,976 grid queries; README):
/// an RGB-D set with another camera must refine to within twice these.
const MAP01_MEDIAN_M: f64 = 0.324;
const MAP01_MEDIAN_DEG: f64 = 1.37;

fn intr() -> Intrinsics {
    Intrinsics::from_hfov(224, 224, 73.74f64.to_radians())
}

/// The synthetic room through intrinsics `k` (level camera), depth in metres.
fn view(pose: &Pose, k: &Intrinsics) -> (RgbImage, Depth) {
    let cam = Camera { width: k.width as u32, height: k.height as u32, fx: k.fx, fy: k.fy, cx: k.cx - 0.5, cy: k.cy - 0.5, depth_scale: 0.001 };
    let (img, m) = synthetic::render(pose, 0.0, 0.0, &cam);
    (img, Depth { w: k.width, h: k.height, m })
}

fn save_depth(d: &Depth, path: &Path) {
    let mm: Vec<u16> = d.m.iter().map(|m| (m * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
    ImageBuffer::<Luma<u16>, _>::from_raw(d.w as u32, d.h as u32, mm).unwrap().save(path).unwrap();
}

fn m(id: usize, pose: Pose) -> Match {
    Match { id, image: format!("{id}.png"), similarity: 0.9, pose }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn synthetic_index(entries: Vec<PosedImage>) -> PlaceIndex {
    let model = ModelInfo { name: "synthetic".into(), weights_sha256: String::new(), preprocessing: String::new() };
    let n = entries.len();
    PlaceIndex::from_parts(model, 1, vec![1.0; n], entries, None).unwrap()
}

/// The `k` database entries nearest `truth` in pose (1 rad of heading = 2 m), leaving out
/// those within 0.5 m and 5 deg: no candidate is already a good answer.
fn candidates(db: &[PosedImage], truth: &Pose, k: usize) -> Vec<Match> {
    let cost = |p: &Pose| p.planar_distance(truth) + 2.0 * p.yaw_error(truth);
    let mut c: Vec<(f64, usize)> = db
        .iter()
        .enumerate()
        .filter(|(_, e)| !(e.pose.distance(truth) <= 0.5 && e.pose.yaw_error(truth) <= 5f64.to_radians()))
        .map(|(i, e)| (cost(&e.pose), i))
        .collect();
    c.sort_by(|a, b| a.0.total_cmp(&b.0));
    c.iter().take(k).map(|&(_, i)| m(i, db[i].pose)).collect()
}

/// Refine every query of a synthetic set against its database with pose-nearest candidates:
/// the median (m, deg) errors of the refined poses and of the best candidate poses.
fn refine_set(r: &Refiner, db: &[PosedImage], queries: &PosedImageSet) -> ((f64, f64), f64) {
    let (mut t, mut y, mut nearest) = (Vec::new(), Vec::new(), Vec::new());
    for q in &queries.entries {
        let img = vloc::index::load_rgb(&queries.image_path(q)).unwrap();
        let ms = candidates(db, &q.pose, 10);
        nearest.push(ms.iter().map(|c| c.pose.distance(&q.pose)).fold(f64::INFINITY, f64::min));
        let p = r.refine(&img, &ms).unwrap().map_or(ms[0].pose, |o| o.pose);
        t.push(p.distance(&q.pose));
        y.push(p.yaw_error(&q.pose).to_degrees());
    }
    ((median(t), median(y)), median(nearest))
}

#[test]
fn synthetic_warp_round_trip_recovers_the_camera_shift() {
    // Database views with depth in a textured box room; queries displaced by up to 1.2 m and
    // 25 deg (and one on a 0.6 m higher floor, a coarse-grid eye-height value; 0.3 m, between
    // grid values, is NOT recovered with the default dz step: see docs/localization.md): the refined pose must land within 0.2 m / 2 deg (the alignment stops at 1/2 resolution; a backward move with a turn is the hardest).
    let d = tempfile::tempdir().unwrap();
    let k = intr();
    let db = [Pose::from_degrees(2.0, 3.0, 0.0, 0.0), Pose::from_degrees(6.0, 2.0, 0.0, 120.0)];
    let mut files = Vec::new();
    for (i, p) in db.iter().enumerate() {
        let (im, dep) = view(p, &k);
        im.save(d.path().join(format!("{i}.png"))).unwrap();
        save_depth(&dep, &d.path().join(format!("{i}.depth.png")));
        files.push((format!("{i}.png"), format!("{i}.depth.png")));
    }
    for simd in [true, false] {
        let r = Refiner::with_files(d.path().to_path_buf(), files.clone(), db.to_vec(), k, 0.001, RefineParams { simd, ..Default::default() });
        let cases = [
            (0, Pose::from_degrees(2.8, 3.4, 0.0, 12.0)),
            (0, Pose::from_degrees(1.3, 2.5, 0.0, -25.0)),
            (1, Pose::from_degrees(5.4, 2.9, 0.0, 135.0)),
            (1, Pose::from_degrees(6.3, 2.4, 0.6, 110.0)),
        ];
        for (id, truth) in cases {
            // The eye is 1.3 m above the pose's z: the z = 0.6 query looks from 0.6 m higher.
            let (qi, _) = view(&truth, &k);
            let out = r.refine(&qi, &[m(id, db[id])]).unwrap().expect("aligned");
            let (t, y) = (out.pose.distance(&truth), out.pose.yaw_error(&truth).to_degrees());
            assert!(t < 0.2 && y < 2.0, "simd {simd}: truth {truth}, got {} ({t:.3} m, {y:.2} deg, score {:.3})", out.pose, out.score);
            // Without refinement the answer would be the database pose.
            assert!(db[id].distance(&truth) > 0.5);
            assert!(out.score > 0.5, "{}", out.score);
        }
    }
}

#[test]
fn refine_without_depth_is_a_clear_error() {
    // An index whose database poses.csv has no depth column (an export from before depth).
    let d = tempfile::tempdir().unwrap();
    let db = d.path().join("loc");
    std::fs::create_dir_all(&db).unwrap();
    std::fs::write(db.join("poses.csv"), "image,x,y,z,yaw_deg\na.jpg,0,0,0,0\n").unwrap();
    let entries = vec![PosedImage { image: "a.jpg".into(), pose: Pose::new(0.0, 0.0, 0.0, 0.0), line: 0 }];
    let idx = synthetic_index(entries);
    let e = Refiner::open(&idx, Some(&db), RefineParams::default()).err().expect("no depth column");
    assert!(matches!(e, RefineError::NoDepth { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("poses.csv") && msg.contains("camera.json") && msg.contains("vloc doom export"), "{msg}");
    // A depth column without its camera file: the error names the file and what it holds.
    std::fs::write(db.join("poses.csv"), "image,x,y,z,yaw_deg,depth\na.jpg,0,0,0,0,a.png\n").unwrap();
    let msg = Refiner::open(&idx, Some(&db), RefineParams::default()).err().expect("no camera file").to_string();
    assert!(msg.contains("camera.json") && msg.contains("depth_scale") && msg.contains("fx"), "{msg}");
    // ... and a camera file with a bad field.
    std::fs::write(db.join("camera.json"), r#"{"width": 4, "height": 4, "hfov_deg": 60, "depth_scale": 0}"#).unwrap();
    let msg = Refiner::open(&idx, Some(&db), RefineParams::default()).err().expect("bad camera").to_string();
    assert!(msg.contains("camera.json") && msg.contains("'depth_scale'"), "{msg}");
    // No database recorded in the index and none given.
    assert!(matches!(Refiner::open(&idx, None, RefineParams::default()), Err(RefineError::NoDatabase)));
    // Parameters are checked.
    let bad = RefineParams { candidates: 0, ..Default::default() };
    assert!(matches!(Refiner::open(&idx, Some(&db), bad), Err(RefineError::Param { .. })));
    assert!(matches!(RefineParams::preset("fastest"), Err(RefineError::Param { .. })));
    // The estimator needs the image: a descriptor-only call says so.
    let e = LocalizeError::NeedsImage { what: "a descriptor only".into() };
    assert!(e.is_bad_input() && e.to_string().contains("refine"));
    assert_eq!("refine".parse::<Estimator>().unwrap(), Estimator::Refine);
}

#[test]
fn refine_beats_every_database_pose_on_real_freedoom_views() {
    // Freedoom MAP01 (60 cells, 4 walk images per m2, the shared export): grid-state queries,
    // candidates = the 5 database images nearest in pose, EXCLUDING any within 0.5 m and 5 deg
    // (so every database pose misses the 0.5 m / 5 deg band). Refinement must bring the median
    // under 0.3 m and 3 deg. The export's localization database reads its camera from the
    // camera.json the export writes.
    if !crate::fixtures::have_venv() {
        return;
    }
    let dir = crate::fixtures::nav_export();
    let cam = Camera::load(&dir.join("loc/camera.json")).unwrap();
    assert_eq!((cam.width, cam.height, cam.depth_scale), (224, 224, 0.001));
    assert!((cam.hfov_deg() - 73.74).abs() < 1e-6, "{cam:?}");
    let loc = PosedImageSet::load(&dir.join("loc")).unwrap();
    let grid = PosedImageSet::load(&dir.join("grid")).unwrap();
    let idx = synthetic_index(loc.entries.clone());
    let r = Refiner::open(&idx, Some(&dir.join("loc")), RefineParams { candidates: 5, ..Default::default() }).unwrap();
    let (mut refined, mut best_db) = (Vec::new(), Vec::new());
    for q in grid.entries.iter().step_by(grid.entries.len() / 12).take(12) {
        let img = vloc::index::load_rgb(&grid.image_path(q)).unwrap();
        let ms = candidates(&loc.entries, &q.pose, 5);
        best_db.push(ms[0].pose.distance(&q.pose));
        let out = r.refine(&img, &ms).unwrap();
        let p = out.map_or(ms[0].pose, |o| o.pose);
        refined.push((p.distance(&q.pose), p.yaw_error(&q.pose).to_degrees()));
    }
    let t = median(refined.iter().map(|e| e.0).collect());
    let y = median(refined.iter().map(|e| e.1).collect());
    assert!(t < 0.3 && y < 3.0, "refined median {t:.3} m, {y:.2} deg; errors {refined:?}");
    eprintln!("refined median {t:.3} m {y:.2} deg; nearest candidate median {:.3} m", median(best_db));
}

/// A 320x240 set, fx = fy = 260 (63 deg), principal point off centre.
fn synth_spec(pitch_deg: f64) -> SynthSpec {
    let camera = Camera { width: 320, height: 240, fx: 260.0, fy: 260.0, cx: 162.5, cy: 118.5, depth_scale: 0.001 };
    SynthSpec { camera, spacing_m: 1.5, headings: 8, queries: 16, seed: 3, query_pitch_deg: pitch_deg, query_roll_deg: 0.0 }
}

#[test]
fn an_rgbd_set_refines_with_its_own_camera() {
    // A set made with other intrinsics than Freedoom's (and a principal point off centre): the
    // refiner reads them from the set's camera.json. Pose-nearest candidates, none within
    // 0.5 m / 5 deg: the refined median must be within twice MAP01's, and the same set read
    // with Freedoom's camera (73.74 deg: fx 213 instead of 260) must do clearly worse in
    // position and worse in heading (the set's intrinsics are used, not assumed).
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("syn");
    synthetic::write_set(&out, &synth_spec(0.0)).unwrap();
    let db = PosedImageSet::load(&out.join("db")).unwrap();
    let queries = PosedImageSet::load(&out.join("queries")).unwrap();
    let idx = synthetic_index(db.entries.clone());
    let r = Refiner::open(&idx, Some(&out.join("db")), RefineParams::default()).unwrap();
    assert_eq!((r.intrinsics().width, r.intrinsics().fx, r.intrinsics().cx), (320, 260.0, 163.0));
    let ((t, y), nearest) = refine_set(&r, &db.entries, &queries);
    eprintln!("320x240 fx 260 set: refined median {t:.3} m, {y:.2} deg (nearest candidate {nearest:.2} m); MAP01 {MAP01_MEDIAN_M} m, {MAP01_MEDIAN_DEG} deg");
    assert!(nearest > 0.5, "{nearest}");
    assert!(t <= 2.0 * MAP01_MEDIAN_M && y <= 2.0 * MAP01_MEDIAN_DEG, "{t:.3} m, {y:.2} deg");

    Camera::from_hfov(320, 240, 73.74, 0.001).write(&out.join("db")).unwrap();
    let r = Refiner::open(&idx, Some(&out.join("db")), RefineParams::default()).unwrap();
    let ((tw, yw), _) = refine_set(&r, &db.entries, &queries);
    eprintln!("the same set read with Freedoom's 73.74 deg camera: {tw:.3} m, {yw:.2} deg");
    // Measured with the default search (150 coarse points, early exit at 0.6): 0.120 m / 2.44
    // deg with the set's camera, 0.303 m / 3.38 deg with Freedoom's.
    assert!(tw > 1.5 * t && yw > 1.2 * y, "right camera {t:.3} m {y:.2} deg, wrong {tw:.3} m {yw:.2} deg");
}

#[test]
fn tilted_queries_break_the_level_camera_model() {
    // The motion model assumes level cameras. Queries pitched by 8 deg against a level database
    // (everything else as above) refine clearly worse: the failure the documentation states.
    let d = tempfile::tempdir().unwrap();
    let (level, tilted) = (d.path().join("level"), d.path().join("tilted"));
    synthetic::write_set(&level, &synth_spec(0.0)).unwrap();
    synthetic::write_set(&tilted, &synth_spec(8.0)).unwrap();
    let db = PosedImageSet::load(&level.join("db")).unwrap();
    let idx = synthetic_index(db.entries.clone());
    let r = Refiner::open(&idx, Some(&level.join("db")), RefineParams::default()).unwrap();
    let ((t0, y0), _) = refine_set(&r, &db.entries, &PosedImageSet::load(&level.join("queries")).unwrap());
    let ((t8, y8), _) = refine_set(&r, &db.entries, &PosedImageSet::load(&tilted.join("queries")).unwrap());
    eprintln!("level queries {t0:.3} m {y0:.2} deg; pitched 8 deg {t8:.3} m {y8:.2} deg");
    assert!(t8 > 2.0 * t0 && t8 > t0 + 0.1, "level {t0:.3} m, pitched {t8:.3} m");
}

fn vloc(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_vloc")).args(args).output().expect("run vloc")
}

/// A 7-Scenes scene directory rendered from the synthetic room: `seq-01` (database frames on
/// a grid, 8 headings) and `seq-02` (query frames), 640x480 colour, 16-bit depth in mm with
/// 65535 where unknown, camera-to-world pose files in a y-down world (KinectFusion's), split files.
fn seven_scenes_dir(dir: &Path) -> Vec<Pose> {
    let cam = Camera { width: 640, height: 480, fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0, depth_scale: 0.001 };
    let write_frame = |seq: &str, n: usize, p: &Pose| {
        let sd = dir.join(seq);
        std::fs::create_dir_all(&sd).unwrap();
        let (img, depth) = synthetic::render(p, 0.0, 0.0, &cam);
        img.save(sd.join(format!("frame-{n:06}.color.png"))).unwrap();
        // Unknown depth is 65535 in 7-Scenes: here the top rows (a sensor's dead band).
        let mm: Vec<u16> = depth.iter().enumerate().map(|(i, m)| if i < 640 * 8 { u16::MAX } else { (m * 1000.0).round() as u16 }).collect();
        ImageBuffer::<Luma<u16>, _>::from_raw(640, 480, mm).unwrap().save(sd.join(format!("frame-{n:06}.depth.png"))).unwrap();
        // vloc world (z up) -> y-down world: (x, y, z) -> (x, -z, y). Camera axes in vloc's
        // world: right (s, -c, 0), down (0, 0, -1), forward (c, s, 0); the eye 1.3 m up.
        let (s, c) = p.yaw.sin_cos();
        let to7 = |v: [f64; 3]| [v[0], -v[2], v[1]];
        let (right, down, fwd) = (to7([s, -c, 0.0]), to7([0.0, 0.0, -1.0]), to7([c, s, 0.0]));
        let eye = to7([p.x, p.y, p.z + synthetic::EYE_M]);
        let rows: String = (0..3).map(|i| format!("{:.9}\t{:.9}\t{:.9}\t{:.9}\n", right[i], down[i], fwd[i], eye[i])).collect();
        std::fs::write(sd.join(format!("frame-{n:06}.pose.txt")), rows + "0\t0\t0\t1\n").unwrap();
    };
    let mut n = 0;
    for x in [1.0, 2.5, 4.0, 5.5, 7.0] {
        for y in [1.0, 2.5, 4.0] {
            if synthetic::pillar_distance(x, y) < 0.3 {
                continue;
            }
            for k in 0..8 {
                write_frame("seq-01", n, &Pose::from_degrees(x, y, 0.0, 45.0 * k as f64));
                n += 1;
            }
        }
    }
    let queries = [
        (2.2, 2.0, 20.0), (3.4, 4.1, 100.0), (5.6, 1.9, -60.0), (6.0, 4.0, 170.0), (4.6, 3.0, -140.0),
        (2.9, 3.3, 55.0), (1.7, 3.6, -100.0), (6.6, 2.8, 75.0), (4.9, 4.6, -20.0), (3.8, 1.8, 145.0),
    ];
    let queries: Vec<Pose> = queries.iter().map(|&(x, y, yaw)| Pose::from_degrees(x, y, 0.0, yaw)).collect();
    for (i, q) in queries.iter().enumerate() {
        write_frame("seq-02", i, q);
    }
    std::fs::write(dir.join("TrainSplit.txt"), "sequence1\n").unwrap();
    std::fs::write(dir.join("TestSplit.txt"), "sequence2\n").unwrap();
    queries
}

#[test]
fn seven_scenes_format_imports_and_localizes_end_to_end() {
    let d = tempfile::tempdir().unwrap();
    let scene = d.path().join("room");
    let truth = seven_scenes_dir(&scene);
    let (db, q) = (d.path().join("db"), d.path().join("queries"));
    for (split, out) in [("train", &db), ("test", &q)] {
        let o = vloc(&["dataset", "import-7scenes", scene.to_str().unwrap(), "--split", split, "--out", out.to_str().unwrap(), "--json"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        // The up axis found from the cameras is the y-down world's -y; the cameras are level.
        assert!((rep["up"][1].as_f64().unwrap() + 1.0).abs() < 1e-9, "{rep}");
        assert!(rep["pitch_deg_max"].as_f64().unwrap() < 1e-6 && rep["roll_deg_max"].as_f64().unwrap() < 1e-6, "{rep}");
    }
    // An RGB-D set: 15 positions x 8 headings, depth 0 where 7-Scenes had 65535, the dataset's camera.
    let (set, check) = PosedImageSet::check(&db).unwrap();
    assert_eq!(set.entries.len(), 120);
    let cam = check.camera.expect("camera.json");
    assert_eq!((cam.width, cam.height, cam.fx, cam.cx, cam.depth_scale), (640, 480, 585.0, 320.0, 0.001));
    let d0 = image::open(set.depth_path(&set.entries[0]).unwrap()).unwrap().into_luma16();
    assert_eq!((d0.get_pixel(5, 0)[0], d0.get_pixel(5, 7)[0]), (0, 0));
    assert!(d0.get_pixel(5, 400)[0] > 0);
    // Poses back in vloc's frame (x, y on the floor, z up): the query set's ground truth.
    let qs = PosedImageSet::load(&q).unwrap();
    for (e, t) in qs.entries.iter().zip(&truth) {
        assert!(e.pose.planar_distance(t) < 1e-6 && e.pose.yaw_error(t) < 1e-6 && (e.pose.z - synthetic::EYE_M).abs() < 1e-6, "{} vs {t}", e.pose);
    }
    // Bad input: an existing output, a split file that is missing.
    let again = vloc(&["dataset", "import-7scenes", scene.to_str().unwrap(), "--out", db.to_str().unwrap()]);
    assert_eq!(again.status.code(), Some(2));
    std::fs::remove_file(scene.join("TestSplit.txt")).unwrap();
    let o = vloc(&["dataset", "import-7scenes", scene.to_str().unwrap(), "--split", "test", "--out", d.path().join("x").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("TestSplit.txt"));

    // Localize end to end: index the database, evaluate the queries with the refine estimator.
    if !crate::fixtures::have_weights() {
        return;
    }
    let index = d.path().join("index");
    let o = vloc(&["index", "build", "--images", db.to_str().unwrap(), "--out", index.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = vloc(&["eval", "localization", "--index", index.to_str().unwrap(), "--queries", q.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let acc = rep["accuracy"].as_array().unwrap();
    let get = |name: &str| acc.iter().find(|a| a["estimator"] == name).unwrap_or_else(|| panic!("no {name} in {rep}"));
    let (refine, top1) = (get("refine"), get("top1"));
    let med = |a: &serde_json::Value| (a["median_translation_m"].as_f64().unwrap_or(f64::INFINITY), a["median_yaw_deg"].as_f64().unwrap_or(f64::INFINITY));
    eprintln!("7-Scenes-format set: refine median {:?} (top1 {:?})", med(refine), med(top1));
    // 10 queries in a bare room: a sanity bound (the figures are in docs/localization.md).
    assert!(med(refine).0 < 0.5 && med(refine).1 < 10.0 && med(refine).0 < med(top1).0 && med(refine).1 < med(top1).1, "{rep}");
}
