//! `gaze-detr watch`: the warning mode (issue 19). A stream of frames goes
//! through the engine and the tracker ([`engine_core::tracker`]); alarms
//! are raised when a track is confirmed, not on every noisy frame.
//!
//! A reader thread decodes the source ([`crate::frame_source`]) ahead of
//! the engine. Without `--realtime` every frame is processed (the reader
//! waits for the engine). With `--realtime --fps F` the reader delivers
//! frame `i` no earlier than `i / F` seconds after the start, like a camera,
//! into a one-frame slot: a frame the engine has not taken when the next
//! arrives is dropped, so the latency stays bounded by about one frame
//! interval plus one inference. The tracker is told how many frames passed
//! (`dt`), so its predictions span the dropped frames.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufWriter, IsTerminal, Write};
use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use engine_core::tracker::{Event, EventKind, DEFAULT_CAPACITY};
use engine_core::{infer_with, InferOptions, Model, Observation, TemporalPriority, Tracker, TrackerConfig, Workspace};
use serde_json::{json, Value};

use crate::alarm_eval::{evaluate, AlarmReport, FrameRecord, SequenceTruth, TruthFrame};
use crate::draw::{text_scale, Canvas, BLACK, LABEL_COLOURS, WHITE};
use crate::error::{Error, Result, EXIT_PARTIAL};
use crate::frame_source::{FrameSource, SourceFrame};
use crate::frames::Window;
use crate::json::{f32_value, f64_value, write_pretty};
use crate::model_file::WeightFile;
use crate::progress::Progress;
use crate::threads::{host_options, Pool};

/// Centres kept per track for the drawn trails.
const TRAIL: usize = 32;

/// `--temporal-priority`: what of the frames before feeds this frame's
/// PAQI (issue 19; [`engine_core::TemporalPriority`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TemporalMode {
    /// The spec's PAQI (the default).
    #[default]
    Off,
    /// Confirmed tracks' predicted centres as extra anchors.
    Anchors,
    /// The previous frame's priority map blended in.
    Blend,
    /// Both.
    Both,
}

impl TemporalMode {
    /// Parse `anchors`, `blend`, `both` or `off`.
    pub fn parse(v: &str) -> Option<Self> {
        match v {
            "off" => Some(Self::Off),
            "anchors" => Some(Self::Anchors),
            "blend" => Some(Self::Blend),
            "both" => Some(Self::Both),
            _ => None,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Self::Off => "off",
            Self::Anchors => "anchors",
            Self::Blend => "blend",
            Self::Both => "both",
        }
    }
    fn anchors(self) -> bool {
        matches!(self, Self::Anchors | Self::Both)
    }
    fn blend(self) -> bool {
        matches!(self, Self::Blend | Self::Both)
    }
    /// Whether the mode blends the previous map (reads `--blend-alpha`).
    pub(crate) fn blends(self) -> bool {
        self.blend()
    }
}

/// Default `--blend-alpha`: the previous map weighs as much as this one.
pub const DEFAULT_BLEND_ALPHA: f32 = 0.5;

/// The priority-grid cells of `tracker`'s confirmed tracks' centres
/// predicted `dt` frames ahead, best score first (ties: older id first),
/// into `cells` (cleared first; tracks predicted outside the frame give
/// none).
fn track_cells(
    model: &Model,
    tracker: &Tracker<DEFAULT_CAPACITY>,
    dt: f32,
    width: f32,
    height: f32,
    order: &mut Vec<(f32, u32, [u32; 2])>,
    cells: &mut Vec<[u32; 2]>,
) {
    order.clear();
    for t in tracker.tracks().iter().filter(|t| t.confirmed()) {
        let [x, y] = t.predicted_centre(dt);
        if let Some(c) = model.priority_cell(x, y, width, height) {
            order.push((t.score(), t.id(), c));
        }
    }
    order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    cells.clear();
    cells.extend(order.iter().map(|o| o.2));
}

