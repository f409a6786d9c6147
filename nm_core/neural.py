"""The learned matcher: MarkerNet behind the Matcher API."""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch

from .correspondence import Correspondence
from .geometry import fit_homography, homography_map, inside, resize_map, scale_matrix

DEFAULT_WEIGHTS = "markernet_small.pt"


def default_weights() -> Path:
    """The weights shipped inside the package."""
    return Path(str(resources.files("nm_core") / "weights" / DEFAULT_WEIGHTS))


def to_tensor(img: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """uint8 RGB ``(H, W, 3)`` -> ``(1, 3, h, w)`` float in [0, 1] at ``size = (h, w)``."""
    h, w = size
    interp = cv2.INTER_AREA if img.shape[0] > h else cv2.INTER_LINEAR
    r = cv2.resize(img, (w, h), interpolation=interp)
    return torch.from_numpy(r).to(device).permute(2, 0, 1)[None].float() / 255.0


class NeuralMatcher:
    """MarkerNet, optionally warm-started from a classical homography.

    weights: a checkpoint path (default: the shipped weights). start: ``"sift-h"`` to
    begin from SIFT+H where it finds the marker, or None for the network alone.
    """

    def __init__(self, weights: str | os.PathLike | None = None, start: str | None = "sift-h",
                 device: str | torch.device = "cpu", iters: int | None = None,
                 name: str = "neural"):
        from .model.checkpoint import load_model

        from .model.checkpoint import CheckpointError

        self.device = torch.device(device)
        if weights is None and not default_weights().is_file():
            raise CheckpointError("this install ships no MarkerNet weights yet: train a model with "
                                  "`nm_core train` and pass its best.pt as weights")
        self.model, _ = load_model(weights or default_weights(), map_location=self.device)
        self.model.to(self.device)
        self.iters = iters or self.model.cfg.iters
        self.name = name
        self.start = None
        if start is not None:
            from .matchers import load_matcher

            self.start = load_matcher(start)

    @torch.no_grad()
    def match(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray | None = None) -> Correspondence:
        """As every matcher; ``init`` is an optional ``(Hm, Wm, 2)`` starting map (warm start).
        Without one, the classical start is tried first when configured."""
        hm, wm = marker.shape[:2]
        H, W = image.shape[:2]
        h, w = self.model.cfg.work_size
        Si = scale_matrix(w / W, h / H)           # image -> working image
        if init is None and self.start is not None:
            Hc = self.start.match(marker, image).homography
            if Hc is not None:
                init = homography_map(Hc, hm, wm)
        init_t = None
        if init is not None:
            init_w = resize_map(init, h, w)
            init_w = init_w * np.float32([w / W, h / H]) + np.float32([0.5 * w / W - 0.5, 0.5 * h / H - 0.5])
            init_t = torch.from_numpy(np.ascontiguousarray(init_w)).to(self.device).permute(2, 0, 1)[None]
        out = self.model(to_tensor(marker, (h, w), self.device), to_tensor(image, (h, w), self.device),
                         init_t, self.iters)
        pred = out.maps[-1][0].permute(1, 2, 0).cpu().numpy()
        vis = torch.sigmoid(out.visibility[-1][0, 0]).cpu().numpy()
        inv = np.linalg.inv(Si)
        if init is not None:
            # Upsample only the network's change, so an exact start stays exact at full size.
            init_wt = init_t[0].permute(1, 2, 0).cpu().numpy()
            delta = (pred - init_wt) * np.float32([W / w, H / h])
            m = init.astype(np.float32) + resize_map(delta, hm, wm)
        else:
            full = pred * np.float32([inv[0, 0], inv[1, 1]]) + np.float32([inv[0, 2], inv[1, 2]])
            m = resize_map(full, hm, wm)
        conf = cv2.resize(vis, (wm, hm), interpolation=cv2.INTER_LINEAR)
        conf = (conf * inside(m, H, W)).astype(np.float32)
        return Correspondence(m.astype(np.float32), conf, fit_homography(m, conf))
