//! The coarse grid on a cylinder: every (dx, dy, dyaw, dz) cell of the coarse grid scored at
//! the coarsest level, with the query resampled so that a yaw is a whole-column shift.

use super::pyramid::{Intrinsics, Keyframe, Points, QueryPyramid};
use super::kernels::{fast_atan2, Hyp};
use super::{RefineParams, COARSE, NEAR_M};

/// Cylinder cells per image pixel (each direction).
const CYL_OVERSAMPLE: f64 = 2.0;

/// The query at the coarse level resampled on a cylinder around the camera: column = bearing
/// (uniform steps of `yaw_step / sub`), row = `s = (v - cy) cos(bearing)` (pixel units). A point
/// at floor range rho, bearing theta and `hz` (as [`super::pyramid::Point`]) lands at bearing
/// `theta - dyaw` and `s = hz / rho` whatever the yaw, so a yaw hypothesis is a whole-column
/// shift: the coarse grid projects each point once per translation and reads the same bilinear
/// weights for all its yaws (contiguous memory: one plane per column phase). Cells outside the
/// query image are NaN.
pub struct Cylinder {
    /// Column phases, one plane after the other: plane r holds columns r, r + sub, r + 2 sub,
    /// ... (`pw` each), row-major.
    cells: Vec<f32>,
    sub: usize,
    pw: usize,
    cols: usize,
    rows: usize,
    /// Bearing of column 0 and the column step (radians); s of row 0 and 1 / the row step (px).
    phi0: f64,
    dphi: f64,
    s0: f64,
    inv_ds: f64,
    /// The grid's yaw steps each side (dyaw = k yaw_step, k in -ny..=ny).
    ny: usize,
    /// cos of the half field of view: a point at range rho is at least rho cos(hfov/2) ahead when in view.
    cos_half_fov: f64,
}

impl Cylinder {
    /// For the coarse level `k` of `q` and the grid's yaw step and half-width.
    pub fn new(q: &QueryPyramid, k: &Intrinsics, p: &RefineParams) -> Self {
        let img = &q.levels[COARSE];
        // Cells at least twice as fine as the image's pixels (1/f rad at the centre, 1 px
        // vertically) so that resampling barely smooths it: `sub` columns per yaw step. Only
        // the build (~10^4 samples per query) pays for the resolution, not the grid.
        let sub = ((CYL_OVERSAMPLE * p.grid_yaw_step * k.fx).ceil() as usize).max(1);
        let dphi = p.grid_yaw_step / sub as f64;
        let ny = (p.grid_yaw / p.grid_yaw_step).round() as usize;
        let half_fov = k.max_half_fov();
        // A visible point's bearing is within half_fov + grid_yaw; its columns reach ny steps further.
        let reach = half_fov + 2.0 * ny as f64 * p.grid_yaw_step + 2.0 * dphi;
        // The coarse grid reads its yaws in whole vectors: the lanes past the last yaw read
        // up to `npad - nyaw` steps beyond a visible point's last column (padded on both sides
        // so that the columns keep their bearings whatever the padding).
        let nyaw = 2 * ny + 1;
        let pad = nyaw.div_ceil(LANES) * LANES - nyaw;
        let pw = ((2.0 * reach / p.grid_yaw_step).ceil() as usize) + 2 + 2 * pad;
        let cols = pw * sub;
        let phi0 = -0.5 * (cols - 1) as f64 * dphi;
        let ds = 1.0 / CYL_OVERSAMPLE;
        let rows = (img.h as f64 / ds).ceil() as usize + 1;
        let s0 = -(0.5 * img.h as f64);
        let mut cells = vec![f32::NAN; sub * pw * rows];
        for x in 0..cols {
            let phi = phi0 + x as f64 * dphi;
            if phi.abs() >= half_fov + dphi {
                continue;
            }
            let (sn, cs) = phi.sin_cos();
            let u = k.cx - k.fx * sn / cs;
            for y in 0..rows {
                let v = k.cy + (s0 + y as f64 * ds) / cs;
                if let Some(b) = img.sample(u, v) {
                    cells[(x % sub) * pw * rows + y * pw + x / sub] = b;
                }
            }
        }
        Self { cells, sub, pw, cols, rows, phi0, dphi, s0, inv_ds: CYL_OVERSAMPLE, ny, cos_half_fov: half_fov.cos() }
    }
}

/// Cylinder lanes read per grid yaw vector (AVX-512: 16 f32); the yaws are padded to whole vectors.
const LANES: usize = 16;

/// The coarse grid's constants for one keyframe and query cylinder.
struct Grid<'a> {
    cyl: &'a Cylinder,
    p: &'a RefineParams,
    /// Translation steps each side, eye-height steps each side, yaws, yaws padded to whole vectors.
    nt: i64,
    nz: i64,
    nyaw: usize,
    npad: usize,
    /// Points nearer than this floor range are behind the near plane at some grid yaw.
    near: f32,
    inv_dphi: f32,
    phi0: f32,
    s0: f32,
    focal_y: f32,
    inv_ds: f32,
    xmax: f32,
    ymax: f32,
    /// A point's columns for every yaw lane run from X - span to X + span_hi (+1).
    span: f32,
    span_hi: f32,
    /// Offset of each cylinder column in `cells` at row 0 (a table: no division per point).
    col_at: Vec<u32>,
}

impl<'a> Grid<'a> {
    /// `lanes`: the yaws summed per vector (16 for AVX-512, 8 for AVX2): the yaws are padded
    /// to whole vectors of that width (at most [`LANES`], what the cylinder is padded for).
    fn new(cyl: &'a Cylinder, k: &Intrinsics, p: &'a RefineParams, lanes: usize) -> Self {
        debug_assert!(lanes <= LANES && LANES % lanes == 0);
        let ny = cyl.ny;
        let nyaw = 2 * ny + 1;
        let npad = nyaw.div_ceil(lanes) * lanes;
        let plane_len = cyl.pw * cyl.rows;
        Self {
            cyl,
            p,
            nt: (p.grid_m / p.grid_step_m).round() as i64,
            nz: (p.grid_dz_m / p.grid_dz_step_m).round() as i64,
            nyaw,
            npad,
            near: (NEAR_M / cyl.cos_half_fov) as f32,
            inv_dphi: (1.0 / cyl.dphi) as f32,
            phi0: cyl.phi0 as f32,
            s0: cyl.s0 as f32,
            focal_y: k.fy as f32,
            inv_ds: cyl.inv_ds as f32,
            xmax: (cyl.cols - 1) as f32,
            ymax: (cyl.rows - 1) as f32,
            span: (ny * cyl.sub) as f32,
            // The reads run to the last padding lane: npad - 1 - ny steps above the point's column.
            span_hi: ((npad - 1 - ny) * cyl.sub) as f32,
            col_at: (0..cyl.cols).map(|c| ((c % cyl.sub) * plane_len + c / cyl.sub) as u32).collect(),
        }
    }

