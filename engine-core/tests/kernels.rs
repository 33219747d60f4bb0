//! Kernel tests: fast paths against the naive references, PyTorch values,
//! and error (not panic) on bad shapes.
//!
//! PyTorch expectations live in `tests/data/kernels/*.f32` (raw little-endian
//! float32), written by `tests/data/kernels/gen_kernels.py`. Inputs are not
//! stored; both sides compute them with
//!
//! ```python
//! def gen(n, a=0.37, b=0.1, s=1.0, o=0.0):
//!     return torch.tensor(np.array([o + s * math.sin(a * i + b) for i in range(n)],
//!                                  dtype=np.float64).astype(np.float32))
//! # e.g. conv: x = gen(c_in*h*w); w = gen(c_out*c_in*k*k, 0.73, 0.5, 0.2); b = gen(c_out, 1.3, 0.2, 0.1)
//! y = F.conv2d(x.view(1, c_in, h, w), w.view(c_out, c_in, k, k), b, stride=s, padding=p)[0]
//! ```
//!
//! (the script pins `ATEN_CPU_CAPABILITY=default` and one thread).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: a failed unwrap is a failed test

use engine_core::kernels::*;

// ---------------------------------------------------------------- helpers --

/// `float32(o + s * sin(a * i + b))`, as `gen` in gen_kernels.py.
fn gen(n: usize, a: f64, b: f64, s: f64, o: f64) -> Vec<f32> {
    (0..n).map(|i| (o + s * (a * i as f64 + b).sin()) as f32).collect()
}

fn x_gen(n: usize) -> Vec<f32> {
    gen(n, 0.37, 0.1, 1.0, 0.0)
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    assert_eq!(bytes.len() % 4, 0);
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

macro_rules! torch_data {
    ($name:literal) => {
        floats(include_bytes!(concat!("data/kernels/", $name, ".f32")))
    };
}

/// Deterministic uniform values in [-1, 1).
fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(0x2545_F491_4F6C_DD1D);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32) / ((1u64 << 23) as f32) - 1.0
        })
        .collect()
}

/// Distance in units in the last place (NaNs compare equal to NaNs only).
fn ulps(a: f32, b: f32) -> u64 {
    if a.is_nan() || b.is_nan() {
        return if a.is_nan() && b.is_nan() { 0 } else { u64::MAX };
    }
    let key = |x: f32| {
        let i = x.to_bits() as i32;
        if i < 0 {
            -i64::from(i & 0x7fff_ffff)
        } else {
            i64::from(i)
        }
    };
    (key(a) - key(b)).unsigned_abs()
}

fn max_ulps(got: &[f32], want: &[f32]) -> u64 {
    assert_eq!(got.len(), want.len());
    got.iter().zip(want).map(|(&g, &w)| ulps(g, w)).max().unwrap_or(0)
}

/// |got - want| <= rel * scale + abs, element-wise.
fn assert_close(what: &str, got: &[f32], want: &[f32], scale: &[f32], rel: f32, abs: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    assert_eq!(got.len(), scale.len(), "{what}: length of scale");
    for (i, ((&g, &w), &s)) in got.iter().zip(want).zip(scale).enumerate() {
        let tol = rel * s + abs;
        assert!((g - w).abs() <= tol, "{what}[{i}]: got {g}, want {w} (tol {tol})");
    }
}

fn abs_vec(v: &[f32]) -> Vec<f32> {
    v.iter().map(|x| x.abs()).collect()
}

// ------------------------------------------------------------------- gemm --

const GEMM_SIZES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 17, 3),
    (3, 17, 65),
    (17, 3, 1),
    (4, 16, 256),
    (5, 33, 257),
    (65, 1, 17),
    (7, 65, 513),
    (64, 64, 64),
    (130, 70, 300),
    (2, 100, 1000),
    (0, 3, 4),
    (3, 0, 4),
    (3, 4, 0),
];

#[test]
fn gemm_nt_matches_reference() {
    for (t, &(m, n, k)) in GEMM_SIZES.iter().enumerate() {
        let a = rand_vec(m * k, 3 * t as u64);
        let b = rand_vec(n * k, 3 * t as u64 + 1);
        let bias = rand_vec(n, 3 * t as u64 + 2);
        // Error scale: sum_p |a||b| + |bias|.
        let mut scale = vec![0.0; m * n];
        gemm_nt_reference(m, n, k, &abs_vec(&a), &abs_vec(&b), Some(&abs_vec(&bias)), &mut scale).unwrap();
        for with_bias in [false, true] {
            let bias = with_bias.then_some(bias.as_slice());
            let mut want = vec![f32::NAN; m * n];
            let mut got = vec![f32::NAN; m * n];
            gemm_nt_reference(m, n, k, &a, &b, bias, &mut want).unwrap();
            gemm_nt(m, n, k, &a, &b, bias, &mut got).unwrap();
            assert_close(&format!("gemm_nt {m}x{n}x{k} bias={with_bias}"), &got, &want, &scale, 1e-5, 1e-30);
            let mut lin = vec![f32::NAN; m * n];
            linear(&a, m, k, &b, bias, n, &mut lin).unwrap();
            assert_eq!(lin, got, "linear is gemm_nt");
        }
    }
}

