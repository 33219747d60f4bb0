//! `--key-map`: renaming source keys by prefix, before anything else.
//!
//! Text form, one rule per line, `#` starts a comment:
//!
//! ```text
//! # other naming scheme -> ours
//! detr.backbone.   -> backbone.
//! heads.box=bbox_embed
//! ```
//!
//! A rule is `from -> to` or `from=to` (surrounding spaces ignored; `to` may
//! be empty to strip a prefix). JSON form: an object `{"from": "to", ...}`.
//! Each key is renamed by the rule with the longest matching `from`; keys no
//! rule matches are unchanged.

use std::borrow::Cow;

use crate::error::ConvertError;

/// Prefix renaming rules.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyMap {
    /// `(from, to)`, longest `from` first.
    rules: Vec<(String, String)>,
}

impl KeyMap {
    /// A map from explicit rules.
    pub fn from_rules<I, A, B>(rules: I) -> Result<Self, ConvertError>
    where
        I: IntoIterator<Item = (A, B)>,
        A: Into<String>,
        B: Into<String>,
    {
        let mut m = KeyMap::default();
        for (i, (a, b)) in rules.into_iter().enumerate() {
            m.push(i + 1, a.into(), b.into())?;
        }
        m.sort();
        Ok(m)
    }

    fn push(&mut self, line: usize, from: String, to: String) -> Result<(), ConvertError> {
        if self.rules.iter().any(|(f, _)| *f == from) {
            return Err(ConvertError::KeyMap { line, reason: format!("prefix `{from}` has two rules") });
        }
        self.rules.push((from, to));
        Ok(())
    }

    fn sort(&mut self) {
        // Longest prefix wins; ties cannot happen (equal prefixes are rejected).
        self.rules.sort_by(|a, b| b.0.len().cmp(&a.0.len()).then_with(|| a.0.cmp(&b.0)));
    }

    /// Parses the text or JSON form (see the module docs).
    pub fn parse(text: &str) -> Result<Self, ConvertError> {
        let trimmed = text.trim_start();
        if trimmed.starts_with('{') {
            let v: serde_json::Value = serde_json::from_str(text)
                .map_err(|e| ConvertError::KeyMap { line: e.line(), reason: format!("invalid JSON: {e}") })?;
            let obj = v
                .as_object()
                .ok_or_else(|| ConvertError::KeyMap { line: 1, reason: "JSON key map must be an object".into() })?;
            let mut m = KeyMap::default();
            for (k, v) in obj {
                let to = v.as_str().ok_or_else(|| ConvertError::KeyMap {
                    line: 1,
                    reason: format!("value for `{k}` is not a string"),
                })?;
                m.push(1, k.clone(), to.to_owned())?;
            }
            m.sort();
            return Ok(m);
        }
        let mut m = KeyMap::default();
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let content = raw.split('#').next().unwrap_or_default().trim();
            if content.is_empty() {
                continue;
            }
            let (from, to) = content.split_once("->").or_else(|| content.split_once('=')).ok_or_else(|| {
                ConvertError::KeyMap { line, reason: format!("expected `from -> to` or `from=to`, found `{content}`") }
            })?;
            let (from, to) = (from.trim(), to.trim());
            if from.contains(char::is_whitespace) || to.contains(char::is_whitespace) {
                return Err(ConvertError::KeyMap { line, reason: "a prefix may not contain spaces".into() });
            }
            m.push(line, from.to_owned(), to.to_owned())?;
        }
        m.sort();
        Ok(m)
    }

    /// Whether there are no rules.
    pub fn is_empty(&self) -> bool {
        self.rules.is_empty()
    }

    /// Number of rules.
    pub fn len(&self) -> usize {
        self.rules.len()
    }

    /// The renamed key.
    pub fn apply<'k>(&self, key: &'k str) -> Cow<'k, str> {
        for (from, to) in &self.rules {
            if let Some(rest) = key.strip_prefix(from.as_str()) {
                return Cow::Owned(format!("{to}{rest}"));
            }
        }
        Cow::Borrowed(key)
    }
}
