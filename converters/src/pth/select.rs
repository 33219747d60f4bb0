//! Finding the state dict in the unpickled object and materialising it.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};

use super::pickle::{Id, Pickle, Value};
use super::tensor::{PthTensor, View};
use super::zip::Archive;
use super::{PthError, PthLimits, Select};

/// Keys `Select::Auto` descends into, in order, when the top-level dict is
/// not itself a state dict.
const AUTO_KEYS: [&str; 2] = ["model", "state_dict"];
/// The DataParallel / DistributedDataParallel / EMA-wrapper prefix.
const MODULE_PREFIX: &str = "module.";
/// Most key names quoted in a `SelectKeyMissing` error.
const MAX_LISTED_KEYS: usize = 64;

fn not_sd(reason: impl Into<String>) -> PthError {
    PthError::NotAStateDict { reason: reason.into() }
}

/// A key for an error message, cut to at most 200 bytes.
fn clip(key: &str) -> String {
    const MAX: usize = 200;
    if key.len() <= MAX {
        return key.to_owned();
    }
    let mut end = MAX;
    while !key.is_char_boundary(end) {
        end = end.saturating_sub(1);
    }
    format!("{}...", key.get(..end).unwrap_or_default())
}

fn is_extra_state(key: &str) -> bool {
    key == "_extra_state" || key.ends_with("._extra_state")
}

struct Ctx<'p, 'a> {
    p: &'p Pickle<'a>,
}

impl<'a> Ctx<'_, 'a> {
    fn dict(&self, id: Id) -> Option<&[(Id, Id)]> {
        match self.p.get(id) {
            Value::Dict(d) => Some(d),
            _ => None,
        }
    }

    /// Looks `key` up in dict `id`; a key present twice is an error.
    fn lookup(&self, id: Id, key: &str) -> Result<Option<Id>, PthError> {
        let Some(d) = self.dict(id) else {
            return Ok(None);
        };
        let mut found = None;
        for &(k, v) in d {
            if self.p.as_str(k) == Some(key) {
                if found.is_some() {
                    return Err(PthError::DuplicateKey { key: key.to_owned() });
                }
                found = Some(v);
            }
        }
        Ok(found)
    }

    fn keys(&self, id: Id) -> Vec<String> {
        self.dict(id)
            .unwrap_or_default()
            .iter()
            .filter_map(|&(k, _)| self.p.as_str(k))
            .take(MAX_LISTED_KEYS)
            .map(clip)
            .collect()
    }

    /// A non-empty dict whose values are all tensors (ignoring
    /// `_extra_state` entries).
    fn is_tensor_dict(&self, id: Id) -> bool {
        let Some(d) = self.dict(id) else { return false };
        let mut tensors = 0usize;
        for &(k, v) in d {
            match (self.p.get(v), self.p.as_str(k)) {
                (Value::Tensor(_), Some(_)) => tensors = tensors.saturating_add(1),
                (_, Some(k)) if is_extra_state(k) => {}
                _ => return false,
            }
        }
        tensors > 0
    }

    /// Whether any value of dict `id` is a tensor or a malformed tensor.
    fn has_tensor_like(&self, id: Id) -> bool {
        self.dict(id)
            .unwrap_or_default()
            .iter()
            .any(|&(_, v)| matches!(self.p.get(v), Value::Tensor(_) | Value::BadTensor { .. }))
    }

    /// `{'module': state_dict}` (an EMA wrapper's layout) -> the inner dict.
    fn unwrap_module(&self, id: Id) -> Result<Id, PthError> {
        if self.is_tensor_dict(id) {
            return Ok(id);
        }
        match self.lookup(id, "module")? {
            Some(inner) if self.dict(inner).is_some() => Ok(inner),
            _ => Ok(id),
        }
    }

    fn expect_dict(&self, id: Id, what: &str) -> Result<Id, PthError> {
        match self.dict(id) {
            Some(_) => Ok(id),
            None => Err(not_sd(format!("{what} is {}, not a dict", self.p.describe(id)))),
        }
    }

    fn select(&self, select: &Select) -> Result<Id, PthError> {
        let root = self.expect_dict(self.p.root, "the checkpoint's top-level object")?;
        match select {
            Select::Auto => {
                if self.is_tensor_dict(root) {
                    return Ok(root);
                }
                for key in AUTO_KEYS {
                    if let Some(v) = self.lookup(root, key)? {
                        let d = self.expect_dict(v, &format!("checkpoint[{key:?}]"))?;
                        return self.unwrap_module(d);
                    }
                }
                // A top-level dict with some tensor-like values and no
                // wrapper key: take it, so a bad entry is reported by name.
                if self.has_tensor_like(root) {
                    return Ok(root);
                }
                Err(not_sd(format!(
                    "the top-level dict is not a dict of tensors and has no {AUTO_KEYS:?} key; keys: {:?}",
                    self.keys(root)
                )))
            }
            Select::Key(key) => {
                let v = self
                    .lookup(root, key)?
                    .ok_or_else(|| PthError::SelectKeyMissing { key: key.clone(), available: self.keys(root) })?;
                let d = self.expect_dict(v, &format!("checkpoint[{key:?}]"))?;
                self.unwrap_module(d)
            }
            Select::Path(path) => {
                let mut cur = root;
                for key in path {
                    let v = self
                        .lookup(cur, key)?
                        .ok_or_else(|| PthError::SelectKeyMissing { key: key.clone(), available: self.keys(cur) })?;
                    cur = self.expect_dict(v, &format!("checkpoint path element {key:?}"))?;
                }
                Ok(cur)
            }
        }
    }
}

