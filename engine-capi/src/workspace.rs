//! A workspace in caller memory, its handle included: initialising,
//! inferring into and releasing it allocate nothing.

use core::mem::{align_of, size_of};

use engine_core::{Detection, GateStats, Peak, Workspace};

use crate::entry::{guard, handle, handle_mut, output, span, Opaque};
use crate::error::{fail, gd_status};
use crate::model::{gd_model, load_error};

/// Most threads one workspace serves (the core's per-thread scratch slots).
pub const GD_MAX_THREADS: usize = 256;

/// A workspace (opaque), living at the start of the caller's memory.
#[derive(Debug)]
pub struct gd_workspace {
    _opaque: [u8; 0],
}

/// What a `gd_workspace` pointer points to (in the caller's memory).
#[repr(C)]
#[derive(Debug)]
pub(crate) struct WorkspaceHandle {
    tag: u64,
    pub(crate) ws: Workspace<'static>,
    /// What the last successful `gd_infer` produced.
    pub(crate) last: Option<Results>,
}

impl Opaque for gd_workspace {
    type Inner = WorkspaceHandle;
    const TAG: u64 = u64::from_le_bytes(*b"gd_wkspc");
    const NAME: &'static str = "gd_workspace";
}

/// The outputs of the last frame, pointing into the workspace buffers (in
/// the caller's memory): only `gd_infer`, which takes the handle mutably
/// and clears this first, rewrites them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Results {
    pub dets: *const Detection,
    pub n_dets: usize,
    /// NULL without the priority head.
    pub prio: *const f32,
    pub prio_len: usize,
    pub prio_grid: [u32; 2],
    pub peaks: *const Peak,
    pub n_peaks: usize,
    pub gate: Option<GateStats>,
}

impl Results {
    pub(crate) fn detections(&self) -> &[Detection] {
        // SAFETY: `dets` and `n_dets` came from the slice `infer` returned;
        // its memory (the caller's workspace memory) is unchanged until the
        // next gd_infer, which cannot run while `self` is borrowed.
        unsafe { core::slice::from_raw_parts(self.dets, self.n_dets) }
    }
    pub(crate) fn peaks(&self) -> &[Peak] {
        // SAFETY: as `detections`.
        unsafe { core::slice::from_raw_parts(self.peaks, self.n_peaks) }
    }
    pub(crate) fn priority_map(&self) -> Option<&[f32]> {
        // SAFETY: as `detections`; NULL when the model has no head.
        (!self.prio.is_null()).then(|| unsafe { core::slice::from_raw_parts(self.prio, self.prio_len) })
    }
}

fn check_threads(threads: usize) -> Result<(), gd_status> {
    if (1..=GD_MAX_THREADS).contains(&threads) {
        Ok(())
    } else {
        Err(fail!(GD_ERR_INVALID_ARGUMENT, "threads = {threads}: must be within 1..={GD_MAX_THREADS}"))
    }
}

/// Bytes of caller memory the workspace needs, handle and alignment slack
/// included.
fn bytes_for(model: &engine_core::Model, threads: usize) -> usize {
    (size_of::<WorkspaceHandle>() + align_of::<WorkspaceHandle>() - 1)
        .saturating_add(Workspace::required_bytes(model, threads))
}

/// `*bytes` = the bytes of memory `gd_workspace_init` needs for `model`
/// and up to `threads` threads working on one frame (1..=GD_MAX_THREADS),
/// at any alignment; known before anything is allocated.
///
/// # Safety
/// `model` is a live model; `bytes` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_workspace_bytes(model: *const gd_model, threads: usize, bytes: *mut usize) -> gd_status {
    guard(|| {
        // SAFETY: NULL or a live model by the contract.
        let m = unsafe { handle(model, "model") }?;
        let bytes = output(bytes, "bytes")?;
        check_threads(threads)?;
        // SAFETY: checked writable above.
        unsafe { bytes.write(bytes_for(&m.model, threads)) };
        Ok(())
    })
}

