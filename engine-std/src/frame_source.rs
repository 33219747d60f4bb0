//! Where `gaze-detr watch` reads its frames: a folder (natural order), a
//! glob over file names, or a raw stream of 16-bit little-endian frames
//! (`--raw WIDTHxHEIGHT`, as thermal cores deliver Y16) from a file or
//! stdin (`-`).

use std::io::{ErrorKind, Read};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::frames::{collect_inputs, natural_cmp, FramePixels};

/// Largest raw frame side accepted (a frame's bytes are allocated before
/// reading it).
pub const MAX_RAW_SIDE: usize = 16384;

/// Parse `WIDTHxHEIGHT`.
pub fn parse_size(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::usage(format!("--raw: `{s}` is not WIDTHxHEIGHT (e.g. 640x512)"));
    let (a, b) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let w: usize = a.trim().parse().map_err(|_| bad())?;
    let h: usize = b.trim().parse().map_err(|_| bad())?;
    if w == 0 || h == 0 || w > MAX_RAW_SIDE || h > MAX_RAW_SIDE {
        return Err(Error::usage(format!("--raw: sides must be within 1..={MAX_RAW_SIDE}, got {w}x{h}")));
    }
    Ok((w, h))
}

/// `*` (any run, also empty) and `?` (one character) over a file name.
pub fn glob_match(pattern: &str, name: &str) -> bool {
    let (p, n): (Vec<char>, Vec<char>) = (pattern.chars().collect(), name.chars().collect());
    // Iterative matcher with one backtrack point (the last `*`).
    let (mut i, mut j, mut star, mut mark) = (0usize, 0usize, None::<usize>, 0usize);
    while j < n.len() {
        match p.get(i) {
            Some('*') => {
                star = Some(i);
                mark = j;
                i += 1;
            }
            Some(&c) if c == '?' || Some(&c) == n.get(j) => {
                i += 1;
                j += 1;
            }
            _ => match star {
                Some(s) => {
                    i = s + 1;
                    mark += 1;
                    j = mark;
                }
                None => return false,
            },
        }
    }
    p.get(i..).is_some_and(|rest| rest.iter().all(|&c| c == '*'))
}

/// Files of a glob `DIR/PATTERN` (wildcards in the file name only), in
/// natural order.
pub fn expand_glob(spec: &str) -> Result<Vec<PathBuf>> {
    let path = Path::new(spec);
    let pattern = path.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if dir.to_string_lossy().contains(['*', '?']) {
        return Err(Error::usage(format!("{spec}: wildcards are supported in the file name only")));
    }
    let rd =
        std::fs::read_dir(&dir).map_err(|e| Error::failed(format!("{}: cannot list folder: {e}", dir.display())))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| Error::failed(format!("{}: cannot list folder: {e}", dir.display())))?;
        let p = entry.path();
        if p.is_file() && glob_match(&pattern, &entry.file_name().to_string_lossy()) {
            out.push(p);
        }
    }
    if out.is_empty() {
        return Err(Error::failed(format!("{spec}: no file matches")));
    }
    out.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
    Ok(out)
}

/// A source of frames, read in order.
pub enum FrameSource {
    /// Image files.
    Files { paths: Vec<PathBuf>, next: usize },
    /// Raw Y16 frames.
    Raw { reader: Box<dyn Read + Send>, width: usize, height: usize, next: usize, name: String, done: bool },
}

impl std::fmt::Debug for FrameSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Files { paths, .. } => write!(f, "FrameSource::Files({} files)", paths.len()),
            Self::Raw { width, height, name, .. } => write!(f, "FrameSource::Raw({name}, {width}x{height})"),
        }
    }
}

/// One frame read from a source.
#[derive(Debug)]
pub struct SourceFrame {
    /// Position in the source (0-based).
    pub index: usize,
    /// A name for outputs: the file stem, or `frame<index>` for raw frames.
    pub name: String,
    /// The file it came from (image sources).
    pub path: Option<PathBuf>,
    pub pixels: FramePixels,
}