/// What `watch` was asked to do.
#[derive(Clone, Debug)]
pub struct WatchArgs {
    pub weights: crate::model_file::Weights,
    /// Folder, glob, image file, raw file or `-`.
    pub source: String,
    /// `--raw WIDTHxHEIGHT`.
    pub raw: Option<(usize, usize)>,
    pub events: PathBuf,
    pub fps: Option<f64>,
    pub realtime: bool,
    pub draw: Option<PathBuf>,
    /// Threads within a frame.
    pub threads: usize,
    /// Detection score threshold (the tracker's `min_score` and
    /// `birth_score`).
    pub threshold: f32,
    pub window: Option<Window>,
    /// Sequence annotations: evaluate and reset the tracker per sequence.
    pub annotations: Option<PathBuf>,
    /// Write the summary (and the evaluation) as JSON here.
    pub report: Option<PathBuf>,
    pub tracker: TrackerConfig,
    /// `--temporal-priority` (off by default).
    pub temporal: TemporalMode,
    /// `--blend-alpha`: alpha of the priority-map blend.
    pub blend_alpha: f32,
}

/// Outcome of a run.
#[derive(Debug)]
pub struct WatchSummary {
    pub frames_read: usize,
    pub frames_processed: usize,
    pub frames_dropped: usize,
    pub frames_failed: usize,
    pub alarms: usize,
    pub lost: usize,
    pub updates: usize,
    /// Arrival-to-events latency per processed frame, seconds.
    pub latency_s: Vec<f64>,
    pub infer_s: Vec<f64>,
    pub wall_s: f64,
    pub report: Option<AlarmReport>,
    /// The tracker's counters (tracks born, births refused for lack of a
    /// slot, detections rejected as unusable).
    pub tracker: engine_core::tracker::TrackerStats,
    /// Temporal priority: frames that injected at least one track anchor,
    /// anchors injected in all, frames whose peaks used a blended map.
    pub temporal_frames: usize,
    pub temporal_anchors: usize,
    pub blended_frames: usize,
}

impl WatchSummary {
    /// 0, or [`EXIT_PARTIAL`] when some frames could not be read or run.
    pub fn exit_code(&self) -> u8 {
        if self.frames_failed == 0 {
            0
        } else {
            EXIT_PARTIAL
        }
    }
}

/// Frames handed from the reader to the engine.
struct Slot {
    frame: Option<(SourceFrame, Instant)>,
    done: bool,
    dropped: usize,
    read: usize,
    failed: Vec<String>,
}

/// Without `--realtime`: at most this many decoded frames wait.
const QUEUE: usize = 2;

struct Feed {
    slot: Mutex<SlotQueue>,
    cv: Condvar,
}

struct SlotQueue {
    q: VecDeque<(SourceFrame, Instant)>,
    s: Slot,
}

impl Feed {
    fn lock(&self) -> std::sync::MutexGuard<'_, SlotQueue> {
        self.slot.lock().unwrap_or_else(|p| p.into_inner())
    }
}

fn reader(mut src: FrameSource, feed: &Feed, pace: Option<f64>, realtime: bool) {
    let start = Instant::now();
    loop {
        let item = src.next_frame();
        let Some(item) = item else { break };
        let frame = match item {
            Ok(f) => f,
            Err(e) => {
                let mut g = feed.lock();
                g.s.failed.push(e.message);
                drop(g);
                feed.cv.notify_all();
                continue;
            }
        };
        if let Some(fps) = pace {
            let due = start + Duration::from_secs_f64(frame.index as f64 / fps);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        let arrival = Instant::now();
        let mut g = feed.lock();
        g.s.read += 1;
        if realtime {
            if g.s.frame.replace((frame, arrival)).is_some() {
                g.s.dropped += 1;
            }
        } else {
            while g.q.len() >= QUEUE && !g.s.done {
                g = feed.cv.wait(g).unwrap_or_else(|p| p.into_inner());
            }
            if g.s.done {
                return;
            }
            g.q.push_back((frame, arrival));
        }
        drop(g);
        feed.cv.notify_all();
    }
    feed.lock().s.done = true;
    feed.cv.notify_all();
}

/// Ends the reader when the engine stops early (an error): it would wait
/// for room in the queue forever.
struct StopReader(Arc<Feed>);

impl Drop for StopReader {
    fn drop(&mut self) {
        self.0.lock().s.done = true;
        self.0.cv.notify_all();
    }
}

/// The next frame for the engine, None at the end of the stream.
fn take(feed: &Feed) -> Option<(SourceFrame, Instant)> {
    let mut g = feed.lock();
    loop {
        if let Some(f) = g.s.frame.take().or_else(|| g.q.pop_front()) {
            drop(g);
            feed.cv.notify_all();
            return Some(f);
        }
        if g.s.done {
            return None;
        }
        g = feed.cv.wait(g).unwrap_or_else(|p| p.into_inner());
    }
}

/// One JSONL event line, keys in the documented order: `{"frame": i,
/// "event": "alarm" | "update" | "lost", "track": id, "bbox": [x, y, w, h],
/// "score": s}` (floats as their shortest f32 decimals, null if not finite).
pub fn event_line(frame: usize, e: &Event) -> String {
    let kind = match e.kind {
        EventKind::Alarm => "alarm",
        EventKind::Update => "update",
        EventKind::Lost => "lost",
    };
    let [x0, y0, x1, y1] = e.bbox;
    let n = |v: f32| f32_value(v).to_string();
    format!(
        "{{\"frame\":{frame},\"event\":\"{kind}\",\"track\":{},\"bbox\":[{},{},{},{}],\"score\":{}}}",
        e.track,
        n(x0),
        n(y0),
        n(x1 - x0),
        n(y1 - y0),
        n(e.score)
    )
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i.min(sorted.len() - 1)).copied().unwrap_or(0.0)
}

