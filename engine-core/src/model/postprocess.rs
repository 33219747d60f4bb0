//! DINO post-processing (spec section 5): sigmoid, top `num_select` over
//! queries x classes (label = index mod classes), cxcywh -> xyxy scaled to
//! the original frame; no NMS.

use crate::error::InferError;
use crate::kernels::softmax::sigmoid;

/// One detection in original-frame pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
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
    let prob = prob.get_mut(..total).ok_or(InferError::WorkspaceMismatch)?;
    let order = order.get_mut(..total).ok_or(InferError::WorkspaceMismatch)?;
    let logits = logits.get(..total).ok_or(InferError::WorkspaceMismatch)?;
    let boxes = boxes.get(..n * 4).ok_or(InferError::WorkspaceMismatch)?;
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
