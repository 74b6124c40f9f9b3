//! Pose refinement (the 0.5 m / 10 deg bar): synthetic warp round trip, missing-depth
//! errors, and a real Freedoom check where no database pose is close enough.

use image::{ImageBuffer, Luma};
use std::path::Path;
use vloc::dataset::PosedImage;
use vloc::geometry::Pose;
use vloc::index::{ModelInfo, PlaceIndex};
use vloc::localize::refine::{synthetic_room_view, Depth, Intrinsics, RefineError, RefineParams, Refiner};
use vloc::localize::{Estimator, LocalizeError, Match};
use vloc::util::Classify;

fn intr() -> Intrinsics {
    Intrinsics::from_hfov(224, 224, 73.74f64.to_radians())
}

fn save_depth(d: &Depth, path: &Path) {
    let mm: Vec<u16> = d.m.iter().map(|m| (m * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
    ImageBuffer::<Luma<u16>, _>::from_raw(d.w as u32, d.h as u32, mm).unwrap().save(path).unwrap();
}

fn m(id: usize, pose: Pose) -> Match {
    Match { id, image: format!("{id}.png"), similarity: 0.9, pose }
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
        let (im, dep) = synthetic_room_view(p, &k);
        im.save(d.path().join(format!("{i}.png"))).unwrap();
        save_depth(&dep, &d.path().join(format!("{i}.depth.png")));
        files.push((format!("{i}.png"), format!("{i}.depth.png")));
    }
    let r = Refiner::with_files(d.path().to_path_buf(), files, db.to_vec(), k, 0.001, RefineParams::default());
    let cases = [
        (0, Pose::from_degrees(2.8, 3.4, 0.0, 12.0)),
        (0, Pose::from_degrees(1.3, 2.5, 0.0, -25.0)),
        (1, Pose::from_degrees(5.4, 2.9, 0.0, 135.0)),
        (1, Pose::from_degrees(6.3, 2.4, 0.6, 110.0)),
    ];
    for (id, truth) in cases {
        // The eye is 1.3 m above the pose's z: the z = 0.6 query looks from 0.6 m higher.
        let (qi, _) = synthetic_room_view(&truth, &k);
        let out = r.refine(&qi, &[m(id, db[id])]).unwrap().expect("aligned");
        let (t, y) = (out.pose.distance(&truth), out.pose.yaw_error(&truth).to_degrees());
        assert!(t < 0.2 && y < 2.0, "truth {truth}, got {} ({t:.3} m, {y:.2} deg, score {:.3})", out.pose, out.score);
        // Without refinement the answer would be the database pose.
        assert!(db[id].distance(&truth) > 0.5);
        assert!(out.score > 0.5, "{}", out.score);
    }
}

#[test]
fn refine_without_depth_is_a_clear_error() {
    // An index whose database poses.csv has no depth column (an export from before depth).
    let d = tempfile::tempdir().unwrap();
    let db = d.path().join("loc");
    std::fs::create_dir_all(&db).unwrap();
    std::fs::write(db.join("poses.csv"), "image,x,y,z,yaw_deg\na.jpg,0,0,0,0\n").unwrap();
    let model = ModelInfo { name: "synthetic".into(), weights_sha256: String::new(), preprocessing: String::new() };
    let entries = vec![PosedImage { image: "a.jpg".into(), pose: Pose::new(0.0, 0.0, 0.0, 0.0), line: 0 }];
    let idx = PlaceIndex::from_parts(model, 4, vec![1.0, 0.0, 0.0, 0.0], entries, None).unwrap();
    let e = Refiner::open(&idx, Some(&db), RefineParams::default()).err().expect("no depth column");
    assert!(matches!(e, RefineError::NoDepth { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("poses.csv") && msg.contains("vloc doom export"), "{msg}");
    // No database recorded in the index and none given.
    assert!(matches!(Refiner::open(&idx, None, RefineParams::default()), Err(RefineError::NoDatabase)));
    // Parameters are checked.
    let bad = RefineParams { candidates: 0, ..Default::default() };
    assert!(matches!(Refiner::open(&idx, Some(&db), bad), Err(RefineError::Param { .. })));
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
    // under 0.3 m and 3 deg.
    if !crate::fixtures::have_venv() {
        return;
    }
    let dir = crate::fixtures::nav_export();
    let loc = vloc::dataset::PosedImageSet::load(&dir.join("loc")).unwrap();
    let grid = vloc::dataset::PosedImageSet::load(&dir.join("grid")).unwrap();
    let model = ModelInfo { name: "synthetic".into(), weights_sha256: String::new(), preprocessing: String::new() };
    let n = loc.entries.len();
    let idx = PlaceIndex::from_parts(model, 1, vec![1.0; n], loc.entries.clone(), None).unwrap();
    let r = Refiner::open(&idx, Some(&dir.join("loc")), RefineParams { candidates: 5, ..Default::default() }).unwrap();
    let (mut refined, mut best_db) = (Vec::new(), Vec::new());
    for q in grid.entries.iter().step_by(grid.entries.len() / 12).take(12) {
        let img = vloc::index::load_rgb(&grid.image_path(q)).unwrap();
        let cost = |p: &Pose| p.planar_distance(&q.pose) + 2.0 * p.yaw_error(&q.pose);
        let mut cands: Vec<(f64, usize)> = loc
            .entries
            .iter()
            .enumerate()
            .filter(|(_, e)| !(e.pose.distance(&q.pose) <= 0.5 && e.pose.yaw_error(&q.pose) <= 5f64.to_radians()))
            .map(|(i, e)| (cost(&e.pose), i))
            .collect();
        cands.sort_by(|a, b| a.0.total_cmp(&b.0));
        let ms: Vec<Match> = cands.iter().take(5).map(|&(_, i)| m(i, loc.entries[i].pose)).collect();
        best_db.push(ms[0].pose.distance(&q.pose));
        let out = r.refine(&img, &ms).unwrap();
        let p = out.map_or(ms[0].pose, |o| o.pose);
        refined.push((p.distance(&q.pose), p.yaw_error(&q.pose).to_degrees()));
    }
    let med = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let t = med(refined.iter().map(|e| e.0).collect());
    let y = med(refined.iter().map(|e| e.1).collect());
    assert!(t < 0.3 && y < 3.0, "refined median {t:.3} m, {y:.2} deg; errors {refined:?}");
    eprintln!("refined median {t:.3} m {y:.2} deg; nearest candidate median {:.3} m", med(best_db));
}
