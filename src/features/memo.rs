//! An extractor that remembers its descriptors by image content, shared by every user of one
//! model in a process (the agents of a comparison run).
//!
//! Why: the grid environment shows one image per state, and every agent of a run starts from
//! the same start views and is given the same goal images; IG-Net, VGM and the LB's localizer
//! all embed with the same frozen EfficientNet-Lite0. One forward pass per distinct image then
//! serves them all. The descriptors are those of the wrapped extractor, bit for bit (a miss runs
//! it; a hit returns what it returned).

use super::{FeatureError, FeatureExtractor};
use image::RgbImage;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// A fast 64-bit fingerprint of an image (size + pixels): equal renders give equal keys.
pub fn image_fingerprint(img: &RgbImage) -> u64 {
    const K: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut h = (img.width() as u64) << 32 | img.height() as u64;
    let raw = img.as_raw();
    let mut chunks = raw.chunks_exact(8);
    for c in &mut chunks {
        let w = u64::from_le_bytes(c.try_into().expect("8 bytes"));
        h = (h ^ w).wrapping_mul(K).rotate_left(29);
    }
    for &b in chunks.remainder() {
        h = (h ^ b as u64).wrapping_mul(K).rotate_left(29);
    }
    h ^ (h >> 31)
}

struct Inner {
    extractor: Box<dyn FeatureExtractor>,
    memo: Mutex<HashMap<u64, Arc<[f32]>>>,
    capacity: usize,
    hits: AtomicU64,
    misses: AtomicU64,
}

/// A shared, memoizing handle on an extractor (clones share the memo). At `capacity`
/// descriptors the memo is emptied rather than grown without bound.
#[derive(Clone)]
pub struct Memoized(Arc<Inner>);

impl Memoized {
    /// Descriptors kept by default: the 65,884 grid states of a 16,000-cell map at 1280-d are
    /// 337 MB; past this many the memo starts again.
    pub const DEFAULT_CAPACITY: usize = 65_536;

    pub fn new(extractor: Box<dyn FeatureExtractor>) -> Self {
        Self::with_capacity(extractor, Self::DEFAULT_CAPACITY)
    }

    pub fn with_capacity(extractor: Box<dyn FeatureExtractor>, capacity: usize) -> Self {
        Memoized(Arc::new(Inner { extractor, memo: Mutex::new(HashMap::new()), capacity: capacity.max(1), hits: AtomicU64::new(0), misses: AtomicU64::new(0) }))
    }

    /// The descriptor of one image, shared (no copy on a hit).
    pub fn embed_one(&self, image: &RgbImage) -> Result<Arc<[f32]>, FeatureError> {
        let key = image_fingerprint(image);
        if let Some(d) = self.0.memo.lock().expect("descriptor memo").get(&key) {
            self.0.hits.fetch_add(1, Ordering::Relaxed);
            return Ok(d.clone());
        }
        // Computed outside the lock: two workers that miss the same image at once both run the
        // model (same answer); neither waits for the other's forward pass.
        let d: Arc<[f32]> = self.0.extractor.embed(std::slice::from_ref(image))?.pop().ok_or_else(|| FeatureError::BatchSize { model: self.0.extractor.name().into(), expected: 1, actual: 0 })?.into();
        self.0.misses.fetch_add(1, Ordering::Relaxed);
        let mut memo = self.0.memo.lock().expect("descriptor memo");
        if memo.len() >= self.0.capacity {
            memo.clear();
        }
        memo.insert(key, d.clone());
        Ok(d)
    }

    /// (hits, forward passes) so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.0.hits.load(Ordering::Relaxed), self.0.misses.load(Ordering::Relaxed))
    }

    /// The same handle as a boxed extractor (for APIs that own theirs).
    pub fn boxed(&self) -> Box<dyn FeatureExtractor> {
        Box::new(self.clone())
    }
}

impl FeatureExtractor for Memoized {
    fn name(&self) -> &str {
        self.0.extractor.name()
    }
    fn dim(&self) -> usize {
        self.0.extractor.dim()
    }
    fn preprocessing(&self) -> String {
        self.0.extractor.preprocessing()
    }
    fn weights_sha256(&self) -> &str {
        self.0.extractor.weights_sha256()
    }
    fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, FeatureError> {
        images.iter().map(|i| self.embed_one(i).map(|d| d.to_vec())).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model that counts its calls and returns the image's mean channel values.
    struct Counting(AtomicU64);
    impl FeatureExtractor for Counting {
        fn name(&self) -> &str {
            "counting"
        }
        fn dim(&self) -> usize {
            3
        }
        fn preprocessing(&self) -> String {
            "none".into()
        }
        fn weights_sha256(&self) -> &str {
            "0"
        }
        fn embed(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, FeatureError> {
            self.0.fetch_add(images.len() as u64, Ordering::Relaxed);
            Ok(images
                .iter()
                .map(|im| {
                    let n = (im.width() * im.height()) as f32;
                    (0..3).map(|c| im.pixels().map(|p| p.0[c] as f32).sum::<f32>() / n).collect()
                })
                .collect())
        }
    }

    fn img(v: u8) -> RgbImage {
        RgbImage::from_pixel(4, 3, image::Rgb([v, v / 2, 255 - v]))
    }

    #[test]
    fn clones_share_one_forward_pass_per_distinct_image_and_answer_as_the_model() {
        let m = Memoized::new(Box::new(Counting(AtomicU64::new(0))));
        let other = m.clone();
        let a = m.embed(&[img(10), img(200), img(10)]).unwrap();
        let b = other.embed(&[img(200)]).unwrap();
        assert_eq!(a[0], a[2]);
        assert_eq!(a[1], b[0]);
        assert_eq!(a[0], vec![10.0, 5.0, 245.0]);
        assert_eq!(m.counts(), (2, 2), "two distinct images, two repeats");
        assert_eq!(other.name(), "counting");
    }

    #[test]
    fn a_full_memo_starts_again_and_still_answers() {
        let m = Memoized::with_capacity(Box::new(Counting(AtomicU64::new(0))), 2);
        for v in [1, 2, 3, 1] {
            m.embed_one(&img(v)).unwrap();
        }
        // 3 cleared the memo of {1, 2}: the second 1 ran the model again.
        assert_eq!(m.counts(), (0, 4));
        assert_eq!(&*m.embed_one(&img(1)).unwrap(), &[1.0, 0.0, 254.0]);
        assert_eq!(m.counts(), (1, 4));
    }

    #[test]
    fn fingerprints_tell_sizes_and_pixels_apart() {
        assert_eq!(image_fingerprint(&img(7)), image_fingerprint(&img(7)));
        assert_ne!(image_fingerprint(&img(7)), image_fingerprint(&img(8)));
        assert_ne!(image_fingerprint(&RgbImage::new(4, 3)), image_fingerprint(&RgbImage::new(3, 4)));
    }
}
