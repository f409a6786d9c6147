"""Hand-off to compositing apps: corner pins for After Effects and Nuke, STMaps and mattes as
numbered image sequences, streamed one frame at a time and landing together with the command's
other outputs (``nm_core.outputs.output_group``), or not at all.

Conventions (docs/formats.md, "Exports"): our pixels have integer centres, x right, y down.
After Effects puts 0, 0 at the top-left corner of the top-left pixel (a layer's Corner Pin
spans 0..W), so AE = ours + 0.5. Nuke puts 0, 0 at the bottom-left corner of the bottom-left
pixel with y up, so Nuke x = x + 0.5 and Nuke y = H - (y + 0.5).
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np

from nm_core.geometry import OFF_IMAGE, homography_map, marker_corners
from nm_core.images import save_image
from nm_core.outputs import (OutputError, OutputGroup, atomic_output, check_output, check_outputs,
                             check_writable, current_umask, output_group, remove_stale_parts)

from .camera import CameraConfig, CameraTrack, Sighting, solve_camera
from .camera_export import camera_files
from .track import FrameTrack

log = logging.getLogger(__name__)

FORMATS = ("ae", "nuke", "stmap", "matte", "camera")
DIGITS = 4                    # frame numbers of a sequence: track_stmap.0001.exr
PNG16 = 65535                 # full scale of a 16-bit PNG
DECIMALS = 4                  # of the corner positions written as text (0.0001 px)

# After Effects' Corner Pin, as its keyframe data names the four points, and the index of each
# in our corner order (top-left, top-right, bottom-right, bottom-left). Its parameters count
# from 2 in the section names; the script addresses them by match name.
AE_HEADER = "Adobe After Effects 8.0 Keyframe Data"
AE_END = "End of Keyframe Data"
AE_PINS = (("Upper Left #2", "ADBE Corner Pin-0001", 0), ("Upper Right #3", "ADBE Corner Pin-0002", 1),
           ("Lower Left #4", "ADBE Corner Pin-0003", 3), ("Lower Right #5", "ADBE Corner Pin-0004", 2))
AE_SECTION = "Effects\tCorner Pin #1\t"
AE_COLUMNS = "\tFrame\tX pixels\tY pixels\t"

# Nuke's CornerPin2D: to1..to4 (and from1..from4) are the corners 0,0  w,0  w,h  0,h of its
# input (its "Set to input" button), in Nuke's y-up frame bottom-left, bottom-right, top-right,
# top-left: our corners 3, 2, 1, 0.
NUKE_TO = (3, 2, 1, 0)


def check_formats(formats: Iterable[str]) -> frozenset[str]:
    """The export formats asked for, refusing an unknown one by name."""
    asked = frozenset(formats)
    unknown = sorted(asked - set(FORMATS))
    if unknown:
        raise ValueError(f"unknown export format {', '.join(map(repr, unknown))} "
                         f"(choose from {', '.join(FORMATS)})")
    return asked


def _keys(tracks: Sequence[FrameTrack]) -> list[tuple[int, np.ndarray]]:
    """``(frame index, corners (4, 2))`` of the frames where the marker was found: a lost frame
    gets no keyframe (the apps interpolate over it; the matte says where the marker is)."""
    out = []
    for t in tracks:
        c = np.asarray(t.corners, np.float64) if t.visible and t.corners is not None else None
        if c is not None and np.isfinite(c).all():
            out.append((t.index, c))
    return out


def _num(v: float) -> str:
    return f"{v:.{DECIMALS}f}"


# --------------------------------------------------------------------------- After Effects

def ae_corner_pin(tracks: Sequence[FrameTrack], fps: float, frame_size: tuple[int, int]) -> str:
    """After Effects keyframe data for the Corner Pin effect: paste it onto the layer to pin
    (its anchor point and position at 0, 0, so that its pixels are the comp's). Frames are the
    track's indices, one key per frame where the marker was found. ``frame_size`` (W, H)."""
    w, h = frame_size
    lines = [AE_HEADER, "", f"\tUnits Per Second\t{fps:.6g}", f"\tSource Width\t{w}",
             f"\tSource Height\t{h}", "\tSource Pixel Aspect Ratio\t1", "\tComp Pixel Aspect Ratio\t1", ""]
    keys = _keys(tracks)
    for section, _, corner in AE_PINS:
        lines += [AE_SECTION + section, AE_COLUMNS]
        lines += [f"\t{i}\t{_num(c[corner, 0] + 0.5)}\t{_num(c[corner, 1] + 0.5)}\t" for i, c in keys]
        lines.append("")
    lines += [AE_END, ""]
    return "\n".join(lines)


def read_ae_corner_pin(text: str) -> dict[int, np.ndarray]:
    """The corners ``(4, 2)`` (top-left, top-right, bottom-right, bottom-left, our pixels) of
    every frame that all four Corner Pin sections of After Effects keyframe data key."""
    points: dict[int, dict[int, tuple[float, float]]] = {}
    corner = None
    for line in text.splitlines():
        if line.startswith(AE_SECTION):
            name = line[len(AE_SECTION):].strip()
            corner = next((c for section, _, c in AE_PINS if section == name), None)
            continue
        if not line.startswith("\t") or not line.strip():
            if line.strip():
                corner = None           # another section (Transform, another effect)
            continue
        fields = line.rstrip("\t\r ").split("\t")[1:]     # a static value has no frame
        if corner is None or len(fields) < 3 or not re.fullmatch(r"-?\d+", fields[0]):
            continue
        points.setdefault(int(fields[0]), {})[corner] = (float(fields[1]) - 0.5, float(fields[2]) - 0.5)
    return {f: np.array([p[k] for k in range(4)]) for f, p in sorted(points.items()) if len(p) == 4}


def ae_corner_pin_jsx(tracks: Sequence[FrameTrack], fps: float, name: str = "marker") -> str:
    """An ExtendScript for After Effects (File > Scripts > Run Script File) that adds a Corner
    Pin to the selected layer and keys it with the track: the same keys as ``ae_corner_pin``,
    at comp time index / fps (comp time 0 = the video's first frame)."""
    keys = _keys(tracks)
    frames = ", ".join(str(i) for i, _ in keys)
    pins = ",\n".join(
        f'        "{match}": [' + ", ".join(f"[{_num(c[k, 0] + 0.5)}, {_num(c[k, 1] + 0.5)}]" for _, c in keys)
        + "]" for _, match, k in AE_PINS)
    title = re.sub(r'["\\\r\n]', "_", name)
    return f"""// Corner pin of {title}, from markeredit. In After Effects select the layer to pin (the
// picture that goes onto the marker) in its composition, then File > Scripts > Run Script File.
(function () {{
    var comp = app.project.activeItem;
    if (!(comp instanceof CompItem) || comp.selectedLayers.length !== 1) {{
        alert("Select the one layer to pin in a composition first.");
        return;
    }}
    var layer = comp.selectedLayers[0];
    var fps = {float(fps)!r};
    var frames = [{frames}];
    var pins = {{
{pins}
    }};
    app.beginUndoGroup("Corner pin {title}");
    // The pins are in the layer's own pixels: with its anchor point and position at 0, 0 (and
    // 100% scale, no rotation) they are the comp's.
    var zero = layer.threeDLayer ? [0, 0, 0] : [0, 0];
    layer.property("ADBE Transform Group").property("ADBE Anchor Point").setValue(zero);
    layer.property("ADBE Transform Group").property("ADBE Position").setValue(zero);
    var effect = layer.property("ADBE Effect Parade").addProperty("ADBE Corner Pin");
    var times = [];
    for (var i = 0; i < frames.length; i++) {{
        times.push(frames[i] / fps);
    }}
    if (times.length > 0) {{
        for (var match in pins) {{
            effect.property(match).setValuesAtTimes(times, pins[match]);
        }}
    }}
    app.endUndoGroup();
}})();
"""


# --------------------------------------------------------------------------- Nuke

def _tcl_quote(s: str) -> str:
    """``s`` as a double-quoted Tcl word (what a .nk knob value is): no substitution inside."""
    return '"' + re.sub(r'([\\"$\[\]{}])', r"\\\1", s).replace("\n", "\\n") + '"'


def nuke_node_name(name: str) -> str:
    """A Nuke node name for the corner pin of marker ``name`` (letters, digits, underscores)."""
    return "CornerPin_" + re.sub(r"\W", "_", name, flags=re.ASCII)


def nuke_corner_pin(tracks: Sequence[FrameTrack], frame_size: tuple[int, int],
                    marker_size: tuple[int, int], first_frame: int = 1, name: str = "marker") -> str:
    """A Nuke snippet (paste it into the node graph) holding a CornerPin2D node: ``to1..to4``
    animated with the track, one key per frame where the marker was found, at Nuke frame
    index + ``first_frame`` (1: a Read node of the video starts at frame 1); ``from1..from4``
    the corners of an input the size of the marker. ``frame_size`` and ``marker_size`` (w, h)."""
    _, h = frame_size
    wm, hm = marker_size
    keys = _keys(tracks)
    curve = lambda values: "{curve" + "".join(f" x{i + first_frame} {_num(v)}" for i, v in values) + "}"
    lines = ["set cut_paste_input [stack 0]", "push $cut_paste_input", "CornerPin2D {"]
    for k, corner in enumerate(NUKE_TO, 1):
        xs = curve((i, c[corner, 0] + 0.5) for i, c in keys)
        ys = curve((i, h - (c[corner, 1] + 0.5)) for i, c in keys)
        lines.append(f" to{k} {{{xs} {ys}}}")
    for k, (x, y) in enumerate(((0, 0), (wm, 0), (wm, hm), (0, hm)), 1):
        lines.append(f" from{k} {{{x} {y}}}")
    lines += [f" name {nuke_node_name(name)}", f" label {_tcl_quote(name)}", " selected true", "}", ""]
    return "\n".join(lines)


def _curve_keys(body: str) -> list[tuple[float, float]]:
    """The ``(frame, value)`` keys of a Nuke animation curve's key list (the text after
    ``curve``), as the NDK's curve format describes it: a key's frame is its ``x`` value, or,
    without one, one on from the key before (the step of the two before, when there are two)."""
    keys: list[tuple[float, float]] = []
    frame = None
    for tok in body.split():
        if tok[0] == "x":
            frame = float(tok[1:])
        elif tok[0] in "stuv" or tok in ("K", "L", "S", "R", "C", "k", "l", "i", "I"):
            continue                       # slopes, angles, interpolation flags
        else:
            if frame is None:
                frame = (keys[-1][0] + (keys[-1][0] - keys[-2][0] if len(keys) > 1 else 1)) if keys else 0.0
            keys.append((frame, float(tok)))
            frame = None
    return keys


def read_nuke_corner_pin(text: str, frame_height: int, first_frame: int = 1) -> dict[int, np.ndarray]:
    """The corners ``(4, 2)`` (top-left, top-right, bottom-right, bottom-left, our pixels) of
    every frame that all four ``to`` knobs of the first CornerPin2D node in ``text`` key;
    frames as track indices (Nuke frame - ``first_frame``)."""
    node = re.search(r"^CornerPin2D \{$(.*?)^\}$", text, re.M | re.S)
    if node is None:
        raise ValueError("no CornerPin2D node in the text")
    points: dict[int, dict[int, list[float]]] = {}
    for k, body in re.findall(r"^ to([1-4]) \{(.*)\}$", node.group(1), re.M):
        curves = re.findall(r"\{curve([^{}]*)\}", body)
        if len(curves) != 2:
            continue                       # not animated
        corner = NUKE_TO[int(k) - 1]
        for axis, curve in enumerate(curves):
            for f, v in _curve_keys(curve):
                p = points.setdefault(round(f) - first_frame, {}).setdefault(corner, [np.nan, np.nan])
                p[axis] = v - 0.5 if axis == 0 else frame_height - v - 0.5
    return {f: np.array([p[k] for k in range(4)]) for f, p in sorted(points.items())
            if len(p) == 4 and np.isfinite([p[k] for k in range(4)]).all()}


# --------------------------------------------------------------------------- STMaps

def homography_coords(H: np.ndarray, frame_size: tuple[int, int],
                      marker_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For every frame pixel, the marker pixel it shows through the marker->frame homography
    ``H``: ``coords`` float32 ``(H, W, 2)`` (x, y), NaN off the marker, and ``alpha`` float32
    ``(H, W)`` in [0, 1], the share of the pixel inside the marker's outline (from the
    pixel centre's distance to the outline, so the edge is antialiased). ``frame_size`` (W, H)."""
    w, h = frame_size
    hm, wm = marker_hw
    q = marker_corners(H, hm, wm)
    if not np.isfinite(q).all():
        return np.full((h, w, 2), np.nan, np.float32), np.zeros((h, w), np.float32)
    xs, ys = np.arange(w, dtype=np.float64)[None, :], np.arange(h, dtype=np.float64)[:, None]
    # signed distance to each edge, positive inside whichever way the outline turns
    area = sum(q[i, 0] * q[(i + 1) % 4, 1] - q[(i + 1) % 4, 0] * q[i, 1] for i in range(4))
    inside = np.full((h, w), np.inf)
    for i in range(4):
        a, b = q[i], q[(i + 1) % 4]
        d = b - a
        inside = np.minimum(inside, np.sign(area) * (d[0] * (ys - a[1]) - d[1] * (xs - a[0])) / np.hypot(*d))
    alpha = np.clip(inside + 0.5, 0, 1).astype(np.float32)
    coords = homography_map(np.linalg.inv(H), h, w)
    coords[alpha == 0] = np.nan
    return coords, alpha


def stmap_image(coords: np.ndarray, alpha: np.ndarray, marker_hw: tuple[int, int]) -> np.ndarray:
    """An STMap float32 ``(H, W, 4)`` of a frame: red s = (x + 0.5) / Wm and green
    t = 1 - (y + 0.5) / Hm of the marker pixel x, y each frame pixel shows (``coords``
    ``(H, W, 2)``, NaN off the marker), so 0, 0 is the marker's bottom-left corner and 1, 1 its
    top-right (Nuke's STMap); blue 0; alpha the visibility ``alpha`` ``(H, W)``. s and t are
    not premultiplied; every channel is 0 off the marker."""
    hm, wm = marker_hw
    on = np.isfinite(coords).all(-1) & (alpha > 0)
    out = np.zeros((*coords.shape[:2], 4), np.float32)
    out[on, 0] = (coords[on, 0] + 0.5) / wm
    out[on, 1] = 1 - (coords[on, 1] + 0.5) / hm
    out[on, 3] = alpha[on]
    return out


def stmap_to_remap(stmap: np.ndarray, marker_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The maps ``(map_x, map_y)`` float32 ``(H, W)`` that make ``cv2.remap(marker, ...)`` do
    what Nuke's STMap node does with ``stmap`` ``(H, W, >= 2)`` (s, t in red and green):
    marker pixel x = s * Wm - 0.5, y = (1 - t) * Hm - 0.5; off the marker (alpha 0, where
    there is an alpha) far outside it."""
    hm, wm = marker_hw
    map_x = (stmap[..., 0] * wm - 0.5).astype(np.float32)
    map_y = ((1 - stmap[..., 1]) * hm - 0.5).astype(np.float32)
    if stmap.shape[-1] > 3:
        off = stmap[..., 3] <= 0
        map_x[off] = map_y[off] = OFF_IMAGE
    return map_x, map_y


@functools.cache
def exr_writer() -> str | None:
    """Which library writes float EXR here: "OpenEXR" (the ``exr`` extra), else "opencv" where
    its build can (a tiny probe, once), else None."""
    with contextlib.suppress(ImportError):
        import OpenEXR  # noqa: F401
        return "OpenEXR"
    with tempfile.TemporaryDirectory() as d:
        try:
            if cv2.imwrite(os.path.join(d, "probe.exr"), np.zeros((1, 1, 3), np.float32)):
                return "opencv"
        except cv2.error:
            pass
    return None


def write_exr(path: str | os.PathLike, rgba: np.ndarray) -> None:
    """A float32 RGBA ``(H, W, 4)`` EXR (lossless ZIP compression); raises where no library here
    writes EXR (``exr_writer``)."""
    rgba = np.asarray(rgba, np.float32)
    lib = exr_writer()
    if lib == "OpenEXR":
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        channels = {c: np.ascontiguousarray(rgba[..., i]) for i, c in enumerate("RGBA")}
        with OpenEXR.File(header, channels) as f:
            f.write(str(path))
    elif lib == "opencv":
        if not cv2.imwrite(str(path), rgba[..., [2, 1, 0, 3]], [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT]):
            raise OSError(f"{path}: writing the EXR failed")
    else:
        raise RuntimeError("no EXR writer here: install the exr extra (pip install OpenEXR)")


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """An RGBA EXR as float32 ``(H, W, 4)`` (as ``write_exr`` writes it)."""
    if exr_writer() == "OpenEXR":
        import OpenEXR

        with OpenEXR.File(str(path), separate_channels=True) as f:
            ch = f.channels()
            return np.stack([ch[c].pixels for c in "RGBA"], -1).astype(np.float32)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"{path}: not a readable EXR")
    return img[..., [2, 1, 0, 3]].astype(np.float32)


def write_png16(path: str | os.PathLike, img: np.ndarray) -> None:
    """An image of values in [0, 1] (``(H, W)`` grey or ``(H, W, 4)`` RGBA) as a 16-bit PNG."""
    q = np.round(np.clip(img, 0, 1) * PNG16).astype(np.uint16)
    if q.ndim == 3:
        q = q[..., [2, 1, 0, 3]]          # OpenCV writes BGRA
    if not cv2.imwrite(str(path), q):
        raise OSError(f"{path}: writing the PNG failed")


def read_png16(path: str | os.PathLike) -> np.ndarray:
    """A 16-bit PNG as float32 in [0, 1] (``(H, W)`` or RGBA ``(H, W, 4)``)."""
    q = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if q is None:
        raise OSError(f"{path}: not a readable PNG")
    if q.ndim == 3:
        q = q[..., [2, 1, 0, 3]]
    return q.astype(np.float32) / PNG16


def write_stmap(path: str | os.PathLike, stmap: np.ndarray) -> None:
    """An STMap ``(H, W, 4)`` as float EXR or, by the suffix, 16-bit PNG (s, t to 1/65535:
    1.5e-5 of the marker's width and height)."""
    (write_exr if str(path).lower().endswith(".exr") else write_png16)(path, stmap)


def read_stmap(path: str | os.PathLike) -> np.ndarray:
    """An STMap file (EXR or 16-bit PNG) as float32 ``(H, W, 4)``."""
    return (read_exr if str(path).lower().endswith(".exr") else read_png16)(path)


# --------------------------------------------------------------------------- sequences

def sequence_frame(pattern: Path, number: int) -> Path:
    """The file of frame ``number`` of a sequence ``pattern`` (a path whose name holds one %04d)."""
    return pattern.with_name(pattern.name % number)


def _sequence_regex(pattern: Path) -> re.Pattern:
    head, tail = pattern.name.split(f"%0{DIGITS}d")
    return re.compile(re.escape(head) + rf"(\d{{{DIGITS},}})" + re.escape(tail))


def sequence_frames(pattern: Path) -> list[Path]:
    """The files of the sequence ``pattern`` that exist, in frame order."""
    rx = _sequence_regex(pattern)
    try:
        names = os.listdir(pattern.parent)
    except OSError:
        return []
    found = sorted((int(m.group(1)), n) for n in names if (m := rx.fullmatch(n)))
    return [pattern.parent / n for _, n in found]


def check_sequence(pattern: Path, *, inputs: tuple = (), overwrite: bool = False) -> Path:
    """``check_output`` for a sequence ``pattern``: its folder exists and is writable, no input
    is one of its frames, and an existing frame is refused (naming it) unless ``overwrite``."""
    if not pattern.parent.resolve().is_dir():
        raise OutputError(f"{pattern}: folder {pattern.parent} does not exist")
    check_writable(pattern.parent, pattern.name)
    rx = _sequence_regex(pattern)
    for i in inputs:
        if i is not None and Path(i).resolve().parent == pattern.parent.resolve() and rx.fullmatch(Path(i).name):
            raise OutputError(f"{i}: output is the same file as the input")
    for f in sequence_frames(pattern):
        check_output(f, inputs=inputs, overwrite=overwrite)
    return pattern


class ImageSequence:
    """A numbered image sequence written one frame at a time into an output group: each frame
    goes to a temporary file beside its final name (the same naming as ``atomic_output``) and
    lands when the group does; a failure removes them all.

    The temporary frames are not locked the way ``atomic_output`` locks its file: a lock is an
    open file, and a long video would run out of them. A killed run's frames are removed by the
    next run of the same sequence, as ``remove_stale_parts`` does for single files."""

    def __init__(self, pattern: Path, group: OutputGroup, write: Callable[[Path, np.ndarray], None]):
        self.pattern, self.group, self.write = pattern, group, write
        self.numbers: list[int] = []
        head, tail = pattern.name.split(f"%0{DIGITS}d")
        suffix = Path("x" + tail).suffix
        part = re.compile(re.escape(f".{head}") + rf"(\d{{{DIGITS},}})" + re.escape(tail[:len(tail) - len(suffix)])
                          + r"\.[a-z0-9_]{8}" + re.escape(f".part{suffix}"))
        with contextlib.suppress(OSError):
            for n in {int(m.group(1)) for name in os.listdir(pattern.parent) if (m := part.fullmatch(name))}:
                remove_stale_parts(sequence_frame(pattern, n))

    def add(self, number: int, image: np.ndarray) -> None:
        """Write frame ``number``."""
        final = sequence_frame(self.pattern, number)
        fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".part{final.suffix}", dir=final.parent)
        os.close(fd)
        self.group.staged.append((Path(tmp), final))     # from here on, a failure removes it
        os.chmod(tmp, 0o666 & ~current_umask())           # mkstemp's 0600 would outlive the rename
        self.write(Path(tmp), image)
        self.numbers.append(number)

    def remove_others(self) -> None:
        """Remove the frames of the sequence that this one did not write (an older, longer run's
        tail, which an app reading the sequence would otherwise take for part of it)."""
        ours = {sequence_frame(self.pattern, n) for n in self.numbers}
        for f in sequence_frames(self.pattern):
            if f not in ours:
                f.unlink()


# --------------------------------------------------------------------------- all formats

def _stmap_suffix(stmap: str) -> str:
    """The STMap files' suffix: ``stmap`` "exr", "png", or "auto" (EXR where it can be written)."""
    if stmap not in ("auto", "exr", "png"):
        raise ValueError(f"unknown STMap file type {stmap!r} (choose from auto, exr, png)")
    if stmap == "exr" and exr_writer() is None:
        raise ValueError("no EXR writer here: install the exr extra (pip install OpenEXR), or use png")
    return ".exr" if stmap == "exr" or (stmap == "auto" and exr_writer()) else ".png"


def _paths(base: Path, fmt: str, tag: str, suffix: str) -> list[Path]:
    """The files of one format for one marker (``tag``: "" or "_m{k}")."""
    seq = f".%0{DIGITS}d"
    return {"ae": [base.with_name(f"{base.stem}_ae{tag}.txt"), base.with_name(f"{base.stem}_ae{tag}.jsx")],
            "nuke": [base.with_name(f"{base.stem}{tag}.nk")],
            "stmap": [base.with_name(f"{base.stem}_stmap{tag}{seq}{suffix}")],
            "matte": [base.with_name(f"{base.stem}_matte{tag}{seq}.png")],
            "camera": [base.with_name(f"{base.stem}{tag}.camera.json"), *_camera_paths(base, tag)]}[fmt]


def _camera_paths(base: Path, tag: str) -> list[Path]:
    """The camera's files for the apps, after its JSON: Blender script, Nuke node, After Effects
    script, and the marker's picture they texture the marker with (in ``CAMERA_KINDS`` order)."""
    return [base.with_name(f"{base.stem}_camera{tag}{end}") for end in ("_blender.py", ".nk", ".jsx", "_marker.png")]


CAMERA_KINDS = ("json", "blender", "nuke", "ae")   # the texts of camera_export.camera_files, in file order


def _files(base: Path, fmts: frozenset[str], n_markers: int, stmap: str) -> dict[tuple[str, int], list[Path]]:
    suffix = _stmap_suffix(stmap) if "stmap" in fmts else ""
    return {(f, k): _paths(base, f, f"_m{k}" if n_markers > 1 else "", suffix)
            for k in range(n_markers) for f in FORMATS if f in fmts}


def export_paths(base: str | os.PathLike, formats: Iterable[str], n_markers: int = 1,
                 stmap: str = "auto") -> list[Path]:
    """The files the exports of ``formats`` write beside ``base`` (the track file, whose stem
    names them): ``track_ae.txt`` and ``track_ae.jsx``, ``track.nk``, ``track_stmap.%04d.exr``
    (or ``.png``, see ``stmap``: "auto", "exr" or "png"), ``track_matte.%04d.png``,
    ``track.camera.json`` with ``track_camera_blender.py``, ``track_camera.nk``,
    ``track_camera.jsx`` and ``track_camera_marker.png``; ``_m{k}`` after the kind for marker k
    when there are several. Sequences are given as their %04d pattern."""
    return [p for ps in _files(Path(base), check_formats(formats), n_markers, stmap).values() for p in ps]


def is_sequence(path: Path) -> bool:
    return f"%0{DIGITS}d" in path.name


def check_exports(base: str | os.PathLike, formats: Iterable[str], n_markers: int = 1, stmap: str = "auto",
                  *, inputs: tuple = (), overwrite: bool = False) -> list[Path]:
    """``export_paths``, each checked as an output (``check_outputs``, ``check_sequence``)
    before any work; raises OutputError naming the first that cannot be written."""
    paths = export_paths(base, formats, n_markers, stmap)
    check_outputs([p for p in paths if not is_sequence(p)], inputs=inputs, overwrite=overwrite)
    for p in paths:
        if is_sequence(p):
            check_sequence(p, inputs=inputs, overwrite=overwrite)
    return paths


@dataclass(frozen=True)
class MarkerFrame:
    """One marker in one frame, for ``Exports.add``. ``coords`` float ``(H, W, 2)``: the marker
    pixel (x, y) every frame pixel shows, NaN off the marker; ``alpha`` float ``(H, W)`` in
    [0, 1], the marker's visibility; ``matte`` float ``(H, W)`` in [0, 1], the occlusion matte
    (1: something covers the marker). Left out, coords and alpha come from the track's
    homography (``homography_coords``; none where the marker was not found) and the matte is
    0 (nothing measured covering it). ``sighting``: what the camera export fits its pose to
    (``camera.Sighting``), the track's homography where left out."""

    track: FrameTrack
    coords: np.ndarray | None = None
    alpha: np.ndarray | None = None
    matte: np.ndarray | None = None
    sighting: Sighting | None = None    # the dense points the camera is fitted to (else the homography's)


class Exports:
    """The exports of one track, streamed: ``add`` every frame in order, then ``finish`` (or
    leave the ``with`` block) writes the corner pins and everything lands, with the enclosing
    ``output_group``'s other outputs when there is one; an error in the block leaves none.

        with Exports("track.json", {"ae", "stmap"}, fps, (w, h), [(wm, hm)]) as ex:
            for i, track in enumerate(frames):
                ex.add(i, [MarkerFrame(track)])

    ``frame_size`` and ``marker_sizes`` (w, h); sequence frames and Nuke keys are numbered
    index + ``first_frame``; ``stmap`` picks the STMap files' type ("auto": EXR where it can be
    written, else 16-bit PNG). Every output is checked at construction, before any work; with
    ``overwrite``, the frames of an older sequence that this one does not replace are removed
    once it has landed (inside an enclosing group: when this one finishes). The camera export
    is solved from the whole track when it finishes (``camera``: how; ``pictures``: the markers'
    pictures, which its files texture the marker with)."""

    def __init__(self, base: str | os.PathLike, formats: Iterable[str], fps: float, frame_size: tuple[int, int],
                 marker_sizes: Sequence[tuple[int, int]], names: Sequence[str] | None = None,
                 overwrite: bool = False, inputs: tuple = (), first_frame: int = 1, stmap: str = "auto",
                 camera: CameraConfig = CameraConfig(), pictures: Sequence[np.ndarray] | None = None):
        self.formats = check_formats(formats)
        if "camera" in self.formats and (pictures is None or len(pictures) != len(marker_sizes)):
            raise ValueError("the camera export needs each marker's picture (pictures=)")
        self.camera, self.pictures = camera, list(pictures) if pictures is not None else None
        self.solved: dict[int, CameraTrack] = {}   # marker k's camera, where the caller solved it already
        self.sightings: list[list[Sighting]] = [[] for _ in marker_sizes]
        self.fps, self.frame_size, self.first_frame = fps, tuple(frame_size), first_frame
        self.marker_sizes = [tuple(s) for s in marker_sizes]
        self.names = list(names or [f"marker {k}" for k in range(len(self.marker_sizes))])
        self.overwrite, self.inputs = overwrite, inputs
        self.outputs = check_exports(base, self.formats, len(self.marker_sizes), stmap,
                                     inputs=inputs, overwrite=overwrite)
        self._files = _files(Path(base), self.formats, len(self.marker_sizes), stmap)
        self.tracks: list[list[FrameTrack]] = [[] for _ in self.marker_sizes]
        self._stack: contextlib.ExitStack | None = None
        self._sequences: list[dict[str, ImageSequence]] = []
        self._last = -1

    def __enter__(self) -> Exports:
        self._stack = contextlib.ExitStack()
        group = self._stack.enter_context(output_group())
        writers = {"stmap": write_stmap, "matte": write_png16}
        self._sequences = [{f: ImageSequence(self._files[f, k][0], group, writers[f])
                            for f in ("stmap", "matte") if f in self.formats}
                           for k in range(len(self.marker_sizes))]
        return self

    def add(self, index: int, per_marker: Sequence[MarkerFrame]) -> None:
        """Frame ``index`` (after the one before), one MarkerFrame per marker."""
        if self._stack is None:
            raise RuntimeError("Exports.add outside its with block (or after finish)")
        if index <= self._last:
            raise ValueError(f"frame {index} after frame {self._last}: frames go in order")
        if len(per_marker) != len(self.marker_sizes):
            raise ValueError(f"{len(per_marker)} markers in frame {index}; the exports have "
                             f"{len(self.marker_sizes)}")
        self._last = index
        for k, (m, seqs) in enumerate(zip(per_marker, self._sequences)):
            self.tracks[k].append(m.track)
            if "camera" in self.formats:
                H = np.asarray(m.track.homography, np.float64) if m.track.visible else None
                self.sightings[k].append(Sighting(index, H) if m.sighting is None or H is None else m.sighting)
            wm, hm = self.marker_sizes[k]
            coords, alpha = m.coords, m.alpha
            if coords is None and ("stmap" in seqs or (alpha is None and m.matte is None and seqs)):
                coords, own = self._coords(m.track, (hm, wm))
                alpha = own if alpha is None else alpha
            if alpha is None and coords is not None:
                alpha = np.isfinite(coords).all(-1).astype(np.float32)
            if "stmap" in seqs:
                seqs["stmap"].add(index + self.first_frame, stmap_image(coords, alpha, (hm, wm)))
            if "matte" in seqs:
                matte = np.zeros(alpha.shape, np.float32) if m.matte is None else m.matte   # nothing seen covering it
                seqs["matte"].add(index + self.first_frame, matte)

    def _coords(self, track: FrameTrack, marker_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        if track.visible and track.homography is not None:
            return homography_coords(np.asarray(track.homography, np.float64), self.frame_size, marker_hw)
        w, h = self.frame_size
        return np.full((h, w, 2), np.nan, np.float32), np.zeros((h, w), np.float32)

    def _write_texts(self) -> None:
        for k, (tr, size, name) in enumerate(zip(self.tracks, self.marker_sizes, self.names)):
            texts = []
            if "ae" in self.formats:
                txt, jsx = self._files["ae", k]
                texts += [(txt, ae_corner_pin(tr, self.fps, self.frame_size)),
                          (jsx, ae_corner_pin_jsx(tr, self.fps, name))]
            if "nuke" in self.formats:
                texts.append((self._files["nuke", k][0],
                              nuke_corner_pin(tr, self.frame_size, size, self.first_frame, name)))
            if "camera" in self.formats:
                texts += self._camera_texts(k)
            for path, text in texts:
                with atomic_output(path, inputs=self.inputs, overwrite=self.overwrite) as t:
                    t.write_text(text)

    def _camera_texts(self, k: int) -> list[tuple[Path, str]]:
        """Marker k's camera, solved over the whole track: its files' texts (the marker's
        picture, which they texture the marker with, is written here)."""
        w, h = self.frame_size
        cam = self.solved.get(k)
        if cam is None:
            cam = solve_camera(self.sightings[k], w, h, self.fps, self.marker_sizes[k], self.camera)
            for line in cam.warnings(self.names[k], self.camera.default_fov):
                log.warning(line)
        paths = self._files["camera", k]
        with atomic_output(paths[-1], inputs=self.inputs, overwrite=self.overwrite) as t:
            save_image(t, self.pictures[k])
        texts = camera_files(cam, self.names[k], paths[-1].name)
        return [(p, texts[kind]) for p, kind in zip(paths, CAMERA_KINDS)]

    def finish(self) -> list[Path]:
        """Write the corner pins and land every output; returns ``outputs`` (the files, and the
        sequences as their patterns)."""
        self._close(None)
        return self.outputs

    def _close(self, exc: BaseException | None) -> None:
        stack, self._stack = self._stack, None
        if stack is None:
            raise RuntimeError("Exports.finish outside its with block (or twice)")
        if exc is None:
            try:
                self._write_texts()
            except BaseException as e:
                stack.__exit__(type(e), e, e.__traceback__)
                raise
        # lands the files, or removes them after an error (inside an enclosing group: that
        # group does either when it ends)
        stack.__exit__(type(exc) if exc else None, exc, exc.__traceback__ if exc else None)
        if exc is None and self.overwrite:
            for seqs in self._sequences:
                for seq in seqs.values():
                    seq.remove_others()

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._stack is not None:
            self._close(exc)
        return False
