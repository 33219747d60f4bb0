//! One frame through the model, into the workspace.

use engine_core::{CpuFeatures, Frame, InferError, InferOptions, KernelMode, Parallel, Pixels};

use crate::entry::{guard, handle, handle_mut, input, output, span};
use crate::error::{fail, gd_status};
use crate::model::gd_model;
use crate::pool::gd_pool;
use crate::workspace::{gd_workspace, Results};

/// `gd_frame.format`: 8-bit gray, one byte per pixel.
pub const GD_PIXELS_GRAY8: u32 = 0;
/// `gd_frame.format`: 8-bit RGB, 3 bytes per pixel, interleaved.
pub const GD_PIXELS_RGB8: u32 = 1;
/// `gd_frame.format`: 16-bit gray (raw thermal counts), one native-endian
/// `uint16_t` per pixel, 2-byte aligned.
pub const GD_PIXELS_GRAY16: u32 = 2;

/// `gd_infer_options.kernels`: the fastest kernels the CPU features allow.
pub const GD_KERNELS_AUTO: u32 = 0;
/// Portable kernels (no explicit SIMD).
pub const GD_KERNELS_PORTABLE: u32 = 1;
/// The AVX2 + FMA kernels even where AVX-512F is available.
pub const GD_KERNELS_AVX2: u32 = 2;
/// The naive reference loops (slow; the test oracle).
pub const GD_KERNELS_REFERENCE: u32 = 3;

/// `gd_infer_options.cpu`: detect the features of the CPU this runs on
/// (CPUID), the default.
pub const GD_CPU_HOST: u32 = 0;
/// `gd_infer_options.cpu`: the features are the ones OR-ed with this flag
/// (just `GD_CPU_STATED`: none, the portable path), for firmware that knows
/// its part. Stating a feature the CPU lacks is undefined behaviour (an
/// illegal instruction).
pub const GD_CPU_STATED: u32 = 0x100;
/// With `GD_CPU_STATED`: the CPU has AVX2, FMA and F16C (x86-64).
pub const GD_CPU_AVX2_FMA_F16C: u32 = 0x1;
/// With `GD_CPU_STATED | GD_CPU_AVX2_FMA_F16C`: the CPU also has AVX-512F.
pub const GD_CPU_AVX512F: u32 = 0x2;

/// One frame, row-major, no row padding.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct gd_frame {
    /// The pixels: `width * height` of `format`.
    pub pixels: *const core::ffi::c_void,
    /// Bytes at `pixels`: exactly `width * height * bytes per pixel`.
    pub len: usize,
    pub width: u32,
    pub height: u32,
    /// One of `GD_PIXELS_*`.
    pub format: u32,
}

/// Per-call options; `gd_infer_options_default` fills the defaults, and a
/// NULL options pointer means them.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct gd_infer_options {
    /// Keep detections with score >= this, within 0..1 (default 0: all
    /// `max_detections`).
    pub score_threshold: f32,
    /// One of `GD_KERNELS_*` (default `GD_KERNELS_AUTO`).
    pub kernels: u32,
    /// `GD_CPU_HOST` (default), or `GD_CPU_STATED` OR-ed with the features.
    pub cpu: u32,
    /// Threads for this frame (NULL, the default: the calling thread only).
    /// At most the workspace's thread count work at once.
    pub pool: *const gd_pool,
}

impl Default for gd_infer_options {
    fn default() -> Self {
        Self { score_threshold: 0.0, kernels: GD_KERNELS_AUTO, cpu: GD_CPU_HOST, pool: core::ptr::null() }
    }
}

/// Fill `*opts` with the defaults (threshold 0, automatic kernels, the host
/// CPU's features, no pool).
///
/// # Safety
/// `opts` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_infer_options_default(opts: *mut gd_infer_options) -> gd_status {
    guard(|| {
        let opts = output(opts, "opts")?;
        // SAFETY: checked writable above.
        unsafe { opts.write(gd_infer_options::default()) };
        Ok(())
    })
}

