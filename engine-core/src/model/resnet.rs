//! ResNet-50 body (torchvision v1.5: the stride sits on the 3x3 conv) with
//! FrozenBatchNorm folded into every convolution by the converter. Returns
//! the layer2/3/4 outputs (strides 8, 16, 32), DINO's
//! `return_interm_indices = [1, 2, 3]`.

use super::fit;
use super::layers::Conv;
use super::scratch::scratch;
use super::weights::TensorStore;
use super::Taps;
use crate::error::{InferError, LoadError};
use crate::format::{limits, ModelConfig};
use crate::kernels::{pool, Exec, KernelError};
use crate::mem::Mem;

#[derive(Debug)]
struct Bottleneck<'a> {
    conv1: Conv<'a>,
    conv2: Conv<'a>,
    conv3: Conv<'a>,
    downsample: Option<Conv<'a>>,
}

/// The backbone's weights.
#[derive(Debug)]
pub(crate) struct ResNet<'a> {
    stem: Conv<'a>,
    /// Every stage's bottlenecks one after the other (fixed capacity:
    /// loading allocates nothing); `stage_blocks` says how many per stage.
    blocks: heapless::Vec<Bottleneck<'a>, { limits::MAX_BACKBONE_BLOCKS }>,
    stage_blocks: [usize; 4],
}

/// Buffer sizes (floats) the backbone needs for one input size.
#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct ResNetPlan {
    /// Two ping-pong activation buffers.
    pub act: usize,
    /// Bottleneck temporaries (after conv1, after conv2).
    pub t1: usize,
    pub t2: usize,
    /// Downsample branch.
    pub ds: usize,
    /// layer2/3/4 outputs: (channels, h, w).
    pub outs: [(usize, usize, usize); 3],
}

scratch! {
    /// Backbone scratch: two ping-pong activation buffers, the
    /// bottleneck's two inner buffers (after conv1, after conv2), the
    /// downsample branch, and the Winograd scratch of the 3x3 convolutions
    /// that have the filters (also the priority head's, in the neck, when
    /// the arena is otherwise free).
    pub(crate) struct ResNetScratch { a, b, t1, t2, ds, wino }
}

const LAYERS: [&str; 3] = ["backbone.layer2", "backbone.layer3", "backbone.layer4"];

impl ResNetPlan {
    /// Report the layer2/3/4 outputs (spec section 8 `backbone.*`).
    pub(crate) fn report(&self, feats: &[Mem<'_, f32>; 3], taps: &mut Taps<'_>) {
        for ((name, &(c, h, w)), f) in LAYERS.iter().zip(&self.outs).zip(feats) {
            taps.f32(name, &[c, h, w], f);
        }
    }

    /// The scratch plan, with `wino` floats of Winograd scratch.
    pub(crate) fn scratch(&self, wino: usize) -> ResNetScratch<usize> {
        ResNetScratch { a: self.act, b: self.act, t1: self.t1, t2: self.t2, ds: self.ds, wino }
    }
}

impl<'a> ResNet<'a> {
    /// Whether the weights are borrowed (a prepacked file).
    pub(crate) fn stem_borrowed(&self) -> bool {
        self.stem.w.is_borrowed()
    }

    /// Bytes of the Winograd filters (besides the direct ones).
    pub(crate) fn winograd_bytes(&self) -> usize {
        self.blocks.iter().filter_map(|b| b.conv2.wino.as_ref()).map(|w| w.bytes()).sum()
    }

    /// The four stages' bottlenecks.
    fn stages(&self) -> impl Iterator<Item = &[Bottleneck<'a>]> {
        let mut rest = &self.blocks[..];
        self.stage_blocks.iter().map(move |&nb| {
            let (blocks, after) = rest.split_at(nb.min(rest.len()));
            rest = after;
            blocks
        })
    }

