//! The safetensors header, read without an allocator.
//!
//! A safetensors file is an 8-byte little-endian header length `n`, `n`
//! bytes of JSON, then the data section. The JSON is one object: an
//! optional `__metadata__` object of string values, and one entry per
//! tensor, `{"dtype": "F32", "shape": [..], "data_offsets": [begin, end]}`
//! with offsets relative to the data section. [`Header::parse`] checks all
//! of it in one pass over the bytes, borrowing every string and every
//! tensor's data from them: a firmware with no heap can open a prepacked
//! file ([`super::packed`]) in place (issue 17). The JSON goes through
//! `serde-json-core` (the `serde_json` the `safetensors` crate uses needs
//! `alloc`).
//!
//! What is accepted is a subset of what the `safetensors` crate accepts
//! (tested against it, differentially fuzzed in `fuzz/`), stricter where
//! the engine's files never need the freedom:
//!
//! * tensor names and dtypes must not contain JSON escapes (a name is then
//!   its raw text, borrowed as it stands; the converter never writes one);
//! * a tensor entry has exactly the three fields (no unknown ones, so no
//!   arbitrary nested values to skip: parsing recursion stays at three
//!   levels, the stack is bounded whatever the input);
//! * a shape has at most [`DIMS_CAP`] dimensions, the header at most
//!   [`limits::MAX_HEADER_BYTES`], the file at most [`limits::MAX_TENSORS`]
//!   tensors.
//!
//! It is looser in one way: tensors need not tile the data section (gaps
//! and overlaps are allowed, each entry only has to lie inside it and hold
//! exactly `elements * dtype size` bytes for the dtypes the `safetensors`
//! crate knows); [`Header::contiguous_in_order`] tells whether they tile it
//! in JSON order, which is what a loader that wants the crate's layout
//! checks. Names are not checked for repeats (without an allocator that
//! costs a quadratic scan; a loader matching entries against its tensor
//! table in order rejects a repeat anyway); [`Header::meta`] returns the
//! last of repeated metadata keys, as the crate's map does.
//!
//! `serde-json-core` (0.7, checked by experiment and by reading it) hands
//! strings out raw, as the bytes between the quotes, without checking
//! their escapes or rejecting raw control characters, and skips unknown
//! fields leniently. So this module never asks it to skip anything and
//! checks every string it keeps itself ([`JsonStr`]), to JSON's grammar:
//! valid escapes, surrogates paired, no control characters.

// Parsing untrusted bytes: no unchecked index, no unchecked arithmetic.
#![deny(clippy::indexing_slicing, clippy::arithmetic_side_effects)]

use core::fmt;

use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde_json_core::de::{Deserializer, Error as JsonError};

use crate::error::{Dims, LoadError, DIMS_CAP};
use crate::format::limits;

/// The reserved key of the metadata object.
const META_KEY: &str = "__metadata__";

// Reasons of `LoadError::Safetensors` (named so that tests match them).
const SHORT: &str = "file shorter than the 8-byte header length";
const BEYOND_FILE: &str = "header length reaches beyond the end of the file";
const NOT_UTF8: &str = "header is not UTF-8";
const NOT_JSON: &str = "header is not well-formed JSON";
const EOF: &str = "header JSON ends early";
const TRAILING: &str = "header JSON has more than whitespace after the object";
const NOT_OBJECT: &str = "header is not a JSON object";
const ENTRY_NOT_OBJECT: &str = "a tensor entry is not an object";
const ESCAPED_NAME: &str = "a tensor name contains JSON escapes";
const ESCAPED_DTYPE: &str = "a tensor dtype contains JSON escapes";
const CONTROL: &str = "a header string contains a control character or an invalid escape";
const UNKNOWN_FIELD: &str = "a tensor entry has a field other than dtype, shape and data_offsets";
const REPEATED_FIELD: &str = "a tensor entry has a field twice";
const MISSING_FIELD: &str = "a tensor entry lacks dtype, shape or data_offsets";
const DTYPE: &str = "a tensor dtype is not a string";
const SHAPE: &str = "a tensor shape is not an array of non-negative integers";
const OFFSETS: &str = "a tensor's data_offsets are not [begin, end] (two non-negative integers)";
const REVERSED: &str = "a tensor's data_offsets are reversed (begin > end)";
const BEYOND_DATA: &str = "a tensor's data_offsets reach beyond the data section";
const ELEMENTS: &str = "a tensor's element count overflows";
const LENGTH: &str = "a tensor's byte length does not match its shape and dtype";
const INTERNAL: &str = "header string outside the header (internal)";
// Reasons of `LoadError::Metadata`.
const META_TWICE: &str = "__metadata__ appears twice";
const META_NOT_OBJECT: &str = "__metadata__ is not an object";
const META_VALUE: &str = "a __metadata__ value is not a string";
const BAD_ESCAPE: &str = "a metadata string has an invalid JSON escape";

/// A checked safetensors header borrowed from the file's bytes.
#[derive(Clone, Copy)]
pub struct Header<'a> {
    /// The JSON text (checked UTF-8).
    json: &'a str,
    data: &'a [u8],
    data_start: usize,
    tensors: usize,
    contiguous: bool,
    /// `json[meta.0..meta.1]` is the `__metadata__` object (None: no or
    /// an empty one).
    meta: Option<(usize, usize)>,
}

/// A JSON string of the header as written: the text between the quotes,
/// escapes kept (checked well-formed). Compare it with
/// [`JsonStr::eq_str`]: two spellings of one string (`"\u0041"`, `"A"`)
/// are equal.
#[derive(Clone, Copy, Debug)]
pub struct JsonStr<'a> {
    raw: &'a str,
}

/// One tensor entry of the header.
#[derive(Clone)]
pub struct TensorEntry<'a> {
    /// The name (never contains a JSON escape: those are rejected).
    pub name: &'a str,
    /// The dtype as written (`"F32"`, `"F16"`, ...).
    pub dtype: &'a str,
    /// The shape (at most [`DIMS_CAP`] dimensions).
    pub shape: Dims,
    /// `data_offsets`: begin and end, relative to the data section.
    pub offsets: [usize; 2],
    /// The tensor's bytes, borrowed from the file.
    pub data: &'a [u8],
}

impl fmt::Debug for Header<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Header")
            .field("header_bytes", &self.json.len())
            .field("data_bytes", &self.data.len())
            .field("tensors", &self.tensors)
            .field("contiguous", &self.contiguous)
            .finish()
    }
}

impl fmt::Debug for TensorEntry<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TensorEntry")
            .field("name", &self.name)
            .field("dtype", &self.dtype)
            .field("shape", &self.shape)
            .field("offsets", &self.offsets)
            .finish()
    }
}

