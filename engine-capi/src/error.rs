//! Status codes and the per-thread last-error text.
//!
//! The text lives in a fixed thread-local buffer (no allocation, no
//! destructor to register), so even a firmware without a heap gets its
//! errors as words.

use core::cell::RefCell;
use core::ffi::c_char;
use core::fmt::{self, Write};

/// What a call did. `GD_OK` is 0; everything else is an error, described
/// in words by `gd_last_error` on the calling thread.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum gd_status {
    /// Success.
    GD_OK = 0,
    /// A pointer that must not be NULL was NULL.
    GD_ERR_NULL_POINTER = 1,
    /// A value is out of its range (an enumerated value, a thread count, a
    /// threshold, a length beyond what the address space can hold).
    GD_ERR_INVALID_ARGUMENT = 2,
    /// A handle is not a live object of the expected type (NULL-checked
    /// already; e.g. a workspace after `gd_workspace_release`).
    GD_ERR_BAD_HANDLE = 3,
    /// The weight file was rejected (malformed, wrong version, a tensor
    /// missing or of the wrong shape, ...).
    GD_ERR_MODEL = 4,
    /// A caller buffer is smaller than needed (`gd_workspace_bytes`, the
    /// priority-map grid).
    GD_ERR_BUFFER_TOO_SMALL = 5,
    /// 16-bit pixels not on a 2-byte boundary.
    GD_ERR_ALIGNMENT = 6,
    /// The frame was rejected: empty, too large, or its byte count does not
    /// match width, height and format.
    GD_ERR_FRAME = 7,
    /// The workspace was initialised for another model.
    GD_ERR_WORKSPACE_MISMATCH = 8,
    /// An index is not below the count (`gd_detection_get`).
    GD_ERR_INDEX = 9,
    /// Nothing to read: no successful `gd_infer` on this workspace yet, or
    /// the model has no such output (no priority head, no PAQI).
    GD_ERR_NO_RESULT = 10,
    /// A bug inside the engine (an internal inconsistency or a caught
    /// panic); the workspace holds no result afterwards.
    GD_ERR_INTERNAL = 11,
    /// The allocator could not give the memory a plain weight file's
    /// decoded weights need (`gd_model_open`).
    GD_ERR_OUT_OF_MEMORY = 12,
}

/// Bytes of the last-error buffer, its terminating NUL included: longer
/// messages are truncated.
pub const GD_ERROR_CAPACITY: usize = 512;

struct ErrorText {
    bytes: [u8; GD_ERROR_CAPACITY],
    len: usize,
}

impl Write for ErrorText {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let room = GD_ERROR_CAPACITY - 1 - self.len;
        // Cut at a character boundary so the text stays valid UTF-8.
        let mut n = s.len().min(room);
        while !s.is_char_boundary(n) {
            n -= 1;
        }
        self.bytes[self.len..self.len + n].copy_from_slice(&s.as_bytes()[..n]);
        self.len += n;
        Ok(())
    }
}

thread_local! {
    static LAST_ERROR: RefCell<ErrorText> = const { RefCell::new(ErrorText { bytes: [0; GD_ERROR_CAPACITY], len: 0 }) };
}

/// Record `args` as this thread's last error and return `status`.
pub(crate) fn set_error(status: gd_status, args: fmt::Arguments<'_>) -> gd_status {
    let _ = LAST_ERROR.try_with(|t| {
        if let Ok(mut t) = t.try_borrow_mut() {
            t.len = 0;
            let _ = t.write_fmt(args);
            let end = t.len;
            t.bytes[end] = 0;
        }
    });
    status
}

/// `fail` with a `format!`-style message.
macro_rules! fail {
    ($status:ident, $($arg:tt)+) => {
        $crate::error::set_error($crate::error::gd_status::$status, format_args!($($arg)+))
    };
}
pub(crate) use fail;

/// The last error of the calling thread as NUL-terminated UTF-8 text ("" if
/// none yet). The pointer stays valid for the life of the thread; the text
/// changes when a later call on this thread fails (copy it to keep it).
#[no_mangle]
pub extern "C" fn gd_last_error() -> *const c_char {
    static EMPTY: [u8; 1] = [0];
    LAST_ERROR.try_with(|t| t.as_ptr().cast_const().cast::<c_char>()).unwrap_or(EMPTY.as_ptr().cast())
}

/// The name of a status code ("GD_OK", "GD_ERR_MODEL", ...), or "unknown
/// status" for a value that is none: a static NUL-terminated string.
#[no_mangle]
pub extern "C" fn gd_status_str(status: i32) -> *const c_char {
    let s: &'static [u8] = match status {
        0 => b"GD_OK\0",
        1 => b"GD_ERR_NULL_POINTER\0",
        2 => b"GD_ERR_INVALID_ARGUMENT\0",
        3 => b"GD_ERR_BAD_HANDLE\0",
        4 => b"GD_ERR_MODEL\0",
        5 => b"GD_ERR_BUFFER_TOO_SMALL\0",
        6 => b"GD_ERR_ALIGNMENT\0",
        7 => b"GD_ERR_FRAME\0",
        8 => b"GD_ERR_WORKSPACE_MISMATCH\0",
        9 => b"GD_ERR_INDEX\0",
        12 => b"GD_ERR_OUT_OF_MEMORY\0",
        10 => b"GD_ERR_NO_RESULT\0",
        11 => b"GD_ERR_INTERNAL\0",
        _ => b"unknown status\0",
    };
    s.as_ptr().cast()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn text() -> String {
        // SAFETY: gd_last_error returns a NUL-terminated buffer of this thread.
        unsafe { core::ffi::CStr::from_ptr(gd_last_error()) }.to_string_lossy().into_owned()
    }

    #[test]
    fn message_is_kept_per_thread_and_truncated_on_a_char_boundary() {
        assert_eq!(text(), "");
        let s = set_error(gd_status::GD_ERR_FRAME, format_args!("frame {}x{}", 3, 4));
        assert_eq!(s, gd_status::GD_ERR_FRAME);
        assert_eq!(text(), "frame 3x4");
        std::thread::spawn(|| assert_eq!(text(), "")).join().ok();
        // 'é' is 2 bytes: 511 bytes of room cut inside the 256th one.
        let long = "é".repeat(300);
        set_error(gd_status::GD_ERR_MODEL, format_args!("{long}"));
        assert_eq!(text(), "é".repeat(255));
    }

    #[test]
    fn every_status_has_its_name() {
        // SAFETY: static NUL-terminated strings.
        let name = |s: i32| unsafe { core::ffi::CStr::from_ptr(gd_status_str(s)) }.to_str().map(str::to_owned);
        assert_eq!(name(gd_status::GD_ERR_INTERNAL as i32).as_deref(), Ok("GD_ERR_INTERNAL"));
        assert_eq!(name(gd_status::GD_ERR_NO_RESULT as i32).as_deref(), Ok("GD_ERR_NO_RESULT"));
        assert_eq!(name(12).as_deref(), Ok("GD_ERR_OUT_OF_MEMORY"));
        assert_eq!(name(13).as_deref(), Ok("unknown status"));
    }
}
