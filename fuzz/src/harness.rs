//! What each fuzz target does with its input, and the properties it checks.
//!
//! One source for both runners: the libFuzzer targets in `fuzz/fuzz_targets/`
//! call these functions, and `golden-tests/tests/fuzz_regressions.rs`
//! includes this file (`#[path]`) to replay every committed crash input on
//! stable, without a fuzzer. It therefore depends only on crates both have:
//! `engine-core`, `converters`, `safetensors`, `serde`, `serde_json`.
//!
//! Every function must return normally for every input. A panic (including
//! a failed `assert!` below, an arithmetic overflow, an out-of-bounds
//! index), an abort (allocation failure) or a hang is a finding.

use std::sync::{Mutex, OnceLock};

use converters::pth::{self, PthLimits, Select};
use converters::{ConvertOptions, InputKind};
use engine_core::format::header::Header;
use engine_core::format::limits;
use engine_core::{infer, Frame, InferError, Model, Output, Pixels, Workspace};
use safetensors::SafeTensors;

/// The tiny M0 (plain DINO) and M4 (all modules) golden checkpoints, as
/// plain DINO state dicts in safetensors.
pub const TINY_M0_SAFETENSORS: &[u8] = include_bytes!("../../golden-tests/data/tiny/tiny_m0/model.safetensors");
/// See [`TINY_M0_SAFETENSORS`].
pub const TINY_M4_SAFETENSORS: &[u8] = include_bytes!("../../golden-tests/data/tiny/tiny_m4/model.safetensors");

/// Models whose input is larger than this (pixels) are loaded but not run:
/// planning and running them is legitimate (within `format::limits`) but
/// costs seconds, which would only show up as libFuzzer timeouts.
pub const MAX_RUN_INPUT_AREA: usize = 256 * 256;

/// Converter settings for the tiny fixtures and the generated seeds: the
/// tiny cases' heads (4), a 64x64 input (fast; 85 tokens >= 50 queries) and
/// 8 GroupNorm groups, so that both the tiny cases (d_model 32) and the
/// generated seeds (d_model 8) convert.
pub fn convert_options() -> ConvertOptions {
    ConvertOptions {
        input_size: [64, 64],
        nheads: Some(4),
        num_select: 40,
        gn_groups: 8,
        pth_limits: pth_limits(true),
        ..ConvertOptions::default()
    }
}

/// `.pth` caps for fuzzing: the defaults allow a 4 GiB tensor (a strided
/// view with stride 0 over one element can legitimately ask for that);
/// here they are cut so that a valid-but-huge request stays a typed
/// `LimitExceeded` under libFuzzer's 2 GiB RSS limit.
pub fn pth_limits(verify_crc32: bool) -> PthLimits {
    let mut l = PthLimits::default();
    l.max_pickle_bytes = 16 << 20;
    l.max_tensor_bytes = 64 << 20;
    l.max_total_bytes = 256 << 20;
    l.verify_crc32 = verify_crc32;
    l
}

/// Target `load_model`: arbitrary bytes as a converted weight file. If it
/// loads, the model must be valid enough to plan a workspace and run a frame.
pub fn model_bytes(data: &[u8]) {
    // The converter's validator and `inspect` read converted files too.
    let _ = converters::check_converted(data);
    let _ = InputKind::detect(data);
    run_loaded(data);
}

/// `data` copied to a 64-byte boundary plus `shift` bytes: what a
/// prepacked file's loader needs, whatever alignment the fuzzer's buffer
/// has. Returns the buffer and where the copy starts.
fn aligned_copy(data: &[u8], shift: usize) -> (Vec<u8>, usize) {
    let mut buf = vec![0u8; data.len() + shift + 128];
    let start = buf.as_ptr().align_offset(64) + shift;
    buf[start..start + data.len()].copy_from_slice(data);
    (buf, start)
}

/// Target `prepacked`: arbitrary bytes as a prepacked weight file (seeds:
/// prepacked tiny files, `Model::prepack`), loaded from 64-byte aligned
/// memory: every offset, length, alignment and layout field a mutation
/// reaches must give a typed `LoadError`, or a model that plans and runs.
/// The same bytes 4 bytes off the boundary must never load as a prepacked
/// model (they may load as a plain file, which is read at any alignment).
pub fn prepacked(data: &[u8]) {
    header(data);
    let (buf, start) = aligned_copy(data, 0);
    run_loaded(&buf[start..start + data.len()]);
    let (buf, start) = aligned_copy(data, 4);
    if let Ok(m) = Model::from_bytes(&buf[start..start + data.len()]) {
        assert!(!m.is_prepacked(), "a prepacked model loaded from misaligned bytes");
    };
}

