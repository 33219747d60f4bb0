//! Bad input to the engine gives a typed error, never a panic (issue 4):
//! frames of the wrong size or zero size or too large, corrupt or missing
//! metadata, a newer format version, truncated data, wrong shapes and
//! dtypes, missing and extra tensors, non-finite weights, random byte flips.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests: failures should stop with their message

use std::collections::BTreeMap;

use engine_core::format::{META_CONFIG, META_F16_EXPONENTS, META_FORMAT};
use engine_core::{infer, Frame, InferError, LoadError, Model, Pixels, Workspace};
use golden_tests::engine_check::convert_case;
use golden_tests::fixtures::{list_cases, Suite};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

fn tiny_file() -> Vec<u8> {
    let c = list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == "tiny_m4").unwrap();
    convert_case(&c, &c.model_safetensors_path()).unwrap()
}

/// Rebuild a converted file with `edit` applied to its tensors / metadata.
fn rebuild(
    bytes: &[u8],
    edit: impl FnOnce(&mut BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>, &mut BTreeMap<String, String>),
) -> Vec<u8> {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let (_, meta) = SafeTensors::read_metadata(bytes).unwrap();
    let mut md: BTreeMap<String, String> = meta.metadata().clone().unwrap().into_iter().collect();
    let mut t: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> =
        st.tensors().into_iter().map(|(n, v)| (n, (v.dtype(), v.shape().to_vec(), v.data().to_vec()))).collect();
    edit(&mut t, &mut md);
    let views: Vec<(String, TensorView<'_>)> =
        t.iter().map(|(n, (d, s, b))| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(md.into_iter().collect())).unwrap()
}

fn load_err(bytes: &[u8]) -> LoadError {
    match Model::from_bytes(bytes) {
        Ok(_) => panic!("a bad file loaded"),
        Err(e) => {
            assert!(!e.to_string().is_empty());
            e
        }
    }
}

#[test]
fn truncated_files_are_rejected_at_every_cut() {
    let f = tiny_file();
    // Every cut in the header region, then a stride through the data.
    let header = usize::try_from(u64::from_le_bytes(f[..8].try_into().unwrap())).unwrap() + 8;
    let cuts: Vec<usize> = (0..header + 64).chain((header..f.len()).step_by(997)).collect();
    for cut in cuts {
        if cut >= f.len() {
            continue;
        }
        let e = load_err(&f[..cut]);
        assert!(matches!(e, LoadError::Safetensors { .. } | LoadError::Limit { .. }), "cut {cut}: {e}");
    }
    assert!(Model::from_bytes(&f).is_ok());
}

#[test]
fn metadata_problems_are_typed_errors() {
    let f = tiny_file();
    let e = load_err(&rebuild(&f, |_, md| {
        md.remove(META_CONFIG);
    }));
    assert!(matches!(e, LoadError::Metadata { .. }), "{e}");
    let e = load_err(&rebuild(&f, |_, md| {
        md.insert(META_FORMAT.into(), "something-else".into());
    }));
    assert!(matches!(e, LoadError::Metadata { .. }), "{e}");
    let e = load_err(&rebuild(&f, |_, md| {
        md.insert(META_CONFIG.into(), "{not json".into());
    }));
    assert!(matches!(e, LoadError::Metadata { .. }), "{e}");
    // A file from a newer format version.
    let e = load_err(&rebuild(&f, |_, md| {
        let c = md.get_mut(META_CONFIG).unwrap();
        *c = c.replace("\"format_version\":1", "\"format_version\":2");
    }));
    assert!(matches!(e, LoadError::Version { found: 2, supported: 1 }), "{e}");
    // Sizes beyond the caps and broken structure.
    let e = load_err(&rebuild(&f, |_, md| {
        let c = md.get_mut(META_CONFIG).unwrap();
        *c = c.replace("\"num_queries\":50", "\"num_queries\":100000000");
    }));
    assert!(matches!(e, LoadError::Limit { what: "num_queries", .. }), "{e}");
    let e = load_err(&rebuild(&f, |_, md| {
        let c = md.get_mut(META_CONFIG).unwrap();
        *c = c.replace("\"nheads\":4", "\"nheads\":5");
    }));
    assert!(matches!(e, LoadError::Config { .. }), "{e}");
}

#[test]
fn tensor_problems_are_typed_errors() {
    let f = tiny_file();
    let name = "transformer.level_embed".to_string();
    let e = load_err(&rebuild(&f, |t, _| {
        t.remove(&name);
    }));
    assert!(matches!(&e, LoadError::MissingTensor { name: n } if n.as_str() == name), "{e}");
    let e = load_err(&rebuild(&f, |t, _| {
        t.insert("label_enc.weight".into(), (Dtype::F32, vec![1], vec![0; 4]));
    }));
    assert!(matches!(e, LoadError::UnexpectedTensor { .. }), "{e}");
    let e = load_err(&rebuild(&f, |t, _| {
        let v = t.get_mut(&name).unwrap();
        v.1 = vec![v.1.iter().product()];
    }));
    assert!(matches!(e, LoadError::Shape { .. }), "{e}");
    let e = load_err(&rebuild(&f, |t, _| {
        let v = t.get_mut(&name).unwrap();
        v.0 = Dtype::I32;
    }));
    assert!(matches!(e, LoadError::DType { .. }), "{e}");
    let e = load_err(&rebuild(&f, |t, _| {
        let v = t.get_mut(&name).unwrap();
        v.2[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    }));
    assert!(matches!(e, LoadError::NonFinite { .. }), "{e}");
}

#[test]
fn byte_flips_never_panic() {
    let f = tiny_file();
    let header = usize::try_from(u64::from_le_bytes(f[..8].try_into().unwrap())).unwrap() + 8;
    // Every header byte flipped, then a sample of data bytes.
    let positions: Vec<usize> = (0..header).chain((header..f.len()).step_by(4099)).collect();
    for pos in positions {
        let mut g = f.clone();
        g[pos] ^= 0x5a;
        if let Ok(m) = Model::from_bytes(&g) {
            // A flip inside weight data can yield a valid (different) model:
            // it must still run without panicking.
            let mut ws = Workspace::new(&m);
            let pixels = vec![7u8; 40 * 30];
            let r = infer(&m, &mut ws, &Frame { width: 40, height: 30, pixels: Pixels::Gray8(&pixels) });
            assert!(r.is_ok(), "flip at {pos}: {:?}", r.err());
        };
    }
}

#[test]
fn bad_frames_are_typed_errors() {
    let f = tiny_file();
    let m = Model::from_bytes(&f).unwrap();
    let mut ws = Workspace::new(&m);
    let px = vec![0u8; 12];
    let e = infer(&m, &mut ws, &Frame { width: 0, height: 4, pixels: Pixels::Gray8(&[]) }).unwrap_err();
    assert_eq!(e, InferError::EmptyFrame);
    let e = infer(&m, &mut ws, &Frame { width: 4, height: 0, pixels: Pixels::Gray8(&[]) }).unwrap_err();
    assert_eq!(e, InferError::EmptyFrame);
    // Wrong pixel format: RGB declared, gray-sized buffer.
    let e = infer(&m, &mut ws, &Frame { width: 4, height: 3, pixels: Pixels::Rgb8(&px) }).unwrap_err();
    assert_eq!(e, InferError::FrameSize { expected: 36, found: 12 });
    let e = infer(&m, &mut ws, &Frame { width: 5, height: 3, pixels: Pixels::Gray8(&px) }).unwrap_err();
    assert_eq!(e, InferError::FrameSize { expected: 15, found: 12 });
    // Huge frame dimensions are refused before anything is read.
    let e = infer(&m, &mut ws, &Frame { width: 1 << 40, height: 1 << 40, pixels: Pixels::Gray16(&[]) }).unwrap_err();
    assert!(matches!(e, InferError::FrameTooLarge { .. }), "{e}");
    // A workspace planned for another model.
    let c = list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == "tiny_m0").unwrap();
    let other_bytes = convert_case(&c, &c.model_safetensors_path()).unwrap();
    let other = Model::from_bytes(&other_bytes).unwrap();
    let e = infer(&other, &mut ws, &Frame { width: 4, height: 3, pixels: Pixels::Gray8(&px) }).unwrap_err();
    assert_eq!(e, InferError::WorkspaceMismatch);
    // One-pixel and extreme-aspect frames work.
    assert!(infer(&m, &mut ws, &Frame { width: 1, height: 1, pixels: Pixels::Gray8(&[200]) }).is_ok());
    let tall = vec![9u16; 3 * 2000];
    assert!(infer(&m, &mut ws, &Frame { width: 3, height: 2000, pixels: Pixels::Gray16(&tall) }).is_ok());
}

/// f16 files (issue 7): one dtype for every tensor, finite half values.
#[test]
fn f16_files_with_mixed_dtypes_or_non_finite_halves_are_rejected() {
    let c = list_cases(Suite::Tiny).unwrap().into_iter().find(|c| c.name == "tiny_m4").unwrap();
    let f = golden_tests::engine_check::convert_case_as(
        &c,
        &c.model_safetensors_path(),
        engine_core::format::WeightDtype::F16,
    )
    .unwrap();
    assert!(Model::from_bytes(&f).is_ok());
    // A group mixing dtypes: the weight of a layer in f32 beside its f16
    // bias (the values widened exactly, so only the dtype is wrong).
    let weight = "transformer.encoder.layers.0.linear1.weight".to_string();
    let e = load_err(&rebuild(&f, |t, _| {
        let v = t.get_mut(&weight).unwrap();
        v.0 = Dtype::F32;
        v.2 = v.2.chunks_exact(2).flat_map(|h| half::f16::from_le_bytes([h[0], h[1]]).to_f32().to_le_bytes()).collect();
    }));
    assert!(matches!(&e, LoadError::DType { name, expected: "F16", .. } if name.as_str() == weight), "{e}");
    // Declared f32 by the config while the tensors are f16 (with and
    // without the f16 exponents, which an f32 file must not carry).
    let e = load_err(&rebuild(&f, |_, md| {
        let c = md.get_mut(META_CONFIG).unwrap();
        *c = c.replace("\"dtype\":\"f16\"", "\"dtype\":\"f32\"");
        md.remove(META_F16_EXPONENTS);
    }));
    assert!(matches!(e, LoadError::DType { expected: "F32", .. }), "{e}");
    let e = load_err(&rebuild(&f, |_, md| {
        let c = md.get_mut(META_CONFIG).unwrap();
        *c = c.replace("\"dtype\":\"f16\"", "\"dtype\":\"f32\"");
    }));
    assert!(matches!(e, LoadError::Metadata { .. }), "{e}");
    // The per-tensor exponents: one integer per tensor, within +-40.
    let exps: Vec<i64> = {
        let (_, meta) = SafeTensors::read_metadata(&f).unwrap();
        serde_json::from_str(&meta.metadata().as_ref().unwrap()[META_F16_EXPONENTS]).unwrap()
    };
    for (what, json) in [
        ("one too few", serde_json::to_string(&exps[1..]).unwrap()),
        ("one too many", serde_json::to_string(&[exps.clone(), vec![0]].concat()).unwrap()),
        ("beyond +-40", serde_json::to_string(&[vec![41], exps[1..].to_vec()].concat()).unwrap()),
        ("not integers", exps.iter().map(|e| format!("{e}.5")).collect::<Vec<_>>().join(",")),
        ("an object", "{}".to_owned()),
    ] {
        let e = load_err(&rebuild(&f, |_, md| {
            md.insert(META_F16_EXPONENTS.into(), json.clone());
        }));
        assert!(matches!(e, LoadError::Metadata { .. }), "{what}: {e}");
    }
    // Without the key the halves are plain IEEE half: it loads.
    assert!(Model::from_bytes(&rebuild(&f, |_, md| {
        md.remove(META_F16_EXPONENTS);
    }))
    .is_ok());
    // Half NaN, +inf, -inf anywhere in a tensor.
    for (bits, what) in [(0x7e00u16, "NaN"), (0x7c00, "+inf"), (0xfc00, "-inf"), (0x7c01, "signalling NaN")] {
        let e = load_err(&rebuild(&f, |t, _| {
            let v = t.get_mut(&weight).unwrap();
            let at = v.2.len() / 2 / 2 * 2; // an element in the middle
            v.2[at..at + 2].copy_from_slice(&bits.to_le_bytes());
        }));
        assert!(matches!(&e, LoadError::NonFinite { name } if name.as_str() == weight), "{what}: {e}");
    }
    // The largest finite half loads.
    let big = rebuild(&f, |t, _| {
        let v = t.get_mut(&weight).unwrap();
        v.2[..2].copy_from_slice(&0x7bffu16.to_le_bytes());
    });
    assert!(Model::from_bytes(&big).is_ok());
}