    /// The stem (7x7 stride 2) and the four stages' bottlenecks, from the
    /// table (`backbone.0.body.*`): the first block of every stage has the
    /// downsample branch and, from layer2 on, stride 2 on its 3x3.
    pub(crate) fn load(st: &mut TensorStore<'_, 'a>, cfg: &ModelConfig) -> Result<Self, LoadError> {
        let stem = Conv::load(st, 2, 3)?;
        let mut blocks = heapless::Vec::new();
        for (si, &nb) in cfg.backbone_blocks.iter().enumerate() {
            for b in 0..nb {
                let s = if b == 0 && si > 0 { 2 } else { 1 };
                let blk = Bottleneck {
                    conv1: Conv::load(st, 1, 0)?,
                    conv2: Conv::load(st, s, 1)?,
                    conv3: Conv::load(st, 1, 0)?,
                    downsample: if b == 0 { Some(Conv::load(st, s, 0)?) } else { None },
                };
                // `validate` caps the blocks at MAX_BACKBONE_BLOCKS.
                blocks.push(blk).map_err(|_| LoadError::Limit {
                    what: "ResNet blocks",
                    value: cfg.backbone_blocks.iter().sum(),
                    limit: limits::MAX_BACKBONE_BLOCKS,
                })?;
            }
        }
        Ok(Self { stem, blocks, stage_blocks: cfg.backbone_blocks })
    }

    /// Walk the shapes once and size every buffer.
    pub(crate) fn plan(&self, h: usize, w: usize) -> ResNetPlan {
        let mut p = ResNetPlan::default();
        let (mut h, mut w) = (self.stem.out_side(h), self.stem.out_side(w));
        p.act = self.stem.c_out * h * w;
        // max-pool 3x3 s2 p1
        h = pool_side(h);
        w = pool_side(w);
        let mut c = self.stem.c_out;
        p.act = p.act.max(c * h * w);
        for (si, blocks) in self.stages().enumerate() {
            for blk in blocks {
                p.t1 = p.t1.max(blk.conv1.c_out * h * w);
                let (oh, ow) = (blk.conv2.out_side(h), blk.conv2.out_side(w));
                p.t2 = p.t2.max(blk.conv2.c_out * oh * ow);
                if let Some(ds) = &blk.downsample {
                    p.ds = p.ds.max(ds.c_out * oh * ow);
                }
                c = blk.conv3.c_out;
                h = oh;
                w = ow;
                p.act = p.act.max(c * h * w);
            }
            if si >= 1 {
                if let Some(o) = p.outs.get_mut(si - 1) {
                    *o = (c, h, w);
                }
            }
        }
        p
    }

    /// Run the body on input [3, h, w]; writes layer2/3/4 into `outs`.
    /// Bias, ReLU and the residual join are fused into the convolutions.
    pub(crate) fn forward(
        &self,
        ex: &Exec<'_>,
        input: &[f32],
        h: usize,
        w: usize,
        scratch: ResNetScratch<&mut [f32]>,
        outs: &mut [Mem<'_, f32>; 3],
    ) -> Result<(), InferError> {
        let ResNetScratch { a, b, t1, t2, ds, wino } = scratch;
        let (h1, w1) = self.stem.forward(ex, input, h, w, a, true, None)?;
        let c = self.stem.c_out;
        let (mut h, mut w) = (pool_side(h1), pool_side(w1));
        let n = c * h * w;
        pool::max_pool2d_3x3_s2_p1(ex, fit!(a, ..c * h1 * w1)?, c, h1, w1, fit!(mut b, ..n)?)?;
        let (mut x, mut y) = (b, a);
        let mut outs = outs.iter_mut();
        for (si, blocks) in self.stages().enumerate() {
            for blk in blocks {
                let (h_, w_) = blk.conv1.forward(ex, x, h, w, t1, true, None)?;
                let (oh, ow) = blk.conv2.forward_ws(ex, t1, h_, w_, t2, true, None, wino)?;
                // out = relu(conv3(t2) + identity or downsample(x)).
                let identity: &[f32] = match &blk.downsample {
                    Some(dsc) => {
                        dsc.forward(ex, x, h, w, ds, false, None)?;
                        ds
                    }
                    None => x,
                };
                blk.conv3.forward(ex, t2, oh, ow, y, true, Some(identity))?;
                core::mem::swap(&mut x, &mut y);
                h = oh;
                w = ow;
            }
            if si >= 1 {
                let c = blocks.last().map_or(0, |b| b.conv3.c_out);
                let m = c * h * w;
                let dst = outs.next().ok_or(KernelError::Shape {
                    kernel: module_path!(),
                    what: "outs",
                    expected: 3,
                    got: si - 1,
                })?;
                fit!(mut dst, ..m)?.copy_from_slice(fit!(x, ..m)?);
            }
        }
        Ok(())
    }
}

fn pool_side(n: usize) -> usize {
    (n + 2 - 3) / 2 + 1
}
