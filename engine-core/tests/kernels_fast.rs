//! The packed, SIMD and threaded kernels against their reference paths:
//! every mode ([`KernelMode::Reference`], `Portable`, `Auto` with the CPU's
//! detected features), every operand kind and epilogue, odd sizes, and
//! bit-identical results for any thread count.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: a failed unwrap is a failed test

use std::sync::atomic::{AtomicUsize, Ordering};

use engine_core::kernels::*;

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

/// The CPU's features, as a host would state them.
fn host() -> CpuFeatures {
    #[allow(unused_mut)]
    let mut cpu = CpuFeatures::compiled();
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2")
        && std::is_x86_feature_detected!("fma")
        && std::is_x86_feature_detected!("f16c")
    {
        // SAFETY: detected just now.
        cpu = unsafe { cpu.with_avx2_fma_f16c() };
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: detected just now.
            cpu = unsafe { cpu.with_avx512f() };
        }
    }
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("neon") {
        // SAFETY: detected just now.
        cpu = unsafe { cpu.with_neon() };
    }
    cpu
}

const FAST: [KernelMode; 2] = [KernelMode::Portable, KernelMode::Auto];

/// A parallel-for on scoped std threads, with a twist: `stride` threads
/// take indices round-robin, so tasks land on different threads each run.
struct Threads(usize);

impl Parallel for Threads {
    fn threads(&self) -> usize {
        self.0
    }
    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
        let next = AtomicUsize::new(0);
        std::thread::scope(|s| {
            for _ in 0..self.0 {
                s.spawn(|| loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    f(i);
                });
            }
        });
    }
}

/// A host that never runs anything (the core must finish the work itself).
struct Lazy;

impl Parallel for Lazy {
    fn threads(&self) -> usize {
        4
    }
    fn for_each(&self, _n: usize, _f: &(dyn Fn(usize) + Sync)) {}
}

/// A host that calls every index three times, concurrently.
struct Eager;

impl Parallel for Eager {
    fn threads(&self) -> usize {
        3
    }
    fn for_each(&self, n: usize, f: &(dyn Fn(usize) + Sync)) {
        std::thread::scope(|s| {
            for _ in 0..3 {
                s.spawn(|| (0..n).for_each(f));
            }
        });
    }
}

/// The bit patterns of `v` (to compare results exactly, NaN payloads and
/// the sign of zero included).
fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn max_rel(got: &[f32], want: &[f32], scale: &[f32]) -> f32 {
    got.iter().zip(want).zip(scale).map(|((g, w), s)| (g - w).abs() / (s + 1e-30)).fold(0.0, f32::max)
}

const SIZES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 17, 3),
    (7, 16, 256),
    (6, 16, 257),
    (13, 33, 300),
    (72, 47, 513),
    (73, 256, 64),
    (130, 270, 600),
    (5, 3, 0),
];

#[test]
fn gemm_every_operand_and_epilogue_matches_reference() {
    let cpu = host();
    for (t, &(m, n, k)) in SIZES.iter().enumerate() {
        let seed = 10 * t as u64;
        let a = rand_vec(m * k, seed);
        let w = rand_vec(n * k, seed + 1); // [n, k]
        let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect(); // [k, n]
        let bias_c = rand_vec(n, seed + 2);
        let bias_r = rand_vec(m, seed + 3);
        let res = rand_vec(m * n, seed + 4);
        let pb = PackedB::from_nk(&w, n, k).unwrap();
        let pa = PackedA::from_rows(&a, m, k).unwrap();
        // Scale for the error bound: sum |a||b| + |bias| + |res|.
        let mut scale = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let s: f32 = (0..k).map(|p| (a[i * k + p] * w[j * k + p]).abs()).sum();
                scale[i * n + j] = s + bias_c[j].abs() + bias_r[i].abs() + res[i * n + j].abs();
            }
        }
        // The panel layout written by hand, panels 16 floats apart more
        // than they need (stride k*16 + 16), padding columns NaN (never
        // stored).
        let stride = k * 16 + 16;
        let mut panels = vec![f32::NAN; n.div_ceil(16) * stride];
        for j in 0..n {
            for p in 0..k {
                panels[(j / 16) * stride + p * 16 + j % 16] = w[j * k + p];
            }
        }
        let aops = [AOp::Rows { a: &a, lda: k }, AOp::Packed(&pa)];
        let bops = [
            BOp::Packed(&pb),
            BOp::Nk { b: &w, ldb: k },
            BOp::Kn { b: &wt, ldb: n },
            BOp::Panels { b: &panels, stride },
        ];
        let epis = [
            Epilogue::NONE,
            Epilogue::cols(&bias_c),
            Epilogue::rows(&bias_r).relu(true),
            Epilogue::cols(&bias_c).residual(&res, n).relu(true),
        ];
        for epi in epis {
            let mut scratch = Scratch::new(1);
            let mut want = vec![f32::NAN; m * n];
            let ex = Exec::new(KernelMode::Reference, cpu, &Sequential, &mut scratch);
            gemm(&ex, m, n, k, aops[0], bops[0], &mut want, n, epi).unwrap();
            for (ai, aop) in aops.iter().enumerate() {
                for (bi, bop) in bops.iter().enumerate() {
                    for mode in FAST {
                        let ex = Exec::new(mode, cpu, &Sequential, &mut scratch);
                        let mut got = vec![f32::NAN; m * n];
                        gemm(&ex, m, n, k, *aop, *bop, &mut got, n, epi).unwrap();
                        let e = max_rel(&got, &want, &scale);
                        assert!(e <= 1e-5, "{m}x{n}x{k} a{ai} b{bi} {mode:?} {epi:?}: rel err {e}");
                    }
                }
            }
        }
    }
}

#[test]
fn gemm_strided_output_leaves_other_columns_alone() {
    let cpu = host();
    let (m, n, k, ldc) = (9, 20, 33, 29);
    let a = rand_vec(m * k, 1);
    let w = rand_vec(n * k, 2);
    let pb = PackedB::from_nk(&w, n, k).unwrap();
    let mut scratch = Scratch::new(1);
    for mode in [KernelMode::Reference, KernelMode::Portable, KernelMode::Auto] {
        let mut c = vec![7.0f32; (m - 1) * ldc + n];
        let ex = Exec::new(mode, cpu, &Sequential, &mut scratch);
        gemm(&ex, m, n, k, AOp::Rows { a: &a, lda: k }, BOp::Packed(&pb), &mut c, ldc, Epilogue::NONE).unwrap();
        for i in 0..m - 1 {
            assert!(c[i * ldc + n..(i + 1) * ldc].iter().all(|&v| v == 7.0), "{mode:?} row {i} padding touched");
        }
    }
}

#[test]
fn results_are_bit_identical_for_any_thread_count() {
    // The second shape splits a prepacked B's GEMM by rows and columns,
    // the third (a B too narrow for column tasks) into finer row tasks,
    // the fourth into equal row tasks, a whole number per thread; the last
    // gives the prepacked-A product (c2: 40 columns) 16-column tasks.
    for &(m, n, k) in &[(301, 130, 700), (900, 100, 40), (900, 32, 90), (2000, 48, 20), (40, 300, 50)] {
        bit_identical_for_any_thread_count(m, n, k);
    }
}

fn bit_identical_for_any_thread_count(m: usize, n: usize, k: usize) {
    let cpu = host();
    let a = rand_vec(m * k, 5);
    let w = rand_vec(n * k, 6);
    let bias = rand_vec(n, 7);
    let pb = PackedB::from_nk(&w, n, k).unwrap();
    let pa = PackedA::from_rows(&w, n, k).unwrap();
    let bt = rand_vec(k * m, 8);
    for mode in FAST {
        let run = |par: &dyn Parallel, slots: usize| {
            let mut scratch = Scratch::new(slots);
            let ex = Exec::new(mode, cpu, par, &mut scratch);
            let mut c1 = vec![0.0f32; m * n];
            gemm(
                &ex,
                m,
                n,
                k,
                AOp::Rows { a: &a, lda: k },
                BOp::Packed(&pb),
                &mut c1,
                n,
                Epilogue::cols(&bias).relu(true),
            )
            .unwrap();
            let mut c2 = vec![0.0f32; n * m];
            gemm(&ex, n, m, k, AOp::Packed(&pa), BOp::Kn { b: &bt, ldb: m }, &mut c2, m, Epilogue::NONE).unwrap();
            let mut c3 = vec![0.0f32; m * n];
            gemm(&ex, m, n, k, AOp::Rows { a: &a, lda: k }, BOp::Nk { b: &w, ldb: k }, &mut c3, n, Epilogue::NONE)
                .unwrap();
            (c1, c2, c3)
        };
        let one = run(&Sequential, 1);
        for threads in [2, 3, 8] {
            assert!(run(&Threads(threads), threads) == one, "{mode:?}: {threads} threads differ from 1");
        }
        // Fewer slots than host threads, a host that runs nothing, and one
        // that runs every index three times: still the same bits.
        assert!(run(&Threads(4), 2) == one, "{mode:?}: 4 threads on 2 slots");
        assert!(run(&Lazy, 4) == one, "{mode:?}: lazy host");
        assert!(run(&Eager, 3) == one, "{mode:?}: eager host");
    }
}