/// Run `watch`.
pub fn watch(args: &WatchArgs) -> Result<WatchSummary> {
    if args.realtime && args.fps.is_none() {
        return Err(Error::usage("--realtime needs --fps F (the stream's frame rate)"));
    }
    let mut tracker: Tracker<DEFAULT_CAPACITY> =
        Tracker::new(args.tracker).map_err(|e| Error::usage(format!("tracker settings: {e}")))?;
    let truth = match &args.annotations {
        Some(a) => {
            if args.raw.is_some() {
                return Err(Error::usage("--annotations needs image files (a folder or glob), not a raw stream"));
            }
            Some(SequenceTruth::load(a)?)
        }
        None => None,
    };
    let src = FrameSource::open(&args.source, args.raw)?;
    let total = src.len_hint(&args.source);
    let mut wf = WeightFile::open(&args.weights)?;
    let lm = wf.load()?;
    let model = &lm.model;
    let events_file = std::fs::File::create(&args.events)
        .map_err(|e| Error::failed(format!("cannot create {}: {e}", args.events.display())))?;
    let mut events = BufWriter::new(events_file);
    if let Some(d) = &args.draw {
        std::fs::create_dir_all(d).map_err(|e| Error::failed(format!("cannot create {}: {e}", d.display())))?;
    }
    let pool = Pool::new(args.threads.max(1));
    let mut ws = Workspace::with_threads(model, pool.threads());
    let iopts = InferOptions { score_threshold: args.threshold, ..host_options(Some(&pool)) };

    let feed = Arc::new(Feed {
        slot: Mutex::new(SlotQueue {
            q: VecDeque::new(),
            s: Slot { frame: None, done: false, dropped: 0, read: 0, failed: Vec::new() },
        }),
        cv: Condvar::new(),
    });
    let pace = if args.realtime { args.fps } else { None };
    let feed_r = Arc::clone(&feed);
    let realtime = args.realtime;
    let reader_thread = std::thread::Builder::new()
        .name("gaze-detr-reader".into())
        .spawn(move || reader(src, &feed_r, pace, realtime))
        .map_err(|e| Error::failed(format!("cannot start the reader thread: {e}")))?;
    let _stop = StopReader(Arc::clone(&feed));

    let tty = std::io::stderr().is_terminal();
    let mut progress = Progress::with_enabled(total.unwrap_or(0), tty && total.is_some_and(|n| n > 1));
    let t0 = Instant::now();
    let mut last_line = t0;
    let mut s = WatchSummary {
        frames_read: 0,
        frames_processed: 0,
        frames_dropped: 0,
        frames_failed: 0,
        alarms: 0,
        lost: 0,
        updates: 0,
        latency_s: Vec::new(),
        infer_s: Vec::new(),
        wall_s: 0.0,
        report: None,
        tracker: engine_core::tracker::TrackerStats::default(),
        temporal_frames: 0,
        temporal_anchors: 0,
        blended_frames: 0,
    };
    let mut records: Vec<(FrameRecord, Option<&TruthFrame>)> = Vec::new();
    let mut trails: BTreeMap<u32, VecDeque<[f32; 2]>> = BTreeMap::new();
    let mut last_index: Option<usize> = None;
    let mut last_seq: Option<i64> = None;
    let mut failed_seen = 0;
    let mut write_err: Option<std::io::Error> = None;
    let mut obs: Vec<Observation> = Vec::new();
    // Temporal priority: the previous frame's map (empty: none yet, or a
    // new sequence) and the anchor cells of this frame.
    let mut prev_map: Vec<f32> = Vec::new();
    let (mut cells, mut order) = (Vec::new(), Vec::new());
    while let Some((frame, arrival)) = take(&feed) {
        {
            let g = feed.lock();
            for m in g.s.failed.iter().skip(failed_seen) {
                progress.warn(&format!("skipped: {m}"));
            }
            failed_seen = g.s.failed.len();
        }
        let mut pixels = frame.pixels;
        if let Some(w) = args.window {
            pixels.apply_window(w, model.config().u16_window);
        }
        let file = frame.path.as_ref().and_then(|p| p.file_name()).map(|f| f.to_string_lossy().into_owned());
        let tf = match (&truth, &file) {
            (Some(t), Some(f)) => t.by_file.get(f),
            _ => None,
        };
        if truth.is_some() && tf.is_none() {
            progress.warn(&format!("{}: not among the annotations' images (not evaluated)", frame.name));
        }
        // A new sequence: its tracks end, the next ones start afresh.
        if let Some(tf) = tf {
            if last_seq.is_some_and(|q| q != tf.seq) {
                let idx = last_index.unwrap_or(frame.index);
                tracker.finish(|e| {
                    s.lost += 1;
                    if let Err(err) = writeln!(events, "{}", event_line(idx, &e)) {
                        write_err.get_or_insert(err);
                    }
                });
                trails.clear();
                last_index = None;
                prev_map.clear();
            }
            last_seq = Some(tf.seq);
        }
        let (w, h) = (pixels.width() as f32, pixels.height() as f32);
        let dt = last_index.map_or(1, |l| frame.index.saturating_sub(l).max(1)) as f32;
        cells.clear();
        if args.temporal.anchors() {
            track_cells(model, &tracker, dt, w, h, &mut order, &mut cells);
        }
        let blend = (args.temporal.blend() && !prev_map.is_empty()).then_some((&prev_map[..], args.blend_alpha));
        let opts = InferOptions { temporal: TemporalPriority { anchors: &cells, blend }, ..iopts };
        let ti = Instant::now();
        let out = match infer_with(model, &mut ws, &pixels.frame(), &opts, None) {
            Ok(o) => o,
            Err(e) => {
                prev_map.clear();
                s.frames_failed += 1;
                progress.warn(&format!("{}: inference failed: {e}", frame.name));
                progress.tick();
                continue;
            }
        };
        s.infer_s.push(ti.elapsed().as_secs_f64());
        if out.temporal_anchors > 0 {
            s.temporal_frames += 1;
            s.temporal_anchors += out.temporal_anchors;
        }
        s.blended_frames += usize::from(blend.is_some());
        if args.temporal.blend() {
            prev_map.clear();
            prev_map.extend_from_slice(out.priority_map.unwrap_or(&[]));
        }
        obs.clear();
        obs.extend(out.detections.iter().map(Observation::from_detection));
        last_index = Some(frame.index);
        let mut rec = FrameRecord {
            index: frame.index,
            detections: obs.iter().map(|o| (o.bbox.map(f64::from), f64::from(o.score))).collect(),
            tracks: Vec::new(),
        };
        let idx = frame.index;
        tracker.update(&obs, dt, w, h, |e| {
            match e.kind {
                EventKind::Alarm => s.alarms += 1,
                EventKind::Update => s.updates += 1,
                EventKind::Lost => s.lost += 1,
            }
            if e.kind != EventKind::Lost {
                rec.tracks.push((e.track, e.bbox.map(f64::from), f64::from(e.score), e.kind == EventKind::Alarm));
            }
            if let Err(err) = writeln!(events, "{}", event_line(idx, &e)) {
                write_err.get_or_insert(err);
            }
        });
        if let Err(err) = events.flush() {
            write_err.get_or_insert(err);
        }
        if let Some(err) = write_err.take() {
            return Err(Error::failed(format!("cannot write {}: {err}", args.events.display())));
        }
        s.latency_s.push(arrival.elapsed().as_secs_f64());
        // Trails of live tracks.
        trails.retain(|id, _| tracker.tracks().iter().any(|t| t.id() == *id));
        for t in tracker.tracks() {
            let tr = trails.entry(t.id()).or_default();
            tr.push_back(t.centre());
            if tr.len() > TRAIL {
                tr.pop_front();
            }
        }
        if let Some(dir) = &args.draw {
            let pic = draw_tracks(
                &pixels,
                args.window,
                &tracker,
                &trails,
                &format!("{}: frame {}", frame.name, frame.index),
            )?;
            pic.save_png(&dir.join(format!("{}.track.png", frame.name)))?;
        }
        s.frames_processed += 1;
        if truth.is_some() {
            records.push((rec, tf));
        }
        progress.tick();
        if tty && total.is_none() && last_line.elapsed() >= Duration::from_secs(1) {
            last_line = Instant::now();
            let fps = s.frames_processed as f64 / t0.elapsed().as_secs_f64().max(1e-9);
            crate::errpart!(
                "\r\x1b[2K[frame {}] {fps:.2} fps, {} track(s), {} alarm(s)",
                frame.index,
                tracker.tracks().len(),
                s.alarms
            );
        }
    }
    let idx = last_index.unwrap_or(0);
    tracker.finish(|e| {
        s.lost += 1;
        if let Err(err) = writeln!(events, "{}", event_line(idx, &e)) {
            write_err.get_or_insert(err);
        }
    });
    if let Some(err) = write_err.take().or_else(|| events.flush().err()) {
        return Err(Error::failed(format!("cannot write {}: {err}", args.events.display())));
    }
    progress.finish();
    if tty && total.is_none() {
        crate::errpart!("\r\x1b[2K");
    }
    let _ = reader_thread.join();
    {
        let g = feed.lock();
        for m in g.s.failed.iter().skip(failed_seen) {
            crate::errln!("warning: skipped: {m}");
        }
        s.frames_read = g.s.read;
        s.frames_dropped = g.s.dropped;
        s.frames_failed += g.s.failed.len();
    }
    s.wall_s = t0.elapsed().as_secs_f64();
    s.tracker = tracker.stats();
    if truth.is_some() {
        s.report = Some(evaluate(&records));
    }
    print_summary(args, &lm, &s);
    if let Some(p) = &args.report {
        write_pretty(p, &summary_json(args, &s))?;
    }
    if s.frames_processed == 0 {
        return Err(Error::failed("no frame could be processed"));
    }
    Ok(s)
}

