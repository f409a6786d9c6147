"""Convolutional encoders to 1/8 resolution (RAFT's BasicEncoder, smaller)."""
from __future__ import annotations

import torch
from torch import nn


def _norm(kind: str, c: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(c)
    if kind == "group":
        return nn.GroupNorm(max(1, c // 8), c)
    return nn.Identity()


class ResidualBlock(nn.Module):
    def __init__(self, cin: int, cout: int, norm: str, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1)
        self.n1, self.n2 = _norm(norm, cout), _norm(norm, cout)
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride), _norm(norm, cout))
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.n1(self.conv1(x)))
        y = self.relu(self.n2(self.conv2(y)))
        return self.relu((x if self.skip is None else self.skip(x)) + y)


class Encoder(nn.Module):
    """``(B, 3, H, W)`` in [0, 1] -> ``(B, out_dim, H/8, W/8)``.

    Instance normalisation in the feature encoder removes each image's global contrast and
    brightness, a first step towards the lighting invariance the SED loss trains further.
    """

    def __init__(self, dims: tuple[int, int, int], out_dim: int, norm: str):
        super().__init__()
        d1, d2, d3 = dims
        self.stem = nn.Sequential(nn.Conv2d(3, d1, 7, 2, 3), _norm(norm, d1), nn.ReLU(inplace=True))
        self.layer1 = nn.Sequential(ResidualBlock(d1, d1, norm), ResidualBlock(d1, d1, norm))
        self.layer2 = nn.Sequential(ResidualBlock(d1, d2, norm, 2), ResidualBlock(d2, d2, norm))
        self.layer3 = nn.Sequential(ResidualBlock(d2, d3, norm, 2), ResidualBlock(d3, d3, norm))
        self.out = nn.Conv2d(d3, out_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - 0.5) / 0.25
        return self.out(self.layer3(self.layer2(self.layer1(self.stem(x)))))
