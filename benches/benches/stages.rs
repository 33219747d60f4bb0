//! Per-stage time of the full-size model, one thread: backbone, neck
//! (input projections, priority head, RPFM), encoder, the deformable-
//! attention sampling inside encoder and decoder, two-stage + PAQI, decoder,
//! post-processing. `cargo bench -p benches --bench stages`.
//!
//! A stage cannot run alone through the public API, so `FRAMES` whole frames
//! run once up front with a stage timer, and each stage's benchmark reports
//! those recorded per-frame times (criterion's statistics are over the
//! recorded frames, cycled; its spread is theirs). This keeps `cargo bench`
//! to a few minutes while every number is a real measurement.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark: fail loudly

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use engine_core::{infer_with, Frame, Pixels, Stage, Workspace};
use engine_std::threads::host_options;

const FRAMES: usize = 10;

fn stages(c: &mut Criterion) {
    let model = benches::full_model().unwrap();
    let (w, h, px) = benches::thermal_frame().unwrap();
    let frame = Frame { width: w, height: h, pixels: Pixels::Gray16(&px) };
    let mut ws = Workspace::new(&model);
    let mut recorded: Vec<Vec<Duration>> = Vec::new();
    let list =
        [Stage::Backbone, Stage::Neck, Stage::Encoder, Stage::Sampling, Stage::TwoStage, Stage::Decoder, Stage::Post];
    infer_with(&model, &mut ws, &frame, &host_options(None), None).unwrap(); // warm-up
    for _ in 0..FRAMES {
        let clock = benches::StageClock::default();
        let mut opts = host_options(None);
        opts.timer = Some(&clock);
        infer_with(&model, &mut ws, &frame, &opts, None).unwrap();
        recorded.push(list.iter().map(|&s| clock.get(s)).collect());
    }
    let mut g = c.benchmark_group("stage_full_m4_512");
    g.sample_size(10).warm_up_time(Duration::from_millis(100)).measurement_time(Duration::from_millis(500));
    for (si, stage) in list.iter().enumerate() {
        let mut next = 0usize;
        g.bench_function(stage.name(), |b| {
            b.iter_custom(|iters| {
                let mut t = Duration::ZERO;
                for _ in 0..iters {
                    t += recorded[next % FRAMES][si];
                    next += 1;
                }
                t
            })
        });
    }
    g.finish();
}

criterion_group!(benches, stages);
criterion_main!(benches);
