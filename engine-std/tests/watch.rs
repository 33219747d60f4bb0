//! `gaze-detr watch` (issue 19): raw Y16 frames piped on stdin, a folder of
//! annotated sequences with drawings and the evaluation, real-time drops,
//! and its usage errors.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use common::*;
use engine_std::synth_sequences::Sequence;
use serde_json::Value;

/// Raw little-endian bytes of `n` frames of a synthetic sequence.
fn raw_frames(w: usize, h: usize, n: usize) -> Vec<u8> {
    let seq = Sequence::new(5, 1, w, h, n, true);
    (0..n).flat_map(|t| seq.frame(t).pixels.into_iter().flat_map(u16::to_le_bytes)).collect()
}

/// Run `gaze-detr` with `stdin` piped in.
fn with_stdin(args: &[String], stdin: &[u8]) -> Run {
    let mut child = Command::new(env!("CARGO_BIN_EXE_gaze-detr"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut pipe = child.stdin.take().unwrap();
    let bytes = stdin.to_vec();
    let writer = std::thread::spawn(move || {
        // The tool may stop reading early (an error): ignore a broken pipe.
        let _ = pipe.write_all(&bytes);
    });
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Parse a JSONL events file and check each line's schema and the event
/// grammar of every track: one alarm, then updates, then at most one lost.
fn check_events(p: &Path, frames: usize) -> Vec<Value> {
    let text = std::fs::read_to_string(p).unwrap();
    let mut state: HashMap<u64, &str> = HashMap::new();
    let mut out = Vec::new();
    for line in text.lines() {
        let v: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{line}: {e}"));
        let obj = v.as_object().unwrap();
        let mut keys: Vec<&str> = obj.keys().map(String::as_str).collect();
        keys.sort_unstable();
        assert_eq!(keys, ["bbox", "event", "frame", "score", "track"], "{line}");
        assert!((v["frame"].as_u64().unwrap() as usize) < frames, "{line}");
        let b = v["bbox"].as_array().unwrap();
        assert_eq!(b.len(), 4);
        assert!(b.iter().all(|x| x.as_f64().is_some()), "{line}");
        assert!(b[2].as_f64().unwrap() >= 0.0 && b[3].as_f64().unwrap() >= 0.0);
        let sc = v["score"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&sc));
        let id = v["track"].as_u64().unwrap();
        let ev = v["event"].as_str().unwrap();
        let before = state.get(&id).copied();
        match ev {
            "alarm" => assert_eq!(before, None, "second alarm of track {id}"),
            "update" | "lost" => {
                assert!(matches!(before, Some("alarm" | "update")), "{ev} of track {id} after {before:?}")
            }
            other => panic!("unknown event {other}"),
        }
        state.insert(id, if ev == "lost" { "lost" } else { "update" });
        out.push(v);
    }
    // The stream's end reports every remaining track lost.
    assert!(state.values().all(|&s| s == "lost"), "{state:?}");
    out
}

fn args(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

#[test]
fn raw_y16_frames_on_stdin() {
    let dir = tmp("watch_stdin");
    let events = dir.join("events.jsonl");
    let w = weights("tiny_m4");
    let (fw, fh, n) = (160, 128, 6);
    let bytes = raw_frames(fw, fh, n);
    // Threshold 0: every one of the tiny model's 40 detections feeds the
    // tracker, so tracks are confirmed and events written.
    let a = args(&[
        "watch",
        "--weights",
        &s(&w),
        "--raw",
        "160x128",
        "-",
        "--events",
        &s(&events),
        "--threads",
        "2",
        "--threshold",
        "0",
    ]);
    let run = with_stdin(&a, &bytes).ok();
    assert!(run.stdout.contains(&format!("frames: {n} read, {n} processed, 0 dropped, 0 failed")), "{}", run.stdout);
    let ev = check_events(&events, n);
    assert!(ev.iter().any(|v| v["event"] == "alarm"), "no alarm at threshold 0:\n{}", run.stdout);
    // Confirmation needs 3 hits: no alarm before the third frame (index 2).
    assert!(ev.iter().filter(|v| v["event"] == "alarm").all(|v| v["frame"].as_u64().unwrap() >= 2));
    let alarms = ev.iter().filter(|v| v["event"] == "alarm").count();
    assert!(run.stdout.contains(&format!("events: {alarms} alarm(s)")), "{}", run.stdout);

    // The same stream with half a frame more: the full frames run, the
    // partial one is reported and the exit status says "partial" (3).
    let mut more = bytes.clone();
    more.extend(std::iter::repeat_n(0u8, fw * fh));
    let run = with_stdin(&a, &more);
    assert_eq!(run.code, 3, "{}\n{}", run.stdout, run.stderr);
    assert!(run.stderr.contains("ended inside frame 6"), "{}", run.stderr);
    assert!(run.stdout.contains(&format!("frames: {n} read, {n} processed, 0 dropped, 1 failed")), "{}", run.stdout);
}

#[test]
fn realtime_drops_are_accounted_for() {
    let dir = tmp("watch_realtime");
    let raw = dir.join("stream.y16");
    std::fs::write(&raw, raw_frames(160, 128, 12)).unwrap();
    let events = dir.join("events.jsonl");
    let report = dir.join("report.json");
    let a = args(&[
        "watch",
        "--weights",
        &s(&weights("tiny_m4")),
        "--raw",
        "160x128",
        &s(&raw),
        "--events",
        &s(&events),
        "--fps",
        "500",
        "--realtime",
        "--threads",
        "1",
        "--report",
        &s(&report),
    ]);
    gaze_detr(&a).ok();
    let r = read_json(&report);
    let (read, done, dropped) = (
        r["frames_read"].as_u64().unwrap(),
        r["frames_processed"].as_u64().unwrap(),
        r["frames_dropped"].as_u64().unwrap(),
    );
    // Every frame is read; each is processed or dropped (which depends on
    // the machine's speed, so only the accounting is checked).
    assert_eq!(read, 12);
    assert_eq!(done + dropped, read, "{r}");
    assert!(done >= 1);
    assert!(r["latency_ms"]["max"].as_f64().unwrap() >= r["latency_ms"]["p50"].as_f64().unwrap());
    check_events(&events, 12);
}

#[test]
fn folder_of_sequences_with_annotations_and_drawings() {
    let dir = tmp("watch_folder");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    // Two sequences of 4 frames, as the gen_sequences example writes them;
    // the second without targets. Files sort naturally: s0_f2 < s0_f10.
    let (w, h) = (160usize, 128usize);
    let mut images = Vec::new();
    let mut anns = Vec::new();
    for sq in 0..2u64 {
        let seq = Sequence::new(11, sq, w, h, 4, sq == 0);
        for t in 0..4 {
            let f = seq.frame(t);
            let name = format!("s{sq}_f{t}.png");
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w as u32, h as u32, f.pixels)
                .unwrap()
                .save(frames.join(&name))
                .unwrap();
            let id = images.len() + 1;
            images.push(serde_json::json!({"id": id, "file_name": name, "seq": sq, "frame": t}));
            for b in &f.truth {
                let [x0, y0, x1, y1] = b.bbox;
                anns.push(serde_json::json!({"id": anns.len() + 1, "image_id": id, "bbox": [x0, y0, x1 - x0, y1 - y0], "track_id": b.target}));
            }
        }
    }
    assert!(!anns.is_empty(), "sequence 0 should have a target in view");
    let gt = dir.join("gt.json");
    std::fs::write(&gt, serde_json::json!({"images": images, "annotations": anns}).to_string()).unwrap();
    let (events, report, draw) = (dir.join("events.jsonl"), dir.join("report.json"), dir.join("draw"));
    let a = args(&[
        "watch",
        "--weights",
        &s(&weights("tiny_m4")),
        &s(&frames),
        "--events",
        &s(&events),
        "--annotations",
        &s(&gt),
        "--report",
        &s(&report),
        "--draw",
        &s(&draw),
        "--threshold",
        "0",
    ]);
    let run = gaze_detr(&a).ok();
    assert!(run.stdout.contains("evaluation over 8 annotated frame(s) (4 target-free)"), "{}", run.stdout);
    let r = read_json(&report);
    let e = &r["evaluation"];
    assert_eq!(e["frames"], 8);
    // Per-frame at threshold 0: all 40 detections of every frame are alarms.
    let pf = &e["per_frame"];
    assert_eq!(pf["tp"].as_u64().unwrap() + pf["fp"].as_u64().unwrap(), 8 * 40, "{e}");
    let ev = check_events(&events, 8);
    // The tracker restarts at the second sequence: no track spans both.
    let mut span: HashMap<u64, (u64, u64)> = HashMap::new();
    for v in &ev {
        let f = v["frame"].as_u64().unwrap();
        let e = span.entry(v["track"].as_u64().unwrap()).or_insert((f, f));
        e.1 = e.1.max(f);
    }
    assert!(span.values().all(|&(a, b)| (a < 4) == (b < 4)), "{span:?}");
    for t in 0..4 {
        for sq in 0..2 {
            assert!(draw.join(format!("s{sq}_f{t}.track.png")).is_file());
        }
    }
}

#[test]
fn usage_errors() {
    let dir = tmp("watch_usage");
    let ev = s(&dir.join("e.jsonl"));
    let w = s(&weights("tiny_m4"));
    gaze_detr(&args(&["watch", "--weights", &w, "-", "--events", &ev])).fails(2, "needs --raw");
    gaze_detr(&args(&["watch", "--weights", &w, "-", "--raw", "16x", "--events", &ev])).fails(2, "WIDTHxHEIGHT");
    gaze_detr(&args(&["watch", "--weights", &w, "-", "--raw", "16x16", "--events", &ev, "--realtime"]))
        .fails(2, "--realtime needs --fps");
    gaze_detr(&args(&["watch", "--weights", &w, "-", "--raw", "16x16"])).fails(2, "needs --events");
    gaze_detr(&args(&["watch", "--weights", &w, "--events", &ev])).fails(2, "needs a SOURCE");
    gaze_detr(&args(&["watch", "--weights", &w, &s(&dir.join("nothing-*.png")), "--events", &ev]))
        .fails(1, "no file matches");
}

/// `watch` on the raw stream of `raw_frames(160, 128, 8)` with tiny_m4 at
/// threshold 0 and `extra` arguments: (events file text, stdout).
fn watch_raw(dir: &Path, name: &str, extra: &[&str]) -> (String, String) {
    let events = dir.join(format!("{name}.jsonl"));
    let w = weights("tiny_m4");
    let mut a = args(&["watch", "--weights", &s(&w), "--raw", "160x128", "-", "--events", &s(&events)]);
    a.extend(args(&["--threads", "1", "--threshold", "0"]));
    a.extend(args(extra));
    let run = with_stdin(&a, &raw_frames(160, 128, 8)).ok();
    check_events(&events, 8);
    (std::fs::read_to_string(&events).unwrap(), run.stdout)
}

/// (frame, event, track) exactly and bbox / score within `tol`.
fn same_events(a: &str, b: &str, tol: f64) -> bool {
    let parse = |t: &str| t.lines().map(|l| serde_json::from_str::<Value>(l).unwrap()).collect::<Vec<_>>();
    let (a, b) = (parse(a), parse(b));
    let num = |v: &Value| -> Vec<f64> {
        v["bbox"].as_array().unwrap().iter().chain([&v["score"]]).map(|x| x.as_f64().unwrap()).collect()
    };
    a.len() == b.len()
        && a.iter().zip(&b).all(|(x, y)| {
            (&x["frame"], &x["event"], &x["track"]) == (&y["frame"], &y["event"], &y["track"])
                && num(x).iter().zip(num(y)).all(|(p, q)| (p - q).abs() <= tol)
        })
}

#[test]
fn temporal_priority_is_off_by_default_and_changes_the_stream_when_on() {
    let dir = tmp("watch_temporal");
    let (default, out) = watch_raw(&dir, "default", &[]);
    assert!(!out.contains("temporal priority"), "{out}");
    // The events of `watch` before temporal priority existed (commit
    // 00f0352, the same stream and options): the default path is
    // unchanged. Compared within 1e-4 px rather than byte for byte, as
    // another CPU's kernels may round the last bits differently (on the
    // x86-64 host that wrote it, the file is byte-identical).
    let before = include_str!("data/watch_tiny_m4_events_before_temporal.jsonl");
    assert!(same_events(&default, before, 1e-4), "default events differ from before:\n{default}");
    let (off, _) = watch_raw(&dir, "off", &["--temporal-priority", "off"]);
    assert_eq!(off, default, "--temporal-priority off is the default, byte for byte");
    // Blend with alpha 0 runs the temporal branch and changes nothing.
    let (zero, out) = watch_raw(&dir, "zero", &["--temporal-priority", "blend", "--blend-alpha", "0"]);
    assert!(out.contains("0 track anchor(s) injected in 0 frame(s), 7 frame(s) blended"), "{out}");
    assert_eq!(zero, default, "alpha 0");
    // Anchors from the confirmed tracks: injected from the frame after the
    // first alarm on, and the stream differs.
    let (anchors, out) = watch_raw(&dir, "anchors", &["--temporal-priority", "anchors"]);
    let line = out.lines().find(|l| l.starts_with("temporal priority anchors")).unwrap_or_else(|| panic!("{out}"));
    assert!(!line.contains(" 0 track anchor(s)"), "{line}");
    assert_ne!(anchors, default, "anchors changed nothing");
    let (both, out) = watch_raw(&dir, "both", &["--temporal-priority", "both", "--blend-alpha", "0.5"]);
    assert!(out.contains("7 frame(s) blended"), "{out}");
    assert!(!both.is_empty());
}

#[test]
fn temporal_priority_usage_errors() {
    let dir = tmp("watch_temporal_usage");
    let ev = s(&dir.join("e.jsonl"));
    let w = s(&weights("tiny_m4"));
    let base = ["watch", "--weights", &w, "-", "--raw", "16x16", "--events", &ev];
    let with = |extra: &[&str]| args(&[&base[..], extra].concat());
    gaze_detr(&with(&["--temporal-priority", "sometimes"])).fails(2, "--temporal-priority: `sometimes`");
    gaze_detr(&with(&["--temporal-priority", "blend", "--blend-alpha", "1.5"])).fails(2, "--blend-alpha: `1.5`");
    gaze_detr(&with(&["--temporal-priority", "blend", "--blend-alpha", "x"])).fails(2, "not a number in [0, 1]");
    // An alpha no mode reads is a usage error, not silently ignored.
    gaze_detr(&with(&["--blend-alpha", "0.3"])).fails(2, "--blend-alpha needs --temporal-priority blend or both");
    gaze_detr(&with(&["--temporal-priority", "anchors", "--blend-alpha", "0.3"])).fails(2, "needs --temporal-priority");
}
