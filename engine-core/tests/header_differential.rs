//! `format::header` against the `safetensors` crate on every committed
//! `*.safetensors` file of the repository (`git ls-files`): the same
//! tensors (names, dtypes, shapes, data slices in place) and the same
//! metadata values, the crate's and `serde_json`'s reading of the header
//! being the independent reference.

#![allow(clippy::unwrap_used, clippy::panic, clippy::indexing_slicing)] // tests

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use engine_core::format::header::Header;

fn committed_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let out = Command::new("git").arg("-C").arg(root).args(["ls-files", "-z", "*.safetensors"]).output().unwrap();
    assert!(out.status.success(), "git ls-files failed");
    out.stdout
        .split(|&b| b == 0)
        .filter(|p| !p.is_empty())
        .map(|p| root.join(std::str::from_utf8(p).unwrap()))
        .collect()
}

#[test]
fn every_committed_file_reads_as_the_safetensors_crate_reads_it() {
    let files = committed_files();
    // The fixtures of golden-tests, converters, fuzz seeds and the demo.
    assert!(files.len() >= 50, "only {} files", files.len());
    let mut tensors = 0;
    let mut contiguous = 0;
    for path in &files {
        let bytes = std::fs::read(path).unwrap();
        let name = path.display();
        let theirs = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let h = Header::parse(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(h.tensor_count(), theirs.len(), "{name}");
        // The crate's validation demands the tensors tile the data sorted
        // by offset; whether they do in the header's order is found here
        // from where each key stands in the text (a `"key":` cannot occur
        // inside a JSON string, whose quotes are escaped).
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let text = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
        let mut by_place: Vec<(usize, (usize, usize))> = theirs
            .tensors()
            .into_iter()
            .map(|(k, v)| {
                let at = text.find(&format!("\"{k}\":")).unwrap();
                let start = v.data().as_ptr() as usize - bytes.as_ptr() as usize - 8 - n;
                (at, (start, start + v.data().len()))
            })
            .collect();
        by_place.sort();
        let mut end = 0;
        let tiles =
            by_place.iter().all(|&(_, (b, e))| std::mem::replace(&mut end, e) == b) && end == bytes.len() - 8 - n;
        assert_eq!(h.contiguous_in_order(), tiles, "{name}");
        contiguous += usize::from(tiles);
        let mut seen = 0;
        h.for_each_tensor(|t| {
            let view = theirs.tensor(t.name).unwrap_or_else(|_| panic!("{name}: {} unknown to the crate", t.name));
            assert_eq!(t.dtype, format!("{:?}", view.dtype()), "{name}: {}", t.name);
            assert_eq!(t.shape.as_slice(), view.shape(), "{name}: {}", t.name);
            assert_eq!(t.data.as_ptr(), view.data().as_ptr(), "{name}: {}", t.name);
            assert_eq!(t.data.len(), view.data().len(), "{name}: {}", t.name);
            seen += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!(seen, theirs.len(), "{name}");
        tensors += seen;

        // Metadata: serde_json's reading of the header text is the
        // reference for every value after unescaping.
        let json: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let want: HashMap<String, String> = match json.get("__metadata__") {
            Some(m) => {
                m.as_object().unwrap().iter().map(|(k, v)| (k.clone(), v.as_str().unwrap().to_owned())).collect()
            }
            None => HashMap::new(),
        };
        let (_, md) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let crate_md: HashMap<String, String> =
            md.metadata().iter().flatten().map(|(k, v)| (k.clone(), v.clone())).collect();
        assert_eq!(crate_md, want, "{name}");
        let mut buf = vec![0u8; n];
        for (k, v) in &want {
            let ours = h.meta(k).unwrap_or_else(|| panic!("{name}: metadata {k} not found"));
            assert_eq!(ours.unescape(&mut buf).unwrap(), v.as_str(), "{name}: metadata {k}");
            assert!(ours.eq_str(v), "{name}: metadata {k}");
        }
        assert!(h.meta("no such key").is_none());
    }
    assert!(tensors > 1000, "{tensors} tensors in all");
    // Both kinds occur (the demo and the prepacked seeds are not in
    // offset order).
    assert!(contiguous > 0 && contiguous < files.len(), "{contiguous} of {} in order", files.len());
}
