//! Scoring kernels: the warp of a keyframe's points into the query under one hypothesis and
//! their correlation with it.

use super::pyramid::{Intrinsics, Keyframe, QueryPyramid};
use super::NEAR_M;

/// Whether the AVX-512 kernels can run (checked once).
pub(super) fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// A hypothesis: the query relative to the database camera, (dx ahead, dy left, dyaw, dz up).
pub(super) type Hyp = [f64; 4];

/// Whether the AVX2 + FMA kernels can run (checked once): the vector kernels of CPUs without
/// AVX-512.
pub(super) fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Score of one hypothesis `(dx, dy, dyaw, dz)` (the query in the database camera's frame) at
/// pyramid index `li`: NCC x sqrt(overlap), `None` below the minimum overlap. `simd`: the
/// AVX-512 kernel where the CPU has it, else the 8-lane AVX2 one, else [`score_scalar`].
pub(super) fn score(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64, simd: bool) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if simd && avx512() {
        // SAFETY: the CPU has the features the function is compiled for (checked above).
        return unsafe { score_avx512(kf, q, k, li, h, min_overlap) };
    }
    #[cfg(target_arch = "x86_64")]
    if simd && avx2() {
        // SAFETY: as above.
        return unsafe { score_avx2_simd(kf, q, k, li, h, min_overlap) };
    }
    let _ = simd;
    score_scalar(kf, q, k, li, h, min_overlap)
}

/// The point-by-point score (the portable kernel, and the one before the AVX-512 kernel: the
/// baseline of `vloc bench refine`), compiled for AVX2 + FMA where the CPU has them.
pub(super) fn score_scalar(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for (checked above).
        return unsafe { score_avx2(kf, q, k, li, h, min_overlap) };
    }
    score_impl(kf, q, k, li, h, min_overlap)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn score_avx2(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    score_impl(kf, q, k, li, h, min_overlap)
}

/// The warp's constants for one hypothesis at one level.
struct Warp {
    s: f32,
    c: f32,
    dx: f32,
    dy: f32,
    /// A query eye higher by dz sees every point dz lower: v' = cy + (hz + fy dz) / ahead'.
    fdz: f32,
    f: f32,
    /// Continuous coordinates minus the pixel-centre offset: sample at (x, y) with pixel i at i.
    cxo: f32,
    cyo: f32,
}

impl Warp {
    fn new(k: &Intrinsics, h: Hyp) -> Self {
        Self {
            s: h[2].sin() as f32,
            c: h[2].cos() as f32,
            dx: h[0] as f32,
            dy: h[1] as f32,
            fdz: (k.fy * h[3]) as f32,
            f: k.fx as f32,
            cxo: (k.cx - 0.5) as f32,
            cyo: (k.cy - 0.5) as f32,
        }
    }
}

/// A level's keyframe points and query image, or None when either is empty or the image is
/// too small to sample bilinearly (the vector kernels' common prologue).
#[inline(always)]
fn level<'a>(kf: &'a Keyframe, q: &'a QueryPyramid, li: usize) -> Option<(&'a super::pyramid::Points, &'a super::pyramid::Grey)> {
    let (pts, img) = (&kf.levels[li], &q.levels[li]);
    (!pts.is_empty() && img.w >= 2 && img.h >= 2).then_some((pts, img))
}

/// NCC x sqrt(overlap) from the sums over the `n` points in view of `total`.
fn finish(n: u32, total: usize, sums: [f32; 5], min_overlap: f64) -> Option<f64> {
    if n < 8 || (n as f64) < min_overlap * total as f64 {
        return None;
    }
    let nf = n as f64;
    let [sa, sb, sab, saa, sbb] = sums.map(|v| v as f64);
    let cov = sab - sa * sb / nf;
    let va = saa - sa * sa / nf;
    let vb = sbb - sb * sb / nf;
    if va <= 1e-6 || vb <= 1e-6 {
        return None;
    }
    Some(cov / (va * vb).sqrt() * (nf / total as f64).sqrt())
}