impl<'a> Header<'a> {
    /// Validate the header of a safetensors file: the length (at most
    /// [`limits::MAX_HEADER_BYTES`], inside the file), UTF-8, one JSON
    /// object with only whitespace after it (writers pad with spaces), at
    /// most one `__metadata__` (an object of strings, or `null`), and every
    /// other key a tensor entry whose `data_offsets` lie inside the data
    /// section and, for the dtypes the `safetensors` crate knows, hold
    /// exactly its shape's bytes.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, LoadError> {
        let len: [u8; 8] =
            bytes.get(..8).and_then(|b| b.try_into().ok()).ok_or(LoadError::Safetensors { reason: SHORT })?;
        let n = u64::from_le_bytes(len);
        let n = match usize::try_from(n) {
            Ok(n) if n <= limits::MAX_HEADER_BYTES => n,
            _ => {
                return Err(LoadError::Limit {
                    what: "safetensors header bytes",
                    value: usize::try_from(n).unwrap_or(usize::MAX),
                    limit: limits::MAX_HEADER_BYTES,
                })
            }
        };
        let data_start = n.checked_add(8).ok_or(LoadError::Safetensors { reason: BEYOND_FILE })?;
        let (json, data) = match (bytes.get(8..data_start), bytes.get(data_start..)) {
            (Some(j), Some(d)) => (j, d),
            _ => return Err(LoadError::Safetensors { reason: BEYOND_FILE }),
        };
        let json = core::str::from_utf8(json).map_err(|_| LoadError::Safetensors { reason: NOT_UTF8 })?;
        let mut walk = Walk::new(json, data, None);
        walk.run()?;
        walk.contiguous &= walk.prev_end == data.len();
        let meta = match walk.meta_keys {
            Some((first, last)) => {
                Some(object_span(json, first, last).ok_or(LoadError::Safetensors { reason: INTERNAL })?)
            }
            None => None,
        };
        Ok(Self { json, data, data_start, tensors: walk.tensors, contiguous: walk.contiguous, meta })
    }

    /// The data section: the bytes after the header.
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Where the data section starts in the file (8 + header length).
    pub fn data_start(&self) -> usize {
        self.data_start
    }

    /// The header's JSON text.
    pub fn json(&self) -> &'a str {
        self.json
    }

    /// The `__metadata__` value of `key` (compared after unescaping),
    /// still JSON-escaped; the last one if the key repeats.
    pub fn meta(&self, key: &str) -> Option<JsonStr<'a>> {
        let (begin, end) = self.meta?;
        let object = self.json.get(begin..end)?;
        let mut de = Deserializer::new(object.as_bytes(), None);
        Lookup { key }.deserialize(&mut de).ok().flatten()
    }

    /// Number of tensor entries.
    pub fn tensor_count(&self) -> usize {
        self.tensors
    }

    /// Whether the entries, in JSON order, tile the data section from 0 to
    /// its end (each one starts where the one before ends; no tensors: the
    /// data section is empty).
    pub fn contiguous_in_order(&self) -> bool {
        self.contiguous
    }

    /// Visit the tensor entries in JSON order. The first error `f` returns
    /// stops the walk and is returned.
    pub fn for_each_tensor(
        &self,
        mut f: impl FnMut(TensorEntry<'a>) -> Result<(), LoadError>,
    ) -> Result<(), LoadError> {
        Walk::new(self.json, self.data, Some(&mut f)).run()
    }
}

/// The span `(begin, end)` of the object whose first key starts at byte
/// `first` and whose last value ends at byte `last` (both exclusive of the
/// quotes): between `{` and the first key's quote, and between the last
/// value's quote and `}`, a checked JSON object holds only whitespace.
fn object_span(json: &str, first: usize, last: usize) -> Option<(usize, usize)> {
    let b = json.as_bytes();
    let quote = first.checked_sub(1)?;
    let open = b.get(..quote)?.iter().rposition(|c| !is_ws(*c))?;
    let after = last.checked_add(1)?;
    let close = after.checked_add(b.get(after..)?.iter().position(|c| !is_ws(*c))?)?;
    (b.get(open) == Some(&b'{') && b.get(close) == Some(&b'}')).then_some((open, close.checked_add(1)?))
}

fn is_ws(c: u8) -> bool {
    matches!(c, b' ' | b'\t' | b'\n' | b'\r')
}

/// Bits per element of the dtypes the `safetensors` crate knows.
fn dtype_bits(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "F4" => 4,
        "F6_E2M3" | "F6_E3M2" => 6,
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" | "F8_E8M0" | "F8_E4M3FNUZ" | "F8_E5M2FNUZ" => 8,
        "I16" | "U16" | "F16" | "BF16" => 16,
        "I32" | "U32" | "F32" => 32,
        "I64" | "U64" | "F64" | "C64" => 64,
        _ => return None,
    })
}

/// What the walk is reading: names the error of a value of the wrong type.
#[derive(Clone, Copy)]
enum At {
    Top,
    Meta,
    MetaValue,
    Entry,
    Dtype,
    Shape,
    Offsets,
}

type Visit<'f, 'a> = &'f mut dyn FnMut(TensorEntry<'a>) -> Result<(), LoadError>;

/// One pass over the header JSON: checks, counts and (with `visit`) hands
/// out the tensor entries.
struct Walk<'a, 'f> {
    json: &'a str,
    data: &'a [u8],
    visit: Option<Visit<'f, 'a>>,
    at: At,
    /// A typed error a visitor found (serde's error type carries none).
    err: Option<LoadError>,
    tensors: usize,
    prev_end: usize,
    contiguous: bool,
    meta_seen: bool,
    /// Offsets of the metadata's first key and of the end of its last value.
    meta_keys: Option<(usize, usize)>,
}

impl<'a, 'f> Walk<'a, 'f> {
    fn new(json: &'a str, data: &'a [u8], visit: Option<Visit<'f, 'a>>) -> Self {
        Self {
            json,
            data,
            visit,
            at: At::Top,
            err: None,
            tensors: 0,
            prev_end: 0,
            contiguous: true,
            meta_seen: false,
            meta_keys: None,
        }
    }

    fn run(&mut self) -> Result<(), LoadError> {
        let json = self.json;
        let mut de = Deserializer::new(json.as_bytes(), None);
        if let Err(e) = Top(self).deserialize(&mut de) {
            return Err(self.err.take().unwrap_or_else(|| self.json_error(e)));
        }
        de.end().map(|_| ()).map_err(|_| LoadError::Safetensors { reason: TRAILING })
    }

    /// The error for a JSON-level failure while reading `self.at`.
    fn json_error(&self, e: JsonError) -> LoadError {
        let safetensors = |reason| LoadError::Safetensors { reason };
        match (e, self.at) {
            (
                JsonError::EofWhileParsingList
                | JsonError::EofWhileParsingObject
                | JsonError::EofWhileParsingString
                | JsonError::EofWhileParsingValue,
                _,
            ) => safetensors(EOF),
            (JsonError::InvalidType, At::Top) => safetensors(NOT_OBJECT),
            (JsonError::InvalidType, At::Meta) => LoadError::Metadata { what: META_NOT_OBJECT },
            (JsonError::InvalidType, At::Entry) => safetensors(ENTRY_NOT_OBJECT),
            (_, At::MetaValue) => LoadError::Metadata { what: META_VALUE },
            (_, At::Dtype) => safetensors(DTYPE),
            (_, At::Shape) => safetensors(SHAPE),
            (_, At::Offsets) => safetensors(OFFSETS),
            _ => safetensors(NOT_JSON),
        }
    }

