//! The `.pth` reader against hand-built archives and pickles: ZIP64
//! layouts, malformed zips, hostile pickles, views that escape their storage,
//! and resource-exhaustion attempts. Every case must end in a typed error
//! (or an inert value), quickly, without a panic.
// Tests fail loudly, and index/compute on data they built themselves.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
#![allow(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use std::time::{Duration, Instant};

use converters::pth::{read_state_dict, DType, PthError, PthLimits, PthTensor, Select};

// ---------------------------------------------------------------- zip builder

#[derive(Clone, Copy, Default)]
struct ZipOpts {
    /// Central entries carry 0xFFFFFFFF sizes/offsets and a ZIP64 extra.
    zip64_extra: bool,
    /// Write a ZIP64 end record and locator (torch always does).
    zip64_end: bool,
    /// Make the classic end record disagree with the ZIP64 one.
    disagree: bool,
    /// A comment after the end record.
    comment: &'static [u8],
}

struct Entry<'a> {
    name: &'a str,
    data: &'a [u8],
    /// 0 stored, 8 deflated (compressed here), anything else written raw.
    method: u16,
    /// Uncompressed size to declare instead of the true one.
    declared: Option<u32>,
}

fn e<'a>(name: &'a str, data: &'a [u8]) -> Entry<'a> {
    Entry { name, data, method: 0, declared: None }
}

/// A deflated entry (optionally declaring another inflated size).
fn deflated<'a>(name: &'a str, data: &'a [u8], declared: Option<u32>) -> Entry<'a> {
    Entry { name, data, method: 8, declared }
}

fn put16(v: &mut Vec<u8>, x: u16) {
    v.extend_from_slice(&x.to_le_bytes());
}
fn put32(v: &mut Vec<u8>, x: u32) {
    v.extend_from_slice(&x.to_le_bytes());
}
fn put64(v: &mut Vec<u8>, x: u64) {
    v.extend_from_slice(&x.to_le_bytes());
}

/// A stored zip like torch writes: data 64-byte aligned via a padding extra.
fn zip(entries: &[Entry<'_>], o: ZipOpts) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for en in entries {
        let offset = out.len() as u64;
        let crc = crc32fast::hash(en.data);
        let body = if en.method == 8 { miniz_oxide::deflate::compress_to_vec(en.data, 6) } else { en.data.to_vec() };
        let (csize, usize_) = (body.len() as u32, en.declared.unwrap_or(en.data.len() as u32));
        let base = out.len() + 30 + en.name.len() + 4;
        let pad = (64 - base % 64) % 64;
        put32(&mut out, 0x0403_4b50);
        put16(&mut out, 20);
        put16(&mut out, 0);
        put16(&mut out, en.method);
        put16(&mut out, 0);
        put16(&mut out, 0);
        put32(&mut out, crc);
        put32(&mut out, csize);
        put32(&mut out, usize_);
        put16(&mut out, en.name.len() as u16);
        put16(&mut out, (pad + 4) as u16);
        out.extend_from_slice(en.name.as_bytes());
        put16(&mut out, 0x4246); // "FB" padding field, as torch writes
        put16(&mut out, pad as u16);
        out.resize(out.len() + pad, b'Z');
        out.extend_from_slice(&body);

        put32(&mut central, 0x0201_4b50);
        put16(&mut central, 45);
        put16(&mut central, 45);
        put16(&mut central, 0);
        put16(&mut central, en.method);
        put16(&mut central, 0);
        put16(&mut central, 0);
        put32(&mut central, crc);
        let (csize32, usize32, off32) =
            if o.zip64_extra { (u32::MAX, u32::MAX, u32::MAX) } else { (csize, usize_, offset as u32) };
        put32(&mut central, csize32);
        put32(&mut central, usize32);
        put16(&mut central, en.name.len() as u16);
        put16(&mut central, if o.zip64_extra { 4 + 24 } else { 0 });
        put16(&mut central, 0);
        put16(&mut central, 0);
        put16(&mut central, 0);
        put32(&mut central, 0);
        put32(&mut central, off32);
        central.extend_from_slice(en.name.as_bytes());
        if o.zip64_extra {
            put16(&mut central, 1);
            put16(&mut central, 24);
            put64(&mut central, u64::from(usize_));
            put64(&mut central, u64::from(csize));
            put64(&mut central, offset);
        }
    }
    let cd_offset = out.len() as u64;
    let cd_size = central.len() as u64;
    out.extend_from_slice(&central);
    let n = entries.len() as u64;
    if o.zip64_end {
        let z64 = out.len() as u64;
        put32(&mut out, 0x0606_4b50);
        put64(&mut out, 44);
        put16(&mut out, 45);
        put16(&mut out, 45);
        put32(&mut out, 0);
        put32(&mut out, 0);
        put64(&mut out, n);
        put64(&mut out, n);
        put64(&mut out, cd_size);
        put64(&mut out, cd_offset);
        put32(&mut out, 0x0706_4b50);
        put32(&mut out, 0);
        put64(&mut out, z64);
        put32(&mut out, 1);
    }
    put32(&mut out, 0x0605_4b50);
    put16(&mut out, 0);
    put16(&mut out, 0);
    let n16 = if o.disagree { n as u16 + 1 } else { n as u16 };
    put16(&mut out, n16);
    put16(&mut out, n16);
    put32(&mut out, cd_size as u32);
    put32(&mut out, cd_offset as u32);
    put16(&mut out, o.comment.len() as u16);
    out.extend_from_slice(o.comment);
    out
}