#[test]
fn gemm_nn_matches_reference() {
    for (t, &(m, n, k)) in GEMM_SIZES.iter().enumerate() {
        let a = rand_vec(m * k, 100 + 3 * t as u64);
        let b = rand_vec(k * n, 101 + 3 * t as u64);
        let bias = rand_vec(m, 102 + 3 * t as u64);
        let mut scale = vec![0.0; m * n];
        gemm_nn_reference(m, n, k, &abs_vec(&a), &abs_vec(&b), Some(&abs_vec(&bias)), &mut scale).unwrap();
        for with_bias in [false, true] {
            let bias = with_bias.then_some(bias.as_slice());
            let mut want = vec![f32::NAN; m * n];
            let mut got = vec![f32::NAN; m * n];
            gemm_nn_reference(m, n, k, &a, &b, bias, &mut want).unwrap();
            gemm_nn(m, n, k, &a, &b, bias, &mut got).unwrap();
            assert_close(&format!("gemm_nn {m}x{n}x{k} bias={with_bias}"), &got, &want, &scale, 1e-5, 1e-30);
        }
    }
}

#[test]
fn gemm_small_exact() {
    // [[1,2,3],[4,5,6]] x [[1,0,1],[0,1,0]]^T + [10, 20]
    let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let b = [1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
    let mut c = [0.0; 4];
    gemm_nt(2, 2, 3, &a, &b, Some(&[10.0, 20.0]), &mut c).unwrap();
    assert_eq!(c, [14.0, 22.0, 20.0, 25.0]);
    // Same product as gemm_nn with B = b^T (3x2) and a per-row bias.
    let bt = [1.0, 0.0, 0.0, 1.0, 1.0, 0.0];
    gemm_nn(2, 2, 3, &a, &bt, Some(&[10.0, 20.0]), &mut c).unwrap();
    assert_eq!(c, [14.0, 12.0, 30.0, 25.0]);
    // k = 0: the output is the bias.
    gemm_nt(2, 3, 0, &[], &[], Some(&[1.0, 2.0, 3.0]), &mut [0.0; 6]).unwrap();
    let mut c = [9.0; 6];
    gemm_nn(2, 3, 0, &[], &[], Some(&[1.0, 2.0]), &mut c).unwrap();
    assert_eq!(c, [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]);
}

// ------------------------------------------------------------------- conv --

struct ConvCase {
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
}

impl ConvCase {
    fn out_dims(&self) -> (usize, usize) {
        conv2d_out_dims(self.h, self.w, self.kh, self.kw, self.stride, self.pad).unwrap()
    }

    fn kdim(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    fn run(&self, x: &[f32], wt: &[f32], b: Option<&[f32]>, scratch: &mut [f32]) -> Vec<f32> {
        let (oh, ow) = self.out_dims();
        let mut out = vec![f32::NAN; self.c_out * oh * ow];
        conv2d(
            x,
            self.c_in,
            self.h,
            self.w,
            wt,
            b,
            self.c_out,
            self.kh,
            self.kw,
            self.stride,
            self.pad,
            scratch,
            &mut out,
        )
        .unwrap();
        out
    }

    fn reference(&self, x: &[f32], wt: &[f32], b: Option<&[f32]>) -> Vec<f32> {
        let (oh, ow) = self.out_dims();
        let mut out = vec![f32::NAN; self.c_out * oh * ow];
        conv2d_reference(
            x,
            self.c_in,
            self.h,
            self.w,
            wt,
            b,
            self.c_out,
            self.kh,
            self.kw,
            self.stride,
            self.pad,
            &mut out,
        )
        .unwrap();
        out
    }

    /// Scratch lengths to try: the default, the minimum (16-pixel tiles),
    /// an odd size, and a whole-image one.
    fn scratch_lens(&self) -> Vec<usize> {
        let (oh, ow) = self.out_dims();
        let k = self.kdim();
        let npix = oh * ow;
        vec![
            conv2d_scratch_len(self.c_in, self.kh, self.kw, oh, ow),
            k * npix.min(16),
            k * 37 + 5,
            conv2d_scratch_len_for_tile(self.c_in, self.kh, self.kw, oh, ow, usize::MAX),
        ]
    }
}

#[test]
fn conv2d_matches_reference() {
    #[rustfmt::skip]
    let cases = [
        // c_in, h, w, c_out, kh, kw, stride, pad
        (1, 1, 1, 1, 1, 1, 1, 0),
        (3, 19, 21, 4, 7, 7, 2, 3),
        (5, 9, 8, 6, 3, 3, 1, 1),
        (4, 11, 10, 3, 3, 3, 2, 1),
        (6, 9, 7, 5, 1, 1, 2, 0),
        (7, 5, 6, 3, 1, 1, 1, 0),
        (17, 13, 65, 9, 3, 3, 1, 1),
        (3, 17, 17, 65, 3, 3, 2, 1),
        (2, 7, 9, 3, 1, 3, 1, 0),
        (2, 7, 9, 3, 3, 1, 3, 2),
        (1, 2, 3, 2, 5, 4, 1, 2),
        (65, 6, 6, 17, 3, 3, 1, 1),
        (8, 33, 31, 16, 1, 1, 1, 1),
        (4, 40, 40, 8, 3, 3, 1, 1),
        (3, 64, 64, 4, 7, 7, 2, 3),
    ];
    for (t, &(c_in, h, w, c_out, kh, kw, stride, pad)) in cases.iter().enumerate() {
        let cc = ConvCase { c_in, h, w, c_out, kh, kw, stride, pad };
        let x = rand_vec(c_in * h * w, 1000 + 3 * t as u64);
        let wt = rand_vec(c_out * cc.kdim(), 1001 + 3 * t as u64);
        let b = rand_vec(c_out, 1002 + 3 * t as u64);
        let scale = cc.reference(&abs_vec(&x), &abs_vec(&wt), Some(&abs_vec(&b)));
        for bias in [None, Some(b.as_slice())] {
            let want = cc.reference(&x, &wt, bias);
            for len in cc.scratch_lens() {
                let mut scratch = vec![f32::NAN; len];
                let got = cc.run(&x, &wt, bias, &mut scratch);
                let what = format!("conv case {t} scratch {len} bias {}", bias.is_some());
                assert_close(&what, &got, &want, &scale, 1e-5, 1e-30);
            }
        }
    }
}

#[test]
fn conv2d_matches_torch() {
    #[rustfmt::skip]
    let cases: [(&str, Vec<f32>, ConvCase); 6] = [
        ("7x7 s2 p3", torch_data!("conv_7x7_s2_p3"), ConvCase { c_in: 3, h: 19, w: 21, c_out: 4, kh: 7, kw: 7, stride: 2, pad: 3 }),
        ("3x3 s1 p1", torch_data!("conv_3x3_s1_p1"), ConvCase { c_in: 5, h: 9, w: 8, c_out: 6, kh: 3, kw: 3, stride: 1, pad: 1 }),
        ("3x3 s2 p1", torch_data!("conv_3x3_s2_p1"), ConvCase { c_in: 4, h: 11, w: 10, c_out: 3, kh: 3, kw: 3, stride: 2, pad: 1 }),
        ("1x1 s2 p0", torch_data!("conv_1x1_s2_p0"), ConvCase { c_in: 6, h: 9, w: 7, c_out: 5, kh: 1, kw: 1, stride: 2, pad: 0 }),
        ("1x1 s1 p0", torch_data!("conv_1x1_s1_p0"), ConvCase { c_in: 7, h: 5, w: 6, c_out: 3, kh: 1, kw: 1, stride: 1, pad: 0 }),
        ("3x3 s1 p1 wide", torch_data!("conv_3x3_s1_p1_wide"), ConvCase { c_in: 16, h: 20, w: 23, c_out: 8, kh: 3, kw: 3, stride: 1, pad: 1 }),
    ];
    for (name, want, cc) in &cases {
        let x = x_gen(cc.c_in * cc.h * cc.w);
        let wt = gen(cc.c_out * cc.kdim(), 0.73, 0.5, 0.2, 0.0);
        let b = gen(cc.c_out, 1.3, 0.2, 0.1, 0.0);
        let scale = cc.reference(&abs_vec(&x), &abs_vec(&wt), Some(&abs_vec(&b)));
        let reference = cc.reference(&x, &wt, Some(&b));
        assert_close(&format!("conv_reference {name} vs torch"), &reference, want, &scale, 1e-5, 0.0);
        for len in cc.scratch_lens() {
            let mut scratch = vec![f32::NAN; len];
            let got = cc.run(&x, &wt, Some(&b), &mut scratch);
            assert_close(&format!("conv2d {name} (scratch {len}) vs torch"), &got, want, &scale, 1e-5, 0.0);
        }
    }
}

#[test]
fn conv2d_scratch_sizes() {
    // ResNet-50 layer1 3x3 at 512x512 input: 64 ch at 128x128.
    assert_eq!(conv2d_scratch_len(64, 3, 3, 128, 128), 576 * CONV_TILE_PIXELS);
    // Small outputs need only the whole image.
    assert_eq!(conv2d_scratch_len(3, 7, 7, 10, 11), 147 * 110);
    assert_eq!(conv2d_scratch_len_for_tile(3, 3, 3, 100, 100, 1), 27 * 16);
    assert_eq!(conv2d_scratch_len(usize::MAX, 3, 3, 10, 10), usize::MAX);
    // A 1x1 stride-1 conv needs no scratch at all.
    let mut out = vec![0.0; 3 * 30];
    let cc = ConvCase { c_in: 7, h: 5, w: 6, c_out: 3, kh: 1, kw: 1, stride: 1, pad: 0 };
    conv2d(&x_gen(7 * 30), 7, 5, 6, &x_gen(21), None, 3, 1, 1, 1, 0, &mut [], &mut out).unwrap();
    assert_eq!(out, cc.reference(&x_gen(7 * 30), &x_gen(21), None));
}

// ------------------------------------------------------------ activation --

#[test]
fn activations() {
    let mut x = vec![-2.0, -0.0, 0.0, 3.5, f32::NAN, f32::NEG_INFINITY, f32::INFINITY];
    relu_inplace(&mut x);
    assert_eq!(&x[..4], &[0.0, -0.0, 0.0, 3.5]);
    assert!(x[4].is_nan());
    assert_eq!(&x[5..], &[0.0, f32::INFINITY]);

    let mut x = vec![1.0, -1.0, 2.0, -5.0];
    add_relu_inplace(&mut x, &[0.5, 0.5, -3.0, 6.0]).unwrap();
    assert_eq!(x, [1.5, 0.0, 0.0, 1.0]);
    add_inplace(&mut x, &[1.0, -1.0, 0.0, 0.5]).unwrap();
    assert_eq!(x, [2.5, -1.0, 0.0, 1.5]);
}

// ------------------------------------------------------------------- pool --

/// The max pool on one thread with the reference loop or the separable
/// planes (`fast`).
fn maxpool(fast: bool, x: &[f32], c: usize, h: usize, w: usize, out: &mut [f32]) -> Result<(), KernelError> {
    let mut scratch = Scratch::new(1);
    let mode = if fast { KernelMode::Portable } else { KernelMode::Reference };
    let ex = Exec::new(mode, CpuFeatures::compiled(), &Sequential, &mut scratch);
    max_pool2d_3x3_s2_p1(&ex, x, c, h, w, out)
}

#[test]
fn max_pool_matches_torch() {
    let cases: [(Vec<f32>, usize, usize, usize); 4] = [
        (torch_data!("maxpool_3x17x12"), 3, 17, 12),
        (torch_data!("maxpool_2x1x1"), 2, 1, 1),
        (torch_data!("maxpool_1x2x5"), 1, 2, 5),
        (torch_data!("maxpool_2x8x9"), 2, 8, 9),
    ];
    for (want, c, h, w) in cases {
        let x = gen(c * h * w, 0.91, 0.3, 1.0, 0.0);
        for fast in [false, true] {
            let mut got = vec![f32::NAN; c * max_pool2d_out_dim(h) * max_pool2d_out_dim(w)];
            maxpool(fast, &x, c, h, w, &mut got).unwrap();
            assert_eq!(got, want, "maxpool {c}x{h}x{w} fast {fast}");
        }
    }
}

#[test]
fn max_pool_nan_and_negative() {
    // All-negative input: padding (-inf) must never win.
    for fast in [false, true] {
        let x = vec![-5.0; 2 * 4 * 4];
        let mut out = vec![0.0; 2 * 2 * 2];
        maxpool(fast, &x, 2, 4, 4, &mut out).unwrap();
        assert_eq!(out, vec![-5.0; 8]);
        // A NaN poisons the windows that contain it (as torch).
        let mut x = vec![1.0; 5 * 5];
        x[0] = f32::NAN;
        let mut out = vec![0.0; 9];
        maxpool(fast, &x, 1, 5, 5, &mut out).unwrap();
        assert!(out[0].is_nan());
        assert_eq!(&out[1..], &[1.0; 8]);
    }
}

// ------------------------------------------------------------------- norm --

#[test]
fn group_norm_matches_torch() {
    let gamma = gen(8, 0.5, 0.3, 0.5, 1.0);
    let beta = gen(8, 0.9, 0.7, 0.1, 0.0);
    let mut x = gen(800, 0.37, 0.1, 2.0, 3.0);
    group_norm(&mut x, 8, 100, 4, &gamma, &beta, 1e-5).unwrap();
    let want = torch_data!("group_norm_8x100_g4");
    assert_close("group_norm 8x100", &x, &want, &vec![1.0; 800], 2e-6, 0.0);

    let gamma = gen(32, 0.5, 0.3, 0.5, 1.0);
    let beta = gen(32, 0.9, 0.7, 0.1, 0.0);
    let mut x = gen(32 * 4096, 0.37, 0.1, 1.0, 0.5);
    group_norm(&mut x, 32, 4096, 8, &gamma, &beta, 1e-5).unwrap();
    let got: Vec<f32> = x.iter().step_by(97).copied().collect();
    let want = torch_data!("group_norm_32x4096_g8_every97");
    assert_close("group_norm 32x4096", &got, &want, &vec![1.0; want.len()], 2e-6, 0.0);
}

/// f64 GroupNorm of the same f32 input.
fn group_norm_f64(x: &[f32], c: usize, hw: usize, groups: usize, gamma: &[f32], beta: &[f32], eps: f64) -> Vec<f64> {
    let cpg = c / groups;
    let mut y = vec![0.0; x.len()];
    for g in 0..groups {
        let r = g * cpg * hw..(g + 1) * cpg * hw;
        let n = r.len() as f64;
        let mean = x[r.clone()].iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = x[r.clone()].iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
        let rstd = 1.0 / (var + eps).sqrt();
        for i in r {
            let ch = i / hw;
            y[i] = (f64::from(x[i]) - mean) * rstd * f64::from(gamma[ch]) + f64::from(beta[ch]);
        }
    }
    y
}

#[test]
fn group_norm_accuracy_64x64_8_groups() {
    // 32 channels of 64x64 in 8 groups (16384 values per group), with a
    // small and a large mean relative to the spread.
    let (c, hw, groups) = (32, 64 * 64, 8);
    let gamma = gen(c, 0.5, 0.3, 0.5, 1.0);
    let beta = gen(c, 0.9, 0.7, 0.1, 0.0);
    for (s, o) in [(1.0, 0.5), (0.01, 100.0), (1000.0, -3.0)] {
        let x = gen(c * hw, 0.37, 0.1, s, o);
        let want = group_norm_f64(&x, c, hw, groups, &gamma, &beta, 1e-5);
        let mut got = x.clone();
        group_norm(&mut got, c, hw, groups, &gamma, &beta, 1e-5).unwrap();
        let worst =
            got.iter().zip(&want).map(|(&g, &w)| (f64::from(g) - w).abs() / w.abs().max(1.0)).fold(0.0, f64::max);
        assert!(worst <= 1e-6, "scale {s} offset {o}: relative error {worst}");
    }
}

#[test]
fn layer_norm_matches_torch() {
    let (rows, d) = (7, 256);
    let gamma = gen(d, 0.5, 0.3, 0.5, 1.0);
    let beta = gen(d, 0.9, 0.7, 0.1, 0.0);
    let x = gen(rows * d, 0.37, 0.1, 3.0, 1.0);
    let want = torch_data!("layer_norm_7x256");
    let mut y = vec![f32::NAN; rows * d];
    layer_norm_rows_into(&x, &mut y, rows, d, &gamma, &beta, 1e-5).unwrap();
    assert_close("layer_norm_rows_into", &y, &want, &vec![1.0; rows * d], 2e-6, 0.0);
    let mut x2 = x.clone();
    layer_norm_rows(&mut x2, rows, d, &gamma, &beta, 1e-5).unwrap();
    assert_eq!(x2, y, "in place == out of place");
}

#[test]
fn layer_norm_constant_row() {
    // Zero variance: (x - mean) = 0, so the output is beta.
    let mut x = vec![7.0; 2 * 4];
    layer_norm_rows(&mut x, 2, 4, &[2.0; 4], &[0.5, -0.5, 1.0, 0.0], 1e-5).unwrap();
    assert_eq!(x, [0.5, -0.5, 1.0, 0.0, 0.5, -0.5, 1.0, 0.0]);
}

// ---------------------------------------------------------------- softmax --

#[test]
fn softmax_matches_torch() {
    let mut x = gen(5 * 37, 0.37, 0.1, 30.0, 0.0);
    softmax_rows(&mut x, 5, 37).unwrap();
    let want = torch_data!("softmax_rows_5x37");
    assert_close("softmax_rows", &x, &want, &abs_vec(&want), 1e-5, 1e-37);
    for row in x.chunks(37) {
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    let mut x = gen(1000, 0.37, 0.1, 10.0, 0.0);
    softmax_inplace(&mut x);
    let want = torch_data!("softmax_1000");
    assert_close("softmax_inplace", &x, &want, &abs_vec(&want), 1e-5, 1e-37);
}

#[test]
fn softmax_edge_cases() {
    let mut e: [f32; 0] = [];
    softmax_inplace(&mut e);
    let mut one = [123.0];
    softmax_inplace(&mut one);
    assert_eq!(one, [1.0]);
    // Huge logits do not overflow (max is subtracted).
    let mut big = [1e30, 1e30, -1e30];
    softmax_inplace(&mut big);
    assert_eq!(big, [0.5, 0.5, 0.0]);
    // -inf logits get exactly zero weight.
    let mut m = [0.0, f32::NEG_INFINITY, 0.0];
    softmax_inplace(&mut m);
    assert_eq!(m, [0.5, 0.0, 0.5]);
    softmax_rows(&mut [], 0, 5).unwrap();
    softmax_rows(&mut [], 3, 0).unwrap();
}

#[test]
fn sigmoid_matches_torch() {
    let special =
        [f32::NEG_INFINITY, -100.0, -20.0, -5.0, -1.0, -1e-3, 0.0, 1e-3, 1.0, 5.0, 20.0, 100.0, f32::INFINITY];
    let mut x: Vec<f32> = special.iter().copied().chain(gen(64, 0.37, 0.1, 12.0, 0.0)).collect();
    let want = torch_data!("sigmoid");
    let single: Vec<f32> = x.iter().map(|&v| sigmoid(v)).collect();
    sigmoid_inplace(&mut x);
    assert_eq!(single, x);
    assert!(max_ulps(&x, &want) <= 2, "sigmoid: {} ulp", max_ulps(&x, &want));
    assert_eq!(sigmoid(f32::INFINITY), 1.0);
    assert_eq!(sigmoid(f32::NEG_INFINITY), 0.0);
    assert_eq!(sigmoid(-200.0), 0.0);
    assert_eq!(sigmoid(200.0), 1.0);
    assert!(sigmoid(f32::NAN).is_nan());
}

// ----------------------------------------------------------------- resize --

#[test]
fn resize_matches_torch() {
    let cases: [(&str, Vec<f32>, [usize; 5]); 6] = [
        ("480x640->128x128", torch_data!("resize_1x480x640_to_128x128"), [1, 480, 640, 128, 128]),
        ("16x16->64x64", torch_data!("resize_2x16x16_to_64x64"), [2, 16, 16, 64, 64]),
        ("64x64->8x8", torch_data!("resize_3x64x64_to_8x8"), [3, 64, 64, 8, 8]),
        ("37x23->50x17", torch_data!("resize_2x37x23_to_50x17"), [2, 37, 23, 50, 17]),
        ("20x30->70x61", torch_data!("resize_1x20x30_to_70x61"), [1, 20, 30, 70, 61]),
        ("12x20->12x7", torch_data!("resize_1x12x20_to_12x7"), [1, 12, 20, 12, 7]),
    ];
    for (name, want, [c, h, w, oh, ow]) in cases {
        let x = x_gen(c * h * w);
        let mut got = vec![f32::NAN; c * oh * ow];
        resize_bilinear(&x, c, h, w, &mut got, oh, ow).unwrap();
        // Bit-exact against torch's non-FMA kernels (AVX2/AVX-512 torch
        // builds differ by a few ulp where they fuse multiply-adds).
        assert_eq!(max_ulps(&got, &want), 0, "resize {name}");
        let plan = ResizePlan::new(h, w, oh, ow).unwrap();
        assert_eq!((plan.in_h(), plan.in_w(), plan.out_h(), plan.out_w()), (h, w, oh, ow));
        let mut planned = vec![f32::NAN; c * oh * ow];
        resize_bilinear_planned(&plan, &x, c, &mut planned).unwrap();
        assert_eq!(planned, got, "planned == un-planned, {name}");
    }
}

#[test]
fn resize_identity_and_constant() {
    let x = x_gen(2 * 9 * 13);
    let mut y = vec![0.0; x.len()];
    resize_bilinear(&x, 2, 9, 13, &mut y, 9, 13).unwrap();
    assert_eq!(x, y, "same size is a copy");
    // A constant image stays constant (weights sum to 1 exactly or nearly).
    let x = vec![0.25; 3 * 7 * 5];
    let mut y = vec![0.0; 3 * 40 * 3];
    resize_bilinear(&x, 3, 7, 5, &mut y, 40, 3).unwrap();
    assert!(y.iter().all(|&v| (v - 0.25).abs() <= 1e-7));
    // 1x1 input broadcasts.
    let mut y = vec![0.0; 6];
    resize_bilinear(&[3.0], 1, 1, 1, &mut y, 2, 3).unwrap();
    assert_eq!(y, [3.0; 6]);
    let ax = ResizeAxis::new(4, 2).unwrap();
    assert_eq!(ax.len(), 2);
    assert_eq!((ax.i0(), ax.i1()), (&[0u32, 2][..], &[1u32, 3][..]));
    assert_eq!((ax.l0(), ax.l1()), (&[0.5f32, 0.5][..], &[0.5f32, 0.5][..]));
}

// ----------------------------------------------------------------- errors --

fn is_shape<T: std::fmt::Debug>(r: Result<T, KernelError>) -> bool {
    matches!(r, Err(KernelError::Shape { .. }))
}

#[test]
fn errors_not_panics() {
    let v = vec![0.5f32; 64];
    let mut o = vec![0.0f32; 64];
    // gemm: a, b, bias, c each one short.
    assert!(is_shape(gemm_nt(2, 3, 4, &v[..7], &v[..12], None, &mut o[..6])));
    assert!(is_shape(gemm_nt(2, 3, 4, &v[..8], &v[..11], None, &mut o[..6])));
    assert!(is_shape(gemm_nt(2, 3, 4, &v[..8], &v[..12], Some(&v[..2]), &mut o[..6])));
    assert!(is_shape(gemm_nt(2, 3, 4, &v[..8], &v[..12], None, &mut o[..5])));
    assert!(is_shape(gemm_nn(2, 3, 4, &v[..8], &v[..12], Some(&v[..3]), &mut o[..6])));
    assert!(is_shape(gemm_nn(2, 3, 4, &v[..8], &v[..11], None, &mut o[..6])));
    assert!(is_shape(gemm_nt_reference(2, 3, 4, &v[..7], &v[..12], None, &mut o[..6])));
    assert!(is_shape(gemm_nn_reference(2, 3, 4, &v[..8], &v[..12], None, &mut o[..5])));
    assert!(is_shape(linear(&v[..8], 2, 4, &v[..12], Some(&v[..4]), 3, &mut o[..6])));
    assert_eq!(gemm_nt(usize::MAX, 2, 2, &v, &v, None, &mut o), Err(KernelError::Overflow { kernel: "gemm_nt" }));
    assert!(gemm_nn(2, 3, 4, &v[..8], &v[..12], None, &mut o[..6]).is_ok());

    // conv2d 2->3, 3x3, 4x4 input, s1 p1 -> 4x4 output; scratch min 18*16.
    let x = vec![0.5f32; 2 * 16];
    let w = vec![0.5f32; 3 * 18];
    let mut out = vec![0.0f32; 3 * 16];
    let mut s = vec![0.0f32; 18 * 16];
    let conv = |x: &[f32], w: &[f32], b: Option<&[f32]>, st: usize, k: usize, s: &mut [f32], out: &mut [f32]| {
        conv2d(x, 2, 4, 4, w, b, 3, k, k, st, 1, s, out)
    };
    assert!(conv(&x, &w, None, 1, 3, &mut s, &mut out).is_ok());
    assert!(is_shape(conv(&x[..31], &w, None, 1, 3, &mut s, &mut out)));
    assert!(is_shape(conv(&x, &w[..53], None, 1, 3, &mut s, &mut out)));
    assert!(is_shape(conv(&x, &w, Some(&v[..2]), 1, 3, &mut s, &mut out)));
    assert!(is_shape(conv(&x, &w, None, 1, 3, &mut s, &mut out[..47])));
    assert!(is_shape(conv(&x, &w, None, 1, 3, &mut s[..18 * 16 - 1], &mut out)));
    assert!(is_shape(conv(&x, &w, None, 0, 3, &mut s, &mut out)), "stride 0");
    assert!(is_shape(conv2d(&x, 2, 4, 4, &[], None, 3, 0, 0, 1, 0, &mut s, &mut [])), "kernel 0");
    assert!(
        is_shape(conv2d(&x, 2, 4, 4, &vec![0.0; 3 * 2 * 49], None, 3, 7, 7, 1, 1, &mut s, &mut out)),
        "kernel > padded input"
    );
    assert!(is_shape(conv2d_reference(&x[..31], 2, 4, 4, &w, None, 3, 3, 3, 1, 1, &mut out)));
    assert!(matches!(
        conv2d(&x, usize::MAX, 4, 4, &w, None, 3, 3, 3, 1, 1, &mut s, &mut out),
        Err(KernelError::Overflow { .. })
    ));
    assert!(conv2d_out_dims(4, 4, 3, 3, 0, 1).is_err());
    assert_eq!(conv2d_out_dims(512, 512, 7, 7, 2, 3), Ok((256, 256)));

    // activation
    assert!(is_shape(add_relu_inplace(&mut o[..4], &v[..3])));
    assert!(is_shape(add_inplace(&mut o[..4], &v[..5])));

    // pool: 1x5x5 -> 1x3x3
    assert!(maxpool(true, &v[..25], 1, 5, 5, &mut o[..9]).is_ok());
    assert!(is_shape(maxpool(true, &v[..24], 1, 5, 5, &mut o[..9])));
    assert!(is_shape(maxpool(true, &v[..25], 1, 5, 5, &mut o[..8])));
    assert!(is_shape(maxpool(true, &[], 1, 0, 5, &mut [])));

    // norm
    let g = vec![1.0f32; 8];
    assert!(group_norm(&mut o[..32], 8, 4, 4, &g, &g, 1e-5).is_ok());
    assert!(is_shape(group_norm(&mut o[..31], 8, 4, 4, &g, &g, 1e-5)));
    assert!(is_shape(group_norm(&mut o[..32], 8, 4, 4, &g[..7], &g, 1e-5)));
    assert!(is_shape(group_norm(&mut o[..32], 8, 4, 4, &g, &g[..7], 1e-5)));
    assert!(is_shape(group_norm(&mut o[..32], 8, 4, 3, &g, &g, 1e-5)), "groups must divide c");
    assert!(is_shape(group_norm(&mut o[..32], 8, 4, 0, &g, &g, 1e-5)), "zero groups");
    assert!(is_shape(layer_norm_rows(&mut o[..15], 2, 8, &g, &g, 1e-5)));
    assert!(is_shape(layer_norm_rows(&mut o[..16], 2, 8, &g[..7], &g, 1e-5)));
    assert!(is_shape(layer_norm_rows(&mut o[..16], 2, 8, &g, &g[..7], 1e-5)));
    let mut y = vec![0.0; 16];
    assert!(is_shape(layer_norm_rows_into(&v[..15], &mut y, 2, 8, &g, &g, 1e-5)));
    assert!(is_shape(layer_norm_rows_into(&v[..16], &mut y[..15], 2, 8, &g, &g, 1e-5)));
    assert!(matches!(
        layer_norm_rows(&mut o, usize::MAX, 2, &g[..2], &g[..2], 1e-5),
        Err(KernelError::Overflow { .. })
    ));

    // softmax
    assert!(is_shape(softmax_rows(&mut o[..14], 3, 5)));

    // resize: 1x4x4 -> 1x2x3
    assert!(resize_bilinear(&v[..16], 1, 4, 4, &mut o[..6], 2, 3).is_ok());
    assert!(is_shape(resize_bilinear(&v[..15], 1, 4, 4, &mut o[..6], 2, 3)));
    assert!(is_shape(resize_bilinear(&v[..16], 1, 4, 4, &mut o[..5], 2, 3)));
    assert!(is_shape(resize_bilinear(&[], 1, 0, 4, &mut o[..6], 2, 3)), "empty input");
    let plan = ResizePlan::new(4, 4, 2, 3).unwrap();
    assert!(is_shape(resize_bilinear_planned(&plan, &v[..15], 1, &mut o[..6])));
    assert!(is_shape(resize_bilinear_planned(&plan, &v[..16], 1, &mut o[..7])));
    assert!(is_shape(ResizePlan::new(0, 4, 2, 3)));
    assert!(matches!(ResizeAxis::new(1 << 40, 2), Err(KernelError::Overflow { .. })));

    // Display names the kernel and the numbers.
    let e = gemm_nt(2, 3, 4, &v[..7], &v[..12], None, &mut o[..6]).unwrap_err();
    assert_eq!(e.to_string(), "gemm_nt: a (m*k): expected 8, got 7");
}
