"""A track report: one self-contained HTML page (no network: plots and pictures are inlined as
base64 PNG) to judge a track at a glance: where each corner goes and how fast, the confidence,
the frames where the marker was lost and found again, the matte's coverage and the worst
frames."""
from __future__ import annotations

import base64
import html
import io
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from nm_core.geometry import marker_corners
from nm_core.outputs import atomic_output

from .track import FrameTrack
from .tracker import FULLY_SHOWN

PLOT_DPI = 72                  # screen resolution: the page stays small and loads at once
PLOT_WIDTH = 9.0               # inches (648 px)
ROW_HEIGHT = 1.6               # inches per plot row
THUMB_WIDTH = 320              # px of a worst-frame picture on the page
THUMB_QUALITY = 85             # its JPEG quality
CORNERS = ("top-left", "top-right", "bottom-right", "bottom-left")
LOST_COLOUR = "#d62728"
FOUND_COLOUR = "#2ca02c"


def corner_array(track: Sequence[FrameTrack]) -> np.ndarray:
    """The corners of every frame, ``(frames, 4, 2)`` float64, NaN where the marker was lost."""
    out = np.full((len(track), 4, 2), np.nan)
    for i, t in enumerate(track):
        if t.visible and t.corners is not None:
            out[i] = t.corners
    return out