// ------------------------------------------------------------- pickle builder

/// Writes pickle opcodes by name.
#[derive(Default, Clone)]
struct P(Vec<u8>);

impl P {
    fn new() -> Self {
        let mut p = P::default();
        p.0.extend_from_slice(&[0x80, 2]);
        p
    }
    fn op(&mut self, b: u8) -> &mut Self {
        self.0.push(b);
        self
    }
    fn raw(&mut self, b: &[u8]) -> &mut Self {
        self.0.extend_from_slice(b);
        self
    }
    fn mark(&mut self) -> &mut Self {
        self.op(b'(')
    }
    fn stop(&mut self) -> &mut Self {
        self.op(b'.')
    }
    fn dict(&mut self) -> &mut Self {
        self.op(b'}')
    }
    fn list(&mut self) -> &mut Self {
        self.op(b']')
    }
    fn empty_tuple(&mut self) -> &mut Self {
        self.op(b')')
    }
    fn tuple(&mut self) -> &mut Self {
        self.op(b't')
    }
    fn setitems(&mut self) -> &mut Self {
        self.op(b'u')
    }
    fn setitem(&mut self) -> &mut Self {
        self.op(b's')
    }
    fn reduce(&mut self) -> &mut Self {
        self.op(b'R')
    }
    fn persid(&mut self) -> &mut Self {
        self.op(b'Q')
    }
    fn newfalse(&mut self) -> &mut Self {
        self.op(0x89)
    }
    fn str(&mut self, s: &str) -> &mut Self {
        self.op(b'X');
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.raw(s.as_bytes())
    }
    fn int(&mut self, v: i64) -> &mut Self {
        if let Ok(v) = i32::try_from(v) {
            self.op(b'J');
            self.raw(&v.to_le_bytes())
        } else {
            self.op(0x8a).op(8);
            self.raw(&v.to_le_bytes())
        }
    }
    fn global(&mut self, module: &str, name: &str) -> &mut Self {
        self.op(b'c');
        self.raw(module.as_bytes()).op(b'\n').raw(name.as_bytes()).op(b'\n')
    }
    fn put(&mut self, i: u32) -> &mut Self {
        self.op(b'r');
        self.raw(&i.to_le_bytes())
    }
    fn get(&mut self, i: u32) -> &mut Self {
        self.op(b'j');
        self.raw(&i.to_le_bytes())
    }
    fn ints(&mut self, v: &[i64]) -> &mut Self {
        self.mark();
        for &x in v {
            self.int(x);
        }
        self.tuple()
    }
    /// `_rebuild_tensor_v2(('storage', torch.<class>, key, 'cpu', numel), offset, size, stride, False, OrderedDict())`
    fn tensor(&mut self, class: &str, key: &str, numel: i64, offset: i64, size: &[i64], stride: &[i64]) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2").mark();
        self.mark().str("storage").global("torch", class).str(key).str("cpu").int(numel).tuple().persid();
        self.int(offset).ints(size).ints(stride).newfalse();
        self.global("collections", "OrderedDict").empty_tuple().reduce();
        self.tuple().reduce()
    }
    fn bytes(&self) -> Vec<u8> {
        self.0.clone()
    }
}

/// One f32 tensor `name` over storage `key`.
struct T<'a> {
    name: &'a str,
    key: &'a str,
    numel: i64,
    offset: i64,
    size: &'a [i64],
    stride: &'a [i64],
}

