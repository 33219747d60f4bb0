//! Reading the last frame's results out of a workspace.

use engine_core::{Detection, GateStats, Peak};

use crate::entry::{guard, handle, output, span};
use crate::error::{fail, gd_status};
use crate::workspace::{gd_workspace, Results};

/// One detection in pixels of the frame given to `gd_infer`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct gd_detection {
    /// Sigmoid score, 0..1.
    pub score: f32,
    /// Class index.
    pub label: u32,
    /// The decoder query it came from.
    pub query: u32,
    /// x0, y0, x1, y1.
    pub bbox: [f32; 4],
}

impl From<&Detection> for gd_detection {
    fn from(d: &Detection) -> Self {
        Self { score: d.score, label: d.label, query: d.query, bbox: d.bbox }
    }
}

/// One PAQI peak of the priority map.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct gd_peak {
    /// Grid row and column.
    pub row: u32,
    pub col: u32,
    /// Normalized centre x = (col + 0.5) / grid width, y likewise.
    pub x: f32,
    pub y: f32,
    /// The priority at the peak.
    pub value: f32,
}

impl From<&Peak> for gd_peak {
    fn from(p: &Peak) -> Self {
        Self { row: p.row, col: p.col, x: p.x, y: p.y, value: p.value }
    }
}

/// The PAQI gate's statistics and decision.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct gd_gate {
    pub max: f32,
    pub entropy: f32,
    /// top1 / top2 of the peaks (infinity with fewer than 2).
    pub ratio: f32,
    /// 1: the anchor queries were injected; 0: rejected.
    pub accepted: u32,
}

impl From<GateStats> for gd_gate {
    fn from(g: GateStats) -> Self {
        Self { max: g.max, entropy: g.entropy, ratio: g.ratio, accepted: g.accepted.into() }
    }
}

/// The workspace's last results, or `GD_ERR_NO_RESULT`.
///
/// # Safety
/// `ws` is NULL or a live workspace not being written by another thread.
unsafe fn last<'a>(ws: *const gd_workspace) -> Result<&'a Results, gd_status> {
    // SAFETY: forwarded contract.
    let h = unsafe { handle(ws, "ws") }?;
    h.last.as_ref().ok_or_else(|| {
        fail!(GD_ERR_NO_RESULT, "no result: no successful gd_infer on this workspace since it was initialised")
    })
}

/// `*count` = the detections of the last frame (best first).
///
/// # Safety
/// `ws` is a live workspace; `count` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_detection_count(ws: *const gd_workspace, count: *mut usize) -> gd_status {
    guard(|| {
        // SAFETY: forwarded contract.
        let r = unsafe { last(ws) }?;
        let count = output(count, "count")?;
        // SAFETY: checked writable above.
        unsafe { count.write(r.detections().len()) };
        Ok(())
    })
}

/// `*det` = detection `index` of the last frame (0: the best).
///
/// # Safety
/// `ws` is a live workspace; `det` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_detection_get(ws: *const gd_workspace, index: usize, det: *mut gd_detection) -> gd_status {
    guard(|| {
        // SAFETY: forwarded contract.
        let r = unsafe { last(ws) }?;
        let det = output(det, "det")?;
        let dets = r.detections();
        let d = dets.get(index).ok_or_else(|| fail!(GD_ERR_INDEX, "detection {index} of {}", dets.len()))?;
        // SAFETY: checked writable above.
        unsafe { det.write(d.into()) };
        Ok(())
    })
}

/// Copy the best `min(count, capacity)` detections of the last frame to
/// `out` (NULL allowed when `capacity` is 0); `*count` = all of them.
///
/// # Safety
/// `ws` is a live workspace; `out` points to `capacity` writable
/// `gd_detection`s; `count` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_detections_copy(
    ws: *const gd_workspace,
    out: *mut gd_detection,
    capacity: usize,
    count: *mut usize,
) -> gd_status {
    guard(|| {
        // SAFETY: forwarded contract.
        let r = unsafe { last(ws) }?;
        // SAFETY: forwarded contract (`out` holds `capacity` elements).
        unsafe { copy_items(r.detections(), out, capacity, count) }
    })
}

