"""The marker placed by hand: its four corners in a frame, as a user clicks them.

Corners run top-left, top-right, bottom-right, bottom-left, in frame pixels (docs/formats.md):
the marker's *outer* corners, the edges of its corner pixels. From corners in a keyframe the
marker itself is taken (``marker_from_corners``); corners in other frames are fixes, which
re-anchor a track there (``timeline.py``).
"""
from __future__ import annotations

import csv
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nm_core.geometry import marker_corners, rectify

INLINE_FIX = re.compile(r"\s*\d+\s*:")   # "N:X1,Y1,..." (else the name of a file of fixes)
MAX_COORD = 1e6       # frame pixels: corners further out are a typing error
MIN_SIDE = 8          # marker pixels: the smallest side a marker taken from corners may have
MAX_SIDE = 4096       # ... and the largest


@dataclass(frozen=True)
class Anchor:
    """The marker's outer corners ``(4, 2)`` (top-left, top-right, bottom-right, bottom-left)
    in frame ``index``, placed by hand."""

    index: int
    corners: np.ndarray

    def homography(self, marker_hw: tuple[int, int]) -> np.ndarray:
        """The marker->frame homography ``(3, 3)`` of an ``(hm, wm)`` marker at these corners."""
        return placement(self.corners, marker_hw)


def corners_error(corners: np.ndarray) -> str | None:
    """Why ``corners`` ``(4, 2)`` are not a marker's outline, or None: they must be finite and
    make a convex quadrilateral, clockwise on the screen from top-left (x right, y down)."""
    if corners.shape != (4, 2) or not np.isfinite(corners).all():
        return "give 4 corners as x,y pairs of numbers"
    if np.abs(corners).max() > MAX_COORD:
        return f"a corner lies more than {MAX_COORD:g} pixels away"
    edges = np.roll(corners, -1, axis=0) - corners
    turns = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    if (np.abs(turns) < 1e-6).any() or np.linalg.norm(edges, axis=1).min() < 1.0:
        return "two corners coincide or three lie on a line"
    if not (turns > 0).all():
        if (turns < 0).all():
            return "they run anticlockwise (give top-left, top-right, bottom-right, bottom-left)"
        return "they do not make a convex quadrilateral (give top-left, top-right, bottom-right, bottom-left)"
    return None


def parse_corners(text: str) -> np.ndarray:
    """``"X1,Y1,X2,Y2,X3,Y3,X4,Y4"`` as corners ``(4, 2)`` float64; ValueError saying what is wrong."""
    try:
        values = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        values = []
    if len(values) != 8:
        raise ValueError(f"corners must be X1,Y1,X2,Y2,X3,Y3,X4,Y4 (top-left, top-right, bottom-right, "
                         f"bottom-left, in frame pixels), not {text!r}")
    corners = np.array(values, np.float64).reshape(4, 2)
    why = corners_error(corners)
    if why:
        raise ValueError(f"corners {text!r}: {why}")
    return corners


def parse_fix(text: str) -> Anchor:
    """``"N:X1,Y1,...,Y4"``: the corners in frame N."""
    frame, sep, corners = text.partition(":")
    if not sep or not frame.strip().isdigit():
        raise ValueError(f"a fix must be N:X1,Y1,X2,Y2,X3,Y3,X4,Y4 (a frame index, then its corners), not {text!r}")
    return Anchor(int(frame), parse_corners(corners))


