//! DINO post-processing (spec section 5): sigmoid, top `num_select` over
//! queries x classes (label = index mod classes), cxcywh -> xyxy scaled to
//! the original frame; no NMS.

use super::{fit, Buffers, Taps};
use crate::error::InferError;
use crate::format::ModelConfig;
use crate::kernels::softmax::sigmoid;

/// One detection in original-frame pixels.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Detection {
    /// Sigmoid score.
    pub score: f32,
    /// Class index.
    pub label: u32,
    /// The decoder query it came from.
    pub query: u32,
    /// x0, y0, x1, y1 in pixels of the original frame.
    pub bbox: [f32; 4],
}

/// Fill `dets` (length = number to keep) from logits [N, C] and boxes [N, 4].
/// `prob` and `order` are [N*C] scratch. Ties rank the smaller flat index first.
#[allow(clippy::too_many_arguments)] // plain arrays in, plain arrays out
pub(crate) fn postprocess(
    logits: &[f32],
    boxes: &[f32],
    n: usize,
    classes: usize,
    frame_w: usize,
    frame_h: usize,
    prob: &mut [f32],
    order: &mut [u32],
    dets: &mut [Detection],
) -> Result<(), InferError> {
    let total = n * classes;
    let prob = fit!(mut prob, ..total)?;
    let order = fit!(mut order, ..total)?;
    let logits = fit!(logits, ..total)?;
    let boxes = fit!(boxes, ..n * 4)?;
    for (p, &l) in prob.iter_mut().zip(logits) {
        *p = sigmoid(l);
    }
    for (i, o) in order.iter_mut().enumerate() {
        *o = i as u32;
    }
    let cmp = |a: &u32, b: &u32| prob[*b as usize].total_cmp(&prob[*a as usize]).then(a.cmp(b));
    let k = dets.len().min(total);
    if k < total {
        order.select_nth_unstable_by(k, cmp);
    }
    order[..k].sort_unstable_by(cmp);
    let (fw, fh) = (frame_w as f32, frame_h as f32);
    for (det, &idx) in dets.iter_mut().zip(order.iter()) {
        let idx = idx as usize;
        let q = idx / classes;
        let b = &boxes[q * 4..q * 4 + 4];
        let (cx, cy, w, h) = (b[0], b[1], b[2], b[3]);
        *det = Detection {
            score: prob[idx],
            label: (idx % classes) as u32,
            query: q as u32,
            bbox: [(cx - 0.5 * w) * fw, (cy - 0.5 * h) * fh, (cx + 0.5 * w) * fw, (cy + 0.5 * h) * fh],
        };
    }
    Ok(())
}

/// Post-process the `nq` queries' heads into `ws.dets` (for a frame of
/// `frame_w` x `frame_h` pixels) and report them (spec section 8:
/// `post.*`). Returns how many detections were kept.
pub(crate) fn run(
    ws: &mut Buffers,
    cfg: &ModelConfig,
    nq: usize,
    frame_w: usize,
    frame_h: usize,
    taps: &mut Taps<'_>,
) -> Result<usize, InferError> {
    let classes = cfg.num_classes;
    let keep = cfg.num_select.min(nq * classes);
    let dets = fit!(mut ws.dets, ..keep)?;
    postprocess(
        &ws.pred_logits,
        &ws.pred_boxes,
        nq,
        classes,
        frame_w,
        frame_h,
        &mut ws.post_prob,
        &mut ws.post_order,
        dets,
    )?;
    if taps.on() {
        let (sc, bx) = fit!(mut ws.post_f32, ..keep * 5)?.split_at_mut(keep);
        let (lb, qi) = fit!(mut ws.post_i64, ..keep * 2)?.split_at_mut(keep);
        for (i, det) in dets.iter().enumerate() {
            sc[i] = det.score;
            bx[i * 4..i * 4 + 4].copy_from_slice(&det.bbox);
            lb[i] = i64::from(det.label);
            qi[i] = i64::from(det.query);
        }
        taps.f32("post.scores", &[keep], sc);
        taps.i64("post.labels", &[keep], lb);
        taps.f32("post.boxes", &[keep, 4], bx);
        taps.i64("post.query_index", &[keep], qi);
    }
    Ok(keep)
}
