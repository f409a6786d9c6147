"""markeredit ar: a 3-D model standing on the marker, drawn through the solved camera."""
from __future__ import annotations

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
from conftest import FRAMES, MH, MW, H, W, assert_clean_error, run_cli

from markeredit.ar import ARConfig, _Light, contact_shadow, draw_model, key_light, marker_light
from markeredit.camera import CameraFrame, CameraTrack, intrinsics, project
from markeredit.model3d import MAX_FACES, default_model, load_model, place
from markeredit.raster import Rasterizer
from nm_core.synth.posters import make_poster

pytest.importorskip("moderngl")


def _can_draw() -> str | None:
    from markeredit.raster import check_gl

    try:
        check_gl()
    except RuntimeError as e:
        return str(e)
    return None


_NO_GL = _can_draw()
pytestmark = pytest.mark.skipif(_NO_GL is not None, reason=f"no OpenGL here: {_NO_GL}")


def _camera(tilt: float = 0.5, distance: float = 2.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K, R, t of a 320x240 camera looking at the centre of a 1 x 0.75 marker from above its
    bottom edge, tilted by ``tilt`` radians."""
    K = intrinsics(300.0, W, H)
    R = cv2.Rodrigues(np.array([-tilt, 0.0, 0.0]))[0]
    centre = np.array([0.5, 0.375, 0.0])
    C = centre + distance * np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    return K, R, -R @ C


def _quad(z: float, colour, x0=0.2, x1=0.8) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two triangles of a square at height -z (world), facing up, in one colour."""
    pos = np.array([[x0, 0.1, z], [x1, 0.1, z], [x1, 0.7, z], [x0, 0.7, z]], np.float32)
    return pos, np.tile([0, 0, -1], (4, 1)).astype(np.float32), np.tile(colour, (4, 1)).astype(np.float32), \
        np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _mesh(*quads):
    from markeredit.model3d import Mesh

    pos, nrm, col, faces, n = [], [], [], [], 0
    for p, nn, c, f in quads:
        pos.append(p), nrm.append(nn), col.append(c), faces.append(f + n)
        n += len(p)
    return Mesh(np.concatenate(pos), np.concatenate(nrm), np.concatenate(col), np.concatenate(faces))


def test_the_raster_puts_vertices_where_the_camera_projects_them_anti_aliased():
    """The rendered box covers exactly the pixels its vertices project to (within half a pixel
    at the silhouette's extremes), and its edges are partly covered pixels, not stairs."""
    mesh = place(default_model(), (1.0, 0.75))
    K, R, t = _camera()
    r = Rasterizer(mesh, (W, H))
    try:
        d = r.draw(K, R, t).full((W, H))
    finally:
        r.release()
    p = project(K, R, t, mesh.positions)
    ys, xs = np.nonzero(d.alpha > 0.5)
    assert abs(xs.min() - p[:, 0].min()) < 1.0 and abs(xs.max() - p[:, 0].max()) < 1.0
    assert abs(ys.min() - p[:, 1].min()) < 1.0 and abs(ys.max() - p[:, 1].max()) < 1.0
    edge = (d.alpha > 0.05) & (d.alpha < 0.95)
    assert edge.sum() > 50, edge.sum()
    assert 0 < d.height[d.alpha > 0.99].max() <= mesh.height + 1e-3


def test_the_nearer_surface_hides_the_farther_whatever_the_order():
    """Depth-tested: a red square above a green one shows red, drawn first or last."""
    K, R, t = _camera(tilt=0.2)
    for quads in ((_quad(-0.3, (1, 0, 0)), _quad(0.0, (0, 1, 0))), (_quad(0.0, (0, 1, 0)), _quad(-0.3, (1, 0, 0)))):
        r = Rasterizer(_mesh(*quads), (W, H))
        try:
            d = r.draw(K, R, t, key=(0, 0, -1)).full((W, H))
        finally:
            r.release()
        c = d.rgb[H // 2, W // 2]
        assert c[0] > 0.9 and c[1] < 0.05, c


def test_the_light_on_the_marker_is_read_and_its_bright_side_leads_the_key():
    rng = np.random.default_rng(0)
    marker = make_poster(rng, 120, 160)
    ys, xs = np.mgrid[0:120, 0:160].astype(np.float32)
    coords = np.stack([xs, ys], -1)
    ramp = 1.0 + 0.3 * (xs / 160 - 0.5)          # brighter towards the marker's right (+X)
    frame = np.clip(marker * np.array([0.6, 0.5, 0.4]) * ramp[..., None], 0, 255).astype(np.uint8)
    gain, slope = marker_light(frame, coords, np.ones((120, 160), bool), marker)
    assert np.allclose(gain, [0.6, 0.5, 0.4], rtol=0.05), gain
    assert slope[0] > 0.2 and abs(slope[1]) < 0.05, slope
    key = key_light(slope)
    assert key[0] > 0.3 and key[2] < 0 and abs(np.linalg.norm(key) - 1) < 1e-9


def test_what_covers_the_marker_hides_the_model_and_the_shadow_falls_where_nothing_does():
    """Where the matte says something covers the marker, the frame shows through the model
    (a hand or a card passing in front); elsewhere the model is drawn as before. The contact
    shadow is darkest under the model and none far from it."""
    mesh = place(default_model(), (1.0, 0.75))
    K, R, t = _camera(tilt=0.9, distance=2.0)
    cam = CameraTrack(W, H, 10.0, K, "given", (MW, MH), 1.0, (CameraFrame(0, True, R, t, 0.0),))
    frame = np.full((H, W, 3), 128, np.uint8)
    covered = np.zeros((H, W), np.float32)
    covered[:, : W // 2] = 1.0                   # the left half of the frame is covered
    r = Rasterizer(mesh, (W, H))
    try:
        bare = r.draw(K, R, t).full((W, H))
        off = ARConfig(shadow=False, motion_blur=False, relight=False)
        open_ = draw_model(frame, r, cam, 0, 0.5, _Light(), np.zeros((H, W), np.float32), None, mesh, off)
        half = draw_model(frame, r, cam, 0, 0.5, _Light(), covered, None, mesh, off)
    finally:
        r.release()
    model = bare.alpha > 0.99
    left, right = model & (covered > 0), model & (covered == 0)
    assert left.sum() > 100 and right.sum() > 100
    assert np.abs(half[left].astype(int) - 128).max() <= 1             # the frame shows through
    assert np.abs(half[right].astype(int) - open_[right]).max() <= 1   # drawn as before
    assert np.abs(open_[left].astype(int) - 128).mean() > 20           # (where it was drawn)
    dark, to_world = contact_shadow(mesh)
    assert dark.max() > 0.5 and dark[0, 0] < 0.01


def test_bad_models_are_one_line_naming_the_file(tmp_path, monkeypatch):
    (tmp_path / "garbage.obj").write_bytes(b"\x00\x01not a model at all\xff" * 10)
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    (tmp_path / "skin.mtl").write_text("newmtl skin\nmap_Kd bad.png\n")
    (tmp_path / "textured.obj").write_text("mtllib skin.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl skin\nf 1 2 3\n")
    (tmp_path / "nomtl.obj").write_text("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    for name, says in (("missing.obj", "no such model file"), ("garbage.obj", "(no faces|not a model that can be read)"),
                       ("points.obj", "no faces"), ("textured.obj", "texture bad.png cannot be read"),
                       ("nomtl.obj", "material file gone.mtl is missing")):
        with pytest.raises(ValueError, match=f"{name}: .*{says}"):
            load_model(tmp_path / name)
    (tmp_path / "ok.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    assert len(load_model(tmp_path / "ok.obj").faces) == 2
    monkeypatch.setattr("markeredit.model3d.MAX_FACES", 1)
    with pytest.raises(ValueError, match="ok.obj: the model has 2 triangles, more than 1"):
        load_model(tmp_path / "ok.obj")
    assert MAX_FACES >= 1_000_000


def _frames(path) -> list[np.ndarray]:
    return [f for f in iio.imiter(path)]


def _box(aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the default box must stand on a marker 1 wide and ``aspect`` tall, written out here
    (not from ``model3d.place``): 0.4 wide and deep at the marker's centre, 0.24 tall (up is -Z);
    its 8 corners, and the 4 of its flat top inside the bevel."""
    x0, x1, y0, y1 = 0.3, 0.7, aspect / 2 - 0.2, aspect / 2 + 0.2
    corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (0.0, -0.24)])
    b = 0.032
    top = np.array([[x0 + b, y0 + b, -0.24], [x1 - b, y0 + b, -0.24], [x1 - b, y1 - b, -0.24], [x0 + b, y1 - b, -0.24]])
    return corners, top


def test_ar_stands_the_model_on_the_marker_in_every_frame(posed_clip, tmp_path):
    """Through the render's true camera: the frame changes over the box's silhouette and not
    away from it, the box's top (orange) faces up where the true camera sees it, and the output
    keeps the clip's frames, size and sound."""
    from markeredit.video import probe

    d, path = posed_clip
    out = tmp_path / "ar.mp4"
    r = run_cli("markeredit", "ar", d / "clip.mp4", "--marker", d / "marker.png", "-o", out, "--method", "sift-h",
                "--quiet")
    assert r.returncode == 0, r.stderr
    assert "model drawn in 16 of 16 frames" in r.stdout
    info = probe(out)
    assert (info.frames, info.width, info.height, info.audio) == (FRAMES, W, H, True)
    corners, top = _box(MH / MW)
    for k, (before, after) in enumerate(zip(_frames(d / "clip.mp4"), _frames(out))):
        hull = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(project(path.K, path.R[k], path.t[k], corners).round().astype(np.int32)), 1)
        changed = np.abs(after.astype(int) - before.astype(int)).max(-1) > 40
        inside = cv2.erode(hull, np.ones((5, 5), np.uint8)).astype(bool)
        near = cv2.dilate(hull, np.ones((9, 9), np.uint8)).astype(bool)
        assert changed[inside].mean() > 0.9, (k, changed[inside].mean())
        assert changed[~near].sum() < 0.02 * hull.sum(), (k, changed[~near].sum())
        face = np.zeros((H, W), np.uint8)
        q = project(path.K, path.R[k], path.t[k], top)
        cv2.fillConvexPoly(face, q.round().astype(np.int32), 1)
        face = cv2.erode(face, np.ones((3, 3), np.uint8)).astype(bool)
        rgb = after[face].astype(int)
        orange = (rgb[:, 0] > 150) & (rgb[:, 0] - rgb[:, 2] > 80)
        assert orange.mean() > 0.9, (k, orange.mean())
        ys, xs = np.nonzero(face)
        drawn = np.argwhere((after[..., 0].astype(int) > 150) & (after[..., 0].astype(int) - after[..., 2] > 80)
                            & changed & cv2.dilate(face.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool))
        assert np.abs(drawn.mean(0) - [ys.mean(), xs.mean()]).max() < 1.5, (k, drawn.mean(0), ys.mean(), xs.mean())


@pytest.mark.parametrize("args, says", [
    (["--model", "nowhere.glb"], "nowhere.glb: no such model file"),
    (["--model", "garbage.glb"], "garbage.glb: not a model that can be read"),
    (["--model", "points.obj"], "points.obj: the model has no faces"),
    (["--offset", "1,2"], "expected X,Y,Z"),
    (["--scale", "-2"], "expected a positive number"),
    (["--focal-mm", "35"], "--focal-mm and --sensor-mm go together"),
])
@pytest.mark.long
def test_ar_refuses_bad_options_in_one_line(posed_clip, tmp_path, args, says):
    d, _ = posed_clip
    (tmp_path / "garbage.glb").write_bytes(b"glTF" + bytes(range(256)) * 4)
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    r = run_cli("markeredit", "ar", d / "clip.mp4", "--marker", d / "marker.png", "-o", tmp_path / "o.mp4",
                "--quiet", *args, cwd=tmp_path)
    assert r.returncode != 0 and says in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) <= 2   # (a usage line)
    assert not (tmp_path / "o.mp4").exists()


def test_ar_takes_one_marker(posed_clip, tmp_path):
    d, _ = posed_clip
    r = run_cli("markeredit", "ar", d / "clip.mp4", "--marker", d / "marker.png", "--marker", d / "marker.png",
                "-o", tmp_path / "o.mp4", "--quiet")
    assert_clean_error(r, "one marker")


def test_the_light_is_filtered_and_the_shutter_spans_the_frame_s_motion():
    """A light reading moves the model's light part of the way (a misreading is damped, a
    steady change arrives in a few frames), and a fast move is drawn over several poses of the
    open shutter, centred on the frame's own; a still camera needs one."""
    from markeredit.ar import LIGHT_MEMORY, shutter_poses

    light = _Light()
    light.update((np.array([0.5, 0.5, 0.5]), np.zeros(2)))
    assert np.allclose(light.gain, 0.5)                     # the first reading is taken as it is
    light.update((np.array([1.0, 1.0, 1.0]), np.zeros(2)))
    assert np.allclose(light.gain, 0.5 + LIGHT_MEMORY * 0.5)
    for _ in range(10):
        light.update((np.array([1.0, 1.0, 1.0]), np.zeros(2)))
    assert np.allclose(light.gain, 1.0, atol=0.01)     # within a dozen frames
    K, R, t = _camera()
    still = tuple(CameraFrame(k, True, R, t, 0.0) for k in range(3))
    assert len(shutter_poses(still, 1, 0.5, K, np.array([0.5, 0.375, 0.0]))) == 1
    moving = tuple(CameraFrame(k, True, R, t + np.array([0.05 * k, 0, 0]), 0.0) for k in range(3))
    poses = shutter_poses(moving, 1, 0.5, K, np.array([0.5, 0.375, 0.0]))
    assert len(poses) > 2
    assert np.allclose(np.mean([p[1] for p in poses], axis=0), moving[1].t, atol=1e-9)
    assert np.ptp([p[1][0] for p in poses]) == pytest.approx(0.5 * 0.05, rel=1e-6)   # half the frame's move


def test_an_occluder_s_matte_in_pieces_hides_the_model_as_one_piece():
    """The matte of a card can come with holes and bites; the model must not show through them
    as fragments. Holes are filled and near pieces joined; what is far apart stays apart, and a
    blob that reaches the region's edge leaves the marker beside it uncovered."""
    from markeredit.ar import whole

    m = np.zeros((200, 300), np.float32)
    m[40:160, 40:140] = 1.0
    m[80:120, 80:100] = 0.0          # a hole in the card's matte
    m[40:160, 144:170] = 1.0         # a piece of it, 4 px off
    m[40:160, 260:300] = 1.0         # another occluder at the region's edge, far away
    w = whole(m)
    assert w[100, 90] == 1.0 and w[100, 142] == 1.0
    assert w[100, 220] == 0.0 and w[10, 10] == 0.0 and w[100, 250] == 0.0
    assert np.array_equal(whole(np.zeros((50, 50), np.float32)), np.zeros((50, 50), np.float32))
