//! The container layer of a weight file, checked from its JSON header alone
//! before the tensor data is read: every entry's dtype, shape and
//! `data_offsets`, duplicate names (which a JSON map would silently merge),
//! and how the data areas tile the data section (safetensors requires them
//! back to back from 0 to its end: no overlaps, no holes, nothing past the
//! end, no trailing bytes). Each fault names the tensor, so a damaged or
//! hand-edited file says what is wrong instead of "malformed header".
//!
//! The engine's loader (`engine_core::Model::from_bytes`) checks the same
//! rules again on the bytes; this module only lets `gaze-detr` bound what it
//! reads and explain a rejection.

use std::fmt;

use serde::de::{Deserializer, MapAccess, Visitor};
use serde_json::Value;

/// Bytes per element of the dtypes safetensors defines (sub-byte dtypes
/// are not listed: a weight file never holds them).
fn dtype_size(dtype: &str) -> Option<u64> {
    Some(match dtype {
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" | "F8_E8M0" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" | "C64" => 8,
        _ => return None,
    })
}

/// A fault of the container, naming the tensor it concerns.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum HeaderFault {
    /// The header is not a JSON object.
    NotJson { reason: String },
    /// A name appears twice.
    DuplicateName { name: String },
    /// An entry lacks a field or has one of the wrong type.
    BadEntry { name: String, what: String },
    /// The dtype is not a safetensors dtype.
    UnknownDtype { name: String, dtype: String },
    /// `data_offsets` is reversed, or does not span `shape x dtype` bytes.
    SizeMismatch { name: String, declared: u64, needed: Option<u64> },
    /// Two tensors' data overlap.
    Overlap { name: String, other: String },
    /// Bytes between the end of one tensor's data and the start of the next
    /// (or before the first) that no tensor covers.
    Hole { name: String, start: u64, gap: u64 },
    /// A tensor's data ends beyond the data section.
    PastEnd { name: String, end: u64, data_len: u64 },
    /// Bytes after the last tensor's data.
    Trailing { bytes: u64 },
}

impl fmt::Display for HeaderFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotJson { reason } => write!(f, "the safetensors header is not a JSON object: {reason}"),
            Self::DuplicateName { name } => write!(f, "tensor `{name}` is listed twice in the header"),
            Self::BadEntry { name, what } => write!(f, "tensor `{name}`: {what}"),
            Self::UnknownDtype { name, dtype } => write!(f, "tensor `{name}` has unknown dtype `{dtype}`"),
            Self::SizeMismatch { name, declared, needed: Some(n) } => {
                write!(f, "tensor `{name}`: data_offsets span {declared} bytes, its shape and dtype need {n}")
            }
            Self::SizeMismatch { name, .. } => write!(f, "tensor `{name}`: data_offsets end before they start"),
            Self::Overlap { name, other } => write!(f, "tensor `{name}`'s data overlaps tensor `{other}`'s"),
            Self::Hole { name, start, gap } => {
                write!(f, "{gap} bytes at data offset {start}, before tensor `{name}`, belong to no tensor (a hole)")
            }
            Self::PastEnd { name, end, data_len } => write!(
                f,
                "tensor `{name}`'s data ends at byte {end} of the data section, which holds only {data_len} bytes (truncated file?)"
            ),
            Self::Trailing { bytes } => write!(f, "{bytes} bytes after the last tensor's data belong to no tensor"),
        }
    }
}

/// One header entry as written (the `__metadata__` entry excluded).
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    pub name: String,
    pub start: u64,
    pub end: u64,
}

/// What a well-formed header declares.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Header {
    /// Tensors in data order.
    pub tensors: Vec<Entry>,
    /// The `__metadata__` map (string values only, as safetensors requires).
    pub metadata: Option<serde_json::Map<String, Value>>,
    /// Bytes of tensor data the header declares (the end of the last one).
    pub data_len: u64,
}

/// The top-level object as a list of pairs, duplicates kept.
struct Pairs(Vec<(String, Value)>);

impl<'de> serde::Deserialize<'de> for Pairs {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Pairs;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<Pairs, A::Error> {
                let mut v = Vec::new();
                while let Some((k, val)) = m.next_entry::<String, Value>()? {
                    v.push((k, val));
                }
                Ok(Pairs(v))
            }
        }
        d.deserialize_map(V)
    }
}

fn u64_list(v: Option<&Value>) -> Option<Vec<u64>> {
    v?.as_array()?.iter().map(Value::as_u64).collect()
}

