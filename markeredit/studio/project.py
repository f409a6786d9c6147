"""The studio's project file: the work done on the page, which the CLI can run again.

JSON (docs/formats.md): ``video``, ``keyframe``, ``corners`` (4 [x, y] in the keyframe, or
null), ``fixes`` (as a fix file's), ``method``, ``ad`` and ``edit`` (pictures, or null).
Paths are relative to the project file's folder.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..anchors import Anchor, corners_error

VERSION = 1


@dataclass
class Project:
    """The studio's work on one video; paths relative to the project file's folder."""

    video: str
    keyframe: int = 0
    corners: list | None = None
    fixes: list[dict] = field(default_factory=list)
    method: str = "hybrid"
    ad: str | None = None
    edit: str | None = None

    def anchors(self) -> list[Anchor]:
        """The fixes as ``anchors.Anchor``s, in frame order."""
        return sorted((Anchor(f["frame"], np.array(f["corners"], np.float64)) for f in self.fixes),
                      key=lambda a: a.index)

    def save(self, path: str | os.PathLike) -> None:
        """Write the project to ``path`` (replacing it whole, never half-written)."""
        p = Path(path)
        tmp = p.with_name(f".{p.name}.part")
        tmp.write_text(json.dumps({"version": VERSION, **asdict(self)}, indent=1))
        os.replace(tmp, p)

    @staticmethod
    def load(path: str | os.PathLike) -> "Project":
        """Read a project file; ValueError naming it and what is wrong."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except OSError as e:
            raise ValueError(f"{p}: cannot read the project ({e.strerror})") from None
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ValueError(f"{p}: not a project file (not JSON)") from None
        if not isinstance(data, dict) or not isinstance(data.get("video"), str):
            raise ValueError(f"{p}: not a project file (no video)")
        if data.get("version", VERSION) != VERSION:
            raise ValueError(f"{p}: a project of version {data.get('version')}; this markeredit reads {VERSION}")
        known = {k: data[k] for k in Project.__dataclass_fields__ if k in data}
        project = Project(**known)
        project.check(p)
        return project

    def check(self, where) -> None:
        """ValueError naming ``where`` if a field is not what it must be."""
        if type(self.keyframe) is not int or self.keyframe < 0:
            raise ValueError(f"{where}: keyframe must be a whole number, 0 or more")
        if self.corners is not None:
            why = _corners_why(self.corners)
            if why:
                raise ValueError(f"{where}: corners: {why}")
        if not isinstance(self.fixes, list):
            raise ValueError(f"{where}: fixes must be a list")
        for k, f in enumerate(self.fixes, 1):
            if not isinstance(f, dict) or type(f.get("frame")) is not int or f["frame"] < 0:
                raise ValueError(f"{where}: fix {k} must have a frame, a whole number")
            why = _corners_why(f.get("corners"))
            if why:
                raise ValueError(f"{where}: fix {k}: {why}")
        for name in ("ad", "edit"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), str):
                raise ValueError(f"{where}: {name} must be a file name or null")


def _corners_why(value) -> str | None:
    try:
        c = np.array(value, np.float64)
    except (TypeError, ValueError):
        return "give 4 corners as [x, y] pairs"
    return corners_error(c) if c.shape == (4, 2) else "give 4 corners as [x, y] pairs"
