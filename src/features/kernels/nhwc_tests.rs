//! The NHWC kernels against candle's convolutions, both paths (AVX-512 when present, portable).

use super::*;
use super::layers::same_padding;
use super::depthwise::*;
use super::pointwise::*;
use super::stem::*;
use candle_core::Device;

fn rand(shape: &[usize], seed: u64) -> Tensor {
    // A deterministic pseudo-random tensor (candle's randn is not seedable on the CPU).
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn nchw_to_nhwc(t: &Tensor) -> Vec<f32> {
    t.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)
}

/// Both paths (AVX-512 when present, portable always) equal candle's grouped conv2d on the
/// explicitly padded input, for the Lite0 kernel/stride pairs and odd/even/tiny sizes.
#[test]
fn depthwise_matches_grouped_conv() {
    for &(k, s, h, w, c) in &[(3, 1, 7, 19, 32), (3, 2, 8, 8, 16), (5, 2, 9, 21, 48), (5, 1, 4, 5, 32), (3, 2, 1, 1, 16), (5, 1, 14, 14, 20), (5, 1, 7, 7, 32), (5, 2, 14, 14, 16), (3, 1, 5, 30, 16), (5, 2, 6, 2, 16)] {
        let x = rand(&[1, c, h, w], 1);
        let wt = rand(&[c, 1, k, k], 2);
        let b = rand(&[c], 3);
        let (pt, pb) = same_padding(h, k, s);
        let (pl, pr) = same_padding(w, k, s);
        let xp = x.pad_with_zeros(2, pt, pb).unwrap().pad_with_zeros(3, pl, pr).unwrap();
        let want = xp.conv2d(&wt, 0, s, 1, c).unwrap().broadcast_add(&b.reshape((1, c, 1, 1)).unwrap()).unwrap();
        let want = nchw_to_nhwc(&want.clamp(0f32, 6f32).unwrap());
        let op = Depthwise::new(&wt, &b, s, Act::Relu6).unwrap();
        let xin = nchw_to_nhwc(&x);
        let (oh, ow) = op.out_size(h, w);
        assert_eq!(oh * ow * c, want.len());
        for fast in [false, simd()] {
            for par in [false, true] {
                // Whole map, then in bands of 1 and 3 output rows fed only the input rows they need.
                for band in [oh, 1, 3] {
                    let mut got = vec![f32::NAN; want.len()];
                    for y0 in (0..oh).step_by(band) {
                        let oy = y0..(y0 + band).min(oh);
                        let need = op.input_rows(h, oy.clone());
                        let xs = &xin[need.start * w * c..need.end * w * c];
                        op.run_rows_with(xs, need.start, (h, w), oy.clone(), &mut got[oy.start * ow * c..oy.end * ow * c], par, fast);
                    }
                    let d = max_diff(&got, &want);
                    assert!(d < 1e-5, "k{k} s{s} {h}x{w}x{c} fast {fast} par {par} band {band}: max diff {d}");
                }
                // Three copies of the image as one batch.
                let x3 = [&xin[..], &xin[..], &xin[..]].concat();
                let mut got = vec![f32::NAN; 3 * want.len()];
                op.run_images_with(&x3, 3, (h, w), &mut got, par, fast);
                let d = max_diff(&got, &[&want[..], &want[..], &want[..]].concat());
                assert!(d < 1e-5, "k{k} s{s} {h}x{w}x{c} fast {fast} par {par} batch of 3: max diff {d}");
            }
        }
    }
}

/// The 1x1 kernel with every panel width (cout 16, 24, 40, 112, 200: masked tails), tile
/// remainders (p not a multiple of 6/8/12/16), maps of more than 256 rows (several pieces per
/// panel), ReLU6 and the fused residual, and 600-700 input channels (weight strips longer than L1).
#[test]
fn pointwise_matches_conv2d() {
    for &(p, cin, cout, skip) in &[(37, 5, 16, false), (53, 16, 24, true), (7, 24, 40, false), (100, 33, 112, true), (49, 64, 200, false), (30, 600, 24, false), (45, 700, 40, true), (197, 48, 64, false), (301, 20, 72, true), (530, 9, 136, false)] {
        let x = rand(&[1, cin, 1, p], 4);
        let wt = rand(&[cout, cin, 1, 1], 5);
        let b = rand(&[cout], 6);
        let res = rand(&[p, cout], 7).flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let y = x.conv2d(&wt, 0, 1, 1, 1).unwrap().broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap()).unwrap();
        let mut want = nchw_to_nhwc(&y.clamp(0f32, 6f32).unwrap());
        if skip {
            want.iter_mut().zip(&res).for_each(|(w, r)| *w += r);
        }
        let op = Pointwise::new(&wt, &b, Act::Relu6).unwrap();
        let xin = nchw_to_nhwc(&x);
        for fast in [false, simd()] {
            for par in [false, true] {
                let mut got = vec![f32::NAN; p * cout];
                op.run_with(&xin, p, &mut got, skip.then_some(&res[..]), par, fast);
                let d = max_diff(&got, &want);
                let tol = 1e-4 * (cin as f32 / 64.0).max(1.0);
                assert!(d < tol, "p {p} {cin}->{cout} skip {skip} fast {fast} par {par}: max diff {d}");
            }
        }
    }
}

#[test]
fn stem_matches_padded_conv2d() {
    // Rows of one checked pixel, checked and unchecked tiles of 8 (AVX-512) and 6 (AVX2) pixels
    // (40 wide, s1 19 wide), channel counts that are and are not multiples of 16.
    for &(h, w, cout, s) in &[(16, 16, 32, 2), (15, 9, 24, 2), (5, 6, 32, 1), (6, 40, 32, 2), (4, 19, 16, 1), (3, 40, 64, 2), (3, 19, 48, 1)] {
        let x = rand(&[1, 3, h, w], 8);
        let wt = rand(&[cout, 3, 3, 3], 9);
        let b = rand(&[cout], 10);
        let (pt, pb) = same_padding(h, 3, s);
        let (pl, pr) = same_padding(w, 3, s);
        let xp = x.pad_with_zeros(2, pt, pb).unwrap().pad_with_zeros(3, pl, pr).unwrap();
        let y = xp.conv2d(&wt, 0, s, 1, 1).unwrap().broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap()).unwrap();
        let want = nchw_to_nhwc(&y.clamp(0f32, 6f32).unwrap());
        let op = Stem::new(&wt, &b, s, Act::Relu6).unwrap();
        let xin: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        for fast in [false, simd()] {
            let mut got = vec![f32::NAN; want.len()];
            op.run_with(&xin, h, w, &mut got, true, fast);
            let d = max_diff(&got, &want);
            assert!(d < 1e-5, "{h}x{w} -> {cout} s{s} fast {fast}: max diff {d}");
        }
    }
}

#[test]
fn mean_rows_is_the_spatial_mean() {
    let x = rand(&[1, 6, 7, 5], 11);
    let want: Vec<f32> = x.flatten_from(2).unwrap().mean(2).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let mut got = vec![0f32; 6];
    mean_rows(&nchw_to_nhwc(&x), 35, 6, &mut got);
    assert!(max_diff(&got, &want) < 1e-6);
}
