//! The library's version, the C ABI's version and the spec version.

use core::ffi::c_char;

/// Version of this C interface: raised on every incompatible change of
/// the header (compare `gd_abi_version()` with it at run time).
pub const GD_ABI_VERSION: u32 = 1;

/// The library version ("0.1.0"), static NUL-terminated.
#[no_mangle]
pub extern "C" fn gd_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// `GD_ABI_VERSION` of the library linked in.
#[no_mangle]
pub extern "C" fn gd_abi_version() -> u32 {
    GD_ABI_VERSION
}

const SPEC_LEN: usize = engine_core::SPEC_VERSION.len();

/// `engine_core::SPEC_VERSION` with a NUL after it.
static SPEC_C: [u8; SPEC_LEN + 1] = {
    let s = engine_core::SPEC_VERSION.as_bytes();
    let mut b = [0u8; SPEC_LEN + 1];
    let mut i = 0;
    while i < SPEC_LEN {
        b[i] = s[i];
        i += 1;
    }
    b
};

/// The version of the inference contract the engine implements
/// ("gaze-detr-inference/1"), static NUL-terminated.
#[no_mangle]
pub extern "C" fn gd_spec_version() -> *const c_char {
    SPEC_C.as_ptr().cast()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_nul_terminated_copies() {
        // SAFETY: static NUL-terminated strings.
        let (v, s) = unsafe { (core::ffi::CStr::from_ptr(gd_version()), core::ffi::CStr::from_ptr(gd_spec_version())) };
        assert_eq!(v.to_str(), Ok(env!("CARGO_PKG_VERSION")));
        assert_eq!(s.to_str(), Ok("gaze-detr-inference/1"));
    }
}