/// The hot loop of the fine levels, in f32 (sums of <= a few thousand products of locally
/// normalised values: f32 keeps ~6 digits, the moments are finished in f64).
#[inline(always)]
fn score_impl(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    let pts = &kf.levels[li];
    let img = &q.levels[li];
    let (w, hh) = (img.w, img.h);
    if pts.is_empty() || w < 2 || hh < 2 {
        return None;
    }
    let Warp { s, c, dx, dy, fdz, f, cxo, cyo } = Warp::new(k, h);
    let (xmax, ymax) = ((w - 1) as f32, (hh - 1) as f32);
    let v = &img.v[..w * hh];
    let (mut n, mut sa, mut sb, mut sab, mut saa, mut sbb) = (0u32, 0f32, 0f32, 0f32, 0f32, 0f32);
    for i in 0..pts.len() {
        let p = pts.get(i);
        let (ox, oy) = (p.ahead - dx, p.left - dy);
        let ahead = c * ox + s * oy;
        let left = -s * ox + c * oy;
        let inv = 1.0 / ahead;
        let x = cxo - f * left * inv;
        let y = cyo + (p.hz + fdz) * inv;
        // Inside the pixel-centre hull and in front of the camera (NaN fails too).
        if !(ahead >= NEAR_M as f32 && x >= 0.0 && y >= 0.0 && x <= xmax && y <= ymax) {
            continue;
        }
        let (x0, y0) = ((x as usize).min(w - 2), (y as usize).min(hh - 2));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let i = y0 * w + x0;
        let (p00, p01, p10, p11) = (v[i], v[i + 1], v[i + w], v[i + w + 1]);
        let top = p00 + fx * (p01 - p00);
        let bot = p10 + fx * (p11 - p10);
        let b = top + fy * (bot - top);
        let a = p.val;
        n += 1;
        sa += a;
        sb += b;
        sab += a * b;
        saa += a * a;
        sbb += b * b;
    }
    finish(n, pts.len(), [sa, sb, sab, saa, sbb], min_overlap)
}