impl FrameSource {
    /// Open `spec`: with `raw`, a raw Y16 file or `-` for stdin; else a
    /// folder, a glob (`*`, `?` in the file name) or one image file.
    pub fn open(spec: &str, raw: Option<(usize, usize)>) -> Result<Self> {
        if let Some((width, height)) = raw {
            let (reader, name): (Box<dyn Read + Send>, String) = if spec == "-" {
                (Box::new(std::io::stdin()), String::from("stdin"))
            } else {
                let f = std::fs::File::open(spec).map_err(|e| Error::failed(format!("{spec}: cannot open: {e}")))?;
                (Box::new(std::io::BufReader::new(f)), spec.to_string())
            };
            return Ok(Self::Raw { reader, width, height, next: 0, name, done: false });
        }
        if spec == "-" {
            return Err(Error::usage(
                "reading frames from stdin needs --raw WIDTHxHEIGHT (16-bit little-endian frames)",
            ));
        }
        let paths =
            if spec.contains(['*', '?']) { expand_glob(spec)? } else { collect_inputs(&[PathBuf::from(spec)])? };
        Ok(Self::Files { paths, next: 0 })
    }

    /// Frames in the source when known (files; raw files by their size).
    pub fn len_hint(&self, spec: &str) -> Option<usize> {
        match self {
            Self::Files { paths, .. } => Some(paths.len()),
            Self::Raw { width, height, name, .. } if name != "stdin" => {
                std::fs::metadata(spec).ok().map(|m| m.len() as usize / (width * height * 2).max(1))
            }
            Self::Raw { .. } => None,
        }
    }

    /// The next frame; None at the end. A raw stream that ends inside a
    /// frame is an error (reported once, then the end).
    pub fn next_frame(&mut self) -> Option<Result<SourceFrame>> {
        match self {
            Self::Files { paths, next } => {
                let path = paths.get(*next)?.clone();
                let index = *next;
                *next += 1;
                let name =
                    path.file_stem().map_or_else(|| format!("frame{index}"), |s| s.to_string_lossy().into_owned());
                Some(FramePixels::load(&path).map(|pixels| SourceFrame { index, name, path: Some(path), pixels }))
            }
            Self::Raw { reader, width, height, next, name, done } => {
                if *done {
                    return None;
                }
                let mut bytes = vec![0u8; *width * *height * 2];
                let mut got = 0;
                while got < bytes.len() {
                    match reader.read(bytes.get_mut(got..).unwrap_or_default()) {
                        Ok(0) => break,
                        Ok(n) => got += n,
                        Err(e) if e.kind() == ErrorKind::Interrupted => {}
                        Err(e) => {
                            *done = true;
                            return Some(Err(Error::failed(format!("{name}: read error after {next} frame(s): {e}"))));
                        }
                    }
                }
                if got == 0 {
                    *done = true;
                    return None;
                }
                if got < bytes.len() {
                    *done = true;
                    return Some(Err(Error::failed(format!(
                        "{name}: the stream ended inside frame {next} ({got} of {} bytes); the partial frame is ignored",
                        bytes.len()
                    ))));
                }
                let data: Vec<u16> = bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
                let index = *next;
                *next += 1;
                Some(Ok(SourceFrame {
                    index,
                    name: format!("frame{index:06}"),
                    path: None,
                    pixels: FramePixels::Gray16 { width: *width, height: *height, data },
                }))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globs_and_sizes() {
        assert!(glob_match("*.png", "a.png"));
        assert!(glob_match("s0?_f*.png", "s03_f10.png"));
        assert!(!glob_match("s0?_f*.png", "s13_f10.png"));
        assert!(!glob_match("*.png", "a.pngx"));
        assert!(glob_match("a*b*c", "aXbYbZc"));
        assert!(glob_match("*", ""));
        assert_eq!(parse_size("640x512"), Ok((640, 512)));
        assert!(parse_size("0x5").is_err() && parse_size("640").is_err() && parse_size("99999x2").is_err());
    }

    #[test]
    fn raw_frames_are_little_endian_and_a_partial_frame_is_an_error() {
        let bytes: Vec<u8> = vec![1, 0, 0, 1, 0xff, 0xff, 2, 0, 9];
        let mut s = FrameSource::Raw {
            reader: Box::new(std::io::Cursor::new(bytes)),
            width: 3,
            height: 1,
            next: 0,
            name: "t".into(),
            done: false,
        };
        match s.next_frame() {
            Some(Ok(SourceFrame { pixels: FramePixels::Gray16 { data, .. }, index: 0, .. })) => {
                assert_eq!(data, [1, 256, 65535])
            }
            other => unreachable!("{other:?}"),
        }
        assert!(matches!(s.next_frame(), Some(Err(_))));
        assert!(s.next_frame().is_none());
    }
}
