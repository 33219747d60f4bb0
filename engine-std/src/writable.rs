//! Checking, before any frame runs, that the outputs of a run can be
//! written: a read-only folder or file must fail the run at once, not after
//! every frame was computed.

use std::fs::OpenOptions;
use std::path::Path;

use crate::error::{Error, Result};

/// `dir` exists (it is created) and a new file can be made in it. The
/// probe file is removed again.
pub fn check_dir(dir: &Path) -> Result<()> {
    let shown = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
    std::fs::create_dir_all(shown)
        .map_err(|e| Error::failed(format!("cannot create output folder {}: {e}", shown.display())))?;
    let probe = shown.join(format!(".gaze-detr-write-check-{}", std::process::id()));
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
        .map_err(|e| Error::failed(format!("cannot write into output folder {}: {e}", shown.display())))?;
    // Best effort: the probe is empty, a leftover is harmless.
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// `path` can be written: an existing file opens for writing (without
/// changing it), a new one can be made in its folder (created if needed).
pub fn check_file(path: &Path) -> Result<()> {
    if path.is_dir() {
        return Err(Error::failed(format!("cannot write {}: is a folder", path.display())));
    }
    if path.exists() {
        return OpenOptions::new()
            .append(true)
            .open(path)
            .map(drop)
            .map_err(|e| Error::failed(format!("cannot write {}: {e}", path.display())));
    }
    check_dir(path.parent().unwrap_or(Path::new("")))
}
