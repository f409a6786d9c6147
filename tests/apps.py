"""Readers of the camera exports written from each app's documented conventions, not from our
writer: they run (or parse) what an app would, and project the marker's corners as the app
would draw them. Our pixel convention: integer pixel centres, x right, y down."""
from __future__ import annotations

import json
import math
import re
import runpy
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ------------------------------------------------------------------------------- Blender

class _Anything:
    """Whatever the material and node calls ask for (the readers do not look at them)."""

    def __getattr__(self, name):
        return _Anything()

    def __call__(self, *a, **k):
        return _Anything()

    def __getitem__(self, key):
        return _Anything()


class _Object:
    def __init__(self, name, data):
        self.name, self.data = name, data
        self.location, self.rotation_euler, self.rotation_mode = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "XYZ"
        self.keys: dict[int, dict[str, tuple]] = {}

    def keyframe_insert(self, data_path, frame):
        self.keys.setdefault(int(frame), {})[data_path] = tuple(getattr(self, data_path))


class _Camera:
    def __init__(self, name):
        self.name = name
        self.sensor_fit, self.sensor_width, self.lens, self.shift_x, self.shift_y = "AUTO", 36.0, 50.0, 0.0, 0.0


class _Mesh:
    def __init__(self, name):
        self.name, self.vertices, self.loops, self.materials = name, [], [], []
        self.uv_layers = types.SimpleNamespace(new=self._uv)

    def from_pydata(self, verts, edges, faces):
        self.vertices = [np.array(v, np.float64) for v in verts]
        self.loops = [types.SimpleNamespace(index=i, vertex=v) for i, v in enumerate(v for f in faces for v in f)]

    def _uv(self, name=""):
        return types.SimpleNamespace(data=[types.SimpleNamespace(uv=(0, 0)) for _ in self.loops])


def fake_bpy() -> types.ModuleType:
    """The part of Blender's Python API (bpy) a camera script uses."""
    scene = types.SimpleNamespace(render=types.SimpleNamespace(), camera=None, objects=[])
    scene.collection = types.SimpleNamespace(objects=types.SimpleNamespace(link=scene.objects.append))
    bpy = types.ModuleType("bpy")
    bpy.context = types.SimpleNamespace(scene=scene)
    bpy.data = types.SimpleNamespace(cameras=types.SimpleNamespace(new=_Camera),
                                     objects=types.SimpleNamespace(new=_Object),
                                     meshes=types.SimpleNamespace(new=_Mesh),
                                     materials=types.SimpleNamespace(new=lambda name: _Anything()),
                                     images=types.SimpleNamespace(load=lambda path: _Anything()))
    return bpy


def blender_corners(script: Path) -> dict[int, np.ndarray]:
    """Run a Blender script against ``fake_bpy`` and project the marker plane's first four
    vertices as Blender renders them, per keyed frame (Blender frame number): objects are
    location @ rotation, "XYZ" Euler mode is Rz @ Ry @ Rx; a camera looks down its local -Z with
    +Y up; with the sensor fitted horizontally the focal length in pixels is lens /
    sensor_width * resolution_x, the principal point at the frame's centre plus the shift."""
    bpy = fake_bpy()
    sys.modules["bpy"] = bpy
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        del sys.modules["bpy"]
    scene = bpy.context.scene
    cam = scene.camera
    plane = next(o for o in scene.objects if isinstance(o.data, _Mesh))
    W, H = scene.render.resolution_x, scene.render.resolution_y
    assert cam.rotation_mode == "XYZ" and cam.data.sensor_fit == "HORIZONTAL"
    f = cam.data.lens / cam.data.sensor_width * W
    out = {}
    for frame, k in cam.keys.items():
        a, b, c = k["rotation_euler"]
        R = rz(c) @ ry(b) @ rx(a)
        p = (np.array(plane.data.vertices[:4]) - np.array(k["location"])) @ R    # world -> camera
        x = W / 2 + cam.data.shift_x * max(W, H) + f * p[:, 0] / -p[:, 2]
        y = H / 2 + cam.data.shift_y * max(W, H) + f * p[:, 1] / -p[:, 2]
        out[frame] = np.stack([x - 0.5, (H - y) - 0.5], -1)
    return out


# ------------------------------------------------------------------------------- Nuke

def _knob(text: str, name: str) -> str:
    """The value of a knob in a .nk node: a bare value or a braced group."""
    m = re.search(rf"^\s*{name} ", text, re.M)
    rest = text[m.end():]
    if not rest.startswith("{"):
        return rest.split("\n", 1)[0].strip()
    depth = 0
    for i, ch in enumerate(rest):
        depth += {"{": 1, "}": -1}.get(ch, 0)
        if depth == 0:
            return rest[1:i]


def _curves(group: str) -> list[dict[int, float]]:
    """The three animation curves of an XYZ knob: ``{curve x1 v1 x2 v2 ...}`` each."""
    out = []
    for body in re.findall(r"\{curve([^}]*)\}", group):
        keys, frame = {}, None
        for tok in body.split():
            if tok.startswith("x"):
                frame = int(float(tok[1:]))
            else:
                keys[frame] = float(tok)
                frame += 1       # a value without an x goes on the next frame
        out.append(keys)
    return out


