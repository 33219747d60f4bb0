//! Prepacked weight files (issue 17): a model read in place from a
//! prepacked file computes bit for bit what the plain file's model
//! computes, on every golden case (tiny and full size, f32 and f16, with
//! and without Winograd filters), every stage included; and a hostile
//! prepacked file (every offset, length, alignment and layout field
//! mutated) is a typed `LoadError`, never a panic.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: failures should stop with their message

use engine_core::format::packed::{Layout, META_LAYOUT};
use engine_core::format::WeightDtype;
use engine_core::{LoadError, LoadOptions, Model, Workspace};
use golden_tests::engine_check::{convert_case_as, run, write_full_source, Captured, FramePixels};
use golden_tests::fixtures::{list_cases, Case, Suite};

/// `bytes` copied to a 64-byte boundary plus `shift` (a `Vec<u8>` from
/// the allocator has no such guarantee).
struct Aligned {
    buf: Vec<u8>,
    start: usize,
    len: usize,
}

impl Aligned {
    fn new(bytes: &[u8], shift: usize) -> Self {
        let mut buf = vec![0u8; bytes.len() + shift + 128];
        let start = buf.as_ptr().align_offset(64) + shift;
        buf[start..start + bytes.len()].copy_from_slice(bytes);
        Self { buf, start, len: bytes.len() }
    }
    fn bytes(&self) -> &[u8] {
        &self.buf[self.start..self.start + self.len]
    }
}

/// Every stage and output of one frame, as bits.
fn outputs(model: &Model<'_>, frame: &str) -> Vec<(String, Vec<u64>)> {
    let mut ws = Workspace::new(model);
    let px = FramePixels::load(&Case::frame_png_path(frame, None).unwrap()).unwrap();
    let got = run(model, &mut ws, &px.frame(), None).unwrap();
    let mut v: Vec<(String, Vec<u64>)> = got
        .stages
        .into_iter()
        .map(|(k, c)| {
            let bits = match c {
                Captured::F32(_, d) => d.iter().map(|x| u64::from(x.to_bits())).collect(),
                Captured::I64(_, d) => d.iter().map(|&x| x as u64).collect(),
            };
            (k, bits)
        })
        .collect();
    let out = engine_core::infer(model, &mut ws, &px.frame()).unwrap();
    let dets = out.detections.iter().flat_map(|d| {
        [u64::from(d.score.to_bits()), u64::from(d.label)].into_iter().chain(d.bbox.map(|b| u64::from(b.to_bits())))
    });
    v.push(("detections".into(), dets.collect()));
    v.push(("priority_map".into(), out.priority_map.unwrap_or(&[]).iter().map(|x| u64::from(x.to_bits())).collect()));
    v
}

/// The plain file and its prepacked form give the same bits on every frame
/// of the case; returns the packed file.
fn check_identical(case: &Case, plain: &[u8], winograd: bool) -> Vec<u8> {
    let packed = converters::prepack(plain, winograd).unwrap();
    let a = Aligned::new(&packed, 0);
    let opts = LoadOptions { winograd };
    let pm = Model::from_bytes_with(a.bytes(), &opts).unwrap();
    let qm = Model::from_bytes_with(plain, &opts).unwrap();
    assert!(pm.is_prepacked() && !qm.is_prepacked());
    assert_eq!(pm.config(), qm.config());
    assert_eq!(pm.winograd_bytes(), qm.winograd_bytes(), "{}: Winograd filters differ", case.name);
    assert_eq!(Workspace::required_bytes(&pm, 1), Workspace::required_bytes(&qm, 1));
    for frame in case.frames().unwrap() {
        let (p, q) = (outputs(&pm, &frame), outputs(&qm, &frame));
        assert_eq!(p.len(), q.len());
        for ((kp, vp), (kq, vq)) in p.iter().zip(&q) {
            assert_eq!(kp, kq);
            assert!(vp == vq, "{} {frame} winograd={winograd}: stage `{kp}` differs (prepacked vs plain)", case.name);
        }
    }
    packed
}

#[test]
fn tiny_cases_prepacked_are_bit_identical_to_plain() {
    let cases = list_cases(Suite::Tiny).unwrap();
    assert!(cases.len() >= 6);
    for case in &cases {
        for dtype in [WeightDtype::F32, WeightDtype::F16] {
            let plain = convert_case_as(case, &case.model_safetensors_path(), dtype).unwrap();
            for winograd in [true, false] {
                check_identical(case, &plain, winograd);
            }
        }
    }
}

