//! What a new user and a careless or hostile input hit (issue 23), run
//! through the real binary: a closed stdout, the wrong file as --weights
//! (told from its first bytes, never read whole), container faults named by
//! tensor, unwritable outputs found before inference, bounded drawings of
//! huge frames; and the thread flags (`--threads` within a frame,
//! `--parallel-frames` across frames) giving the same bits.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::*;

/// Run `gaze-detr` with stdout a pipe whose reader is already closed (as
/// after `| head -1` or `| true`); returns (exit code, stderr).
fn run_into_closed_pipe(args: &[String]) -> (i32, String) {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_gaze-detr"))
        .args(args)
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_closed_stdout_ends_output_quietly() {
    let w = s(&weights("tiny_m4"));
    let (code, err) = run_into_closed_pipe(&["info".into(), w.clone()]);
    assert_eq!((code, err.as_str()), (0, ""), "info into a closed pipe");
    let (code, err) = run_into_closed_pipe(&["--help".into()]);
    assert_eq!((code, err.as_str()), (0, ""), "--help into a closed pipe");
    // detect still writes its files and exits 0.
    let out = tmp("closed_pipe_detect");
    let (code, err) = run_into_closed_pipe(&[
        "detect".into(),
        "--weights".into(),
        w,
        s(&frame(THERMAL8)),
        "--out-dir".into(),
        s(&out),
    ]);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(code, 0, "{err}");
    assert!(read_json(&out.join("detections.json")).is_array());
    assert!(read_json(&out.join("frames.json"))["frames"].is_array());
}

fn info_fails(weights: &Path, extra: &[&str], needles: &[&str]) {
    let mut a = vec!["info".to_string(), s(weights)];
    a.extend(extra.iter().map(|x| x.to_string()));
    let r = gaze_detr(&a).fails(1, needles[0]);
    for n in needles {
        assert!(r.stderr.contains(n), "expected `{n}` in:\n{}", r.stderr);
    }
}

#[test]
fn the_wrong_file_as_weights_is_named_with_the_fix() {
    let d = tmp("sniff");
    let tiny = root().join("golden-tests/data/tiny/tiny_m4");
    let pth = tiny.join("model.pth");
    info_fails(&pth, &[], &["PyTorch checkpoint (zip", &format!("gaze-detr-convert convert {}", pth.display())]);
    let legacy = root().join("converters/tests/data/pth/legacy.pth");
    info_fails(
        &legacy,
        &[],
        &["legacy (non-zip) format", "_use_new_zipfile_serialization=False", "gaze-detr-convert convert"],
    );
    info_fails(
        &tiny.join("model.safetensors"),
        &[],
        &["safetensors state dict that was not converted", "gaze-detr-convert convert"],
    );
    info_fails(&frame(THERMAL8), &[], &["it is a PNG image"]);
    let jpg = d.join("frame.jpg");
    image::open(frame(THERMAL8)).unwrap().save_with_format(&jpg, image::ImageFormat::Jpeg).unwrap();
    info_fails(&jpg, &[], &["it is a JPEG image"]);
    std::fs::write(d.join("text.txt"), b"hello, these are not weights").unwrap();
    info_fails(&d.join("text.txt"), &[], &["not a safetensors file (it opens with bytes 68 65 6c 6c"]);
    // detect says the same, before looking at any frame.
    gaze_detr(&["detect", "--weights", &s(&pth), &s(&frame(THERMAL8)), "--out-dir", &s(&d.join("out"))])
        .fails(1, "gaze-detr-convert convert");
}

#[test]
fn weights_are_never_read_beyond_what_their_first_bytes_allow() {
    let d = tmp("bounded_read");
    // A device is refused unless asked for; asked for, /dev/zero is not
    // read until memory runs out (its first bytes are no safetensors file).
    info_fails(Path::new("/dev/zero"), &[], &["not a regular file", "--allow-special-weights"]);
    info_fails(Path::new("/dev/zero"), &["--allow-special-weights"], &["not a safetensors file"]);
    // Sparse 64 GiB files: a zip and a safetensors header beyond the cap are
    // rejected from their first bytes (reading them whole would exhaust memory).
    for (name, head) in [
        ("big.pth", b"PK\x03\x04".to_vec()),
        ("big.safetensors", [u64::MAX.to_le_bytes().to_vec(), b"{".to_vec()].concat()),
    ] {
        let p = d.join(name);
        let f = std::fs::File::create(&p).unwrap();
        std::io::Write::write_all(&mut &f, &head).unwrap();
        f.set_len(64 << 30).unwrap();
        let needle = if name.ends_with("pth") { "PyTorch checkpoint" } else { "beyond the limit" };
        info_fails(&p, &[], &[needle]);
        std::fs::remove_file(&p).unwrap();
    }
    // A header declaring more data than the file holds: named, not read on.
    let good = std::fs::read(weights("tiny_m0")).unwrap();
    std::fs::write(d.join("cut.safetensors"), &good[..good.len() - 4]).unwrap();
    info_fails(&d.join("cut.safetensors"), &[], &["ends at byte", "truncated file?"]);
}

/// A converted file with its header rewritten by `edit` (the JSON text).
fn with_header(
    good: &[u8],
    edit: impl Fn(&mut serde_json::Map<String, serde_json::Value>) -> Option<String>,
) -> Vec<u8> {
    let n = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let mut h: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&good[8..8 + n]).unwrap();
    let text = edit(&mut h).unwrap_or_else(|| serde_json::to_string(&h).unwrap());
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&good[8 + n..]);
    out
}

