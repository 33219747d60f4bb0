"""Gaze-DETR reference model (inference only, CPU, PyTorch).

This is the executable form of `shared/spec/gaze-detr-inference.md`: DINO-4scale
(two-stage "standard", eval mode) plus the optional priority head, RPFM and
PAQI. Every module path reproduces the official DINO state-dict keys, so an
official DINO checkpoint loads with strict key and shape checking; the
extensions use the spec's keys (sections 2-4).

Written from the spec and from reading the official implementation's
semantics; no code of it is copied. The points where a converter or an engine
most easily goes wrong are commented with the spec section or the DINO
behaviour they follow.

Everything runs in float32 or float64 (`model.double()`): the fixture generator
runs both and records the spread, which sets the golden tolerances (spec 7).
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------

#: Keys that exist in DINO checkpoints but feed training only (denoising label
#: encoder). They are recognised and dropped, never an error.
TRAINING_ONLY_PREFIXES = ("label_enc.",)


# The paper's module ablation rows (Table "module_ablation_full"): (priority head trained with the
# priority loss, RPFM, PAQI) per row name.
MODULE_SETS = {
    "M0": (False, False, False),
    "M1": (True, False, False),
    "M2": (True, True, False),
    "M3": (True, False, True),
    "M4": (True, True, True),
}


@dataclasses.dataclass
class Config:
    """Every size of the model. Defaults are the paper's configuration."""

    num_classes: int = 2
    d_model: int = 256
    nheads: int = 8
    enc_layers: int = 6
    dec_layers: int = 6
    dim_feedforward: int = 2048
    num_levels: int = 4
    enc_points: int = 4
    dec_points: int = 4
    num_queries: int = 900
    # ResNet-50 topology; `backbone_width` is the stem width (64 in ResNet-50).
    backbone_width: int = 64
    backbone_blocks: Tuple[int, int, int, int] = (3, 4, 6, 3)
    input_size: Tuple[int, int] = (512, 512)  # (H, W)
    pe_temperature: float = 20.0
    num_select: int = 300
    mean: Tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: Tuple[float, float, float] = (0.229, 0.224, 0.225)
    # u16 frames: value/65535 unless a window (lo, hi) maps lo..hi to 0..1.
    u16_window: Optional[Tuple[float, float]] = None
    # Extensions (spec 2-4). Which are present is decided by the checkpoint.
    priority_head: bool = False
    rpfm: bool = False
    paqi: bool = False
    priority_grid: Tuple[int, int] = (64, 64)  # (Hp, Wp)
    paqi_k: int = 2
    paqi_r: int = 3
    paqi_radius: int = 2
    paqi_gate: bool = True
    gate_max: float = 0.005
    gate_entropy: float = 0.85
    gate_ratio: float = 1.05
    gn_groups: int = 32
    # Rows of the training-only `label_enc` (dn_labelbook_size + 1); None: absent.
    label_enc_rows: Optional[int] = None

    @property
    def backbone_channels(self) -> List[int]:
        """Output channels of layer2, layer3, layer4 (Bottleneck expansion 4)."""
        w = self.backbone_width
        return [w * 2 * 4, w * 4 * 4, w * 8 * 4]

    def modules(self) -> Dict[str, bool]:
        return {"priority_head": self.priority_head, "rpfm": self.rpfm, "paqi": self.paqi}

    def module_set(self) -> str:
        """Name of the paper's ablation row (M0..M4) for these modules."""
        key = (self.priority_head, self.rpfm, self.paqi)
        return next((name for name, mods in MODULE_SETS.items() if mods == key), "custom")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["modules"] = self.modules()
        d["module_set"] = self.module_set()
        d["backbone_channels"] = self.backbone_channels
        return d

    @staticmethod
    def from_json(d: dict) -> "Config":
        fields = {f.name for f in dataclasses.fields(Config)}
        kw = {}
        for k, v in d.items():
            if k in fields:
                kw[k] = tuple(v) if isinstance(v, list) else v
        return Config(**kw)

    @staticmethod
    def from_state_dict(sd: Dict[str, torch.Tensor], **given) -> "Config":
        """Derive every size that the shapes determine; the rest (heads vs points,
        input size, post-processing settings) must be given or default.

        nheads and n_points are not separable from the shapes (the sampling
        offsets have heads*levels*points*2 rows), so `nheads` comes from the
        caller (default 8, as DINO)."""
        c = Config(**given)
        c.d_model = sd["transformer.tgt_embed.weight"].shape[1]
        c.num_queries = sd["transformer.tgt_embed.weight"].shape[0]
        c.num_classes = sd["transformer.enc_out_class_embed.weight"].shape[0]
        c.num_levels = sd["transformer.level_embed"].shape[0]
        c.enc_layers = len({k.split(".")[3] for k in sd if k.startswith("transformer.encoder.layers.")})
        c.dec_layers = len({k.split(".")[3] for k in sd if k.startswith("transformer.decoder.layers.")})
        c.dim_feedforward = sd["transformer.encoder.layers.0.linear1.weight"].shape[0]
        rows = sd["transformer.encoder.layers.0.self_attn.attention_weights.weight"].shape[0]
        c.enc_points = rows // (c.nheads * c.num_levels)
        rows = sd["transformer.decoder.layers.0.cross_attn.attention_weights.weight"].shape[0]
        c.dec_points = rows // (c.nheads * c.num_levels)
        c.backbone_width = sd["backbone.0.body.conv1.weight"].shape[0]
        c.backbone_blocks = tuple(
            len({k.split(".")[4] for k in sd if k.startswith(f"backbone.0.body.layer{i}.")}) for i in range(1, 5)
        )
        if "label_enc.weight" in sd:
            c.label_enc_rows = sd["label_enc.weight"].shape[0]
        c.priority_head = "priority_head.0.weight" in sd
        c.rpfm = "rpfm.gamma" in sd
        c.paqi = "paqi.anchor_embed.weight" in sd
        if c.paqi:
            c.paqi_r = sd["paqi.size_priors"].shape[0]
            c.paqi_k = sd["paqi.anchor_embed.weight"].shape[0] // c.paqi_r
        return c