#[test]
fn conv_patches_match_conv2d_reference() {
    let cpu = host();
    #[rustfmt::skip]
    let cases = [
        // c_in, h, w, c_out, k, stride, pad
        (3, 19, 21, 4, 7, 2, 3),
        (5, 9, 8, 6, 3, 1, 1),
        (4, 11, 10, 3, 3, 2, 1),
        (6, 9, 7, 5, 1, 2, 0),
        (17, 13, 65, 9, 3, 1, 1),
        (3, 17, 17, 65, 3, 2, 1),
        (65, 6, 6, 17, 3, 1, 1),
        (8, 33, 31, 16, 1, 1, 1),
        (16, 40, 40, 8, 3, 1, 1),
        (2, 1, 1, 3, 3, 1, 1),
        // Stride-2 rows longer than a panel (pairs split at panel edges).
        (3, 20, 70, 5, 7, 2, 3),
        (4, 9, 64, 3, 1, 2, 0),
        (2, 7, 67, 6, 3, 2, 1),
    ];
    for (t, &(ci, h, w, co, kk, s, p)) in cases.iter().enumerate() {
        let (oh, ow) = conv2d_out_dims(h, w, kk, kk, s, p).unwrap();
        let x = rand_vec(ci * h * w, 100 + t as u64);
        let wt = rand_vec(co * ci * kk * kk, 200 + t as u64);
        let b = rand_vec(co, 300 + t as u64);
        let res = rand_vec(co * oh * ow, 400 + t as u64);
        let mut want = vec![0.0f32; co * oh * ow];
        conv2d_reference(&x, ci, h, w, &wt, Some(&b), co, kk, kk, s, p, &mut want).unwrap();
        let mut scale = vec![0.0f32; co * oh * ow];
        let xa: Vec<f32> = x.iter().map(|v| v.abs()).collect();
        let wa: Vec<f32> = wt.iter().map(|v| v.abs()).collect();
        let ba: Vec<f32> = b.iter().map(|v| v.abs()).collect();
        conv2d_reference(&xa, ci, h, w, &wa, Some(&ba), co, kk, kk, s, p, &mut scale).unwrap();
        for (sv, r) in scale.iter_mut().zip(&res) {
            *sv += r.abs();
        }
        let want_fused: Vec<f32> = want.iter().zip(&res).map(|(v, r)| (v + r).max(0.0)).collect();
        let pa = PackedA::from_rows(&wt, co, ci * kk * kk).unwrap();
        let g = Patches { input: &x, c_in: ci, h, w, kh: kk, kw: kk, stride: s, pad: p, h_out: oh, w_out: ow };
        for mode in [KernelMode::Reference, KernelMode::Portable, KernelMode::Auto] {
            for threads in [1, 3] {
                let mut scratch = Scratch::new(threads);
                let par = Threads(threads);
                let ex = Exec::new(mode, cpu, &par, &mut scratch);
                let mut got = vec![f32::NAN; co * oh * ow];
                let npix = oh * ow;
                let epi = Epilogue::rows(&b).residual(&res, npix).relu(true);
                gemm(&ex, co, npix, ci * kk * kk, AOp::Packed(&pa), BOp::Patches(g), &mut got, npix, epi).unwrap();
                let e = max_rel(&got, &want_fused, &scale);
                assert!(e <= 1e-5, "conv case {t} {mode:?} threads {threads}: rel err {e}");
            }
        }
    }
}

#[test]
fn gemm_rejects_bad_shapes() {
    let cpu = host();
    let mut scratch = Scratch::new(1);
    let ex = Exec::new(KernelMode::Auto, cpu, &Sequential, &mut scratch);
    let a = vec![0.0f32; 12];
    let pb = PackedB::from_nk(&[0.0; 8], 2, 4).unwrap();
    let mut c = vec![0.0f32; 6];
    // m * k > a.len()
    assert!(gemm(&ex, 4, 2, 4, AOp::Rows { a: &a, lda: 4 }, BOp::Packed(&pb), &mut c, 2, Epilogue::NONE).is_err());
    // packed B of the wrong depth
    assert!(gemm(&ex, 3, 2, 3, AOp::Rows { a: &a, lda: 4 }, BOp::Packed(&pb), &mut c, 2, Epilogue::NONE).is_err());
    // short C, bias of the wrong length, lda < k
    assert!(gemm(&ex, 3, 2, 4, AOp::Rows { a: &a, lda: 4 }, BOp::Packed(&pb), &mut c[..5], 2, Epilogue::NONE).is_err());
    assert!(
        gemm(&ex, 3, 2, 4, AOp::Rows { a: &a, lda: 4 }, BOp::Packed(&pb), &mut c, 2, Epilogue::cols(&[1.0])).is_err()
    );
    assert!(gemm(&ex, 3, 2, 4, AOp::Rows { a: &a, lda: 3 }, BOp::Packed(&pb), &mut c, 2, Epilogue::NONE).is_err());
    assert!(gemm(&ex, 3, 2, 4, AOp::Rows { a: &a, lda: 4 }, BOp::Packed(&pb), &mut c, 2, Epilogue::NONE).is_ok());
    assert!(PackedB::from_nk(&[0.0; 7], 2, 4).is_err());
    assert!(PackedA::from_rows(&[0.0; 7], 2, 4).is_err());
}

#[test]
fn softmax_fast_paths_are_close_to_libm() {
    let cpu = host();
    let mut scratch = Scratch::new(1);
    let paths: Vec<Path> = FAST.iter().map(|&m| Exec::new(m, cpu, &Sequential, &mut scratch).path()).collect();
    for len in [1, 7, 8, 9, 16, 31, 906, 1000] {
        for spread in [0.1f32, 5.0, 40.0] {
            let x: Vec<f32> = rand_vec(len, len as u64).iter().map(|v| v * spread).collect();
            let mut want = x.clone();
            softmax_inplace(&mut want);
            for &p in &paths {
                let mut got = x.clone();
                softmax_with(p, &mut got);
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() <= 2e-6 * w.abs() + 1e-37, "{p:?} len {len} spread {spread}: {g} vs {w}");
                }
            }
        }
    }
    for &p in &paths {
        let mut e: [f32; 0] = [];
        softmax_with(p, &mut e);
        let mut v = [f32::NEG_INFINITY; 9];
        softmax_with(p, &mut v);
        assert!(v.iter().all(|x| x.is_nan()), "{p:?}: all -inf -> NaN");
        let mut v = [0.0, f32::NAN, 1.0];
        softmax_with(p, &mut v);
        assert!(v.iter().all(|x| x.is_nan()), "{p:?}: NaN poisons the row");
        let mut v = [1.0, f32::NEG_INFINITY, 1.0, -200.0];
        softmax_with(p, &mut v);
        assert_eq!(v, [0.5, 0.0, 0.5, 0.0], "{p:?}: -inf and underflow give exact zeros");
    }
    for x in [-100.0f32, -87.0, -10.5, -1.0, -1e-3, 0.0, 1e-3, 0.7, 10.0, 88.0] {
        let (g, w) = (exp_fast(x), libm::expf(x));
        assert!((g - w).abs() <= 3e-7 * w + 1.2e-38, "exp_fast({x}) = {g}, libm {w}");
    }
    assert!(exp_fast(f32::NAN).is_nan());
    assert_eq!(exp_fast(f32::NEG_INFINITY), 0.0);
    assert_eq!(exp_fast(f32::INFINITY), f32::INFINITY);
}

