//! Priority head (spec section 2, paper eq. for Psi): 3x3 conv C->C, GroupNorm,
//! ReLU, 1x1 conv C->1 on the unmodulated level-0 feature; the logits are
//! resized to the priority grid (bilinear, align_corners=False; identity when
//! level 0 already has that size) and a softmax over all cells gives P.

use super::layers::{Conv, Norm};
use super::weights::TensorStore;
use super::{fit, shape_err};
use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::{resize, softmax, Exec};

#[derive(Debug)]
pub(crate) struct PriorityHead<'w> {
    conv0: Conv<'w>,
    gn: Norm<'w>,
    conv3: Conv<'w>,
    groups: usize,
    /// The priority grid (Hp, Wp) the level-0 logits are resized to.
    grid: (usize, usize),
}

/// Scratch for the head at level 0 (H0 x W0).
pub(crate) struct PriorityBufs<'a> {
    pub hidden: &'a mut [f32],  // [C, H0*W0]
    pub logits0: &'a mut [f32], // [H0*W0]
    pub wino: &'a mut [f32],    // Winograd scratch for the 3x3 conv
}

impl<'w> PriorityHead<'w> {
    /// Bytes of the Winograd filters (besides the direct ones).
    pub(crate) fn winograd_bytes(&self) -> usize {
        self.conv0.wino.as_ref().map_or(0, |w| w.bytes())
    }

    pub(crate) fn load(st: &mut TensorStore<'_, 'w>, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let [hp, wp] = cfg.priority_grid;
        Ok(Self {
            conv0: Conv::load(st, 1, 1)?,
            gn: Norm::load(st)?,
            conv3: Conv::load(st, 1, 0)?,
            groups: cfg.gn_groups,
            grid: (hp, wp),
        })
    }

    /// f1 [C, h, w] -> logits [Hp*Wp] and P [Hp*Wp].
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        f1: &[f32],
        h: usize,
        w: usize,
        bufs: PriorityBufs<'_>,
        logits: &mut [f32],
        p: &mut [f32],
    ) -> Result<(), InferError> {
        let PriorityBufs { hidden, logits0, wino } = bufs;
        self.conv0.forward_ws(ex, f1, h, w, hidden, false, None, wino)?;
        self.gn.group_norm(ex, hidden, h * w, self.groups)?;
        crate::kernels::activation::relu_inplace(fit!(mut hidden, ..self.conv0.c_out * h * w)?);
        let (hp, wp) = self.grid;
        if (h, w) == (hp, wp) {
            self.conv3.forward(ex, hidden, h, w, logits, false, None)?;
        } else {
            // Taps computed as the resize goes (one plane: nothing to gain
            // from keeping them), bit for bit those of a planned resize.
            let l0 = fit!(mut logits0, ..h * w)?;
            self.conv3.forward(ex, hidden, h, w, l0, false, None)?;
            resize::resize_bilinear(l0, 1, h, w, logits, hp, wp)?;
        }
        if p.len() != logits.len() {
            return Err(shape_err!("priority map (Hp * Wp)", logits.len(), p.len()).into());
        }
        p.copy_from_slice(logits);
        softmax::softmax_inplace(p);
        Ok(())
    }
}
