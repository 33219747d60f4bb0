//! Deterministic counter-based weight generator (`gaze-detr-weightgen/1`).
//!
//! The full-size golden fixtures do not ship their weights: every tensor is
//! regenerated from a seed and a stream name. This module is the bit-exact
//! twin of `golden-tests/reference/weightgen.py`; change both or neither (and
//! bump [`GENERATOR`]).
//!
//! # Specification
//!
//! All integer arithmetic is on `u64`, wrapping mod 2^64.
//!
//! ```text
//! mix(z)    = splitmix64 finalizer:
//!             z ^= z >> 30; z *= 0xBF58476D1CE4E5B9
//!             z ^= z >> 27; z *= 0x94D049BB133111EB
//!             z ^= z >> 31
//! key(name) = FNV-1a 64 over the UTF-8 bytes of the name
//!             (offset basis 0xcbf29ce484222325, prime 0x100000001b3)
//! base      = mix(seed ^ key(name))
//! h_i       = mix(base + (i + 1) * 0x9E3779B97F4A7C15)
//!             i = flat row-major element index, starting at 0
//! u_i       = f32(h_i >> 40) * 2^-24        exact, in [0, 1)
//! v_i       = 2 * u_i - 1                   exact in f32, in [-1, 1)
//! x_i       = center + halfwidth * v_i      f32: one rounded multiply, then
//!                                           one rounded add (no FMA)
//! ```
//!
//! The stream depends only on `(seed, name)`; the shape only decides how many
//! elements are drawn. Aliased tensors (spec section 1: the decoder's shared
//! heads registered under several names) name one common `stream` in the
//! manifest, so they come out identical.
//!
//! # Manifest (`weights.manifest.json`)
//!
//! ```json
//! {"generator": "gaze-detr-weightgen/1", "seed": 12345,
//!  "tensors": [{"name": "...", "shape": [64, 3, 7, 7], "center": 0.0,
//!               "halfwidth": 0.05, "stream": "...", "sha256": "...",
//!               "dtype": "f32"}, ...],
//!  "state_dict_sha256": "..."}
//! ```
//!
//! `stream` defaults to `name`, `dtype` defaults to `f32` (the only dtype).
//! `center` / `halfwidth` are parsed as f64 and rounded to f32, exactly as
//! numpy's `np.float32(x)` does. `sha256` is the digest of the tensor's
//! little-endian f32 bytes; `state_dict_sha256` is the digest of, for every
//! tensor in manifest order, its UTF-8 name, one 0 byte, and its LE f32 bytes.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::path::Path;

use safetensors::tensor::{Dtype, View};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::error::{read_text, Error, Result};

/// Version string a manifest must carry in its `generator` key.
pub const GENERATOR: &str = "gaze-detr-weightgen/1";

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;
const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// The splitmix64 finalizer.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z ^= z >> 30;
    z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^= z >> 27;
    z = z.wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    z
}

/// FNV-1a 64 over the UTF-8 bytes of `name`.
pub fn fnv1a64(name: &str) -> u64 {
    name.bytes().fold(FNV_OFFSET, |h, b| (h ^ u64::from(b)).wrapping_mul(FNV_PRIME))
}

/// The first `len` elements of the stream `(seed, name)`, mapped to
/// `center + halfwidth * v` with `v` uniform in [-1, 1) (see the module docs).
pub fn uniform_tensor(seed: u64, name: &str, len: usize, center: f32, halfwidth: f32) -> Vec<f32> {
    let base = mix(seed ^ fnv1a64(name));
    // 2^-24, exact.
    let scale = 1.0f32 / 16_777_216.0;
    let mut counter = base;
    (0..len)
        .map(|_| {
            // counter = base + (i + 1) * GOLDEN_GAMMA, by repeated wrapping addition.
            counter = counter.wrapping_add(GOLDEN_GAMMA);
            let h = mix(counter);
            // h >> 40 < 2^24, so the conversion and the scaling are exact.
            let u = (h >> 40) as f32 * scale;
            let v = 2.0 * u - 1.0;
            // Rust never contracts this into an FMA: one rounded multiply,
            // then one rounded add, like numpy.
            center + halfwidth * v
        })
        .collect()
}

/// sha256 (lower-case hex) of the little-endian f32 bytes of `data`.
pub fn tensor_sha256(data: &[f32]) -> String {
    let mut h = Sha256::new();
    update_f32(&mut h, data);
    hex(&h.finalize())
}

