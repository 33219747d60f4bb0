//! TEMPORARY (lead): a minimal header reader to run the tests until the
//! helper's header.rs is merged.
#![allow(missing_docs, dead_code, unused_variables)]
use crate::error::{Dims, LoadError};
use crate::format::limits;

const BAD: LoadError = LoadError::Safetensors { reason: "malformed header (JSON, offsets or sizes do not match the bytes)" };

#[derive(Debug, Clone, Copy)]
pub struct Header<'a> { json: &'a str, data: &'a [u8], count: usize, contiguous: bool, meta: Option<usize> }
#[derive(Debug, Clone, Copy)]
pub struct JsonStr<'a> { raw: &'a str }
#[derive(Debug)]
pub struct TensorEntry<'a> { pub name: &'a str, pub dtype: &'a str, pub shape: Dims, pub data: &'a [u8] }
#[derive(Debug, Clone)]
pub struct Entries<'a> { json: &'a str, data: &'a [u8], pos: usize, done: bool }

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct EntryJson<'a> { dtype: &'a str, shape: heapless::Vec<usize, 8>, data_offsets: [usize; 2] }

fn ws(s: &str, mut p: usize) -> usize { let b = s.as_bytes(); while p < b.len() && matches!(b[p], b' ' | b'\n' | b'\r' | b'\t') { p += 1; } p }
fn string(s: &str, p: usize) -> Result<(&str, usize), LoadError> {
    let b = s.as_bytes();
    if b.get(p) != Some(&b'"') { return Err(BAD); }
    let mut q = p + 1;
    while q < b.len() { match b[q] { b'\\' => q += 2, b'"' => return Ok((&s[p + 1..q], q + 1)), _ => q += 1 } }
    Err(BAD)
}
/// End of the JSON value starting at `p` (balanced brackets, strings skipped).
fn skip_value(s: &str, p: usize) -> Result<usize, LoadError> {
    let b = s.as_bytes();
    let mut depth = 0usize; let mut q = p;
    loop {
        match b.get(q) {
            None => return Err(BAD),
            Some(b'"') => { let (_, r) = string(s, q)?; q = r; if depth == 0 { return Ok(q); } continue; }
            Some(b'{' | b'[') => depth += 1,
            Some(b'}' | b']') => { depth = depth.checked_sub(1).ok_or(BAD)?; if depth == 0 { return Ok(q + 1); } }
            Some(b',') if depth == 0 => return Ok(q),
            _ => {}
        }
        q += 1;
    }
}
fn elem(dtype: &str) -> Option<usize> { Some(match dtype { "F32" | "I32" | "U32" => 4, "F16" | "BF16" | "I16" | "U16" => 2, "F64" | "I64" | "U64" => 8, "U8" | "I8" | "BOOL" => 1, _ => return None }) }

impl<'a> Entries<'a> {
    pub fn next_entry(&mut self) -> Result<Option<TensorEntry<'a>>, LoadError> {
        loop {
            if self.done { return Ok(None); }
            let s = self.json;
            let mut p = ws(s, self.pos);
            if s.as_bytes().get(p) == Some(&b'}') { self.done = true; return Ok(None); }
            let (key, q) = string(s, p)?;
            p = ws(s, q);
            if s.as_bytes().get(p) != Some(&b':') { return Err(BAD); }
            p = ws(s, p + 1);
            if key == "__metadata__" {
                let (_, used): (heapless::Vec<(), 0>, usize) = (heapless::Vec::new(), skip_object(s, p)?);
                p = used;
            } else {
                if key.contains('\\') { return Err(LoadError::Safetensors { reason: "a tensor name with JSON escapes" }); }
                let end = skip_value(s, p)?;
                let (e, _): (EntryJson<'a>, usize) = serde_json_core::from_str(&s[p..end]).map_err(|_| BAD)?;
                p = end;
                let [a, b] = e.data_offsets;
                let data = self.data.get(a..b).ok_or(BAD)?;
                let n = e.shape.iter().try_fold(1usize, |x, &d| x.checked_mul(d)).ok_or(BAD)?;
                if n.checked_mul(elem(e.dtype).ok_or(BAD)?) != Some(b - a) { return Err(BAD); }
                p = ws(s, p);
                match s.as_bytes().get(p) { Some(b',') => p += 1, Some(b'}') => {}, _ => return Err(BAD) }
                self.pos = p;
                return Ok(Some(TensorEntry { name: key, dtype: e.dtype, shape: e.shape.iter().copied().collect(), data }));
            }
            p = ws(s, p);
            match s.as_bytes().get(p) { Some(b',') => p += 1, Some(b'}') => {}, _ => return Err(BAD) }
            self.pos = p;
        }
    }
}

fn skip_object(s: &str, p: usize) -> Result<usize, LoadError> {
    let b = s.as_bytes();
    if b.get(p) != Some(&b'{') { return Err(BAD); }
    let mut q = ws(s, p + 1);
    if b.get(q) == Some(&b'}') { return Ok(q + 1); }
    loop {
        let (_, r) = string(s, q)?; q = ws(s, r);
        if b.get(q) != Some(&b':') { return Err(BAD); }
        q = ws(s, q + 1);
        let (_, r) = string(s, q)?; q = ws(s, r);
        match b.get(q) { Some(b',') => q = ws(s, q + 1), Some(b'}') => return Ok(q + 1), _ => return Err(BAD) }
    }
}