/// (name, start, end) of every tensor, by data offset.
fn layout(h: &serde_json::Map<String, serde_json::Value>) -> Vec<(String, u64, u64)> {
    let mut v: Vec<(String, u64, u64)> = h
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .map(|(k, t)| (k.clone(), t["data_offsets"][0].as_u64().unwrap(), t["data_offsets"][1].as_u64().unwrap()))
        .collect();
    v.sort_by_key(|t| t.1);
    v
}

#[test]
fn container_faults_name_the_tensor_and_the_fault() {
    let d = tmp("container");
    let good = std::fs::read(weights("tiny_m0")).unwrap();
    let set = |h: &mut serde_json::Map<String, serde_json::Value>, name: &str, a: u64, b: u64| {
        h[name]["data_offsets"] = serde_json::json!([a, b]);
    };
    let l = {
        let n = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        layout(&serde_json::from_slice(&good[8..8 + n]).unwrap())
    };
    let (t1, t2) = (&l[1], &l[2]);
    let cases: Vec<(&str, Vec<u8>, String)> = vec![
        (
            "overlap",
            // t2 starts 4 bytes early (and keeps its length): it overlaps t1,
            // and leaves 4 bytes before t3 uncovered.
            with_header(&good, |h| {
                set(h, &t2.0, t2.1 - 4, t2.2 - 4);
                None
            }),
            format!("tensor `{}`'s data overlaps tensor `{}`'s", t2.0, t1.0),
        ),
        (
            "hole",
            with_header(&good, |h| {
                set(h, &t1.0, t1.1, t1.2 - 4);
                h[&t1.0]["shape"] = serde_json::json!([(t1.2 - 4 - t1.1) / 4]);
                None
            }),
            format!("4 bytes at data offset {}, before tensor `{}`", t1.2 - 4, t2.0),
        ),
        (
            "duplicate",
            with_header(&good, |h| {
                let text = serde_json::to_string(h).unwrap();
                let entry = serde_json::to_string(&h[&t1.0]).unwrap();
                Some(format!("{},\"{}\":{}}}", &text[..text.len() - 1], t1.0, entry))
            }),
            format!("tensor `{}` is listed twice in the header", t1.0),
        ),
    ];
    for (what, bytes, needle) in cases {
        let p = d.join(format!("{}.safetensors", what.replace(' ', "_")));
        std::fs::write(&p, &bytes).unwrap();
        let r = gaze_detr(&["info", &s(&p)]).fails(1, &needle);
        assert!(!r.stderr.contains("malformed header"), "{what}: {}", r.stderr);
    }
    // A tensor moved past the end of the data.
    let moved = with_header(&good, |h| {
        let last = layout(h).last().cloned().unwrap();
        set(h, &last.0, last.1, last.2 + 4);
        h[&last.0]["shape"] = serde_json::json!([(last.2 + 4 - last.1) / 4]);
        None
    });
    std::fs::write(d.join("past.safetensors"), &moved).unwrap();
    let last = l.last().unwrap();
    gaze_detr(&["info", &s(&d.join("past.safetensors"))])
        .fails(1, &format!("tensor `{}`'s data ends at byte {}", last.0, last.2 + 4));
}

