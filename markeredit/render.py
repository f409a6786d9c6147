"""The render step that insert-ad and propagate share: each surface's layer drawn into a
frame, frame after frame, with the occlusion matte and motion that carry from one to the next."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .composite import Composited, Layer, composite
from .debugview import debug_frame
from .light import LightMemory
from .motionblur import Shutter, marker_motion
from .occlusion import OcclusionMatte, is_grey
from .options import PASTE, RenderOptions
from .tracker import Tally, TrackState


@dataclass(frozen=True)
class Surface:
    """One thing to draw: the marker as printed ``(Hm, Wm, 3)`` uint8 (what the frame is
    compared with) and the layer drawn over it, on the marker's grid."""

    marker: np.ndarray
    layer: Layer


@dataclass(frozen=True)
class Rendered:
    """One frame: the result ``(H, W, 3)``, the debug view (or None), and what was drawn
    for each surface."""

    frame: np.ndarray
    view: np.ndarray | None
    drawn: list[Composited]


class Renderer:
    """Draws the surfaces into frames given in order (one ``draw`` per frame).

    still: one photo, not a video (the occlusion matte knows nothing of how an occluder came in).
    debug: also draw the debug view (``debugview.debug_frame``).
    """

    def __init__(self, surfaces: Sequence[Surface], options: RenderOptions = RenderOptions(),
                 still: bool = False, debug: bool = False):
        self.surfaces, self.options, self.debug = list(surfaces), options, debug
        self.mattes = [OcclusionMatte(s.marker.shape[:2], grey=is_grey(s.marker), still=still)
                       if options.occlusion else None for s in self.surfaces]
        self.shutters = [Shutter() for _ in self.surfaces]   # the camera's, as each surface shows it
        self.lights = [LightMemory() for _ in self.surfaces]   # each surface's choice of light model
        self.last: list[TrackState | None] = [None] * len(self.surfaces)
        self.tallies = [Tally() for _ in self.surfaces]   # what each surface's track did
        self.frames = 0

    def draw(self, frame: np.ndarray, states: Sequence[TrackState], exact: bool = False,
             stack: bool = True) -> Rendered:
        """``frame`` ``(H, W, 3)`` uint8 with each surface drawn where its state puts it.
        exact: the layers go in as drawn, with none of the options' effects (the keyframe an
        edit was drawn on); the mattes' memory of the last frame is left as it was.
        stack: each surface is drawn over the one before; False: each into ``frame`` alone
        (to measure each surface's placement and matte; the result is then the last's)."""
        opt = PASTE if exact else self.options
        out, view, drawn = frame, frame if self.debug else None, []
        for k, (surface, s) in enumerate(zip(self.surfaces, states)):
            hw = surface.marker.shape[:2]
            self.tallies[k].add(s)
            motion = marker_motion(self.last[k], s, hw) if opt.motion_blur else None
            self.last[k] = s
            d = composite(out if stack else frame, surface.layer, s, opt.planar, marker=surface.marker, relight=opt.relight,
                          occlusion=self.mattes[k] if opt.occlusion else None, motion=motion, grain=opt.grain,
                          judge=opt.judge, shutter=self.shutters[k], light_memory=self.lights[k])
            out = d.frame
            drawn.append(d)
            if view is not None:
                view = debug_frame(view, s, hw, opt.planar, d, row=k)
        self.frames += 1
        return Rendered(out, view, drawn)