impl<'a> Header<'a> {
    pub fn parse(bytes: &'a [u8]) -> Result<Self, LoadError> {
        let n = u64::from_le_bytes(bytes.get(..8).ok_or(BAD)?.try_into().map_err(|_| BAD)?);
        if n > limits::MAX_HEADER_BYTES as u64 { return Err(LoadError::Limit { what: "safetensors header bytes", value: n as usize, limit: limits::MAX_HEADER_BYTES }); }
        let n = n as usize;
        let json = core::str::from_utf8(bytes.get(8..8 + n).ok_or(BAD)?).map_err(|_| BAD)?;
        let data = &bytes[8 + n..];
        let p = ws(json, 0);
        if json.as_bytes().get(p) != Some(&b'{') { return Err(BAD); }
        let mut h = Header { json, data, count: 0, contiguous: true, meta: None };
        // metadata position
        let mut e = h.entries();
        let mut end = 0usize;
        while let Some(t) = e.next_entry()? {
            h.count += 1;
            let a = t.data.as_ptr() as usize - data.as_ptr() as usize;
            if a != end { h.contiguous = false; }
            end = a + t.data.len();
        }
        if end != data.len() { h.contiguous = false; }
        if !json[e.pos + 1..].trim().is_empty() { return Err(BAD); }
        Ok(h)
    }
    pub fn data(&self) -> &'a [u8] { self.data }
    pub fn meta(&self, key: &str) -> Option<JsonStr<'a>> {
        let s = self.json;
        let mut p = ws(s, ws(s, 0) + 1);
        loop {
            let (k, q) = string(s, p).ok()?;
            let v = ws(s, ws(s, q) + 1);
            if k == "__metadata__" {
                let b = s.as_bytes();
                let mut q = ws(s, v + 1);
                loop {
                    let (mk, r) = string(s, q).ok()?; let r = ws(s, ws(s, r) + 1);
                    let (mv, r) = string(s, r).ok()?;
                    if mk == key { return Some(JsonStr { raw: mv }); }
                    q = ws(s, r);
                    if b.get(q) != Some(&b',') { return None; }
                    q = ws(s, q + 1);
                }
            }
            p = ws(s, skip_value(s, v).ok()?);
            if s.as_bytes().get(p) != Some(&b',') { return None; }
            p = ws(s, p + 1);
        }
    }
    pub fn tensor_count(&self) -> usize { self.count }
    pub fn for_each_tensor(&self, mut f: impl FnMut(TensorEntry<'a>) -> Result<(), LoadError>) -> Result<(), LoadError> {
        let mut e = self.entries();
        while let Some(t) = e.next_entry()? { f(t)?; }
        Ok(())
    }
    pub fn contiguous_in_order(&self) -> bool { self.contiguous }
    pub fn entries(&self) -> Entries<'a> { Entries { json: self.json, data: self.data, pos: ws(self.json, 0) + 1, done: false } }
}
impl JsonStr<'_> {
    pub fn unescape<'b>(&self, buf: &'b mut [u8]) -> Result<&'b str, LoadError> {
        let mut n = 0; let b = self.raw.as_bytes(); let mut i = 0; let cap = buf.len();
        while i < b.len() {
            let c = if b[i] == b'\\' { i += 1; match b.get(i) { Some(b'"') => b'"', Some(b'\\') => b'\\', Some(b'/') => b'/', Some(b'n') => b'\n', Some(b't') => b'\t', _ => return Err(BAD) } } else { b[i] };
            *buf.get_mut(n).ok_or(LoadError::Limit { what: "metadata value bytes", value: b.len(), limit: cap })? = c;
            n += 1; i += 1;
        }
        core::str::from_utf8(&buf[..n]).map_err(|_| BAD)
    }
    pub fn eq_str(&self, s: &str) -> bool { self.raw == s }
    pub fn raw(&self) -> &str { self.raw }
}

#[cfg(feature = "alloc")]
pub fn write_header(meta: &[(&str, &str)], tensors: &[(&str, &str, &[usize], [usize; 2])], align: usize) -> Result<alloc::vec::Vec<u8>, LoadError> {
    use alloc::string::String;
    let q = |s: &str| serde_json::to_string(s).unwrap_or_default();
    let mut j = String::from("{\"__metadata__\":{");
    for (i, (k, v)) in meta.iter().enumerate() { if i > 0 { j.push(','); } j.push_str(&q(k)); j.push(':'); j.push_str(&q(v)); }
    j.push('}');
    for (n, d, s, [a, b]) in tensors {
        j.push(','); j.push_str(&q(n)); j.push_str(":{\"dtype\":"); j.push_str(&q(d)); j.push_str(",\"shape\":");
        j.push_str(&serde_json::to_string(s).unwrap_or_default()); j.push_str(&alloc::format!(",\"data_offsets\":[{a},{b}]}}"));
    }
    j.push('}');
    let total = j.len() + 8; let padded = total.next_multiple_of(align);
    for _ in total..padded { j.push(' '); }
    let mut out = alloc::vec::Vec::new();
    out.extend_from_slice(&(j.len() as u64).to_le_bytes()); out.extend_from_slice(j.as_bytes());
    Ok(out)
}