#[test]
fn full_size_case_prepacked_is_bit_identical_to_plain() {
    let cases = list_cases(Suite::Full).unwrap();
    assert!(!cases.is_empty());
    for case in &cases {
        let dir = std::env::temp_dir().join(format!("gaze-prepacked-{}", std::process::id()));
        let path = dir.join(format!("{}.safetensors", case.name));
        write_full_source(case, &path).unwrap();
        for dtype in [WeightDtype::F32, WeightDtype::F16] {
            let plain = convert_case_as(case, &path, dtype).unwrap();
            let packed = check_identical(case, &plain, true);
            if dtype == WeightDtype::F32 {
                // The paper-size model has Winograd filters (128- and
                // 256-channel 3x3s) in the prepacked file.
                let (_, meta) = safetensors::SafeTensors::read_metadata(&packed).unwrap();
                let l = meta.metadata().as_ref().unwrap().get(META_LAYOUT).unwrap();
                let mut l = serde_json::from_str::<serde_json::Value>(l).unwrap();
                assert!(!l["winograd_tensors"].as_array().unwrap().is_empty());
                // Claiming no Winograd filters while listing them: a layout
                // error.
                l["winograd"] = false.into();
                assert!(matches!(Layout::check(&l.to_string(), pm_config(&packed)), Err(LoadError::Layout { .. })));
            }
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}

/// The configuration of a prepacked file.
fn pm_config(packed: &[u8]) -> &'static engine_core::format::ModelConfig {
    let a = Aligned::new(packed, 0);
    let cfg = Model::from_bytes(a.bytes()).unwrap().config().clone();
    Box::leak(Box::new(cfg))
}

/// A tiny prepacked file (M4: every module; f32 with Winograd off for the
/// tiny widths, and f16 for the scales).
fn tiny_packed(dtype: WeightDtype) -> Vec<u8> {
    let case = list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == "tiny_m4").unwrap();
    let plain = convert_case_as(&case, &case.model_safetensors_path(), dtype).unwrap();
    converters::prepack(&plain, true).unwrap()
}

fn load(bytes: &[u8]) -> Result<(), LoadError> {
    let a = Aligned::new(bytes, 0);
    Model::from_bytes(a.bytes()).map(|_| ())
}

/// The file's header JSON and where its data starts.
fn header(bytes: &[u8]) -> (serde_json::Map<String, serde_json::Value>, usize) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let v: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (v.as_object().unwrap().clone(), 8 + n)
}

/// The file with its header replaced (data kept; the header padded with
/// spaces to keep the data 64-byte aligned).
fn with_header(bytes: &[u8], h: &serde_json::Map<String, serde_json::Value>) -> Vec<u8> {
    // `__metadata__` first, then the entries in the order of their data
    // (what the prepacked layout prescribes; serde_json's map would sort
    // the names).
    let mut entries: Vec<(&String, &serde_json::Value)> = h.iter().filter(|(k, _)| *k != "__metadata__").collect();
    entries.sort_by_key(|(_, t)| t["data_offsets"][0].as_u64());
    let mut json = String::from("{");
    if let Some(m) = h.get("__metadata__") {
        json += &format!("\"__metadata__\":{m}");
    }
    for (k, t) in entries {
        if json.len() > 1 {
            json.push(',');
        }
        json += &format!("{}:{t}", serde_json::Value::String(k.clone()));
    }
    json.push('}');
    json_file(bytes, json)
}

/// `json` as the header of a file with `bytes`' data.
fn json_file(bytes: &[u8], mut json: String) -> Vec<u8> {
    let (_, data) = header(bytes);
    while !(json.len() + 8).is_multiple_of(64) {
        json.push(' ');
    }
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(json.as_bytes());
    out.extend_from_slice(&bytes[data..]);
    out
}

fn layout_of(h: &serde_json::Map<String, serde_json::Value>) -> serde_json::Value {
    serde_json::from_str(h["__metadata__"][META_LAYOUT].as_str().unwrap()).unwrap()
}

fn set_layout(h: &mut serde_json::Map<String, serde_json::Value>, l: &serde_json::Value) {
    h.get_mut("__metadata__").unwrap().as_object_mut().unwrap()[META_LAYOUT] =
        serde_json::Value::String(serde_json::to_string(l).unwrap());
}