/// `format::header::Header` against the `safetensors` crate on the same
/// bytes (part of target `prepacked`). Parsing never panics; when both
/// accept, they agree on every tensor (name, dtype, shape, data slice in
/// place) and every metadata value; when the crate accepts a header whose
/// entries tile the data section in JSON order, ours must accept too,
/// unless one of its documented stricter rules applies (module docs of
/// `format::header`: escaped names or dtypes, fields other than the three,
/// more than 8 dimensions, the tensor-count and header-size caps). JSON
/// order and those rules are read here with `serde_json`, independently
/// of both parsers.
pub fn header(data: &[u8]) {
    let ours = Header::parse(data);
    if let Ok(h) = &ours {
        // Whatever the crate says: the walk agrees with parse, and a
        // metadata value's unescaping and comparison agree.
        let mut count = 0;
        h.for_each_tensor(|_| {
            count += 1;
            Ok(())
        })
        .unwrap_or_else(|e| panic!("for_each_tensor after parse: {e}"));
        assert_eq!(count, h.tensor_count(), "for_each_tensor and tensor_count");
        let mut buf = vec![0u8; data.len()];
        for key in ["gaze_detr.format", "gaze_detr.config", "gaze_detr.layout", ""] {
            if let Some(v) = h.meta(key) {
                let s = v.unescape(&mut buf).unwrap_or_else(|e| panic!("a checked metadata value: {e}"));
                assert!(v.eq_str(s), "unescape and eq_str disagree on {key:?}");
            }
        }
    }
    let Ok(st) = SafeTensors::deserialize(data) else {
        return;
    };
    let (_, md) =
        SafeTensors::read_metadata(data).unwrap_or_else(|e| panic!("deserialize accepted, read_metadata: {e}"));
    let n = u64::from_le_bytes(data[..8].try_into().unwrap()) as usize;
    let data_len = data.len() - 8 - n;
    let order = HeaderOrder::read(&data[8..8 + n]).unwrap_or_else(|e| panic!("the crate accepted, serde_json: {e}"));
    let tiles = order.offsets.iter().try_fold(0, |end, &(b, e)| (b == end).then_some(e)) == Some(data_len);
    let h = match ours {
        Ok(h) => h,
        Err(_) if order.stricter || !tiles => return,
        Err(e) => panic!("the safetensors crate accepts a header whose tensors tile the data in order; ours: {e}"),
    };
    assert_eq!(h.tensor_count(), order.offsets.len(), "tensor entries");
    assert_eq!(h.contiguous_in_order(), tiles, "contiguity in JSON order");
    // Repeated names: the crate keeps the last, so does this map.
    let mut entries = std::collections::HashMap::new();
    h.for_each_tensor(|t| {
        entries.insert(t.name, t);
        Ok(())
    })
    .unwrap_or_else(|e| panic!("for_each_tensor after parse: {e}"));
    assert_eq!(entries.len(), st.len(), "tensor names");
    for (name, view) in st.tensors() {
        let t = entries.get(name.as_str()).unwrap_or_else(|| panic!("tensor {name:?} only in the crate's reading"));
        assert_eq!(t.dtype, format!("{:?}", view.dtype()), "{name}: dtype");
        assert_eq!(t.shape.as_slice(), view.shape(), "{name}: shape");
        assert_eq!((t.data.as_ptr(), t.data.len()), (view.data().as_ptr(), view.data().len()), "{name}: data");
    }
    let mut buf = vec![0u8; n];
    for (k, v) in md.metadata().iter().flatten() {
        let ours = h.meta(k).unwrap_or_else(|| panic!("metadata {k:?} only in the crate's reading"));
        assert_eq!(ours.unescape(&mut buf).map_err(|e| e.to_string()).as_deref(), Ok(v.as_str()), "metadata {k:?}");
        assert!(ours.eq_str(v), "metadata {k:?}: eq_str");
    }
    if md.metadata().is_none() {
        assert!(h.meta("").is_none() && h.meta("gaze_detr.format").is_none(), "metadata only in ours");
    }
}