#[test]
fn sampling_fast_paths_match_reference() {
    let cpu = host();
    let mut scratch = Scratch::new(1);
    let levels = [Level { start: 0, h: 7, w: 9 }, Level { start: 63, h: 4, w: 5 }, Level { start: 83, h: 1, w: 1 }];
    let rows = 84;
    for hd in [8usize, 16, 24, 32, 64, 5] {
        let ld = hd * 3 + 1;
        let value = rand_vec(rows * ld, hd as u64);
        for points in [1usize, 3, 4] {
            let n = levels.len() * points;
            // Locations inside, on the border, outside and non-finite.
            let mut locs = rand_vec(2 * n, 7 + points as u64);
            for (i, l) in locs.iter_mut().enumerate() {
                *l = match i % 11 {
                    3 => -0.2,
                    5 => 1.05,
                    7 if i == 7 => f32::NAN,
                    9 if i == 9 => f32::INFINITY,
                    _ => 0.5 + 0.6 * *l,
                };
            }
            let weights = rand_vec(n, 3);
            let ch0 = hd;
            let mut want = vec![0.0f32; hd];
            let ex = Exec::new(KernelMode::Reference, cpu, &Sequential, &mut scratch);
            sample_sum(ex.path(), &value, ld, ch0, &levels, points, &locs, &weights, &mut want).unwrap();
            for mode in FAST {
                let ex = Exec::new(mode, cpu, &Sequential, &mut scratch);
                let mut got = vec![f32::NAN; hd];
                sample_sum(ex.path(), &value, ld, ch0, &levels, points, &locs, &weights, &mut got).unwrap();
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() <= 1e-5, "hd {hd} points {points} {mode:?}: {g} vs {w}");
                }
            }
        }
    }
    // Bad shapes are errors.
    let v = vec![0.0f32; 10];
    let mut out = [0.0f32; 4];
    assert!(sample_sum(Path::Reference, &v, 4, 1, &levels, 1, &[0.5; 6], &[1.0; 3], &mut out).is_err());
    assert!(sample_sum(Path::Reference, &v, 4, 0, &levels, 1, &[0.5; 5], &[1.0; 3], &mut out).is_err());
}

#[test]
fn modes_and_features_resolve_as_documented() {
    assert_eq!(Path::select(KernelMode::Reference, host()), Path::Reference);
    assert_eq!(Path::select(KernelMode::Portable, host()), Path::Portable);
    assert_eq!(Path::select(KernelMode::Auto, CpuFeatures::none()), Path::Portable);
    assert_eq!(CpuFeatures::default(), CpuFeatures::compiled());
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2")
        && std::is_x86_feature_detected!("fma")
        && std::is_x86_feature_detected!("f16c")
    {
        let want = if std::is_x86_feature_detected!("avx512f") { Path::Avx512 } else { Path::Avx2Fma };
        assert_eq!(Path::select(KernelMode::Auto, host()), want);
        assert_eq!(Path::select(KernelMode::Avx2, host()), Path::Avx2Fma);
        // AVX-512F alone (without the AVX2 claim) selects nothing new.
        // SAFETY: nothing runs with these features; only `select` reads them.
        let only512 = unsafe { CpuFeatures::none().with_avx512f() };
        assert_eq!(Path::select(KernelMode::Auto, only512), Path::Portable);
    }
    assert_eq!(Path::select(KernelMode::Avx2, CpuFeatures::none()), Path::Portable);
    // NEON: chosen by Auto on AArch64 (in the baseline there, so also by
    // the compiled features); claimed elsewhere it changes nothing.
    // SAFETY: on x86-64 the claim is ignored; on AArch64 NEON is checked
    // below before anything runs with it (only `select` reads it here).
    let neon = unsafe { CpuFeatures::none().with_neon() };
    #[cfg(target_arch = "aarch64")]
    {
        assert!(std::arch::is_aarch64_feature_detected!("neon"));
        assert!(neon.neon() && CpuFeatures::compiled().neon());
        assert_eq!(Path::select(KernelMode::Auto, host()), Path::Neon);
        assert_eq!(Path::select(KernelMode::Auto, neon), Path::Neon);
        assert_eq!(Path::select(KernelMode::Avx2, host()), Path::Portable);
        assert_eq!(Path::select(KernelMode::Portable, host()), Path::Portable);
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        assert!(!neon.neon() && !CpuFeatures::compiled().neon());
        assert_eq!(Path::select(KernelMode::Auto, neon), Path::Portable);
    }
    let mut s = Scratch::new(0);
    assert_eq!(s.slots(), 1);
    let ex = Exec::new(KernelMode::Auto, host(), &Threads(8), &mut s);
    assert_eq!(ex.threads(), 1, "threads are capped by the scratch slots");
}

/// Half-stored weights (an f16 file) give exactly the results of the same
/// values stored as f32, in every mode and for any thread count: widening
/// is exact and the arithmetic after it is the same.
#[test]
fn half_stored_weights_match_f32_stored_bit_for_bit() {
    let cpu = host();
    // Values that are halves times 2^-e: the tensor exponent of an f16
    // file (per row of W for B, so columns of B have different factors).
    let round = |v: &[f32], e: &dyn Fn(usize) -> i32, row: usize| -> Vec<f32> {
        v.iter()
            .enumerate()
            .map(|(i, &x)| {
                let sc = 2.0f32.powi(e(i / row.max(1)));
                half::f16::from_f32(x * sc).to_f32() / sc
            })
            .collect()
    };
    let col_exp = |j: usize| [0, 20, -7, 33][j % 4];
    for (t, &(m, n, k)) in SIZES.iter().enumerate() {
        let seed = 500 + 10 * t as u64;
        let a = round(&rand_vec(m * k, seed), &|_| 25, k);
        let w = round(&rand_vec(n * k, seed + 1), &col_exp, k);
        let x = rand_vec(m * k, seed + 2); // activations stay f32
        let xt = rand_vec(k * n, seed + 4); // [k, n]
        let bias = rand_vec(n, seed + 3);
        let pb = PackedB::from_nk(&w, n, k).unwrap();
        let exps: Vec<i32> = (0..n).map(col_exp).collect();
        let pb16 = pb.clone().into_f16_cols(&exps).unwrap();
        let pa = PackedA::from_rows(&a, m, k).unwrap();
        let pa16 = pa.clone().into_f16(25).unwrap();
        assert!(pb16.is_f16() && pa16.is_f16() && !pb.is_f16());
        // Half the bytes, plus one f32 factor per (padded) column of B / for A.
        assert_eq!(pb16.bytes(), pb.bytes() / 2 + n.div_ceil(16) * 16 * 4);
        assert_eq!(pa16.bytes(), pa.bytes() / 2 + 4);
        for p in 0..k.min(5) {
            for j in 0..n.min(5) {
                assert_eq!(pb16.at(p, j).to_bits(), w[j * k + p].to_bits());
            }
        }
        for mode in [KernelMode::Reference, KernelMode::Portable, KernelMode::Auto] {
            for threads in [1, 3] {
                let mut scratch = Scratch::new(threads);
                let par = Threads(threads);
                let ex = Exec::new(mode, cpu, &par, &mut scratch);
                let run = |aop: AOp<'_>, bop: BOp<'_>, rows: usize, cols: usize| {
                    let mut c = vec![f32::NAN; rows * cols];
                    gemm(&ex, rows, cols, k, aop, bop, &mut c, cols, Epilogue::NONE).unwrap();
                    c
                };
                let bits = |v: Vec<f32>| -> Vec<u32> { v.into_iter().map(f32::to_bits).collect() };
                // Linear weights as B (x W^T + b), m rows of activations.
                let mut f32_b = vec![0.0f32; m * n];
                let mut f16_b = vec![0.0f32; m * n];
                let epi = Epilogue::cols(&bias).relu(true);
                gemm(&ex, m, n, k, AOp::Rows { a: &x, lda: k }, BOp::Packed(&pb), &mut f32_b, n, epi).unwrap();
                gemm(&ex, m, n, k, AOp::Rows { a: &x, lda: k }, BOp::Packed(&pb16), &mut f16_b, n, epi).unwrap();
                assert_eq!(bits(f32_b), bits(f16_b), "B {m}x{n}x{k} {mode:?} threads {threads}");
                // Convolution-style weights as A, activations [k, n] as B.
                let c32 = run(AOp::Packed(&pa), BOp::Kn { b: &xt, ldb: n }, m, n);
                let c16 = run(AOp::Packed(&pa16), BOp::Kn { b: &xt, ldb: n }, m, n);
                assert_eq!(bits(c32), bits(c16), "A {m}x{n}x{k} {mode:?} threads {threads}");
            }
        }
    }
}

/// The host's features when `Auto` resolves to the AVX-512 path; `None`
/// (and a note that `test` checks nothing) on a CPU without AVX-512F.
fn avx512_host(test: &str) -> Option<CpuFeatures> {
    let cpu = host();
    if Path::select(KernelMode::Auto, cpu) == Path::Avx512 {
        Some(cpu)
    } else {
        eprintln!("no AVX-512F here: {test} checks nothing");
        None
    }
}

