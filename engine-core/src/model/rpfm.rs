//! RPFM (spec section 3, paper eq. for F~): F~_l = F_l + gamma_l * (P_l * F_l)
//! with P_l = bilinear resize of P to level l (align_corners=False, no
//! renormalization), broadcast over channels. It never depends on the gate.

use super::fit;
use crate::mem::Buf;

use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::{resize, Exec};

#[derive(Debug)]
pub(crate) struct Rpfm<'w> {
    gamma: Buf<'w, f32>,
    /// The priority grid (Hp, Wp) that P lives on.
    grid: (usize, usize),
}

impl<'w> Rpfm<'w> {
    pub(crate) fn load(
        st: &mut TensorStore<'_, 'w>,
        cfg: &ModelConfig,
        shapes: &[(usize, usize)],
    ) -> Result<Self, LoadError> {
        let gamma = st.next_shaped(&[shapes.len()])?.data;
        let [hp, wp] = cfg.priority_grid;
        Ok(Self { gamma, grid: (hp, wp) })
    }

    /// Modulate level l (src [C, h*w]) in place; `pl` is [h*w] scratch.
    pub(crate) fn apply(
        &self,
        ex: &Exec<'_>,
        l: usize,
        p: &[f32],
        src: &mut [f32],
        (h, w): (usize, usize),
        pl: &mut [f32],
    ) -> Result<(), InferError> {
        let g = *fit!(self.gamma, l)?;
        let hw = h * w;
        let pl = fit!(mut pl, ..hw)?;
        let (hp, wp) = self.grid;
        // The resize computes its taps as it goes (a single plane per
        // level: nothing to gain from keeping them), bit for bit those of a
        // planned resize.
        if (h, w) == self.grid {
            pl.copy_from_slice(fit!(p, ..hw)?);
        } else {
            resize::resize_bilinear(p, 1, hp, wp, pl, h, w)?;
        }
        let pl: &[f32] = pl;
        // Channels in tasks of 16 (elementwise: the split changes nothing).
        ex.for_chunks(src, 16 * hw, &|_, part| {
            for ch in part.chunks_exact_mut(hw) {
                for (f, &pv) in ch.iter_mut().zip(pl) {
                    *f += g * (pv * *f);
                }
            }
        });
        Ok(())
    }
}
