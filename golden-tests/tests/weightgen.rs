//! The Rust weight generator against vectors produced by the Python twin
//! (`golden-tests/reference/weightgen.py`). The expected values below are
//! literal output of the Python implementation, not of this crate, so a
//! divergence between the two makes these tests fail.
//!
//! How the vectors were produced (from `golden-tests/reference/`, with the
//! environment of `golden-tests/reference/requirements.txt` in
//! `golden-tests/.venv`):
//!
//! ```text
//! ../.venv/bin/python -c "
//! import numpy as np, weightgen as w
//! a = w.uniform_tensor(12345, 'a.weight', (10,), 0.0, 0.05)
//! print(', '.join('0x%08x' % x for x in a.view(np.uint32)))
//! b = w.uniform_tensor(12345, 'backbone.0.body.bn1.running_var', (7,), 1.0, 0.25)
//! print(', '.join('0x%08x' % x for x in b.view(np.uint32)))
//! d = w.uniform_tensor(2**64 - 1, 'größe.λ', (5,), -0.5, 1.5)
//! print(', '.join('0x%08x' % x for x in d.view(np.uint32)))
//! print(w.tensor_sha256(w.uniform_tensor(12345, 'big', (1000, 1000), 0.0, 0.02)))
//! print(w.tensor_sha256(w.uniform_tensor(12345, 'big.offset', (1000, 1000), 0.3, 0.7)))
//! print(hex(w.fnv1a64('a.weight')), hex(w._mix_int(1)),
//!       hex(w._mix_int(12345 ^ w.fnv1a64('a.weight'))))
//! "
//! ```
//!
//! The small manifest in `python_manifest` was made the same way: each entry
//! `uniform_tensor(7, stream, shape, center, halfwidth)` hashed with
//! `tensor_sha256`, and `state_dict_sha256([(name, tensor), ...])`, dumped
//! with `json.dumps`. Its last entry is an alias of the one before (same
//! stream), as the decoder's shared heads are in real checkpoints.

