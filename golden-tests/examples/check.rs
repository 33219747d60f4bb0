//! Dev tool: compare a converted weight file with a fixture case.
//! `cargo run --release -p golden-tests --example check -- WEIGHTS CASE [FRAME]`
#![allow(clippy::unwrap_used, clippy::expect_used)] // a developer tool: failing loudly is the point
use golden_tests::engine_check::check_case;
use golden_tests::fixtures::{list_cases, Suite};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let bytes = std::fs::read(&a[1]).unwrap();
    let t = std::time::Instant::now();
    let model = engine_core::Model::from_bytes(&bytes).unwrap();
    let mut ws = engine_core::Workspace::new(&model);
    eprintln!("loaded in {:?}, workspace {} MB", t.elapsed(), ws.bytes() >> 20);
    let suite = if a[2].starts_with("full") { Suite::Full } else { Suite::Tiny };
    let case = list_cases(suite).unwrap().into_iter().find(|c| c.name == a[2]).unwrap();
    let frames = case.frames().unwrap();
    for f in frames.iter().filter(|f| a.get(3).is_none_or(|x| x == *f)) {
        let t = std::time::Instant::now();
        let out = check_case(&model, &mut ws, &case, f).unwrap();
        println!(
            "== {} / {f}: {} failures, forced ranking: {} ({:?})",
            a[2],
            out.failures.len(),
            out.forced,
            t.elapsed()
        );
        for l in &out.lines {
            println!("  {l}");
        }
    }
}
