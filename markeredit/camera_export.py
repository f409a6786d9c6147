"""The solved camera (``camera.CameraTrack``) for 3-D apps: a JSON file, a Blender script, a Nuke
Camera node and an After Effects script that builds a 3-D camera and the marker as a 3-D layer.

Each app has its own axes (docs/formats.md, "Camera"); ours are OpenCV's, the world the
marker's plane z = 0 with X along its top edge and Y down its left edge:
- Blender and Nuke stand the marker on their ground plane, its face up: Blender (Z up) takes
  our (X, Y, Z) to (X, -Y, -Z); Nuke (Y up) to (X, -Z, Y). Their cameras look down their own
  -Z with Y up, so a camera's axes are ours with y and z negated.
- After Effects' 3-D space is ours (x right, y down, z away from the viewer), in pixels: the
  marker's picture as a 3-D layer with its anchor at its top-left corner, so one unit is one
  marker pixel. Its camera looks down its +z with y down, as ours does; ``Zoom`` is the focal
  length in comp pixels.
"""
from __future__ import annotations

import json
import math
import re

import numpy as np

from .camera import CameraFrame, CameraTrack

BLENDER_SENSOR_MM = 36.0   # the Blender camera's sensor width; its lens follows from the focal length
NUKE_APERTURE_MM = 36.0    # the Nuke camera's horizontal aperture
FLIP_YZ = np.diag([1.0, -1.0, -1.0])     # our camera axes <-> Blender's and Nuke's (y up, looking down -z)
TO_BLENDER = np.diag([1.0, -1.0, -1.0])  # our world -> Blender's
TO_NUKE = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])   # our world -> Nuke's


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", name) or "marker"


def _visible(cam: CameraTrack) -> list[CameraFrame]:
    return [f for f in cam.frames if f.visible]