/// Copy the priority map of the last frame (row-major, `height * width`
/// floats in 0..1) to `out`, which holds `capacity` floats; `*width` and
/// `*height` = its grid. With `capacity` 0 (`out` may be NULL) only the grid
/// is reported; a smaller nonzero `capacity` is `GD_ERR_BUFFER_TOO_SMALL`
/// (grid reported, nothing copied). `GD_ERR_NO_RESULT` without the
/// priority head.
///
/// # Safety
/// `ws` is a live workspace; `out` points to `capacity` writable floats;
/// `width`, `height` are NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_priority_map(
    ws: *const gd_workspace,
    out: *mut f32,
    capacity: usize,
    width: *mut u32,
    height: *mut u32,
) -> gd_status {
    guard(|| {
        // SAFETY: forwarded contract.
        let r = unsafe { last(ws) }?;
        let (width, height) = (output(width, "width")?, output(height, "height")?);
        span(out.cast_const(), capacity, "out")?;
        let map = r.priority_map().ok_or_else(|| fail!(GD_ERR_NO_RESULT, "the model has no priority head"))?;
        // SAFETY: both checked writable above.
        unsafe {
            width.write(r.prio_grid[0]);
            height.write(r.prio_grid[1]);
        }
        if capacity == 0 {
            return Ok(());
        }
        if capacity < map.len() {
            return Err(fail!(
                GD_ERR_BUFFER_TOO_SMALL,
                "the priority map has {} floats, out holds {capacity}",
                map.len()
            ));
        }
        // SAFETY: `span` checked `out` for `capacity >= map.len()` floats,
        // writable by the contract; the map lies in the workspace memory,
        // which the caller does not hand out as `out`.
        unsafe { core::ptr::copy_nonoverlapping(map.as_ptr(), out, map.len()) };
        Ok(())
    })
}

/// Copy the first `min(count, capacity)` PAQI peaks of the last frame (in
/// selection order) to `out` (NULL allowed when `capacity` is 0); `*count`
/// = all of them (0 without PAQI).
///
/// # Safety
/// `ws` is a live workspace; `out` points to `capacity` writable
/// `gd_peak`s; `count` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_peaks_copy(
    ws: *const gd_workspace,
    out: *mut gd_peak,
    capacity: usize,
    count: *mut usize,
) -> gd_status {
    guard(|| {
        // SAFETY: forwarded contract.
        let r = unsafe { last(ws) }?;
        // SAFETY: forwarded contract (`out` holds `capacity` elements).
        unsafe { copy_items(r.peaks(), out, capacity, count) }
    })
}

/// `*gate` = the PAQI gate of the last frame; `GD_ERR_NO_RESULT` without
/// PAQI.
///
/// # Safety
/// `ws` is a live workspace; `gate` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn gd_gate_stats(ws: *const gd_workspace, gate: *mut gd_gate) -> gd_status {
    guard(|| {
        // SAFETY: forwarded contract.
        let r = unsafe { last(ws) }?;
        let gate = output(gate, "gate")?;
        let g = r.gate.ok_or_else(|| fail!(GD_ERR_NO_RESULT, "the model has no PAQI gate"))?;
        // SAFETY: checked writable above.
        unsafe { gate.write(g.into()) };
        Ok(())
    })
}

/// The first `min(items.len(), capacity)` items, converted, to `out`, and
/// `items.len()` to `*count` (the detections' and the peaks' copy).
///
/// # Safety
/// `out` points to `capacity` writable `T`s (NULL allowed when `capacity`
/// is 0); `count` is NULL or writable.
unsafe fn copy_items<S, T>(items: &[S], out: *mut T, capacity: usize, count: *mut usize) -> Result<(), gd_status>
where
    for<'x> &'x S: Into<T>,
{
    let count = output(count, "count")?;
    span(out.cast_const(), capacity, "out")?;
    for (i, item) in items.iter().take(capacity).enumerate() {
        // SAFETY: i < capacity, and `span` checked `out` for capacity
        // elements (writable by the contract).
        unsafe { out.add(i).write(item.into()) };
    }
    // SAFETY: checked writable above.
    unsafe { count.write(items.len()) };
    Ok(())
}
