"""MarkerNet: siamese features, correlation pyramid, ConvGRU refinement, convex upsampling.

Coordinates are pixel centres of the *working* image (``cfg.work_size``). The network
refines the map at 1/8 of the marker's working resolution and upsamples its change
relative to a reference map, so that a warm start that is already right stays exact.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .corr import CorrPyramid
from .encoder import Encoder
from .update import UpdateBlock


@dataclass
class MarkerNetOutput:
    """maps: one ``(B, 2, H, W)`` map per refinement stage (the global match first, then each
    iteration), in working-image pixels; visibility: matching ``(B, 1, H, W)`` logits;
    match_logits: ``(B, H/8 * W/8, Hi/8 * Wi/8)`` global-match logits of every marker cell."""

    maps: list[torch.Tensor]
    visibility: list[torch.Tensor]
    match_logits: torch.Tensor


@dataclass
class MarkerEncoding:
    """What MarkerNet computes from the marker alone, reusable for every image it is matched
    to at the same working size: features ``(B, D, h, w)``, the GRU's initial hidden state
    and its context ``(B, C, h, w)`` (at 1/8 of the marker's working resolution)."""

    features: torch.Tensor
    hidden: torch.Tensor
    context: torch.Tensor


def identity_map(b: int, h: int, w: int, image_hw: tuple[int, int], device) -> torch.Tensor:
    """The marker grid ``(b, 2, h, w)`` stretched over an image of ``image_hw``."""
    H, W = image_hw
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) * H / h - 0.5
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) * W / w - 0.5
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], 0).expand(b, 2, h, w)