# --------------------------------------------------------------------------
# Backbone: ResNet-50 (torchvision v1.5 layout, stride on the 3x3) + FrozenBN
# --------------------------------------------------------------------------


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm with fixed statistics; eps 1e-5 inside the rsqrt (as DINO).
    No num_batches_tracked buffer (spec 1)."""

    def __init__(self, n: int):
        super().__init__()
        self.register_buffer("weight", torch.ones(n))
        self.register_buffer("bias", torch.zeros(n))
        self.register_buffer("running_mean", torch.zeros(n))
        self.register_buffer("running_var", torch.ones(n))

    def forward(self, x):
        scale = self.weight * (self.running_var + 1e-5).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int, downsample: bool):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = FrozenBatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = FrozenBatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = FrozenBatchNorm2d(planes * 4)
        self.downsample = (
            nn.Sequential(nn.Conv2d(inplanes, planes * 4, 1, stride=stride, bias=False), FrozenBatchNorm2d(planes * 4))
            if downsample
            else None
        )

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        identity = self.downsample(x) if self.downsample is not None else x
        return F.relu(out + identity)


class ResNetBody(nn.Module):
    def __init__(self, width: int, blocks: Tuple[int, int, int, int]):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = FrozenBatchNorm2d(width)
        inplanes = width
        for i, n in enumerate(blocks):
            planes = width * (2**i)
            stride = 1 if i == 0 else 2
            layer = []
            for b in range(n):
                layer.append(Bottleneck(inplanes, planes, stride if b == 0 else 1, downsample=(b == 0)))
                inplanes = planes * 4
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        x = self.layer1(x)
        c3 = self.layer2(x)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c3, c4, c5]  # strides 8, 16, 32


class BackboneBase(nn.Module):
    """`backbone.0` in DINO's Joiner; `backbone.1` is the parameter-free sine
    position embedding, computed by `sine_position_embedding` below."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.body = ResNetBody(cfg.backbone_width, cfg.backbone_blocks)