/// A header as `serde_json` reads it: every tensor entry's offsets in JSON
/// order, and whether a rule where `format::header` is documented to be
/// stricter than the crate applies.
#[derive(Default)]
struct HeaderOrder {
    offsets: Vec<(usize, usize)>,
    stricter: bool,
}

impl HeaderOrder {
    fn read(json: &[u8]) -> Result<Self, serde_json::Error> {
        use serde::de::Deserializer as _;
        let mut order = Self { stricter: json.len() > limits::MAX_HEADER_BYTES, ..Self::default() };
        serde_json::Deserializer::from_slice(json).deserialize_map(OrderVisitor(&mut order))?;
        order.stricter |= order.offsets.len() > limits::MAX_TENSORS;
        Ok(order)
    }
}

/// A string and whether it was written with escapes (serde_json hands an
/// unescaped string out borrowed, an escaped one from its scratch buffer).
#[derive(PartialEq, Eq, Hash)]
struct Text(String, bool);

impl<'de> serde::Deserialize<'de> for Text {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Text;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a string")
            }
            fn visit_borrowed_str<E>(self, s: &'de str) -> Result<Text, E> {
                Ok(Text(s.to_owned(), false))
            }
            fn visit_str<E>(self, s: &str) -> Result<Text, E> {
                Ok(Text(s.to_owned(), true))
            }
        }
        d.deserialize_str(V)
    }
}

struct OrderVisitor<'o>(&'o mut HeaderOrder);

impl<'de> serde::de::Visitor<'de> for OrderVisitor<'_> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a header object")
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        use serde::de::IgnoredAny;
        while let Some(Text(key, escaped)) = map.next_key::<Text>()? {
            if key == "__metadata__" {
                self.0.stricter |= escaped;
                map.next_value::<IgnoredAny>()?;
                continue;
            }
            self.0.stricter |= escaped;
            map.next_value_seed(EntryVisitor(&mut *self.0))?;
        }
        Ok(())
    }
}

/// One tensor entry: its offsets, and whether it breaks a stricter rule.
/// Typed reads throughout (a `serde_json::Value` would lose whether a
/// string had escapes); the crate accepted the header, so they succeed.
struct EntryVisitor<'o>(&'o mut HeaderOrder);

impl<'de> serde::de::DeserializeSeed<'de> for EntryVisitor<'_> {
    type Value = ();
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> serde::de::Visitor<'de> for EntryVisitor<'_> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a tensor entry")
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let mut offsets = (usize::MAX, usize::MAX);
        while let Some(Text(field, escaped)) = map.next_key::<Text>()? {
            self.0.stricter |= escaped;
            match field.as_str() {
                "data_offsets" => offsets = map.next_value()?,
                "shape" => self.0.stricter |= map.next_value::<Vec<usize>>()?.len() > 8,
                "dtype" => self.0.stricter |= map.next_value::<Text>()?.1,
                _ => {
                    self.0.stricter = true;
                    map.next_value::<serde::de::IgnoredAny>()?;
                }
            }
        }
        self.0.offsets.push(offsets);
        Ok(())
    }
}

/// Load `data`; if it loads, plan a workspace and run a frame.
fn run_loaded(data: &[u8]) {
    let Ok(model) = Model::from_bytes(data) else {
        return;
    };
    let cfg = model.config();
    assert!(cfg.validate().is_ok(), "a loaded model has an invalid configuration");
    if cfg.input_size[0].saturating_mul(cfg.input_size[1]) > MAX_RUN_INPUT_AREA {
        return;
    }
    let mut ws = Workspace::new(&model);
    let px = [97u8; 16 * 12];
    let frame = Frame { width: 16, height: 12, pixels: Pixels::Gray8(&px) };
    match infer(&model, &mut ws, &frame) {
        Ok(out) => check_output(&model, &out, false),
        Err(e) => panic!("a loaded model failed on a valid frame: {e}"),
    }
}

