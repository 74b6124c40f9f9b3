//! The `vloc` binary end to end: exit codes and messages of the dataset commands.

use std::path::Path;

use crate::fixtures::vloc;

fn posed_set(dir: &Path, rows: &str) {
    std::fs::create_dir_all(dir).unwrap();
    image::RgbImage::from_pixel(16, 12, image::Rgb([10, 200, 30])).save(dir.join("a.png")).unwrap();
    std::fs::write(dir.join("poses.csv"), format!("image,x,y,z,yaw_deg\n{rows}")).unwrap();
}

#[test]
fn dataset_check_ok_and_json() {
    let d = tempfile::tempdir().unwrap();
    posed_set(d.path(), "a.png,1,2,0,45\n");
    let out = vloc(&["dataset", "check", d.path().to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["images"], 1);
    assert_eq!(v["max_width"], 16);
}

#[test]
fn dataset_check_bad_input_exits_2_naming_the_problem() {
    let d = tempfile::tempdir().unwrap();
    posed_set(d.path(), "a.png,1,2,0,45\nnope.jpg,1,2,0,inf\n");
    let out = vloc(&["dataset", "check", d.path().to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("poses.csv:3") && err.contains("yaw_deg"), "{err}");

    posed_set(d.path(), "a.png,1,2,0,45\nnope.jpg,1,2,0,5\n");
    let out = vloc(&["dataset", "check", d.path().to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.jpg"));

    let out = vloc(&["dataset", "check", d.path().join("absent").to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("poses.csv"));
}

#[test]
fn usage_errors_exit_2() {
    let out = vloc(&["dataset", "frobnicate"]);
    assert_eq!(out.status.code(), Some(2));
    let out = vloc(&["--version"]);
    assert!(out.status.success());
}

#[test]
fn import_colmap_via_cli() {
    let d = tempfile::tempdir().unwrap();
    let sparse = d.path().join("sparse");
    std::fs::create_dir_all(&sparse).unwrap();
    std::fs::write(sparse.join("cameras.txt"), "1 SIMPLE_PINHOLE 16 12 10 8 6\n").unwrap();
    // Camera at C = (1, 2, 1.5) looking along +x (see src/dataset/colmap.rs tests for the derivation).
    std::fs::write(sparse.join("images.txt"), "1 0.5 0.5 -0.5 0.5 2 1.5 -1 1 a.png\n\n").unwrap();
    let imgs = d.path().join("imgs");
    posed_set(&imgs, "");
    let out_dir = d.path().join("out");
    let out = vloc(&[
        "dataset", "import-colmap", sparse.to_str().unwrap(),
        "--images", imgs.to_str().unwrap(), "--out", out_dir.to_str().unwrap(), "--up", "z",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let csv = std::fs::read_to_string(out_dir.join("poses.csv")).unwrap();
    assert_eq!(csv.lines().nth(1).unwrap(), "a.png,1,2,1.5,0");
    // Importing over an existing output is refused (exit 2) and leaves it intact.
    let again = vloc(&[
        "dataset", "import-colmap", sparse.to_str().unwrap(),
        "--images", imgs.to_str().unwrap(), "--out", out_dir.to_str().unwrap(),
    ]);
    assert_eq!(again.status.code(), Some(2));
    assert_eq!(std::fs::read_to_string(out_dir.join("poses.csv")).unwrap(), csv);
}

#[test]
fn train_vgm_refuses_bad_settings_before_reading_anything() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().to_str().unwrap();
    let out = vloc(&["train", "vgm", "--data", data, "--out", "m.safetensors", "--th", "1.5"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--th 1.5"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = vloc(&["train", "vgm", "--data", data, "--out", "m.pt"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--out m.pt"));
    let out = vloc(&["train", "vgm", "--data", data, "--out", "m.safetensors", "--width", "30", "--heads", "4"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--width 30"));
}