/// [`score_impl`] 16 points at a time: the same warp and bilinear sample with masked gathers;
/// the sums differ from the point-by-point order only by rounding.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn score_avx512(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    use std::arch::x86_64::*;
    let (pts, img) = level(kf, q, li)?;
    let (w, hh, total) = (img.w, img.h, pts.len());
    let wp = Warp::new(k, h);
    let set = _mm512_set1_ps;
    let (s, c, dx, dy, fdz, f, cxo, cyo) = (set(wp.s), set(wp.c), set(wp.dx), set(wp.dy), set(wp.fdz), set(wp.f), set(wp.cxo), set(wp.cyo));
    let (zero, near) = (_mm512_setzero_ps(), set(NEAR_M as f32));
    let (xmax, ymax) = (set((w - 1) as f32), set((hh - 1) as f32));
    let (x0max, y0max) = (set((w - 2) as f32), set((hh - 2) as f32));
    let wi = _mm512_set1_epi32(w as i32);
    let (one_i, w1_i) = (_mm512_set1_epi32(1), _mm512_set1_epi32(w as i32 + 1));
    let base = img.v.as_ptr();
    let (mut sa, mut sb, mut sab, mut saa, mut sbb) = (zero, zero, zero, zero, zero);
    let mut n = 0u32;
    let mut i = 0;
    while i < total {
        let rem = total - i;
        let tail: __mmask16 = if rem >= 16 { 0xFFFF } else { (1u16 << rem) - 1 };
        let ld = |v: &[f32]| _mm512_maskz_loadu_ps(tail, v.as_ptr().add(i));
        let (ahead, left, hz, val) = (ld(&pts.ahead), ld(&pts.left), ld(&pts.hz), ld(&pts.val));
        let (ox, oy) = (_mm512_sub_ps(ahead, dx), _mm512_sub_ps(left, dy));
        let a2 = _mm512_add_ps(_mm512_mul_ps(c, ox), _mm512_mul_ps(s, oy));
        let l2 = _mm512_sub_ps(_mm512_mul_ps(c, oy), _mm512_mul_ps(s, ox));
        let inv = _mm512_div_ps(_mm512_set1_ps(1.0), a2);
        let x = _mm512_sub_ps(cxo, _mm512_mul_ps(_mm512_mul_ps(f, l2), inv));
        let y = _mm512_add_ps(cyo, _mm512_mul_ps(_mm512_add_ps(hz, fdz), inv));
        // Ordered compares: NaN lanes fail, as in the scalar test.
        let mut m = tail & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(a2, near);
        m &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, zero) & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(y, zero);
        m &= _mm512_cmp_ps_mask::<_CMP_LE_OQ>(x, xmax) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(y, ymax);
        if m != 0 {
            let x0 = _mm512_min_ps(_mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(x), x0max);
            let y0 = _mm512_min_ps(_mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(y), y0max);
            let (fx, fy) = (_mm512_sub_ps(x, x0), _mm512_sub_ps(y, y0));
            let idx = _mm512_add_epi32(_mm512_mullo_epi32(_mm512_cvttps_epi32(y0), wi), _mm512_cvttps_epi32(x0));
            let g = |o: __m512i| _mm512_mask_i32gather_ps::<4>(zero, m, o, base);
            let (p00, p01) = (g(idx), g(_mm512_add_epi32(idx, one_i)));
            let (p10, p11) = (g(_mm512_add_epi32(idx, wi)), g(_mm512_add_epi32(idx, w1_i)));
            let top = _mm512_add_ps(p00, _mm512_mul_ps(fx, _mm512_sub_ps(p01, p00)));
            let bot = _mm512_add_ps(p10, _mm512_mul_ps(fx, _mm512_sub_ps(p11, p10)));
            let b = _mm512_add_ps(top, _mm512_mul_ps(fy, _mm512_sub_ps(bot, top)));
            let a = val;
            sa = _mm512_mask_add_ps(sa, m, sa, a);
            sb = _mm512_mask_add_ps(sb, m, sb, b);
            sab = _mm512_mask3_fmadd_ps(a, b, sab, m);
            saa = _mm512_mask3_fmadd_ps(a, a, saa, m);
            sbb = _mm512_mask3_fmadd_ps(b, b, sbb, m);
            n += m.count_ones();
        }
        i += 16;
    }
    let r = _mm512_reduce_add_ps;
    finish(n, total, [r(sa), r(sb), r(sab), r(saa), r(sbb)], min_overlap)
}

