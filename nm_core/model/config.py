"""Network configuration as a frozen dataclass with named presets."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of MarkerNet. ``work_size`` is the ``(height, width)`` both inputs are resized to;
    both must be multiples of 8."""

    work_size: tuple[int, int] = (192, 256)
    encoder_dims: tuple[int, int, int] = (32, 48, 64)   # at 1/2, 1/4, 1/8 resolution
    feature_dim: int = 96
    hidden_dim: int = 64
    context_dim: int = 64
    corr_levels: int = 4
    corr_radius: int = 3
    iters: int = 8
    match_temperature: float = 0.1   # softmax temperature of the global match


MODEL_PRESETS = {
    # Trains and runs on a 2-core CPU; the shipped default.
    "small": ModelConfig(),
    # The paper's CNN variant at RAFT's sizes (its Twins-SVT encoder needs ImageNet-pretrained
    # weights, which the project does not ship).
    "paper": ModelConfig(work_size=(480, 640), encoder_dims=(64, 96, 128), feature_dim=256,
                         hidden_dim=128, context_dim=128, corr_levels=4, corr_radius=4, iters=12),
}