fn draw_tracks(
    pixels: &crate::frames::FramePixels,
    window: Option<Window>,
    tracker: &Tracker<DEFAULT_CAPACITY>,
    trails: &BTreeMap<u32, VecDeque<[f32; 2]>>,
    header: &str,
) -> Result<Canvas> {
    let mut c = Canvas::from_rgb(pixels.width(), pixels.height(), pixels.display_rgb(window))?;
    let s = text_scale(c.width, c.height);
    let grey = [150, 150, 150];
    let fin = |v: f32| if v.is_finite() { f64::from(v).round() as i64 } else { 0 };
    for t in tracker.tracks() {
        let col = if t.confirmed() { LABEL_COLOURS[t.id() as usize % LABEL_COLOURS.len()] } else { grey };
        if let Some(tr) = trails.get(&t.id()) {
            for (a, b) in tr.iter().zip(tr.iter().skip(1)) {
                c.line(fin(a[0]), fin(a[1]), fin(b[0]), fin(b[1]), 1, col);
            }
        }
        let [x0, y0, x1, y1] = t.bbox();
        let (bx0, by0) = (fin(x0), fin(y0));
        let (bx1, by1) = (fin(x1).max(bx0 + 2), fin(y1).max(by0 + 2));
        let thick = if t.confirmed() { s.max(1) } else { 1 };
        c.rect(bx0 - thick, by0 - thick, bx1 + thick, by1 + thick, thick, col);
        if t.confirmed() {
            let tag = format!("#{} {:.2}", t.id(), t.score());
            c.text(bx0, (by0 - thick - 8 * s).max(0), &tag, s, col, Some(BLACK));
        }
    }
    let confirmed = tracker.tracks().iter().filter(|t| t.confirmed()).count();
    let head = format!("{header}: {confirmed} CONFIRMED, {} TENTATIVE", tracker.tracks().len() - confirmed);
    c.text(2 * s, c.height as i64 - 9 * s, &head, s, WHITE, Some(BLACK));
    Ok(c)
}