def sine_position_embedding(h: int, w: int, num_pos_feats: int, temperature: float, dtype) -> torch.Tensor:
    """DINO's PositionEmbeddingSineHW for an unpadded image (mask all False):
    y = row index + 1, x = col index + 1, normalized as y / (H + 1e-6) * 2pi;
    channel 2k / 2k+1 = sin / cos of pos / T^(2k/num_pos_feats); output
    channels are [pos_y (num_pos_feats), pos_x (num_pos_feats)]. Returns [C, h, w]."""
    eps = 1e-6
    scale = 2 * math.pi
    y = torch.arange(1, h + 1, dtype=torch.float32).to(dtype)[:, None].expand(h, w)
    x = torch.arange(1, w + 1, dtype=torch.float32).to(dtype)[None, :].expand(h, w)
    y = y / (h + eps) * scale
    x = x / (w + eps) * scale
    return sine_grid_embedding(y, x, num_pos_feats, temperature).permute(2, 0, 1)


def sine_grid_embedding(y: torch.Tensor, x: torch.Tensor, num_pos_feats: int, temperature: float) -> torch.Tensor:
    """The sin / cos part of sine_position_embedding for positions y, x [..., h, w] already scaled
    (normalized position * 2pi): channel 2k / 2k+1 = sin / cos of pos / T^(2k/num_pos_feats), in
    y.dtype. Returns [..., h, w, 2 * num_pos_feats] ordered [pos_y, pos_x]."""
    dim_t = torch.arange(num_pos_feats, dtype=torch.float32).to(y.dtype)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_pos_feats)
    px = x[..., None] / dim_t
    py = y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=-1).flatten(-2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=-1).flatten(-2)
    return torch.cat((py, px), dim=-1)


# --------------------------------------------------------------------------
# Multi-scale deformable attention (pure PyTorch, grid_sample semantics)
# --------------------------------------------------------------------------


def ms_deform_sample(value_levels: List[torch.Tensor], loc: torch.Tensor, attn: torch.Tensor) -> torch.Tensor:
    """value_levels[l]: [heads, hd, H_l, W_l]; loc: [Q, heads, L, P, 2] in [0,1]
    image coordinates (x, y); attn: [Q, heads, L, P]. Bilinear sampling with
    zero padding and align_corners=False, i.e. pixel (i, j) has its centre at
    ((j+0.5)/W, (i+0.5)/H). Returns [Q, heads*hd]."""
    q, heads, nl, npnt, _ = loc.shape
    out = None
    for l, v in enumerate(value_levels):
        grid = (2 * loc[:, :, l] - 1).permute(1, 0, 2, 3)  # [heads, Q, P, 2]
        s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # [heads, hd, Q, P]
        contrib = (s * attn[:, :, l].permute(1, 0, 2)[:, None]).sum(-1)  # [heads, hd, Q]
        out = contrib if out is None else out + contrib
    return out.permute(2, 0, 1).reshape(q, -1)


class MSDeformAttn(nn.Module):
    def __init__(self, d_model: int, n_levels: int, n_heads: int, n_points: int):
        super().__init__()
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)

    def forward(self, query, reference_points, value_in, spatial_shapes):
        """query [Q, C]; reference_points [Q, 2] (x, y) or [Q, 4] (cx, cy, w, h),
        the same for every level (valid ratios are 1: no padding); value_in [S, C]."""
        nq = query.shape[0]
        hd = self.d_model // self.n_heads
        value = self.value_proj(value_in)
        off = self.sampling_offsets(query).view(nq, self.n_heads, self.n_levels, self.n_points, 2)
        attn = self.attention_weights(query).view(nq, self.n_heads, self.n_levels * self.n_points)
        attn = F.softmax(attn, -1).view(nq, self.n_heads, self.n_levels, self.n_points)
        if reference_points.shape[-1] == 2:
            # Encoder: offsets are in pixels of each level.
            norm = torch.tensor([[w, h] for (h, w) in spatial_shapes], dtype=query.dtype)  # [L, 2]
            loc = reference_points[:, None, None, None, :] + off / norm[None, None, :, None, :]
        else:
            # Decoder: offsets scale with the reference box, / n_points * wh * 0.5.
            loc = (
                reference_points[:, None, None, None, :2]
                + off / self.n_points * reference_points[:, None, None, None, 2:] * 0.5
            )
        levels = []
        start = 0
        for h, w in spatial_shapes:
            v = value[start : start + h * w].view(h, w, self.n_heads, hd).permute(2, 3, 0, 1)
            levels.append(v)
            start += h * w
        return self.output_proj(ms_deform_sample(levels, loc, attn))


