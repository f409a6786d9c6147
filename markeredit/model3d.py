"""The 3-D model that ``markeredit ar`` stands on a marker: read from a glTF/GLB or OBJ file with
trimesh, or the default one built here, and placed in the marker's world (``camera.py``'s
convention: the marker's plane z = 0, X along its top edge, Y down its left edge, so "up", out of
the marker's face towards the camera, is -Z).

Models are Y-up (glTF's convention, and most OBJ files'): model (x, y, z) goes to world
(x, z, -y), so the model's up is the marker's normal and its front (+z) faces the marker's
bottom edge, towards a viewer who reads the marker upright.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_FACES = 2_000_000          # a model with more triangles is refused (absurdly large for a frame)
MAX_BYTES = 512 * 2**20        # and a model file larger than this
FOOTPRINT = 0.4                # by default the model's widest side spans this share of the marker's width
GREY = (0.7, 0.7, 0.7)         # a model without colours
# The default model's colours (sRGB in [0, 1]): the sides, the top, and the bevels between them.
SIDE, TOP, BEVEL = (0.05, 0.45, 0.55), (0.95, 0.55, 0.1), (0.92, 0.92, 0.88)
MODEL_TO_WORLD = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])   # Y-up model -> the marker's world


@dataclass(frozen=True)
class Mesh:
    """Triangles with one colour per vertex: positions ``(N, 3)`` float32, normals ``(N, 3)``
    float32 (unit), colors ``(N, 3)`` float32 sRGB in [0, 1], faces ``(M, 3)`` int32."""

    positions: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    faces: np.ndarray

    @property
    def height(self) -> float:
        """The model's height over the plane (world units)."""
        return float(self.positions[:, 2].max() - self.positions[:, 2].min())


def _flat(mesh) -> Mesh:
    """A trimesh mesh with one colour per vertex, its normals, float32."""
    return Mesh(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.vertex_normals, np.float32),
                _colors(mesh), np.asarray(mesh.faces, np.int32))


def _colors(mesh) -> np.ndarray:
    """Per-vertex colours: the model's own, its texture sampled at each vertex's uv, its
    material's colour, or grey."""
    n = len(mesh.vertices)
    visual = mesh.visual
    try:
        if visual.kind == "texture":
            visual = visual.to_color()          # the texture sampled at the vertices' uv
        if visual.kind == "vertex":
            return np.asarray(visual.vertex_colors[:, :3], np.float32) / 255.0
        if visual.kind == "face":
            return np.asarray(visual.to_color().vertex_colors[:, :3], np.float32) / 255.0   # pragma: no cover
    except (AttributeError, ValueError, IndexError):
        pass
    material = getattr(visual, "material", None)
    main = getattr(material, "main_color", None)
    if main is not None:
        return np.tile(np.asarray(main[:3], np.float32) / 255.0, (n, 1))
    return np.tile(np.asarray(GREY, np.float32), (n, 1))


def _check_obj_textures(path: Path) -> None:
    """An OBJ's textures (``map_Kd`` in the materials it names) must be readable: trimesh drops
    one it cannot read with a log line, and the model would come out in another colour."""
    import cv2

    text = path.read_text(errors="replace")
    for lib in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, re.M):
        mtl = path.parent / lib
        if not mtl.is_file():
            raise ValueError(f"{path}: its material file {lib} is missing")
        for tex in re.findall(r"^\s*map_Kd\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtl.read_text(errors="replace"), re.M):
            img = mtl.parent / tex
            if not img.is_file() or cv2.imread(str(img)) is None:
                raise ValueError(f"{path}: its texture {tex} cannot be read")


def load_model(path: str | os.PathLike) -> Mesh:
    """A glTF/GLB or OBJ model as one mesh (a scene's meshes joined), in its own units; a file
    that is missing, unreadable, without faces or absurdly large is a ValueError naming it."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such model file")
    if p.stat().st_size > MAX_BYTES:
        raise ValueError(f"{p}: the model file is {p.stat().st_size / 2**20:.0f} MB, more than the "
                         f"{MAX_BYTES // 2**20} MB a frame needs")
    if p.suffix.lower() == ".obj":
        _check_obj_textures(p)
    try:
        mesh = trimesh.load(str(p), force="mesh", process=False)
    except Exception as e:      # trimesh raises what its readers raise
        raise ValueError(f"{p}: not a model that can be read ({type(e).__name__}: {e})") from None
    faces = getattr(mesh, "faces", None)
    if faces is None or len(faces) == 0:
        raise ValueError(f"{p}: the model has no faces")
    if len(faces) > MAX_FACES:
        raise ValueError(f"{p}: the model has {len(faces):,} triangles, more than {MAX_FACES:,}")
    if not np.isfinite(np.asarray(mesh.vertices)).all():
        raise ValueError(f"{p}: the model has vertices that are not finite numbers")
    return _flat(mesh)


def default_model() -> Mesh:
    """A bevelled box, teal sides and an orange top with light bevels between them, 1 unit
    wide and 0.6 tall (Y-up), built here: what ``ar`` stands on a marker without ``--model``."""
    import trimesh

    a, c, bevel = 0.5, 0.3, 0.08          # half width/depth, half height, bevel
    pts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                pts += [(sx * a, sy * (c - bevel), sz * (a - bevel)), (sx * (a - bevel), sy * c, sz * (a - bevel)),
                        (sx * (a - bevel), sy * (c - bevel), sz * a)]
    hull = trimesh.convex.convex_hull(np.array(pts))
    hull.unmerge_vertices()               # one normal per face: flat, hard-edged facets
    normals = np.repeat(np.asarray(hull.face_normals, np.float32), 3, axis=0)
    order = np.asarray(hull.faces).reshape(-1)
    positions = np.asarray(hull.vertices, np.float32)[order]
    top = normals[:, 1:2] > 0.99
    side = np.abs(normals).max(1, keepdims=True) > 0.99      # facing straight out, not a bevel
    colors = np.where(top, TOP, np.where(side, SIDE, BEVEL))
    faces = np.arange(len(positions), dtype=np.int32).reshape(-1, 3)
    return Mesh(positions, normals, colors.astype(np.float32), faces)


def place(mesh: Mesh, marker_size: tuple[float, float], scale: float | None = None,
          offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Mesh:
    """The model in the marker's world: turned Y-up to the marker's normal, standing on the
    marker's centre (its lowest point on the plane), then moved by ``offset`` (world units).
    marker_size: (width, height) in world units; scale: world units per model unit (default:
    the model's widest side spans ``FOOTPRINT`` of the marker's width)."""
    pos = mesh.positions.astype(np.float64) @ MODEL_TO_WORLD.T
    nrm = mesh.normals.astype(np.float64) @ MODEL_TO_WORLD.T
    lo, hi = pos.min(0), pos.max(0)
    if scale is None:
        widest = max(hi[0] - lo[0], hi[1] - lo[1], 1e-12)
        scale = FOOTPRINT * marker_size[0] / widest
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])   # the base's centre
    pos = (pos - centre) * scale + np.array([marker_size[0] / 2, marker_size[1] / 2, 0.0]) + np.asarray(offset)
    return Mesh(pos.astype(np.float32), nrm.astype(np.float32), mesh.colors, mesh.faces)
