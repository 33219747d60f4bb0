//! End-to-end frames/s of the full-size model, f32 and f16 weight files
//! (f16 weights stay half in memory and are widened block by block in the
//! GEMM, `engine_core::kernels::f16`), at 1 thread and at all threads, in
//! one run; on an AVX-512 CPU also with `KernelMode::Avx2` (the kernels of
//! CPUs without it, same bits). `cargo bench -p benches --bench e2e`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark: fail loudly

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};
use engine_core::format::WeightDtype;
use engine_core::kernels::Path;
use engine_core::{infer_with, Frame, KernelMode, Pixels, Workspace};
use engine_std::threads::{host_options, Pool};

fn e2e(c: &mut Criterion) {
    let (w, h, px) = benches::thermal_frame().unwrap();
    let frame = Frame { width: w, height: h, pixels: Pixels::Gray16(&px) };
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut g = c.benchmark_group("e2e_full_m4_512");
    // Seconds per frame: flat sampling, one frame per sample, ten samples.
    g.sampling_mode(SamplingMode::Flat).sample_size(10);
    g.warm_up_time(std::time::Duration::from_millis(1)).measurement_time(std::time::Duration::from_secs(1));
    g.throughput(Throughput::Elements(1)); // frames
    let mut counts = vec![1];
    if all > 1 {
        counts.push(all);
    }
    let mut kernels = vec![(KernelMode::Auto, "")];
    if Path::select(KernelMode::Auto, engine_std::threads::host_cpu()) == Path::Avx512 {
        kernels.push((KernelMode::Avx2, "/avx2"));
    }
    for (dtype, name) in [(WeightDtype::F32, "f32"), (WeightDtype::F16, "f16")] {
        let model = benches::full_model_as(dtype).unwrap();
        for &threads in &counts {
            for &(mode, kname) in &kernels {
                let pool = Pool::new(threads);
                let mut ws = Workspace::with_threads(&model, threads);
                let mut opts = host_options(if threads > 1 { Some(&pool) } else { None });
                opts.kernels = mode;
                g.bench_function(format!("{name}/threads_{threads}{kname}"), |b| {
                    b.iter(|| {
                        let out = infer_with(&model, &mut ws, &frame, &opts, None).unwrap();
                        out.detections.len()
                    })
                });
            }
        }
    }
    g.finish();
}

criterion_group!(benches, e2e);
criterion_main!(benches);