fn sd_pickle(ts: &[T<'_>]) -> Vec<u8> {
    let mut p = P::new();
    p.dict().mark();
    for t in ts {
        p.str(t.name).tensor("FloatStorage", t.key, t.numel, t.offset, t.size, t.stride);
    }
    p.setitems().stop();
    p.bytes()
}

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn as_f32(t: &PthTensor) -> Vec<f32> {
    assert_eq!(t.dtype, DType::F32);
    t.data.chunks(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

/// A checkpoint with folder `prefix`, pickle `pkl` and f32 storages.
fn ckpt(prefix: &str, pkl: &[u8], storages: &[(&str, Vec<u8>)], o: ZipOpts) -> Vec<u8> {
    let pkl_name = format!("{prefix}/data.pkl");
    let order_name = format!("{prefix}/byteorder");
    let names: Vec<String> = storages.iter().map(|(k, _)| format!("{prefix}/data/{k}")).collect();
    let mut entries = vec![e(&pkl_name, pkl), e(&order_name, b"little")];
    for ((_, d), n) in storages.iter().zip(&names) {
        entries.push(e(n, d));
    }
    zip(&entries, o)
}

fn read(bytes: &[u8]) -> Result<Vec<PthTensor>, PthError> {
    read_state_dict(bytes, Select::Auto, &PthLimits::default())
}

/// A pickle alone in an otherwise valid checkpoint, read with `limits`.
fn read_pickle_with(pkl: &[u8], limits: &PthLimits) -> Result<Vec<PthTensor>, PthError> {
    read_state_dict(&ckpt("archive", pkl, &[("0", f32s(&[1.0; 12]))], ZipOpts::default()), Select::Auto, limits)
}

fn read_pickle(pkl: &[u8]) -> Result<Vec<PthTensor>, PthError> {
    read_pickle_with(pkl, &PthLimits::default())
}

/// Runs `f`, asserting it does not hang: at most 10 s of this thread's CPU
/// time (a linear pass over these inputs takes well under one; the
/// quadratic or exponential pass this guards against takes hours). CPU
/// time, not wall time, so a loaded machine (CI beside other jobs, the
/// tests' own threads) cannot fail it: wall time measured 16 s for a pass
/// of a fraction of a second on a busy 2-core machine. Wall time where the
/// OS does not tell (no `/proc/thread-self/stat`).
fn quick<R>(what: &str, f: impl FnOnce() -> R) -> R {
    let (wall, cpu) = (Instant::now(), thread_cpu());
    let r = f();
    let spent = match (cpu, thread_cpu()) {
        (Some(a), Some(b)) => b.saturating_sub(a),
        _ => wall.elapsed(),
    };
    assert!(spent < Duration::from_secs(10), "{what} took {spent:?} of CPU");
    r
}

/// User + system CPU time of the calling thread (Linux `/proc/thread-self/stat`,
/// fields 14 and 15, in USER_HZ = 100 ticks a second).
fn thread_cpu() -> Option<Duration> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // the command name (field 2) may hold spaces and parentheses: count from the last ')'
    let mut fields = stat.get(stat.rfind(')')? + 1..)?.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some(Duration::from_millis(utime.checked_add(stime)?.checked_mul(10)?))
}

fn grid() -> Vec<u8> {
    f32s(&(0..12).map(|i| i as f32).collect::<Vec<_>>())
}

fn two_tensors() -> Vec<u8> {
    sd_pickle(&[
        T { name: "a", key: "0", numel: 12, offset: 0, size: &[3, 4], stride: &[4, 1] },
        T { name: "b", key: "0", numel: 12, offset: 1, size: &[2, 2], stride: &[1, 4] },
    ])
}

// ---------------------------------------------------------------- zip layouts

#[test]
fn handmade_checkpoint_any_folder_name() {
    let bytes = ckpt("my_ckpt_0011", &two_tensors(), &[("0", grid())], ZipOpts::default());
    let got = read(&bytes).unwrap();
    assert_eq!(got[0].shape, [3, 4]);
    assert_eq!(as_f32(&got[0]), (0..12).map(|i| i as f32).collect::<Vec<_>>());
    // b = storage[1:] viewed (2,2) with strides (1,4): [[1,5],[2,6]].
    assert_eq!((got[1].shape.as_slice(), as_f32(&got[1])), (&[2, 2][..], vec![1.0, 5.0, 2.0, 6.0]));
}

#[test]
fn zip64_records_and_extra_fields() {
    let plain = read(&ckpt("archive", &two_tensors(), &[("0", grid())], ZipOpts::default())).unwrap();
    for o in [
        ZipOpts { zip64_end: true, ..ZipOpts::default() },
        ZipOpts { zip64_end: true, zip64_extra: true, ..ZipOpts::default() },
        ZipOpts { zip64_end: true, comment: b"a trailing comment", ..ZipOpts::default() },
    ] {
        let got = read(&ckpt("archive", &two_tensors(), &[("0", grid())], o)).unwrap();
        assert_eq!(got, plain);
    }
    // ZIP64 extras without any ZIP64 end record: offsets are still resolved.
    let o = ZipOpts { zip64_extra: true, ..ZipOpts::default() };
    assert_eq!(read(&ckpt("archive", &two_tensors(), &[("0", grid())], o)).unwrap(), plain);
}

#[test]
fn zip64_record_disagreeing_with_the_classic_one_is_rejected() {
    let o = ZipOpts { zip64_end: true, disagree: true, ..ZipOpts::default() };
    let err = read(&ckpt("archive", &two_tensors(), &[("0", grid())], o)).unwrap_err();
    assert!(matches!(err, PthError::BadZip { .. }), "{err}");
}

#[test]
fn deflated_entries_read_as_stored_ones() {
    let pkl = two_tensors();
    let g = grid();
    let stored = read(&zip(&[e("archive/data.pkl", &pkl), e("archive/data/0", &g)], ZipOpts::default())).unwrap();
    for o in [ZipOpts::default(), ZipOpts { zip64_extra: true, zip64_end: true, ..ZipOpts::default() }] {
        let bytes = zip(&[deflated("archive/data.pkl", &pkl, None), deflated("archive/data/0", &g, None)], o);
        assert_eq!(read(&bytes).unwrap(), stored);
    }
}

#[test]
fn deflate_faults_and_zip_bombs_are_refused_within_their_caps() {
    let pkl = two_tensors();
    let g = grid();
    let with = |storage: Entry<'_>| zip(&[e("archive/data.pkl", &pkl), storage], ZipOpts::default());
    // Declared sizes that the stream does not inflate to.
    for declared in [g.len() as u32 - 4, g.len() as u32 + 4] {
        let err = read(&with(deflated("archive/data/0", &g, Some(declared)))).unwrap_err();
        assert!(
            matches!(&err, PthError::BadEntry { name, reason } if name == "archive/data/0" && reason.contains("declares")),
            "{err}"
        );
    }
    // A corrupt stream: the CRC of what it inflates to is checked too.
    let mut bad = zip(&[e("archive/data.pkl", &pkl), deflated("archive/data/0", &g, None)], ZipOpts::default());
    let body = miniz_oxide::deflate::compress_to_vec(&g, 6);
    let at = bad.windows(body.len()).position(|w| w == body.as_slice()).unwrap();
    bad[at + body.len() / 2] ^= 0x55;
    let err = read(&bad).unwrap_err();
    assert!(matches!(err, PthError::BadEntry { .. } | PthError::CrcMismatch { .. }), "{err}");
    // A zip bomb: 64 MiB of zeros deflate to about 64 KiB (ratio ~1000),
    // refused before anything is inflated; the caps are fields to raise.
    let zeros = vec![0u8; 64 << 20];
    let bomb = with(deflated("archive/data/0", &zeros, None));
    assert!(bomb.len() < 1 << 20, "{}", bomb.len());
    let err = quick("zip bomb", || read(&bomb).unwrap_err());
    assert_eq!(err, PthError::LimitExceeded { what: "max_inflate_ratio", limit: 256 });
    let mut limits = PthLimits::default();
    limits.max_inflated_bytes = 32 << 20;
    limits.max_inflate_ratio = 2000;
    let err = read_state_dict(&bomb, Select::Auto, &limits).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_inflated_bytes", limit: 32 << 20 });
    // Within raised caps it inflates (and then fails only because the
    // storage is not the 12 floats the pickle declares).
    limits.max_inflated_bytes = 128 << 20;
    let err = read_state_dict(&bomb, Select::Auto, &limits).unwrap_err();
    assert!(matches!(err, PthError::BadTensor { .. }), "{err}");
    // Small entries pass the ratio cap whatever their ratio.
    let small = vec![0u8; 4096];
    assert!(matches!(read(&with(deflated("archive/data/0", &small, None))).unwrap_err(), PthError::BadTensor { .. }));
}

#[test]
fn other_compression_methods_are_a_typed_error() {
    let pkl = two_tensors();
    let g = grid();
    let bzip2 = |name, data| Entry { name, data, method: 12, declared: None };
    let err = read(&zip(&[bzip2("archive/data.pkl", &pkl), e("archive/data/0", &g)], ZipOpts::default())).unwrap_err();
    assert_eq!(err, PthError::UnsupportedCompression { name: "archive/data.pkl".into(), method: 12 });
    assert!(err.to_string().contains("only stored (0) and deflated (8) entries are read"), "{err}");
    let err = read(&zip(&[e("archive/data.pkl", &pkl), bzip2("archive/data/0", &g)], ZipOpts::default())).unwrap_err();
    assert!(matches!(err, PthError::UnsupportedCompression { .. }), "{err}");
    // ...but one that is never referenced is never looked at.
    let bytes =
        zip(&[e("archive/data.pkl", &pkl), e("archive/data/0", &g), bzip2("archive/data/9", &g)], ZipOpts::default());
    assert!(read(&bytes).is_ok());
}

#[test]
fn lightning_and_compile_wrappers_are_stripped() {
    // {'state_dict': {'model._orig_mod.a': t, 'model._orig_mod.b': t}, 'epoch': 3}
    let mut p = P::new();
    p.dict().mark().str("epoch").int(3).str("state_dict").dict().mark();
    for name in ["model._orig_mod.a", "model._orig_mod.b"] {
        p.str(name).tensor("FloatStorage", "0", 12, 0, &[3, 4], &[4, 1]);
    }
    p.setitems().setitems().stop();
    let bytes = ckpt("archive", &p.bytes(), &[("0", grid())], ZipOpts::default());
    let sd = converters::source::read_pth(&bytes, &converters::SourceSelect::Auto, &PthLimits::default()).unwrap();
    let names: Vec<&str> = sd.tensors().iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, ["a", "b"]);
    assert_eq!(sd.stripped_prefix, "model._orig_mod.");
}

#[test]
fn archive_structure_errors() {
    let pkl = two_tensors();
    let g = grid();
    let dup = zip(&[e("archive/data.pkl", &pkl), e("archive/data/0", &g), e("archive/data/0", &g)], ZipOpts::default());
    assert!(matches!(read(&dup).unwrap_err(), PthError::BadEntry { .. }));
    let two = zip(&[e("a/data.pkl", &pkl), e("b/data.pkl", &pkl), e("a/data/0", &g)], ZipOpts::default());
    assert!(matches!(read(&two).unwrap_err(), PthError::BadZip { .. }));
    let none = zip(&[e("archive/data/0", &g), e("data.pkl", &pkl)], ZipOpts::default());
    assert!(matches!(read(&none).unwrap_err(), PthError::MissingEntry { .. }));
    let big = zip(
        &[e("archive/data.pkl", &pkl), e("archive/byteorder", b"big"), e("archive/data/0", &g)],
        ZipOpts::default(),
    );
    assert_eq!(read(&big).unwrap_err(), PthError::UnsupportedByteOrder { found: "big".into() });
    let missing = zip(&[e("archive/data.pkl", &pkl)], ZipOpts::default());
    assert_eq!(read(&missing).unwrap_err(), PthError::MissingStorage { key: "0".into() });
    assert_eq!(read(b"").unwrap_err(), PthError::NotAZip);
}

/// Offsets of the classic end record's fields in `bytes` (no comment).
fn eocd(bytes: &[u8]) -> usize {
    bytes.len() - 22
}

#[test]
fn lying_end_records_are_rejected_without_allocating() {
    let good = ckpt("archive", &two_tensors(), &[("0", grid())], ZipOpts::default());
    let at = eocd(&good);
    let patch = |field: usize, v: &[u8]| {
        let mut b = good.clone();
        b[at + field..at + field + v.len()].copy_from_slice(v);
        b
    };
    for (what, bytes) in [
        ("entry count 0xFFFF", patch(8, &[0xFF, 0xFF, 0xFF, 0xFF])),
        ("cd offset past the file", patch(16, &u32::MAX.to_le_bytes())),
        ("cd size past the file", patch(12, &u32::MAX.to_le_bytes())),
        ("multi-disk", patch(4, &[1, 0])),
    ] {
        let err = quick(what, || read(&bytes)).unwrap_err();
        assert!(matches!(err, PthError::BadZip { .. }), "{what}: {err}");
    }
    let mut limits = PthLimits::default();
    limits.max_file_entries = 2;
    let err = read_state_dict(&good, Select::Auto, &limits).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_file_entries", limit: 2 });
}

#[test]
fn every_truncation_and_corruption_of_a_zip64_archive_is_handled() {
    let o = ZipOpts { zip64_end: true, zip64_extra: true, ..ZipOpts::default() };
    let bytes = ckpt("archive", &two_tensors(), &[("0", grid())], o);
    for cut in 0..bytes.len() {
        assert!(read(&bytes[..cut]).is_err(), "cut at {cut} accepted");
    }
    let mut lax = PthLimits::default();
    lax.verify_crc32 = false;
    for i in 0..bytes.len() {
        for flip in [0x01u8, 0x80, 0xFF] {
            let mut b = bytes.clone();
            b[i] ^= flip;
            let _ = read_state_dict(&b, Select::Auto, &lax);
        }
    }
}

// ------------------------------------------------------------ hostile pickles

#[test]
fn every_truncation_of_the_pickle_inside_a_valid_zip_is_an_error() {
    let pkl = two_tensors();
    for cut in 0..pkl.len() {
        let bytes = ckpt("archive", &pkl[..cut], &[("0", grid())], ZipOpts::default());
        assert!(read(&bytes).is_err(), "pickle cut at {cut} accepted");
    }
}

#[test]
fn os_system_via_reduce_is_never_called() {
    // {'model': {'w': posix.system('...')}} and a tensor whose storage is
    // the result of a call.
    let mut p = P::new();
    p.dict().str("model").dict().str("w");
    p.global("posix", "system").str("touch /tmp/gaze_pth_pwned_marker_2").op(0x85).reduce();
    p.setitem().setitem().stop();
    let err = read_pickle(&p.bytes()).unwrap_err();
    assert!(
        matches!(&err, PthError::BadTensor { name, reason } if name == "w" && reason.contains("posix.system")),
        "{err}"
    );

    let mut p = P::new();
    p.dict().str("w").global("torch._utils", "_rebuild_tensor_v2").mark();
    p.global("os", "system").str("true").op(0x85).reduce();
    p.int(0).ints(&[1]).ints(&[1]).newfalse().dict().tuple().reduce().setitem().stop();
    let err = read_pickle(&p.bytes()).unwrap_err();
    assert!(matches!(&err, PthError::BadTensor { reason, .. } if reason.contains("not a storage")), "{err}");
    assert!(!std::path::Path::new("/tmp/gaze_pth_pwned_marker_2").exists());
}

#[test]
fn opaque_objects_elsewhere_are_inert() {
    // {'args': Namespace() with SETITEMS/APPENDS/BUILD applied, 'model': sd}
    let mut p = P::new();
    p.dict().mark().str("args").global("argparse", "Namespace").empty_tuple().op(0x81);
    p.mark().str("k").int(1).setitems();
    p.mark().int(1).op(b'e');
    p.dict().str("lr").int(3).setitem().op(b'b');
    p.str("model").dict().str("w").tensor("FloatStorage", "0", 12, 0, &[12], &[1]).setitem();
    p.setitems().stop();
    let got = read_pickle(&p.bytes()).unwrap();
    assert_eq!(got.len(), 1);
}

#[test]
fn strings_claiming_huge_lengths_fail_fast() {
    let huge = 1u64 << 60;
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("BINUNICODE8", [&[0x80, 4, 0x8d][..], &huge.to_le_bytes()].concat()),
        ("BINBYTES8", [&[0x80, 4, 0x8e][..], &huge.to_le_bytes()].concat()),
        ("BYTEARRAY8", [&[0x80, 5, 0x96][..], &u64::MAX.to_le_bytes()].concat()),
        ("BINUNICODE", vec![0x80, 2, b'X', 0xFF, 0xFF, 0xFF, 0xFF]),
        ("BINBYTES", vec![0x80, 3, b'B', 0xFF, 0xFF, 0xFF, 0x7F]),
        ("LONG4", vec![0x80, 2, 0x8b, 0xFF, 0xFF, 0xFF, 0x7F]),
        ("FRAME", [&[0x80, 4, 0x95][..], &huge.to_le_bytes()].concat()),
    ];
    for (what, pkl) in cases {
        let err = quick(what, || read_pickle(&pkl)).unwrap_err();
        assert!(matches!(err, PthError::Truncated { .. }), "{what}: {err}");
    }
    let err = read_pickle(&[0x80, 2, 0x8b, 0xFF, 0xFF, 0xFF, 0xFF]).unwrap_err();
    assert!(matches!(err, PthError::Pickle { .. }), "negative LONG4: {err}");
}