// Tests: a failed unwrap / panic is a failed test, with its message.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use golden_tests::fixtures::{Expected, TensorData};
use golden_tests::weightgen::{fnv1a64, mix, tensor_sha256, to_safetensors_bytes, uniform_tensor, Manifest, GENERATOR};
use golden_tests::Error;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn hash_primitives_match_python() {
    assert_eq!(fnv1a64(""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(fnv1a64("a.weight"), 0xde73_ae9d_17c1_3f4e);
    assert_eq!(mix(0), 0);
    assert_eq!(mix(1), 0x5692_161d_100b_05e5);
    assert_eq!(mix(12345 ^ fnv1a64("a.weight")), 0xd4e2_9fff_5776_1118);
}

#[test]
fn small_vectors_match_python_bit_for_bit() {
    let a = uniform_tensor(12345, "a.weight", 10, 0.0, 0.05);
    assert_eq!(
        bits(&a),
        [
            0x3cce4afa, 0xbd157f6d, 0x3c3668fa, 0xbc9f9637, 0x3d4c4e6d, 0x3d3d24ca, 0xbcc65bb3, 0x3b4ee900, 0x3cc60f33,
            0x3c7a2d47
        ]
    );
    let b = uniform_tensor(12345, "backbone.0.body.bn1.running_var", 7, 1.0, 0.25);
    assert_eq!(bits(&b), [0x3f50c4ae, 0x3f8506c0, 0x3f897f06, 0x3f9c0ccb, 0x3f96cb43, 0x3f46707e, 0x3f5f9f09]);
    // Largest seed, non-ASCII name (FNV over UTF-8 bytes), non-zero center.
    let d = uniform_tensor(u64::MAX, "größe.λ", 5, -0.5, 1.5);
    assert_eq!(bits(&d), [0x3f2e5f44, 0x3f7b79ac, 0x3e3ab0c8, 0xbf165ada, 0xbe1a26c8]);
}

#[test]
fn million_element_hashes_match_python() {
    let big = uniform_tensor(12345, "big", 1_000_000, 0.0, 0.02);
    assert_eq!(tensor_sha256(&big), "839b1c1a494af6f1bcb04f2f7b759fac698c42c77e59e6f66d7009a079b7a9b8");
    // Both the multiply and the add round here.
    let off = uniform_tensor(12345, "big.offset", 1_000_000, 0.3, 0.7);
    assert_eq!(tensor_sha256(&off), "bbbb9031e0cbea0dd33a46256769c354cd689b21e29675cf409b68e0d04b229a");
}

#[test]
fn values_stay_in_range_and_prefixes_agree() {
    let v = uniform_tensor(1, "range", 100_000, 0.0, 1.0);
    assert!(v.iter().all(|&x| (-1.0..1.0).contains(&x)));
    // The shape only decides how many elements are drawn.
    assert_eq!(bits(&uniform_tensor(1, "range", 10, 0.0, 1.0)), bits(&v[..10]));
    // Different names give different streams.
    assert_ne!(bits(&uniform_tensor(1, "rangf", 10, 0.0, 1.0)), bits(&v[..10]));
}

const PYTHON_MANIFEST: &str = r#"{
 "generator": "gaze-detr-weightgen/1",
 "seed": 7,
 "tensors": [
  {"name": "x.conv.weight", "shape": [2, 3, 1, 1], "center": 0.0, "halfwidth": 0.05,
   "stream": "x.conv.weight",
   "sha256": "160a30323836613386a8296e43b1a1087eb196bed74b6f7f7638fab459e9d4ba"},
  {"name": "x.bn.running_var", "shape": [3], "center": 1.0, "halfwidth": 0.25,
   "stream": "x.bn.running_var",
   "sha256": "eb6aaf648d051a07930621c386b0d874aad0e8170b03d7550d5d30fa448ee989"},
  {"name": "transformer.decoder.bbox_embed.0.layers.0.weight", "shape": [4, 4],
   "center": 0.0, "halfwidth": 0.1,
   "stream": "transformer.decoder.bbox_embed.0.layers.0.weight",
   "sha256": "4d07bfbe82384c00864030087c3064a8f971ab96aa9d94de632a4debcc5a7030"},
  {"name": "bbox_embed.0.layers.0.weight", "shape": [4, 4], "center": 0.0, "halfwidth": 0.1,
   "stream": "transformer.decoder.bbox_embed.0.layers.0.weight", "dtype": "f32",
   "sha256": "4d07bfbe82384c00864030087c3064a8f971ab96aa9d94de632a4debcc5a7030"}
 ],
 "state_dict_sha256": "bbc0fd02ce1835e457127ea9f99bf02d57165d741282fc17dcd2a83587fc54f0"
}"#;

#[test]
fn python_manifest_regenerates_and_verifies() {
    let m = Manifest::from_json(PYTHON_MANIFEST).unwrap();
    assert_eq!(m.seed, 7);
    assert_eq!(m.tensors.len(), 4);
    let ts = m.generate().unwrap();
    assert_eq!(ts[0].shape, [2, 3, 1, 1]);
    assert_eq!(ts[0].data.len(), 6);
    // The alias shares its stream: identical data.
    assert_eq!(bits(&ts[2].data), bits(&ts[3].data));
    assert_eq!(golden_tests::weightgen::state_dict_sha256(&ts), m.state_dict_sha256);
}

#[test]
fn manifest_hash_mismatches_are_errors() {
    // One tensor hash wrong.
    let bad = PYTHON_MANIFEST.replacen("160a3032", "060a3032", 1);
    match Manifest::from_json(&bad).unwrap().generate() {
        Err(Error::HashMismatch { name, .. }) => assert_eq!(name, "x.conv.weight"),
        other => panic!("expected a hash mismatch, got {other:?}"),
    }
    // Tensor hashes right, state-dict hash wrong.
    let bad = PYTHON_MANIFEST.replacen("bbc0fd02", "bbc0fd03", 1);
    match Manifest::from_json(&bad).unwrap().generate() {
        Err(Error::HashMismatch { name, .. }) => assert_eq!(name, "<state dict>"),
        other => panic!("expected a state-dict hash mismatch, got {other:?}"),
    }
    // A different halfwidth changes the data.
    let bad = PYTHON_MANIFEST.replacen("\"halfwidth\": 0.25", "\"halfwidth\": 0.5", 1);
    assert!(Manifest::from_json(&bad).unwrap().generate().is_err());
}

#[test]
fn manifest_rejects_malformed_documents() {
    for (from, to) in [
        (GENERATOR, "gaze-detr-weightgen/2"),
        ("\"dtype\": \"f32\"", "\"dtype\": \"f16\""),
        ("\"seed\": 7", "\"seed\": -7"),
        ("\"shape\": [3]", "\"shape\": [3.5]"),
        ("\"x.bn.running_var\", \"shape\"", "\"x.conv.weight\", \"shape\""),
        ("\"state_dict_sha256\"", "\"state_dict\""),
    ] {
        assert!(PYTHON_MANIFEST.contains(from), "{from}");
        let doc = PYTHON_MANIFEST.replacen(from, to, 1);
        assert!(Manifest::from_json(&doc).is_err(), "accepted after {from} -> {to}");
    }
    assert!(Manifest::from_json("{").is_err());
}

#[test]
fn missing_stream_defaults_to_name() {
    let doc = PYTHON_MANIFEST.replacen("\"stream\": \"x.conv.weight\",", "", 1);
    let m = Manifest::from_json(&doc).unwrap();
    assert_eq!(m.tensors[0].stream, "x.conv.weight");
    assert!(m.generate().is_ok());
}

#[test]
fn safetensors_roundtrip() {
    let m = Manifest::from_json(PYTHON_MANIFEST).unwrap();
    let ts = m.generate().unwrap();
    let bytes = to_safetensors_bytes(&ts, None).unwrap();
    let back = Expected::from_bytes(&bytes, "generated").unwrap();
    assert_eq!(back.tensors.len(), ts.len());
    for t in &ts {
        let got = back.get(&t.name).unwrap();
        assert_eq!(got.shape, t.shape);
        match &got.data {
            TensorData::F32(d) => assert_eq!(bits(d), bits(&t.data)),
            other => panic!("{}: wrong dtype {other:?}", t.name),
        }
    }
}