/// (name, start, end) of every tensor, in data order.
fn tensors(h: &serde_json::Map<String, serde_json::Value>) -> Vec<(String, usize, usize)> {
    let mut v: Vec<(String, usize, usize)> = h
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .map(|(k, t)| {
            let o = t["data_offsets"].as_array().unwrap();
            (k.clone(), o[0].as_u64().unwrap() as usize, o[1].as_u64().unwrap() as usize)
        })
        .collect();
    v.sort_by_key(|t| t.1);
    v
}

#[test]
fn prepacked_files_are_aligned_and_load_only_from_aligned_bytes() {
    for dtype in [WeightDtype::F32, WeightDtype::F16] {
        let p = tiny_packed(dtype);
        let (h, data) = header(&p);
        assert_eq!(data % 64, 0, "data section not 64-byte aligned in the file");
        for (name, start, _) in tensors(&h) {
            assert_eq!(start % 64, 0, "{name} starts off the 64-byte grid");
        }
        load(&p).unwrap();
        // Off the boundary by any of 1..64 bytes: a typed error naming a
        // tensor, never a silent copy.
        for shift in [1, 2, 4, 8, 16, 32, 60] {
            let a = Aligned::new(&p, shift);
            let e = Model::from_bytes(a.bytes()).unwrap_err();
            assert!(matches!(e, LoadError::Misaligned { align: 64, .. }), "shift {shift}: {e:?}");
        }
        // A prepacked file cannot be made an owned model by copying.
        let a = Aligned::new(&p, 0);
        assert!(matches!(Model::from_plain_bytes(a.bytes(), &LoadOptions::default()), Err(LoadError::Layout { .. })));
    }
}

#[test]
fn mutated_layout_fields_are_typed_errors() {
    let p = tiny_packed(WeightDtype::F32);
    let (h, _) = header(&p);
    // The header rewritten unchanged loads (the mutations below are then
    // what fails).
    load(&with_header(&p, &h)).unwrap();
    let good = layout_of(&h);
    let muts: Vec<(&str, serde_json::Value)> = vec![
        ("version", 1.into()),
        ("version", 3.into()),
        ("version", 0.into()),
        ("mr", 8.into()),
        ("nr", 8.into()),
        ("align", 32.into()),
        ("align", 4096.into()),
        ("winograd_tile", serde_json::json!([4, 3])),
        ("dtype", "f16".into()),
        ("winograd_tensors", serde_json::json!(["backbone.0.body.conv1.weight"])),
        ("mr", "six".into()),
    ];
    for (field, v) in muts {
        let mut l = good.clone();
        l[field] = v.clone();
        let mut h2 = h.clone();
        set_layout(&mut h2, &l);
        let e = load(&with_header(&p, &h2)).unwrap_err();
        assert!(matches!(e, LoadError::Layout { .. }), "{field} = {v}: {e:?}");
    }
    // A field missing, one added, the layout not JSON.
    for bad in ["{}", "{\"version\":1}", "[1]", "not json"] {
        let mut h2 = h.clone();
        h2.get_mut("__metadata__").unwrap().as_object_mut().unwrap()[META_LAYOUT] = bad.into();
        assert!(matches!(load(&with_header(&p, &h2)), Err(LoadError::Layout { .. })), "{bad}");
    }
    let mut l = good.clone();
    l.as_object_mut().unwrap().insert("pad".into(), 0.into());
    let mut h2 = h.clone();
    set_layout(&mut h2, &l);
    assert!(matches!(load(&with_header(&p, &h2)), Err(LoadError::Layout { .. })));
    // f16 exponents do not belong in a prepacked file.
    let mut h2 = h.clone();
    h2.get_mut("__metadata__").unwrap().as_object_mut().unwrap().insert("gaze_detr.f16_exponents".into(), "[]".into());
    assert!(matches!(load(&with_header(&p, &h2)), Err(LoadError::Metadata { .. })));
}

