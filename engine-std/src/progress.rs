//! A one-line progress display on stderr (frames done, FPS, ETA), shown only
//! when stderr is a terminal; warnings go through it so they do not tangle
//! with the line.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

/// Progress over a known number of frames.
#[derive(Debug)]
pub struct Progress {
    enabled: bool,
    total: usize,
    done: usize,
    start: Instant,
    last: Option<Instant>,
    shown: bool,
}

impl Progress {
    /// Progress over `total` frames; visible when stderr is a terminal and
    /// there is more than one frame.
    pub fn new(total: usize) -> Self {
        Self::with_enabled(total, total > 1 && std::io::stderr().is_terminal())
    }

    /// As [`Progress::new`] with visibility chosen by the caller.
    pub fn with_enabled(total: usize, enabled: bool) -> Self {
        Self { enabled, total, done: 0, start: Instant::now(), last: None, shown: false }
    }

    /// One more frame finished.
    pub fn tick(&mut self) {
        self.done += 1;
        if !self.enabled {
            return;
        }
        let now = Instant::now();
        let due = self.last.is_none_or(|t| now.duration_since(t) >= Duration::from_millis(100));
        if due || self.done == self.total {
            self.last = Some(now);
            self.draw(now);
        }
    }

    /// The line: `[done/total] pct  fps  ETA`.
    pub fn line(&self, elapsed: Duration) -> String {
        let secs = elapsed.as_secs_f64();
        let fps = if secs > 0.0 { self.done as f64 / secs } else { 0.0 };
        let left = self.total.saturating_sub(self.done);
        let eta = if fps > 0.0 { format_eta(left as f64 / fps) } else { String::from("--") };
        let pct = if self.total > 0 { 100.0 * self.done as f64 / self.total as f64 } else { 100.0 };
        format!("[{}/{}] {pct:5.1}%  {fps:.2} fps  ETA {eta}", self.done, self.total)
    }

    fn draw(&mut self, now: Instant) {
        let line = self.line(now.duration_since(self.start));
        let mut e = std::io::stderr().lock();
        // Progress output is best effort: a closed stderr must not fail a run.
        let _ = write!(e, "\r\x1b[2K{line}");
        let _ = e.flush();
        self.shown = true;
    }

    fn clear(&mut self) {
        if self.shown {
            let mut e = std::io::stderr().lock();
            let _ = write!(e, "\r\x1b[2K");
            let _ = e.flush();
            self.shown = false;
        }
    }

    /// Print a warning on its own line.
    pub fn warn(&mut self, msg: &str) {
        self.clear();
        crate::errln!("warning: {msg}");
        if self.enabled && self.done > 0 {
            self.draw(Instant::now());
        }
    }

    /// Remove the line (end of the run).
    pub fn finish(&mut self) {
        self.clear();
    }
}

/// `1h02m`, `3m05s` or `12s`.
pub fn format_eta(secs: f64) -> String {
    if !secs.is_finite() || secs < 0.0 {
        return String::from("--");
    }
    let s = secs.round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_and_eta() {
        let mut p = Progress::with_enabled(10, false);
        for _ in 0..4 {
            p.tick();
        }
        assert_eq!(p.line(Duration::from_secs(2)), "[4/10]  40.0%  2.00 fps  ETA 3s");
        assert_eq!(format_eta(3725.0), "1h02m");
        assert_eq!(format_eta(65.0), "1m05s");
    }
}
