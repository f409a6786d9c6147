"""Checkpoints that carry their model config and load strictly."""
from __future__ import annotations

import os
from dataclasses import asdict, fields
from pathlib import Path

import torch

from .config import ModelConfig
from .network import MarkerNet


class CheckpointError(ValueError):
    """A weights file that cannot become a MarkerNet; the message names the file."""


def config_to_dict(cfg: ModelConfig) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}


def config_from_dict(d: dict) -> ModelConfig:
    known = {f.name for f in fields(ModelConfig)}
    unknown = set(d) - known
    if unknown:
        raise CheckpointError(f"unknown model config keys {sorted(unknown)}")
    return ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def save_model(path: str | os.PathLike, model: MarkerNet, **extra) -> None:
    """Write ``{"model_config", "model", **extra}`` atomically."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.part")
    torch.save({"model_config": config_to_dict(model.cfg), "model": model.state_dict(), **extra}, tmp)
    os.replace(tmp, p)


def load_model(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[MarkerNet, dict]:
    """Rebuild the network a checkpoint describes and load its weights with ``strict=True``.

    Returns ``(model in eval mode, the whole checkpoint dict)``.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such weights file")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types for a damaged file
        raise CheckpointError(f"{p}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or "model_config" not in ckpt or "model" not in ckpt:
        raise CheckpointError(f"{p}: not a MarkerNet checkpoint (no model_config / model)")
    try:
        model = MarkerNet(config_from_dict(ckpt["model_config"]))
        model.load_state_dict(ckpt["model"], strict=True)
    except (RuntimeError, TypeError, ValueError) as e:
        first = str(e).strip().splitlines()[0]
        raise CheckpointError(f"{p}: weights do not fit the network they describe ({first})") from None
    return model.eval(), ckpt