def lost_spans(visible: np.ndarray) -> list[tuple[int, int]]:
    """The runs of lost frames, ``[(first, last + 1), ...]``, of a bool ``(frames,)``."""
    lost = np.concatenate([[False], ~np.asarray(visible, bool), [False]])
    edges = np.flatnonzero(np.diff(lost.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def refound_frames(visible: np.ndarray) -> list[int]:
    """The frames where the marker is found again after one or more lost frames."""
    v = np.asarray(visible, bool)
    return (np.flatnonzero(v[1:] & ~v[:-1]) + 1).tolist()


def corner_gap(track: FrameTrack, marker_hw: tuple[int, int]) -> float:
    """The largest distance (px) from a frame's corners to its homography's, 0 where it has
    none: large where the corners were measured on an outline that the homography (and the
    dense map, and so an STMap) does not follow, a bend or an edge the outline latched onto."""
    if not track.visible or track.corners is None or track.homography is None:
        return 0.0
    own = marker_corners(np.asarray(track.homography, np.float64), *marker_hw)
    return float(np.linalg.norm(np.asarray(track.corners, np.float64) - own, axis=-1).max())


def corner_speed(corners: np.ndarray) -> np.ndarray:
    """Each corner's speed ``(frames, 4)`` in px per frame, from the frame before (NaN where
    either frame lost the marker, and for the first)."""
    out = np.full(corners.shape[:2], np.nan)
    out[1:] = np.linalg.norm(np.diff(corners, axis=0), axis=-1)
    return out


def _share(visible: np.ndarray, window: int) -> np.ndarray:
    """The visible share over a centred window of ``window`` frames (fewer at the ends)."""
    n = len(visible)
    total = np.concatenate([[0], np.cumsum(visible)])
    start = np.arange(n) - window // 2
    lo, hi = np.clip(start, 0, n), np.clip(start + window, 0, n)
    return (total[hi] - total[lo]) / (hi - lo)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=PLOT_DPI)
    return buf.getvalue()


def _uri(data: bytes, kind: str = "png") -> str:
    return f"data:image/{kind};base64," + base64.b64encode(data).decode("ascii")


def plot_track(track: Sequence[FrameTrack], fps: float, coverage: Sequence[float] | None = None) -> bytes:
    """The plots of one marker's track as one PNG: each corner's x and y and its speed over the
    frames, the confidence and the visible share (over about a second), the matte's
    ``coverage`` (per frame, in [0, 1]) if given; lost frames shaded, re-found ones lined."""
    from matplotlib.figure import Figure      # not pyplot: no backend or global state

    visible = np.array([t.visible for t in track], bool)
    frames = np.array([t.index for t in track])
    corners = corner_array(track)
    conf = np.array([t.confidence if t.visible else np.nan for t in track], float)
    rows = 4 + (coverage is not None)
    fig = Figure(figsize=(PLOT_WIDTH, ROW_HEIGHT * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    for c, name in enumerate(CORNERS):
        axes[0].plot(frames, corners[:, c, 0], lw=1, label=name)
        axes[1].plot(frames, corners[:, c, 1], lw=1)
        axes[2].plot(frames, corner_speed(corners)[:, c], lw=1)
    axes[0].legend(loc="upper right", fontsize=7, ncol=4)
    axes[1].invert_yaxis()                    # y grows down, as in the picture
    axes[3].plot(frames, conf, lw=1, color="black", label="confidence")
    axes[3].plot(frames, _share(visible, max(1, round(fps))), lw=1, color=FOUND_COLOUR, label="visible share")
    axes[3].set_ylim(-0.05, 1.05)
    axes[3].legend(loc="lower right", fontsize=7, ncol=2)
    labels = ["x (px)", "y (px)", "speed (px/frame)", "confidence"]
    if coverage is not None:
        axes[4].plot(frames, np.asarray(coverage, float), lw=1, color="purple")
        axes[4].set_ylim(-0.05, 1.05)
        labels.append("matte coverage")
    for ax, label in zip(axes, labels):
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
        for a, b in lost_spans(visible):
            ax.axvspan(frames[a] - 0.5, frames[b - 1] + 0.5, color=LOST_COLOUR, alpha=0.15, lw=0)
        for f in refound_frames(visible):
            ax.axvline(frames[f], color=FOUND_COLOUR, lw=0.8, ls="--")
    axes[-1].set_xlabel(f"frame ({fps:g} per second; shaded: lost, dashed: found again)", fontsize=8)
    return _png(fig)


def _thumbnail(img: np.ndarray) -> bytes:
    h, w = img.shape[:2]
    if w > THUMB_WIDTH:
        img = cv2.resize(img, (THUMB_WIDTH, max(1, round(h * THUMB_WIDTH / w))), interpolation=cv2.INTER_AREA)
    # JPEG: a photo's thumbnail is a tenth of its PNG, and the page stays quick to load
    _, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR),
                          [cv2.IMWRITE_JPEG_QUALITY, THUMB_QUALITY])
    return buf.tobytes()


STYLE = """body{font-family:sans-serif;margin:16px;color:#222;background:#fff}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}h2{font-size:16px;margin-top:24px}
figure{display:inline-block;margin:4px}figcaption{font-size:12px;text-align:center}"""


def render_report(tracks: Sequence[Sequence[FrameTrack]], fps: float, frame_size: tuple[int, int],
                  marker_sizes: Sequence[tuple[int, int]], names: Sequence[str],
                  coverage: Sequence[Sequence[float]] | None = None,
                  thumbnails: Sequence[tuple[int, np.ndarray]] | None = None,
                  title: str = "Track report") -> str:
    """The report's HTML (see ``write_report``)."""
    e = html.escape
    w, h = frame_size
    rows, plots = [], []
    for k, (tr, size, name) in enumerate(zip(tracks, marker_sizes, names)):
        visible = np.array([t.visible for t in tr], bool)
        conf = [t.confidence for t in tr if t.visible]
        speed = corner_speed(corner_array(tr))
        fastest = f"{np.nanmax(speed):.1f}" if np.isfinite(speed).any() else "-"
        gap = max((corner_gap(t, size[::-1]) for t in tr), default=0.0)
        rows.append(f"<tr><td>{e(name)}</td><td>{size[0]} x {size[1]}</td><td>{len(tr)}</td>"
                    f"<td>{visible.sum()} ({100 * visible.mean() if len(tr) else 0:.1f}%)</td>"
                    f"<td>{len(lost_spans(visible))}</td><td>{len(refound_frames(visible))}</td>"
                    f"<td>{sum(c < FULLY_SHOWN for c in conf)}</td>"
                    f"<td>{np.mean(conf) if conf else 0:.3f}</td><td>{fastest}</td><td>{gap:.1f}</td></tr>")
        png = plot_track(tr, fps, None if coverage is None else coverage[k])
        plots.append(f"<h2>{e(name)}</h2><img alt=\"plots of {e(name)}\" src=\"{_uri(png)}\">")
    thumbs = "".join(f"<figure><img alt=\"frame {i}\" src=\"{_uri(_thumbnail(img), 'jpeg')}\">"
                     f"<figcaption>frame {i}</figcaption></figure>" for i, img in thumbnails or ())
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{e(title)}</title>"
            f"<style>{STYLE}</style></head><body>\n<h1>{e(title)}</h1>\n"
            f"<p>{w} x {h} px at {fps:g} frames per second.</p>\n"
            "<table><tr><th>marker</th><th>size</th><th>frames</th><th>found</th><th>lost spans</th>"
            "<th>found again</th><th title=\"seen, but with a mean confidence under "
            f"{FULLY_SHOWN:g}: an insert there is faded; check these frames\">doubtful</th><th>mean confidence</th><th>fastest corner (px/frame)</th>"
            "<th title=\"the corners against the homography's: large where the marker bends, as the corners "
            "follow its map (and an STMap of the drawn frames does too)\">"
            "corners off the homography (px, most)</th></tr>\n"
            + "\n".join(rows) + "</table>\n" + "\n".join(plots)
            + (f"\n<h2>Worst frames</h2>\n{thumbs}" if thumbs else "") + "\n</body></html>\n")


def write_report(path: str | os.PathLike, tracks: Sequence[Sequence[FrameTrack]], fps: float,
                 frame_size: tuple[int, int], marker_sizes: Sequence[tuple[int, int]], names: Sequence[str],
                 coverage: Sequence[Sequence[float]] | None = None,
                 thumbnails: Sequence[tuple[int, np.ndarray]] | None = None, title: str = "Track report",
                 overwrite: bool = False, inputs: tuple = ()) -> Path:
    """Write the report of a track (one list of FrameTrack per marker) as one HTML page:
    a table per marker (frames found, lost spans, mean confidence, fastest corner, how far the
    corners get from the homography's, ``corner_gap``) and its
    plots (``plot_track``), then ``thumbnails``, ``(frame index, RGB uint8 (H, W, 3))`` of the
    worst frames. ``coverage``: per marker, the matte's coverage of each frame in [0, 1].
    ``frame_size`` and ``marker_sizes`` (w, h). Written as an ``atomic_output``."""
    page = render_report(tracks, fps, frame_size, marker_sizes, names, coverage, thumbnails, title)
    with atomic_output(path, inputs=inputs, overwrite=overwrite) as t:
        t.write_text(page, encoding="utf-8")
    return Path(path)