def read_fixes(path: str | os.PathLike) -> list[Anchor]:
    """The fixes in a JSON or CSV file (docs/formats.md): JSON a list of ``{"frame": N,
    "corners": [[x, y] x 4]}`` (or ``{"fixes": [...]}``); CSV one row per fix, the frame
    index then the 8 coordinates, with an optional header. ValueError naming the file."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: cannot read the fixes ({getattr(e, 'strerror', None) or e})") from None
    rows: list[tuple[str, list]] = []
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not JSON ({e.msg}, line {e.lineno})") from None
        data = data.get("fixes") if isinstance(data, dict) else data
        if not isinstance(data, list):
            raise ValueError(f'{p}: give a list of {{"frame": N, "corners": [[x, y], ...]}}')
        for k, item in enumerate(data, 1):
            if not isinstance(item, dict) or "frame" not in item or "corners" not in item:
                raise ValueError(f'{p}: fix {k} must be {{"frame": N, "corners": [[x, y], ...]}}')
            rows.append((f"fix {k}", [item["frame"], *np.ravel(np.asarray(item["corners"], dtype=object))]))
    elif p.suffix.lower() == ".csv":
        for k, row in enumerate(csv.reader(text.splitlines()), 1):
            if not row or not "".join(row).strip() or (k == 1 and not row[0].strip().isdigit()):
                continue   # blank lines, the header
            rows.append((f"row {k}", row))
    else:
        raise ValueError(f"{p}: fixes are read from .json or .csv")
    fixes = []
    for where, values in rows:
        try:
            frame = values[0]
            if isinstance(frame, str):
                frame = int(frame.strip()) if frame.strip().isdigit() else None
            if type(frame) is not int or frame < 0:
                raise ValueError("its frame must be a whole number, 0 or more")
            if len(values) != 9:
                raise ValueError("give the frame index, then 8 coordinates")
            fixes.append(Anchor(frame, parse_corners(",".join(str(v) for v in values[1:]))))
        except ValueError as e:
            raise ValueError(f"{p}: {where}: {e}") from None
    if not fixes:
        raise ValueError(f"{p}: holds no fixes")
    return fixes


def fix_files(values: list[str]) -> list[str]:
    """The files among fixes given as text (``fixes_from``)."""
    return [v for v in values if not INLINE_FIX.match(v)]


def fixes_from(values: list[str]) -> list[Anchor]:
    """Fixes given as text, each ``"N:X1,Y1,...,Y4"`` or the name of a file of them
    (``read_fixes``)."""
    fixes = []
    for text in values:
        if INLINE_FIX.match(text):
            try:
                fixes.append(parse_fix(text))
            except ValueError as e:
                raise ValueError(f"--fix {text}: {e}") from None
        elif "," in text and not Path(text).exists():
            raise ValueError(f"--fix {text}: a fix is N:X1,Y1,...,Y4 (the frame, a colon, then the corners) or a "
                             "file of fixes")
        else:
            fixes += read_fixes(text)
    return fixes


def check_fixes(fixes: list[Anchor], frames: int, video: str | os.PathLike) -> list[Anchor]:
    """The fixes in frame order, each inside the video's ``frames`` and given once."""
    out = sorted(fixes, key=lambda a: a.index)
    for a in out:
        if not 0 <= a.index < frames:
            raise ValueError(f"{video}: the fix at frame {a.index} is outside its {frames} frames")
    for a, b in zip(out, out[1:]):
        if a.index == b.index:
            raise ValueError(f"{video}: frame {a.index} is fixed twice")
    return out


def placement(corners: np.ndarray, marker_hw: tuple[int, int]) -> np.ndarray:
    """The marker->frame homography ``(3, 3)`` that puts an ``(hm, wm)`` marker's outer corners
    on ``corners`` ``(4, 2)`` (solved in float64: OpenCV's solver works in float32, 0.01 px off
    on a 1280-pixel frame)."""
    src = marker_corners(np.eye(3), *marker_hw)
    A = np.zeros((8, 8))
    for k, ((x, y), (u, v)) in enumerate(zip(src, corners)):
        A[2 * k] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        A[2 * k + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
    return np.append(np.linalg.solve(A, corners.reshape(-1)), 1.0).reshape(3, 3)


def marker_size(corners: np.ndarray) -> tuple[int, int]:
    """``(w, h)`` of the picture taken from corners ``(4, 2)``: the mean lengths of the
    quadrilateral's top and bottom sides, and of its left and right sides."""
    side = lambda a, b: float(np.linalg.norm(corners[a] - corners[b]))
    w = round((side(0, 1) + side(3, 2)) / 2)
    h = round((side(0, 3) + side(1, 2)) / 2)
    return int(np.clip(w, MIN_SIDE, MAX_SIDE)), int(np.clip(h, MIN_SIDE, MAX_SIDE))


@dataclass(frozen=True)
class Rectified:
    """A marker taken from a frame: the picture ``(h, w, 3)`` uint8 and where it lies in the
    frame, its marker->frame ``homography`` ``(3, 3)``."""

    marker: np.ndarray
    homography: np.ndarray


def marker_from_corners(frame: np.ndarray, corners: np.ndarray,
                        size: tuple[int, int] | None = None) -> Rectified:
    """The frame ``(H, W, 3)`` inside ``corners`` ``(4, 2)``, rectified to a picture of ``size``
    ``(w, h)`` (None: ``marker_size``). The corners must lie within the frame: the picture is
    what the frame shows there."""
    why = corners_error(corners)
    if why:
        raise ValueError(f"corners: {why}")
    H, W = frame.shape[:2]
    out = (corners[:, 0] < -0.5) | (corners[:, 0] > W - 0.5) | (corners[:, 1] < -0.5) | (corners[:, 1] > H - 0.5)
    if out.any():
        k = int(np.argmax(out))
        raise ValueError(f"corner {k + 1} ({corners[k, 0]:g}, {corners[k, 1]:g}) is outside the {W}x{H} frame")
    side = lambda a, b: float(np.linalg.norm(corners[a] - corners[b]))
    if min(side(0, 1), side(1, 2), side(2, 3), side(3, 0)) < MIN_SIDE:
        raise ValueError(f"the quadrilateral is too small to take a marker from: each side must be at least "
                         f"{MIN_SIDE} pixels")
    w, h = size or marker_size(corners)
    if not (MIN_SIDE <= w <= MAX_SIDE and MIN_SIDE <= h <= MAX_SIDE):
        raise ValueError(f"a marker of {w}x{h} pixels: each side must be {MIN_SIDE} to {MAX_SIDE}")
    M = placement(corners, (h, w))
    return Rectified(rectify(frame, M, (h, w)), M)
