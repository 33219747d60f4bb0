//! RPFM (spec section 3, paper eq. for F~): F~_l = F_l + gamma_l * (P_l * F_l)
//! with P_l = bilinear resize of P to level l (align_corners=False, no
//! renormalization), broadcast over channels. It never depends on the gate.

use alloc::vec::Vec;

use super::fit;
use alloc::borrow::Cow;

use super::weights::TensorStore;
use crate::error::{InferError, LoadError};
use crate::format::ModelConfig;
use crate::kernels::{resize, Exec};

#[derive(Debug)]
pub(crate) struct Rpfm<'w> {
    gamma: Cow<'w, [f32]>,
    /// Grid -> level l resize plans (None where the sizes agree).
    plans: Vec<Option<resize::ResizePlan>>,
}

impl<'w> Rpfm<'w> {
    pub(crate) fn load(
        st: &mut TensorStore<'_, 'w>,
        cfg: &ModelConfig,
        shapes: &[(usize, usize)],
    ) -> Result<Self, LoadError> {
        let gamma = st.next_shaped(&[shapes.len()])?.data;
        let [hp, wp] = cfg.priority_grid;
        let mut plans = Vec::new();
        for &(h, w) in shapes {
            plans.push(if (h, w) == (hp, wp) { None } else { Some(resize::ResizePlan::new(hp, wp, h, w)?) });
        }
        Ok(Self { gamma, plans })
    }

    /// Modulate level l (src [C, h*w]) in place; `pl` is [h*w] scratch.
    pub(crate) fn apply(
        &self,
        ex: &Exec<'_>,
        l: usize,
        p: &[f32],
        src: &mut [f32],
        hw: usize,
        pl: &mut [f32],
    ) -> Result<(), InferError> {
        let g = *fit!(self.gamma, l)?;
        let pl = fit!(mut pl, ..hw)?;
        match fit!(self.plans, l)? {
            Some(plan) => resize::resize_bilinear_planned(plan, p, 1, pl)?,
            None => pl.copy_from_slice(fit!(p, ..hw)?),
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
