//! The extractors' CPU kernels, apart from the model files (which only wire layers together):
//! `layers` (BN folding, padding, activations, the dense layer, L2 normalisation), `winograd`
//! (VGG16's F(2,3) 3x3 convolutions), `fused` (the ViT's linear layers, layer norm and
//! attention), and the NHWC kernels below.
//!
//! NHWC f32 kernels for EfficientNet-Lite0: the whole network runs on plain `[pixels, channels]`
//! row-major buffers (one layout change, inside the stem), no candle tensor ops between layers.
//!
//! - [`Pointwise`]: a 1x1 convolution is `[P, cin] x [cin, cout]`. An AVX-512 register-tiled kernel
//!   (up to 6 pixels x 64 output channels of accumulators) over weights packed once at load into
//!   64-column panels; folded-BN bias, ReLU6 and the residual add happen in the epilogue while the
//!   tile is in registers, so every output element is written exactly once.
//! - [`Depthwise`]: k x k depthwise with TF "SAME" padding, vectorised over 16 channels, 8 output
//!   pixels per register tile in the interior, bounds-checked taps only on the edge pixels.
//! - [`Stem`]: the 3x3 stride-2 convolution over 3 input channels reads the NCHW input directly and
//!   writes NHWC (it is the layout change).
//!
//! Why not candle's ops (the earlier NCHW kernels): per layer they allocated, pre-filled the bias,
//! ran the activation and the skip add as separate passes, and the depthwise kernel could only
//! vectorise along rows of 7..112 pixels; 1x1 convs on NCHW were gemms with n = h*w, k = 16..24.
//!
//! The 1x1, depthwise and stem kernels also have AVX2 + FMA paths (8-lane tiles, chosen at run
//! time where AVX-512 is absent). Every kernel has a portable path (the `gemm` crate for the 1x1
//! convs, scalar loops otherwise) that the tests compare the SIMD path of the machine against. `par` spreads a layer over the rayon
//! pool in coarse work items; callers pass `false` when each pool thread already runs its own image.

// Register tiles are indexed with constant-bound loops on purpose (see `pw_tile`).
#![allow(clippy::needless_range_loop)]

pub mod depthwise;
pub mod fused;
pub mod layers;
pub mod pointwise;
pub mod stem;
pub mod winograd;

pub use depthwise::Depthwise;
pub use pointwise::Pointwise;
pub use stem::Stem;

use layers::Act;
use candle_core::{DType, Result, Tensor};
use rayon::prelude::*;


pub(crate) const LANES: usize = 16;
/// Output-channel panel width of the 1x1 kernel: 4 vectors of 16.
pub(crate) const PANEL_V: usize = 4;

/// Whether the AVX-512 kernels can run here (std caches the CPUID result).
pub fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AVX2 + FMA kernels can run here (the 1x1 and depthwise layers' path on CPUs
/// without AVX-512, e.g. AMD Zen 1-3).
pub fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the 1x1 and depthwise layers have a SIMD path here (AVX-512, else AVX2 + FMA): what
/// their `fast` flag selects.
pub fn simd() -> bool {
    avx512() || avx2()
}

#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: only used to hand rayon workers disjoint regions of one output buffer.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

#[derive(Clone, Copy)]
pub(crate) struct SendConst(pub(crate) *const f32);
// SAFETY: read-only shared input.
unsafe impl Send for SendConst {}
unsafe impl Sync for SendConst {}

/// Run `f(i)` for `i in 0..n`, over the pool when `par`.
pub(crate) fn for_items(n: usize, par: bool, f: impl Fn(usize) + Sync + Send) {
    if par && n > 1 && rayon::current_num_threads() > 1 {
        (0..n).into_par_iter().for_each(f);
    } else {
        (0..n).for_each(f);
    }
}

/// One cache line of floats; [`AlignedBuf`] is made of these so that its start is 64-byte aligned.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([f32; LANES]);

/// A growable f32 buffer that starts on a cache line. Every NHWC map here has a channel count
/// that is a multiple of 16 at the depthwise layers, so with an aligned start every 16-float
/// vector of a pixel is one cache line; `Vec<f32>` (16-byte aligned from the allocator) split
/// most vector loads and stores across two lines, which cost 20-35 % on the depthwise kernel.
#[derive(Clone, Default)]
pub struct AlignedBuf {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedBuf {
    pub fn zeroed(n: usize) -> Self {
        Self { lines: vec![Line([0.0; LANES]); n.div_ceil(LANES)], len: n }
    }

    pub fn from_slice(v: &[f32]) -> Self {
        let mut b = Self::zeroed(v.len());
        b.copy_from_slice(v);
        b
    }

    /// At least `n` floats (new ones zero); never shrinks, so a reused buffer stops reallocating.
    pub fn grow(&mut self, n: usize) {
        if n > self.len {
            self.lines.resize(n.div_ceil(LANES), Line([0.0; LANES]));
            self.len = n;
        }
    }
}

impl std::ops::Deref for AlignedBuf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        // SAFETY: `Line` is `repr(C)` over `[f32; 16]`, so the lines are `16 * lines.len() >= len`
        // contiguous initialised floats.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr() as *const f32, self.len) }
    }
}

impl std::ops::DerefMut for AlignedBuf {
    fn deref_mut(&mut self) -> &mut [f32] {
        // SAFETY: as in `deref`, with unique access through `&mut self`.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr() as *mut f32, self.len) }
    }
}

/// `f` on the tensor's f32 values in row-major order: borrowed from the storage when the tensor
/// is a contiguous f32 CPU tensor (the usual input: a batch of 8 images is a 4.8 MB copy
/// otherwise, done on one thread before the parallel part), else a converted copy.
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)), Some((a, b))) = (&*storage, layout.contiguous_offsets()) {
            return Ok(f(&v[a..b]));
        }
    }
    Ok(f(&to_vec(t)?))
}

pub(crate) fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
}

#[inline(always)]
pub(crate) fn act_scalar(act: Act, v: f32) -> f32 {
    match act {
        Act::None => v,
        Act::Relu => v.max(0.0),
        #[allow(clippy::manual_clamp)]
        Act::Relu6 => v.max(0.0).min(6.0),
    }
}

/// Mean over the `p` rows of `[p, c]`, into `out[c]` (summed in f64: the head has 49+ rows).
pub fn mean_rows(x: &[f32], p: usize, c: usize, out: &mut [f32]) {
    let mut acc = vec![0f64; c];
    for row in x[..p * c].chunks(c) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += *v as f64);
    }
    let inv = 1.0 / p.max(1) as f64;
    out[..c].iter_mut().zip(&acc).for_each(|(o, a)| *o = (*a * inv) as f32);
}

#[cfg(test)]
mod nhwc_tests;
