//! engine-std's modules import each other without cycles (issue 22): each
//! `crate::NAME` path and `use crate::{NAME, ...}` in `src/NAME.rs` is an
//! edge, and the graph must have a topological order.
// Integration tests: unwrap/expect/panic are the assertion mechanism here.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The `crate::` modules `text` refers to.
fn references(text: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for (i, _) in text.match_indices("crate::") {
        let rest = &text[i + "crate::".len()..];
        let names: Vec<&str> = match rest.strip_prefix('{') {
            Some(group) => group
                .split('}')
                .next()
                .unwrap_or("")
                .split(',')
                .map(|n| n.trim().split("::").next().unwrap_or(""))
                .collect(),
            None => vec![rest.split(|c: char| !(c.is_alphanumeric() || c == '_')).next().unwrap_or("")],
        };
        out.extend(names.into_iter().filter(|n| modules.contains(*n)).map(str::to_owned));
    }
    out
}

#[test]
fn modules_form_no_cycle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut texts = BTreeMap::new();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_stem().unwrap().to_string_lossy().into_owned();
        if p.extension().is_some_and(|x| x == "rs") && name != "lib" {
            // Only the code before the unit tests (tests may use anything).
            let text = std::fs::read_to_string(&p).unwrap();
            let code = text.split("#[cfg(test)]").next().unwrap_or("").to_owned();
            texts.insert(name, code);
        }
    }
    let modules: BTreeSet<String> = texts.keys().cloned().collect();
    // The printing macros live at the crate root but belong to `out`.
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, text) in &texts {
        let mut refs = references(text, &modules);
        if ["crate::outln!", "crate::out!", "crate::errln!"].iter().any(|mac| text.contains(mac)) {
            refs.insert("out".into());
        }
        refs.remove(m);
        edges.insert(m.clone(), refs);
    }
    assert!(edges["eval"].contains("coco") && edges["detect"].contains("coco"), "the parser sees the edges: {edges:?}");
    // Kahn's algorithm: repeatedly remove modules that import nothing left.
    let mut left = edges.clone();
    while !left.is_empty() {
        let ready: Vec<String> = left
            .iter()
            .filter(|(_, deps)| deps.iter().all(|d| !left.contains_key(d)))
            .map(|(m, _)| m.clone())
            .collect();
        assert!(!ready.is_empty(), "import cycle among {:?}", left);
        for m in ready {
            left.remove(&m);
        }
    }
}
