//! Load time of weight files (issue 17: plain vs prepacked), in one
//! process: each file is read once into 64-byte aligned memory (as
//! `gaze-detr` reads it), then `Model::from_bytes` runs `RUNS` times per
//! file, the files taking turns, and the median and range are printed.
//!
//!     cargo run --release -p benches --example load_time -- FILE...

use std::time::Instant;

const RUNS: usize = 7;

fn main() -> Result<(), String> {
    let paths: Vec<String> = std::env::args().skip(1).collect();
    let files = paths
        .iter()
        .map(|p| {
            engine_std::model_file::WeightFile::open(&engine_std::model_file::Weights::file(p))
                .map_err(|e| e.to_string())
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); files.len()];
    for _ in 0..RUNS {
        for (f, t) in files.iter().zip(&mut times) {
            let t0 = Instant::now();
            let m = engine_core::Model::from_bytes(&f.bytes).map_err(|e| e.to_string())?;
            t.push(t0.elapsed().as_secs_f64() * 1e3);
            drop(m);
        }
    }
    for (p, t) in paths.iter().zip(&mut times) {
        t.sort_by(f64::total_cmp);
        println!("{p}: median {:.1} ms (min {:.1}, max {:.1}, {RUNS} runs)", t[RUNS / 2], t[0], t[RUNS - 1]);
    }
    Ok(())
}