/// Target `safetensors_convert`: arbitrary bytes as a plain safetensors
/// state dict, read by the converter's reader and then converted. A
/// successful conversion must produce a file the engine loads.
pub fn safetensors(data: &[u8]) {
    let _ = converters::inspect(data, InputKind::Safetensors, &convert_options());
    if let Ok(sd) = converters::source::read_safetensors(data) {
        for t in sd.tensors() {
            let _ = t.to_f64();
        }
    }
    if let Ok(out) = converters::convert(data, InputKind::Safetensors, &convert_options()) {
        if let Err(e) = Model::from_bytes(&out.bytes) {
            panic!("the converter wrote a file the engine rejects: {e}");
        }
    }
}

/// Target `pth_reader`: arbitrary bytes as a PyTorch zip checkpoint, read
/// with and without CRC checks (without, mutations of `data.pkl` reach the
/// unpickler), with every selection mode; then the whole conversion.
pub fn pth(data: &[u8]) {
    for crc in [false, true] {
        let limits = pth_limits(crc);
        for select in [Select::Auto, Select::Key("ema".into()), Select::Path(vec!["model".into()])] {
            if let Ok(tensors) = pth::read_state_dict(data, select, &limits) {
                for t in &tensors {
                    assert_eq!(
                        t.data.len(),
                        t.numel().saturating_mul(t.dtype.size()),
                        "tensor `{}`: data length",
                        t.name
                    );
                }
            }
        }
    }
    let _ = converters::inspect(data, InputKind::Pth, &convert_options());
    if let Ok(out) = converters::convert(data, InputKind::Pth, &convert_options()) {
        if let Err(e) = Model::from_bytes(&out.bytes) {
            panic!("the converter wrote a file the engine rejects: {e}");
        }
    }
}

/// Target `pth_pickle`: the bytes are a checkpoint's pieces, packed as
/// `n, (key_len: u8, key, len: u32 le, bytes) * n, data.pkl` (see
/// [`pack_pth_pieces`]), and are wrapped by [`stored_zip`] into a valid
/// archive `archive/{data.pkl, byteorder, data/<key>...}`: every mutation
/// of the pickle reaches the unpickler and the state-dict materialisation
/// instead of breaking the zip structure (CRC checks off: the archive
/// carries none). Returns how many tensors `Select::Auto` read.
pub fn pth_pickle(data: &[u8]) -> usize {
    let (storages, pickle) = unpack_pth_pieces(data);
    let names: Vec<String> =
        storages.iter().map(|(k, _)| format!("archive/data/{}", String::from_utf8_lossy(k))).collect();
    let mut entries: Vec<(&str, &[u8])> = vec![("archive/data.pkl", pickle), ("archive/byteorder", b"little")];
    entries.extend(names.iter().map(String::as_str).zip(storages.iter().map(|(_, d)| *d)));
    let zip = stored_zip(&entries);
    let limits = pth_limits(false);
    let mut read = 0;
    for select in [Select::Auto, Select::Key("model".into()), Select::Path(vec!["state_dict".into()])] {
        let auto = select == Select::Auto;
        if let Ok(tensors) = pth::read_state_dict(&zip, select, &limits) {
            for t in &tensors {
                assert_eq!(t.data.len(), t.numel().saturating_mul(t.dtype.size()), "tensor `{}`: data length", t.name);
            }
            if auto {
                read = tensors.len();
            }
        }
    }
    let opts = ConvertOptions { pth_limits: limits, ..convert_options() };
    if let Ok(out) = converters::convert(&zip, InputKind::Pth, &opts) {
        if let Err(e) = Model::from_bytes(&out.bytes) {
            panic!("the converter wrote a file the engine rejects: {e}");
        }
    }
    read
}

