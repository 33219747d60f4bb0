//! An optional thread pool (engine-std's), for inference on several cores.
//! The only part of the C API that starts threads; a caller that wants no
//! threads and no allocation does without it.

use engine_std::threads::Pool;

use crate::entry::{guard, handle, output, Opaque};
use crate::error::{fail, gd_status};
use crate::workspace::GD_MAX_THREADS;

/// A thread pool (opaque). May be shared by threads: concurrent inferences
/// on one pool take turns.
#[derive(Debug)]
pub struct gd_pool {
    _opaque: [u8; 0],
}

/// What a `gd_pool` pointer points to.
#[repr(C)]
#[derive(Debug)]
pub(crate) struct PoolHandle {
    tag: u64,
    pub(crate) pool: Pool,
}

impl Opaque for gd_pool {
    type Inner = PoolHandle;
    const TAG: u64 = u64::from_le_bytes(*b"gd_pool\0");
    const NAME: &'static str = "gd_pool";
}

/// Start a pool of `threads` threads in all (1..=GD_MAX_THREADS; the
/// calling thread is one of them, so `threads - 1` are started; fewer if the
/// system refuses some, see `gd_pool_threads`). Allocates. `*out` is NULL
/// on failure.
///
/// # Safety
/// `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_pool_new(threads: usize, out: *mut *mut gd_pool) -> gd_status {
    guard(|| {
        let out = output(out, "out")?;
        // SAFETY: checked writable above.
        unsafe { out.write(core::ptr::null_mut()) };
        if !(1..=GD_MAX_THREADS).contains(&threads) {
            return Err(fail!(GD_ERR_INVALID_ARGUMENT, "threads = {threads}: must be within 1..={GD_MAX_THREADS}"));
        }
        let h = Box::new(PoolHandle { tag: gd_pool::TAG, pool: Pool::new(threads) });
        // SAFETY: checked writable above.
        unsafe { out.write(Box::into_raw(h).cast::<gd_pool>()) };
        Ok(())
    })
}

/// `*threads` = the threads the pool has (the caller's included).
///
/// # Safety
/// `pool` is a live pool; `threads` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_pool_threads(pool: *const gd_pool, threads: *mut usize) -> gd_status {
    guard(|| {
        // SAFETY: NULL or a live pool by the contract.
        let p = unsafe { handle(pool, "pool") }?;
        let threads = output(threads, "threads")?;
        // SAFETY: checked writable above.
        unsafe { threads.write(p.pool.threads()) };
        Ok(())
    })
}

/// Stop the pool's threads and free it (NULL: nothing). No inference may be
/// using it.
///
/// # Safety
/// `pool` is NULL or a pool from `gd_pool_new` not yet freed.
#[no_mangle]
pub unsafe extern "C" fn gd_pool_free(pool: *mut gd_pool) -> gd_status {
    guard(|| {
        if pool.is_null() {
            return Ok(());
        }
        // SAFETY: a live pool by the contract (tag checked).
        unsafe { handle(pool.cast_const(), "pool") }?;
        // SAFETY: it came from Box::into_raw in gd_pool_new.
        let mut b = unsafe { Box::from_raw(pool.cast::<PoolHandle>()) };
        b.tag = 0;
        drop(b);
        Ok(())
    })
}

/// The header lets threads share a pool: it must be `Sync`.
const _: () = {
    const fn shared<T: Sync>() {}
    shared::<Pool>();
};