def _pose_world(f: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
    """The camera's axes in the world (camera -> world rotation) and its centre."""
    return f.R.T, -f.R.T @ f.t


def euler_xyz(R: np.ndarray) -> np.ndarray:
    """Angles (rad) with ``R = Rz(c) @ Ry(b) @ Rx(a)``: Blender's "XYZ" rotation mode."""
    return np.array([math.atan2(R[2, 1], R[2, 2]), math.asin(float(np.clip(-R[2, 0], -1, 1))),
                     math.atan2(R[1, 0], R[0, 0])])


def euler_zxy(R: np.ndarray) -> np.ndarray:
    """Angles (rad) ``(a, b, c)`` about x, y, z with ``R = Ry(b) @ Rx(a) @ Rz(c)``: Nuke's
    rotation order ZXY (z first)."""
    return np.array([math.asin(float(np.clip(-R[1, 2], -1, 1))), math.atan2(R[0, 2], R[2, 2]),
                     math.atan2(R[1, 0], R[1, 1])])


def euler_ae(R: np.ndarray) -> np.ndarray:
    """Angles (rad) with ``R = Rx(a) @ Ry(b) @ Rz(c)``: After Effects' Orientation."""
    return np.array([math.atan2(-R[1, 2], R[2, 2]), math.asin(float(np.clip(R[0, 2], -1, 1))),
                     math.atan2(-R[0, 1], R[0, 0])])


def _unwrapped(angles: list[np.ndarray]) -> np.ndarray:
    """Per-frame angles ``(N, 3)``, each channel without 360-degree jumps (an app interpolates
    between keys: a jump would spin the camera round between two frames)."""
    return np.unwrap(np.array(angles).reshape(-1, 3), axis=0) if angles else np.zeros((0, 3))


def _num(v: float) -> str:
    return f"{v:.10g}"


def camera_json(cam: CameraTrack, name: str = "marker") -> str:
    """The camera file: the clip's intrinsics and, per frame, the pose and its reprojection
    RMSE (docs/formats.md, "Camera")."""
    K = cam.K.round(6).tolist()
    frames = [{"index": f.index, "visible": f.visible, "K": K if f.visible else None,
               "R": f.R.round(9).tolist() if f.visible else None,
               "t": f.t.round(9).tolist() if f.visible else None,
               "rmse": round(f.rmse, 4) if f.visible else None} for f in cam.frames]
    return json.dumps({
        "convention": "x_cam = R @ X + t; camera looks along +z, x right, y down (OpenCV); world: the "
                      "marker plane z = 0, X along its top edge, Y down its left edge, origin at its "
                      "top-left outer corner; marker pixel centre (u, v) at ((u + 0.5) s, (v + 0.5) s, 0), "
                      "s = marker_width / marker_size[0]; frame pixel centres at integer coordinates",
        "marker": name, "width": cam.width, "height": cam.height, "fps": cam.fps, "K": K,
        "focal_source": cam.focal_source, "marker_size": list(cam.marker_size),
        "marker_width": cam.marker_width, "frames": frames}, indent=1)


def blender_script(cam: CameraTrack, name: str = "marker", texture: str | None = None,
                   first_frame: int = 1) -> str:
    """A Python script for Blender (Scripting > Open, Run Script, or ``blender -P``): an
    animated camera with the clip's sensor and focal length, the scene's resolution and frame
    rate, and the marker as a plane with its picture (``texture``: a file name beside the
    script). Frame index i is Blender frame i + ``first_frame``."""
    keys = []
    angles = []
    for f in _visible(cam):
        Rc, C = _pose_world(f)
        angles.append(euler_xyz(TO_BLENDER @ Rc @ FLIP_YZ))
        keys.append((f.index + first_frame, TO_BLENDER @ C))
    eulers = _unwrapped(angles)
    rows = ",\n".join(f"    ({n}, ({', '.join(map(_num, loc))}), ({', '.join(map(_num, e))}))"
                      for (n, loc), e in zip(keys, eulers))
    w = cam.marker_width
    h = w * cam.marker_size[1] / cam.marker_size[0]
    fps = round(cam.fps) or 1
    title = _safe(name)
    return f'''"""The camera that films {title}, from markeredit. Run it in Blender: it adds the camera
(animated, with the clip's focal length) and the marker as a textured plane, face up on the
ground at the origin, its top edge along +X. Units: the marker is {_num(w)} wide."""
import math
import os

import bpy

FRAMES = [   # (frame, location, rotation_euler XYZ in radians)
{rows}
]
scene = bpy.context.scene
scene.render.resolution_x, scene.render.resolution_y = {cam.width}, {cam.height}
scene.render.resolution_percentage = 100
scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
scene.render.fps, scene.render.fps_base = {fps}, {_num(fps / cam.fps)}
scene.frame_start, scene.frame_end = {first_frame}, {first_frame + max(len(cam.frames) - 1, 0)}

data = bpy.data.cameras.new("{title}_camera")
data.sensor_fit = "HORIZONTAL"
data.sensor_width = {_num(BLENDER_SENSOR_MM)}
data.lens = {_num(cam.focal * BLENDER_SENSOR_MM / cam.width)}
data.shift_x = data.shift_y = 0.0
data.clip_start, data.clip_end = {_num(w / 1000)}, {_num(w * 1000)}
camera = bpy.data.objects.new("{title}_camera", data)
scene.collection.objects.link(camera)
scene.camera = camera
camera.rotation_mode = "XYZ"
for frame, location, rotation in FRAMES:
    camera.location = location
    camera.rotation_euler = rotation
    camera.keyframe_insert("location", frame=frame)
    camera.keyframe_insert("rotation_euler", frame=frame)

mesh = bpy.data.meshes.new("{title}")
mesh.from_pydata([(0, 0, 0), ({_num(w)}, 0, 0), ({_num(w)}, {_num(-h)}, 0), (0, {_num(-h)}, 0)], [], [(3, 2, 1, 0)])
uv = mesh.uv_layers.new(name="UVMap")
for loop, (u, v) in zip(mesh.loops, [(0, 0), (1, 0), (1, 1), (0, 1)]):
    uv.data[loop.index].uv = (u, v)
plane = bpy.data.objects.new("{title}", mesh)
scene.collection.objects.link(plane)
texture = {json.dumps(texture)}
if texture:
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)) if "__file__" in globals() else "", texture)
    if os.path.exists(path):
        material = bpy.data.materials.new("{title}")
        material.use_nodes = True
        image = material.node_tree.nodes.new("ShaderNodeTexImage")
        image.image = bpy.data.images.load(path)
        shader = material.node_tree.nodes["Principled BSDF"]
        material.node_tree.links.new(image.outputs["Color"], shader.inputs["Base Color"])
        mesh.materials.append(material)
'''


def nuke_camera(cam: CameraTrack, name: str = "marker", first_frame: int = 1) -> str:
    """A Nuke ``Camera2`` node (paste it into the node graph, or File > Import Script): its
    translate and rotate keyed per visible frame (index + ``first_frame``), rotation order
    ZXY, focal length and apertures that give the clip's focal length across the format."""
    frames, trans, angles = [], [], []
    for f in _visible(cam):
        Rc, C = _pose_world(f)
        frames.append(f.index + first_frame)
        trans.append(TO_NUKE @ C)
        angles.append(euler_zxy(TO_NUKE @ Rc @ FLIP_YZ))
    rot = np.degrees(_unwrapped(angles))
    trans = np.array(trans).reshape(-1, 3)

    def curve(values: np.ndarray) -> str:
        if not len(frames):
            return "0"
        body = " ".join(f"x{n} {_num(v)}" for n, v in zip(frames, values))
        return f"{{curve {body}}}"

    def knob(values: np.ndarray) -> str:
        return "{" + " ".join(curve(values[:, k]) for k in range(3)) + "}"

    return f"""Camera2 {{
 inputs 0
 translate {knob(trans)}
 rotate {knob(rot)}
 rot_order ZXY
 focal {_num(cam.focal * NUKE_APERTURE_MM / cam.width)}
 haperture {_num(NUKE_APERTURE_MM)}
 vaperture {_num(NUKE_APERTURE_MM * cam.height / cam.width)}
 near {_num(cam.marker_width / 1000)}
 far {_num(cam.marker_width * 1000)}
 name {_safe(name)}_camera
 label "markeredit: marker {_num(cam.marker_width)} wide, face up on the ground plane at the origin"
}}
"""


def ae_camera_jsx(cam: CameraTrack, name: str = "marker", texture: str | None = None) -> str:
    """An ExtendScript for After Effects (File > Scripts > Run Script File): a composition of the
    clip's size, frame rate and length with a 3-D camera keyed per visible frame (comp time
    index / fps) and the marker's picture (``texture``, beside the script) as a 3-D layer at
    the origin, its anchor at its top-left corner: 1 unit = 1 marker pixel."""
    s = cam.marker_size[0] / cam.marker_width      # AE units (marker pixels) per world unit
    times, pos, angles = [], [], []
    for f in _visible(cam):
        Rc, C = _pose_world(f)
        times.append(f.index / cam.fps)
        pos.append(C * s)
        angles.append(euler_ae(Rc))
    orient = np.degrees(_unwrapped(angles))

    def array(rows) -> str:
        return "[" + ", ".join("[" + ", ".join(_num(v) for v in r) + "]" for r in rows) + "]"

    title = _safe(name)
    duration = max(len(cam.frames), 1) / cam.fps
    return f"""// The camera that films {title}, from markeredit. In After Effects: File > Scripts > Run
// Script File. It makes a composition with the camera and the marker as a 3-D layer; put the
// footage in it as a 2-D layer at the bottom to see them over the clip.
(function () {{
    var times = [{", ".join(_num(t) for t in times)}];
    var positions = {array(pos)};
    var orientations = {array(orient)};
    var zoom = {_num(cam.focal)};
    app.beginUndoGroup("markeredit camera {title}");
    var comp = app.project.items.addComp("{title} camera", {cam.width}, {cam.height}, 1, {_num(duration)}, {_num(cam.fps)});
    var texture = {json.dumps(texture)};
    var here = new File($.fileName).parent;
    if (texture && new File(here.fsName + "/" + texture).exists) {{
        var footage = app.project.importFile(new ImportOptions(new File(here.fsName + "/" + texture)));
        var marker = comp.layers.add(footage);
        marker.threeDLayer = true;
        marker.name = "{title}";
        marker.property("ADBE Transform Group").property("ADBE Anchor Point").setValue([0, 0, 0]);
        marker.property("ADBE Transform Group").property("ADBE Position").setValue([0, 0, 0]);
    }}
    var camera = comp.layers.addCamera("{title} camera", [{cam.width / 2}, {cam.height / 2}]);
    camera.autoOrient = AutoOrientType.NO_AUTO_ORIENT;
    var transform = camera.property("ADBE Transform Group");
    camera.property("ADBE Camera Options Group").property("ADBE Camera Zoom").setValue(zoom);
    if (times.length > 0) {{
        transform.property("ADBE Position").setValuesAtTimes(times, positions);
        transform.property("ADBE Orientation").setValuesAtTimes(times, orientations);
    }}
    app.endUndoGroup();
}})();
"""


def camera_files(cam: CameraTrack, name: str, texture: str | None) -> dict[str, str]:
    """Every camera export's text, by kind: "json", "blender", "nuke", "ae"."""
    return {"json": camera_json(cam, name), "blender": blender_script(cam, name, texture),
            "nuke": nuke_camera(cam, name), "ae": ae_camera_jsx(cam, name, texture)}

