//! The C example (examples/c/detect.c), compiled with the system C compiler
//! against the static library cargo just built, run on the README's demo
//! model and frames: its detections, PAQI gate and peaks must equal the
//! Rust CLI's (`gaze-detr detect`, run through `engine_std::cli::run`) on
//! the same frames, and under valgrind it must show no memory error and no
//! leak (issue 17). The valgrind run uses the tiny M4 fixture
//! (golden-tests/data/tiny/tiny_m4, converted here): the same library
//! paths (gate, peaks, priority map, pool, workspace) at a 128 x 128 input,
//! where the 640 x 512 demo model took minutes under valgrind.
//!
//! The demo frames are PNG; C has no PNG decoder here, so the test writes
//! them as binary PGM (P5, 16-bit samples big-endian as PGM defines) first.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, reason = "test code: a failure is the report")]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use serde_json::Value;

const THRESHOLD: &str = "0.05";

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn demo() -> PathBuf {
    root().join("engine-std/assets/demo")
}

/// `libgaze_detr.a` of this build: cargo compiles the library's crate
/// types (rlib, staticlib, cdylib) in one go before the tests, into the
/// profile folder above this test's `deps/`. If it is missing (a build
/// without the staticlib), build it.
fn staticlib() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let profile_dir = exe.parent().and_then(Path::parent).unwrap().to_path_buf();
    let lib = profile_dir.join("libgaze_detr.a");
    if !lib.exists() {
        let mut cargo = Command::new(env!("CARGO"));
        cargo.args(["build", "-p", "engine-capi", "--lib"]).current_dir(root());
        if profile_dir.file_name().is_some_and(|n| n == "release") {
            cargo.arg("--release");
        }
        assert!(cargo.status().unwrap().success(), "cargo build -p engine-capi failed");
    }
    assert!(lib.exists(), "{} not found", lib.display());
    lib
}

/// A binary PGM of a gray PNG: 8-bit stays 8-bit (maxval 255), 16-bit is
/// written big-endian with maxval 65535.
fn write_pgm(png: &Path, pgm: &Path) {
    let img = image::open(png).unwrap();
    let (w, h) = (img.width(), img.height());
    let mut out = Vec::new();
    match img {
        image::DynamicImage::ImageLuma8(b) => {
            out.extend_from_slice(format!("P5\n{w} {h}\n255\n").as_bytes());
            out.extend_from_slice(b.as_raw());
        }
        image::DynamicImage::ImageLuma16(b) => {
            out.extend_from_slice(format!("P5\n# raw 16-bit counts\n{w} {h}\n65535\n").as_bytes());
            for v in b.as_raw() {
                out.extend_from_slice(&v.to_be_bytes());
            }
        }
        other => panic!("{}: demo frames are gray, got {:?}", png.display(), other.color()),
    }
    std::fs::write(pgm, out).unwrap();
}

struct Setup {
    exe: PathBuf,
    pngs: Vec<PathBuf>,
    pgms: Vec<PathBuf>,
    dir: PathBuf,
}

/// Frames converted and the example compiled, once for both tests.
fn setup() -> &'static Setup {
    static S: OnceLock<Setup> = OnceLock::new();
    S.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("capi-example");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut pngs: Vec<PathBuf> =
            std::fs::read_dir(demo().join("frames")).unwrap().map(|e| e.unwrap().path()).collect();
        pngs.retain(|p| p.extension().is_some_and(|e| e == "png"));
        pngs.sort();
        assert_eq!(pngs.len(), 8, "the demo has 8 frames");
        let pgms: Vec<PathBuf> = pngs
            .iter()
            .map(|p| {
                let pgm = dir.join(p.file_stem().unwrap()).with_extension("pgm");
                write_pgm(p, &pgm);
                pgm
            })
            .collect();
        let exe = dir.join("detect");
        let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
        let out = Command::new(&cc)
            .args(["-std=c99", "-O2", "-g", "-Wall", "-Wextra", "-Werror", "-I"])
            .arg(root().join("engine-capi/include"))
            .arg(root().join("examples/c/detect.c"))
            .arg(staticlib())
            .args(["-lpthread", "-ldl", "-lm", "-o"])
            .arg(&exe)
            .output()
            .unwrap_or_else(|e| panic!("cannot run the C compiler `{cc}`: {e}"));
        assert!(
            out.status.success(),
            "compiling examples/c/detect.c failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        Setup { exe, pngs, pgms, dir }
    })
}

fn model() -> PathBuf {
    demo().join("gaze-detr-demo-m4.safetensors")
}