    /// Record `e` and return the serde error that unwinds the parse.
    fn fail<E: de::Error>(&mut self, e: LoadError) -> E {
        self.err = Some(e);
        E::custom("")
    }

    /// Byte offset of `s` (a string the parser borrowed) in the header.
    fn offset_of(&self, s: &str) -> Option<usize> {
        let off = (s.as_ptr() as usize).checked_sub(self.json.as_ptr() as usize)?;
        (off.checked_add(s.len())? <= self.json.len()).then_some(off)
    }

    /// Check one entry's fields against the data section; hand it out.
    fn entry<E: de::Error>(
        &mut self,
        name: &'a str,
        dtype: &'a str,
        shape: Dims,
        offsets: [usize; 2],
    ) -> Result<(), E> {
        let [begin, end] = offsets;
        if begin > end {
            return Err(self.fail(LoadError::Safetensors { reason: REVERSED }));
        }
        let Some(data) = self.data.get(begin..end) else {
            return Err(self.fail(LoadError::Safetensors { reason: BEYOND_DATA }));
        };
        let Some(elements) = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)) else {
            return Err(self.fail(LoadError::Safetensors { reason: ELEMENTS }));
        };
        if let Some(bits) = dtype_bits(dtype) {
            let bytes = elements.checked_mul(bits).filter(|b| b % 8 == 0).map(|b| b / 8);
            if bytes != Some(data.len()) {
                return Err(self.fail(LoadError::Safetensors { reason: LENGTH }));
            }
        }
        self.contiguous &= begin == self.prev_end;
        self.prev_end = end;
        if let Some(visit) = self.visit.as_mut() {
            if let Err(e) = visit(TensorEntry { name, dtype, shape, offsets, data }) {
                return Err(self.fail(e));
            }
        }
        Ok(())
    }
}

/// A raw string of the header with no escapes (names, dtypes).
fn plain<'a, E: de::Error>(walk: &mut Walk<'_, '_>, s: &'a str, escaped: &'static str) -> Result<&'a str, E> {
    if s.contains('\\') {
        return Err(walk.fail(LoadError::Safetensors { reason: escaped }));
    }
    if s.bytes().any(|b| b < 0x20) {
        return Err(walk.fail(LoadError::Safetensors { reason: CONTROL }));
    }
    Ok(s)
}

/// A raw string of the header checked against JSON's string grammar.
fn checked<'a, E: de::Error>(walk: &mut Walk<'_, '_>, s: &'a str) -> Result<JsonStr<'a>, E> {
    let js = JsonStr { raw: s };
    if js.chars().any(|c| c.is_err()) {
        return Err(walk.fail(LoadError::Safetensors { reason: CONTROL }));
    }
    Ok(js)
}

/// The top-level object.
struct Top<'w, 'a, 'f>(&'w mut Walk<'a, 'f>);

impl<'a> DeserializeSeed<'a> for Top<'_, 'a, '_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'a>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self)
    }
}

impl<'a> Visitor<'a> for Top<'_, 'a, '_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a safetensors header object")
    }
    fn visit_map<A: MapAccess<'a>>(self, mut map: A) -> Result<(), A::Error> {
        let walk = self.0;
        while let Some(key) = map.next_key::<&'a str>()? {
            if key == META_KEY {
                if walk.meta_seen {
                    return Err(walk.fail(LoadError::Metadata { what: META_TWICE }));
                }
                walk.meta_seen = true;
                walk.at = At::Meta;
                map.next_value_seed(Meta(&mut *walk))?;
            } else {
                let name = plain(walk, key, ESCAPED_NAME)?;
                walk.tensors = walk.tensors.saturating_add(1);
                if walk.tensors > limits::MAX_TENSORS {
                    let e = LoadError::Limit { what: "tensor count", value: walk.tensors, limit: limits::MAX_TENSORS };
                    return Err(walk.fail(e));
                }
                walk.at = At::Entry;
                map.next_value_seed(Entry { walk: &mut *walk, name })?;
            }
            walk.at = At::Top;
        }
        Ok(())
    }
}

/// The `__metadata__` value: an object of strings, or `null`.
struct Meta<'w, 'a, 'f>(&'w mut Walk<'a, 'f>);

impl<'a> DeserializeSeed<'a> for Meta<'_, 'a, '_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'a>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_option(self)
    }
}

impl<'a> Visitor<'a> for Meta<'_, 'a, '_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an object of strings")
    }
    fn visit_none<E: de::Error>(self) -> Result<(), E> {
        Ok(())
    }
    fn visit_some<D: de::Deserializer<'a>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self)
    }
    fn visit_map<A: MapAccess<'a>>(self, mut map: A) -> Result<(), A::Error> {
        let walk = self.0;
        let mut first = None;
        let mut last = None;
        while let Some(key) = map.next_key::<&'a str>()? {
            checked(walk, key)?;
            walk.at = At::MetaValue;
            let value = map.next_value::<&'a str>()?;
            walk.at = At::Meta;
            checked(walk, value)?;
            if first.is_none() {
                first =
                    Some(walk.offset_of(key).ok_or_else(|| walk.fail(LoadError::Safetensors { reason: INTERNAL }))?);
            }
            let end = walk.offset_of(value).and_then(|o| o.checked_add(value.len()));
            last = Some(end.ok_or_else(|| walk.fail(LoadError::Safetensors { reason: INTERNAL }))?);
        }
        walk.meta_keys = first.zip(last);
        Ok(())
    }
}

/// Re-reads a checked metadata object for one key.
struct Lookup<'k> {
    key: &'k str,
}

impl<'a> DeserializeSeed<'a> for Lookup<'_> {
    type Value = Option<JsonStr<'a>>;
    fn deserialize<D: de::Deserializer<'a>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'a> Visitor<'a> for Lookup<'_> {
    type Value = Option<JsonStr<'a>>;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an object of strings")
    }
    fn visit_map<A: MapAccess<'a>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut found = None;
        while let Some(key) = map.next_key::<&'a str>()? {
            let value = map.next_value::<&'a str>()?;
            if (JsonStr { raw: key }).eq_str(self.key) {
                found = Some(JsonStr { raw: value });
            }
        }
        Ok(found)
    }
}

/// One tensor entry.
struct Entry<'w, 'a, 'f> {
    walk: &'w mut Walk<'a, 'f>,
    name: &'a str,
}