/// Packs storages and a pickle in the `pth_pickle` input layout.
pub fn pack_pth_pieces(storages: &[Piece<'_>], pickle: &[u8]) -> Vec<u8> {
    let mut v = vec![u8::try_from(storages.len()).unwrap_or(u8::MAX)];
    for (k, d) in storages {
        v.push(u8::try_from(k.len()).unwrap_or(u8::MAX));
        v.extend_from_slice(k);
        v.extend_from_slice(&u32::try_from(d.len()).unwrap_or(u32::MAX).to_le_bytes());
        v.extend_from_slice(d);
    }
    v.extend_from_slice(pickle);
    v
}

/// A storage of a `pth_pickle` input: (key, bytes).
pub type Piece<'a> = (&'a [u8], &'a [u8]);

/// Inverse of [`pack_pth_pieces`]; a piece cut short ends the storages
/// (what is left is the pickle).
fn unpack_pth_pieces(data: &[u8]) -> (Vec<Piece<'_>>, &[u8]) {
    let Some((&n, mut rest)) = data.split_first() else {
        return (Vec::new(), data);
    };
    let mut storages = Vec::new();
    for _ in 0..n.min(64) {
        let Some((&kl, r)) = rest.split_first() else { break };
        let Some((key, r)) = r.split_at_checked(usize::from(kl)) else { break };
        let Some((len, r)) = r.split_first_chunk::<4>() else { break };
        let Some((d, r)) = usize::try_from(u32::from_le_bytes(*len)).ok().and_then(|l| r.split_at_checked(l)) else {
            break;
        };
        storages.push((key, d));
        rest = r;
    }
    (storages, rest)
}

/// A zip archive of stored entries with zero CRCs (read with
/// `verify_crc32: false`).
pub fn stored_zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    fn u16le(v: &mut Vec<u8>, x: usize) {
        v.extend_from_slice(&u16::try_from(x).unwrap_or(u16::MAX).to_le_bytes());
    }
    fn u32le(v: &mut Vec<u8>, x: usize) {
        v.extend_from_slice(&u32::try_from(x).unwrap_or(u32::MAX).to_le_bytes());
    }
    let (mut out, mut central) = (Vec::new(), Vec::new());
    for (name, data) in entries {
        let offset = out.len();
        out.extend_from_slice(b"PK\x03\x04");
        for x in [20, 0, 0, 0, 0] {
            u16le(&mut out, x); // version, flags, method (stored), time, date
        }
        for x in [0, data.len(), data.len()] {
            u32le(&mut out, x); // crc, sizes
        }
        u16le(&mut out, name.len());
        u16le(&mut out, 0);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        central.extend_from_slice(b"PK\x01\x02");
        for x in [20, 20, 0, 0, 0, 0] {
            u16le(&mut central, x); // made by, needed, flags, method, time, date
        }
        for x in [0, data.len(), data.len()] {
            u32le(&mut central, x);
        }
        for x in [name.len(), 0, 0, 0, 0] {
            u16le(&mut central, x); // name, extra, comment, disk, internal attributes
        }
        u32le(&mut central, 0); // external attributes
        u32le(&mut central, offset);
        central.extend_from_slice(name.as_bytes());
    }
    let cd_offset = out.len();
    out.extend_from_slice(&central);
    out.extend_from_slice(b"PK\x05\x06");
    for x in [0, 0, entries.len(), entries.len()] {
        u16le(&mut out, x);
    }
    u32le(&mut out, central.len());
    u32le(&mut out, cd_offset);
    u16le(&mut out, 0);
    out
}

struct Loaded {
    model: Model<'static>,
    ws: Workspace<'static>,
}

fn tiny(which: usize) -> &'static Mutex<Loaded> {
    static MODELS: OnceLock<[Mutex<Loaded>; 2]> = OnceLock::new();
    let all = MODELS.get_or_init(|| {
        [TINY_M0_SAFETENSORS, TINY_M4_SAFETENSORS].map(|src| {
            let file = match converters::convert(src, InputKind::Safetensors, &convert_options()) {
                Ok(c) => c.bytes,
                Err(e) => panic!("tiny fixture does not convert: {e}"),
            };
            let model = match Model::from_plain_bytes(&file, &engine_core::LoadOptions::default()) {
                Ok(m) => m,
                Err(e) => panic!("converted tiny fixture does not load: {e}"),
            };
            let ws = Workspace::new(&model);
            Mutex::new(Loaded { model, ws })
        })
    });
    &all[which & 1]
}

/// Largest frame (pixels) the `frames` target builds.
pub const MAX_FRAME_PIXELS: usize = 1 << 20;

