//! IG-Net: the embedding cache, `vloc train ignet` end to end on a small Freedoom
//! export, and the agent loading the checkpoint it writes.

use crate::fixtures::{have_venv, shared};
use image::RgbImage;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use vloc::agents::{Agent, Goal, Percept};
use vloc::features::{FeatureError, FeatureExtractor};
use vloc::ignet::cache::{cache_path, embeddings};
use vloc::ignet::{IgNetAgent, IgNetAgentOptions};

/// A deterministic stand-in encoder: the mean colour and the size of the image, counting the
/// images it embeds.
struct MeanColour {
    sha: String,
    calls: AtomicUsize,
}

impl FeatureExtractor for MeanColour {
    fn name(&self) -> &str {
        "mean-colour"
    }
    fn dim(&self) -> usize {
        4
    }
    fn preprocessing(&self) -> String {
        "none".into()
    }
    fn weights_sha256(&self) -> &str {
        &self.sha
    }
    fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, FeatureError> {
        self.calls.fetch_add(images.len(), Ordering::SeqCst);
        Ok(images
            .iter()
            .map(|im| {
                let n = (im.width() * im.height()) as f32;
                let mut v = vec![0f32; 4];
                for p in im.pixels() {
                    for c in 0..3 {
                        v[c] += p[c] as f32 / n;
                    }
                }
                v[3] = im.width() as f32;
                v
            })
            .collect())
    }
}

fn encoder(sha: &str) -> MeanColour {
    MeanColour { sha: sha.into(), calls: AtomicUsize::new(0) }
}

fn save(dir: &Path, name: &str, rgb: [u8; 3], w: u32) {
    RgbImage::from_pixel(w, 4, image::Rgb(rgb)).save(dir.join(name)).unwrap();
}

#[test]
fn cache_round_trip_dedup_and_invalidation() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path();
    save(root, "a.png", [10, 20, 30], 4);
    save(root, "b.png", [200, 0, 0], 4);
    // c.png has the same bytes as a.png: embedded once.
    std::fs::copy(root.join("a.png"), root.join("c.png")).unwrap();
    let images: Vec<String> = ["a.png", "b.png", "c.png"].map(String::from).to_vec();

    let enc = encoder("1111aaaa2222bbbb");
    let first = embeddings(root, &images, &enc, false).unwrap();
    assert!(!first.from_cache);
    assert_eq!(enc.calls.load(Ordering::SeqCst), 2, "identical files are embedded once");
    assert_eq!(first.path, cache_path(root, "mean-colour", "1111aaaa2222bbbb"));
    assert!(first.path.ends_with("cache/ignet-embeddings-mean-colour-1111aaaa2222.safetensors"));
    assert_eq!(first.row(0), first.row(2));
    assert!((first.row(1)[0] - 200.0).abs() < 1e-4 && (first.row(0)[2] - 30.0).abs() < 1e-4);

    // Round trip: the same request reads the file and runs no encoder.
    let enc2 = encoder("1111aaaa2222bbbb");
    let again = embeddings(root, &images, &enc2, false).unwrap();
    assert!(again.from_cache);
    assert_eq!(enc2.calls.load(Ordering::SeqCst), 0);
    assert_eq!(again.data, first.data);

    // Other weights: another file, computed.
    let other = encoder("9999");
    assert!(!embeddings(root, &images, &other, false).unwrap().from_cache);

    // A re-rendered image invalidates the cache, and the new value is used.
    save(root, "b.png", [0, 100, 0], 4);
    let enc3 = encoder("1111aaaa2222bbbb");
    let changed = embeddings(root, &images, &enc3, false).unwrap();
    assert!(!changed.from_cache);
    assert!((changed.row(1)[1] - 100.0).abs() < 1e-4);

    // A different image list (reordered) invalidates too.
    let reordered: Vec<String> = ["b.png", "a.png", "c.png"].map(String::from).to_vec();
    let r = embeddings(root, &reordered, &encoder("1111aaaa2222bbbb"), false).unwrap();
    assert!(!r.from_cache);
    assert_eq!(r.row(0), changed.row(1));

    // A corrupted cache file is rebuilt, not trusted.
    std::fs::write(&r.path, b"garbage").unwrap();
    let rebuilt = embeddings(root, &reordered, &encoder("1111aaaa2222bbbb"), false).unwrap();
    assert!(!rebuilt.from_cache);
    assert_eq!(rebuilt.data, r.data);
    // Nothing but cache files in the cache directory (atomic writes leave no temp files).
    for e in std::fs::read_dir(root.join("cache")).unwrap() {
        let n = e.unwrap().file_name().into_string().unwrap();
        assert!(n.starts_with("ignet-embeddings-") && n.ends_with(".safetensors"), "{n}");
    }

    // A missing image is a clear error naming it.
    let missing: Vec<String> = vec!["a.png".into(), "nope.png".into()];
    let e = embeddings(root, &missing, &encoder("1"), false).err().unwrap().to_string();
    assert!(e.contains("nope.png"), "{e}");
}