#[test]
fn deep_nesting_on_the_stack_hits_a_limit() {
    let mut p = P::new();
    for _ in 0..1_000_000 {
        p.list();
    }
    let err = quick("1M nested lists", || read_pickle(&p.bytes())).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_stack_depth", limit: 1 << 16 });

    let mut p = P::new();
    for _ in 0..1_000_000 {
        p.mark();
    }
    let err = quick("1M marks", || read_pickle(&p.bytes())).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_mark_depth", limit: 1 << 10 });

    // Nested tuples closed as they go: ((((...)))) a million deep.
    let mut p = P::new();
    p.empty_tuple();
    for _ in 0..1_000_000 {
        p.op(0x85);
    }
    p.stop();
    let err = quick("1M nested tuples", || read_pickle(&p.bytes())).unwrap_err();
    assert!(matches!(err, PthError::NotAStateDict { .. }), "{err}");
}

#[test]
fn deep_nesting_through_the_memo_neither_recurses_nor_overflows() {
    // L0 = []; L(i+1) = [L(i)] built with a constant-size stack, 1M deep,
    // then {'model': {'w': L_top}} and a self-containing list.
    let mut p = P::new();
    p.list().put(0);
    for i in 0..1_000_000u32 {
        p.op(b'0').list().get(i).op(b'a').put(i + 1);
    }
    p.op(b'0');
    p.dict().str("model").dict().str("w").get(1_000_000).setitem().setitem();
    p.stop();
    let err = quick("1M deep via memo", || read_pickle(&p.bytes())).unwrap_err();
    assert!(matches!(&err, PthError::BadTensor { name, .. } if name == "w"), "{err}");

    let mut p = P::new();
    p.dict().str("model").dict().str("w").list().put(0).get(0).op(b'a').setitem().setitem().stop();
    let err = read_pickle(&p.bytes()).unwrap_err();
    assert!(matches!(err, PthError::BadTensor { .. }), "cycle: {err}");

    // A dict containing itself under 'model'.
    let mut p = P::new();
    p.dict().put(0).str("model").get(0).setitem().stop();
    let err = read_pickle(&p.bytes()).unwrap_err();
    assert!(matches!(err, PthError::NotAStateDict { .. } | PthError::BadTensor { .. }), "{err}");
}