/// Selects the state dict and materialises its tensors, reading only the
/// storages it references.
pub(crate) fn materialise(
    p: &Pickle<'_>,
    archive: &Archive<'_>,
    prefix: &str,
    select: &Select,
    limits: &PthLimits,
) -> Result<Vec<PthTensor>, PthError> {
    let ctx = Ctx { p };
    let sd = ctx.select(select)?;
    let entries = ctx.dict(sd).unwrap_or_default();
    if entries.len() > limits.max_tensors {
        return Err(PthError::LimitExceeded { what: "max_tensors", limit: limits.max_tensors as u64 });
    }

    // Keys first: all must be strings; skip non-tensor `_extra_state`.
    let mut items = Vec::with_capacity(entries.len());
    for &(k, v) in entries {
        let key = p.as_str(k).ok_or_else(|| not_sd(format!("a state-dict key is {}, not a str", p.describe(k))))?;
        if is_extra_state(key) && !matches!(p.get(v), Value::Tensor(_)) {
            continue;
        }
        items.push((key, v));
    }
    let strip = !items.is_empty() && items.iter().all(|(k, _)| k.starts_with(MODULE_PREFIX));
    let mut seen = HashSet::with_capacity(items.len());
    let mut storages: HashMap<&str, Cow<'_, [u8]>> = HashMap::new();
    let mut total: u64 = 0;
    let mut out = Vec::with_capacity(items.len());
    for (key, v) in items {
        let name = if strip { key.get(MODULE_PREFIX.len()..).unwrap_or(key) } else { key };
        if !seen.insert(name) {
            return Err(PthError::DuplicateKey { key: name.to_owned() });
        }
        let bad = |reason: String| PthError::BadTensor { name: name.to_owned(), reason };
        let Value::Tensor(t) = p.get(v) else {
            return Err(bad(format!("value is {}", p.describe(v))));
        };
        let Value::Storage(s) = p.get(t.storage) else {
            return Err(bad("tensor without a storage".into()));
        };
        let dtype = s.dtype.ok_or_else(|| PthError::UnsupportedDtype {
            name: name.to_owned(),
            dtype: format!("{}.{}", s.class_module, s.class_name),
        })?;
        let elem = dtype.size();

        if !storages.contains_key(s.key) {
            let entry = format!("{prefix}/data/{}", s.key);
            let d = archive
                .read(entry.as_bytes(), limits)?
                .ok_or_else(|| PthError::MissingStorage { key: s.key.to_owned() })?;
            storages.insert(s.key, d);
        }
        let data: &[u8] = storages.get(s.key).map_or(&[], |d| d);
        let storage_bytes = s.numel.checked_mul(elem as u64);
        if storage_bytes != Some(data.len() as u64) {
            return Err(bad(format!(
                "storage {:?} holds {} bytes but its persistent id claims {} elements of {dtype}",
                s.key,
                data.len(),
                s.numel
            )));
        }
        // data.len() fits usize, so numel does too.
        let storage_numel = usize::try_from(s.numel).map_err(|_| bad("storage too large".into()))?;

        let to_usize = |v: &[u64]| -> Result<Vec<usize>, PthError> {
            v.iter().map(|&d| usize::try_from(d).map_err(|_| bad("dimension too large".into()))).collect()
        };
        let shape = to_usize(&t.shape)?;
        let stride = to_usize(&t.stride)?;
        let offset = usize::try_from(t.offset).map_err(|_| bad("storage offset too large".into()))?;
        let view = View { elem, offset, shape: &shape, stride: &stride };
        view.check_bounds(storage_numel).map_err(bad)?;
        let bytes = view
            .numel()
            .ok()
            .and_then(|n| n.checked_mul(elem))
            .and_then(|b| u64::try_from(b).ok())
            .ok_or(PthError::LimitExceeded { what: "max_tensor_bytes", limit: limits.max_tensor_bytes })?;
        if bytes > limits.max_tensor_bytes {
            return Err(PthError::LimitExceeded { what: "max_tensor_bytes", limit: limits.max_tensor_bytes });
        }
        total = total
            .checked_add(bytes)
            .filter(|&t| t <= limits.max_total_bytes)
            .ok_or(PthError::LimitExceeded { what: "max_total_bytes", limit: limits.max_total_bytes })?;
        let mut buf = Vec::new();
        let cap = usize::try_from(bytes).map_err(|_| PthError::OutOfMemory { bytes })?;
        buf.try_reserve_exact(cap).map_err(|_| PthError::OutOfMemory { bytes })?;
        view.copy_into(data, &mut buf).map_err(bad)?;
        out.push(PthTensor { name: name.to_owned(), dtype, shape, data: buf });
    }
    Ok(out)
}
