"""All-pairs correlation between marker and image features, as a pyramid with local lookup."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def coords_to_grid(coords: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Pixel-centre coordinates ``(..., 2)`` on an ``h x w`` grid -> grid_sample's [-1, 1]
    (align_corners=False)."""
    x = (coords[..., 0] + 0.5) / w * 2 - 1
    y = (coords[..., 1] + 0.5) / h * 2 - 1
    return torch.stack([x, y], -1)


class CorrPyramid:
    """Correlation of every marker feature with every image feature.

    fmap_m: ``(B, D, hm, wm)``; fmap_i: ``(B, D, hi, wi)``. Level ``k`` average-pools the
    image dimensions by ``2^k``.
    """

    def __init__(self, fmap_m: torch.Tensor, fmap_i: torch.Tensor, levels: int, radius: int):
        B, D, hm, wm = fmap_m.shape
        _, _, hi, wi = fmap_i.shape
        self.shape = (B, hm, wm)
        self.radius = radius
        corr = torch.einsum("bdn,bdm->bnm", fmap_m.flatten(2), fmap_i.flatten(2)) / D ** 0.5
        self.volume = corr.view(B, hm * wm, hi, wi)
        c = corr.view(B * hm * wm, 1, hi, wi)
        self.pyramid = [c]
        for _ in range(levels - 1):
            c = F.avg_pool2d(c, 2, 2)
            self.pyramid.append(c)
        r = radius
        d = torch.linspace(-r, r, 2 * r + 1, device=fmap_m.device)
        dy, dx = torch.meshgrid(d, d, indexing="ij")
        self.delta = torch.stack([dx, dy], -1).view(1, 2 * r + 1, 2 * r + 1, 2)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """coords ``(B, 2, hm, wm)`` in 1/8 image pixels -> ``(B, L*(2r+1)^2, hm, wm)``."""
        B, hm, wm = self.shape
        c = coords.permute(0, 2, 3, 1).reshape(B * hm * wm, 1, 1, 2)
        out = []
        for k, vol in enumerate(self.pyramid):
            h, w = vol.shape[-2:]
            ck = (c + 0.5) / 2 ** k - 0.5 + self.delta
            g = coords_to_grid(ck, h, w)
            s = F.grid_sample(vol, g, mode="bilinear", padding_mode="zeros", align_corners=False)
            out.append(s.view(B, hm, wm, -1))
        return torch.cat(out, -1).permute(0, 3, 1, 2).contiguous()

    def global_match(self, temperature: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Soft-argmax over the whole image for every marker feature.

        Returns coords ``(B, 2, hm, wm)`` in 1/8 image pixels, the peak probability
        ``(B, 1, hm, wm)`` (a first visibility cue) and the match logits
        ``(B, hm*wm, hi*wi)`` for the matching loss.
        """
        B, hm, wm = self.shape
        hi, wi = self.volume.shape[-2:]
        logits = self.volume.flatten(2) / temperature
        p = torch.softmax(logits, -1).view(B, hm * wm, hi, wi)
        ys = torch.arange(hi, device=p.device, dtype=p.dtype)
        xs = torch.arange(wi, device=p.device, dtype=p.dtype)
        x = (p.sum(2) * xs).sum(-1)
        y = (p.sum(3) * ys).sum(-1)
        peak = p.flatten(2).max(-1).values
        coords = torch.stack([x, y], 1).view(B, 2, hm, wm)
        return coords, peak.view(B, 1, hm, wm), logits
