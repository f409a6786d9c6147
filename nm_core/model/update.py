"""The recurrent update: motion encoder, ConvGRU, and heads for the map step, the
upsampling mask and visibility."""
from __future__ import annotations

import torch
from torch import nn


class MotionEncoder(nn.Module):
    def __init__(self, corr_dim: int, out_dim: int):
        super().__init__()
        self.corr = nn.Sequential(nn.Conv2d(corr_dim, 96, 1), nn.ReLU(inplace=True),
                                  nn.Conv2d(96, 64, 3, padding=1), nn.ReLU(inplace=True))
        self.flow = nn.Sequential(nn.Conv2d(2, 32, 7, padding=3), nn.ReLU(inplace=True),
                                  nn.Conv2d(32, 16, 3, padding=1), nn.ReLU(inplace=True))
        self.out = nn.Sequential(nn.Conv2d(80, out_dim - 2, 3, padding=1), nn.ReLU(inplace=True))

    def forward(self, corr: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        x = self.out(torch.cat([self.corr(corr), self.flow(flow)], 1))
        return torch.cat([x, flow], 1)


class ConvGRU(nn.Module):
    def __init__(self, hidden: int, inp: int):
        super().__init__()
        self.zr = nn.Conv2d(hidden + inp, 2 * hidden, 3, padding=1)
        self.q = nn.Conv2d(hidden + inp, hidden, 3, padding=1)

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        z, r = torch.sigmoid(self.zr(torch.cat([h, x], 1))).chunk(2, 1)
        q = torch.tanh(self.q(torch.cat([r * h, x], 1)))
        return (1 - z) * h + z * q


class UpdateBlock(nn.Module):
    """One refinement step: ``(h, context, corr, flow) -> (h, step, mask, visibility logit)``."""

    def __init__(self, corr_dim: int, hidden: int, context: int):
        super().__init__()
        self.motion = MotionEncoder(corr_dim, 64)
        self.gru = ConvGRU(hidden, 64 + context)
        self.step = nn.Sequential(nn.Conv2d(hidden, 96, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(96, 2, 3, padding=1))
        self.mask = nn.Sequential(nn.Conv2d(hidden, 128, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(128, 64 * 9, 1))
        self.vis = nn.Sequential(nn.Conv2d(hidden, 32, 3, padding=1), nn.ReLU(inplace=True),
                                 nn.Conv2d(32, 1, 1))

    def advance(self, h, context, corr, flow):
        """The GRU step and the map step: ``(h, step)``."""
        h = self.gru(h, torch.cat([self.motion(corr, flow), context], 1))
        return h, self.step(h)

    def heads(self, h):
        """The upsampling mask and the visibility logit of a hidden state: ``(mask, vis)``."""
        # RAFT scales the mask logits down to balance their gradients.
        return 0.25 * self.mask(h), self.vis(h)

    def forward(self, h, context, corr, flow):
        h, step = self.advance(h, context, corr, flow)
        return (h, step, *self.heads(h))
