//! Shared test helpers: weight files converted from the tiny fixtures, fresh
//! temporary folders, and running the `gaze-detr` binary.
// Test helpers: a failed setup step should stop the test with its message.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Mutex, OnceLock};

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The committed fixture frames.
pub fn frames_dir() -> PathBuf {
    root().join("golden-tests/data/frames")
}

pub fn frame(name: &str) -> PathBuf {
    frames_dir().join(name)
}

pub const THERMAL8: &str = "thermal8_640x480.png";
pub const THERMAL16: &str = "thermal16_640x512.png";

/// The eval fixture folder.
pub fn eval_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/eval")
}

/// A fresh (emptied) folder for one test.
pub fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("engine-std").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Options the tiny fixtures need (spec: read from the checkpoint where the
/// shapes allow; heads, input size and num_select are not derivable).
pub fn tiny_options() -> converters::ConvertOptions {
    converters::ConvertOptions {
        nheads: Some(4),
        input_size: [128, 128],
        num_select: 40,
        ..converters::ConvertOptions::default()
    }
}

/// Convert `golden-tests/data/tiny/<case>/model.safetensors` with `opts`.
pub fn convert_case(case: &str, opts: &converters::ConvertOptions) -> Vec<u8> {
    let src = root().join("golden-tests/data/tiny").join(case).join("model.safetensors");
    let bytes = std::fs::read(&src).unwrap_or_else(|e| panic!("{}: {e}", src.display()));
    converters::convert(&bytes, converters::InputKind::Safetensors, opts)
        .unwrap_or_else(|e| panic!("converting {case}: {e}"))
        .bytes
}

static MODELS: OnceLock<Mutex<Vec<(String, PathBuf)>>> = OnceLock::new();

/// A weight file converted (once per test binary) from a tiny fixture case.
pub fn weights(case: &str) -> PathBuf {
    let m = MODELS.get_or_init(|| Mutex::new(Vec::new()));
    let mut m = m.lock().unwrap();
    if let Some((_, p)) = m.iter().find(|(c, _)| c == case) {
        return p.clone();
    }
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("engine-std").join("models");
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(format!("{case}.{}.safetensors", std::process::id()));
    std::fs::write(&p, convert_case(case, &tiny_options())).unwrap();
    m.push((case.to_string(), p.clone()));
    p
}

/// Result of one run of the binary.
#[derive(Debug)]
pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl Run {
    fn from(o: Output) -> Self {
        Self {
            code: o.status.code().unwrap_or(-1),
            stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
            stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
        }
    }

    /// Assert success (exit 0) and no panic.
    pub fn ok(self) -> Self {
        assert!(!self.stderr.contains("panicked"), "panic:\n{}", self.stderr);
        assert_eq!(self.code, 0, "stdout:\n{}\nstderr:\n{}", self.stdout, self.stderr);
        self
    }

    /// Assert exit status `code`, no panic, and `needle` in stderr.
    pub fn fails(self, code: i32, needle: &str) -> Self {
        assert!(!self.stderr.contains("panicked"), "panic:\n{}", self.stderr);
        assert_eq!(self.code, code, "stdout:\n{}\nstderr:\n{}", self.stdout, self.stderr);
        assert!(self.stderr.contains(needle), "expected `{needle}` in stderr:\n{}", self.stderr);
        self
    }
}

/// Run `gaze-detr` with `args` in `cwd`.
pub fn gaze_detr_in<S: AsRef<std::ffi::OsStr>>(cwd: &Path, args: &[S]) -> Run {
    let out = Command::new(env!("CARGO_BIN_EXE_gaze-detr")).args(args).current_dir(cwd).output().unwrap();
    Run::from(out)
}

/// Run `gaze-detr` with `args`.
pub fn gaze_detr<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Run {
    gaze_detr_in(&std::env::temp_dir(), args)
}

/// Read JSON.
pub fn read_json(p: &Path) -> serde_json::Value {
    let s = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&s).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Path as a string argument.
pub fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}
