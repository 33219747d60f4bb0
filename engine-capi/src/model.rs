//! Opening a model from the caller's weight bytes, and what C needs to know
//! of it to size its arrays.

use engine_core::{LoadError, LoadOptions, Model};

use crate::entry::{guard, handle, input, output, span, Opaque};
use crate::error::{fail, gd_status};

/// A loaded model (opaque). Read-only once open: one model may serve
/// several workspaces and threads at once.
#[derive(Debug)]
pub struct gd_model {
    _opaque: [u8; 0],
}

/// What a `gd_model` pointer points to. `'static`: the model may borrow
/// the caller's weight bytes (a prepacked file), which the C contract of
/// `gd_model_open` keeps valid until `gd_model_free`.
#[repr(C)]
#[derive(Debug)]
pub(crate) struct ModelHandle {
    tag: u64,
    pub(crate) model: Model<'static>,
}

impl Opaque for gd_model {
    type Inner = ModelHandle;
    const TAG: u64 = u64::from_le_bytes(*b"gd_model");
    const NAME: &'static str = "gd_model";
}

/// Choices made at load (`NULL` options: the defaults).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct gd_load_options {
    /// Nonzero (default): Winograd filters for the 3x3 convolutions of f32
    /// files, faster and larger; 0: direct convolutions only, for a board
    /// short of memory.
    pub winograd: u32,
}

/// What a C caller needs to know of a model to size its arrays.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct gd_model_info {
    /// The network's input size (frames of any size are resized to it).
    pub input_width: u32,
    pub input_height: u32,
    /// Most detections one frame can give (`num_select`).
    pub max_detections: u32,
    pub num_classes: u32,
    /// The priority map's grid (0 x 0 without the priority head).
    pub priority_width: u32,
    pub priority_height: u32,
    /// PAQI peaks per frame (0 without PAQI).
    pub max_peaks: u32,
    /// The paper's modules present: 1 or 0.
    pub has_priority_head: u32,
    pub has_rpfm: u32,
    pub has_paqi: u32,
}

fn u32_of(n: usize) -> u32 {
    // The loader caps every configuration value far below u32::MAX
    // (format::limits); saturate rather than wrap if that ever changed.
    u32::try_from(n).unwrap_or(u32::MAX)
}

impl gd_model_info {
    pub(crate) fn of(model: &Model) -> Self {
        let cfg = model.config();
        let m = cfg.modules;
        let [ih, iw] = cfg.input_size;
        let [hp, wp] = if m.priority_head { cfg.priority_grid } else { [0, 0] };
        Self {
            input_width: u32_of(iw),
            input_height: u32_of(ih),
            max_detections: u32_of(cfg.num_select.min(cfg.max_queries().saturating_mul(cfg.num_classes))),
            num_classes: u32_of(cfg.num_classes),
            priority_width: u32_of(wp),
            priority_height: u32_of(hp),
            max_peaks: if m.paqi { u32_of(cfg.paqi.k) } else { 0 },
            has_priority_head: m.priority_head.into(),
            has_rpfm: m.rpfm.into(),
            has_paqi: m.paqi.into(),
        }
    }
}

