//! The packed GEMM on the model's main shapes (one thread; throughput in
//! FLOP, so criterion's "elem/s" reads as FLOP/s), with the machine's FMA
//! peak printed first for the ratio. `cargo bench -p benches --bench gemm`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark: fail loudly

use benches::rand_vec;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use engine_core::kernels::{
    gemm, AOp, BOp, Epilogue, Exec, KernelMode, PackedA, PackedB, Patches, Scratch, Sequential,
};
use engine_std::threads::host_cpu;

/// M x N x K: (rows, columns, depth) of the linear layers (A = activations,
/// B = prepacked weight) and one convolution as GEMM.
const LINEAR: [(usize, usize, usize, &str); 4] = [
    (5440, 2048, 256, "encoder linear1"),
    (5440, 256, 2048, "encoder linear2"),
    (900, 256, 256, "decoder projection"),
    (5440, 256, 256, "encoder value_proj"),
];

fn gemms(c: &mut Criterion) {
    let peak = benches::fma_peak_gflops();
    println!("FMA peak (AVX2, one thread, best of 20 runs): {peak:.1} GFLOP/s; 88% of it: {:.1}", 0.88 * peak);
    let cpu = host_cpu();
    let mut scratch = Scratch::new(1);
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10)
        .warm_up_time(std::time::Duration::from_millis(300))
        .measurement_time(std::time::Duration::from_secs(3));
    for (m, n, k, what) in LINEAR {
        let a = rand_vec(m * k, 1);
        let w = PackedB::from_nk(&rand_vec(n * k, 2), n, k).unwrap();
        let bias = rand_vec(n, 3);
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        g.bench_function(format!("{m}x{n}x{k} ({what})"), |b| {
            b.iter(|| {
                let ex = Exec::new(KernelMode::Auto, cpu, &Sequential, &mut scratch);
                gemm(&ex, m, n, k, AOp::Rows { a: &a, lda: k }, BOp::Packed(&w), &mut out, n, Epilogue::cols(&bias))
                    .unwrap();
            })
        });
    }
    // The priority head's 3x3 convolution, 256 -> 256 channels on 64x64:
    // C [256, 4096] = W [256, 2304] x patches [2304, 4096] (packed from
    // the image), i.e. the 4096 x 2304 x 256 product.
    let (ci, co, hw) = (256, 256, 64);
    let x = rand_vec(ci * hw * hw, 4);
    let wt = PackedA::from_rows(&rand_vec(co * ci * 9, 5), co, ci * 9).unwrap();
    let bias = rand_vec(co, 6);
    let mut out = vec![0.0f32; co * hw * hw];
    g.throughput(Throughput::Elements((2 * co * ci * 9 * hw * hw) as u64));
    g.bench_function("4096x2304x256 (conv 3x3 256->256 on 64x64)", |b| {
        b.iter(|| {
            let ex = Exec::new(KernelMode::Auto, cpu, &Sequential, &mut scratch);
            let p =
                Patches { input: &x, c_in: ci, h: hw, w: hw, kh: 3, kw: 3, stride: 1, pad: 1, h_out: hw, w_out: hw };
            gemm(&ex, co, hw * hw, ci * 9, AOp::Packed(&wt), BOp::Patches(p), &mut out, hw * hw, Epilogue::rows(&bias))
                .unwrap();
        })
    });
    g.finish();
}

criterion_group!(benches, gemms);
criterion_main!(benches);