    fn translation(&self, ix: i64, iy: i64) -> (f32, f32) {
        ((ix as f64 * self.p.grid_step_m) as f32, (iy as f64 * self.p.grid_step_m) as f32)
    }

    fn fdz(&self, iz: i64) -> f32 {
        self.focal_y * (iz as f64 * self.p.grid_dz_step_m) as f32
    }

    /// Score the grid cells of one (translation, dz) from its per-yaw sums; pushes the valid
    /// ones and returns the cells evaluated.
    fn push_cells(&self, sums: &Sums, (dx, dy): (f32, f32), iz: i64, total: usize, out: &mut Vec<(f64, Hyp)>) -> usize {
        let ny = self.cyl.ny as i64;
        for j in 0..self.nyaw {
            let n = sums[0][j] as f64;
            if n < 8.0 || n < self.p.min_overlap * total as f64 {
                continue;
            }
            let (sa, saa, sb, sab, sbb) = (sums[1][j] as f64, sums[2][j] as f64, sums[3][j] as f64, sums[4][j] as f64, sums[5][j] as f64);
            let cov = sab - sa * sb / n;
            let va = saa - sa * sa / n;
            let vb = sbb - sb * sb / n;
            if va <= 1e-9 || vb <= 1e-9 {
                continue;
            }
            let kyaw = ny - j as i64;
            let h = [dx as f64, dy as f64, kyaw as f64 * self.p.grid_yaw_step, iz as f64 * self.p.grid_dz_step_m];
            out.push((cov / (va * vb).sqrt() * (n / total as f64).sqrt(), h));
        }
        self.nyaw
    }
}

/// Whether a (translation, dz) with `visible` of `total` points in view can yield no valid
/// cell: every yaw of it sees at most those points, and a cell needs 8 of them and
/// `min_overlap` of all ([`Grid::push_cells`] would conclude the same from the sums).
fn too_few(visible: usize, total: usize, min_overlap: f64) -> bool {
    visible < 8 || (visible as f64) < min_overlap * total as f64
}

/// Per grid yaw (lane): n, sa, saa, sb, sab, sbb over the points that yaw sees.
type Sums = [Vec<f32>; 6];

