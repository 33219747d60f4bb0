//! The `.pth` reader against checkpoints written by torch itself
//! (`tests/data/pth/make_pth.py`); expected values were written by the same
//! script as safetensors, independently of the reader under test.
// Tests fail loudly, and index/compute on data they built themselves.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
#![allow(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use std::path::PathBuf;

use converters::pth::{read_state_dict, DType, PthError, PthLimits, PthTensor, Select};
use safetensors::{Dtype, SafeTensors};

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/pth")
}

fn fixture(name: &str) -> Vec<u8> {
    let path = data_dir().join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn read(name: &str, select: Select) -> Result<Vec<PthTensor>, PthError> {
    read_state_dict(&fixture(name), select, &PthLimits::default())
}

fn manifest_order(pth: &str) -> Vec<String> {
    let m: serde_json::Value = serde_json::from_slice(&fixture("manifest.json")).unwrap();
    m[pth].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_owned()).collect()
}

fn dtype_of(d: Dtype) -> DType {
    match d {
        Dtype::F64 => DType::F64,
        Dtype::F32 => DType::F32,
        Dtype::F16 => DType::F16,
        Dtype::BF16 => DType::BF16,
        Dtype::I64 => DType::I64,
        Dtype::I32 => DType::I32,
        Dtype::I16 => DType::I16,
        Dtype::I8 => DType::I8,
        Dtype::U8 => DType::U8,
        Dtype::BOOL => DType::Bool,
        other => panic!("unexpected dtype {other:?}"),
    }
}

/// Asserts `got` equals the expected tensors whose names start with
/// `prefix` (the prefix is removed), in manifest order, bit for bit.
fn assert_matches(got: &[PthTensor], pth: &str, prefix: &str) {
    let stem = pth.strip_suffix(".pth").unwrap();
    let bytes = fixture(&format!("{stem}.expected.safetensors"));
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let order: Vec<String> =
        manifest_order(pth).into_iter().filter_map(|k| k.strip_prefix(prefix).map(str::to_owned)).collect();
    let names: Vec<&str> = got.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, order, "{pth}: names or order differ");
    for t in got {
        let want = st.tensor(&format!("{prefix}{}", t.name)).unwrap();
        assert_eq!(t.dtype, dtype_of(want.dtype()), "{pth}: {} dtype", t.name);
        assert_eq!(t.shape, want.shape(), "{pth}: {} shape", t.name);
        assert_eq!(t.data.len(), t.numel() * t.dtype.size(), "{pth}: {} length", t.name);
        assert!(t.data == want.data(), "{pth}: {} data differs", t.name);
    }
}

#[test]
fn plain_state_dict_matches_torch() {
    let got = read("plain_f32.pth", Select::Auto).unwrap();
    assert_matches(&got, "plain_f32.pth", "");
    let nbt = got.iter().find(|t| t.name == "bn.num_batches_tracked").unwrap();
    assert_eq!((nbt.dtype, nbt.shape.as_slice()), (DType::I64, &[][..]));
}

#[test]
fn training_checkpoint_auto_selects_model_and_ignores_the_rest() {
    let got = read("dino_like.pth", Select::Auto).unwrap();
    assert_matches(&got, "dino_like.pth", "");
    let explicit = read("dino_like.pth", Select::Key("model".into())).unwrap();
    assert_eq!(got, explicit);
}

#[test]
fn optimizer_storages_are_never_read() {
    // Same archive, every optimizer storage overwritten so its CRC fails.
    let got = read("dino_optim_corrupt.pth", Select::Auto).unwrap();
    assert_matches(&got, "dino_like.pth", "");
}

#[test]
fn corrupted_model_storage_fails_its_crc() {
    let err = read("plain_f32_badcrc.pth", Select::Auto).unwrap_err();
    assert!(matches!(&err, PthError::CrcMismatch { name } if name == "plain_f32/data/0"), "{err}");
    let mut lax = PthLimits::default();
    lax.verify_crc32 = false;
    let got = read_state_dict(&fixture("plain_f32_badcrc.pth"), Select::Auto, &lax).unwrap();
    let good = read("plain_f32.pth", Select::Auto).unwrap();
    let diff: usize =
        got.iter().zip(&good).map(|(a, b)| a.data.iter().zip(&b.data).filter(|(x, y)| x != y).count()).sum();
    assert_eq!(diff, 1, "exactly the flipped byte differs");
}