/// Feeds the LE bytes of `data` to `h`, in chunks to avoid a full copy.
fn update_f32(h: &mut Sha256, data: &[f32]) {
    let mut buf = Vec::with_capacity(4 * 4096);
    for chunk in data.chunks(4096) {
        buf.clear();
        for x in chunk {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        h.update(&buf);
    }
}

fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        // Writing to a String cannot fail.
        let _ = write!(s, "{b:02x}");
    }
    s
}

/// One manifest entry: how to regenerate one tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    /// State-dict name of the tensor.
    pub name: String,
    /// Shape, row-major.
    pub shape: Vec<usize>,
    /// Center of the uniform range.
    pub center: f32,
    /// Half-width of the uniform range.
    pub halfwidth: f32,
    /// Name whose random stream generates the tensor (aliases share one).
    pub stream: String,
    /// Expected sha256 of the generated data (lower-case hex).
    pub sha256: String,
}

impl TensorSpec {
    /// Number of elements (the product of the shape).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True when the shape has a zero dimension.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A parsed `weights.manifest.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Manifest {
    /// Seed of every stream.
    pub seed: u64,
    /// Tensors in manifest (state-dict) order.
    pub tensors: Vec<TensorSpec>,
    /// Expected sha256 of the whole state dict (see the module docs).
    pub state_dict_sha256: String,
}

/// A regenerated tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct GeneratedTensor {
    /// State-dict name.
    pub name: String,
    /// Shape, row-major.
    pub shape: Vec<usize>,
    /// Row-major data.
    pub data: Vec<f32>,
}

fn get<'a>(obj: &'a Value, key: &str, what: &str) -> Result<&'a Value> {
    obj.get(key).ok_or_else(|| Error::invalid(format!("{what}: missing key `{key}`")))
}

fn get_str<'a>(obj: &'a Value, key: &str, what: &str) -> Result<&'a str> {
    get(obj, key, what)?.as_str().ok_or_else(|| Error::invalid(format!("{what}: `{key}` is not a string")))
}

fn get_f32(obj: &Value, key: &str, what: &str) -> Result<f32> {
    let x = get(obj, key, what)?.as_f64().ok_or_else(|| Error::invalid(format!("{what}: `{key}` is not a number")))?;
    // Round to nearest f32, like np.float32(x).
    let x = x as f32;
    if !x.is_finite() {
        return Err(Error::invalid(format!("{what}: `{key}` is not finite in f32")));
    }
    Ok(x)
}

fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

impl Manifest {
    /// Reads and parses a manifest file.
    pub fn load(path: &Path) -> Result<Manifest> {
        let text = read_text(path)?;
        Manifest::from_json(&text).map_err(|e| match e {
            Error::Invalid(msg) => Error::Invalid(format!("{}: {msg}", path.display())),
            other => other,
        })
    }