/// Open a model from a converted weight file (`gaze-detr-convert`) of `len`
/// bytes at `bytes`; `*out` receives the model, or NULL on failure
/// (`GD_ERR_MODEL` with the reason in `gd_last_error`; `GD_ERR_OUT_OF_MEMORY`
/// when a plain file's weights do not fit in the heap).
///
/// Lifetime: the `len` bytes at `bytes` must stay valid and unchanged until
/// `gd_model_free` (a flash region, a mapped file, a buffer the caller
/// keeps). A prepacked file (`gaze-detr-convert convert --layout packed`)
/// is read in place: the model borrows every weight from these bytes and
/// allocates only its small tables (well under 1 MiB for the paper model);
/// its bytes must then start on a 64-byte boundary (e.g. a static array
/// declared `_Alignas(64)`, a mapped file), or the open fails with
/// `GD_ERR_ALIGNMENT` naming the misaligned tensor (never a silent copy). A
/// plain file (any alignment) is decoded into allocated memory.
///
/// `opts` may be NULL.
///
/// # Safety
/// `bytes` points to `len` readable bytes; `opts` is NULL or a valid
/// `gd_load_options`; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_model_open(
    bytes: *const u8,
    len: usize,
    opts: *const gd_load_options,
    out: *mut *mut gd_model,
) -> gd_status {
    guard(|| {
        let out = output(out, "out")?;
        // SAFETY: checked writable above; cleared first so every failure
        // leaves NULL behind.
        unsafe { out.write(core::ptr::null_mut()) };
        span(bytes, len, "bytes")?;
        let load = if opts.is_null() {
            LoadOptions::default()
        } else {
            // SAFETY: non-NULL; a valid gd_load_options by the contract.
            let o = unsafe { input(opts, "opts") }?;
            LoadOptions { winograd: o.winograd != 0 }
        };
        let data: &[u8] = if len == 0 {
            &[]
        } else {
            // SAFETY: `span` checked non-NULL and the length; readable and
            // unchanged for as long as the model lives by the contract.
            unsafe { core::slice::from_raw_parts(bytes, len) }
        };
        let model = Model::from_bytes_with(data, &load).map_err(|e| load_error(&e))?;
        let h = Box::new(ModelHandle { tag: gd_model::TAG, model });
        // SAFETY: checked writable above.
        unsafe { out.write(Box::into_raw(h).cast::<gd_model>()) };
        Ok(())
    })
}

/// The status and message of a rejected file.
pub(crate) fn load_error(e: &LoadError) -> gd_status {
    match e {
        LoadError::BufferTooSmall { .. } => fail!(GD_ERR_BUFFER_TOO_SMALL, "{e}"),
        LoadError::Kernel(_) => fail!(GD_ERR_INTERNAL, "{e}"),
        LoadError::OutOfMemory { .. } => fail!(GD_ERR_OUT_OF_MEMORY, "{e}"),
        LoadError::Misaligned { .. } => fail!(GD_ERR_ALIGNMENT, "weight file rejected: {e}"),
        _ => fail!(GD_ERR_MODEL, "weight file rejected: {e}"),
    }
}

/// Free a model opened by `gd_model_open` (NULL: nothing). Its workspaces
/// must not be used with it afterwards; after this returns, the weight bytes
/// may be freed.
///
/// # Safety
/// `model` is NULL or a model from `gd_model_open` not yet freed, in use by
/// no other thread.
#[no_mangle]
pub unsafe extern "C" fn gd_model_free(model: *mut gd_model) -> gd_status {
    guard(|| {
        if model.is_null() {
            return Ok(());
        }
        // SAFETY: a live model by the contract (its tag is checked).
        unsafe { handle(model.cast_const(), "model") }?;
        // SAFETY: it came from Box::into_raw in gd_model_open; the tag is
        // cleared so a second free of memory not yet reused is caught.
        let mut b = unsafe { Box::from_raw(model.cast::<ModelHandle>()) };
        b.tag = 0;
        drop(b);
        Ok(())
    })
}

/// Fill `*info` with the model's sizes and modules.
///
/// # Safety
/// `model` is a live model; `info` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_model_query(model: *const gd_model, info: *mut gd_model_info) -> gd_status {
    guard(|| {
        // SAFETY: NULL or a live model by the contract.
        let m = unsafe { handle(model, "model") }?;
        let info = output(info, "info")?;
        // SAFETY: checked writable above.
        unsafe { info.write(gd_model_info::of(&m.model)) };
        Ok(())
    })
}

/// The header lets threads share a model: it must be `Sync`.
const _: () = {
    const fn shared<T: Sync>() {}
    shared::<Model<'static>>();
};
