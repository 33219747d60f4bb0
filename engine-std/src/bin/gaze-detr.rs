//! `gaze-detr`: a thin entry point over `engine_std::cli`.

use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args_os().skip(1).map(|a| a.to_string_lossy().into_owned()).collect();
    ExitCode::from(engine_std::cli::run(&args))
}
