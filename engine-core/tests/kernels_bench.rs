//! Quick throughput numbers for the gemm and conv kernels (not a benchmark
//! suite, no timed assertions). Run in release:
//!
//! `cargo test -p engine-core --release --test kernels_bench -- --ignored --nocapture`

use std::time::Instant;

use engine_core::kernels::{
    conv2d, conv2d_reference, conv2d_scratch_len, gemm_nn, gemm_nn_reference, gemm_nt, gemm_nt_reference,
};

fn data(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        })
        .collect()
}

/// Best-of-`reps` seconds of `f`.
fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm up
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
#[ignore = "timing; run explicitly in release"]
fn gemm_512_gflops() {
    let (m, n, k) = (512, 512, 512);
    let a = data(m * k, 1);
    let b = data(n * k, 2);
    let bias = data(n, 3);
    let mut c = vec![0.0; m * n];
    let flop = 2.0 * (m * n * k) as f64;
    let r = |t: f64| flop / t / 1e9;
    let t = best(2, || gemm_nt_reference(m, n, k, &a, &b, Some(&bias), &mut c).unwrap_or(()));
    println!("gemm_nt_reference 512^3: {:.2} GFLOP/s ({:.1} ms)", r(t), t * 1e3);
    let t = best(5, || gemm_nt(m, n, k, &a, &b, Some(&bias), &mut c).unwrap_or(()));
    println!("gemm_nt           512^3: {:.2} GFLOP/s ({:.1} ms)", r(t), t * 1e3);
    let t = best(2, || gemm_nn_reference(m, n, k, &a, &b, Some(&bias), &mut c).unwrap_or(()));
    println!("gemm_nn_reference 512^3: {:.2} GFLOP/s ({:.1} ms)", r(t), t * 1e3);
    let t = best(5, || gemm_nn(m, n, k, &a, &b, Some(&bias), &mut c).unwrap_or(()));
    println!("gemm_nn           512^3: {:.2} GFLOP/s ({:.1} ms)", r(t), t * 1e3);
}

#[test]
#[ignore = "timing; run explicitly in release"]
fn conv_256_3x3_64x64_gflops() {
    let (c_in, c_out, h, w, k) = (256, 256, 64, 64, 3);
    let x = data(c_in * h * w, 4);
    let wt = data(c_out * c_in * k * k, 5);
    let bias = data(c_out, 6);
    let mut out = vec![0.0; c_out * h * w];
    let mut scratch = vec![0.0; conv2d_scratch_len(c_in, k, k, h, w)];
    let flop = 2.0 * (c_out * c_in * k * k * h * w) as f64;
    let r = |t: f64| flop / t / 1e9;
    let t =
        best(3, || conv2d(&x, c_in, h, w, &wt, Some(&bias), c_out, k, k, 1, 1, &mut scratch, &mut out).unwrap_or(()));
    println!("conv2d 256->256 3x3 s1 p1 64x64: {:.2} GFLOP/s ({:.1} ms)", r(t), t * 1e3);
    let t = best(1, || conv2d_reference(&x, c_in, h, w, &wt, Some(&bias), c_out, k, k, 1, 1, &mut out).unwrap_or(()));
    println!("conv2d_reference same:           {:.2} GFLOP/s ({:.1} ms)", r(t), t * 1e3);
}

#[test]
#[ignore = "timing; run explicitly in release"]
fn conv_resnet_shapes_gflops() {
    // (c_in, c_out, h, w, k, stride, pad): ResNet-50 at 512x512 input.
    let shapes = [
        (3, 64, 512, 512, 7, 2, 3),
        (64, 64, 128, 128, 3, 1, 1),
        (256, 64, 128, 128, 1, 1, 0),
        (256, 512, 128, 128, 1, 2, 0),
        (512, 512, 16, 16, 3, 1, 1),
    ];
    for (c_in, c_out, h, w, k, s, p) in shapes {
        let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let x = data(c_in * h * w, 7);
        let wt = data(c_out * c_in * k * k, 8);
        let bias = data(c_out, 9);
        let mut out = vec![0.0; c_out * oh * ow];
        let mut scratch = vec![0.0; conv2d_scratch_len(c_in, k, k, oh, ow)];
        let flop = 2.0 * (c_out * c_in * k * k * oh * ow) as f64;
        let t = best(2, || {
            conv2d(&x, c_in, h, w, &wt, Some(&bias), c_out, k, k, s, p, &mut scratch, &mut out).unwrap_or(())
        });
        println!("conv2d {c_in}->{c_out} {k}x{k} s{s} p{p} {h}x{w}: {:.2} GFLOP/s ({:.1} ms)", flop / t / 1e9, t * 1e3);
    }
}