#[test]
fn dtypes_scalars_and_empty_tensors() {
    let got = read("dtypes.pth", Select::Auto).unwrap();
    assert_matches(&got, "dtypes.pth", "");
    let dtypes: Vec<DType> = got.iter().map(|t| t.dtype).collect();
    use DType::*;
    assert_eq!(dtypes, [F16, BF16, F64, I64, I32, I16, I8, U8, Bool, F32, F32]);
    let empty = got.iter().find(|t| t.name == "empty").unwrap();
    assert_eq!((empty.shape.as_slice(), empty.data.len()), (&[0, 3][..], 0));
}

#[test]
fn strided_views_are_materialised_contiguous() {
    let got = read("views.pth", Select::Auto).unwrap();
    assert_matches(&got, "views.pth", "");
    let t = got.iter().find(|t| t.name == "transposed").unwrap();
    assert_eq!(t.shape, [6, 4]);
    let first_row: Vec<f32> = t.data.chunks(4).take(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(first_row, [0.0, 6.0, 12.0, 18.0]);
}

#[test]
fn keys_sharing_one_storage_each_get_the_data() {
    let got = read("shared.pth", Select::Auto).unwrap();
    assert_matches(&got, "shared.pth", "");
    let a = got.iter().find(|t| t.name == "bbox_embed.0.weight").unwrap();
    let b = got.iter().find(|t| t.name == "decoder.bbox_embed.0.weight").unwrap();
    assert_eq!(a.data, b.data);
}

#[test]
fn dataparallel_module_prefix_is_stripped() {
    let got = read("module_prefixed.pth", Select::Auto).unwrap();
    assert_matches(&got, "module_prefixed.pth", "");
}

#[test]
fn ema_keys_are_selectable() {
    assert_matches(&read("ema.pth", Select::Auto).unwrap(), "ema.pth", "model/");
    assert_matches(&read("ema.pth", Select::Key("ema".into())).unwrap(), "ema.pth", "ema/");
    // {'module': state_dict} is unwrapped once.
    assert_matches(&read("ema.pth", Select::Key("model_ema".into())).unwrap(), "ema.pth", "model_ema/");
    let path = Select::Path(vec!["model_ema".into(), "module".into()]);
    assert_matches(&read("ema.pth", path).unwrap(), "ema.pth", "model_ema/");
}

#[test]
fn selecting_a_missing_or_non_dict_key_is_a_typed_error() {
    match read("ema.pth", Select::Key("teacher".into())).unwrap_err() {
        PthError::SelectKeyMissing { key, available } => {
            assert_eq!(key, "teacher");
            assert_eq!(available, ["model", "ema", "model_ema", "epoch"]);
        }
        e => panic!("{e}"),
    }
    let err = read("ema.pth", Select::Key("epoch".into())).unwrap_err();
    assert!(matches!(err, PthError::NotAStateDict { .. }), "{err}");
    let err = read("ema.pth", Select::Path(vec!["model_ema".into(), "nope".into()])).unwrap_err();
    assert!(matches!(err, PthError::SelectKeyMissing { .. }), "{err}");
}

#[test]
fn parameters_are_tensors() {
    assert_matches(&read("params.pth", Select::Auto).unwrap(), "params.pth", "");
}

#[test]
fn pickle_protocol_4() {
    assert_matches(&read("proto4.pth", Select::Auto).unwrap(), "proto4.pth", "");
}

#[test]
fn a_checkpoint_rezipped_with_deflate_reads_as_the_stored_one() {
    // deflated.pth: plain_f32.pth re-zipped by Python's zipfile (zlib).
    assert_matches(&read("deflated.pth", Select::Auto).unwrap(), "plain_f32.pth", "");
    assert_eq!(read("deflated.pth", Select::Auto).unwrap(), read("plain_f32.pth", Select::Auto).unwrap());
}

#[test]
fn legacy_format_is_a_typed_error() {
    assert_eq!(read("legacy.pth", Select::Auto).unwrap_err(), PthError::LegacyFormat);
    // Current torch still writes it on request: the message says so.
    let text = PthError::LegacyFormat.to_string();
    assert!(text.contains("_use_new_zipfile_serialization=False") && !text.contains("pre-1.6"), "{text}");
    assert_eq!(read_state_dict(b"hello", Select::Auto, &PthLimits::default()).unwrap_err(), PthError::NotAZip);
}

const PWNED_MARKER: &str = "/tmp/gaze_pth_pwned_marker";

#[test]
fn os_system_in_a_state_dict_is_inert() {
    let _ = std::fs::remove_file(PWNED_MARKER);
    let err = read("evil_in_state_dict.pth", Select::Auto).unwrap_err();
    match &err {
        PthError::BadTensor { name, reason } => {
            assert_eq!(name, "evil");
            assert!(reason.contains("posix.system") && reason.contains("never executed"), "{reason}");
        }
        e => panic!("{e}"),
    }
    let err = read("evil_top.pth", Select::Auto).unwrap_err();
    assert!(matches!(&err, PthError::NotAStateDict { reason } if reason.contains("posix.system")), "{err}");
    assert!(!std::path::Path::new(PWNED_MARKER).exists(), "the pickle's command ran");
}

#[test]
fn a_pickled_module_is_not_a_state_dict() {
    let err = read("whole_module.pth", Select::Auto).unwrap_err();
    assert!(
        matches!(&err, PthError::NotAStateDict { reason } if reason.contains("torch.nn.modules.linear.Linear")),
        "{err}"
    );
}

#[test]
fn every_truncation_of_a_checkpoint_is_an_error() {
    for name in ["plain_f32.pth", "proto4.pth"] {
        let bytes = fixture(name);
        for cut in 0..bytes.len() {
            let r = read_state_dict(&bytes[..cut], Select::Auto, &PthLimits::default());
            assert!(r.is_err(), "{name} cut at {cut} was accepted");
        }
    }
}

#[test]
fn every_single_byte_corruption_is_handled_without_panicking() {
    // With CRCs off the corruption reaches the zip structures, the pickle
    // and the storages; any outcome but a panic (or a hang) is fine.
    let mut lax = PthLimits::default();
    lax.verify_crc32 = false;
    for name in ["plain_f32.pth", "dino_like.pth"] {
        let bytes = fixture(name);
        let mut ok = 0usize;
        for i in 0..bytes.len() {
            for flip in [0x01u8, 0x80, 0xFF] {
                let mut b = bytes.clone();
                b[i] ^= flip;
                if read_state_dict(&b, Select::Auto, &lax).is_ok() {
                    ok += 1;
                }
            }
        }
        assert!(ok > 0, "{name}: flips inside tensor data should still read");
    }
}

/// Opt-in check of a real (or large) checkpoint: reads the file named by
/// `GAZE_PTH_FILE` with `GAZE_PTH_SELECT` (default auto) and, when
/// `GAZE_PTH_EXPECT` names a safetensors file, compares every tensor with it.
/// `GAZE_PTH_FILE=ckpt.pth cargo test --release -p converters --test pth -- --ignored --nocapture`
#[test]
#[ignore = "needs GAZE_PTH_FILE"]
fn real_checkpoint_from_env() {
    let Ok(path) = std::env::var("GAZE_PTH_FILE") else {
        return;
    };
    let select = match std::env::var("GAZE_PTH_SELECT") {
        Ok(k) if !k.is_empty() => Select::Key(k),
        _ => Select::Auto,
    };
    let bytes = std::fs::read(&path).unwrap();
    let mut limits = PthLimits::default();
    limits.max_tensor_bytes = u64::MAX;
    limits.max_total_bytes = u64::MAX;
    let start = std::time::Instant::now();
    let got = read_state_dict(&bytes, select, &limits).unwrap_or_else(|e| panic!("{path}: {e}"));
    let secs = start.elapsed().as_secs_f64();
    let total: usize = got.iter().map(|t| t.data.len()).sum();
    println!("{path}: {} tensors, {total} bytes in {secs:.3} s", got.len());
    for t in got.iter().take(5) {
        println!("  {} {} {:?}", t.name, t.dtype, t.shape);
    }
    if let Ok(expect) = std::env::var("GAZE_PTH_EXPECT") {
        let st_bytes = std::fs::read(expect).unwrap();
        let st = SafeTensors::deserialize(&st_bytes).unwrap();
        assert_eq!(st.len(), got.len());
        for t in &got {
            let want = st.tensor(&t.name).unwrap();
            assert_eq!((t.dtype, t.shape.as_slice()), (dtype_of(want.dtype()), want.shape()), "{}", t.name);
            assert!(t.data == want.data(), "{} differs", t.name);
        }
        println!("  all {} tensors match", got.len());
    }
}
