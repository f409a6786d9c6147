"""The learned matcher: MarkerNet behind the Matcher API.

MarkerNet refines a start. The image is rectified by the start homography onto the
marker's working grid, so that what is left for the network is a small, local residual
(bending, a start a few pixels off) between two images at the same scale; the network's
residual is then composed with the start at full resolution. The start is a classical
homography (``neural``; in a video found in a window around the last frame's map), the last
frame's map itself where there is no classical answer, or the network's own global match,
fitted by RANSAC (``neural-only``). Each further pass rectifies along the dense
map of the previous one, on a finer grid: the network's error is about the same number of
working pixels at any grid size, so once the first pass has brought the residual within its
reach, a pass at twice the size halves it in image pixels.

The answer is the candidate that best explains the image: the start, each pass's dense map,
and the homography fitted to the last one (which averages the network's per-pixel noise
away on flat markers) are scored by how well the image, pulled back along each, matches
the marker's fine detail (high-pass, so that lighting does not count). The simpler candidate
wins unless a richer one aligns clearly better (``NeuralMatcher.select``): an exact classical
start therefore stays exact; a bend or a start that is off is fixed.
"""
from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .correspondence import VISIBLE, Correspondence, Matcher
from .geometry import (OFF_IMAGE, apply_homography, fit_homography, homography_map, inside,
                       is_plausible_homography, pixel_grid, rectify, resize_map, sample,
                       sample_replicate, scale_matrix)
from .metrics import detail_error
from .model.network import MarkerEncoding

DEFAULT_WEIGHTS = "markernet_small.pt"


@dataclass(frozen=True)
class RefinePass:
    """One refinement pass: the working grid at ``scale`` times the model's ``work_size``,
    ``iters`` GRU iterations (None: the model's own)."""

    scale: float = 1.0
    iters: int | None = None


# The first pass takes the start's residual (up to tens of pixels), the second, from its
# dense map, refines at twice the size, where 4 iterations do as well as 8.
DEFAULT_PASSES = (RefinePass(1.0), RefinePass(2.0, 4))


@dataclass(frozen=True)
class NeuralConfig:
    """How ``NeuralMatcher`` refines and chooses.

    passes: the refinement passes (each rectifies along the previous answer).
    warm_passes: the passes when a video's last frame is known: the classical start is then
    found in a window around it and is close, so half the iterations do (on FlyingMarkers
    bends as well as the cold passes; the fine pass is what bends need, ``benchmarks/pass_sizes.py``).
    judge_passes: the passes, each along another method's map, whose visibility outputs
    together say what is hidden (``visibility``).
    fit_margin, dense_margin: how much better (a share of the alignment error) the
    homography fitted to the network's map, and a dense map, must align than the simpler
    candidate to be chosen (``NeuralMatcher.select``; set on a FlyingMarkers validation set
    of 60 pairs and the Oxford sets, ``benchmarks/candidates.py``).
    """

    passes: tuple[RefinePass, ...] = DEFAULT_PASSES
    warm_passes: tuple[RefinePass, ...] = (RefinePass(1.0, 4), RefinePass(2.0, 2))
    fit_margin: float = 0.02
    dense_margin: float = 0.08
    judge_passes: tuple[RefinePass, ...] = (RefinePass(1.0, 4), RefinePass(2.0, 2))


ENCODINGS_KEPT = 8     # markers times pass sizes: a few markers tracked at once
MAX_PASS_SIDE = 1024   # the all-pairs correlation grows with the fourth power of the side


def pass_size(work_size: tuple[int, int], scale: float) -> tuple[int, int]:
    """``work_size`` ``(h, w)`` scaled (to at most ``MAX_PASS_SIDE`` on the long side),
    rounded to multiples of 8."""
    scale = min(scale, max(1.0, MAX_PASS_SIDE / max(work_size)))
    return tuple(max(8, 8 * round(v * scale / 8)) for v in work_size)


def default_weights() -> Path:
    """The weights shipped inside the package."""
    return Path(str(resources.files("nm_core") / "weights" / DEFAULT_WEIGHTS))


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize ``(H, W, C)`` to ``size = (h, w)``, area-averaged when it shrinks."""
    h, w = size
    interp = cv2.INTER_AREA if img.shape[0] > h else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def to_tensor(img: np.ndarray, device) -> torch.Tensor:
    """uint8 RGB ``(h, w, 3)`` -> ``(1, 3, h, w)`` float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img)).to(device).permute(2, 0, 1)[None].float() / 255.0