#[test]
fn mutated_tensor_entries_are_typed_errors() {
    for dtype in [WeightDtype::F32, WeightDtype::F16] {
        let p = tiny_packed(dtype);
        let (h, data) = header(&p);
        let ts = tensors(&h);
        assert!(ts.len() > 100);
        load(&with_header(&p, &h)).unwrap();
        // Every tensor: its shape one element longer / shorter, its dtype
        // changed, its offsets moved by 4 bytes (contiguity or alignment),
        // its entry removed, renamed.
        for (name, start, end) in &ts {
            let elem = if h[name]["dtype"] == "F16" { 2 } else { 4 };
            let n = (end - start) / elem;
            let mut cases: Vec<serde_json::Map<String, serde_json::Value>> = Vec::new();
            for shape in [serde_json::json!([n + 1]), serde_json::json!([n - 1]), serde_json::json!([1, n])] {
                let mut h2 = h.clone();
                h2[name]["shape"] = shape;
                cases.push(h2);
            }
            let mut h2 = h.clone();
            h2[name]["dtype"] = if elem == 2 { "BF16".into() } else { "I32".into() };
            cases.push(h2);
            let mut h2 = h.clone();
            h2[name]["data_offsets"] = serde_json::json!([start + 4, end + 4]);
            cases.push(h2);
            let mut h2 = h.clone();
            h2.remove(name);
            cases.push(h2);
            let mut h2 = h.clone();
            let t = h2.remove(name).unwrap();
            h2.insert(format!("{name}.x"), t);
            cases.push(h2);
            for (i, h2) in cases.iter().enumerate() {
                let e = load(&with_header(&p, h2));
                assert!(e.is_err(), "{name} mutation {i} loaded");
            }
        }
        // Two tensors' entries swapped (data of the wrong size and kind).
        let (a, b) = (&ts[0].0, &ts[1].0);
        let mut h2 = h.clone();
        let (ta, tb) = (h2[a].clone(), h2[b].clone());
        h2[a] = tb;
        h2[b] = ta;
        assert!(load(&with_header(&p, &h2)).is_err());
        // An extra tensor, however small: never ignored.
        let mut h2 = h.clone();
        let last = ts.last().unwrap().2;
        h2.insert(
            "__pad__".into(),
            serde_json::json!({"dtype": "U8", "shape": [64], "data_offsets": [last, last + 64]}),
        );
        let mut f = with_header(&p, &h2);
        f.extend_from_slice(&[0; 64]);
        assert!(matches!(load(&f), Err(LoadError::UnexpectedTensor { .. })), "{:?}", load(&f));
        // Non-zero padding, a NaN, a factor that is not a power of two.
        let pad_tensor = ts.iter().find(|(n, s, e)| {
            n.ends_with(".bias") && (e - s) > 4 && {
                let w = &p[data + s..data + e];
                w[w.len() - 4..] == [0, 0, 0, 0]
            }
        });
        if let Some((name, _, e)) = pad_tensor {
            let mut f = p.clone();
            f[data + e - 1] = 1;
            let r = load(&f);
            assert!(matches!(&r, Err(LoadError::Padding { .. }) | Err(LoadError::NonFinite { .. })), "{name}: {r:?}");
        }
        let (name, s, _) = ts.iter().find(|t| t.0.ends_with(".packed")).unwrap();
        let mut f = p.clone();
        if dtype == WeightDtype::F16 {
            f[data + s..data + s + 2].copy_from_slice(&0x7e00u16.to_le_bytes());
        } else {
            f[data + s..data + s + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
        assert!(matches!(load(&f), Err(LoadError::NonFinite { .. })), "{name}");
        if dtype == WeightDtype::F16 {
            let (name, s, _) = ts.iter().find(|t| t.0.ends_with(".scales")).unwrap();
            for bad in [3.0f32, 0.0, 2f32.powi(-60), -1.0] {
                let mut f = p.clone();
                f[data + s..data + s + 4].copy_from_slice(&bad.to_le_bytes());
                assert!(matches!(load(&f), Err(LoadError::Layout { .. })), "{name} = {bad}");
            }
        }
        // Cut anywhere: an error.
        for cut in (0..p.len()).step_by(p.len() / 97 + 1) {
            assert!(load(&p[..cut]).is_err(), "cut at {cut} loaded");
        }
    }
}

/// Layout version 2: the header lists the tensors in the rule's order and
/// their data follows in that order, which lets the loader read the file
/// in one pass without an allocator. A header in another order (version
/// 1's sorted names, two entries swapped with their data kept) is a typed
/// error naming what is out of place.
#[test]
fn header_order_is_the_rule_order() {
    let p = tiny_packed(WeightDtype::F32);
    let (h, _) = header(&p);
    let ts = tensors(&h);
    // The writer's header: __metadata__, then every tensor in data order.
    let raw = std::str::from_utf8(&p[8..header(&p).1]).unwrap();
    let mut at = raw.find("\"__metadata__\"").unwrap();
    assert!(at < raw.find(&format!("\"{}\"", ts[0].0)).unwrap());
    for (name, _, _) in &ts {
        let i = raw.find(&format!("\"{name}\":")).unwrap();
        assert!(i > at, "{name} listed out of data order");
        at = i;
    }
    // Sorted by name (serde_json's map): data no longer in header order.
    let sorted = json_file(&p, serde_json::to_string(&h).unwrap());
    assert!(matches!(load(&sorted), Err(LoadError::Layout { .. })), "{:?}", load(&sorted));
    // Two neighbours listed swapped, each keeping its data: out of order.
    let mut json = String::from("{");
    json += &format!("\"__metadata__\":{}", h["__metadata__"]);
    let mut order: Vec<&String> = ts.iter().map(|t| &t.0).collect();
    order.swap(10, 11);
    for k in order {
        json += &format!(",{}:{}", serde_json::Value::String(k.clone()), h[k]);
    }
    json.push('}');
    assert!(matches!(load(&json_file(&p, json)), Err(LoadError::Layout { .. })));
    // Two neighbours' names swapped (entries in data order): each name is
    // now where the rule expects the other, a missing-tensor error.
    let mut h2 = h.clone();
    let (a, b) = (ts[10].0.clone(), ts[11].0.clone());
    let (ta, tb) = (h2[&a].clone(), h2[&b].clone());
    h2[&a] = tb;
    h2[&b] = ta;
    let r = load(&with_header(&p, &h2));
    assert!(matches!(&r, Err(LoadError::MissingTensor { .. }) | Err(LoadError::Shape { .. })), "{r:?}");
}

/// The configuration every committed converted file carries is read the
/// same by the allocation-free parser the loader uses (`serde-json-core`)
/// as by serde_json (what the converter wrote it with).
#[test]
fn config_metadata_parses_alike_without_an_allocator() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut n = 0;
    let mut dirs = vec![root.join("engine-std/assets"), root.join("golden-tests/data"), root.join("fuzz/seeds")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let path = e.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
                continue;
            }
            if path.extension().is_none_or(|x| x != "safetensors") {
                continue;
            }
            let bytes = std::fs::read(&path).unwrap();
            let Ok((_, meta)) = safetensors::SafeTensors::read_metadata(&bytes) else { continue };
            let Some(cfg) = meta.metadata().as_ref().and_then(|m| m.get(engine_core::format::META_CONFIG)) else {
                continue;
            };
            let want: engine_core::format::ModelConfig = serde_json::from_str(cfg).unwrap();
            let got = engine_core::format::parse_config(cfg).unwrap();
            assert_eq!(got, want, "{}", path.display());
            // Bitwise for the floats (PartialEq would let -0 == 0 pass).
            assert_eq!(format!("{got:?}"), format!("{want:?}"));
            n += 1;
        }
    }
    assert!(n >= 10, "only {n} converted files found");
}