pub(crate) fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

use crate::fixtures::vloc;

/// `vloc train ignet` on the small shared export (4 trajectories, 10 posed images, the real
/// EfficientNet-Lite0 encoder, 3 epochs): the checkpoint and its losses.csv / losses.png are written;
/// the second run reads the embedding cache; the agent loads the checkpoint and acts by argmax,
/// deterministically.
#[test]
fn train_cli_writes_checkpoint_and_curves_and_the_agent_acts() {
    if !have_venv() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("export");
    copy_dir(shared(), &data);
    let out = d.path().join("models/ignet-small.safetensors");
    let args = ["train", "ignet", "--data", data.to_str().unwrap(), "--out", out.to_str().unwrap(), "--epochs", "3", "--seed", "2"];
    let o = vloc(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("and cached in"), "{err}");
    assert!(out.is_file());
    let csv = std::fs::read_to_string(d.path().join("models/ignet-small.losses.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], "epoch,total,action,relative,absolute,distance,local_path,global_path");
    assert_eq!(lines.len(), 4, "{csv}");
    for l in &lines[1..] {
        let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
        assert_eq!(v.len(), 8);
        assert!(v[1..].iter().all(|x| x.is_finite() && *x >= 0.0), "{l}");
    }
    let png = image::open(d.path().join("models/ignet-small.losses.png")).unwrap();
    assert!(png.width() > 100);

    // Second run: the embeddings come from the cache.
    let o = vloc(&args);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("read from"));

    // The agent: argmax is deterministic, two agents agree, arrival follows the distance head.
    let ex = vloc::dataset::export::ExportDir::open(&data).unwrap();
    let trajs = ex.trajectories().unwrap();
    let img = |rel: &str| image::open(data.join("offline").join(rel)).unwrap().to_rgb8();
    let goal = img(&trajs[0].goal().image);
    let obs: Vec<RgbImage> = trajs[0].steps.iter().take(3).map(|s| img(&s.image)).collect();
    let run = |stop: f64| -> (Vec<vloc::Action>, Vec<bool>) {
        let mut a = IgNetAgent::load(&out, IgNetAgentOptions { stop_distance_m: stop, ..Default::default() }).unwrap();
        assert_eq!(a.name(), "ignet-small");
        a.reset(&Goal { image: &goal, state_pose: None }).unwrap();
        assert!(!a.declares_arrival(), "no arrival before the first step");
        let mut acts = Vec::new();
        let mut arrived = Vec::new();
        for o in obs.iter().chain(obs.iter()) {
            acts.push(a.act(&Percept { image: o, moved: true }).unwrap());
            let d = a.predicted_distance_m().expect("path-length checkpoint predicts metres");
            assert_eq!(a.declares_arrival(), d <= stop);
            arrived.push(a.declares_arrival());
        }
        (acts, arrived)
    };
    let (a1, _) = run(4.0);
    let (a2, _) = run(4.0);
    assert_eq!(a1, a2);
    // The same observation gives the same action (memo and argmax).
    assert_eq!(a1[..3], a1[3..]);
    let (_, far) = run(1e9);
    assert!(far.iter().all(|&x| x), "every step is within a huge stop distance");

    // The agent kind names the training settings: this checkpoint (the defaults) is IG-Net, not
    // IG-Net without the auxiliary losses or with position noise; each refusal names both.
    let env = format!("grid:{}", data.display());
    for (kind, needle) in [("ignet-noaux", "ignet-noaux is IG-Net without the auxiliary losses"), ("ignet-noise0.2", "--pos-noise 0.2")] {
        let agent = format!("{kind}:{}", out.display());
        let rep = d.path().join("rep");
        let o = vloc(&["eval", "nav", "--env", &env, "--protocol", "ignet", "--agents", &agent, "--episodes", "1", "--bin-edges", "2,4,6", "--out", rep.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{kind}: {err}");
        assert!(err.contains("was trained with the defaults") && err.contains(needle), "{kind}: {err}");
        assert!(!rep.exists());
    }

    // A bad dataset directory: exit 2, naming the file.
    let o = vloc(&["train", "ignet", "--data", d.path().to_str().unwrap(), "--out", out.to_str().unwrap(), "--epochs", "1"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("meta.json"), "{err}");
}