/// Check the JSON header `json` of a file whose data section (what follows
/// the header) holds `data_len` bytes, or an unknown number (`None`: a
/// pipe; the declared length is then what will be read).
pub fn check(json: &[u8], data_len: Option<u64>) -> Result<Header, HeaderFault> {
    let Pairs(pairs) = serde_json::from_slice(json).map_err(|e| HeaderFault::NotJson { reason: e.to_string() })?;
    let mut header = Header::default();
    let mut seen = std::collections::HashSet::new();
    for (name, v) in pairs {
        if !seen.insert(name.clone()) {
            return Err(HeaderFault::DuplicateName { name });
        }
        if name == "__metadata__" {
            header.metadata = v.as_object().cloned();
            continue;
        }
        let bad = |what: &str| HeaderFault::BadEntry { name: name.clone(), what: what.to_string() };
        let dtype = v.get("dtype").and_then(Value::as_str).ok_or_else(|| bad("no string `dtype`"))?;
        let shape = u64_list(v.get("shape")).ok_or_else(|| bad("`shape` is not a list of whole numbers"))?;
        let offsets =
            u64_list(v.get("data_offsets")).ok_or_else(|| bad("`data_offsets` is not a list of whole numbers"))?;
        let [start, end] = offsets[..] else { return Err(bad("`data_offsets` is not [start, end]")) };
        let size = dtype_size(dtype)
            .ok_or_else(|| HeaderFault::UnknownDtype { name: name.clone(), dtype: dtype.to_string() })?;
        let needed = shape.iter().try_fold(size, |a, &d| a.checked_mul(d));
        let declared = end.checked_sub(start);
        if declared.is_none() || declared != needed {
            return Err(HeaderFault::SizeMismatch {
                name,
                declared: declared.unwrap_or(0),
                needed: declared.and(needed),
            });
        }
        header.tensors.push(Entry { name, start, end });
    }
    // Zero-sized tensors first among equal starts, so a tensor after an
    // empty one at the same offset is not an overlap.
    header.tensors.sort_by_key(|t| (t.start, t.end));
    let mut pos = 0u64;
    let mut prev: Option<&Entry> = None;
    for t in &header.tensors {
        if t.start < pos {
            let other = prev.map_or_else(String::new, |p| p.name.clone());
            return Err(HeaderFault::Overlap { name: t.name.clone(), other });
        }
        if t.start > pos {
            return Err(HeaderFault::Hole { name: t.name.clone(), start: pos, gap: t.start - pos });
        }
        if let Some(len) = data_len.filter(|&l| t.end > l) {
            return Err(HeaderFault::PastEnd { name: t.name.clone(), end: t.end, data_len: len });
        }
        pos = t.end;
        prev = Some(t);
    }
    if let Some(len) = data_len.filter(|&l| l > pos) {
        return Err(HeaderFault::Trailing { bytes: len - pos });
    }
    header.data_len = pos;
    Ok(header)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(name: &str, shape: &[u64], start: u64, end: u64) -> String {
        format!(r#""{name}": {{"dtype": "F32", "shape": {shape:?}, "data_offsets": [{start}, {end}]}}"#)
    }

    fn header(entries: &[String]) -> Vec<u8> {
        format!(r#"{{"__metadata__": {{"k": "v"}}, {}}}"#, entries.join(", ")).into_bytes()
    }

    #[test]
    fn a_tiled_header_passes_and_reports_its_length() {
        let h = header(&[entry("b", &[2], 16, 24), entry("a", &[2, 2], 0, 16), entry("e", &[0], 24, 24)]);
        let got = check(&h, Some(24)).unwrap_or_default();
        let names: Vec<&str> = got.tensors.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["a", "b", "e"]);
        assert_eq!(got.data_len, 24);
        assert!(got.metadata.is_some());
        assert_eq!(check(&h, None).map(|h| h.data_len), Ok(24));
    }

    #[test]
    fn each_fault_names_its_tensor() {
        let cases: Vec<(Vec<u8>, Option<u64>, HeaderFault)> = vec![
            (
                header(&[entry("a", &[2], 0, 8), entry("b", &[2], 4, 12)]),
                Some(12),
                HeaderFault::Overlap { name: "b".into(), other: "a".into() },
            ),
            (
                header(&[entry("a", &[2], 0, 8), entry("b", &[2], 12, 20)]),
                Some(20),
                HeaderFault::Hole { name: "b".into(), start: 8, gap: 4 },
            ),
            (header(&[entry("a", &[2], 4, 12)]), Some(12), HeaderFault::Hole { name: "a".into(), start: 0, gap: 4 }),
            (
                header(&[entry("a", &[2], 0, 8), entry("b", &[2], 8, 16)]),
                Some(12),
                HeaderFault::PastEnd { name: "b".into(), end: 16, data_len: 12 },
            ),
            (header(&[entry("a", &[2], 0, 8)]), Some(10), HeaderFault::Trailing { bytes: 2 }),
            (
                header(&[entry("a", &[2], 0, 8), entry("a", &[2], 8, 16)]),
                Some(16),
                HeaderFault::DuplicateName { name: "a".into() },
            ),
            (
                header(&[entry("a", &[3], 0, 8)]),
                Some(8),
                HeaderFault::SizeMismatch { name: "a".into(), declared: 8, needed: Some(12) },
            ),
            (
                header(&[entry("a", &[2], 8, 0)]),
                Some(8),
                HeaderFault::SizeMismatch { name: "a".into(), declared: 0, needed: None },
            ),
            (
                br#"{"a": {"dtype": "Q4", "shape": [2], "data_offsets": [0, 8]}}"#.to_vec(),
                Some(8),
                HeaderFault::UnknownDtype { name: "a".into(), dtype: "Q4".into() },
            ),
            (
                br#"{"a": {"dtype": "F32", "shape": [2], "data_offsets": [0]}}"#.to_vec(),
                Some(8),
                HeaderFault::BadEntry { name: "a".into(), what: "`data_offsets` is not [start, end]".into() },
            ),
        ];
        for (json, len, want) in cases {
            let got = check(&json, len);
            assert_eq!(got.as_ref().err(), Some(&want), "{}", String::from_utf8_lossy(&json));
            let text = want.to_string();
            if let HeaderFault::Overlap { name, .. }
            | HeaderFault::Hole { name, .. }
            | HeaderFault::PastEnd { name, .. } = &want
            {
                assert!(text.contains(&format!("`{name}`")), "{text}");
            }
        }
        assert!(matches!(check(b"[1, 2]", None), Err(HeaderFault::NotJson { .. })));
        assert!(matches!(check(b"{\"a\": ", None), Err(HeaderFault::NotJson { .. })));
    }
}