#[test]
fn memo_abuse() {
    let mut p = P::new();
    p.int(1);
    for i in 0..100u32 {
        p.put(i.wrapping_mul(0x9E37_79B9));
    }
    let mut limits = PthLimits::default();
    limits.max_memo = 50;
    assert_eq!(
        read_pickle_with(&p.bytes(), &limits).unwrap_err(),
        PthError::LimitExceeded { what: "max_memo", limit: 50 }
    );
    let err = read_pickle(&P::new().get(7).stop().bytes()).unwrap_err();
    assert!(matches!(err, PthError::Pickle { reason: "memo index not defined", .. }), "{err}");
    // Re-putting one index many times is not new memo entries.
    let mut p = P::new();
    p.int(1);
    for _ in 0..100 {
        p.put(u32::MAX);
    }
    p.stop();
    assert!(matches!(read_pickle_with(&p.bytes(), &limits).unwrap_err(), PthError::NotAStateDict { .. }));
}

#[test]
fn unsupported_and_malformed_opcodes() {
    for (op, code) in
        [("EXT1", 0x82u8), ("INST", b'i'), ("OBJ", b'o'), ("PERSID", b'P'), ("NEXT_BUFFER", 0x97), ("bogus", 0xFE)]
    {
        let mut p = P::new();
        p.dict().op(code).raw(b"xx\nyy\n").stop();
        let err = read_pickle(&p.bytes()).unwrap_err();
        assert_eq!(err, PthError::PickleOpcode { op: code, offset: 3 }, "{op}");
    }
    for (what, pkl) in [
        ("REDUCE on an empty stack", P::new().reduce().stop().bytes()),
        ("pop below a MARK", P::new().int(1).mark().op(0x85).stop().bytes()),
        ("SETITEMS without MARK", P::new().dict().setitems().stop().bytes()),
        ("odd SETITEMS", P::new().dict().mark().int(1).setitems().stop().bytes()),
        ("SETITEM on a list", P::new().list().int(1).int(2).setitem().stop().bytes()),
        ("APPEND to a dict", P::new().dict().int(1).op(b'a').stop().bytes()),
        ("STACK_GLOBAL on ints", P::new().int(1).int(2).op(0x93).stop().bytes()),
        ("protocol 9", vec![0x80, 9, b'.']),
        ("STOP on empty stack", P::new().stop().bytes()),
    ] {
        let err = read_pickle(&pkl).unwrap_err();
        assert!(matches!(err, PthError::Pickle { .. }), "{what}: {err}");
    }
    let err = read_pickle(&P::new().dict().bytes()).unwrap_err();
    assert!(matches!(err, PthError::Truncated { .. }), "no STOP: {err}");
}

