//! What every entry point shares: the panic guard and the checked turning
//! of C pointers into Rust references.

use std::panic::{catch_unwind, AssertUnwindSafe};

use crate::error::{fail, gd_status};

/// Run `f`; a panic becomes `GD_ERR_INTERNAL` with its message, so no
/// unwinding reaches C (undefined behaviour there). `AssertUnwindSafe`: a
/// workspace whose inference panicked holds no result
/// (`gd_infer` clears it before running), and nothing else is mutated.
pub(crate) fn guard(f: impl FnOnce() -> Result<(), gd_status>) -> gd_status {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => gd_status::GD_OK,
        Ok(Err(s)) => s,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .copied()
                .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
                .unwrap_or("");
            fail!(GD_ERR_INTERNAL, "internal error (a panic in the engine, please report it): {msg}")
        }
    }
}

/// A handle type of the header (opaque there) and the struct it stands
/// for. `Inner` is `#[repr(C)]` with a `u64` tag as its first field, checked
/// on every use: that catches a pointer to something else and a released
/// workspace (a freed model or pool is undefined behaviour all the same:
/// its memory is gone).
pub(crate) trait Opaque {
    type Inner;
    const TAG: u64;
    const NAME: &'static str;
}

/// The struct behind `p`, after checking it is not NULL, is aligned and
/// carries the handle type's tag.
///
/// # Safety
/// `p` is NULL or points to at least 8 readable bytes, and to a live
/// `O::Inner` when those bytes are its tag (a handle this library returned,
/// or caller memory).
pub(crate) unsafe fn handle<'a, O: Opaque>(p: *const O, what: &str) -> Result<&'a O::Inner, gd_status> {
    if p.is_null() {
        return Err(fail!(GD_ERR_NULL_POINTER, "{what} is NULL"));
    }
    let inner = p.cast::<O::Inner>();
    if !inner.is_aligned() {
        return Err(fail!(GD_ERR_BAD_HANDLE, "{what} is not a {} (misaligned pointer)", O::NAME));
    }
    // SAFETY: non-NULL, aligned (Inner's alignment is at least u64's: its
    // first field is the u64 tag) and 8 bytes readable by the contract.
    let tag = unsafe { p.cast::<u64>().read() };
    if tag != O::TAG {
        return Err(fail!(GD_ERR_BAD_HANDLE, "{what} is not a live {}", O::NAME));
    }
    // SAFETY: the tag says it is a live Inner (the contract's other half).
    Ok(unsafe { &*inner })
}

/// [`handle`], mutable.
///
/// # Safety
/// As [`handle`], and no other reference to `*p` is in use (one thread at a
/// time per handle).
pub(crate) unsafe fn handle_mut<'a, O: Opaque>(p: *mut O, what: &str) -> Result<&'a mut O::Inner, gd_status> {
    // SAFETY: forwarded contract.
    unsafe { handle(p.cast_const(), what) }?;
    // SAFETY: checked just now; exclusive by the caller's contract.
    Ok(unsafe { &mut *p.cast::<O::Inner>() })
}

/// `*p` for a plain input struct, NULL-checked.
///
/// # Safety
/// `p` is NULL or points to a readable, initialised `T`.
pub(crate) unsafe fn input<'a, T>(p: *const T, what: &str) -> Result<&'a T, gd_status> {
    if p.is_null() {
        return Err(fail!(GD_ERR_NULL_POINTER, "{what} is NULL"));
    }
    if !p.is_aligned() {
        return Err(fail!(GD_ERR_INVALID_ARGUMENT, "{what} is misaligned"));
    }
    // SAFETY: non-NULL and aligned; readable by the caller's contract.
    Ok(unsafe { &*p })
}

/// An output location, NULL-checked and aligned.
pub(crate) fn output<T>(p: *mut T, what: &str) -> Result<*mut T, gd_status> {
    if p.is_null() {
        return Err(fail!(GD_ERR_NULL_POINTER, "{what} is NULL"));
    }
    if !p.is_aligned() {
        return Err(fail!(GD_ERR_INVALID_ARGUMENT, "{what} is misaligned"));
    }
    Ok(p)
}

/// Check that `len` elements of `T` at `p` can form a slice (not NULL when
/// `len > 0`, aligned, at most `isize::MAX` bytes).
pub(crate) fn span<T>(p: *const T, len: usize, what: &str) -> Result<(), gd_status> {
    if len == 0 {
        return Ok(());
    }
    if p.is_null() {
        return Err(fail!(GD_ERR_NULL_POINTER, "{what} is NULL with length {len}"));
    }
    if !p.is_aligned() {
        return Err(fail!(GD_ERR_ALIGNMENT, "{what} is not aligned to {} bytes", core::mem::align_of::<T>()));
    }
    if len.checked_mul(core::mem::size_of::<T>()).is_none_or(|b| b > isize::MAX as usize) {
        return Err(fail!(GD_ERR_INVALID_ARGUMENT, "{what}: length {len} is beyond the address space"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::panic, reason = "the panic is what is tested")]
    fn a_panic_becomes_an_internal_error_with_its_message() {
        let s = guard(|| panic!("kernel bug {}", 7));
        assert_eq!(s, gd_status::GD_ERR_INTERNAL);
        // SAFETY: NUL-terminated thread-local text.
        let text = unsafe { core::ffi::CStr::from_ptr(crate::gd_last_error()) }.to_string_lossy().into_owned();
        assert!(text.ends_with("kernel bug 7"), "{text}");
        assert_eq!(guard(|| Err(gd_status::GD_ERR_INDEX)), gd_status::GD_ERR_INDEX);
        assert_eq!(guard(|| Ok(())), gd_status::GD_OK);
    }
}