fn latency_line(v: &[f64]) -> String {
    let mut l: Vec<f64> = v.iter().map(|s| s * 1e3).collect();
    l.sort_by(f64::total_cmp);
    format!(
        "p50 {:.1}, p90 {:.1}, p99 {:.1}, max {:.1}",
        percentile(&l, 0.5),
        percentile(&l, 0.9),
        percentile(&l, 0.99),
        l.last().copied().unwrap_or(0.0)
    )
}

fn print_summary(args: &WatchArgs, lm: &crate::model_file::LoadedModel<'_>, s: &WatchSummary) {
    let cfg = lm.model.config();
    let [ih, iw] = cfg.input_size;
    let t = &args.tracker;
    crate::outln!(
        "gaze-detr watch: {} model {iw}x{ih}, {} thread(s), score >= {}, confirm {} of {} frames, lost after {} misses",
        cfg.modules.module_set(),
        args.threads.max(1),
        args.threshold,
        t.confirm_hits,
        t.confirm_window,
        t.max_misses
    );
    let mode = match (args.realtime, args.fps) {
        (true, Some(f)) => format!(" (real time at {f} fps)"),
        _ => String::new(),
    };
    crate::outln!(
        "frames: {} read, {} processed, {} dropped, {} failed{mode}; {:.2} s wall ({:.2} frames/s)",
        s.frames_read,
        s.frames_processed,
        s.frames_dropped,
        s.frames_failed,
        s.wall_s,
        s.frames_processed as f64 / s.wall_s.max(1e-9)
    );
    crate::outln!(
        "events: {} alarm(s), {} update(s), {} lost -> {}",
        s.alarms,
        s.updates,
        s.lost,
        args.events.display()
    );
    crate::outln!(
        "tracks: {} born, {} birth(s) refused ({DEFAULT_CAPACITY} slots full), {} unusable detection(s) ignored",
        s.tracker.born,
        s.tracker.births_refused,
        s.tracker.rejected
    );
    if args.temporal != TemporalMode::Off {
        crate::outln!(
            "temporal priority {} (blend alpha {}): {} track anchor(s) injected in {} frame(s), {} frame(s) blended",
            args.temporal.name(),
            args.blend_alpha,
            s.temporal_anchors,
            s.temporal_frames,
            s.blended_frames
        );
    }
    crate::outln!("inference ms: {}", latency_line(&s.infer_s));
    crate::outln!("latency ms (arrival to events written): {}", latency_line(&s.latency_s));
    if let Some(r) = &s.report {
        crate::outln!(
            "evaluation over {} annotated frame(s) ({} target-free), {} target(s):",
            r.frames,
            r.target_free_frames,
            r.targets
        );
        crate::outln!(
            "  per frame (score >= {}): P {:.3} R {:.3} F1 {:.3}, {:.1} false alarms / 1000 frames",
            args.threshold,
            r.per_frame.precision(),
            r.per_frame.recall(),
            r.per_frame.f1(),
            r.per_frame_fa_per_1000()
        );
        let med = r.median_delay().map_or_else(|| String::from("-"), |d| format!("{d}"));
        crate::outln!(
            "  tracks: P {:.3} R {:.3} (frames); {} alarm(s), {} false: {:.1} false alarms / 1000 frames; {} of {} targets alarmed, median delay {med} frame(s); {:.1} % of the per-frame recall lost",
            r.tracks.precision(),
            r.tracks.recall(),
            r.alarms,
            r.false_alarms,
            r.track_fa_per_1000(),
            r.targets_alarmed,
            r.targets,
            100.0 * r.recall_lost()
        );
    }
}

