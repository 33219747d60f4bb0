//! Writes the full-size benchmark model: the regenerated PyTorch state dict
//! and the converted engine file.
//! `cargo run --release -p benches --bin full-weights [DIR]` (default
//! `target/gaze-bench`); prints the two paths.

fn main() -> std::process::ExitCode {
    let dir = std::env::args_os().nth(1).map_or_else(benches::cache_dir, std::path::PathBuf::from);
    match benches::full_weights(&dir) {
        Ok((src, out)) => {
            println!("{}", src.display());
            println!("{}", out.display());
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("full-weights: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