/// Initialise a workspace for `model` and `threads` threads in the `len`
/// bytes at `mem` (any alignment, at least `gd_workspace_bytes`); `*out`
/// receives the workspace, a pointer into `mem`, or NULL on failure.
/// Allocates nothing.
///
/// Lifetime: the memory belongs to the workspace from here until
/// `gd_workspace_release`: the caller must not read, write or free it in
/// between, and must keep it valid. The model must outlive the workspace's
/// use (a workspace fits the model it was made for; `gd_infer` with
/// another model fails with `GD_ERR_WORKSPACE_MISMATCH`).
///
/// # Safety
/// `model` is a live model; `mem` points to `len` writable bytes owned by
/// nothing else until `gd_workspace_release`; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_workspace_init(
    model: *const gd_model,
    threads: usize,
    mem: *mut u8,
    len: usize,
    out: *mut *mut gd_workspace,
) -> gd_status {
    guard(|| {
        let out = output(out, "out")?;
        // SAFETY: checked writable above; NULL until success.
        unsafe { out.write(core::ptr::null_mut()) };
        // SAFETY: NULL or a live model by the contract.
        let m = unsafe { handle(model, "model") }?;
        check_threads(threads)?;
        span(mem.cast_const(), len, "mem")?;
        let needed = bytes_for(&m.model, threads);
        if mem.is_null() || len < needed {
            return Err(fail!(
                GD_ERR_BUFFER_TOO_SMALL,
                "workspace memory holds {len} bytes, the model needs {needed} (gd_workspace_bytes)"
            ));
        }
        let skip = mem.align_offset(align_of::<WorkspaceHandle>());
        let head = skip + size_of::<WorkspaceHandle>();
        if head > len {
            return Err(fail!(GD_ERR_BUFFER_TOO_SMALL, "workspace memory holds {len} bytes, the model needs {needed}"));
        }
        // SAFETY: `head <= len`, so `mem + head` and the `len - head` bytes
        // after it lie inside the caller's buffer, which by the contract is
        // ours until gd_workspace_release: the slice never outlives it in
        // use (the 'static is the contract's, not the compiler's), and it
        // does not overlap the handle, which lies before `mem + head`.
        let rest: &'static mut [u8] = unsafe { core::slice::from_raw_parts_mut(mem.add(head), len - head) };
        let ws = Workspace::in_buffer(&m.model, threads, rest).map_err(|e| load_error(&e))?;
        // SAFETY: `mem + skip` is aligned for WorkspaceHandle and the
        // `size_of::<WorkspaceHandle>()` bytes after it are inside the buffer
        // (`head <= len`) and disjoint from `rest`.
        let h = unsafe { mem.add(skip) }.cast::<WorkspaceHandle>();
        // SAFETY: as above; `write` does not read or drop what was there.
        unsafe { h.write(WorkspaceHandle { tag: gd_workspace::TAG, ws, last: None }) };
        // SAFETY: checked writable above.
        unsafe { out.write(h.cast::<gd_workspace>()) };
        Ok(())
    })
}

/// End a workspace (NULL: nothing): its memory is the caller's again, to
/// free or reuse. Allocates and frees nothing (forgetting it leaks nothing
/// either, but the handle must not be used after the memory is reused).
///
/// # Safety
/// `ws` is NULL or a workspace from `gd_workspace_init` whose memory is
/// still valid, in use by no other thread.
#[no_mangle]
pub unsafe extern "C" fn gd_workspace_release(ws: *mut gd_workspace) -> gd_status {
    guard(|| {
        if ws.is_null() {
            return Ok(());
        }
        // SAFETY: a live workspace by the contract (tag checked).
        let h = unsafe { handle_mut(ws, "ws") }?;
        h.tag = 0;
        h.last = None;
        // SAFETY: `ws` holds an initialised WorkspaceHandle (tag was live) that
        // nothing uses after this: dropping it ends the borrow of the
        // caller's memory (its buffers are borrowed, so nothing is freed).
        unsafe { core::ptr::drop_in_place(ws.cast::<WorkspaceHandle>()) };
        Ok(())
    })
}