fn kernels(k: u32) -> Result<KernelMode, gd_status> {
    Ok(match k {
        GD_KERNELS_AUTO => KernelMode::Auto,
        GD_KERNELS_PORTABLE => KernelMode::Portable,
        GD_KERNELS_AVX2 => KernelMode::Avx2,
        GD_KERNELS_REFERENCE => KernelMode::Reference,
        _ => return Err(fail!(GD_ERR_INVALID_ARGUMENT, "kernels = {k}: not a GD_KERNELS_* value")),
    })
}

fn cpu(c: u32) -> Result<CpuFeatures, gd_status> {
    if c == GD_CPU_HOST {
        return Ok(engine_std::threads::host_cpu());
    }
    let known = GD_CPU_STATED | GD_CPU_AVX2_FMA_F16C | GD_CPU_AVX512F;
    if c & GD_CPU_STATED == 0 || c & !known != 0 || (c & GD_CPU_AVX512F != 0 && c & GD_CPU_AVX2_FMA_F16C == 0) {
        return Err(fail!(
            GD_ERR_INVALID_ARGUMENT,
            "cpu = {c:#x}: GD_CPU_HOST, or GD_CPU_STATED with GD_CPU_AVX2_FMA_F16C (and GD_CPU_AVX512F)"
        ));
    }
    let mut f = CpuFeatures::none();
    if c & GD_CPU_AVX2_FMA_F16C != 0 {
        // SAFETY: the C caller states its CPU has AVX2, FMA and F16C; the
        // header documents that a false statement is undefined behaviour,
        // as for CpuFeatures::with_avx2_fma_f16c.
        f = unsafe { f.with_avx2_fma_f16c() };
    }
    if c & GD_CPU_AVX512F != 0 {
        // SAFETY: as above, for AVX-512F.
        f = unsafe { f.with_avx512f() };
    }
    Ok(f)
}

/// The frame's pixels as the core's slice, after checking the byte count.
///
/// # Safety
/// `f.pixels` points to `f.len` readable bytes that stay unchanged during
/// the call.
unsafe fn frame<'a>(f: &gd_frame) -> Result<Frame<'a>, gd_status> {
    let (w, h) = (f.width as usize, f.height as usize);
    let bpp = match f.format {
        GD_PIXELS_GRAY8 => 1,
        GD_PIXELS_RGB8 => 3,
        GD_PIXELS_GRAY16 => 2,
        other => return Err(fail!(GD_ERR_INVALID_ARGUMENT, "frame format = {other}: not a GD_PIXELS_* value")),
    };
    let expected = w.checked_mul(h).and_then(|n| n.checked_mul(bpp));
    if expected != Some(f.len) {
        return Err(fail!(
            GD_ERR_FRAME,
            "frame {}x{} of {bpp} byte(s) per pixel needs {} bytes, len is {}",
            f.width,
            f.height,
            w as u128 * h as u128 * bpp as u128,
            f.len
        ));
    }
    let pixels = match f.format {
        GD_PIXELS_GRAY16 => {
            let p = f.pixels.cast::<u16>();
            span(p, f.len / 2, "frame pixels")?;
            // SAFETY: `span` checked non-NULL (when non-empty), 2-byte
            // alignment and the length; readable by the contract.
            Pixels::Gray16(if f.len == 0 { &[] } else { unsafe { core::slice::from_raw_parts(p, f.len / 2) } })
        }
        fmt => {
            let p = f.pixels.cast::<u8>();
            span(p, f.len, "frame pixels")?;
            // SAFETY: `span` checked non-NULL (when non-empty) and the
            // length; readable by the contract.
            let s = if f.len == 0 { &[] } else { unsafe { core::slice::from_raw_parts(p, f.len) } };
            if fmt == GD_PIXELS_RGB8 {
                Pixels::Rgb8(s)
            } else {
                Pixels::Gray8(s)
            }
        }
    };
    Ok(Frame { width: w, height: h, pixels })
}