/// The AVX-512 GEMM (6 x 32 tiles over pairs of 16-column panels, partial
/// pairs on the AVX2 tile) gives exactly the AVX2 path's bits: every
/// operand kind, epilogue, f16-stored weights, strided output, sizes that
/// leave partial pairs and partial rows. Skipped (with a note) on a CPU
/// without AVX-512F.
#[test]
fn avx512_gemm_gives_the_avx2_bits() {
    let Some(cpu) = avx512_host("avx512_gemm_gives_the_avx2_bits") else {
        return;
    };
    let sizes: Vec<(usize, usize, usize)> = SIZES
        .iter()
        .copied()
        .chain([(6, 32, 40), (12, 48, 256), (19, 64, 300), (71, 95, 129), (37, 512, 70)])
        .collect();
    let mut checked = 0;
    for (t, &(m, n, k)) in sizes.iter().enumerate() {
        let seed = 900 + 10 * t as u64;
        let a = rand_vec(m * k, seed);
        let w = rand_vec(n * k, seed + 1);
        let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect();
        let bias_c = rand_vec(n, seed + 2);
        let bias_r = rand_vec(m, seed + 3);
        let ldc = n + 3;
        let res = rand_vec(m * ldc, seed + 4);
        let pb = PackedB::from_nk(&w, n, k).unwrap();
        let pb16 = pb.clone().into_f16(3).unwrap();
        let pa = PackedA::from_rows(&a, m, k).unwrap();
        let pa16 = pa.clone().into_f16(-2).unwrap();
        let aops = [AOp::Rows { a: &a, lda: k }, AOp::Packed(&pa), AOp::Packed(&pa16)];
        let bops = [BOp::Packed(&pb), BOp::Packed(&pb16), BOp::Nk { b: &w, ldb: k }, BOp::Kn { b: &wt, ldb: n }];
        let epis = [
            Epilogue::NONE,
            Epilogue::cols(&bias_c).relu(true),
            Epilogue::rows(&bias_r),
            Epilogue::cols(&bias_c).residual(&res, ldc).relu(true),
        ];
        for epi in epis {
            for (ai, aop) in aops.iter().copied().enumerate() {
                for (bi, bop) in bops.iter().copied().enumerate() {
                    let mut out = [vec![7.0f32; m * ldc], vec![7.0f32; m * ldc]];
                    for (mode, c) in [KernelMode::Avx2, KernelMode::Auto].into_iter().zip(out.iter_mut()) {
                        let mut scratch = Scratch::new(2);
                        let ex = Exec::new(mode, cpu, &Threads(2), &mut scratch);
                        gemm(&ex, m, n, k, aop, bop, c, ldc, epi).unwrap();
                    }
                    let same = out[0].iter().zip(&out[1]).all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "{m}x{n}x{k} a{ai} b{bi} {epi:?}: AVX-512 bits differ from AVX2");
                    for i in 0..m {
                        assert!(out[1][i * ldc + n..(i + 1) * ldc].iter().all(|&v| v == 7.0), "padding written");
                    }
                    checked += 1;
                }
            }
        }
    }
    assert_eq!(checked, sizes.len() * 4 * 3 * 4);
}

/// The AVX-512 sampling (16-wide corner tables, ZMM accumulators) gives
/// the AVX2 path's bits: inside, border, outside and non-finite locations,
/// sample counts that leave partial tables, every channel width it takes.
#[test]
fn avx512_sampling_gives_the_avx2_bits() {
    let Some(cpu) = avx512_host("avx512_sampling_gives_the_avx2_bits") else {
        return;
    };
    let levels = [
        Level { start: 0, h: 13, w: 17 },
        Level { start: 221, h: 7, w: 9 },
        Level { start: 284, h: 4, w: 5 },
        Level { start: 304, h: 1, w: 2 },
    ];
    let rows = 306;
    let mut checked = 0;
    for hd in [16usize, 32, 64] {
        let ld = hd * 4 + 3;
        let value = rand_vec(rows * ld, 40 + hd as u64);
        for points in [1usize, 3, 4, 5] {
            for nlev in [1usize, 3, 4] {
                let n = nlev * points;
                let mut locs = rand_vec(2 * n, 70 + (points * nlev) as u64);
                for (i, l) in locs.iter_mut().enumerate() {
                    *l = match i % 13 {
                        2 => -0.3,
                        4 => 1.2,
                        6 => 0.0,
                        8 => 1.0,
                        10 if i < 13 => f32::NAN,
                        11 if i < 13 => f32::NEG_INFINITY,
                        _ => 0.5 + 0.55 * *l,
                    };
                }
                let weights = rand_vec(n, 5 + n as u64);
                for ch0 in [0, hd, ld - hd] {
                    let mut out = [vec![f32::NAN; hd], vec![f32::NAN; hd]];
                    for (mode, o) in [KernelMode::Avx2, KernelMode::Auto].into_iter().zip(out.iter_mut()) {
                        sample_sum(
                            Path::select(mode, cpu),
                            &value,
                            ld,
                            ch0,
                            &levels[..nlev],
                            points,
                            &locs,
                            &weights,
                            o,
                        )
                        .unwrap();
                    }
                    assert!(
                        out[0].iter().zip(&out[1]).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "hd {hd} points {points} levels {nlev} ch0 {ch0}: {:?} vs {:?}",
                        &out[0][..4],
                        &out[1][..4]
                    );
                    checked += 1;
                }
            }
        }
    }
    assert_eq!(checked, 3 * 4 * 3 * 3);
}