#[test]
fn unwritable_outputs_fail_before_any_frame_runs() {
    let d = tmp("unwritable");
    let blocker = d.join("a_file");
    std::fs::write(&blocker, b"x").unwrap();
    let w = s(&weights("tiny_m4"));
    let frames: Vec<String> = [THERMAL8, THERMAL16, THERMAL8].iter().map(|f| s(&frame(f))).collect();
    let detect = |extra: &[String]| {
        let mut a = vec!["detect".to_string(), "--weights".into(), w.clone(), "--draw".into()];
        a.extend(frames.iter().cloned());
        a.extend(extra.iter().cloned());
        gaze_detr(&a)
    };
    // An output folder that cannot be made, a --json that cannot be written.
    let r = detect(&["--out-dir".into(), s(&blocker.join("out"))]).fails(1, "cannot create output folder");
    assert!(!r.stderr.contains("warning") && !r.stdout.contains("frame(s) done"), "{}\n{}", r.stderr, r.stdout);
    let r = detect(&["--out-dir".into(), s(&d.join("out")), "--json".into(), s(&blocker.join("dets.json"))])
        .fails(1, "cannot");
    assert!(!r.stderr.contains("warning") && !d.join("out/frames.json").exists(), "{}", r.stderr);
    // No frame ran: --draw would have written its pictures.
    let pictures: Vec<_> = std::fs::read_dir(d.join("out")).unwrap().collect();
    assert!(pictures.is_empty(), "{pictures:?}");
    // A write that fails only at the end (a full disk: /dev/full opens, every
    // write fails): the summary is printed anyway, then the error.
    if Path::new("/dev/full").exists() {
        let r = detect(&["--out-dir".into(), s(&d.join("out_full")), "--json".into(), "/dev/full".into()])
            .fails(1, "cannot write /dev/full");
        assert!(r.stdout.contains("3 frame(s) done, 0 skipped"), "{}", r.stdout);
        assert!(d.join("out_full/frames.json").exists());
    }
    // A read-only folder (only where this user cannot write into it: root can).
    let ro = d.join("readonly");
    std::fs::create_dir_all(&ro).unwrap();
    set_mode(&ro, 0o555);
    if std::fs::write(ro.join("probe"), b"").is_err() {
        let r = detect(&["--out-dir".into(), s(&ro)]).fails(1, "cannot write into output folder");
        assert!(!r.stderr.contains("warning"), "{}", r.stderr);
    }
    set_mode(&ro, 0o755);
    // eval's --report, --pr-csv and --pr-png are checked before the model runs.
    let gt = d.join("gt.json");
    std::fs::write(&gt, r#"{"images": [{"id": 1, "file_name": "x.png"}], "annotations": []}"#).unwrap();
    std::fs::copy(frame(THERMAL8), d.join("x.png")).unwrap();
    for flag in ["--report", "--pr-csv", "--pr-png"] {
        let r = gaze_detr(&[
            "eval",
            "--annotations",
            &s(&gt),
            "--weights",
            &w,
            "--images",
            &s(&d),
            flag,
            &s(&blocker.join("f")),
        ])
        .fails(1, "cannot");
        assert!(!r.stdout.contains("mAP50"), "{flag}: {}", r.stdout);
    }
}

#[cfg(unix)]
fn set_mode(p: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[cfg(not(unix))]
fn set_mode(_: &Path, _: u32) {}

/// Peak resident memory of a child, sampled from /proc until it exits
/// (Linux; `VmHWM` is the high-water mark, so a late sample sees the peak).
#[cfg(target_os = "linux")]
fn peak_rss_mib(mut cmd: Command) -> (std::process::ExitStatus, u64, String) {
    let mut child = cmd.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let status_path = PathBuf::from(format!("/proc/{}/status", child.id()));
    let mut peak = 0u64;
    let status = loop {
        if let Ok(text) = std::fs::read_to_string(&status_path) {
            if let Some(kb) = text
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            {
                peak = peak.max(kb / 1024);
            }
        }
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    (status, peak, err)
}

#[cfg(target_os = "linux")]
#[test]
fn drawing_a_huge_frame_is_bounded() {
    let d = tmp("huge_frame");
    let side = 16384u32;
    let png = d.join("zeros.png");
    image::GrayImage::new(side, side).save(&png).unwrap();
    let out = d.join("out");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gaze-detr"));
    cmd.args([
        "detect",
        "--weights",
        &s(&weights("tiny_m4")),
        &s(&png),
        "--draw",
        "--priority-map",
        "--threads",
        "1",
        "--out-dir",
        &s(&out),
    ]);
    let (status, peak, err) = peak_rss_mib(cmd);
    assert!(status.success(), "{err}");
    // The frame itself is 256 MiB of gray8; full-size drawings were 2.8 GB.
    // Bounded ones are 4096x4096 canvases (48 MiB each, and a 64 MiB f32
    // priority map), so the whole run stays well under 1 GiB.
    eprintln!("peak RSS of detect --draw --priority-map on a {side}x{side} frame: {peak} MiB");
    assert!(peak < 1024, "peak RSS {peak} MiB");
    for pic in ["zeros.det.png", "zeros.prio.png"] {
        assert_eq!(image::image_dimensions(out.join(pic)).unwrap(), (4096, 4096), "{pic}");
    }
    assert_eq!(read_json(&out.join("frames.json"))["frames"][0]["draw_scale"], 4);
}

#[test]
fn thread_flags_give_the_same_results() {
    let dir = tmp("thread_flags_in");
    for (i, n) in [1, 2, 3, 4, 5].iter().enumerate() {
        let src = if i % 2 == 0 { THERMAL8 } else { THERMAL16 };
        std::fs::copy(frame(src), dir.join(format!("f{n}.png"))).unwrap();
    }
    let w = s(&weights("tiny_m4"));
    let mut outs = Vec::new();
    for (t, p) in [("1", "1"), ("2", "1"), ("3", "2"), ("1", "3")] {
        let out = tmp(&format!("thread_flags_{t}_{p}"));
        let r = gaze_detr(&[
            "detect",
            "--weights",
            &w,
            &s(&dir),
            "--threads",
            t,
            "--parallel-frames",
            p,
            "--out-dir",
            &s(&out),
        ])
        .ok();
        assert!(r.stdout.contains(&format!("{t} thread(s) per frame, {p} frame(s) at once")), "{}", r.stdout);
        let rec = read_json(&out.join("frames.json"));
        assert_eq!((rec["threads"].to_string(), rec["parallel_frames"].to_string()), (t.to_string(), p.to_string()));
        outs.push(std::fs::read_to_string(out.join("detections.json")).unwrap());
    }
    assert!(outs.iter().all(|o| *o == outs[0]), "every thread setting gives the same bits");
    // The default is one thread per core, within the frame.
    let out = tmp("thread_flags_default");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let r = gaze_detr(&["detect", "--weights", &w, &s(&dir), "--out-dir", &s(&out)]).ok();
    assert!(r.stdout.contains(&format!("{cores} thread(s) per frame, 1 frame(s) at once")), "{}", r.stdout);
    assert_eq!(std::fs::read_to_string(out.join("detections.json")).unwrap(), outs[0]);
    gaze_detr(&["detect", "--weights", &w, &s(&dir), "--parallel-frames", "x"]).fails(2, "--parallel-frames");
    gaze_detr(&["bench", "--weights", &w, "--parallel-frames", "2"]).fails(2, "unknown option --parallel-frames");
}

#[test]
fn one_dispatch_table_unknown_commands_get_the_usage() {
    let r = gaze_detr(&["frobnicate"]).fails(2, "unknown command `frobnicate`");
    assert!(r.stderr.contains("usage:") && r.stderr.contains("gaze-detr detect"), "{}", r.stderr);
    // A command never falls through to `info`.
    gaze_detr(&["inf", &s(&weights("tiny_m4"))]).fails(2, "unknown command `inf`");
    for cmd in ["detect", "eval", "dump", "info", "bench"] {
        let r = gaze_detr(&[cmd, "--help"]).ok();
        assert!(r.stdout.contains(&format!("gaze-detr {cmd}")), "{cmd}: {}", r.stdout);
    }
}