fn infer_error(e: &InferError) -> gd_status {
    match e {
        InferError::EmptyFrame | InferError::FrameTooLarge { .. } | InferError::FrameSize { .. } => {
            fail!(GD_ERR_FRAME, "{e}")
        }
        InferError::WorkspaceMismatch => fail!(GD_ERR_WORKSPACE_MISMATCH, "{e}"),
        // The C API sets no temporal priority: reaching this is a bug.
        InferError::Kernel(_) | InferError::Temporal(_) => fail!(GD_ERR_INTERNAL, "{e}"),
    }
}

/// Run one frame of `model` in `ws`; the results are read from `ws`
/// afterwards (`gd_detection_*`, `gd_priority_map`, `gd_peaks_copy`,
/// `gd_gate_stats`) and stay valid until the next `gd_infer` on `ws` or its
/// release. On failure `ws` holds no result. Allocates nothing.
///
/// `opts` may be NULL (the defaults). The pixels are read during the call
/// only.
///
/// # Safety
/// `model` is a live model, `ws` a live workspace used by no other thread,
/// `frame` a valid `gd_frame` whose pixels are readable, `opts` NULL or a
/// valid `gd_infer_options` whose pool is NULL or live.
#[no_mangle]
pub unsafe extern "C" fn gd_infer(
    model: *const gd_model,
    ws: *mut gd_workspace,
    frame: *const gd_frame,
    opts: *const gd_infer_options,
) -> gd_status {
    guard(|| {
        // SAFETY: NULL or a live model by the contract.
        let m = unsafe { handle(model, "model") }?;
        // SAFETY: NULL or a live workspace, used by this thread only.
        let h = unsafe { handle_mut(ws, "ws") }?;
        h.last = None;
        // SAFETY: NULL or a valid gd_frame by the contract.
        let f = unsafe { input(frame, "frame") }?;
        // SAFETY: the pixels are readable by the contract.
        let frame = unsafe { self::frame(f) }?;
        let o = if opts.is_null() {
            gd_infer_options::default()
        } else {
            // SAFETY: non-NULL, a valid gd_infer_options by the contract.
            *unsafe { input(opts, "opts") }?
        };
        let t = o.score_threshold;
        if !(t.is_finite() && (0.0..=1.0).contains(&t)) {
            return Err(fail!(GD_ERR_INVALID_ARGUMENT, "score_threshold = {t}: must be within 0..1"));
        }
        let pool = if o.pool.is_null() {
            None
        } else {
            // SAFETY: non-NULL, a live pool by the contract.
            Some(unsafe { handle(o.pool, "opts.pool") }?)
        };
        let parallel = pool.map(|p| &p.pool as &dyn Parallel);
        let iopts = InferOptions {
            score_threshold: t,
            kernels: kernels(o.kernels)?,
            cpu: cpu(o.cpu)?,
            parallel,
            ..InferOptions::default()
        };
        let cfg = m.model.config();
        let out = engine_core::infer_with(&m.model, &mut h.ws, &frame, &iopts, None).map_err(|e| infer_error(&e))?;
        let [hp, wp] = cfg.priority_grid;
        let results = Results {
            dets: out.detections.as_ptr(),
            n_dets: out.detections.len(),
            prio: out.priority_map.map_or(core::ptr::null(), <[f32]>::as_ptr),
            prio_len: out.priority_map.map_or(0, <[f32]>::len),
            prio_grid: [u32::try_from(wp).unwrap_or(0), u32::try_from(hp).unwrap_or(0)],
            peaks: out.peaks.as_ptr(),
            n_peaks: out.peaks.len(),
            gate: out.gate,
        };
        h.last = Some(results);
        Ok(())
    })
}