/// [`score_impl`] 8 points at a time for CPUs with AVX2 and FMA but not AVX-512: the same warp
/// and bilinear sample, and lanes outside the view zeroed before the sums. No gathers: a
/// sample's two horizontal neighbours are adjacent in memory, so each row's pair is one 64-bit
/// load, 16 per 8 points (the 4 masked gathers of 8 floats of a direct port of the AVX-512
/// kernel were most of its time on Zen 3: AVX2 gathers cost per element, and 64-bit pair
/// gathers still more than the plain loads). Lanes out of view read pixel 0 and are zeroed.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn score_avx2_simd(kf: &Keyframe, q: &QueryPyramid, k: &Intrinsics, li: usize, h: Hyp, min_overlap: f64) -> Option<f64> {
    use std::arch::x86_64::*;
    let (pts, img) = level(kf, q, li)?;
    let (w, hh, total) = (img.w, img.h, pts.len());
    let wp = Warp::new(k, h);
    let set = _mm256_set1_ps;
    let (s, c, dx, dy, fdz, f, cxo, cyo) = (set(wp.s), set(wp.c), set(wp.dx), set(wp.dy), set(wp.fdz), set(wp.f), set(wp.cxo), set(wp.cyo));
    let (zero, near, one) = (_mm256_setzero_ps(), set(NEAR_M as f32), set(1.0));
    let (xmax, ymax) = (set((w - 1) as f32), set((hh - 1) as f32));
    let (x0max, y0max) = (set((w - 2) as f32), set((hh - 2) as f32));
    let wi = _mm256_set1_epi32(w as i32);
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    // Points 0, 1, 4, 5 in the first vector of pairs and 2, 3, 6, 7 in the second: the even and
    // odd floats of the two, shuffled within 128-bit lanes, are then in point order.
    let split = _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7);
    // The rows below are `w` floats further.
    let (top_row, bot_row) = (img.v.as_ptr(), img.v.as_ptr().add(w));
    let mut o = [0i32; 8];
    let (mut sa, mut sb, mut sab, mut saa, mut sbb) = (zero, zero, zero, zero, zero);
    let mut n = 0u32;
    let mut i = 0;
    while i < total {
        let rem = (total - i).min(8) as i32;
        // Lanes past the end are neither loaded (masked loads do not touch them) nor counted.
        let tail_i = _mm256_cmpgt_epi32(_mm256_set1_epi32(rem), lane);
        let tail = _mm256_castsi256_ps(tail_i);
        let ld = |v: &[f32]| _mm256_maskload_ps(v.as_ptr().add(i), tail_i);
        let (ahead, left, hz, val) = (ld(&pts.ahead), ld(&pts.left), ld(&pts.hz), ld(&pts.val));
        let (ox, oy) = (_mm256_sub_ps(ahead, dx), _mm256_sub_ps(left, dy));
        let a2 = _mm256_add_ps(_mm256_mul_ps(c, ox), _mm256_mul_ps(s, oy));
        let l2 = _mm256_sub_ps(_mm256_mul_ps(c, oy), _mm256_mul_ps(s, ox));
        let inv = _mm256_div_ps(one, a2);
        let x = _mm256_sub_ps(cxo, _mm256_mul_ps(_mm256_mul_ps(f, l2), inv));
        let y = _mm256_add_ps(cyo, _mm256_mul_ps(_mm256_add_ps(hz, fdz), inv));
        // Ordered compares: NaN lanes fail, as in the scalar test.
        let mut m = _mm256_and_ps(tail, _mm256_cmp_ps::<_CMP_GE_OQ>(a2, near));
        m = _mm256_and_ps(m, _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(x, zero), _mm256_cmp_ps::<_CMP_GE_OQ>(y, zero)));
        m = _mm256_and_ps(m, _mm256_and_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(x, xmax), _mm256_cmp_ps::<_CMP_LE_OQ>(y, ymax)));
        let bits = _mm256_movemask_ps(m);
        if bits != 0 {
            let x0 = _mm256_min_ps(_mm256_floor_ps(x), x0max);
            let y0 = _mm256_min_ps(_mm256_floor_ps(y), y0max);
            let (fx, fy) = (_mm256_sub_ps(x, x0), _mm256_sub_ps(y, y0));
            let idx = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_cvttps_epi32(y0), wi), _mm256_cvttps_epi32(x0));
            // Lanes out of view (whose indices may be garbage) read pixel 0 and are zeroed below.
            let idx = _mm256_permutevar8x32_epi32(_mm256_and_si256(idx, _mm256_castps_si256(m)), split);
            _mm256_storeu_si256(o.as_mut_ptr() as *mut __m256i, idx);
            // Row pairs of points (0, 1, 4, 5) and (2, 3, 6, 7): 64-bit loads, two per 128-bit half.
            let ld = |row: *const f32, k: usize| {
                let pr = |j: usize| _mm_castpd_ps(_mm_load_sd(row.add(o[j] as usize) as *const f64));
                _mm256_set_m128(_mm_movelh_ps(pr(k + 2), pr(k + 3)), _mm_movelh_ps(pr(k), pr(k + 1)))
            };
            let (t0, t1) = (ld(top_row, 0), ld(top_row, 4));
            let (b0, b1) = (ld(bot_row, 0), ld(bot_row, 4));
            let (p00, p01) = (_mm256_shuffle_ps::<0x88>(t0, t1), _mm256_shuffle_ps::<0xDD>(t0, t1));
            let (p10, p11) = (_mm256_shuffle_ps::<0x88>(b0, b1), _mm256_shuffle_ps::<0xDD>(b0, b1));
            let top = _mm256_fmadd_ps(fx, _mm256_sub_ps(p01, p00), p00);
            let bot = _mm256_fmadd_ps(fx, _mm256_sub_ps(p11, p10), p10);
            let b = _mm256_fmadd_ps(fy, _mm256_sub_ps(bot, top), top);
            // Zero the lanes out of view (a NaN there becomes 0 too).
            let (am, bm) = (_mm256_and_ps(m, val), _mm256_and_ps(m, b));
            sa = _mm256_add_ps(sa, am);
            sb = _mm256_add_ps(sb, bm);
            sab = _mm256_fmadd_ps(am, bm, sab);
            saa = _mm256_fmadd_ps(am, am, saa);
            sbb = _mm256_fmadd_ps(bm, bm, sbb);
            n += bits.count_ones();
        }
        i += 8;
    }
    finish(n, total, [hsum256(sa), hsum256(sb), hsum256(sab), hsum256(saa), hsum256(sbb)], min_overlap)
}