    /// Parses a manifest document.
    pub fn from_json(text: &str) -> Result<Manifest> {
        let root: Value =
            serde_json::from_str(text).map_err(|source| Error::Json { what: "weights manifest".into(), source })?;
        let what = "weights manifest";
        let generator = get_str(&root, "generator", what)?;
        if generator != GENERATOR {
            return Err(Error::invalid(format!(
                "{what}: generator is `{generator}`, this crate implements `{GENERATOR}`"
            )));
        }
        let seed =
            get(&root, "seed", what)?.as_u64().ok_or_else(|| Error::invalid(format!("{what}: `seed` is not a u64")))?;
        let state_dict_sha256 = get_str(&root, "state_dict_sha256", what)?.to_ascii_lowercase();
        if !is_sha256_hex(&state_dict_sha256) {
            return Err(Error::invalid(format!("{what}: `state_dict_sha256` is not a sha256 hex digest")));
        }
        let entries = get(&root, "tensors", what)?
            .as_array()
            .ok_or_else(|| Error::invalid(format!("{what}: `tensors` is not an array")))?;

        let mut seen = HashSet::new();
        let mut tensors = Vec::with_capacity(entries.len());
        for (k, entry) in entries.iter().enumerate() {
            let name = get_str(entry, "name", &format!("{what}: tensors[{k}]"))?.to_string();
            let what = format!("{what}: tensor `{name}`");
            if !seen.insert(name.clone()) {
                return Err(Error::invalid(format!("{what}: duplicate name")));
            }
            match entry.get("dtype") {
                None => {}
                Some(Value::String(d)) if d.eq_ignore_ascii_case("f32") => {}
                Some(other) => return Err(Error::invalid(format!("{what}: unsupported dtype {other} (only \"f32\")"))),
            }
            let shape = get(entry, "shape", &what)?
                .as_array()
                .ok_or_else(|| Error::invalid(format!("{what}: `shape` is not an array")))?
                .iter()
                .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| Error::invalid(format!("{what}: `shape` has a non-integer dimension")))?;
            if shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).and_then(|n| n.checked_mul(4)).is_none() {
                return Err(Error::invalid(format!("{what}: shape {shape:?} overflows")));
            }
            let stream = match entry.get("stream") {
                None => name.clone(),
                Some(_) => get_str(entry, "stream", &what)?.to_string(),
            };
            let sha256 = get_str(entry, "sha256", &what)?.to_ascii_lowercase();
            if !is_sha256_hex(&sha256) {
                return Err(Error::invalid(format!("{what}: `sha256` is not a sha256 hex digest")));
            }
            tensors.push(TensorSpec {
                center: get_f32(entry, "center", &what)?,
                halfwidth: get_f32(entry, "halfwidth", &what)?,
                name,
                shape,
                stream,
                sha256,
            });
        }
        Ok(Manifest { seed, tensors, state_dict_sha256 })
    }

    /// Regenerates one tensor without checking its hash.
    pub fn generate_one(&self, spec: &TensorSpec) -> GeneratedTensor {
        GeneratedTensor {
            name: spec.name.clone(),
            shape: spec.shape.clone(),
            data: uniform_tensor(self.seed, &spec.stream, spec.len(), spec.center, spec.halfwidth),
        }
    }

    /// Regenerates every tensor, in manifest order, and verifies each
    /// tensor's sha256 and then the state-dict sha256.
    pub fn generate(&self) -> Result<Vec<GeneratedTensor>> {
        let mut state = Sha256::new();
        let mut out = Vec::with_capacity(self.tensors.len());
        for spec in &self.tensors {
            let t = self.generate_one(spec);
            let actual = tensor_sha256(&t.data);
            if actual != spec.sha256 {
                return Err(Error::HashMismatch { name: spec.name.clone(), expected: spec.sha256.clone(), actual });
            }
            state.update(spec.name.as_bytes());
            state.update([0u8]);
            update_f32(&mut state, &t.data);
            out.push(t);
        }
        let actual = hex(&state.finalize());
        if actual != self.state_dict_sha256 {
            return Err(Error::HashMismatch {
                name: "<state dict>".into(),
                expected: self.state_dict_sha256.clone(),
                actual,
            });
        }
        Ok(out)
    }
}

/// sha256 of a state dict: for each tensor in order, its UTF-8 name, one 0
/// byte, then its LE f32 bytes.
pub fn state_dict_sha256(tensors: &[GeneratedTensor]) -> String {
    let mut h = Sha256::new();
    for t in tensors {
        h.update(t.name.as_bytes());
        h.update([0u8]);
        update_f32(&mut h, &t.data);
    }
    hex(&h.finalize())
}

/// A borrowed tensor as a safetensors [`View`]; the LE bytes are produced
/// when the serializer asks for them, one tensor at a time.
struct F32View<'a>(&'a GeneratedTensor);

impl View for F32View<'_> {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.0.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Owned(self.0.data.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
    fn data_len(&self) -> usize {
        self.0.data.len() * 4
    }
}

/// Serialises a generated state dict as a safetensors file (all F32, names
/// as given), with optional `__metadata__`.
pub fn to_safetensors_bytes(tensors: &[GeneratedTensor], metadata: Option<HashMap<String, String>>) -> Result<Vec<u8>> {
    for t in tensors {
        if t.shape.iter().product::<usize>() != t.data.len() {
            return Err(Error::invalid(format!(
                "tensor `{}`: shape {:?} does not match {} elements",
                t.name,
                t.shape,
                t.data.len()
            )));
        }
    }
    let views = tensors.iter().map(|t| (t.name.as_str(), F32View(t)));
    safetensors::tensor::serialize(views, metadata)
        .map_err(|source| Error::SafeTensors { what: "serialising the generated state dict".into(), source })
}