/// Scores of the whole coarse grid (dx, dy over the translation grid, every grid yaw, every
/// dz) at the coarse level, via the cylinder: the same score as [`super::kernels::score`]
/// (NCC x sqrt(overlap), `min_overlap`) up to the cylinder's resampling. Pushes (score,
/// hypothesis) of the valid cells; returns the cells evaluated.
///
/// The kernel: `simd` = AVX-512 where the CPU has it, else AVX2 where it has that, else
/// the portable kernel (compiled for AVX2 + FMA where the CPU has them: the kernel before the
/// AVX-512 one, kept as the fallback and as the `baseline` of `vloc bench refine`); both
/// compute the same sums up to rounding.
pub(super) fn coarse_grid_with(kf: &Keyframe, cyl: &Cylinder, k: &Intrinsics, p: &RefineParams, out: &mut Vec<(f64, Hyp)>, simd: bool) -> usize {
    let pts = &kf.levels[COARSE];
    if pts.is_empty() {
        return 0;
    }
    #[cfg(target_arch = "x86_64")]
    if simd && super::kernels::avx512() {
        // SAFETY: the CPU has AVX-512F and FMA (checked above).
        return unsafe { coarse_grid_avx512(&Grid::new(cyl, k, p, LANES), pts, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if simd && super::kernels::avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        return unsafe { coarse_grid_avx2_taps(&Grid::new(cyl, k, p, 8), pts, out) };
    }
    let _ = simd;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for (checked above).
        return unsafe { coarse_grid_avx2(pts, cyl, k, p, out) };
    }
    coarse_grid_portable(pts, cyl, k, p, out)
}

/// The coarse grid for CPUs with AVX2 but not AVX-512, organised as the AVX-512 kernel and
/// vectorised like it: per translation the points' bearings and ranges 8 at a time
/// ([`atan2_avx2`]), per dz their taps built 8 at a time and the visible ones packed with a
/// permutation table (AVX2 has no compress), then every 8-yaw block summed over all taps in
/// registers, for the 24 lanes that hold the 19 grid yaws (the AVX-512 layout's 32 would
/// waste a block), two blocks per pass over the taps. A (translation, dz) with too few points
/// in view for any valid cell is not summed. The sums equal the portable kernel's up to
/// rounding (the projection is the scalar's operations in its order: bit for bit the same taps).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn coarse_grid_avx2_taps(g: &Grid, pts: &Points, out: &mut Vec<(f64, Hyp)>) -> usize {
    use std::arch::x86_64::*;
    let cyl = g.cyl;
    let total = pts.len();
    // Whole vectors plus one for the packed stores' spill.
    let cap = total.div_ceil(8) * 8 + 8;
    let set = _mm256_set1_ps;
    let mut evals = 0;
    // Per point at the current translation: 1 / rho (0 = out of view), fractional column,
    // offsets of columns c0 and c0 + 1 at row 0.
    let (mut inv, mut fxs) = (vec![0f32; cap], vec![0f32; cap]);
    let (mut ca, mut cb) = (vec![0i32; cap], vec![0i32; cap]);
    // Packed taps of the visible points at the current dz.
    let (mut ta, mut tb) = (vec![0i32; cap], vec![0i32; cap]);
    let mut tw: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0f32; cap]);
    let mut sums: Sums = std::array::from_fn(|_| vec![0f32; g.npad]);
    let (near, phi0, inv_dphi, span, lim) = (set(g.near), set(g.phi0), set(g.inv_dphi), set(g.span), set(g.xmax - g.span_hi - 1.0));
    let ny_sub = set((cyl.ny * cyl.sub) as f32);
    let (s0, inv_ds, ylim) = (set(g.s0), set(g.inv_ds), set(g.ymax - 1e-3));
    let pw = _mm256_set1_epi32(cyl.pw as i32);
    // Column c's offset at row 0, (c mod sub) plane_len + c / sub, in exact f32 integer
    // arithmetic (every value < 2^24): q = floor((c + 0.5) / sub) is c / sub for all c >= 0.
    let (sub, inv_sub, plane_len) = (set(cyl.sub as f32), set(1.0 / cyl.sub as f32), set((cyl.pw * cyl.rows) as f32));
    assert!(((cyl.sub * cyl.pw * cyl.rows) as f64) < (1u32 << 24) as f64, "cylinder offsets exact in f32");
    let col_of = |c: __m256| {
        let q = _mm256_floor_ps(_mm256_mul_ps(_mm256_add_ps(c, set(0.5)), inv_sub));
        let r = _mm256_sub_ps(c, _mm256_mul_ps(q, sub));
        _mm256_cvttps_epi32(_mm256_add_ps(_mm256_mul_ps(r, plane_len), q))
    };
    let (zero, one) = (_mm256_setzero_ps(), set(1.0));
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let tail_of = |i: usize| _mm256_cmpgt_epi32(_mm256_set1_epi32((total - i).min(8) as i32), lane);
    for ix in -g.nt..=g.nt {
        for iy in -g.nt..=g.nt {
            let (dx, dy) = g.translation(ix, iy);
            let (vdx, vdy) = (set(dx), set(dy));
            for i in (0..total).step_by(8) {
                let tail = tail_of(i);
                let ox = _mm256_sub_ps(_mm256_maskload_ps(pts.ahead.as_ptr().add(i), tail), vdx);
                let oy = _mm256_sub_ps(_mm256_maskload_ps(pts.left.as_ptr().add(i), tail), vdy);
                let rho = _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(ox, ox), _mm256_mul_ps(oy, oy)));
                let x = _mm256_mul_ps(_mm256_sub_ps(atan2_avx2(oy, ox), phi0), inv_dphi);
                let m = _mm256_and_ps(_mm256_castsi256_ps(tail), _mm256_cmp_ps::<_CMP_GE_OQ>(rho, near));
                let m = _mm256_and_ps(m, _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(x, span), _mm256_cmp_ps::<_CMP_LT_OQ>(x, lim)));
                let xf = _mm256_floor_ps(x);
                _mm256_storeu_ps(inv.as_mut_ptr().add(i), _mm256_and_ps(m, _mm256_div_ps(one, rho)));
                _mm256_storeu_ps(fxs.as_mut_ptr().add(i), _mm256_sub_ps(x, xf));
                // Lanes out of view: column 0 (never read: their inverse range is 0).
                let c0 = _mm256_and_ps(m, _mm256_sub_ps(xf, ny_sub));
                _mm256_storeu_si256(ca.as_mut_ptr().add(i) as *mut __m256i, col_of(c0));
                _mm256_storeu_si256(cb.as_mut_ptr().add(i) as *mut __m256i, col_of(_mm256_add_ps(c0, one)));
            }
            for iz in -g.nz..=g.nz {
                let fdz = set(g.fdz(iz));
                let mut nt = 0usize;
                for i in (0..total).step_by(8) {
                    let vi = _mm256_loadu_ps(inv.as_ptr().add(i));
                    let hz = _mm256_maskload_ps(pts.hz.as_ptr().add(i), tail_of(i));
                    let yf = _mm256_mul_ps(_mm256_sub_ps(_mm256_mul_ps(_mm256_add_ps(hz, fdz), vi), s0), inv_ds);
                    // Lanes past the end have vi = 0 (stored so above).
                    let m = _mm256_and_ps(_mm256_cmp_ps::<_CMP_NEQ_OQ>(vi, zero), _mm256_cmp_ps::<_CMP_GE_OQ>(yf, zero));
                    let bits = _mm256_movemask_ps(_mm256_and_ps(m, _mm256_cmp_ps::<_CMP_LT_OQ>(yf, ylim))) as usize;
                    if bits == 0 {
                        continue;
                    }
                    let yfl = _mm256_floor_ps(yf);
                    let fy = _mm256_sub_ps(yf, yfl);
                    let fx = _mm256_loadu_ps(fxs.as_ptr().add(i));
                    let (gx, gy) = (_mm256_sub_ps(one, fx), _mm256_sub_ps(one, fy));
                    let row = _mm256_mullo_epi32(_mm256_cvttps_epi32(yfl), pw);
                    let a = _mm256_add_epi32(_mm256_loadu_si256(ca.as_ptr().add(i) as *const __m256i), row);
                    let b = _mm256_add_epi32(_mm256_loadu_si256(cb.as_ptr().add(i) as *const __m256i), row);
                    let val = _mm256_maskload_ps(pts.val.as_ptr().add(i), tail_of(i));
                    // The visible lanes moved to the front, in order, and stored at nt (the
                    // lanes behind them are overwritten by the next store or ignored).
                    let perm = _mm256_loadu_si256(PACK[bits].as_ptr() as *const __m256i);
                    let put_i = |dst: &mut Vec<i32>, v: __m256i| _mm256_storeu_si256(dst.as_mut_ptr().add(nt) as *mut __m256i, _mm256_permutevar8x32_epi32(v, perm));
                    put_i(&mut ta, a);
                    put_i(&mut tb, b);
                    let ws = [_mm256_mul_ps(gx, gy), _mm256_mul_ps(fx, gy), _mm256_mul_ps(gx, fy), _mm256_mul_ps(fx, fy), val];
                    for (dst, v) in tw.iter_mut().zip(ws) {
                        _mm256_storeu_ps(dst.as_mut_ptr().add(nt), _mm256_permutevar8x32_ps(v, perm));
                    }
                    nt += bits.count_ones() as usize;
                }
                if too_few(nt, total, g.p.min_overlap) {
                    evals += g.nyaw;
                    continue;
                }
                accumulate_avx2(&cyl.cells, cyl.pw, (&ta[..nt], &tb[..nt]), &tw, &mut sums);
                evals += g.push_cells(&sums, (dx, dy), iz, total, out);
            }
        }
    }
    evals
}

/// Per 8-bit lane mask, the permutation that moves the set lanes to the front in order (the
/// AVX2 stand-in for AVX-512's compress).
static PACK: [[u32; 8]; 256] = {
    let mut t = [[0u32; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut k, mut lane) = (0, 0);
        while lane < 8 {
            if m & (1 << lane) != 0 {
                t[m][k] = lane as u32;
                k += 1;
            }
            lane += 1;
        }
        m += 1;
    }
    t
};

