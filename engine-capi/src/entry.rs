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
            let msg = payload.downcast_ref::<&str>().copied().or_else(|| payload.downcast_ref::<String>().map(String::as_str)).unwrap_or("");
            fail!(GD_ERR_INTERNAL, "internal error (a panic in the engine, please report it): {msg}")
        }
    }
}

/// The tag at the start of every handle, checked on every use: catches a
/// pointer to something else and a released workspace (a freed model or
/// pool is undefined behaviour all the same: the memory is gone).
pub(crate) trait Tagged {
    const TAG: u64;
    const NAME: &'static str;
    fn tag(&self) -> u64;
}

/// `*p`, after checking it is not NULL, is aligned for `T` and carries
/// `T`'s tag.
///
/// # Safety
/// `p` is NULL or points to readable memory of at least `size_of::<T>()`
/// bytes (a handle this library returned, or caller memory).
pub(crate) unsafe fn handle<'a, T: Tagged>(p: *const T, what: &str) -> Result<&'a T, gd_status> {
    if p.is_null() {
        return Err(fail!(GD_ERR_NULL_POINTER, "{what} is NULL"));
    }
    if !p.is_aligned() {
        return Err(fail!(GD_ERR_BAD_HANDLE, "{what} is not a {} (misaligned pointer)", T::NAME));
    }
    // SAFETY: non-NULL, aligned, readable by the caller's contract; the tag
    // says whether it is a live T.
    let h = unsafe { &*p };
    if h.tag() != T::TAG {
        return Err(fail!(GD_ERR_BAD_HANDLE, "{what} is not a live {}", T::NAME));
    }
    Ok(h)
}

/// [`handle`], mutable.
///
/// # Safety
/// As [`handle`], and no other reference to `*p` is in use (one thread at a
/// time per handle).
pub(crate) unsafe fn handle_mut<'a, T: Tagged>(p: *mut T, what: &str) -> Result<&'a mut T, gd_status> {
    // SAFETY: forwarded contract.
    unsafe { handle(p.cast_const(), what) }?;
    // SAFETY: checked just now; exclusive by the caller's contract.
    Ok(unsafe { &mut *p })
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