fn summary_json(args: &WatchArgs, s: &WatchSummary) -> Value {
    let ms = |v: &[f64]| {
        let mut l: Vec<f64> = v.iter().map(|x| x * 1e3).collect();
        l.sort_by(f64::total_cmp);
        json!({"p50": f64_value(percentile(&l, 0.5)), "p90": f64_value(percentile(&l, 0.9)), "p99": f64_value(percentile(&l, 0.99)), "max": f64_value(l.last().copied().unwrap_or(0.0))})
    };
    let mut v = json!({
        "weights": args.weights.path.to_string_lossy(),
        "source": args.source,
        "threshold": f32_value(args.threshold),
        "threads": args.threads,
        "realtime": args.realtime,
        "fps": args.fps.map_or(Value::Null, f64_value),
        "frames_read": s.frames_read,
        "frames_processed": s.frames_processed,
        "frames_dropped": s.frames_dropped,
        "frames_failed": s.frames_failed,
        "alarms": s.alarms,
        "updates": s.updates,
        "lost": s.lost,
        "tracks_born": s.tracker.born,
        "births_refused": s.tracker.births_refused,
        "inference_ms": ms(&s.infer_s),
        "latency_ms": ms(&s.latency_s),
        "wall_s": s.wall_s,
        "evaluation": s.report.as_ref().map_or(Value::Null, AlarmReport::to_json),
    });
    // Only when asked for: the default report keeps its keys.
    if args.temporal != TemporalMode::Off {
        if let Some(o) = v.as_object_mut() {
            o.insert(
                "temporal_priority".into(),
                json!({"mode": args.temporal.name(), "blend_alpha": f32_value(args.blend_alpha),
                    "anchors_injected": s.temporal_anchors, "anchor_frames": s.temporal_frames,
                    "blended_frames": s.blended_frames}),
            );
        }
    }
    v
}