/// [`fast_atan2`] on 8 lanes: the scalar's operations in its order (no fused multiply-adds),
/// so that the coarse grid's columns are the portable kernel's bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn atan2_avx2(y: std::arch::x86_64::__m256, x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let sign = _mm256_set1_ps(-0.0);
    let (ax, ay) = (_mm256_andnot_ps(sign, x), _mm256_andnot_ps(sign, y));
    let (mn, mx) = (_mm256_min_ps(ax, ay), _mm256_max_ps(ax, ay));
    let zero = _mm256_setzero_ps();
    // mx == 0 (both zero): 0 / 0 would be NaN; the scalar version returns 0.
    let a = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(mx, zero), _mm256_div_ps(mn, mx));
    let s = _mm256_mul_ps(a, a);
    let c = _mm256_set1_ps;
    let (add, mul) = (|p, q| _mm256_add_ps(p, q), |p, q| _mm256_mul_ps(p, q));
    let mut p = _mm256_sub_ps(c(0.054_082_715), mul(c(0.012_299_74), s));
    p = add(c(-0.117_695_17), mul(s, p));
    p = add(c(0.194_019_86), mul(s, p));
    p = add(c(-0.332_694_42), mul(s, p));
    p = add(c(0.999_980_07), mul(s, p));
    let mut r = mul(a, p);
    r = _mm256_blendv_ps(r, _mm256_sub_ps(c(std::f32::consts::FRAC_PI_2), r), _mm256_cmp_ps::<_CMP_GT_OQ>(ay, ax));
    r = _mm256_blendv_ps(r, _mm256_sub_ps(c(std::f32::consts::PI), r), _mm256_cmp_ps::<_CMP_LT_OQ>(x, zero));
    _mm256_blendv_ps(r, _mm256_xor_ps(r, sign), _mm256_cmp_ps::<_CMP_LT_OQ>(y, zero))
}

/// The sums of every yaw lane over the packed taps, 8 yaws per step (overwrites `sums`). The
/// count is kept as integers (a true mask lane is -1), which saves the masking of a 1.0.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2(cells: &[f32], pw: usize, (ta, tb): (&[i32], &[i32]), tw: &[Vec<f32>; 5], sums: &mut Sums) {
    use std::arch::x86_64::*;
    let npad = sums[0].len();
    assert!(npad % 8 == 0 && ta.iter().chain(tb).all(|&o| o >= 0 && o as usize + pw + npad <= cells.len()), "taps inside the cylinder");
    let c = cells.as_ptr();
    let mut first = 0;
    while first + 16 <= npad {
        accumulate2_avx2(c, pw, (ta, tb), tw, sums, first);
        first += 16;
    }
    for j0 in (first..npad).step_by(8) {
        let z = _mm256_setzero_ps();
        let mut n = _mm256_setzero_si256();
        let (mut sa, mut saa, mut sb, mut sab, mut sbb) = (z, z, z, z, z);
        for t in 0..ta.len() {
            let (a0, b0) = (c.add(*ta.get_unchecked(t) as usize + j0), c.add(*tb.get_unchecked(t) as usize + j0));
            let w = |k: usize| _mm256_set1_ps(*tw[k].get_unchecked(t));
            let v = _mm256_mul_ps(w(0), _mm256_loadu_ps(a0));
            let v = _mm256_fmadd_ps(w(1), _mm256_loadu_ps(b0), v);
            let v = _mm256_fmadd_ps(w(2), _mm256_loadu_ps(a0.add(pw)), v);
            let b = _mm256_fmadd_ps(w(3), _mm256_loadu_ps(b0.add(pw)), v);
            // Ordered (not NaN) lanes: the yaws that see the point; the others add zero.
            let m = _mm256_cmp_ps::<_CMP_ORD_Q>(b, b);
            let a = w(4);
            let (am, bm) = (_mm256_and_ps(m, a), _mm256_and_ps(m, b));
            n = _mm256_sub_epi32(n, _mm256_castps_si256(m));
            sa = _mm256_add_ps(sa, am);
            saa = _mm256_fmadd_ps(am, am, saa);
            sb = _mm256_add_ps(sb, bm);
            sab = _mm256_fmadd_ps(a, bm, sab);
            sbb = _mm256_fmadd_ps(bm, bm, sbb);
        }
        for (s, v) in sums.iter_mut().zip([_mm256_cvtepi32_ps(n), sa, saa, sb, sab, sbb]) {
            _mm256_storeu_ps(s.as_mut_ptr().add(j0), v);
        }
    }
}