/// `golden-tests/data/tiny/tiny_m4` (priority head, RPFM, PAQI) converted
/// with its fixture's options, written beside the example.
fn tiny_m4() -> PathBuf {
    let src = root().join("golden-tests/data/tiny/tiny_m4/model.safetensors");
    let opts = converters::ConvertOptions {
        nheads: Some(4),
        input_size: [128, 128],
        priority_grid: [64, 64],
        num_select: 40,
        paqi_radius: 2,
        ..Default::default()
    };
    let out = converters::convert(&std::fs::read(src).unwrap(), converters::InputKind::Safetensors, &opts).unwrap();
    let path = setup().dir.join("tiny_m4.safetensors");
    std::fs::write(&path, out.bytes).unwrap();
    path
}

/// Run the example on the demo model; its stdout.
fn run_example(tool: Option<&[&str]>, threads: &str, frames: &[PathBuf]) -> String {
    run_example_on(&model(), tool, threads, frames)
}

/// Run the example on `weights`; its stdout.
fn run_example_on(weights: &Path, tool: Option<&[&str]>, threads: &str, frames: &[PathBuf]) -> String {
    let s = setup();
    let mut cmd = match tool {
        Some([prog, args @ ..]) => {
            let mut c = Command::new(prog);
            c.args(args).arg(&s.exe);
            c
        }
        _ => Command::new(&s.exe),
    };
    let out = cmd.args(["--threshold", THRESHOLD, "--threads", threads]).arg(weights).args(frames).output().unwrap();
    assert!(
        out.status.success(),
        "detect failed ({}):\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// One frame of the example's output.
#[derive(Debug, Default)]
struct CFrame {
    width: u64,
    height: u64,
    format: String,
    dets: Vec<(f64, u64, [f64; 4])>,
    gate: Option<(u64, [f64; 3])>,
    peaks: Vec<(u64, u64, [f64; 3])>,
    prio: Option<(u64, u64, f64)>,
}

fn parse(stdout: &str) -> Vec<CFrame> {
    let mut frames: Vec<CFrame> = Vec::new();
    let num = |s: &str| s.parse::<f64>().unwrap_or_else(|e| panic!("{s:?}: {e}"));
    let int = |s: &str| s.parse::<u64>().unwrap_or_else(|e| panic!("{s:?}: {e}"));
    for line in stdout.lines() {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.first().copied() {
            Some("frame") => {
                frames.push(CFrame {
                    width: int(w[2]),
                    height: int(w[3]),
                    format: w[4].to_string(),
                    ..CFrame::default()
                });
                assert_eq!(w.len(), 6, "{line}");
            }
            Some("det") => frames.last_mut().unwrap().dets.push((
                num(w[1]),
                int(w[2]),
                [num(w[3]), num(w[4]), num(w[5]), num(w[6])],
            )),
            Some("gate") => frames.last_mut().unwrap().gate = Some((int(w[1]), [num(w[2]), num(w[3]), num(w[4])])),
            Some("peak") => {
                frames.last_mut().unwrap().peaks.push((int(w[1]), int(w[2]), [num(w[3]), num(w[4]), num(w[5])]))
            }
            Some("prio") => frames.last_mut().unwrap().prio = Some((int(w[1]), int(w[2]), num(w[3]))),
            _ => {}
        }
    }
    // The frame line's count is the number of det lines.
    for (f, line) in frames.iter().zip(stdout.lines().filter(|l| l.starts_with("frame "))) {
        assert_eq!(line.split_whitespace().nth(5).map(int), Some(f.dets.len() as u64), "{line}");
    }
    frames
}

/// Equal within what 9 significant digits and an f32 subtraction (the
/// CLI's COCO width x1 - x0) leave.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0) + 1e-4 * f64::from(a.abs() > 1.0)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn c_example_matches_the_cli() {
    let s = setup();
    // The CLI on the PNG frames.
    let out_dir = s.dir.join("cli");
    let json = s.dir.join("cli.json");
    let mut args: Vec<String> = vec!["detect".into(), "--weights".into(), model().display().to_string()];
    args.extend(["--out-dir".into(), out_dir.display().to_string(), "--threshold".into(), THRESHOLD.into()]);
    args.extend(["--json".into(), json.display().to_string()]);
    args.extend(s.pngs.iter().map(|p| p.display().to_string()));
    assert_eq!(engine_std::cli::run(&args), 0, "gaze-detr detect failed");
    let coco: Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let record: Value = serde_json::from_slice(&std::fs::read(out_dir.join("frames.json")).unwrap()).unwrap();
    let coco = coco.as_array().unwrap();
    let record = record["frames"].as_array().unwrap();

    // The C example on the PGM frames, two threads (the pool path; results
    // do not depend on the thread count).
    let c = parse(&run_example(None, "2", &s.pgms));
    assert_eq!(c.len(), s.pngs.len());
    let mut total = 0;
    for ((png, cf), rec) in s.pngs.iter().zip(&c).zip(record) {
        let id = png.file_stem().unwrap().to_str().unwrap();
        assert_eq!(rec["image_id"], id);
        assert_eq!((cf.width, cf.height), (rec["width"].as_u64().unwrap(), rec["height"].as_u64().unwrap()), "{id}");
        assert_eq!(cf.format, rec["format"].as_str().unwrap(), "{id}");
        let cli: Vec<&Value> = coco.iter().filter(|d| d["image_id"] == id).collect();
        assert_eq!(cf.dets.len(), cli.len(), "{id}: detection count");
        assert_eq!(cf.dets.len() as u64, rec["detections"].as_u64().unwrap(), "{id}");
        for (k, ((score, label, [x0, y0, x1, y1]), d)) in cf.dets.iter().zip(&cli).enumerate() {
            let b = d["bbox"].as_array().unwrap();
            let want = [f(&b[0]), f(&b[1]), f(&b[2]), f(&b[3])];
            let got = [*x0, *y0, x1 - x0, y1 - y0];
            assert!(close(*score, f(&d["score"])), "{id} det {k}: score {score} vs {}", d["score"]);
            assert_eq!(*label, d["category_id"].as_u64().unwrap(), "{id} det {k}: label");
            for (g, w) in got.iter().zip(want) {
                assert!(close(*g, w), "{id} det {k}: box {got:?} vs {want:?}");
            }
        }
        total += cf.dets.len();
        let g = &rec["gate"];
        let (acc, [mx, ent, ratio]) = cf.gate.unwrap();
        assert_eq!(acc == 1, g["accepted"].as_bool().unwrap(), "{id}: gate");
        for (a, b) in [(mx, &g["max"]), (ent, &g["entropy"]), (ratio, &g["ratio"])] {
            assert!(close(a, f(b)), "{id}: gate {a} vs {b}");
        }
        let peaks = rec["peaks"].as_array().unwrap();
        assert_eq!(cf.peaks.len(), peaks.len(), "{id}: peaks");
        for ((row, col, [x, y, v]), p) in cf.peaks.iter().zip(peaks) {
            assert_eq!((*row, *col), (p["row"].as_u64().unwrap(), p["col"].as_u64().unwrap()), "{id}: peak");
            assert!(close(*x, f(&p["x"])) && close(*y, f(&p["y"])) && close(*v, f(&p["value"])), "{id}: peak {p}");
        }
        // The priority map: its grid, and its maximum is the best peak's value
        // (PAQI takes its peaks from that map).
        let (gw, gh, pmax) = cf.prio.unwrap();
        assert!(gw > 0 && gh > 0, "{id}: priority grid");
        if let Some((_, _, [_, _, v])) = cf.peaks.first() {
            assert!(close(pmax, *v), "{id}: priority max {pmax} vs best peak {v}");
        }
    }
    assert!(total >= 8, "too few detections ({total}) for the comparison to mean much");
}

#[test]
fn c_example_reports_errors_from_the_library() {
    let s = setup();
    // A PGM is not a weight file: the status name and gd_last_error's text
    // reach C.
    let out = Command::new(&s.exe).arg(&s.pgms[0]).arg(&s.pgms[0]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("gd_model_open") && err.contains("GD_ERR_MODEL: weight file rejected"), "{err}");
    // Zero threads: rejected by gd_workspace_bytes.
    let out = Command::new(&s.exe).args(["--threads", "0"]).arg(model()).arg(&s.pgms[0]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("GD_ERR_INVALID_ARGUMENT: threads = 0"), "{err}");
}

#[test]
fn c_example_is_valgrind_clean() {
    let have = Command::new("valgrind").arg("--version").output().is_ok_and(|o| o.status.success());
    if !have {
        assert!(
            std::env::var_os("GD_REQUIRE_VALGRIND").is_none(),
            "GD_REQUIRE_VALGRIND is set but valgrind is not installed"
        );
        eprintln!("valgrind not installed: skipping the memory check (.ci/capi installs it and runs this test)");
        return;
    }
    let s = setup();
    // Two frames of the tiny M4 (valgrind runs the engine some hundred
    // times slower), with the pool: threads started, used and joined, the
    // workspace in malloc'd memory reused across frames, the model opened
    // and freed.
    let vg: &[&str] =
        &["valgrind", "-q", "--error-exitcode=1", "--leak-check=full", "--errors-for-leak-kinds=definite,indirect"];
    let out = parse(&run_example_on(&tiny_m4(), Some(vg), "2", &s.pgms[..2]));
    assert_eq!(out.len(), 2, "both frames ran under valgrind");
    for f in &out {
        // The frames keep their size (boxes are in frame pixels); the
        // tiny model's results are there (its gate and priority map).
        assert_eq!((f.width, f.height), (640, 512), "{f:?}");
        assert!(f.gate.is_some() && f.prio.is_some(), "{f:?}");
    }
}