/// Target `frames`: a frame built from the bytes, run on the tiny M0 or M4
/// model (converted once, input 64x64).
///
/// Layout: `flags, w_lo, w_hi, h_lo, h_hi, pixels...`. `flags & 3`: format
/// (gray8, rgb8, gray16, gray16); bit 2: model (M0 / M4); bit 3: use the
/// pixel bytes as they are (so the buffer length is whatever remains) instead
/// of repeating them to the exact length; bit 4: scale the dimensions to
/// reach and pass `MAX_FRAME_SIDE`. Frames stay within [`MAX_FRAME_PIXELS`]
/// unless their buffer is left short (which must be a typed error).
pub fn frame(data: &[u8]) {
    let Some((head, rest)) = data.split_first_chunk::<5>() else {
        return;
    };
    let [flags, w0, w1, h0, h1] = *head;
    let (mut w, mut h) = (usize::from(u16::from_le_bytes([w0, w1])), usize::from(u16::from_le_bytes([h0, h1])));
    if flags & 16 != 0 {
        // 0..=65535 scaled into 0..=32767*... around the 16384 cap.
        w = w.saturating_mul(1 + usize::from(flags >> 5));
        h = h.saturating_mul(1 + usize::from(flags >> 5));
    } else {
        w %= 1025;
        h %= 1025;
    }
    let exact = flags & 8 != 0;
    let channels = if flags & 3 == 1 { 3 } else { 1 };
    let n = w.saturating_mul(h);
    // Too large to build exactly: pass the bytes as they are (an error is
    // expected: too large, or a short buffer).
    let verbatim = exact || n > MAX_FRAME_PIXELS;
    let gray16 = flags & 2 != 0;
    let mut bytes: Vec<u8> = Vec::new();
    let mut words: Vec<u16> = Vec::new();
    if gray16 {
        if verbatim {
            words = rest.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        } else {
            let src: Vec<u16> = rest.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
            words = if src.is_empty() { vec![0; n] } else { src.iter().copied().cycle().take(n).collect() };
        }
    } else if verbatim {
        bytes = rest.to_vec();
    } else {
        let want = n * channels;
        bytes = if rest.is_empty() { vec![0; want] } else { rest.iter().copied().cycle().take(want).collect() };
    }
    let pixels = match (gray16, channels) {
        (true, _) => Pixels::Gray16(&words),
        (false, 3) => Pixels::Rgb8(&bytes),
        _ => Pixels::Gray8(&bytes),
    };
    let frame = Frame { width: w, height: h, pixels };
    let mut guard = match tiny(usize::from(flags >> 2)).lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    let Loaded { model, ws } = &mut *guard;
    match infer(model, ws, &frame) {
        Ok(out) => {
            assert!(
                w > 0
                    && h > 0
                    && w <= engine_core::format::limits::MAX_FRAME_SIDE
                    && h <= engine_core::format::limits::MAX_FRAME_SIDE
            );
            check_output(model, &out, true);
        }
        Err(InferError::EmptyFrame) => assert!(w == 0 || h == 0),
        Err(InferError::FrameTooLarge { .. }) => {
            assert!(w > engine_core::format::limits::MAX_FRAME_SIDE || h > engine_core::format::limits::MAX_FRAME_SIDE)
        }
        Err(InferError::FrameSize { expected, found }) => assert!(expected != found),
        Err(e) => panic!("internal error on a frame: {e}"),
    }
}

/// Output invariants of a successful inference: the documented number of
/// detections, labels and query indices in range, detections ordered best
/// first (`f32::total_cmp`, as the engine ranks). With `finite` (a model of
/// sane weights), also finite scores in [0, 1], finite boxes and a priority
/// map that is a distribution.
///
/// A file may hold finite weights of any magnitude (up to 3.4e38); such a
/// model overflows to inf/NaN activations, which the engine carries through
/// without panicking (ranking is total), so only the structure is checked
/// for models loaded from fuzzed bytes.
pub fn check_output(model: &Model, out: &Output<'_>, finite: bool) {
    let cfg = model.config();
    let accepted = out.gate.is_some_and(|g| g.accepted);
    let nq = cfg.num_queries + if accepted { cfg.paqi_queries() } else { 0 };
    assert_eq!(out.detections.len(), cfg.num_select.min(nq * cfg.num_classes), "detection count");
    for d in out.detections {
        assert!((d.label as usize) < cfg.num_classes && (d.query as usize) < nq, "label/query");
        if finite {
            assert!(d.score.is_finite() && (0.0..=1.0).contains(&d.score), "score {}", d.score);
            assert!(d.bbox.iter().all(|v| v.is_finite()), "box {:?}", d.bbox);
        }
    }
    for pair in out.detections.windows(2) {
        assert!(pair[0].score.total_cmp(&pair[1].score).is_ge(), "detections are not ordered by score");
    }
    if let Some(p) = out.priority_map {
        assert_eq!(p.len(), cfg.priority_grid[0] * cfg.priority_grid[1]);
        if finite {
            assert!(p.iter().all(|v| v.is_finite() && *v >= 0.0), "priority map not finite / negative");
            let sum: f64 = p.iter().map(|&v| f64::from(v)).sum();
            assert!((sum - 1.0).abs() <= 1e-4, "priority map sums to {sum}");
        }
    }
}