/// Two 8-yaw blocks per pass over the taps: each tap's offsets and weights are loaded once for
/// 16 yaws (one block per pass is bound by those loads: 11 per 8 yaws).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate2_avx2(c: *const f32, pw: usize, (ta, tb): (&[i32], &[i32]), tw: &[Vec<f32>; 5], sums: &mut Sums, j0: usize) {
    use std::arch::x86_64::*;
    let z = _mm256_setzero_ps();
    let zi = _mm256_setzero_si256();
    let (mut n0, mut sa0, mut saa0, mut sb0, mut sab0, mut sbb0) = (zi, z, z, z, z, z);
    let (mut n1, mut sa1, mut saa1, mut sb1, mut sab1, mut sbb1) = (zi, z, z, z, z, z);
    let (w0p, w1p, w2p, w3p, vp) = (tw[0].as_ptr(), tw[1].as_ptr(), tw[2].as_ptr(), tw[3].as_ptr(), tw[4].as_ptr());
    for t in 0..ta.len() {
        let (a0, b0) = (c.add(*ta.get_unchecked(t) as usize + j0), c.add(*tb.get_unchecked(t) as usize + j0));
        let w = |p: *const f32| _mm256_broadcast_ss(&*p.add(t));
        let interp = |o: usize| {
            let v = _mm256_mul_ps(w(w0p), _mm256_loadu_ps(a0.add(o)));
            let v = _mm256_fmadd_ps(w(w1p), _mm256_loadu_ps(b0.add(o)), v);
            let v = _mm256_fmadd_ps(w(w2p), _mm256_loadu_ps(a0.add(pw + o)), v);
            _mm256_fmadd_ps(w(w3p), _mm256_loadu_ps(b0.add(pw + o)), v)
        };
        let (bv0, bv1) = (interp(0), interp(8));
        let a = w(vp);
        let m = _mm256_cmp_ps::<_CMP_ORD_Q>(bv0, bv0);
        let (am, bm) = (_mm256_and_ps(m, a), _mm256_and_ps(m, bv0));
        n0 = _mm256_sub_epi32(n0, _mm256_castps_si256(m));
        sa0 = _mm256_add_ps(sa0, am);
        saa0 = _mm256_fmadd_ps(am, am, saa0);
        sb0 = _mm256_add_ps(sb0, bm);
        sab0 = _mm256_fmadd_ps(a, bm, sab0);
        sbb0 = _mm256_fmadd_ps(bm, bm, sbb0);
        let m = _mm256_cmp_ps::<_CMP_ORD_Q>(bv1, bv1);
        let (am, bm) = (_mm256_and_ps(m, a), _mm256_and_ps(m, bv1));
        n1 = _mm256_sub_epi32(n1, _mm256_castps_si256(m));
        sa1 = _mm256_add_ps(sa1, am);
        saa1 = _mm256_fmadd_ps(am, am, saa1);
        sb1 = _mm256_add_ps(sb1, bm);
        sab1 = _mm256_fmadd_ps(a, bm, sab1);
        sbb1 = _mm256_fmadd_ps(bm, bm, sbb1);
    }
    for (s, v) in sums.iter_mut().zip([_mm256_cvtepi32_ps(n0), sa0, saa0, sb0, sab0, sbb0]) {
        _mm256_storeu_ps(s.as_mut_ptr().add(j0), v);
    }
    for (s, v) in sums.iter_mut().zip([_mm256_cvtepi32_ps(n1), sa1, saa1, sb1, sab1, sbb1]) {
        _mm256_storeu_ps(s.as_mut_ptr().add(j0 + 8), v);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn coarse_grid_avx2(pts: &Points, cyl: &Cylinder, k: &Intrinsics, p: &RefineParams, out: &mut Vec<(f64, Hyp)>) -> usize {
    coarse_grid_portable(pts, cyl, k, p, out)
}

/// The portable body (compiled twice: baseline and AVX2 + FMA, where the loop over the grid
/// yaws vectorises, in 8-lane vectors).
#[inline(always)]
fn coarse_grid_portable(pts: &Points, cyl: &Cylinder, k: &Intrinsics, p: &RefineParams, out: &mut Vec<(f64, Hyp)>) -> usize {
    let nt = (p.grid_m / p.grid_step_m).round() as i64;
    let nz = (p.grid_dz_m / p.grid_dz_step_m).round() as i64;
    let ny = cyl.ny;
    let nyaw = 2 * ny + 1;
    let total = pts.len();
    let mut evals = 0;
    let near = (NEAR_M / cyl.cos_half_fov) as f32;
    let inv_dphi = (1.0 / cyl.dphi) as f32;
    let (phi0, s0, focal_y, inv_ds) = (cyl.phi0 as f32, cyl.s0 as f32, k.fy as f32, cyl.inv_ds as f32);
    let (xmax, ymax) = ((cyl.cols - 1) as f32, (cyl.rows - 1) as f32);
    let span = (ny * cyl.sub) as f32;
    // The reads run to the last padding lane: npad - 1 - ny steps above the point's column.
    let npad = nyaw.div_ceil(8) * 8;
    let span_hi = ((npad - 1 - ny) * cyl.sub) as f32;
    let plane_len = cyl.pw * cyl.rows;
    let plane = |r: usize| &cyl.cells[r * plane_len..(r + 1) * plane_len];
    // Per point: (column X, 1 / rho) at the current translation; invalid points have rho = 0.
    let mut proj: Vec<(f32, f32)> = vec![(0.0, 0.0); total];
    // Accumulators per yaw (struct of arrays, padded to whole 8-lane vectors; the cylinder
    // planes are wide enough for the padding lanes, whose sums are ignored): n, sa, saa, sb, sab, sbb.
    let mut acc = vec![vec![0f32; npad]; 6];
    for ix in -nt..=nt {
        for iy in -nt..=nt {
            let (dx, dy) = ((ix as f64 * p.grid_step_m) as f32, (iy as f64 * p.grid_step_m) as f32);
            for (pp, (&ahead, &left)) in proj.iter_mut().zip(pts.ahead.iter().zip(&pts.left)) {
                let (ox, oy) = (ahead - dx, left - dy);
                let rho = (ox * ox + oy * oy).sqrt();
                let x = (fast_atan2(oy, ox) - phi0) * inv_dphi;
                // Every yaw's columns (x - k sub, k in -ny..=ny, the padding lanes, and the next
                // column) must exist: a point outside them is out of view at every grid yaw.
                *pp = if rho >= near && x >= span && x + span_hi + 1.0 < xmax { (x, 1.0 / rho) } else { (0.0, 0.0) };
            }
            for iz in -nz..=nz {
                let fdz = focal_y * (iz as f64 * p.grid_dz_step_m) as f32;
                for a in acc.iter_mut() {
                    a.fill(0.0);
                }
                for (&(x, inv), (&hz, &val)) in proj.iter().zip(pts.hz.iter().zip(&pts.val)) {
                    if inv == 0.0 {
                        continue;
                    }
                    let yf = ((hz + fdz) * inv - s0) * inv_ds;
                    if !(yf >= 0.0 && yf < ymax - 1e-3) {
                        continue;
                    }
                    // Both are >= 0 here: truncation is the floor.
                    let (xi, yi) = (x as usize, yf as usize);
                    let (fx, fy) = (x - xi as f32, yf - yi as f32);
                    // Column for yaw k (k = ny - j): xi - k sub = (xi - ny sub) + j sub.
                    let c0 = xi - ny * cyl.sub;
                    let c1 = c0 + 1;
                    let (pa, ia) = (plane(c0 % cyl.sub), c0 / cyl.sub);
                    let (pb, ib) = (plane(c1 % cyl.sub), c1 / cyl.sub);
                    let (r0, r1) = (yi * cyl.pw, (yi + 1) * cyl.pw);
                    let (a00, a10) = (&pa[r0 + ia..r0 + ia + npad], &pa[r1 + ia..r1 + ia + npad]);
                    let (b01, b11) = (&pb[r0 + ib..r0 + ib + npad], &pb[r1 + ib..r1 + ib + npad]);
                    let (w00, w01, w10, w11) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy);
                    let (a, aa) = (val, val * val);
                    let [an, asa, asaa, asb, asab, asbb] = &mut acc[..] else { unreachable!("six accumulators") };
                    let (an, asa, asaa) = (&mut an[..npad], &mut asa[..npad], &mut asaa[..npad]);
                    let (asb, asab, asbb) = (&mut asb[..npad], &mut asab[..npad], &mut asbb[..npad]);
                    for j in 0..npad {
                        let b = w00 * a00[j] + w01 * b01[j] + w10 * a10[j] + w11 * b11[j];
                        // NaN (a corner outside the query) = this yaw does not see the point.
                        let valid = b == b;
                        let v = if valid { 1.0 } else { 0.0 };
                        let b = if valid { b } else { 0.0 };
                        an[j] += v;
                        asa[j] += v * a;
                        asaa[j] += v * aa;
                        asb[j] += b;
                        asab[j] += a * b;
                        asbb[j] += b * b;
                    }
                }
                for j in 0..nyaw {
                    evals += 1;
                    let a = [acc[0][j], acc[1][j], acc[2][j], acc[3][j], acc[4][j], acc[5][j]];
                    let n = a[0] as f64;
                    if n < 8.0 || n < p.min_overlap * total as f64 {
                        continue;
                    }
                    let (sa, saa, sb, sab, sbb) = (a[1] as f64, a[2] as f64, a[3] as f64, a[4] as f64, a[5] as f64);
                    let cov = sab - sa * sb / n;
                    let va = saa - sa * sa / n;
                    let vb = sbb - sb * sb / n;
                    if va <= 1e-9 || vb <= 1e-9 {
                        continue;
                    }
                    let kyaw = ny as i64 - j as i64;
                    let h = [dx as f64, dy as f64, kyaw as f64 * p.grid_yaw_step, iz as f64 * p.grid_dz_step_m];
                    out.push((cov / (va * vb).sqrt() * (n / total as f64).sqrt(), h));
                }
            }
        }
    }
    evals
}