def nuke_corners(nk: str, marker_world: np.ndarray, width: int, height: int) -> dict[int, np.ndarray]:
    """Project world points (Nuke's world) through a Camera2 node as Nuke renders them, per
    keyed frame: the camera's matrix is translate @ rotate (xform order SRT), rotation order
    ZXY applies Z first (Ry @ Rx @ Rz); the camera looks down -Z with +Y up; focal /
    haperture is the focal length in format widths; Nuke's pixels run from the bottom-left
    corner, y up."""
    assert _knob(nk, "rot_order") == "ZXY"
    tr, rot = _curves(_knob(nk, "translate")), _curves(_knob(nk, "rotate"))
    f = float(_knob(nk, "focal")) / float(_knob(nk, "haperture")) * width
    out = {}
    for frame in tr[0]:
        T = np.array([tr[k][frame] for k in range(3)])
        a, b, c = (math.radians(rot[k][frame]) for k in range(3))
        R = ry(b) @ rx(a) @ rz(c)
        p = (marker_world - T) @ R
        x = width / 2 + f * p[:, 0] / -p[:, 2]
        y = height / 2 + f * p[:, 1] / -p[:, 2]
        out[frame] = np.stack([x - 0.5, height - y - 0.5], -1)
    return out


# ------------------------------------------------------------------------------- After Effects

AE_STAND_IN = """
const fs = require("fs"), vm = require("vm");
const calls = {comps: [], layers: []};
function group(l) {
  return {property: (n) => ({setValue: (v) => { l.props[n] = v; },
                             setValuesAtTimes: (t, v) => { l.props[n] = {times: t, values: v}; }})};
}
function layer(kind, extra) {
  const l = Object.assign({kind: kind, props: {}}, extra || {});
  l.property = (g) => group(l);
  calls.layers.push(l);
  return l;
}
globalThis.app = {beginUndoGroup: () => {}, endUndoGroup: () => {}, project: {
  importFile: (opts) => ({file: opts.file.fsName}),
  items: {addComp: (name, w, h, par, dur, fps) => {
    const comp = {name: name, width: w, height: h, par: par, duration: dur, fps: fps, layers: {
      add: (footage) => layer("footage", {source: footage}),
      addCamera: (n, c) => layer("camera", {name: n, centre: c})}};
    calls.comps.push({name: name, width: w, height: h, par: par, duration: dur, fps: fps});
    return comp; }}}};
globalThis.AutoOrientType = {NO_AUTO_ORIENT: "none"};
globalThis.ImportOptions = function (f) { this.file = f; };
globalThis.File = function (p) { this.fsName = p; this.parent = {fsName: require("path").dirname(p)};
                                 this.exists = fs.existsSync(p); };
globalThis.$ = {fileName: process.argv[2]};
vm.runInThisContext(fs.readFileSync(process.argv[2], "utf8"));
console.log(JSON.stringify(calls));
"""


def run_jsx(jsx: Path) -> dict | None:
    """Run an After Effects script in node against a stand-in for AE's scripting objects; what
    it set (None where node is not installed)."""
    node = shutil.which("node")
    if node is None:
        return None
    harness = jsx.with_name("ae_stand_in.js")
    harness.write_text(AE_STAND_IN)
    r = subprocess.run([node, str(harness), str(jsx)], capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise RuntimeError(r.stderr)
    return json.loads(r.stdout)


def ae_corners(calls: dict, marker_size: tuple[int, int]) -> dict[int, np.ndarray]:
    """Project the marker layer's corners through the script's camera as After Effects renders
    them, per keyed frame (comp time * fps): a 3-D layer's pixel (x, y) from its top-left
    corner sits at position + (x, y, 0) - anchor point; the camera's Orientation (x, y, z)
    degrees, with no X/Y/Z Rotation, turns it by Rx @ Ry @ Rz (Z first); it looks down its +z
    with y down, zoom pixels from the comp's centre."""
    comp = calls["comps"][0]
    cam = next(l for l in calls["layers"] if l["kind"] == "camera")
    marker = next(l for l in calls["layers"] if l["kind"] == "footage")
    assert cam.get("autoOrient") == "none"
    wm, hm = marker_size
    origin = np.array(marker["props"]["ADBE Position"], np.float64) - marker["props"]["ADBE Anchor Point"]
    X = origin + np.array([[0, 0, 0], [wm, 0, 0], [wm, hm, 0], [0, hm, 0]], np.float64)
    pos, ori = cam["props"]["ADBE Position"], cam["props"]["ADBE Orientation"]
    zoom = cam["props"]["ADBE Camera Zoom"]
    out = {}
    for time, P, o in zip(pos["times"], pos["values"], ori["values"]):
        R = rx(math.radians(o[0])) @ ry(math.radians(o[1])) @ rz(math.radians(o[2]))
        p = (X - np.array(P)) @ R
        x = comp["width"] / 2 + zoom * p[:, 0] / p[:, 2]
        y = comp["height"] / 2 + zoom * p[:, 1] / p[:, 2]
        out[round(time * comp["fps"])] = np.stack([x - 0.5, y - 0.5], -1)
    return out