#[test]
fn value_and_size_caps() {
    let mut limits = PthLimits::default();
    limits.max_values = 10;
    let err = read_pickle_with(&two_tensors(), &limits).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_values", limit: 10 });

    let mut limits = PthLimits::default();
    limits.max_pickle_bytes = 16;
    let err = read_pickle_with(&two_tensors(), &limits).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_pickle_bytes", limit: 16 });

    let mut limits = PthLimits::default();
    limits.max_tensors = 1;
    let err = read_pickle_with(&two_tensors(), &limits).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_tensors", limit: 1 });

    let mut limits = PthLimits::default();
    limits.max_total_bytes = 60;
    let err = read_pickle_with(&two_tensors(), &limits).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_total_bytes", limit: 60 });
}

// --------------------------------------------------------------- tensor views

fn one_tensor(numel: i64, offset: i64, size: &[i64], stride: &[i64]) -> Result<Vec<PthTensor>, PthError> {
    read_pickle(&sd_pickle(&[T { name: "w", key: "0", numel, offset, size, stride }]))
}

#[test]
fn views_escaping_their_storage_are_rejected() {
    for (what, r) in [
        ("offset past the end", one_tensor(12, 12, &[1], &[1])),
        ("last element past the end", one_tensor(12, 1, &[3, 4], &[4, 1])),
        ("stride past the end", one_tensor(12, 0, &[2], &[12])),
        ("stride overflow", one_tensor(12, 0, &[3], &[1 << 62])),
        ("negative stride", one_tensor(12, 0, &[2], &[-1])),
        ("negative offset", one_tensor(12, -1, &[2], &[1])),
        ("rank mismatch", one_tensor(12, 0, &[2, 2], &[1])),
        ("numel overflow", one_tensor(12, 0, &[1 << 40, 1 << 40, 1 << 40], &[0, 0, 0])),
        ("numel disagrees with the entry", one_tensor(10, 0, &[2], &[1])),
        ("numel huge", one_tensor(1 << 61, 0, &[2], &[1])),
    ] {
        let err = r.unwrap_err();
        assert!(matches!(err, PthError::BadTensor { .. }), "{what}: {err}");
    }
    // Empty views may sit at the very end; 0-d tensors take one element.
    assert_eq!(one_tensor(12, 12, &[0, 5], &[5, 1]).unwrap()[0].data.len(), 0);
    assert_eq!(as_f32(&one_tensor(12, 11, &[], &[]).unwrap()[0]), [1.0]);
}