/// [`fast_atan2`] on 16 lanes (the same polynomial and octant symmetries).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn atan2_avx512(y: std::arch::x86_64::__m512, x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let abs = |v: __m512| _mm512_abs_ps(v);
    let (ax, ay) = (abs(x), abs(y));
    let (mn, mx) = (_mm512_min_ps(ax, ay), _mm512_max_ps(ax, ay));
    let zero = _mm512_setzero_ps();
    // mx == 0 (both zero): 0 / 0 would be NaN; the scalar version returns 0.
    let nz = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(mx, zero);
    let a = _mm512_maskz_div_ps(nz, mn, mx);
    let s = _mm512_mul_ps(a, a);
    let c = _mm512_set1_ps;
    let mut p = _mm512_fmadd_ps(c(-0.012_299_74), s, c(0.054_082_715));
    p = _mm512_fmadd_ps(p, s, c(-0.117_695_17));
    p = _mm512_fmadd_ps(p, s, c(0.194_019_86));
    p = _mm512_fmadd_ps(p, s, c(-0.332_694_42));
    p = _mm512_fmadd_ps(p, s, c(0.999_980_07));
    let mut r = _mm512_mul_ps(a, p);
    r = _mm512_mask_sub_ps(r, _mm512_cmp_ps_mask::<_CMP_GT_OQ>(ay, ax), c(std::f32::consts::FRAC_PI_2), r);
    r = _mm512_mask_sub_ps(r, _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, zero), c(std::f32::consts::PI), r);
    _mm512_mask_sub_ps(r, _mm512_cmp_ps_mask::<_CMP_LT_OQ>(y, zero), zero, r)
}

/// The coarse grid with 16 points per step in the projection and the tap building (taps of
/// visible points compacted), and 16 yaws per step in the sums.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn coarse_grid_avx512(g: &Grid, pts: &Points, out: &mut Vec<(f64, Hyp)>) -> usize {
    use std::arch::x86_64::*;
    let cyl = g.cyl;
    let total = pts.len();
    let cap = total.div_ceil(16) * 16 + 16;
    let set = _mm512_set1_ps;
    let zero = _mm512_setzero_ps();
    let mut evals = 0;
    // Per point at the current translation: 1 / rho (0 = out of view), fractional column,
    // offsets of columns c0 and c0 + 1 at row 0.
    let (mut inv, mut fxs) = (vec![0f32; cap], vec![0f32; cap]);
    let (mut ca, mut cb) = (vec![0i32; cap], vec![0i32; cap]);
    // Compacted taps of the visible points at the current dz.
    let (mut ta, mut tb) = (vec![0i32; cap], vec![0i32; cap]);
    let mut tw: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0f32; cap]);
    let mut sums: Sums = std::array::from_fn(|_| vec![0f32; g.npad]);
    let (near, phi0, inv_dphi, span, lim) = (set(g.near), set(g.phi0), set(g.inv_dphi), set(g.span), set(g.xmax - g.span_hi - 1.0));
    let ny_sub = _mm512_set1_epi32((cyl.ny * cyl.sub) as i32);
    let (s0, inv_ds, ylim) = (set(g.s0), set(g.inv_ds), set(g.ymax - 1e-3));
    let pw = _mm512_set1_epi32(cyl.pw as i32);
    let one = set(1.0);
    let col_at = g.col_at.as_ptr() as *const i32;
    for ix in -g.nt..=g.nt {
        for iy in -g.nt..=g.nt {
            let (dx, dy) = g.translation(ix, iy);
            let (vdx, vdy) = (set(dx), set(dy));
            for i in (0..total).step_by(16) {
                let rem = total - i;
                let tail: __mmask16 = if rem >= 16 { 0xFFFF } else { (1u16 << rem) - 1 };
                let ox = _mm512_sub_ps(_mm512_maskz_loadu_ps(tail, pts.ahead.as_ptr().add(i)), vdx);
                let oy = _mm512_sub_ps(_mm512_maskz_loadu_ps(tail, pts.left.as_ptr().add(i)), vdy);
                let rho = _mm512_sqrt_ps(_mm512_fmadd_ps(ox, ox, _mm512_mul_ps(oy, oy)));
                let x = _mm512_mul_ps(_mm512_sub_ps(atan2_avx512(oy, ox), phi0), inv_dphi);
                let m = tail
                    & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(rho, near)
                    & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, span)
                    & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, lim);
                let xf = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(x);
                _mm512_storeu_ps(inv.as_mut_ptr().add(i), _mm512_maskz_div_ps(m, one, rho));
                _mm512_storeu_ps(fxs.as_mut_ptr().add(i), _mm512_sub_ps(x, xf));
                let c0 = _mm512_sub_epi32(_mm512_cvttps_epi32(xf), ny_sub);
                let ga = _mm512_mask_i32gather_epi32::<4>(_mm512_setzero_si512(), m, c0, col_at);
                let gb = _mm512_mask_i32gather_epi32::<4>(_mm512_setzero_si512(), m, _mm512_add_epi32(c0, _mm512_set1_epi32(1)), col_at);
                _mm512_storeu_si512(ca.as_mut_ptr().add(i) as *mut __m512i, ga);
                _mm512_storeu_si512(cb.as_mut_ptr().add(i) as *mut __m512i, gb);
            }
            for iz in -g.nz..=g.nz {
                let fdz = set(g.fdz(iz));
                let mut nt = 0usize;
                for i in (0..total).step_by(16) {
                    let rem = total - i;
                    let tail: __mmask16 = if rem >= 16 { 0xFFFF } else { (1u16 << rem) - 1 };
                    let vi = _mm512_loadu_ps(inv.as_ptr().add(i));
                    let hz = _mm512_maskz_loadu_ps(tail, pts.hz.as_ptr().add(i));
                    let yf = _mm512_mul_ps(_mm512_sub_ps(_mm512_mul_ps(_mm512_add_ps(hz, fdz), vi), s0), inv_ds);
                    let m = tail
                        & _mm512_cmp_ps_mask::<_CMP_NEQ_OQ>(vi, zero)
                        & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(yf, zero)
                        & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(yf, ylim);
                    if m == 0 {
                        continue;
                    }
                    let yfl = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(yf);
                    let fy = _mm512_sub_ps(yf, yfl);
                    let fx = _mm512_loadu_ps(fxs.as_ptr().add(i));
                    let (gx, gy) = (_mm512_sub_ps(one, fx), _mm512_sub_ps(one, fy));
                    let row = _mm512_mullo_epi32(_mm512_cvttps_epi32(yfl), pw);
                    let a = _mm512_add_epi32(_mm512_loadu_si512(ca.as_ptr().add(i) as *const __m512i), row);
                    let b = _mm512_add_epi32(_mm512_loadu_si512(cb.as_ptr().add(i) as *const __m512i), row);
                    let val = _mm512_maskz_loadu_ps(tail, pts.val.as_ptr().add(i));
                    let put_i = |dst: &mut Vec<i32>, v: __m512i| _mm512_storeu_si512(dst.as_mut_ptr().add(nt) as *mut __m512i, _mm512_maskz_compress_epi32(m, v));
                    put_i(&mut ta, a);
                    put_i(&mut tb, b);
                    let ws = [_mm512_mul_ps(gx, gy), _mm512_mul_ps(fx, gy), _mm512_mul_ps(gx, fy), _mm512_mul_ps(fx, fy), val];
                    for (dst, v) in tw.iter_mut().zip(ws) {
                        _mm512_storeu_ps(dst.as_mut_ptr().add(nt), _mm512_maskz_compress_ps(m, v));
                    }
                    nt += m.count_ones() as usize;
                }
                if too_few(nt, total, g.p.min_overlap) {
                    evals += g.nyaw;
                    continue;
                }
                accumulate_avx512(&cyl.cells, cyl.pw, (&ta[..nt], &tb[..nt]), &tw, &mut sums);
                evals += g.push_cells(&sums, (dx, dy), iz, total, out);
            }
        }
    }
    evals
}