class EncoderLayer(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.self_attn = MSDeformAttn(d, cfg.num_levels, cfg.nheads, cfg.enc_points)
        self.norm1 = nn.LayerNorm(d)
        self.linear1 = nn.Linear(d, cfg.dim_feedforward)
        self.linear2 = nn.Linear(cfg.dim_feedforward, d)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, src, pos, ref, shapes):
        # Post-norm (DINO pre_norm=False).
        src = self.norm1(src + self.self_attn(src + pos, ref, src, shapes))
        return self.norm2(src + self.linear2(F.relu(self.linear1(src))))


class Encoder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.layers = nn.ModuleList([EncoderLayer(cfg) for _ in range(cfg.enc_layers)])


class DecoderLayer(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        # Registration order mirrors DINO's so state_dict order matches too.
        self.cross_attn = MSDeformAttn(d, cfg.num_levels, cfg.nheads, cfg.dec_points)
        self.norm1 = nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, cfg.nheads, dropout=0.0)
        self.norm2 = nn.LayerNorm(d)
        self.linear1 = nn.Linear(d, cfg.dim_feedforward)
        self.linear2 = nn.Linear(cfg.dim_feedforward, d)
        self.norm3 = nn.LayerNorm(d)

    def forward(self, tgt, query_pos, ref, memory, shapes):
        # DINO module_seq = ['sa', 'ca', 'ffn'], each post-norm.
        q = (tgt + query_pos)[:, None]  # [N_q, 1, C]: MultiheadAttention is (L, N, E)
        sa = self.self_attn(q, q, tgt[:, None], need_weights=False)[0][:, 0]
        tgt = self.norm2(tgt + sa)
        tgt = self.norm1(tgt + self.cross_attn(tgt + query_pos, ref, memory, shapes))
        return self.norm3(tgt + self.linear2(F.relu(self.linear1(tgt))))


class MLP(nn.Module):
    def __init__(self, din: int, dh: int, dout: int, n: int):
        super().__init__()
        dims = [din] + [dh] * (n - 1)
        outs = [dh] * (n - 1) + [dout]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, outs))

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i + 1 < len(self.layers):
                x = F.relu(x)
        return x


def inverse_sigmoid(x, eps=1e-3):
    """DINO's clamp: log(max(x, eps) / max(1 - x, eps)) with x clamped to [0, 1]."""
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def sine_embed_4d(boxes: torch.Tensor, d_model: int) -> torch.Tensor:
    """gen_sineembed_for_position for 4-d references: [N, 4] -> [N, 2*d_model]
    ordered (y, x, w, h), each d_model/2 channels interleaving sin/cos with
    temperature 10000. DINO hard-codes 128 = d_model/2 for d_model 256; the
    reference uses d_model/2 so smaller configs keep the same structure."""
    npf = d_model // 2
    scale = 2 * math.pi
    dim_t = torch.arange(npf, dtype=torch.float32).to(boxes.dtype)
    dim_t = 10000 ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / npf)

    def emb(v):
        p = (v * scale)[:, None] / dim_t
        return torch.stack((p[:, 0::2].sin(), p[:, 1::2].cos()), dim=2).flatten(1)

    return torch.cat((emb(boxes[:, 1]), emb(boxes[:, 0]), emb(boxes[:, 2]), emb(boxes[:, 3])), dim=1)


class Decoder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.layers = nn.ModuleList([DecoderLayer(cfg) for _ in range(cfg.dec_layers)])
        self.norm = nn.LayerNorm(d)
        self.ref_point_head = MLP(2 * d, d, d, 2)
        # Set by GazeDETR: the shared heads (aliases of the top-level ones).
        self.bbox_embed: Optional[nn.ModuleList] = None
        self.class_embed: Optional[nn.ModuleList] = None