/// The sum of an 8-lane vector's lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn hsum256(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let q = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let d = _mm_add_ps(q, _mm_movehl_ps(q, q));
    _mm_cvtss_f32(_mm_add_ss(d, _mm_shuffle_ps::<1>(d, d)))
}

/// atan2 with |error| < 1e-5 rad (the coarse grid's columns are ~2 deg wide): a minimax
/// polynomial on [0, 1] and the octant symmetries.
#[inline]
pub(super) fn fast_atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let (mn, mx) = if ax < ay { (ax, ay) } else { (ay, ax) };
    if mx == 0.0 {
        return 0.0;
    }
    let a = mn / mx;
    let s = a * a;
    // atan(a) / a as a polynomial in a^2, least squares on [0, 1] (max error 4.9e-6 rad).
    let mut r = a * (0.999_980_07 + s * (-0.332_694_42 + s * (0.194_019_86 + s * (-0.117_695_17 + s * (0.054_082_715 - 0.012_299_74 * s)))));
    if ay > ax {
        r = std::f32::consts::FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = std::f32::consts::PI - r;
    }
    if y < 0.0 {
        -r
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_view;
    use super::super::RefineParams;
    use super::*;
    use crate::geometry::Pose;

    #[test]
    fn the_true_pose_scores_best_and_ncc_is_one_for_itself() {
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        let db = Pose::from_degrees(2.0, 3.0, 0.0, 0.0);
        let (im, d) = test_view(&db, &k);
        let kf = Keyframe::new(&im, &d, &k, &RefineParams::default().max_points);
        let q = QueryPyramid::new(&im);
        let s0 = score(&kf, &q, &k.level(1), 0, [0.0, 0.0, 0.0, 0.0], 0.3, true).unwrap();
        assert!(s0 > 0.97, "{s0}");
        for h in [[0.3, 0.0, 0.0, 0.0], [0.0, 0.3, 0.0, 0.0], [0.0, 0.0, 0.05, 0.0], [0.0, 0.0, 0.0, 0.2]] {
            let s = score(&kf, &q, &k.level(1), 0, h, 0.3, true).unwrap();
            assert!(s < s0 - 0.05, "{h:?}: {s} vs {s0}");
        }
    }

    #[test]
    fn vector_kernels_score_as_the_point_by_point_one() {
        // Every kernel this CPU can run (AVX-512, AVX2, portable) on hypotheses around and far
        // from the truth, at every level: the same validity and the same score up to rounding.
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        let db = Pose::from_degrees(2.0, 3.0, 0.0, 10.0);
        let (im, d) = test_view(&db, &k);
        let (qi, _) = test_view(&Pose::from_degrees(2.6, 3.3, 0.0, 22.0), &k);
        let kf = Keyframe::new(&im, &d, &k, &RefineParams::default().max_points);
        let q = QueryPyramid::new(&qi);
        let mut compared = 0;
        for li in 0..kf.levels.len() {
            let kl = k.level(super::super::LEVELS[li]);
            for i in 0..60 {
                let t = i as f64;
                let h = [(t * 0.37).sin() * 1.5, (t * 0.23).cos() * 1.5, (t * 0.11).sin() * 0.6, (t * 0.31).cos() * 0.3];
                let want = score_impl(&kf, &q, &kl, li, h, 0.2);
                let mut got = vec![("simd", score(&kf, &q, &kl, li, h, 0.2, true))];
                #[cfg(target_arch = "x86_64")]
                if avx2() {
                    got.push(("avx2", unsafe { score_avx2_simd(&kf, &q, &kl, li, h, 0.2) }));
                }
                for (name, g) in got {
                    match (want, g) {
                        (Some(a), Some(b)) => {
                            assert!((a - b).abs() < 1e-4, "{name} level {li} {h:?}: {b} vs {a}");
                            compared += 1;
                        }
                        (None, None) => {}
                        (a, b) => panic!("{name} level {li} {h:?}: {b:?} vs {a:?}"),
                    }
                }
            }
        }
        assert!(compared > 100, "{compared} scores compared");
    }

    #[test]
    fn fast_atan2_matches_std_in_every_quadrant() {
        for i in 0..2000 {
            let t = -3.14 + i as f32 * 0.00314;
            for r in [0.01f32, 1.0, 37.0] {
                let (y, x) = (r * t.sin(), r * t.cos());
                let e = (fast_atan2(y, x) - y.atan2(x)).abs();
                assert!(e < 2e-5, "{t} {r}: {e}");
            }
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 24, ..Default::default() })]
        #[test]
        fn the_avx2_score_is_the_point_by_point_one(x in 1.0f64..6.0, y in 1.0f64..6.0, yaw in -180.0f64..180.0,
                                                    h0 in -2.0f64..2.0, h1 in -2.0f64..2.0, h2 in -0.8f64..0.8, h3 in -0.6f64..0.6) {
            // Any database pose of the synthetic room and any hypothesis, at every level: the
            // AVX2 kernel (pair gathers) agrees with the portable one on validity and score.
            #[cfg(target_arch = "x86_64")]
            if avx2() {
                let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
                let (im, d) = test_view(&Pose::from_degrees(x, y, 0.0, yaw), &k);
                let (qi, _) = test_view(&Pose::from_degrees(x + 0.4, y - 0.3, 0.0, yaw + 8.0), &k);
                let kf = Keyframe::new(&im, &d, &k, &RefineParams::default().max_points);
                let q = QueryPyramid::new(&qi);
                for li in 0..kf.levels.len() {
                    let kl = k.level(super::super::LEVELS[li]);
                    let h = [h0, h1, h2, h3];
                    let want = score_impl(&kf, &q, &kl, li, h, 0.2);
                    let got = unsafe { score_avx2_simd(&kf, &q, &kl, li, h, 0.2) };
                    match (want, got) {
                        (Some(a), Some(b)) => proptest::prop_assert!((a - b).abs() < 1e-4, "level {} {:?}: {} vs {}", li, h, b, a),
                        (None, None) => {}
                        (a, b) => proptest::prop_assert!(false, "level {} {:?}: {:?} vs {:?}", li, h, b, a),
                    }
                }
            }
        }
    }
}