impl<'a> DeserializeSeed<'a> for Entry<'_, 'a, '_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'a>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self)
    }
}

impl<'a> Visitor<'a> for Entry<'_, 'a, '_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a tensor entry")
    }
    fn visit_map<A: MapAccess<'a>>(self, mut map: A) -> Result<(), A::Error> {
        let walk = self.walk;
        let (mut dtype, mut shape, mut offsets) = (None, None, None);
        while let Some(key) = map.next_key::<&'a str>()? {
            let repeated = match key {
                "dtype" => {
                    walk.at = At::Dtype;
                    let s = map.next_value::<&'a str>()?;
                    dtype.replace(plain(walk, s, ESCAPED_DTYPE)?).is_some()
                }
                "shape" => {
                    walk.at = At::Shape;
                    shape.replace(map.next_value_seed(Shape(&mut *walk))?).is_some()
                }
                "data_offsets" => {
                    walk.at = At::Offsets;
                    offsets.replace(map.next_value_seed(Offsets(&mut *walk))?).is_some()
                }
                _ => return Err(walk.fail(LoadError::Safetensors { reason: UNKNOWN_FIELD })),
            };
            if repeated {
                return Err(walk.fail(LoadError::Safetensors { reason: REPEATED_FIELD }));
            }
            walk.at = At::Entry;
        }
        match (dtype, shape, offsets) {
            (Some(dtype), Some(shape), Some(offsets)) => walk.entry(self.name, dtype, shape, offsets),
            _ => Err(walk.fail(LoadError::Safetensors { reason: MISSING_FIELD })),
        }
    }
}

/// A shape: an array of at most [`DIMS_CAP`] non-negative integers.
struct Shape<'w, 'a, 'f>(&'w mut Walk<'a, 'f>);

impl<'a> DeserializeSeed<'a> for Shape<'_, 'a, '_> {
    type Value = Dims;
    fn deserialize<D: de::Deserializer<'a>>(self, d: D) -> Result<Dims, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'a> Visitor<'a> for Shape<'_, 'a, '_> {
    type Value = Dims;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of non-negative integers")
    }
    fn visit_seq<A: SeqAccess<'a>>(self, mut seq: A) -> Result<Dims, A::Error> {
        let mut dims = Dims::new();
        let mut count = 0usize;
        while let Some(d) = seq.next_element::<usize>()? {
            // Past the cap, keep reading to report the true count.
            count = count.saturating_add(1);
            let _ = dims.push(d);
        }
        if count > DIMS_CAP {
            return Err(self.0.fail(LoadError::Limit { what: "tensor dimensions", value: count, limit: DIMS_CAP }));
        }
        Ok(dims)
    }
}

/// `data_offsets`: exactly two non-negative integers.
struct Offsets<'w, 'a, 'f>(&'w mut Walk<'a, 'f>);

impl<'a> DeserializeSeed<'a> for Offsets<'_, 'a, '_> {
    type Value = [usize; 2];
    fn deserialize<D: de::Deserializer<'a>>(self, d: D) -> Result<[usize; 2], D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'a> Visitor<'a> for Offsets<'_, 'a, '_> {
    type Value = [usize; 2];
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[begin, end]")
    }
    fn visit_seq<A: SeqAccess<'a>>(self, mut seq: A) -> Result<[usize; 2], A::Error> {
        let begin = seq.next_element::<usize>()?;
        let end = if begin.is_some() { seq.next_element::<usize>()? } else { None };
        let more = if end.is_some() { seq.next_element::<usize>()?.is_some() } else { false };
        match (begin, end, more) {
            (Some(b), Some(e), false) => Ok([b, e]),
            _ => Err(self.0.fail(LoadError::Safetensors { reason: OFFSETS })),
        }
    }
}

impl<'a> JsonStr<'a> {
    /// The text as written between the quotes (escapes kept).
    pub fn raw(&self) -> &'a str {
        self.raw
    }

    /// The characters of the string, escapes decoded; `Err` at a malformed
    /// escape or a raw control character (JSON's grammar, RFC 8259
    /// section 7: escaped UTF-16 surrogates must pair).
    fn chars(&self) -> Unescape<'a> {
        Unescape { rest: self.raw.chars() }
    }

    /// The string unescaped into `buf`. A `buf` too small is
    /// [`LoadError::Limit`] (`value`: the bytes it needs).
    pub fn unescape<'b>(&self, buf: &'b mut [u8]) -> Result<&'b str, LoadError> {
        let mut len = 0usize;
        let mut fits = true;
        for c in self.chars() {
            let c = c.map_err(|()| LoadError::Metadata { what: BAD_ESCAPE })?;
            let mut utf8 = [0u8; 4];
            let bytes = c.encode_utf8(&mut utf8).as_bytes();
            let end = len.saturating_add(bytes.len());
            match buf.get_mut(len..end) {
                Some(dst) if fits => dst.copy_from_slice(bytes),
                _ => fits = false,
            }
            len = end;
        }
        if !fits {
            return Err(LoadError::Limit { what: "metadata unescape buffer bytes", value: len, limit: buf.len() });
        }
        let out = buf.get(..len).ok_or(LoadError::Metadata { what: BAD_ESCAPE })?;
        core::str::from_utf8(out).map_err(|_| LoadError::Metadata { what: BAD_ESCAPE })
    }

    /// Whether the unescaped string equals `s`.
    pub fn eq_str(&self, s: &str) -> bool {
        let mut want = s.chars();
        for c in self.chars() {
            match (c, want.next()) {
                (Ok(c), Some(w)) if c == w => {}
                _ => return false,
            }
        }
        want.next().is_none()
    }
}

/// Decodes a raw JSON string's escapes.
struct Unescape<'a> {
    rest: core::str::Chars<'a>,
}

impl Unescape<'_> {
    fn hex4(&mut self) -> Result<u32, ()> {
        let mut v = 0u32;
        for _ in 0..4 {
            let d = self.rest.next().and_then(|c| c.to_digit(16)).ok_or(())?;
            v = v.checked_mul(16).and_then(|v| v.checked_add(d)).ok_or(())?;
        }
        Ok(v)
    }
}

impl Iterator for Unescape<'_> {
    type Item = Result<char, ()>;
    fn next(&mut self) -> Option<Self::Item> {
        let c = self.rest.next()?;
        Some(match c {
            '\u{0}'..='\u{1f}' => Err(()),
            '\\' => match self.rest.next() {
                Some('"') => Ok('"'),
                Some('\\') => Ok('\\'),
                Some('/') => Ok('/'),
                Some('b') => Ok('\u{8}'),
                Some('f') => Ok('\u{c}'),
                Some('n') => Ok('\n'),
                Some('r') => Ok('\r'),
                Some('t') => Ok('\t'),
                Some('u') => self.hex4().and_then(|hi| match hi {
                    0xD800..=0xDBFF => {
                        if (self.rest.next(), self.rest.next()) != (Some('\\'), Some('u')) {
                            return Err(());
                        }
                        let lo = self.hex4()?;
                        if !(0xDC00..=0xDFFF).contains(&lo) {
                            return Err(());
                        }
                        // Both halves are in range: no overflow, no wrap.
                        let v = ((hi & 0x3ff) << 10 | (lo & 0x3ff)).checked_add(0x1_0000).ok_or(())?;
                        char::from_u32(v).ok_or(())
                    }
                    v => char::from_u32(v).ok_or(()),
                }),
                _ => Err(()),
            },
            c => Ok(c),
        })
    }
}