/// The sums of every yaw lane over the `nt` compacted taps (overwrites `sums`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn accumulate_avx512(cells: &[f32], pw: usize, (ta, tb): (&[i32], &[i32]), tw: &[Vec<f32>; 5], sums: &mut Sums) {
    use std::arch::x86_64::*;
    let npad = sums[0].len();
    debug_assert!(ta.iter().chain(tb).all(|&o| o as usize + pw + npad <= cells.len()));
    let c = cells.as_ptr();
    let one = _mm512_set1_ps(1.0);
    for j0 in (0..npad).step_by(LANES) {
        let z = _mm512_setzero_ps();
        let (mut n, mut sa, mut saa, mut sb, mut sab, mut sbb) = (z, z, z, z, z, z);
        for t in 0..ta.len() {
            let (a0, b0) = (c.add(ta[t] as usize + j0), c.add(tb[t] as usize + j0));
            let w = |k: usize| _mm512_set1_ps(*tw[k].get_unchecked(t));
            let v = _mm512_mul_ps(w(0), _mm512_loadu_ps(a0));
            let v = _mm512_fmadd_ps(w(1), _mm512_loadu_ps(b0), v);
            let v = _mm512_fmadd_ps(w(2), _mm512_loadu_ps(a0.add(pw)), v);
            let b = _mm512_fmadd_ps(w(3), _mm512_loadu_ps(b0.add(pw)), v);
            // Ordered (not NaN) lanes: the yaws that see the point.
            let m = _mm512_cmp_ps_mask::<_CMP_ORD_Q>(b, b);
            let a = w(4);
            n = _mm512_mask_add_ps(n, m, n, one);
            sa = _mm512_mask_add_ps(sa, m, sa, a);
            saa = _mm512_mask3_fmadd_ps(a, a, saa, m);
            sb = _mm512_mask_add_ps(sb, m, sb, b);
            sab = _mm512_mask3_fmadd_ps(a, b, sab, m);
            sbb = _mm512_mask3_fmadd_ps(b, b, sbb, m);
        }
        for (s, v) in sums.iter_mut().zip([n, sa, saa, sb, sab, sbb]) {
            _mm512_storeu_ps(s.as_mut_ptr().add(j0), v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::kernels::score;
    use super::super::test_view;
    use super::super::LEVELS;
    use super::*;
    use crate::geometry::{relative, Pose};

    #[test]
    fn vector_coarse_grids_equal_the_portable_one() {
        // The tap-compacting kernels (AVX-512, AVX2: whichever this CPU runs) against the
        // portable kernel: the same valid cells in the same order, scores equal up to rounding.
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        let db = Pose::from_degrees(2.0, 3.0, 0.0, 10.0);
        let (im, d) = test_view(&db, &k);
        let (qi, _) = test_view(&Pose::from_degrees(3.0, 3.5, 0.0, 30.0), &k);
        let p = RefineParams::default();
        let kf = Keyframe::new(&im, &d, &k, &p.max_points);
        let q = QueryPyramid::new(&qi);
        let kc = k.level(LEVELS[COARSE]);
        let cyl = Cylinder::new(&q, &kc, &p);
        let mut want = Vec::new();
        let evals = coarse_grid_portable(&kf.levels[COARSE], &cyl, &kc, &p, &mut want);
        let mut runs = Vec::new();
        let mut simd = Vec::new();
        runs.push(("simd", coarse_grid_with(&kf, &cyl, &kc, &p, &mut simd, true), simd));
        #[cfg(target_arch = "x86_64")]
        if super::super::kernels::avx2() {
            let mut v = Vec::new();
            let n = unsafe { coarse_grid_avx2_taps(&Grid::new(&cyl, &kc, &p, 8), &kf.levels[COARSE], &mut v) };
            runs.push(("avx2", n, v));
        }
        assert!(want.len() > evals / 4, "{} valid cells of {evals}", want.len());
        for (name, n, got) in runs {
            assert_eq!(n, evals, "{name}");
            assert_eq!(got.len(), want.len(), "{name}: valid cells");
            for ((a, ha), (b, hb)) in want.iter().zip(&got) {
                assert_eq!(ha, hb, "{name}");
                assert!((a - b).abs() < 1e-3, "{name} {ha:?}: {b} vs {a}");
            }
        }
    }

    #[test]
    fn cylinder_coarse_grid_agrees_with_the_direct_score() {
        // The cylinder resamples the coarse query; its grid scores must track the direct warp's
        // on every cell (the seeds are then re-scored exactly) and peak at the same hypothesis.
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        let db = Pose::from_degrees(2.0, 3.0, 0.0, 10.0);
        let truth = Pose::from_degrees(3.0, 3.5, 0.0, 30.0);
        let (im, d) = test_view(&db, &k);
        let (qi, _) = test_view(&truth, &k);
        let p = RefineParams::default();
        let kf = Keyframe::new(&im, &d, &k, &p.max_points);
        let q = QueryPyramid::new(&qi);
        let kc = k.level(LEVELS[COARSE]);
        let cyl = Cylinder::new(&q, &kc, &p);
        let mut grid = Vec::new();
        let evals = coarse_grid_with(&kf, &cyl, &kc, &p, &mut grid, true);
        assert_eq!(evals, 3 * 13 * 13 * 19);
        assert!(grid.len() > evals / 4, "{} valid cells", grid.len());
        let mut worst = 0f64;
        let mut matched = 0;
        for (s, h) in &grid {
            if let Some(e) = score(&kf, &q, &kc, COARSE, *h, p.min_overlap, true) {
                worst = worst.max((s - e).abs());
                matched += 1;
            }
        }
        assert!(matched > grid.len() * 9 / 10, "{matched} of {}", grid.len());
        assert!(worst < 0.15, "max |cylinder - direct| = {worst}");
        let best = grid.iter().max_by(|a, b| a.0.total_cmp(&b.0)).unwrap().1;
        let direct = grid.iter().filter_map(|(_, h)| Some((score(&kf, &q, &kc, COARSE, *h, p.min_overlap, true)?, *h))).max_by(|a, b| a.0.total_cmp(&b.0)).unwrap().1;
        assert_eq!(best, direct, "the cylinder and the direct warp peak at the same cell");
        let r = relative(&truth, &db);
        assert!((best[0] - r.dx).abs() <= 0.5 && (best[1] - r.dy).abs() <= 0.5 && (best[2] - r.dyaw).abs() <= 5.1f64.to_radians(), "{best:?} vs {r:?}");
    }

    /// A keyframe and a query cylinder of the synthetic room: database pose (x, y, yaw deg),
    /// the query displaced from it by (dx, dy, dyaw deg).
    fn scene(db: (f64, f64, f64), d: (f64, f64, f64)) -> (Keyframe, QueryPyramid, Intrinsics, RefineParams) {
        let k = Intrinsics::from_hfov(224, 224, 73.74f64.to_radians());
        let (im, dm) = test_view(&Pose::from_degrees(db.0, db.1, 0.0, db.2), &k);
        let (qi, _) = test_view(&Pose::from_degrees(db.0 + d.0, db.1 + d.1, 0.0, db.2 + d.2), &k);
        let p = RefineParams::default();
        let kf = Keyframe::new(&im, &dm, &k, &p.max_points);
        (kf, QueryPyramid::new(&qi), k.level(LEVELS[COARSE]), p)
    }

    #[test]
    fn the_pack_table_moves_the_set_lanes_to_the_front_in_order() {
        for m in 0..256usize {
            let set: Vec<u32> = (0..8).filter(|l| m & (1 << l) != 0).collect();
            assert_eq!(&PACK[m][..set.len()], &set[..], "mask {m:08b}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn atan2_avx2_is_the_scalar_bit_for_bit() {
        if !super::super::kernels::avx2() {
            return;
        }
        use std::arch::x86_64::*;
        let mut cases: Vec<(f32, f32)> = vec![(0.0, 0.0), (-0.0, 0.0), (0.0, -1.0), (-0.0, -1.0), (1.0, 1.0), (-1.0, -1.0), (3.0, 0.0), (0.0, 3.0)];
        for i in 0..4000 {
            let t = -3.2 + i as f32 * 0.0016;
            let r = [1e-3f32, 0.7, 9.0, 250.0][i % 4];
            cases.push((r * t.sin(), r * t.cos()));
        }
        for c in cases.chunks(8) {
            let mut ys = [0f32; 8];
            let mut xs = [0f32; 8];
            for (j, &(y, x)) in c.iter().enumerate() {
                (ys[j], xs[j]) = (y, x);
            }
            let mut got = [0f32; 8];
            unsafe { _mm256_storeu_ps(got.as_mut_ptr(), atan2_avx2(_mm256_loadu_ps(ys.as_ptr()), _mm256_loadu_ps(xs.as_ptr()))) };
            for j in 0..8 {
                assert_eq!(got[j].to_bits(), fast_atan2(ys[j], xs[j]).to_bits(), "atan2({}, {})", ys[j], xs[j]);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 12, ..Default::default() })]
        #[test]
        fn the_avx2_coarse_grid_is_the_portable_one(x in 1.0f64..6.0, y in 1.0f64..6.0, yaw in -180.0f64..180.0,
                                                    dx in -2.5f64..2.5, dy in -2.5f64..2.5, dyaw in -40.0f64..40.0) {
            #[cfg(target_arch = "x86_64")]
            if super::super::kernels::avx2() {
                let (kf, q, kc, p) = scene((x, y, yaw), (dx, dy, dyaw));
                let cyl = Cylinder::new(&q, &kc, &p);
                let pts = &kf.levels[COARSE];
                let (mut want, mut got) = (Vec::new(), Vec::new());
                let n = coarse_grid_portable(pts, &cyl, &kc, &p, &mut want);
                let m = unsafe { coarse_grid_avx2_taps(&Grid::new(&cyl, &kc, &p, 8), pts, &mut got) };
                proptest::prop_assert_eq!(n, m);
                proptest::prop_assert_eq!(want.len(), got.len());
                for ((a, ha), (b, hb)) in want.iter().zip(&got) {
                    proptest::prop_assert_eq!(ha, hb);
                    proptest::prop_assert!((a - b).abs() < 1e-3, "{:?}: {} vs {}", ha, b, a);
                }
            }
        }
    }
}
