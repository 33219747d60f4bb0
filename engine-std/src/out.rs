//! Printing that never panics and never fails a run: `println!` panics
//! when stdout is a pipe whose reader has gone (`gaze-detr info W | head
//! -1`, `| true`), because the Rust runtime ignores SIGPIPE and the write
//! returns `BrokenPipe`. Here a write to a closed stdout (or stderr) is
//! dropped quietly and the run goes on: its files are still written and its
//! exit status is what it would have been. The crate denies
//! `clippy::print_stdout` / `print_stderr` so every message comes through
//! [`outln!`](crate::outln), [`out!`](macro@crate::out) and [`errln!`](crate::errln).

use std::fmt;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once a write to stdout failed: later output is skipped.
static STDOUT_GONE: AtomicBool = AtomicBool::new(false);

/// Write `args` (plus a newline when `newline`) to stdout; a failed write
/// (a closed pipe, a full disk behind a redirection) ends stdout output
/// quietly.
pub fn stdout(args: fmt::Arguments<'_>, newline: bool) {
    if STDOUT_GONE.load(Ordering::Relaxed) {
        return;
    }
    let mut o = std::io::stdout().lock();
    let r = o.write_fmt(args).and_then(|()| if newline { o.write_all(b"\n") } else { Ok(()) }).and_then(|()| o.flush());
    if r.is_err() {
        STDOUT_GONE.store(true, Ordering::Relaxed);
    }
}

/// Write `args` and a newline to stderr, ignoring a closed stderr.
pub fn stderr(args: fmt::Arguments<'_>) {
    let mut e = std::io::stderr().lock();
    let _ = e.write_fmt(args).and_then(|()| e.write_all(b"\n"));
}

/// Write `args` to stderr without a newline (a progress line redrawn in
/// place), ignoring a closed stderr.
pub fn stderr_part(args: fmt::Arguments<'_>) {
    let mut e = std::io::stderr().lock();
    let _ = e.write_fmt(args).and_then(|()| e.flush());
}

/// `println!` that survives a closed stdout (see [`mod@crate::out`]).
#[macro_export]
macro_rules! outln {
    () => { $crate::out::stdout(format_args!(""), true) };
    ($($t:tt)*) => { $crate::out::stdout(format_args!($($t)*), true) };
}

/// `print!` that survives a closed stdout (see [`mod@crate::out`]).
#[macro_export]
macro_rules! out {
    ($($t:tt)*) => { $crate::out::stdout(format_args!($($t)*), false) };
}

/// `eprintln!` that survives a closed stderr (see [`mod@crate::out`]).
#[macro_export]
macro_rules! errln {
    ($($t:tt)*) => { $crate::out::stderr(format_args!($($t)*)) };
}

/// `eprint!` that survives a closed stderr (see [`mod@crate::out`]).
#[macro_export]
macro_rules! errpart {
    ($($t:tt)*) => { $crate::out::stderr_part(format_args!($($t)*)) };
}