/// Writing a header (the prepacked writer's; allocates).
#[cfg(feature = "alloc")]
mod write {
    use alloc::string::String;
    use alloc::vec::Vec;
    use core::fmt::Write as _;

    use super::META_KEY;
    use crate::error::{LoadError, DIMS_CAP};
    use crate::format::limits;

    const NEEDS_ESCAPE: &str = "a tensor name or dtype would need JSON escapes";

    /// A safetensors header: the 8-byte length and the JSON, `__metadata__`
    /// first (left out when `meta` is empty), then `tensors` (name, dtype,
    /// shape, data offsets) in the order given, padded with spaces so that
    /// the data section starts on a multiple of `align` (>= 1). Names and
    /// dtypes must need no JSON escapes ([`super::Header::parse`] rejects
    /// escaped ones); metadata strings are escaped as needed.
    pub fn write_header(
        meta: &[(&str, &str)],
        tensors: &[(&str, &str, &[usize], [usize; 2])],
        align: usize,
    ) -> Result<Vec<u8>, LoadError> {
        if align == 0 {
            return Err(LoadError::Layout { what: "header alignment 0" });
        }
        let quote = |s: &str| serde_json::to_string(s).map_err(|_| LoadError::Metadata { what: "unwritable string" });
        let mut json = String::from("{");
        if !meta.is_empty() {
            json.push_str("\"__metadata__\":{");
            for (i, (k, v)) in meta.iter().enumerate() {
                if i > 0 {
                    json.push(',');
                }
                json.push_str(&quote(k)?);
                json.push(':');
                json.push_str(&quote(v)?);
            }
            json.push('}');
        }
        for (i, (name, dtype, shape, [begin, end])) in tensors.iter().enumerate() {
            let plain = |s: &str| !s.chars().any(|c| c == '"' || c == '\\' || c < ' ');
            if !plain(name) || !plain(dtype) || *name == META_KEY {
                return Err(LoadError::Safetensors { reason: NEEDS_ESCAPE });
            }
            if shape.len() > DIMS_CAP {
                return Err(LoadError::Limit { what: "tensor dimensions", value: shape.len(), limit: DIMS_CAP });
            }
            if begin > end {
                return Err(LoadError::Safetensors { reason: super::REVERSED });
            }
            if i > 0 || !meta.is_empty() {
                json.push(',');
            }
            let _ = write!(json, "\"{name}\":{{\"dtype\":\"{dtype}\",\"shape\":[");
            for (j, d) in shape.iter().enumerate() {
                let _ = write!(json, "{}{d}", if j > 0 { "," } else { "" });
            }
            let _ = write!(json, "],\"data_offsets\":[{begin},{end}]}}");
        }
        json.push('}');
        // 8 + len rounded up to a multiple of `align`, as spaces.
        let total = json.len().checked_add(8).and_then(|n| n.checked_next_multiple_of(align));
        let n = total.and_then(|t| t.checked_sub(8)).filter(|&n| n <= limits::MAX_HEADER_BYTES);
        let Some(n) = n else {
            return Err(LoadError::Limit {
                what: "safetensors header bytes",
                value: json.len(),
                limit: limits::MAX_HEADER_BYTES,
            });
        };
        let mut out = Vec::with_capacity(n.saturating_add(8));
        out.extend_from_slice(&(n as u64).to_le_bytes());
        out.extend_from_slice(json.as_bytes());
        out.resize(n.saturating_add(8), b' ');
        Ok(out)
    }
}