def warp_points(M: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Points ``(B, 2, H, W)`` through homographies ``(B, 3, 3)`` -> ``(B, 2, H, W)``."""
    p = torch.einsum("bij,bjhw->bihw", M[:, :, :2].to(m.dtype), m) + M[:, :, 2:, None].to(m.dtype)
    # A wild prediction can land on the homography's horizon (w = 0): keep it finite (and far
    # away), so that a capped loss stays finite instead of turning the step into NaN.
    w = p[:, 2:]
    w = torch.where(w >= 0, w.clamp_min(1e-6), w.clamp_max(-1e-6))
    return p[:, :2] / w


def to_eighth(m: torch.Tensor) -> torch.Tensor:
    """A full-resolution map ``(B, 2, H, W)`` -> ``(B, 2, H/8, W/8)`` in 1/8 image pixels."""
    return (F.avg_pool2d(m, 8) + 0.5) / 8 - 0.5


def convex_upsample(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(B, C, h, w)`` -> ``(B, C, 8h, 8w)``: each fine pixel is a learned convex
    combination of its coarse 3x3 neighbourhood (RAFT)."""
    B, C, h, w = x.shape
    mask = torch.softmax(mask.view(B, 1, 9, 8, 8, h, w), 2)
    up = F.unfold(x, 3, padding=1).view(B, C, 9, 1, 1, h, w)
    up = (mask * up).sum(2)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(B, C, 8 * h, 8 * w)


class MarkerNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        h, w = cfg.work_size
        if h % 8 or w % 8:
            raise ValueError(f"work_size {cfg.work_size} must be multiples of 8")
        self.cfg = cfg
        self.fnet = Encoder(cfg.encoder_dims, cfg.feature_dim, "instance")
        self.cnet = Encoder(cfg.encoder_dims, cfg.hidden_dim + cfg.context_dim, "group")
        corr_dim = cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2
        self.update = UpdateBlock(corr_dim, cfg.hidden_dim, cfg.context_dim)
        self.init_vis = nn.Conv2d(1, 1, 1)

    def encode_marker(self, marker: torch.Tensor) -> MarkerEncoding:
        """marker ``(B, 3, Hm, Wm)`` in [0, 1] -> its encoding (see ``MarkerEncoding``)."""
        h, ctx = self.cnet(marker).split([self.cfg.hidden_dim, self.cfg.context_dim], 1)
        return MarkerEncoding(self.fnet(marker), torch.tanh(h), torch.relu(ctx))

    def forward(self, marker: torch.Tensor, image: torch.Tensor, init: torch.Tensor | None = None,
                iters: int | None = None, encoded: MarkerEncoding | None = None) -> MarkerNetOutput:
        """marker ``(B, 3, Hm, Wm)``, image ``(B, 3, Hi, Wi)`` in [0, 1], sides multiples of 8;
        init: optional ``(B, 2, Hm, Wm)`` starting map in image pixels; encoded: the marker's
        ``encode_marker``, when already computed (a video matches one marker to every frame)."""
        cfg = self.cfg
        iters = cfg.iters if iters is None else iters
        B, _, Hm, Wm = marker.shape
        Hi, Wi = image.shape[-2:]
        if encoded is not None:
            fm, h, ctx = encoded.features, encoded.hidden, encoded.context
            fi = self.fnet(image)
        else:
            fm, fi = self.fnet(torch.cat([marker, image], 0)).split(B, 0) if marker.shape == image.shape \
                else (self.fnet(marker), self.fnet(image))
            h, ctx = self.cnet(marker).split([cfg.hidden_dim, cfg.context_dim], 1)
            h, ctx = torch.tanh(h), torch.relu(ctx)
        corr = CorrPyramid(fm, fi, cfg.corr_levels, cfg.corr_radius)

        ident = identity_map(B, Hm, Wm, (Hi, Wi), marker.device)
        ident8 = to_eighth(ident)
        coords8, peak, logits = corr.global_match(cfg.match_temperature)
        if init is None:
            ref = ident
            ref8 = ident8
        else:
            ref = init
            ref8 = to_eighth(init)
            coords8 = ref8.clone()
        # The global match is supervised as stage 0 (upsampled plainly).
        maps = [ref + 8 * F.interpolate(coords8 - ref8, scale_factor=8, mode="bilinear",
                                        align_corners=False)]
        vis0 = self.init_vis(peak)
        vis = [F.interpolate(vis0, scale_factor=8, mode="bilinear", align_corners=False)]
        scale = torch.tensor([Wi / 8, Hi / 8], device=marker.device).view(1, 2, 1, 1)
        for _ in range(iters):
            coords8 = coords8.detach()
            flow = (coords8 - ident8) / scale
            h, step, mask, v = self.update(h, ctx, corr.lookup(coords8), flow)
            coords8 = coords8 + step
            up = convex_upsample(torch.cat([coords8 - ref8, v], 1), mask)
            maps.append(ref + 8 * up[:, :2])
            vis.append(up[:, 2:])
        return MarkerNetOutput(maps, vis, logits)

    def refine(self, image: torch.Tensor, encoded: MarkerEncoding, init: torch.Tensor,
               iters: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference from a start: ``forward(marker, image, init, iters, encoded)``'s last map
        ``(B, 2, Hm, Wm)`` and visibility logits ``(B, 1, Hm, Wm)``, without what only training
        reads (the global match, every earlier stage's upsampling): 1.3-1.5x as fast
        (``benchmarks/engine_speed.py``)."""
        if iters < 1:
            raise ValueError(f"refine needs at least one iteration, got {iters}")
        cfg = self.cfg
        B, _, Hm, Wm = init.shape
        Hi, Wi = image.shape[-2:]
        corr = CorrPyramid(encoded.features, self.fnet(image), cfg.corr_levels, cfg.corr_radius)
        ident8 = to_eighth(identity_map(B, Hm, Wm, (Hi, Wi), image.device))
        ref8 = to_eighth(init)
        coords8, h = ref8, encoded.hidden
        scale = torch.tensor([Wi / 8, Hi / 8], device=image.device).view(1, 2, 1, 1)
        for _ in range(iters):
            h, step = self.update.advance(h, encoded.context, corr.lookup(coords8), (coords8 - ident8) / scale)
            coords8 = coords8 + step
        mask, v = self.update.heads(h)
        up = convex_upsample(torch.cat([coords8 - ref8, v], 1), mask)
        return init + 8 * up[:, :2], up[:, 2:]