class Transformer(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.level_embed = nn.Parameter(torch.zeros(cfg.num_levels, d))
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.tgt_embed = nn.Embedding(cfg.num_queries, d)
        self.enc_output = nn.Linear(d, d)
        self.enc_output_norm = nn.LayerNorm(d)
        # Two-stage heads: separate tensors (two_stage_*_share = False).
        self.enc_out_class_embed = nn.Linear(d, cfg.num_classes)
        self.enc_out_bbox_embed = MLP(d, d, 4, 3)


class PAQI(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.anchor_embed = nn.Embedding(cfg.paqi_k * cfg.paqi_r, cfg.d_model)
        self.type_embed = nn.Embedding(1, cfg.d_model)
        self.register_buffer("size_priors", torch.full((cfg.paqi_r, 2), 0.02))


class RPFM(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.gamma = nn.Parameter(torch.zeros(cfg.num_levels))


# --------------------------------------------------------------------------
# Pre- and post-processing (spec 5)
# --------------------------------------------------------------------------


def frame_to_unit(frame: np.ndarray, cfg: Config, dtype) -> torch.Tensor:
    """8-bit gray / RGB or 16-bit gray -> [1, 3, h, w] in [0, 1].
    u8: v / 255; u16: v / 65535, or (v - lo) / (hi - lo) with a window."""
    if frame.ndim == 2:
        frame = frame[:, :, None]
    if frame.ndim != 3 or frame.shape[2] not in (1, 3) or frame.shape[0] == 0 or frame.shape[1] == 0:
        raise ValueError(f"unsupported frame shape {frame.shape}")
    t = torch.from_numpy(frame.astype(np.float64 if dtype == torch.float64 else np.float32))
    if frame.dtype == np.uint8:
        t = t / 255.0
    elif frame.dtype == np.uint16:
        if cfg.u16_window is None:
            t = t / 65535.0
        else:
            lo, hi = cfg.u16_window
            t = ((t - lo) / (hi - lo)).clamp(0, 1)
    else:
        raise ValueError(f"unsupported frame dtype {frame.dtype}")
    t = t.permute(2, 0, 1)
    if t.shape[0] == 1:
        t = t.expand(3, -1, -1)  # gray replicated to 3 channels
    return t[None].contiguous()


def preprocess(frame: np.ndarray, cfg: Config, dtype) -> torch.Tensor:
    """Scale to [0,1], bilinear resize (align_corners=False, no antialias) to
    the model input, normalize. Returns [1, 3, H, W]."""
    x = frame_to_unit(frame, cfg, dtype)
    h, w = cfg.input_size
    if x.shape[-2:] != (h, w):
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=False)
    mean = torch.tensor(cfg.mean, dtype=dtype)[None, :, None, None]
    std = torch.tensor(cfg.std, dtype=dtype)[None, :, None, None]
    return (x - mean) / std


def box_cxcywh_to_xyxy(b):
    cx, cy, w, h = b.unbind(-1)
    return torch.stack((cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), -1)


# --------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------


class GazeDETR(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.transformer = Transformer(cfg)
        # Shared decoder heads (dec_pred_*_embed_share): ONE module, registered
        # under class_embed.{i}, bbox_embed.{i} and transformer.decoder.*.{i}.
        cls = nn.Linear(d, cfg.num_classes)
        box = MLP(d, d, 4, 3)
        self.class_embed = nn.ModuleList([cls for _ in range(cfg.dec_layers)])
        self.bbox_embed = nn.ModuleList([box for _ in range(cfg.dec_layers)])
        self.transformer.decoder.bbox_embed = self.bbox_embed
        self.transformer.decoder.class_embed = self.class_embed
        # Training-only (denoising label encoder); kept so official keys load.
        if cfg.label_enc_rows is not None:
            self.label_enc = nn.Embedding(cfg.label_enc_rows, d)
        chans = cfg.backbone_channels
        projs = [nn.Sequential(nn.Conv2d(c, d, 1), nn.GroupNorm(cfg.gn_groups, d)) for c in chans]
        inc = chans[-1]
        for _ in range(cfg.num_levels - len(chans)):
            projs.append(nn.Sequential(nn.Conv2d(inc, d, 3, stride=2, padding=1), nn.GroupNorm(cfg.gn_groups, d)))
            inc = d
        self.input_proj = nn.ModuleList(projs)
        self.backbone = nn.Sequential(BackboneBase(cfg))
        if cfg.priority_head:
            self.priority_head = nn.Sequential(
                nn.Conv2d(d, d, 3, padding=1), nn.GroupNorm(cfg.gn_groups, d), nn.ReLU(), nn.Conv2d(d, 1, 1)
            )
        if cfg.rpfm:
            self.rpfm = RPFM(cfg)
        if cfg.paqi:
            self.paqi = PAQI(cfg)

    # -- stage helpers -----------------------------------------------------

    def _feature_levels(self, x):
        feats = self.backbone[0].body(x)
        srcs = [self.input_proj[l](f) for l, f in enumerate(feats)]
        for l in range(len(feats), self.cfg.num_levels):
            # DINO: the first extra level reads layer4, later ones the previous extra level.
            srcs.append(self.input_proj[l](feats[-1] if l == len(feats) else srcs[-1]))
        return feats, srcs

    def _priority(self, f1):
        hp, wp = self.cfg.priority_grid
        z = self.priority_head(f1)  # [1, 1, H0, W0]
        if z.shape[-2:] != (hp, wp):
            z = F.interpolate(z, size=(hp, wp), mode="bilinear", align_corners=False, antialias=False)
        z = z[0, 0]
        p = F.softmax(z.reshape(-1), 0).view(hp, wp)
        return z, p

    def _paqi_peaks(self, p):
        """Greedy peaks with square-window suppression (spec 4.1) and the gate (4.2)."""
        cfg = self.cfg
        # Plain ints (under the ONNX tracer, sizes would be traced tensors).
        hp, wp = int(p.shape[0]), int(p.shape[1])
        work = p.clone()
        suppressed = torch.zeros_like(p, dtype=torch.bool)
        peaks = []
        for _ in range(cfg.paqi_k):
            masked = torch.where(suppressed, torch.full_like(work, -math.inf), work)
            idx = int(torch.argmax(masked.reshape(-1)))  # first max = smallest row-major index
            u, v = divmod(idx, wp)
            peaks.append((u, v, p[u, v]))
            r = cfg.paqi_radius
            suppressed[max(0, u - r) : u + r + 1, max(0, v - r) : v + r + 1] = True
        pmax = p.max()
        nz = p[p > 0]
        entropy = -(nz * nz.log()).sum() / math.log(hp * wp)
        if cfg.paqi_k >= 2:
            ratio = peaks[0][2] / peaks[1][2]
        else:
            ratio = torch.tensor(math.inf, dtype=p.dtype)
        accepted = True
        if cfg.paqi_gate:
            accepted = bool(pmax >= cfg.gate_max) and bool(entropy <= cfg.gate_entropy)
            if cfg.paqi_k >= 2:
                accepted = accepted and bool(ratio >= cfg.gate_ratio)
        stats = torch.stack([pmax, entropy, ratio.to(p.dtype)])
        peak_t = torch.stack(
            [torch.stack([(v + 0.5) / wp * torch.ones((), dtype=p.dtype), (u + 0.5) / hp * torch.ones((), dtype=p.dtype), s]) for (u, v, s) in peaks]
        )
        return peaks, peak_t, stats, accepted

    # -- forward -------------------------------------------------------------

    @torch.no_grad()
    def forward(self, x: torch.Tensor, orig_size: Tuple[int, int]) -> Dict[str, torch.Tensor]:
        """x: [1, 3, H, W] normalized input; orig_size (h, w) of the frame.
        Returns every stage of spec section 8 (batch dimension removed)."""
        cfg = self.cfg
        dt = x.dtype
        d = cfg.d_model
        out: Dict[str, torch.Tensor] = {"input": x[0]}
        feats, srcs = self._feature_levels(x)
        for name, f in zip(("layer2", "layer3", "layer4"), feats):
            out[f"backbone.{name}"] = f[0]
        for l, s in enumerate(srcs):
            out[f"srcs.{l}"] = s[0]

        # Priority head reads the unmodulated level-0 feature (spec 2).
        p = None
        if cfg.priority_head:
            z, p = self._priority(srcs[0])
            out["priority.logits"] = z
            out["priority.map"] = p

        # RPFM (spec 3): F~ = F + gamma_l * (resize(P) * F), no renormalization.
        if cfg.rpfm:
            mod = []
            for l, s in enumerate(srcs):
                pl = F.interpolate(p[None, None], size=s.shape[-2:], mode="bilinear", align_corners=False, antialias=False)
                m = s + self.rpfm.gamma[l] * (pl * s)
                out[f"rpfm.{l}"] = m[0]
                mod.append(m)
            srcs = mod

        # Flatten levels; position + level embeddings (precomputable, spec 6).
        shapes = [tuple(s.shape[-2:]) for s in srcs]
        src_flat = torch.cat([s[0].flatten(1).t() for s in srcs], 0)  # [S, C]
        pos_flat = torch.cat(
            [
                sine_position_embedding(h, w, d // 2, cfg.pe_temperature, dt).flatten(1).t() + self.transformer.level_embed[l]
                for l, (h, w) in enumerate(shapes)
            ],
            0,
        )
        # Encoder reference points: pixel centres ((j+0.5)/W, (i+0.5)/H), per level.
        refs = []
        for h, w in shapes:
            yy, xx = torch.meshgrid(
                (torch.arange(h, dtype=dt) + 0.5) / h, (torch.arange(w, dtype=dt) + 0.5) / w, indexing="ij"
            )
            refs.append(torch.stack((xx.reshape(-1), yy.reshape(-1)), -1))
        enc_ref = torch.cat(refs, 0)

        memory = src_flat
        for layer in self.transformer.encoder.layers:
            memory = layer(memory, pos_flat, enc_ref, shapes)
        out["memory"] = memory

        # Two-stage "standard" selection (DINO gen_encoder_output_proposals).
        props = []
        for l, (h, w) in enumerate(shapes):
            yy, xx = torch.meshgrid(torch.arange(h, dtype=dt), torch.arange(w, dtype=dt), indexing="ij")
            grid = torch.stack(((xx.reshape(-1) + 0.5) / w, (yy.reshape(-1) + 0.5) / h), -1)
            wh = torch.full_like(grid, 0.05 * (2.0**l))
            props.append(torch.cat((grid, wh), -1))
        props = torch.cat(props, 0)
        valid = ((props > 0.01) & (props < 0.99)).all(-1, keepdim=True)
        props_unsig = torch.log(props / (1 - props)).masked_fill(~valid, math.inf)
        out["enc.output_proposals"] = props_unsig
        out_mem = memory.masked_fill(~valid, 0.0)
        out_mem = self.transformer.enc_output_norm(self.transformer.enc_output(out_mem))
        enc_cls = self.transformer.enc_out_class_embed(out_mem)
        # Invalid tokens keep their class logits (DINO does not mask them) and
        # get +inf box coordinates.
        enc_coord = self.transformer.enc_out_bbox_embed(out_mem) + props_unsig
        out["enc.outputs_class"] = enc_cls
        out["enc.outputs_coord_unsig"] = enc_coord
        topk_scores, topk_idx = torch.topk(enc_cls.max(-1)[0], cfg.num_queries)
        out["enc.topk_indices"] = topk_idx.to(torch.int64)
        out["enc.topk_scores"] = topk_scores
        ref_unsig = enc_coord[topk_idx]
        out["enc.refpoints_unsig"] = ref_unsig
        tgt = self.transformer.tgt_embed.weight  # embed_init_tgt: learned contents

        # PAQI (spec 4).
        if cfg.paqi:
            peaks, peak_t, stats, accepted = self._paqi_peaks(p)
            out["paqi.peaks"] = peak_t
            out["paqi.gate_stats"] = stats
            out["paqi.accepted"] = torch.tensor(int(accepted), dtype=torch.int64)
            if accepted:
                hp, wp = p.shape
                boxes = []
                for (u, v, _s) in peaks:
                    for r in range(cfg.paqi_r):
                        cx = torch.tensor((v + 0.5) / wp, dtype=dt)
                        cy = torch.tensor((u + 0.5) / hp, dtype=dt)
                        boxes.append(torch.stack((cx, cy, self.paqi.size_priors[r, 0], self.paqi.size_priors[r, 1])))
                anchor_ref = inverse_sigmoid(torch.stack(boxes))
                anchor_tgt = self.paqi.anchor_embed.weight + self.paqi.type_embed.weight[0]
                ref_unsig = torch.cat((ref_unsig, anchor_ref), 0)
                tgt = torch.cat((tgt, anchor_tgt), 0)
            else:
                anchor_ref = torch.zeros((0, 4), dtype=dt)
            out["paqi.refpoints_unsig"] = anchor_ref

        # Decoder with iterative box refinement.
        dec = self.transformer.decoder
        ref = ref_unsig.sigmoid()
        references = [ref]
        hs = []
        output = tgt
        for lid, layer in enumerate(dec.layers):
            query_pos = dec.ref_point_head(sine_embed_4d(ref, d))
            output = layer(output, query_pos, ref, memory, shapes)
            # Refinement uses the un-normed output (inside DINO's decoder).
            new_ref = (dec.bbox_embed[lid](output) + inverse_sigmoid(ref)).sigmoid()
            hs.append(dec.norm(output))
            references.append(new_ref)
            ref = new_ref
        hs_t = torch.stack(hs)
        out["dec.hs"] = hs_t
        out["dec.references"] = torch.stack(references)

        # Heads on the normed hs with the reference *before* the last layer.
        last = cfg.dec_layers - 1
        pred_logits = self.class_embed[last](hs_t[last])
        pred_boxes = (self.bbox_embed[last](hs_t[last]) + inverse_sigmoid(references[last])).sigmoid()
        out["pred_logits"] = pred_logits
        out["pred_boxes"] = pred_boxes

        # Post-processing (DINO PostProcess, no NMS).
        prob = pred_logits.sigmoid().reshape(-1)
        k = min(cfg.num_select, prob.numel())
        scores, idx = torch.topk(prob, k)
        qidx = torch.div(idx, cfg.num_classes, rounding_mode="floor")
        labels = idx % cfg.num_classes
        oh, ow = orig_size
        boxes = box_cxcywh_to_xyxy(pred_boxes)[qidx] * torch.tensor([ow, oh, ow, oh], dtype=dt)
        out["post.scores"] = scores
        out["post.labels"] = labels.to(torch.int64)
        out["post.boxes"] = boxes
        out["post.query_index"] = qidx.to(torch.int64)
        return out


# --------------------------------------------------------------------------
# Loading checkpoints
# --------------------------------------------------------------------------


def split_state_dict(sd: Dict[str, torch.Tensor]):
    """Strip `module.`, drop the training-only keys; returns (inference, dropped)."""
    clean, dropped = {}, []
    for k, v in sd.items():
        if k.startswith("module."):
            k = k[len("module.") :]
        if k.startswith(TRAINING_ONLY_PREFIXES):
            dropped.append(k)
        clean[k] = v
    return clean, dropped


def load_model(sd: Dict[str, torch.Tensor], **given) -> GazeDETR:
    """Build a model whose modules match the checkpoint and load it strictly
    (every key used, every shape equal)."""
    sd, _ = split_state_dict(sd)
    cfg = Config.from_state_dict(sd, **given)
    model = GazeDETR(cfg)
    model.load_state_dict(sd, strict=True)
    return model.eval()


def load_checkpoint(path: str, **given) -> GazeDETR:
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        sd = load_file(path)
    else:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        sd = ck["model"] if "model" in ck else ck
    return load_model(sd, **given)


if __name__ == "__main__":  # quick smoke run: python gaze_detr_ref.py
    cfg = Config(d_model=32, enc_layers=1, dec_layers=1, num_queries=20, backbone_width=4, input_size=(128, 128),
                 num_select=10, priority_head=True, rpfm=True, paqi=True, priority_grid=(16, 16))
    m = GazeDETR(cfg).eval()
    o = m(preprocess(np.zeros((100, 120), np.uint8), cfg, torch.float32), (100, 120))
    print(json.dumps({k: list(v.shape) for k, v in o.items()}, indent=1))