#[test]
fn expanded_views_are_capped_before_allocation() {
    // 2^33 elements of stride 0 over one float: 32 GiB if materialised.
    let err = quick("huge expand", || one_tensor(12, 0, &[1 << 33], &[0])).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_tensor_bytes", limit: 4 << 30 });
    // A small expand is fine.
    assert_eq!(as_f32(&one_tensor(12, 3, &[2, 2], &[0, 1]).unwrap()[0]), [1.0; 4]);
}

#[test]
fn storage_types_and_state_dict_shapes() {
    // Unknown storage class in the state dict: typed error.
    let mut p = P::new();
    p.dict().str("w").tensor("ComplexFloatStorage", "0", 6, 0, &[6], &[1]).setitem().stop();
    let err = read_pickle(&p.bytes()).unwrap_err();
    assert_eq!(err, PthError::UnsupportedDtype { name: "w".into(), dtype: "torch.ComplexFloatStorage".into() });

    // ...but fine outside it (e.g. in optimizer state).
    let mut p = P::new();
    p.dict().mark().str("model").dict().str("w").tensor("FloatStorage", "0", 12, 0, &[12], &[1]).setitem();
    p.str("optimizer").dict().str("x").tensor("QInt8Storage", "1", 6, 0, &[6], &[1]).setitem();
    p.setitems().stop();
    assert_eq!(read_pickle(&p.bytes()).unwrap().len(), 1);

    // Duplicate keys, non-string keys, _extra_state.
    let mut p = P::new();
    p.dict().mark();
    p.str("w").tensor("FloatStorage", "0", 12, 0, &[1], &[1]);
    p.str("w").tensor("FloatStorage", "0", 12, 1, &[1], &[1]);
    p.setitems().stop();
    assert_eq!(read_pickle(&p.bytes()).unwrap_err(), PthError::DuplicateKey { key: "w".into() });

    let mut p = P::new();
    p.dict().str("model").dict().int(5).tensor("FloatStorage", "0", 12, 0, &[1], &[1]).setitem().setitem().stop();
    assert!(matches!(read_pickle(&p.bytes()).unwrap_err(), PthError::NotAStateDict { .. }));

    let mut p = P::new();
    p.dict().mark();
    p.str("module.w").tensor("FloatStorage", "0", 12, 0, &[1], &[1]);
    p.str("module.blk._extra_state").dict();
    p.setitems().stop();
    let got = read_pickle(&p.bytes()).unwrap();
    assert_eq!(got.iter().map(|t| t.name.as_str()).collect::<Vec<_>>(), ["w"]);
}