#[test]
fn converter_writes_packed_files_with_layout_packed() {
    // `--layout packed` of the library: the same file as prepacking the
    // plain conversion.
    let case = list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == "tiny_m2").unwrap();
    let src = std::fs::read(case.model_safetensors_path()).unwrap();
    let mut opts = converters::ConvertOptions {
        input_size: [64, 64],
        nheads: Some(4),
        num_select: 40,
        gn_groups: 8,
        ..converters::ConvertOptions::default()
    };
    let plain = converters::convert(&src, converters::InputKind::Safetensors, &opts).unwrap().bytes;
    opts.layout = converters::WeightLayout::Packed { winograd: true };
    let packed = converters::convert(&src, converters::InputKind::Safetensors, &opts).unwrap().bytes;
    assert_eq!(packed, converters::prepack(&plain, true).unwrap());
    assert!(packed != plain);
    // Prepacking a prepacked file is refused.
    assert!(converters::prepack(&packed, true).is_err());
}

/// The README's firmware pattern: `include_bytes!` gives no alignment, a
/// `#[repr(align(64))]` wrapper does; the model borrows the static bytes.
#[repr(C, align(64))]
struct Align64<Bytes: ?Sized>(Bytes);
static SEED: &Align64<[u8]> = &Align64(*include_bytes!("../../fuzz/seeds/prepacked/m4_f32.safetensors"));

#[test]
fn include_bytes_in_an_aligned_wrapper_loads_in_place() {
    let model: Model<'static> = Model::from_bytes(&SEED.0).unwrap();
    assert!(model.is_prepacked());
    let need = Workspace::required_bytes(&model, 1);
    let mut region = vec![0u8; need];
    let mut ws = Workspace::in_buffer(&model, 1, &mut region).unwrap();
    let px = [97u8; 16 * 12];
    let frame = engine_core::Frame { width: 16, height: 12, pixels: engine_core::Pixels::Gray8(&px) };
    engine_core::infer(&model, &mut ws, &frame).unwrap();
}