/// Tracks of at most this many slots in the `tracker` target (small, so
/// that random streams fill it and exercise refused births).
pub const TRACKER_FUZZ_CAPACITY: usize = 6;

/// Fuzz target `tracker`: the bytes are a stream of frames for
/// [`engine_core::Tracker`]. Per frame: one byte `n` (detections, `n % 16`),
/// one byte for `dt` (`0` gives 0.0, `255` NaN, else `b / 16`), then `n`
/// detections of five little-endian f32 each (x0, y0, x1, y1, score: any
/// bit pattern, NaN and infinities included). The frame is 640 x 512; every
/// 7th frame is 0 x 0 (everything outside). Checks: never panics, at most
/// [`TRACKER_FUZZ_CAPACITY`] tracks, events only for confirmed tracks
/// (alarm once per id, updates and lost only after the alarm, nothing
/// after lost), finite event boxes and scores within 0..=1.
pub fn tracker(data: &[u8]) {
    use engine_core::tracker::EventKind;
    use engine_core::{Observation, Tracker, TrackerConfig};
    use std::collections::{HashMap, HashSet};
    let Ok(mut t) = Tracker::<TRACKER_FUZZ_CAPACITY>::new(TrackerConfig::default()) else {
        panic!("default tracker config refused");
    };
    let mut rest = data;
    let mut frame = 0usize;
    let mut alarmed: HashMap<u32, bool> = HashMap::new(); // id -> still live
    let mut lost: HashSet<u32> = HashSet::new();
    while let Some((&[n, dtb], tail)) = rest.split_first_chunk::<2>() {
        rest = tail;
        let mut dets = Vec::new();
        for _ in 0..usize::from(n % 16) {
            let Some((d, tail)) = rest.split_first_chunk::<20>() else { break };
            rest = tail;
            let f = |i: usize| f32::from_le_bytes([d[4 * i], d[4 * i + 1], d[4 * i + 2], d[4 * i + 3]]);
            dets.push(Observation { bbox: [f(0), f(1), f(2), f(3)], score: f(4) });
        }
        let dt = match dtb {
            0 => 0.0,
            255 => f32::NAN,
            b => f32::from(b) / 16.0,
        };
        let (w, h) = if frame % 7 == 6 { (0.0, 0.0) } else { (640.0, 512.0) };
        let mut events = Vec::new();
        t.update(&dets, dt, w, h, |e| events.push(e));
        assert!(t.tracks().len() <= TRACKER_FUZZ_CAPACITY);
        assert!(events.len() <= 2 * TRACKER_FUZZ_CAPACITY);
        for e in &events {
            assert!(e.bbox.iter().all(|v| v.is_finite()), "event box {:?}", e.bbox);
            assert!((0.0..=1.0).contains(&e.score), "event score {}", e.score);
            assert!(!lost.contains(&e.track), "event after lost: {e:?}");
            match e.kind {
                EventKind::Alarm => assert!(alarmed.insert(e.track, true).is_none(), "second alarm: {e:?}"),
                EventKind::Update => assert_eq!(alarmed.get(&e.track), Some(&true), "update before alarm: {e:?}"),
                EventKind::Lost => {
                    assert_eq!(alarmed.insert(e.track, false), Some(true), "lost before alarm: {e:?}");
                    lost.insert(e.track);
                }
            }
        }
        // Every live confirmed track produced an event this frame.
        for tr in t.tracks().iter().filter(|tr| tr.confirmed()) {
            assert!(events.iter().any(|e| e.track == tr.id()), "confirmed track {} silent", tr.id());
        }
        frame += 1;
    }
    let mut ended = Vec::new();
    t.finish(|e| ended.push(e));
    assert!(t.tracks().is_empty());
    assert!(ended.iter().all(|e| e.kind == EventKind::Lost && alarmed.get(&e.track) == Some(&true)));
}