def refinement_inputs(marker: np.ndarray, image: np.ndarray, H0: np.ndarray,
                      size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What MarkerNet refines: the marker and the image rectified by the start ``H0``
    (marker pixels -> image pixels), both on the working grid ``size = (h, w)``.

    Returns ``(marker (h, w, 3), rectified image (h, w, 3), M (3, 3))`` where ``M`` maps
    working-grid pixels to image pixels. Shared by training and ``NeuralMatcher``.
    """
    h, w = size
    hm, wm = marker.shape[:2]
    M = H0 @ np.linalg.inv(scale_matrix(w / wm, h / hm))
    return resize_image(marker, size), rectify(image, M, size), M


def rectify_along(image: np.ndarray, m: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Like ``rectify`` but along a dense map ``(hm, wm, 2)``: the image sampled where the
    map puts each working-grid pixel. Returns ``(h, w, 3)``."""
    h, w = size
    mw = resize_map(m, h, w)
    J = np.stack([np.gradient(mw[..., 0], axis=1), np.gradient(mw[..., 1], axis=0)])
    shrink = float(np.nanmedian(np.sqrt(np.abs(J[0] * J[1]))))
    if np.isfinite(shrink) and shrink > 1.0:
        image = cv2.GaussianBlur(image, (0, 0), 0.5 * np.sqrt(shrink ** 2 - 1))
    return sample(image, mw)


class NeuralMatcher:
    """MarkerNet, started from another matcher's homography or from its own global match.

    weights: a checkpoint path (default: the shipped weights). start: the matcher whose
    homography the network refines where it finds the marker (``neural`` uses SIFT+H), or
    None for the network alone. config: the passes and the choice between candidates.
    """

    accepts_init = True    # a starting map (the last frame's) is refined like a classical start

    def __init__(self, weights: str | os.PathLike | None = None, start: Matcher | None = None,
                 device: str | torch.device = "cpu", name: str = "neural",
                 config: NeuralConfig = NeuralConfig()):
        from .model.checkpoint import CheckpointError, load_model   # torch models load on demand

        self.device = torch.device(device)
        if weights is None and not default_weights().is_file():
            raise CheckpointError("this install ships no MarkerNet weights yet: train a model with "
                                  "`nm_core train` and pass its best.pt as weights")
        self.model, _ = load_model(weights or default_weights(), map_location=self.device)
        self.model.to(self.device).eval()
        if not config.passes or not config.warm_passes:
            raise ValueError("NeuralMatcher needs at least one refinement pass, cold and warm")
        self.config, self.name, self.start = config, name, start
        self._encodings: OrderedDict[bytes, MarkerEncoding] = OrderedDict()

    def encoding(self, marker: np.ndarray) -> MarkerEncoding:
        """The network's encoding of a marker on a working grid ``(h, w, 3)``, kept for the
        next frames: a video matches one marker to every frame, and the marker's half of the
        network is about a third of a pass (``docs/benchmarks.md``, MarkerNet in video)."""
        key = repr(marker.shape).encode() + hashlib.blake2b(marker.tobytes(), digest_size=16).digest()
        if key in self._encodings:
            self._encodings.move_to_end(key)
        else:
            self._encodings[key] = self.model.encode_marker(to_tensor(marker, self.device))
            if len(self._encodings) > ENCODINGS_KEPT:
                self._encodings.popitem(last=False)
        return self._encodings[key]

    @torch.no_grad()
    def global_homography(self, marker: np.ndarray, image: np.ndarray) -> np.ndarray | None:
        """The network's own start: its global match of every 1/8 marker cell, fitted by
        RANSAC. Returns a marker->image homography ``(3, 3)`` or None."""
        h, w = self.model.cfg.work_size
        out = self.model(to_tensor(resize_image(marker, (h, w)), self.device),
                         to_tensor(resize_image(image, (h, w)), self.device), iters=0)
        cells = F.avg_pool2d(out.maps[0], 8)[0].permute(1, 2, 0).reshape(-1, 2).cpu().numpy()
        conf = torch.sigmoid(F.avg_pool2d(out.visibility[0], 8))[0, 0].reshape(-1).cpu().numpy()
        src = pixel_grid(h // 8, w // 8).reshape(-1, 2) * 8 + 3.5
        ok = conf >= 0.5 * conf.max()
        if ok.sum() < 8:
            return None
        Hw, inl = cv2.findHomography(src[ok], cells[ok].astype(np.float64), cv2.USAC_MAGSAC, 6.0,
                                     maxIters=5000, confidence=0.999)
        if Hw is None or inl is None or inl.sum() < 8 or not np.isfinite(Hw).all():
            return None
        H, W = image.shape[:2]
        hm, wm = marker.shape[:2]
        Hf = np.linalg.inv(scale_matrix(w / W, h / H)) @ Hw @ scale_matrix(w / wm, h / hm)
        # a fit to a few stray cells can fold the marker or send it past the horizon
        return Hf / Hf[2, 2] if is_plausible_homography(Hf, hm, wm) else None

    @torch.no_grad()
    def refine(self, marker: np.ndarray, image: np.ndarray, H0: np.ndarray,
               prev: np.ndarray | None = None, step: RefinePass = RefinePass()
               ) -> tuple[np.ndarray, np.ndarray]:
        """One pass from the start ``H0`` (or along the dense map ``prev``, ``(hm, wm, 2)``).
        Returns ``(map (hm, wm, 2), visibility (hm, wm))``."""
        size = pass_size(self.model.cfg.work_size, step.scale)
        h, w = size
        hm, wm = marker.shape[:2]
        if prev is None:
            mk, rect, _ = refinement_inputs(marker, image, H0, size)
        else:
            mk, rect = resize_image(marker, size), rectify_along(image, prev, size)
        ident = torch.from_numpy(pixel_grid(h, w, np.float32)).permute(2, 0, 1)[None].to(self.device)
        fine, logits = self.model.refine(to_tensor(rect, self.device), self.encoding(mk), ident,
                                         step.iters or self.model.cfg.iters)
        delta = (fine - ident)[0].permute(1, 2, 0).cpu().numpy()
        vis = torch.sigmoid(logits[0, 0]).cpu().numpy()
        # The residual, upsampled to marker pixels, displaces where the start is read.
        d = resize_map(delta, hm, wm) * np.float32([wm / w, hm / h])
        p = pixel_grid(hm, wm, np.float32) + d
        m = sample_replicate(prev, p) if prev is not None else apply_homography(H0, p)
        conf = cv2.resize(vis, (wm, hm), interpolation=cv2.INTER_LINEAR)
        return m.astype(np.float32), conf

    def visibility(self, marker: np.ndarray, image: np.ndarray, m: np.ndarray) -> np.ndarray:
        """How visible ``(Hm, Wm)`` in [0, 1] each marker pixel is in ``image`` where the
        map ``m`` ``(Hm, Wm, 2)`` puts it (NaN: off the image): the least of the visibility
        head's outputs after each of ``config.judge_passes`` along it. A second opinion for the
        occlusion matte (``markeredit.occlusion.Judge``), whatever matcher made the map.

        Hidden for either pass: each alone misses some occluders entirely (a solid disk over
        a FlyingMarkers marker: 0 of it hidden after the coarse pass on two pairs in five, 6-21%
        after the fine pass on two others; at least half of it for both together on all five),
        and a hidden pixel too many only keeps a blob the matte found."""
        m = np.where(np.isfinite(m), m, OFF_IMAGE).astype(np.float32)
        return np.minimum.reduce([self.refine(marker, image, None, m, step)[1] for step in self.config.judge_passes])

    def select(self, marker: np.ndarray, image: np.ndarray, mask: np.ndarray,
               starts: list[np.ndarray], fitted: list[np.ndarray], dense: list[np.ndarray]
               ) -> np.ndarray:
        """The candidate map ``(hm, wm, 2)`` that best aligns the image with the marker over
        ``mask``, with a preference for the simpler: the best start is kept unless the
        homography fitted to the network's map aligns ``config.fit_margin`` better, and that
        one unless a dense map aligns ``config.dense_margin`` better. A dense map has thousands of
        parameters to fit blur and noise with: on Oxford's boat the fine pass's map aligns 2-5%
        better than the exact homography while half its pixels are over 1 px off it
        (``benchmarks/candidates.py``)."""
        scored = lambda group: min(((detail_error(marker, image, c, mask), i, c)
                                    for i, c in enumerate(group)), key=lambda t: t[:2])
        best_err, _, best = scored(starts)
        for group, margin in ((fitted, self.config.fit_margin), (dense, self.config.dense_margin)):
            if group:
                e, _, c = scored(group)
                if e < (1 - margin) * best_err:
                    best_err, best = e, c
        return best

    def match(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray | None = None) -> Correspondence:
        """As every matcher; ``init`` is an optional ``(Hm, Wm, 2)`` starting map (a video's
        last frame). The classical start, when configured, is tried first (in a window around
        ``init`` when given), then the network's global match. With ``init``, the cheaper
        ``config.warm_passes`` refine: from the classical start where it finds the marker,
        else along ``init`` itself.

        Why not always along ``init``, as RAFT warm-starts: chained from frame to frame, the
        network's small errors where the marker has little texture add up instead of being
        measured again (on the video benchmark's bend the median error grew from 0.35 px to
        1.6 px in 30 frames, the corners' to 25 px), while a fresh classical start each frame
        bounds them (``docs/benchmarks.md``, MarkerNet in video)."""
        hm, wm = marker.shape[:2]
        H, W = image.shape[:2]
        H0, m = None, None
        if self.start is not None:
            warm = init is not None and self.start.accepts_init
            H0 = (self.start.match(marker, image, init=init) if warm else self.start.match(marker, image)).homography
        if H0 is None and init is not None and np.isfinite(init).all():
            H0, m = fit_homography(init), init.astype(np.float32)
        if H0 is None:
            H0 = self.global_homography(marker, image)
        if H0 is None:
            return Correspondence.failed(hm, wm)
        starts, dense = [homography_map(H0, hm, wm)], []
        for step in self.config.passes if init is None else self.config.warm_passes:
            m, conf = self.refine(marker, image, H0, m, step)
            dense.append(m)
        Hf = fit_homography(m, conf)
        fitted = [homography_map(Hf, hm, wm)] if Hf is not None else []
        # Scored on the pixels every candidate puts inside the image and the network sees.
        mask = conf >= VISIBLE
        for c in starts + dense + fitted:
            mask &= inside(c, H, W)
        mask = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        if mask.sum() >= 64:
            m = self.select(marker, image, mask, starts, fitted, dense)
        conf = (conf * inside(m, H, W)).astype(np.float32)
        return Correspondence(m.astype(np.float32), conf, fit_homography(m, conf))