/// The AVX-512 softmax (16-wide `exp`, the AVX2 path's eight-lane sum
/// order) gives the AVX2 path's bits: every length from 0 to 70 plus the
/// decoder's 900, ordinary and extreme values, +-0, +-inf and NaN rows.
#[test]
fn avx512_softmax_gives_the_avx2_bits() {
    if avx512_host("avx512_softmax_gives_the_avx2_bits").is_none() {
        return;
    }
    let mut checked = 0;
    for len in (0..=70).chain([900, 901]) {
        for kind in 0..6 {
            let mut row: Vec<f32> = rand_vec(len, 1000 + len as u64 * 7 + kind)
                .iter()
                .map(|&v| match kind {
                    0 => v,
                    1 => 40.0 * v,
                    2 => 200.0 * v, // beyond exp's clamps
                    _ => 5.0 * v,
                })
                .collect();
            if len > 3 {
                match kind {
                    3 => {
                        row[1] = -0.0;
                        row[len - 1] = 0.0;
                    }
                    4 => row[len / 2] = f32::NEG_INFINITY,
                    5 => row[len - 2] = if len % 2 == 0 { f32::NAN } else { f32::INFINITY },
                    _ => {}
                }
            }
            let (mut a, mut b) = (row.clone(), row);
            softmax_with(Path::Avx2Fma, &mut a);
            softmax_with(Path::Avx512, &mut b);
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "len {len} kind {kind}: AVX-512 softmax bits differ"
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 73 * 6);
}

// ------------------------------------------------------------------- pool --

/// The separable max pool (per-plane tasks, 64-column chunks) gives the
/// window loop's bits on every size from 1 x 1 to 9 x 140 (chunk edges,
/// odd and even sides), with NaNs, infinities and both zeros in the
/// windows (which zero wins and which NaN payload survives are part of
/// the bits), on one thread and on two.
#[test]
fn separable_max_pool_gives_the_window_loop_bits() {
    let cpu = host();
    let mut scratch = Scratch::new(2);
    let specials = [f32::NAN, -f32::NAN, f32::from_bits(0x7fc0_1234), f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0];
    let mut checked = 0;
    for h in 1..=9 {
        for w in (1..=20).chain([63, 64, 65, 127, 128, 129, 130, 140]) {
            let c = 3;
            let mut x = rand_vec(c * h * w, (h * 1000 + w) as u64);
            for (i, v) in x.iter_mut().enumerate() {
                // Coarse values, so ties (and -0.0 / 0.0 ties) happen.
                *v = (*v * 4.0).round() * 0.25;
                if i % 11 == 3 {
                    *v = specials[(i / 11) % specials.len()];
                }
            }
            let n = c * max_pool2d_out_dim(h) * max_pool2d_out_dim(w);
            let mut want = vec![1.5f32; n];
            let ex = Exec::new(KernelMode::Reference, cpu, &Sequential, &mut scratch);
            max_pool2d_3x3_s2_p1(&ex, &x, c, h, w, &mut want).unwrap();
            for mode in FAST {
                for par in [&Sequential as &dyn Parallel, &Threads(2)] {
                    let ex = Exec::new(mode, cpu, par, &mut scratch);
                    let mut got = vec![1.5f32; n];
                    max_pool2d_3x3_s2_p1(&ex, &x, c, h, w, &mut got).unwrap();
                    assert_eq!(bits(&got), bits(&want), "{c}x{h}x{w} {mode:?}");
                    checked += 1;
                }
            }
        }
    }
    assert_eq!(checked, 9 * 28 * 4);
}

// --------------------------------------------------------------- winograd --

/// Winograd F(2x2, 3x3) against the direct seven-loop convolution (in f64
/// for the expected values' scale): odd and even sides, channel counts
/// that are not multiples of the 6-row or 16-column panels, every
/// epilogue, one thread and two, portable and fast kernels. Also: the same
/// bits for any thread count and for AVX2 vs AVX-512.
#[test]
fn winograd_matches_the_direct_convolution() {
    let cpu = host();
    let mut scratch = Scratch::new(2);
    for (c_in, c_out, h, w) in [
        (1, 1, 1, 1),
        (3, 5, 2, 3),
        (7, 13, 5, 4),
        (16, 32, 9, 9),
        (20, 6, 8, 17),
        (64, 40, 12, 7),
        (300, 70, 6, 6),
        (4, 7, 9, 70),
        (3, 17, 6, 64),
        (5, 3, 40, 37),
    ] {
        let x = rand_vec(c_in * h * w, 11 + c_in as u64);
        let wts = rand_vec(c_out * c_in * 9, 12 + c_out as u64);
        let bias = rand_vec(c_out, 13);
        let res = rand_vec(c_out * h * w, 14);
        let wt = Winograd3x3::from_oihw(&wts, c_out, c_in).unwrap();
        // All tile rows at once, and groups of about a third of them (the
        // last group shorter).
        let (vl, ml) = winograd_scratch_lens(c_in, c_out, h, w, usize::MAX).unwrap();
        let (v1, m1) = winograd_scratch_lens(c_in, c_out, h, w, 0).unwrap();
        let third = h.div_ceil(2).div_ceil(3);
        let (vg, mg) = winograd_scratch_lens(c_in, c_out, h, w, third * (v1 + m1)).unwrap();
        // Direct sums in f64: the value and the scale sum |w x| per output.
        let (mut want, mut scale) = (vec![0.0f32; c_out * h * w], vec![0.0f32; c_out * h * w]);
        for co in 0..c_out {
            for y in 0..h {
                for xx in 0..w {
                    let (mut s, mut a) = (0.0f64, 0.0f64);
                    for ci in 0..c_in {
                        for dy in 0..3 {
                            for dx in 0..3 {
                                let (iy, ix) = (y as isize + dy as isize - 1, xx as isize + dx as isize - 1);
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                let p = f64::from(wts[(co * c_in + ci) * 9 + dy * 3 + dx])
                                    * f64::from(x[(ci * h + iy as usize) * w + ix as usize]);
                                s += p;
                                a += p.abs();
                            }
                        }
                    }
                    want[(co * h + y) * w + xx] = s as f32;
                    scale[(co * h + y) * w + xx] = (a + 1.0) as f32;
                }
            }
        }
        for (ei, relu_res) in [(false, false), (true, true), (true, false)].into_iter().enumerate() {
            let (relu, with_res) = relu_res;
            let mut epi = Epilogue::rows(&bias).relu(relu);
            if with_res {
                epi = epi.residual(&res, h * w);
            }
            let expect: Vec<f32> = want
                .iter()
                .enumerate()
                .map(|(i, &s)| {
                    let mut o = s + bias[i / (h * w)] + if with_res { res[i] } else { 0.0 };
                    if relu && o < 0.0 {
                        o = 0.0;
                    }
                    o
                })
                .collect();
            let mut first: Option<Vec<u32>> = None;
            for mode in [KernelMode::Portable, KernelMode::Avx2, KernelMode::Auto] {
                for (par, (vl, ml)) in [
                    (&Sequential as &dyn Parallel, (vl, ml)),
                    (&Threads(2), (vl, ml)),
                    (&Sequential, (vg, mg)),
                    (&Threads(2), (v1, m1)),
                ] {
                    let (mut v, mut m) = (vec![f32::NAN; vl], vec![f32::NAN; ml]);
                    let mut got = vec![f32::NAN; c_out * h * w];
                    let ex = Exec::new(mode, cpu, par, &mut scratch);
                    conv3x3_winograd(&ex, &wt, &x, h, w, &mut got, epi, &mut v, &mut m).unwrap();
                    let e = max_rel(&got, &expect, &scale);
                    assert!(e <= 2e-6, "{c_in}->{c_out} {h}x{w} epi {ei} {mode:?}: rel err {e}");
                    // Modes that resolve to one SIMD path give one set of
                    // bits (on AArch64 `Avx2` is the portable path).
                    if Path::select(mode, cpu) != Path::Portable {
                        let b = bits(&got);
                        match &first {
                            None => first = Some(b),
                            Some(f) => assert_eq!(f, &b, "{c_in}->{c_out} {h}x{w} {mode:?}: bits differ"),
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn winograd_rejects_bad_lengths() {
    let cpu = host();
    let mut scratch = Scratch::new(1);
    let ex = Exec::new(KernelMode::Auto, cpu, &Sequential, &mut scratch);
    assert!(Winograd3x3::from_oihw(&[0.0; 17], 2, 1).is_err());
    let wt = Winograd3x3::from_oihw(&[0.5; 2 * 3 * 9], 2, 3).unwrap();
    let (vl, ml) = winograd_scratch_lens(3, 2, 5, 5, 0).unwrap();
    let (mut v, mut m) = (vec![0.0; vl], vec![0.0; ml]);
    let x = vec![1.0; 3 * 25];
    let mut out = vec![0.0; 2 * 25];
    assert!(conv3x3_winograd(&ex, &wt, &x, 5, 5, &mut out, Epilogue::NONE, &mut v, &mut m).is_ok());
    assert!(conv3x3_winograd(&ex, &wt, &x[..74], 5, 5, &mut out, Epilogue::NONE, &mut v, &mut m).is_err());
    assert!(conv3x3_winograd(&ex, &wt, &x, 5, 5, &mut out[..49], Epilogue::NONE, &mut v, &mut m).is_err());
    assert!(conv3x3_winograd(&ex, &wt, &x, 5, 5, &mut out, Epilogue::NONE, &mut v[..vl - 1], &mut m).is_err());
    assert!(conv3x3_winograd(&ex, &wt, &x, 5, 5, &mut out, Epilogue::NONE, &mut v, &mut m[..ml - 1]).is_err());
    assert!(conv3x3_winograd(&ex, &wt, &x, 5, 5, &mut out, Epilogue::rows(&[1.0; 3]), &mut v, &mut m).is_err());
    assert!(winograd_scratch_lens(usize::MAX, 2, 5, 5, 0).is_err());
}

// ----------------------------------------------------------------- panels --

/// `panels_from_nk` / `panels_from_kn` give the layout `BOp::Panels`
/// reads: a GEMM over them gives the bits of the same GEMM over the
/// strided `Nk` / `Kn` operands (the attention's k^T and v, read in place
/// with a row stride larger than the row), padding columns zero; short
/// buffers are refused.
#[test]
fn panel_packers_give_the_strided_operands_bits() {
    let cpu = host();
    let mut scratch = Scratch::new(2);
    for &(m, n, k, ld_extra) in &[(1, 1, 1, 0), (7, 17, 5, 3), (900, 37, 32, 224), (13, 64, 70, 1)] {
        let a = rand_vec(m * k, 1);
        // B^T rows (n rows of k, stride k + extra) and B rows (k rows of n).
        let ldt = k + ld_extra;
        let bt = rand_vec(n * ldt, 2);
        let ldb = n + ld_extra;
        let b = rand_vec(k * ldb, 3);
        let len = panels_len(k, n).unwrap();
        assert_eq!(len, n.div_ceil(16) * 16 * k);
        for mode in FAST {
            for par in [&Sequential as &dyn Parallel, &Threads(2)] {
                for (transposed, src, ld) in [(true, &bt, ldt), (false, &b, ldb)] {
                    let mut panels = vec![f32::NAN; len];
                    let strided = if transposed {
                        panels_from_nk(src, ld, n, k, &mut panels).unwrap();
                        BOp::Nk { b: src, ldb: ld }
                    } else {
                        panels_from_kn(src, ld, k, n, &mut panels).unwrap();
                        BOp::Kn { b: src, ldb: ld }
                    };
                    // Padding columns of the last panel are zero.
                    if n % 16 != 0 {
                        let last = &panels[(n / 16) * 16 * k..];
                        assert!(last.chunks_exact(16).all(|r| r[n % 16..].iter().all(|&v| v == 0.0)));
                    }
                    let ex = Exec::new(mode, cpu, par, &mut scratch);
                    let (mut want, mut got) = (vec![0.0f32; m * n], vec![0.0f32; m * n]);
                    gemm(&ex, m, n, k, AOp::Rows { a: &a, lda: k }, strided, &mut want, n, Epilogue::NONE).unwrap();
                    gemm(
                        &ex,
                        m,
                        n,
                        k,
                        AOp::Rows { a: &a, lda: k },
                        BOp::Panels { b: &panels, stride: 16 * k },
                        &mut got,
                        n,
                        Epilogue::NONE,
                    )
                    .unwrap();
                    assert_eq!(bits(&got), bits(&want), "{m}x{n}x{k} transposed {transposed} {mode:?}");
                }
            }
        }
        let mut short = vec![0.0f32; len - 1];
        assert!(panels_from_nk(&bt, ldt, n, k, &mut short).is_err());
        assert!(panels_from_kn(&b, ldb, k, n, &mut short).is_err());
        let mut ok = vec![0.0f32; len];
        assert!(panels_from_nk(&bt[..bt.len() - ld_extra - 1], ldt, n, k, &mut ok).is_err());
        assert!(panels_from_kn(&b[..b.len() - ld_extra - 1], ldb, k, n, &mut ok).is_err());
        // Empty operands write nothing and do not fail.
        assert!(panels_from_nk(&[], 1, 0, k, &mut []).is_ok() && panels_from_kn(&[], 1, 0, n, &mut []).is_ok());
        // A panel stride shorter than a panel is refused by the GEMM.
        let ex = Exec::new(KernelMode::Auto, cpu, &Sequential, &mut scratch);
        let mut c = vec![0.0f32; m * n];
        assert!(gemm(
            &ex,
            m,
            n,
            k,
            AOp::Rows { a: &a, lda: k },
            BOp::Panels { b: &ok, stride: 16 * k - 1 },
            &mut c,
            n,
            Epilogue::NONE
        )
        .is_err());
    }
}

/// Multi-head attention for `n` tokens with `q | k` rows (stride `2 d`),
/// `v` rows (stride `d`): the fused kernel against (1) an f64 evaluation
/// of softmax(q k^T) v per head, (2) the same path's unfused sequence
/// built from the public kernels (two GEMMs and a softmax per head), bit
/// for bit, (3) itself on other thread counts and, on AVX-512, the AVX2
/// path; and its length checks.
#[test]
fn attention_matches_unfused_and_f64() {
    let cpu = host();
    for &(n, heads, hd) in &[(1, 1, 4), (37, 3, 8), (100, 2, 32), (161, 8, 16)] {
        let d = heads * hd;
        let qk = rand_vec(n * 2 * d, 31);
        let v = rand_vec(n * d, 32);
        let plen = attention_panels_len(n, heads, hd).unwrap();
        let run = |mode: KernelMode, threads: usize| {
            let mut scratch = Scratch::new(threads);
            let par = Threads(threads);
            let ex = Exec::new(mode, cpu, &par, &mut scratch);
            let (mut panels, mut scores) = (vec![0.0f32; plen], vec![0.0f32; n * n]);
            // Padding columns of out (stride d + 3) must stay untouched.
            let mut out = vec![7.0f32; n * (d + 3)];
            let q = Strided { data: &qk, ld: 2 * d };
            let k = Strided { data: &qk[d..], ld: 2 * d };
            attention(&ex, n, heads, hd, q, k, Strided { data: &v, ld: d }, &mut panels, &mut scores, &mut out, d + 3)
                .unwrap();
            out
        };
        // (1) f64 per head.
        let mut want = vec![0.0f64; n * d];
        for h in 0..heads {
            for i in 0..n {
                let s: Vec<f64> = (0..n)
                    .map(|j| {
                        (0..hd)
                            .map(|c| f64::from(qk[i * 2 * d + h * hd + c]) * f64::from(qk[j * 2 * d + d + h * hd + c]))
                            .sum()
                    })
                    .collect();
                let mx = s.iter().cloned().fold(f64::MIN, f64::max);
                let e: Vec<f64> = s.iter().map(|x| (x - mx).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..hd {
                    want[i * d + h * hd + c] = (0..n).map(|j| e[j] / z * f64::from(v[j * d + h * hd + c])).sum();
                }
            }
        }
        for mode in [KernelMode::Reference, KernelMode::Portable, KernelMode::Auto] {
            let got = run(mode, 1);
            for i in 0..n {
                assert!(got[i * (d + 3) + d..(i + 1) * (d + 3)].iter().all(|&x| x == 7.0), "{mode:?}: padding written");
                for c in 0..d {
                    let (g, w) = (f64::from(got[i * (d + 3) + c]), want[i * d + c]);
                    assert!(
                        (g - w).abs() <= 2e-5 * (1.0 + w.abs()),
                        "{mode:?} n {n} heads {heads} hd {hd} ({i},{c}): {g} vs {w}"
                    );
                }
            }
        }
        for mode in FAST {
            let one = run(mode, 1);
            // (2) The unfused sequence on the same path.
            let mut scratch = Scratch::new(1);
            let ex = Exec::new(mode, cpu, &Sequential, &mut scratch);
            let mut unf = vec![7.0f32; n * (d + 3)];
            let mut scores = vec![0.0f32; n * n];
            let mut panels = vec![0.0f32; panels_len(hd, n).unwrap().max(panels_len(n, hd).unwrap())];
            for h in 0..heads {
                let c0 = h * hd;
                panels_from_nk(&qk[d + c0..], 2 * d, n, hd, &mut panels).unwrap();
                let (a, b) = (AOp::Rows { a: &qk[c0..], lda: 2 * d }, BOp::Panels { b: &panels, stride: hd * 16 });
                gemm(&ex, n, n, hd, a, b, &mut scores, n, Epilogue::NONE).unwrap();
                softmax_rows_with(ex.path(), &mut scores, n, n).unwrap();
                panels_from_kn(&v[c0..], d, n, hd, &mut panels).unwrap();
                let (a, b) = (AOp::Rows { a: &scores, lda: n }, BOp::Panels { b: &panels, stride: n * 16 });
                gemm(&ex, n, hd, n, a, b, &mut unf[c0..], d + 3, Epilogue::NONE).unwrap();
            }
            assert!(bits(&one) == bits(&unf), "{mode:?} n {n}: fused differs from the unfused sequence");
            // (3) Threads.
            for threads in [2, 3] {
                assert!(bits(&run(mode, threads)) == bits(&one), "{mode:?} n {n}: {threads} threads differ");
            }
        }
        if Path::select(KernelMode::Auto, cpu) == Path::Avx512 {
            assert!(
                bits(&run(KernelMode::Avx2, 2)) == bits(&run(KernelMode::Auto, 2)),
                "n {n}: AVX-512 bits differ from AVX2"
            );
        }
    }
    // Lengths: short panels, scores, output, operands: errors, not panics.
    let (n, heads, hd) = (10, 2, 4);
    let d = heads * hd;
    let (qk, v) = (rand_vec(n * 2 * d, 1), rand_vec(n * d, 2));
    let plen = attention_panels_len(n, heads, hd).unwrap();
    let mut scratch = Scratch::new(2);
    let par = Threads(2);
    let ex = Exec::new(KernelMode::Auto, cpu, &par, &mut scratch);
    let q = Strided { data: &qk, ld: 2 * d };
    let k = Strided { data: &qk[d..], ld: 2 * d };
    let vv = Strided { data: &v, ld: d };
    let cases: [(usize, usize, usize, Strided<'_>); 5] = [
        (plen - 1, n * n, n * d, vv),
        (plen, n * n - 1, n * d, vv),
        (plen, n * n, n * d - 1, vv),
        (plen, n * n, n * d, Strided { data: &v[..n * d - 1], ld: d }),
        (plen, n * n, n * d, Strided { data: &v, ld: hd - 1 }),
    ];
    for (i, &(pl, sl, ol, vop)) in cases.iter().enumerate() {
        let (mut p, mut s, mut o) = (vec![0.0f32; pl], vec![0.0f32; sl], vec![0.0f32; ol]);
        assert!(attention(&ex, n, heads, hd, q, k, vop, &mut p, &mut s, &mut o, d).is_err(), "case {i} accepted");
    }
}

/// `add_into` on 1 and 3 threads over a length that is not a whole number
/// of its chunks: every element `a + b`, mismatched lengths rejected.
#[test]
fn add_into_is_elementwise_on_any_threads() {
    let n = 40_000;
    let (a, b) = (rand_vec(n, 41), rand_vec(n, 42));
    for threads in [1, 3] {
        let mut scratch = Scratch::new(threads);
        let par = Threads(threads);
        let ex = Exec::new(KernelMode::Auto, host(), &par, &mut scratch);
        let mut out = vec![0.0f32; n];
        add_into(&ex, &a, &b, &mut out).unwrap();
        assert!(
            out.iter().zip(a.iter().zip(&b)).all(|(o, (x, y))| o.to_bits() == (x + y).to_bits()),
            "{threads} threads"
        );
        assert!(add_into(&ex, &a[1..], &b, &mut out).is_err());
        assert!(add_into(&ex, &a, &b[1..], &mut out).is_err());
    }
}

// ------------------------------------------- FMA order: x86 SIMD == NEON --

/// The fast path `Auto` resolves to when it is one of the explicit-SIMD
/// FMA paths (AVX2, AVX-512, NEON); `None` (and a note that `test` checks
/// nothing) on the portable path.
fn simd_host(test: &str) -> Option<(CpuFeatures, Path)> {
    let cpu = host();
    match Path::select(KernelMode::Auto, cpu) {
        p @ (Path::Avx2Fma | Path::Avx512 | Path::Neon) => Some((cpu, p)),
        p => {
            eprintln!("{p:?} here (no AVX2 / NEON): {test} checks nothing");
            None
        }
    }
}

/// The GEMM of the SIMD paths, element by element: the initial value (bias
/// or 0), one fused multiply-add per `p` in increasing order, `+
/// residual`, `x < 0 ? 0 : x`. Written with `f32::mul_add` (a correctly
/// rounded FMA in std on every target), it is the operation order the
/// AVX2 / AVX-512 tiles document and the NEON tile promises to repeat;
/// the test below holds each of them to it, bit for bit, so the x86 and
/// the AArch64 kernels give the same bits (checked on x86-64 against AVX2,
/// under qemu against NEON, .ci/aarch64).
#[allow(clippy::too_many_arguments)]
fn gemm_fma_chain(
    m: usize,
    n: usize,
    k: usize,
    a: &dyn Fn(usize, usize) -> f32,
    b: &dyn Fn(usize, usize) -> f32,
    bias: &dyn Fn(usize, usize) -> f32,
    res: Option<(&[f32], usize)>,
    relu: bool,
    ldc: usize,
    out: &mut [f32],
) {
    for i in 0..m {
        for j in 0..n {
            let mut acc = bias(i, j);
            for p in 0..k {
                acc = a(i, p).mul_add(b(p, j), acc);
            }
            if let Some((r, ld)) = res {
                acc += r[i * ld + j];
            }
            if relu && acc < 0.0 {
                acc = 0.0;
            }
            out[i * ldc + j] = acc;
        }
    }
}

/// Cache statements (L1d, L2 bytes) that give other GEMM blockings: 64 deep
/// and 64 wide, 128 and 128, 64 deep with default widths, 1024-wide blocks
/// of prepacked weights.
const CACHES: [(usize, usize); 4] = [(1, 1), (16 << 10, 128 << 10), (8 << 10, 0), (48 << 10, 2 << 20)];

/// Every operand kind (row-major A read in place, packed A, f16-stored A;
/// prepacked, f16-stored, `n x k`, `k x n` and panel B; convolution
/// patches), every epilogue, strided output, sizes with partial tiles and
/// several `KC` slabs, one thread and two: the SIMD path's bits are the FMA
/// chain's (the padding of the strided C is part of the compared bits).
#[test]
fn simd_gemm_gives_the_fma_chain_bits() {
    let Some((cpu, path)) = simd_host("simd_gemm_gives_the_fma_chain_bits") else {
        return;
    };
    let sizes: Vec<(usize, usize, usize)> =
        SIZES.iter().copied().chain([(6, 32, 40), (12, 48, 256), (19, 64, 300), (71, 95, 129)]).collect();
    let mut checked = 0;
    // Full-precision operands (products round: a fused and an unfused
    // multiply-add differ), then values that are halves times powers of
    // two (products of two halves are exact in f32, so these only check
    // the f16-stored operands' widening and the sums).
    for halves in [false, true] {
        for (t, &(m, n, k)) in sizes.iter().enumerate() {
            let seed = 1900 + 10 * t as u64;
            let h = |v: Vec<f32>, e: i32| -> Vec<f32> {
                if !halves {
                    return v;
                }
                v.into_iter().map(|x| half::f16::from_f32(x * 2f32.powi(e)).to_f32() / 2f32.powi(e)).collect()
            };
            let a = h(rand_vec(m * k, seed), -2);
            let w = h(rand_vec(n * k, seed + 1), 3); // [n, k]
            let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect(); // [k, n]
            let bias_c = rand_vec(n, seed + 2);
            let bias_r = rand_vec(m, seed + 3);
            let ldc = n + 3;
            let res = rand_vec(m * ldc, seed + 4);
            let pb = PackedB::from_nk(&w, n, k).unwrap();
            let pb16 = pb.clone().into_f16(3).unwrap();
            let pa = PackedA::from_rows(&a, m, k).unwrap();
            let pa16 = pa.clone().into_f16(-2).unwrap();
            let mut panels = vec![f32::NAN; n.div_ceil(16) * 16 * k];
            panels_from_nk(&w, k, n, k, &mut panels).unwrap();
            let aops: Vec<AOp<'_>> =
                if halves { vec![AOp::Packed(&pa16)] } else { vec![AOp::Rows { a: &a, lda: k }, AOp::Packed(&pa)] };
            let bops: Vec<BOp<'_>> = if halves {
                vec![BOp::Packed(&pb16), BOp::Nk { b: &w, ldb: k }]
            } else {
                vec![
                    BOp::Packed(&pb),
                    BOp::Nk { b: &w, ldb: k },
                    BOp::Kn { b: &wt, ldb: n },
                    BOp::Panels { b: &panels, stride: 16 * k },
                ]
            };
            type Bias<'b> = &'b dyn Fn(usize, usize) -> f32;
            let (zero, cols, rows): (Bias<'_>, Bias<'_>, Bias<'_>) =
                (&|_, _| 0.0, &|_, j| bias_c[j], &|i, _| bias_r[i]);
            let epis = [
                (Epilogue::NONE, zero, None, false),
                (Epilogue::cols(&bias_c).relu(true), cols, None, true),
                (Epilogue::rows(&bias_r), rows, None, false),
                (Epilogue::cols(&bias_c).residual(&res, ldc).relu(true), cols, Some((&res[..], ldc)), true),
            ];
            for (ei, (epi, bias, r, relu)) in epis.into_iter().enumerate() {
                let mut want = vec![7.0f32; m * ldc];
                gemm_fma_chain(m, n, k, &|i, p| a[i * k + p], &|p, j| w[j * k + p], bias, r, relu, ldc, &mut want);
                for (ai, aop) in aops.iter().copied().enumerate() {
                    for (bi, bop) in bops.iter().copied().enumerate() {
                        // Unstated caches, then a stated set that changes
                        // the blocking (shallower slabs, narrower blocks):
                        // the bits must not move (issue 21).
                        let stated = CACHES[(t + ei) % CACHES.len()];
                        for (threads, caches) in [(1, None), (2, None), (1, Some(stated)), (2, Some(stated))] {
                            let cpu = caches.map_or(cpu, |(l1, l2)| cpu.with_caches(l1, l2, 0));
                            let mut scratch = Scratch::new(threads);
                            let par = Threads(threads);
                            let ex = Exec::new(KernelMode::Auto, cpu, &par, &mut scratch);
                            assert_eq!(ex.path(), path);
                            let mut got = vec![7.0f32; m * ldc];
                            gemm(&ex, m, n, k, aop, bop, &mut got, ldc, epi).unwrap();
                            assert!(
                            bits(&got) == bits(&want),
                            "{path:?} {m}x{n}x{k} halves {halves} a{ai} b{bi} epi {ei} threads {threads} caches {caches:?}: not the FMA chain's bits"
                        );
                            checked += 1;
                        }
                    }
                }
            }
        }
    }
    // 2 A x 4 B operands at full precision, 1 x 2 with halves.
    assert_eq!(checked, sizes.len() * 4 * (2 * 4 + 2) * 4);
    // Convolutions: the patch matrix packed from the image, row bias,
    // residual and ReLU.
    for (t, &(ci, hh, ww, co, kk, s, p)) in
        [(3, 19, 21, 7, 7, 2, 3), (17, 13, 40, 9, 3, 1, 1), (65, 6, 6, 17, 3, 1, 1)].iter().enumerate()
    {
        let (oh, ow) = conv2d_out_dims(hh, ww, kk, kk, s, p).unwrap();
        let x = rand_vec(ci * hh * ww, 2100 + t as u64);
        let wts = rand_vec(co * ci * kk * kk, 2200 + t as u64);
        let b = rand_vec(co, 2300 + t as u64);
        let npix = oh * ow;
        let res = rand_vec(co * npix, 2400 + t as u64);
        let kdim = ci * kk * kk;
        // Patch element (p, j): input channel p / (kk*kk) at the tap's
        // offset from output pixel j, 0 in the padding.
        let patch = |q: usize, j: usize| -> f32 {
            let (c, dy, dx) = (q / (kk * kk), q / kk % kk, q % kk);
            let (y, xx) = ((j / ow * s + dy) as isize - p as isize, (j % ow * s + dx) as isize - p as isize);
            if y < 0 || xx < 0 || y >= hh as isize || xx >= ww as isize {
                0.0
            } else {
                x[(c * hh + y as usize) * ww + xx as usize]
            }
        };
        let mut want = vec![0.0f32; co * npix];
        gemm_fma_chain(
            co,
            npix,
            kdim,
            &|i, q| wts[i * kdim + q],
            &patch,
            &|i, _| b[i],
            Some((&res, npix)),
            true,
            npix,
            &mut want,
        );
        let pa = PackedA::from_rows(&wts, co, kdim).unwrap();
        let g = Patches { input: &x, c_in: ci, h: hh, w: ww, kh: kk, kw: kk, stride: s, pad: p, h_out: oh, w_out: ow };
        for caches in [None, Some(CACHES[0]), Some(CACHES[1])] {
            let cpu = caches.map_or(cpu, |(l1, l2)| cpu.with_caches(l1, l2, 0));
            let mut scratch = Scratch::new(2);
            let ex = Exec::new(KernelMode::Auto, cpu, &Threads(2), &mut scratch);
            let mut got = vec![f32::NAN; co * npix];
            let epi = Epilogue::rows(&b).residual(&res, npix).relu(true);
            gemm(&ex, co, npix, kdim, AOp::Packed(&pa), BOp::Patches(g), &mut got, npix, epi).unwrap();
            assert!(bits(&got) == bits(&want), "{path:?} conv case {t} caches {caches:?}: not the FMA chain's bits");
        }
    }
}

/// The SIMD paths' sampling, as scalar code: each sample's corners with
/// the `grid_sample(align_corners=False)` formula of `sample_sum`, then
/// `out = fma(a * w_corner, v, out)` for the samples in order and the four
/// corners of each in order (x0,y0), (x1,y0), (x0,y1), (x1,y1).
#[allow(clippy::too_many_arguments)]
fn sample_fma_chain(
    value: &[f32],
    ld: usize,
    ch0: usize,
    levels: &[Level],
    points: usize,
    locs: &[f32],
    weights: &[f32],
    out: &mut [f32],
) {
    let rows = value.len() / ld;
    out.fill(0.0);
    for (i, &a) in weights.iter().enumerate() {
        let lv = levels[i / points];
        let (w, h) = (lv.w as f32, lv.h as f32);
        let x = ((2.0 * locs[2 * i] - 1.0 + 1.0) * w - 1.0) / 2.0;
        let y = ((2.0 * locs[2 * i + 1] - 1.0 + 1.0) * h - 1.0) / 2.0;
        if !(x.is_finite() && y.is_finite()) {
            continue;
        }
        let (x0, y0) = (x.floor(), y.floor());
        let (x1, y1) = (x0 + 1.0, y0 + 1.0);
        for (cx, cy, f) in [
            (x0, y0, (x1 - x) * (y1 - y)),
            (x1, y0, (x - x0) * (y1 - y)),
            (x0, y1, (x1 - x) * (y - y0)),
            (x1, y1, (x - x0) * (y - y0)),
        ] {
            if cx < 0.0 || cy < 0.0 || cx >= w || cy >= h {
                continue;
            }
            let tok = lv.start + cy as usize * lv.w + cx as usize;
            if tok >= rows {
                continue;
            }
            let f = a * f;
            for (c, o) in out.iter_mut().enumerate() {
                *o = f.mul_add(value[tok * ld + ch0 + c], *o);
            }
        }
    }
}

/// Inside, border, outside and non-finite locations, levels whose rows run
/// past the value matrix, every channel width the SIMD paths take (AVX2:
/// multiples of 8; NEON: of 4): the FMA chain's bits.
#[test]
fn simd_sampling_gives_the_fma_chain_bits() {
    let Some((cpu, path)) = simd_host("simd_sampling_gives_the_fma_chain_bits") else {
        return;
    };
    let levels = [
        Level { start: 0, h: 13, w: 17 },
        Level { start: 221, h: 7, w: 9 },
        Level { start: 284, h: 4, w: 5 },
        // Its last row (306) is past the value matrix: read as zero.
        Level { start: 304, h: 1, w: 3 },
    ];
    let rows = 306;
    let widths: &[usize] = if path == Path::Neon { &[4, 12, 16, 20, 32, 64, 8, 24] } else { &[8, 16, 24, 32, 64] };
    let mut checked = 0;
    for &hd in widths {
        let ld = hd * 4 + 3;
        let value = rand_vec(rows * ld, 140 + hd as u64);
        for points in [1usize, 3, 4, 5] {
            for nlev in [1usize, 3, 4] {
                let n = nlev * points;
                let mut locs = rand_vec(2 * n, 170 + (points * nlev) as u64);
                for (i, l) in locs.iter_mut().enumerate() {
                    *l = match i % 13 {
                        2 => -0.3,
                        4 => 1.2,
                        6 => 0.0,
                        8 => 1.0,
                        10 if i < 13 => f32::NAN,
                        11 if i < 13 => f32::NEG_INFINITY,
                        _ => 0.5 + 0.55 * *l,
                    };
                }
                let weights = rand_vec(n, 15 + n as u64);
                for ch0 in [0, hd, ld - hd] {
                    let mut want = vec![f32::NAN; hd];
                    sample_fma_chain(&value, ld, ch0, &levels[..nlev], points, &locs, &weights, &mut want);
                    let mut got = vec![f32::NAN; hd];
                    sample_sum(
                        Path::select(KernelMode::Auto, cpu),
                        &value,
                        ld,
                        ch0,
                        &levels[..nlev],
                        points,
                        &locs,
                        &weights,
                        &mut got,
                    )
                    .unwrap();
                    assert!(
                        bits(&got) == bits(&want),
                        "{path:?} hd {hd} points {points} levels {nlev} ch0 {ch0}: {:?} vs {:?}",
                        &got[..4],
                        &want[..4]
                    );
                    checked += 1;
                }
            }
        }
    }
    assert_eq!(checked, widths.len() * 4 * 3 * 3);
}

/// The fast `exp` of the SIMD paths as scalar code: the Cephes reduction
/// and polynomial of `exp_fast`, with the AVX2 `exp8`'s fused steps (the
/// constants are `softmax.rs`'s).
fn exp_fma(x: f32) -> f32 {
    const LO: f32 = -87.336_54;
    const HI: f32 = 88.0;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const P: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];
    if x.is_nan() {
        return x;
    }
    if x < LO {
        return 0.0;
    }
    if x > HI {
        return f32::INFINITY;
    }
    let n = x.mul_add(std::f32::consts::LOG2_E, 0.5).floor();
    let r = (-n).mul_add(LN2_HI, x);
    let r = (-n).mul_add(LN2_LO, r);
    let mut p = P[0];
    for &c in &P[1..] {
        p = p.mul_add(r, c);
    }
    let y = p.mul_add(r * r, r) + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// The SIMD paths' softmax as scalar code: the maximum (NaN ignored), `e =
/// exp_fma(x - max)`, the sum as eight lanes over the whole blocks of 8
/// (lane `l` adds elements `8c + l` in order), then the tail and the eight
/// lanes added to 0 in order, `e * (1 / sum)`; a NaN sum makes the row NaN.
fn softmax_fma_model(x: &[f32]) -> Vec<f32> {
    let n = x.len();
    if n == 0 {
        return vec![];
    }
    let m = x.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let e: Vec<f32> = x.iter().map(|&v| exp_fma(v - m)).collect();
    let full = n / 8 * 8;
    let mut lanes = [0.0f32; 8];
    for ch in e[..full].chunks_exact(8) {
        for (l, &v) in lanes.iter_mut().zip(ch) {
            *l += v;
        }
    }
    let mut sum = 0.0f32;
    for &v in e[full..].iter().chain(&lanes) {
        sum += v;
    }
    if sum.is_nan() {
        return vec![f32::NAN; n];
    }
    let inv = 1.0 / sum;
    e.iter().map(|&v| v * inv).collect()
}

/// Every length from 0 to 70 plus the decoder's 900 / 901 (the 16-value
/// body included), ordinary values, values beyond `exp`'s clamps, +-0,
/// -inf, +inf and NaN: the model's bits (a NaN row only as NaN: which
/// payload survives a sum is not specified).
#[test]
fn simd_softmax_gives_the_fma_model_bits() {
    let Some((_, path)) = simd_host("simd_softmax_gives_the_fma_model_bits") else {
        return;
    };
    let mut checked = 0;
    for len in (0..=70).chain([900, 901]) {
        for kind in 0..7 {
            let mut row: Vec<f32> = rand_vec(len, 3000 + len as u64 * 7 + kind)
                .iter()
                .map(|&v| match kind {
                    0 => v,
                    1 => 40.0 * v,
                    2 => 200.0 * v,
                    _ => 5.0 * v,
                })
                .collect();
            if len > 3 {
                match kind {
                    3 => {
                        row[1] = -0.0;
                        row[len - 1] = 0.0;
                    }
                    4 => row[len / 2] = f32::NEG_INFINITY,
                    5 => row[len - 2] = if len % 2 == 0 { f32::NAN } else { f32::INFINITY },
                    6 => row.iter_mut().for_each(|v| *v = (*v * 2.0).round() * 0.5),
                    _ => {}
                }
            }
            let want = softmax_fma_model(&row);
            let mut got = row.clone();
            softmax_with(path, &mut got);
            let same =
                got.iter().zip(&want).all(|(g, w)| if w.is_nan() { g.is_nan() } else { g.to_bits() == w.to_bits() });
            assert!(same && got.len() == want.len(), "{path:?} len {len} kind {kind}: not the model's bits");
            checked += 1;
        }
    }
    assert_eq!(checked, 73 * 7);
}