#[cfg(feature = "alloc")]
pub use write::write_header;

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing, clippy::arithmetic_side_effects)] // tests

    use alloc::string::String;
    use alloc::vec::Vec;
    use alloc::{format, vec};

    use super::*;

    /// A file: the length, `json` padded with `pad` spaces, `data` bytes
    /// counting up.
    fn file_padded(json: &str, pad: usize, data: usize) -> Vec<u8> {
        let n = json.len() + pad;
        let mut b = (n as u64).to_le_bytes().to_vec();
        b.extend_from_slice(json.as_bytes());
        b.resize(8 + n, b' ');
        b.extend((0..data).map(|i| i as u8));
        b
    }

    fn file(json: &str, data: usize) -> Vec<u8> {
        file_padded(json, 0, data)
    }

    /// Name, dtype, shape, offsets and data length of each entry.
    type Row = (String, String, Vec<usize>, [usize; 2], usize);

    fn entries(h: &Header<'_>) -> Vec<Row> {
        let mut v = Vec::new();
        h.for_each_tensor(|t| {
            v.push((t.name.into(), t.dtype.into(), t.shape.to_vec(), t.offsets, t.data.len()));
            Ok(())
        })
        .unwrap();
        v
    }

    fn st(reason: &'static str) -> LoadError {
        LoadError::Safetensors { reason }
    }

    #[test]
    fn a_hand_written_header_reads_back() {
        // The config JSON as a converter writes it: quotes and backslashes
        // escaped, a \u escape, a surrogate pair and an escaped slash.
        let json = r#"{"__metadata__":{"gaze_detr.config":"{\"a\":1,\"s\":\"x\\\\y\"}","uni":"caf\u00e9 \ud83d\ude00 \/\t","k\u0065y":"first","key":"second"},"w":{"dtype":"F32","shape":[2,1],"data_offsets":[0,8]},"b":{"data_offsets":[8,11],"shape":[3],"dtype":"U8"}}"#;
        let bytes = file_padded(json, 5, 11);
        let h = Header::parse(&bytes).unwrap();
        assert_eq!(h.data_start(), 8 + json.len() + 5);
        assert_eq!(h.data().as_ptr(), bytes[8 + json.len() + 5..].as_ptr());
        assert_eq!(h.data().len(), 11);
        assert_eq!(h.tensor_count(), 2);
        assert!(h.contiguous_in_order());
        let mut buf = [0u8; 64];
        let cfg = h.meta("gaze_detr.config").unwrap();
        assert_eq!(cfg.raw(), r#"{\"a\":1,\"s\":\"x\\\\y\"}"#);
        assert_eq!(cfg.unescape(&mut buf).unwrap(), r#"{"a":1,"s":"x\\y"}"#);
        assert!(cfg.eq_str(r#"{"a":1,"s":"x\\y"}"#) && !cfg.eq_str(r#"{"a":1,"s":"x\\y""#));
        assert_eq!(h.meta("uni").unwrap().unescape(&mut buf).unwrap(), "café 😀 /\t");
        // A key written with an escape is found by its text; a repeated
        // key gives the last value.
        assert_eq!(h.meta("key").unwrap().unescape(&mut buf).unwrap(), "second");
        assert!(h.meta("kex").is_none() && h.meta("ke").is_none() && h.meta("keyy").is_none());
        // Too small a buffer: a Limit naming the bytes needed.
        assert_eq!(
            cfg.unescape(&mut [0u8; 17]),
            Err(LoadError::Limit { what: "metadata unescape buffer bytes", value: 18, limit: 17 })
        );
        assert_eq!(cfg.unescape(&mut [0u8; 18]).unwrap().len(), 18);
        assert_eq!(
            entries(&h),
            vec![("w".into(), "F32".into(), vec![2, 1], [0, 8], 8), ("b".into(), "U8".into(), vec![3], [8, 11], 3)]
        );
        // Each entry's data is the file's bytes in place.
        let mut ptrs = Vec::new();
        h.for_each_tensor(|t| {
            ptrs.push(t.data.as_ptr());
            Ok(())
        })
        .unwrap();
        assert_eq!(ptrs, [bytes[h.data_start()..].as_ptr(), bytes[h.data_start() + 8..].as_ptr()]);
        assert_eq!(h.data()[8..], [8u8, 9, 10]);
    }

    #[test]
    fn a_callback_error_stops_the_walk() {
        let json = r#"{"a":{"dtype":"U8","shape":[1],"data_offsets":[0,1]},"b":{"dtype":"U8","shape":[1],"data_offsets":[1,2]}}"#;
        let bytes = file(json, 2);
        let h = Header::parse(&bytes).unwrap();
        let mut seen = 0;
        let e = LoadError::Layout { what: "test" };
        assert_eq!(
            h.for_each_tensor(|_| {
                seen += 1;
                Err(e.clone())
            }),
            Err(e)
        );
        assert_eq!(seen, 1);
    }

    #[test]
    fn empty_and_null_metadata_and_no_tensors() {
        for json in ["{}", " \n{ }\t", r#"{"__metadata__":{}}"#, r#"{"__metadata__":null}"#] {
            let bytes = file(json, 0);
            let h = Header::parse(&bytes).unwrap();
            assert_eq!(h.tensor_count(), 0, "{json}");
            assert!(h.contiguous_in_order() && h.meta("").is_none(), "{json}");
        }
        // No tensors, but data: nothing tiles it.
        assert!(!Header::parse(&file("{}", 1)).unwrap().contiguous_in_order());
    }

    #[test]
    fn contiguity_in_json_order() {
        let t = |name: &str, b: usize, e: usize| {
            format!(r#""{name}":{{"dtype":"U8","shape":[{}],"data_offsets":[{b},{e}]}}"#, e - b)
        };
        let cases = [
            (format!("{{{},{}}}", t("a", 0, 2), t("b", 2, 3)), 3, true),
            // Sorted by offset they tile, in JSON order they do not.
            (format!("{{{},{}}}", t("b", 2, 3), t("a", 0, 2)), 3, false),
            // A gap, a short end, an overlap.
            (format!("{{{},{}}}", t("a", 0, 1), t("b", 2, 3)), 3, false),
            (format!("{{{},{}}}", t("a", 0, 1), t("b", 1, 2)), 3, false),
            (format!("{{{},{}}}", t("a", 0, 2), t("b", 1, 3)), 3, false),
            // Empty tensors anywhere.
            (format!("{{{},{},{}}}", t("a", 0, 0), t("b", 0, 3), t("c", 3, 3)), 3, true),
        ];
        for (json, data, want) in cases {
            let bytes = file(&json, data);
            assert_eq!(Header::parse(&bytes).unwrap().contiguous_in_order(), want, "{json}");
        }
    }

    #[test]
    fn dtype_sizes_and_unknown_dtypes() {
        let one = |dtype: &str, shape: &str, len: usize| {
            let json = format!(r#"{{"t":{{"dtype":"{dtype}","shape":{shape},"data_offsets":[0,{len}]}}}}"#);
            Header::parse(&file(&json, len)).map(|_| ())
        };
        for (dtype, size) in [("F64", 8), ("I64", 8), ("F32", 4), ("BF16", 2), ("F16", 2), ("I8", 1), ("BOOL", 1)] {
            assert_eq!(one(dtype, "[3,2]", 6 * size), Ok(()), "{dtype}");
            assert_eq!(one(dtype, "[3,2]", 6 * size - 1), Err(st(LENGTH)), "{dtype}");
            assert_eq!(one(dtype, "[3,2]", 6 * size + 1), Err(st(LENGTH)), "{dtype}");
        }
        // Four-bit values: whole bytes only.
        assert_eq!(one("F4", "[4]", 2), Ok(()));
        assert_eq!(one("F4", "[3]", 2), Err(st(LENGTH)));
        // A scalar has one element; a zero dimension none.
        assert_eq!(one("F32", "[]", 4), Ok(()));
        assert_eq!(one("F32", "[0,7]", 0), Ok(()));
        // An unknown dtype: only the bounds are checked.
        assert_eq!(one("Q3", "[5]", 1), Ok(()));
        // Elements overflowing usize, with a known or unknown dtype.
        let huge = format!("[{},{}]", 1usize << 40, 1usize << 40);
        assert_eq!(one("F32", &huge, 4), Err(st(ELEMENTS)));
        assert_eq!(one("Q3", &huge, 4), Err(st(ELEMENTS)));
        // Elements times bits overflowing.
        assert_eq!(one("F64", &format!("[{}]", usize::MAX / 4), 4), Err(st(LENGTH)));
    }

    #[test]
    fn every_rejection_is_its_typed_error() {
        let entry = r#"{"dtype":"U8","shape":[2],"data_offsets":[0,2]}"#;
        let with = |tensor: &str| format!(r#"{{"__metadata__":{{"k":"v"}},"t":{tensor}}}"#);
        let deep = |open: &str, n: usize| open.repeat(n);
        let cases: Vec<(String, LoadError)> = vec![
            (String::from("{} x"), st(TRAILING)),
            (String::from("{}{}"), st(TRAILING)),
            (String::from("{}\0"), st(TRAILING)),
            (String::from("[]"), st(NOT_OBJECT)),
            (String::from("\"x\""), st(NOT_OBJECT)),
            (String::from("7"), st(NOT_OBJECT)),
            (String::new(), st(EOF)),
            (String::from(r#"{"t":{"dtype":"U8","shape":[2"#), st(EOF)),
            (String::from(r#"{"t":1}"#), st(ENTRY_NOT_OBJECT)),
            (String::from(r#"{"t":{"dtype":"U8"} "#), st(MISSING_FIELD)),
            (String::from(r#"{"t" {}}"#), st(NOT_JSON)),
            (format!(r#"{{"t":{entry}"u":{entry}}}"#), st(NOT_JSON)),
            (String::from(r#"{"t":{"dtype":"U8",}}"#), st(NOT_JSON)),
            (String::from(r#"{"__metadata__":{"k":1}}"#), LoadError::Metadata { what: META_VALUE }),
            (String::from(r#"{"__metadata__":{"k":{"a":"b"}}}"#), LoadError::Metadata { what: META_VALUE }),
            (String::from(r#"{"__metadata__":{"k":null}}"#), LoadError::Metadata { what: META_VALUE }),
            (String::from(r#"{"__metadata__":["k"]}"#), LoadError::Metadata { what: META_NOT_OBJECT }),
            (String::from(r#"{"__metadata__":"k"}"#), LoadError::Metadata { what: META_NOT_OBJECT }),
            (String::from(r#"{"__metadata__":{},"__metadata__":{}}"#), LoadError::Metadata { what: META_TWICE }),
            (String::from(r#"{"__metadata__":null,"__metadata__":{}}"#), LoadError::Metadata { what: META_TWICE }),
            (with(r#"{"dtype":"U8","shape":[1.0],"data_offsets":[0,2]}"#), st(SHAPE)),
            (with(r#"{"dtype":"U8","shape":["2"],"data_offsets":[0,2]}"#), st(SHAPE)),
            (with(r#"{"dtype":"U8","shape":[-2],"data_offsets":[0,2]}"#), st(SHAPE)),
            (with(r#"{"dtype":"U8","shape":[-0],"data_offsets":[0,2]}"#), st(SHAPE)),
            (with(r#"{"dtype":"U8","shape":[02],"data_offsets":[0,2]}"#), st(SHAPE)),
            (with(r#"{"dtype":"U8","shape":2,"data_offsets":[0,2]}"#), st(SHAPE)),
            (with(r#"{"dtype":"U8","shape":[99999999999999999999],"data_offsets":[0,2]}"#), st(SHAPE)),
            (
                with(r#"{"dtype":"U8","shape":[1,1,1,1,1,1,1,1,2],"data_offsets":[0,2]}"#),
                LoadError::Limit { what: "tensor dimensions", value: 9, limit: DIMS_CAP },
            ),
            (
                with(r#"{"dtype":"U8","shape":[1,1,1,1,1,1,1,1,1,1,1,2],"data_offsets":[0,2]}"#),
                LoadError::Limit { what: "tensor dimensions", value: 12, limit: DIMS_CAP },
            ),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":[2,0]}"#), st(REVERSED)),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":[1,3]}"#), st(BEYOND_DATA)),
            (with(r#"{"dtype":"U8","shape":[0],"data_offsets":[3,3]}"#), st(BEYOND_DATA)),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":[0,2,2]}"#), st(OFFSETS)),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":[0]}"#), st(OFFSETS)),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":[]}"#), st(OFFSETS)),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":[0,-2]}"#), st(OFFSETS)),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":{"0":2}}"#), st(OFFSETS)),
            (with(r#"{"dtype":"U8","shape":[3],"data_offsets":[0,2]}"#), st(LENGTH)),
            (with(r#"{"dtype":"F16","shape":[2],"data_offsets":[0,2]}"#), st(LENGTH)),
            (with(r#"{"dtype":7,"shape":[2],"data_offsets":[0,2]}"#), st(DTYPE)),
            (with(r#"{"dtype":"U\u0038","shape":[2],"data_offsets":[0,2]}"#), st(ESCAPED_DTYPE)),
            (with(r#"{"dtype":"U8","shape":[2],"data_offsets":[0,2],"x":1}"#), st(UNKNOWN_FIELD)),
            (with(r#"{"dtype":"U8","dtype":"U8","shape":[2],"data_offsets":[0,2]}"#), st(REPEATED_FIELD)),
            (with(r#"{"dtype":"U8","shape":[2]}"#), st(MISSING_FIELD)),
            (String::from(r#"{"t":{}}"#), st(MISSING_FIELD)),
            (format!(r#"{{"\u0074":{entry}}}"#), st(ESCAPED_NAME)),
            (format!(r#"{{"a\"b":{entry}}}"#), st(ESCAPED_NAME)),
            (format!("{{\"a\tb\":{entry}}}"), st(CONTROL)),
            (String::from("{\"__metadata__\":{\"k\":\"a\nb\"}}"), st(CONTROL)),
            (String::from(r#"{"__metadata__":{"k":"a\qb"}}"#), st(CONTROL)),
            (String::from(r#"{"__metadata__":{"k\x":"v"}}"#), st(CONTROL)),
            (String::from(r#"{"__metadata__":{"k":"\u12g4"}}"#), st(CONTROL)),
            (String::from(r#"{"__metadata__":{"k":"\ud800"}}"#), st(CONTROL)),
            (String::from(r#"{"__metadata__":{"k":"\ud800\u0041"}}"#), st(CONTROL)),
            (String::from(r#"{"__metadata__":{"k":"\udc00\ud800"}}"#), st(CONTROL)),
            (String::from(r#"{"__metadata__":{"k":"\\"}}\"#), st(TRAILING)),
            // Deep nesting wherever a value goes: rejected at the first
            // bracket the structure does not allow, no recursion.
            (deep("[", 100_000), st(NOT_OBJECT)),
            (format!(r#"{{"t":{}"#, deep("[", 100_000)), st(ENTRY_NOT_OBJECT)),
            (format!(r#"{{"t":{}"#, deep(r#"{"t":"#, 100_000)), st(UNKNOWN_FIELD)),
            (format!(r#"{{"t":{{"shape":{}"#, deep("[", 100_000)), st(SHAPE)),
            (format!(r#"{{"t":{{"data_offsets":{}"#, deep("[", 100_000)), st(OFFSETS)),
            (
                format!(r#"{{"__metadata__":{{"k":{}"#, deep("{\"k\":", 100_000)),
                LoadError::Metadata { what: META_VALUE },
            ),
            (format!(r#"{{"__metadata__":{}"#, deep("[", 100_000)), LoadError::Metadata { what: META_NOT_OBJECT }),
        ];
        for (json, want) in cases {
            assert_eq!(Header::parse(&file(&json, 2)).map(|_| ()), Err(want), "{}", &json[..json.len().min(120)]);
        }
    }

    #[test]
    fn length_field_rejections() {
        assert_eq!(Header::parse(b"").unwrap_err(), st(SHORT));
        assert_eq!(Header::parse(&[2, 0, 0, 0, 0, 0, 0]).unwrap_err(), st(SHORT));
        // Two bytes of JSON announced, one present; then 3 announced, 2 there.
        assert_eq!(Header::parse(b"\x02\0\0\0\0\0\0\0{").unwrap_err(), st(BEYOND_FILE));
        assert_eq!(Header::parse(b"\x03\0\0\0\0\0\0\0{}").unwrap_err(), st(BEYOND_FILE));
        assert!(Header::parse(b"\x02\0\0\0\0\0\0\0{}").is_ok());
        // Beyond the cap, whether or not the file is that long.
        let cap = limits::MAX_HEADER_BYTES;
        let mut big = ((cap + 1) as u64).to_le_bytes().to_vec();
        big.extend_from_slice(b"{}");
        let limit = |value| LoadError::Limit { what: "safetensors header bytes", value, limit: cap };
        assert_eq!(Header::parse(&big).unwrap_err(), limit(cap + 1));
        big.resize(8 + cap + 1, b' ');
        assert_eq!(Header::parse(&big).unwrap_err(), limit(cap + 1));
        let mut max = u64::MAX.to_le_bytes().to_vec();
        max.extend_from_slice(b"{}");
        assert_eq!(Header::parse(&max).unwrap_err(), limit(usize::MAX));
        // Exactly the cap is accepted.
        let mut at = file_padded("{}", cap - 2, 0);
        assert!(Header::parse(&at).is_ok());
        at.truncate(8 + cap - 1);
        assert_eq!(Header::parse(&at).unwrap_err(), st(BEYOND_FILE));
        // Not UTF-8, inside a string or outside.
        assert_eq!(Header::parse(&file("{\"\u{e9}\":1}", 0)[..]).unwrap_err(), st(ENTRY_NOT_OBJECT));
        let mut bad = file(r#"{"__metadata__":{"k":"ab"}}"#, 0);
        let at = bad.len() - 4;
        bad[at] = 0xff;
        assert_eq!(Header::parse(&bad).unwrap_err(), st(NOT_UTF8));
        assert_eq!(Header::parse(&file_padded("{}", 1, 0)[..10]).unwrap_err(), st(BEYOND_FILE));
        let mut tail = file_padded("{}", 1, 0);
        tail[10] = 0xc3;
        assert_eq!(Header::parse(&tail).unwrap_err(), st(NOT_UTF8));
    }

    #[test]
    fn the_tensor_count_is_capped() {
        let n = limits::MAX_TENSORS;
        let json = |n: usize| {
            let body: Vec<String> =
                (0..n).map(|i| format!(r#""t{i}":{{"dtype":"U8","shape":[0],"data_offsets":[0,0]}}"#)).collect();
            format!("{{{}}}", body.join(","))
        };
        assert_eq!(Header::parse(&file(&json(n), 0)).unwrap().tensor_count(), n);
        assert_eq!(
            Header::parse(&file(&json(n + 1), 0)).unwrap_err(),
            LoadError::Limit { what: "tensor count", value: n + 1, limit: n }
        );
    }

    #[test]
    fn no_byte_change_panics() {
        // Every byte of a valid file replaced by each of a few characters
        // that change JSON structure: an error or a header, never a panic
        // (and for_each_tensor agrees with parse).
        let json = r#"{"__metadata__":{"k\"":"v\\\u00e9"},"a":{"dtype":"F16","shape":[1,2],"data_offsets":[0,4]},"b":{"dtype":"U8","shape":[],"data_offsets":[4,5]}}"#;
        let good = file_padded(json, 3, 5);
        for i in 0..good.len() {
            for c in [0u8, b'"', b'\\', b'{', b'}', b'[', b']', b',', b':', b'1', b'-', b'u', b' ', 0xff, 0xc3] {
                let mut b = good.clone();
                b[i] = c;
                if let Ok(h) = Header::parse(&b) {
                    let mut n = 0;
                    h.for_each_tensor(|_| {
                        n += 1;
                        Ok(())
                    })
                    .unwrap();
                    assert_eq!(n, h.tensor_count());
                    if let Some(v) = h.meta("k\"") {
                        let _ = v.unescape(&mut [0u8; 8]);
                    }
                }
            }
        }
    }

    #[test]
    fn written_headers_read_back_in_order_and_the_crate_accepts_them() {
        let cfg = r#"{"d_model":8,"name":"a \"quoted\" \\ path/é	tab"}"#;
        let meta = [("gaze_detr.format", "gaze-detr-weights"), ("gaze_detr.config", cfg), ("x\"y", "")];
        let shapes: [&[usize]; 3] = [&[2, 3], &[], &[4]];
        // Out of name order, as a prepacked file lays them out.
        let tensors = [
            ("z.w", "F32", shapes[0], [0, 24]),
            ("a.b", "F32", shapes[1], [24, 28]),
            ("m", "F16", shapes[2], [28, 36]),
        ];
        for align in [1, 8, 64, 4096] {
            let mut bytes = write_header(&meta, &tensors, align).unwrap();
            assert_eq!(bytes.len() % align, 0, "align {align}");
            bytes.extend((0..36).map(|i| i as u8));
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            assert_eq!(st.len(), 3);
            let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
            let m = m.metadata().as_ref().unwrap();
            assert_eq!(m.len(), 3);
            assert_eq!(m["gaze_detr.config"], cfg);
            assert_eq!(m["x\"y"], "");
            let h = Header::parse(&bytes).unwrap();
            assert!(h.contiguous_in_order());
            assert_eq!(h.data_start() % align, 0);
            let mut buf = [0u8; 128];
            assert_eq!(h.meta("gaze_detr.config").unwrap().unescape(&mut buf).unwrap(), cfg);
            assert!(h.meta("x\"y").unwrap().eq_str(""));
            let mut i = 0;
            h.for_each_tensor(|t| {
                let (name, dtype, shape, offsets) = tensors[i];
                assert_eq!((t.name, t.dtype, t.shape.as_slice(), t.offsets), (name, dtype, shape, offsets));
                let theirs = st.tensor(name).unwrap();
                assert_eq!((theirs.data().as_ptr(), theirs.data().len()), (t.data.as_ptr(), t.data.len()));
                i += 1;
                Ok(())
            })
            .unwrap();
            assert_eq!(i, 3);
        }
        // No metadata: no __metadata__ key.
        let bare = write_header(&[], &tensors[..1], 1).unwrap();
        assert_eq!(&bare[8..], br#"{"z.w":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]}}"#);
        assert_eq!(&write_header(&[], &[], 1).unwrap()[8..], b"{}");
        // What the reader would reject is not written.
        assert!(write_header(&[], &[("a\"", "F32", &[], [0, 4])], 1).is_err());
        assert!(write_header(&[], &[("a", "F\\", &[], [0, 4])], 1).is_err());
        assert!(write_header(&[], &[("__metadata__", "F32", &[], [0, 4])], 1).is_err());
        assert!(write_header(&[], &[("a", "F32", &[1; 9], [0, 4])], 1).is_err());
        assert!(write_header(&[], &[("a", "F32", &[], [4, 0])], 1).is_err());
        assert!(write_header(&[], &[], 0).is_err());
    }
}