#[test]
fn tensor_subclass_wrapper_and_parameters() {
    // torch._tensor._rebuild_from_type_v2(_rebuild_tensor_v2, torch.Tensor, args, state)
    let mut p = P::new();
    p.dict().str("w").global("torch._tensor", "_rebuild_from_type_v2").mark();
    p.global("torch._utils", "_rebuild_tensor_v2").global("torch", "Tensor").mark();
    p.mark().str("storage").global("torch", "FloatStorage").str("0").str("cpu").int(12).tuple().persid();
    p.int(2).ints(&[2]).ints(&[1]).newfalse().dict().tuple();
    p.dict().tuple().reduce().setitem().stop();
    assert_eq!(as_f32(&read_pickle(&p.bytes()).unwrap()[0]), [1.0, 1.0]);

    // ...with an unknown subclass: opaque.
    let mut p = P::new();
    p.dict().str("w").global("torch._tensor", "_rebuild_from_type_v2").mark();
    p.global("torch._utils", "_rebuild_tensor_v2").global("evil", "Tensor").mark();
    p.mark().str("storage").global("torch", "FloatStorage").str("0").str("cpu").int(12).tuple().persid();
    p.int(2).ints(&[2]).ints(&[1]).newfalse().dict().tuple();
    p.dict().tuple().reduce().setitem().stop();
    let err = read_pickle(&p.bytes()).unwrap_err();
    assert!(matches!(&err, PthError::BadTensor { reason, .. } if reason.contains("evil.Tensor")), "{err}");

    // _rebuild_parameter(tensor, requires_grad, hooks)
    let mut p = P::new();
    p.dict().str("w").global("torch._utils", "_rebuild_parameter").mark();
    p.tensor("FloatStorage", "0", 12, 4, &[3], &[2]).newfalse().dict().tuple().reduce();
    p.setitem().stop();
    assert_eq!(as_f32(&read_pickle(&p.bytes()).unwrap()[0]), [1.0; 3]);
}

#[test]
fn memo_replays_cannot_amplify_memory() {
    // One 64-dim rebuild call memoised, then REDUCE-d two million times
    // through BINGETs (8 pickle bytes per tensor of 1 KiB of shape data).
    let dims = vec![1i64; 64];
    let mut p = P::new();
    p.global("torch._utils", "_rebuild_tensor_v2").put(0).op(b'0');
    p.mark().mark().str("storage").global("torch", "FloatStorage").str("0").str("cpu").int(12).tuple().persid();
    p.int(0).ints(&dims).ints(&dims).newfalse().dict().tuple().put(1).op(b'0');
    for _ in 0..2_000_000 {
        p.get(0).get(1).reduce().op(b'0');
    }
    p.dict().stop();
    let err = quick("memo replay", || read_pickle(&p.bytes())).unwrap_err();
    assert_eq!(err, PthError::LimitExceeded { what: "max_values", limit: 1 << 22 });
}

#[test]
fn error_messages_do_not_copy_huge_keys() {
    let long = "k".repeat(1 << 20);
    let mut p = P::new();
    p.dict().str(&long).put(0).int(1).setitem();
    for _ in 0..63 {
        p.get(0).int(1).setitem();
    }
    p.stop();
    let bytes = ckpt("archive", &p.bytes(), &[], ZipOpts::default());
    match read_state_dict(&bytes, Select::Key("teacher".into()), &PthLimits::default()).unwrap_err() {
        PthError::SelectKeyMissing { available, .. } => {
            assert_eq!(available.len(), 64);
            assert!(available.iter().all(|k| k.len() <= 203), "keys are clipped");
        }
        e => panic!("{e}"),
    }
}