/// Usage of `watch`.
pub const USAGE: &str = "\
usage: gaze-detr watch --weights W SOURCE --events FILE.jsonl [options]

The warning mode: runs the model on a stream of frames and tracks the
detections (constant-velocity Kalman tracks); a track confirmed by 3
detections within 5 frames raises an alarm, and is lost after 3 frames
without one. SOURCE is a folder (its image files in natural order), a glob
over file names (quote it: 'frames/s01_*.png'), an image file, or with
--raw a file of raw frames or - for stdin.

options:
  --weights W          converted weight file (gaze-detr-convert)
  --events FILE        one JSON object per line: {\"frame\", \"event\": \"alarm\" |
                       \"update\" | \"lost\", \"track\", \"bbox\": [x, y, w, h], \"score\"}
  --raw WIDTHxHEIGHT   SOURCE holds raw 16-bit little-endian frames (Y16)
  --fps F              the stream's frame rate (for --realtime)
  --realtime           deliver frames at --fps like a camera and drop those
                       that arrive while the engine is busy (bounded latency)
  --draw DIR           write DIR/<frame>.track.png: track boxes, ids, scores,
                       trails (tentative tracks in grey)
  --threshold T        detections with score >= T feed the tracker (0.3)
  --threads N          threads within a frame (all cores)
  --window LO:HI       16-bit frames: map counts LO..HI to 0..1
  --annotations GT     sequence annotations (COCO with images[].seq/frame and
                       annotations[].track_id): the tracker restarts at each
                       sequence, and per-frame P/R/F1 is reported against
                       track alarms (P/R, false alarms per 1000 frames, delay
                       from a target's first frame to its alarm)
  --report FILE.json   the summary (and evaluation) as JSON
  --temporal-priority anchors|blend|both
                       temporal priority (off by default): confirmed tracks'
                       predicted centres as extra PAQI anchors, and/or the
                       previous frame's priority map blended into this one's
                       for the PAQI peaks (README, Warning mode)
  --blend-alpha A      weight of the previous map in the blend (0.5)

The summary (stdout) gives frames read, processed and dropped, the alarms,
and the inference and latency distributions.";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn event_lines_in_the_documented_shape() {
        let e = Event { kind: EventKind::Alarm, track: 7, bbox: [10.0, 20.5, 13.0, 24.0], score: 0.3, matched: true };
        assert_eq!(
            event_line(12, &e),
            r#"{"frame":12,"event":"alarm","track":7,"bbox":[10.0,20.5,3.0,3.5],"score":0.3}"#
        );
        let e = Event { kind: EventKind::Lost, bbox: [f32::NAN, 0.0, 1.0, 1.0], ..e };
        assert_eq!(event_line(0, &e), r#"{"frame":0,"event":"lost","track":7,"bbox":[null,0.0,null,1.0],"score":0.3}"#);
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.5), 3.0);
    }
}
