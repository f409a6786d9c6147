"""The camera solved from a marker's track (markeredit.camera) and its exports to 3-D apps,
checked against the truth of rendered camera paths and through readers written from each
app's own conventions (tests/apps.py)."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from apps import ae_corners, blender_corners, nuke_corners, run_jsx
from conftest import run_cli

from markeredit.camera import (CameraConfig, Sighting, focal_from_fov, intrinsics, pose_from_homography,
                               project, solve_camera)
from nm_core.synth.camera_path import CameraPathConfig, camera_path

from conftest import FOCAL, FPS, FRAMES, H, MH, MW, W


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(np.linalg.norm(cv2.Rodrigues(a @ b.T)[0]))


def _sightings(path, marker_size, noise, rng) -> list[Sighting]:
    """Each frame's view of the marker: a grid of its points through the true homography, with
    noise, and the homography fitted to them."""
    wm, hm = marker_size
    g = np.stack(np.meshgrid(np.linspace(0, wm - 1, 12), np.linspace(0, hm - 1, 9)), -1).reshape(-1, 2)
    out = []
    for k in range(len(path.R)):
        Hk = path.homography(k, marker_size)
        p = np.c_[g, np.ones(len(g))] @ Hk.T
        x = p[:, :2] / p[:, 2:] + rng.normal(0, noise, (len(g), 2))
        out.append(Sighting(k, cv2.findHomography(g, x)[0], g, x))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_focal_length_and_the_poses_are_told_from_the_views(seed):
    """From 40 noisy views of a marker filmed in perspective: the focal length within 1%, each
    frame's rotation within a tenth of a degree, the marker's corners within 0.4 px."""
    rng = np.random.default_rng(seed)
    path = camera_path(seed, 0.75, CameraPathConfig(frames=40, size=(640, 480), tilt=45))
    cam = solve_camera(_sightings(path, (400, 300), 0.3, rng), 640, 480, 30.0, (400, 300))
    assert cam.focal_source == "estimated"
    assert abs(cam.focal / path.K[0, 0] - 1) < 0.01, (cam.focal, path.K[0, 0])
    rot = [_rotation_deg(f.R, R) for f, R in zip(cam.frames, path.R)]
    assert np.median(rot) < 0.1, rot
    X = cam.corners()
    reproj = [np.abs(cam.project(f, X) - project(path.K, R, t, X)).max() for f, R, t in zip(cam.frames, path.R, path.t)]
    assert max(reproj) < 0.4 and np.sqrt(np.mean(np.square(reproj))) < 0.2, reproj


def test_a_marker_facing_the_camera_gets_the_default_field_of_view():
    """Seen face on, the views cannot tell the focal length (any focal length fits, with the
    marker nearer or further): the camera says so and takes the default field of view, and a
    given focal length is kept as it is."""
    rng = np.random.default_rng(5)
    path = camera_path(5, 0.75, CameraPathConfig(frames=30, size=(640, 480), tilt=0.5, roll=2))
    views = _sightings(path, (400, 300), 0.3, rng)
    cam = solve_camera(views, 640, 480, 30.0, (400, 300))
    assert cam.focal_source == "default" and cam.focal == pytest.approx(focal_from_fov(60, 640))
    given = solve_camera(views, 640, 480, 30.0, (400, 300), CameraConfig(focal=900.0))
    assert given.focal_source == "given" and given.focal == 900.0


def test_the_pose_filter_takes_out_noise_without_lag():
    """A camera turning steadily and faster: the filtered rotations are closer to the truth
    than each frame's own fit, and lag behind it by no more than a fraction of the noise."""
    rng = np.random.default_rng(3)
    path = camera_path(3, 0.75, CameraPathConfig(frames=40, size=(640, 480), tilt=40, speed=2.0))
    views = _sightings(path, (400, 300), 1.0, rng)
    K = intrinsics(path.K[0, 0], 640, 480)
    raw = solve_camera(views, 640, 480, 30.0, (400, 300), CameraConfig(focal=K[0, 0], smooth=False))
    smooth = solve_camera(views, 640, 480, 30.0, (400, 300), CameraConfig(focal=K[0, 0]))
    err_raw = [_rotation_deg(f.R, R) for f, R in zip(raw.frames, path.R)]
    err_smooth = [_rotation_deg(f.R, R) for f, R in zip(smooth.frames, path.R)]
    assert np.mean(err_smooth) < 0.8 * np.mean(err_raw), (np.mean(err_smooth), np.mean(err_raw))
    # lag: the filtered rotation's error along the direction the camera turns, on average
    along = []
    for k in range(1, len(path.R) - 1):
        turn = cv2.Rodrigues(path.R[k + 1] @ path.R[k - 1].T)[0].ravel()
        err = cv2.Rodrigues(smooth.frames[k].R @ path.R[k].T)[0].ravel()
        along.append(err @ turn / np.linalg.norm(turn))
    assert abs(math.degrees(np.mean(along))) < 0.25 * np.mean(err_raw), np.mean(along)


def test_the_pose_of_a_homography_puts_the_marker_in_front():
    K = intrinsics(500.0, 640, 480)
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    t = np.array([-0.4, -0.3, 2.0])
    Hw = K @ np.c_[R[:, :2], t]
    for scale in (1.0, -3.0):        # a homography is known up to its scale, sign included
        R2, t2 = pose_from_homography(Hw * scale, K)
        assert np.allclose(R2, R, atol=1e-9) and np.allclose(t2, t, atol=1e-9)


# ------------------------------------------------------------------------------- the command

@pytest.fixture(scope="module")
def exported(posed_clip, tmp_path_factory):
    d, _ = posed_clip
    out = tmp_path_factory.mktemp("camera") / "track.json"
    r = run_cli("markeredit", "track", d / "clip.mp4", "--marker", d / "marker.png", "-o", out,
                "--export", "camera", "--method", "sift-h", "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stderr == "", r.stderr
    return out


def _tracked(track: str) -> dict[int, np.ndarray]:
    frames = json.loads(open(track).read())["tracks"][0]["frames"]
    return {f["index"]: np.array(f["corners"]) for f in frames if f["visible"]}


def test_track_exports_the_camera_for_every_app(exported):
    """--export camera writes the camera file and a script or node per app, with the marker's
    picture beside them. Each app, reading its file by its own conventions, draws the marker's
    corners where the camera file puts them (within 0.01 px), and that is where the track has
    them: within 1.5 px on this small clip, whose track is itself that far from the truth
    (benchmarks/camera_solve.py measures the gap on larger renders)."""
    names = sorted(p.name for p in exported.parent.iterdir())
    assert names == ["track.camera.json", "track.json", "track_camera.jsx", "track_camera.nk",
                     "track_camera_blender.py", "track_camera_marker.png"]
    tracked = _tracked(exported)
    assert len(tracked) == FRAMES
    cam = json.loads(exported.with_name("track.camera.json").read_text())
    assert (cam["width"], cam["height"], cam["fps"], cam["marker_size"]) == (W, H, FPS, [MW, MH])
    K = np.array(cam["K"])
    h = MH / MW
    X = np.array([[0, 0, 0], [1, 0, 0], [1, h, 0], [0, h, 0]], np.float64)
    drawn = {}
    for f in cam["frames"]:
        assert f["visible"] and f["K"] == cam["K"] and f["rmse"] < 0.5
        p = (X @ np.array(f["R"]).T + f["t"]) @ K.T
        drawn[f["index"]] = p[:, :2] / p[:, 2:]
    readers = {"json": drawn,
               "blender": {n - 1: c for n, c in blender_corners(exported.with_name("track_camera_blender.py")).items()},
               "nuke": {n - 1: c for n, c in nuke_corners(exported.with_name("track_camera.nk").read_text(),
                                                        X @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]).T,
                                                        W, H).items()}}
    calls = run_jsx(exported.with_name("track_camera.jsx"))
    if calls is not None:       # node runs the After Effects script
        assert calls["comps"][0]["width"] == W and calls["comps"][0]["fps"] == FPS
        readers["ae"] = ae_corners(calls, (MW, MH))
    assert max(np.linalg.norm(drawn[i] - tracked[i], axis=1).max() for i in tracked) < 1.5
    for app, corners in readers.items():
        assert sorted(corners) == sorted(tracked), app
        worst = max(np.linalg.norm(corners[i] - drawn[i], axis=1).max() for i in tracked)
        assert worst < 0.01, (app, worst)


def test_the_exported_camera_is_the_true_one(exported, posed_clip):
    """Against the render's truth: the focal length within 2%, each frame's rotation within
    1 degree and the camera's position within 2% of its distance to the poster (the track of
    this 320x240 clip is up to 1.3 px off the truth)."""
    _, path = posed_clip
    cam = json.loads(exported.with_name("track.camera.json").read_text())
    assert cam["focal_source"] == "estimated"
    assert abs(cam["K"][0][0] / FOCAL - 1) < 0.02, cam["K"][0][0]
    centre = np.array([0.5, MH / MW / 2, 0])
    for f, R0, t0 in zip(cam["frames"], path.R, path.t):
        R, t = np.array(f["R"]), np.array(f["t"])
        assert _rotation_deg(R, R0) < 1.0
        C, C0 = -R.T @ t, -R0.T @ t0
        assert np.linalg.norm(C - C0) < 0.02 * np.linalg.norm(C0 - centre)


@pytest.mark.long
def test_a_given_focal_length_is_the_camera_s(posed_clip, tmp_path):
    d, _ = posed_clip
    for args, focal in ((["--focal", "400"], 400.0), (["--focal-mm", "35", "--sensor-mm", "28"], 35 / 28 * W)):
        out = tmp_path / f"t{len(args)}.json"
        r = run_cli("markeredit", "track", d / "clip.mp4", "--marker", d / "marker.png", "-o", out,
                    "--export", "camera", "--method", "sift-h", "--quiet", "--marker-width", "0.3", *args)
        assert r.returncode == 0, r.stderr
        cam = json.loads(out.with_name(out.stem + ".camera.json").read_text())
        assert cam["focal_source"] == "given" and cam["K"][0][0] == pytest.approx(focal)
        assert cam["marker_width"] == 0.3


@pytest.mark.long
@pytest.mark.parametrize("args, code, says", [
    (["--export", "camera", "--focal-mm", "35"], 1, "--focal-mm and --sensor-mm go together"),
    (["--export", "camera", "--focal", "300", "--focal-mm", "35", "--sensor-mm", "36"], 1, "not both"),
    (["--focal", "300"], 1, "are for --export camera"),
    (["--export", "camera", "--focal", "0"], 2, "expected a positive number"),
    (["--export", "camera", "--marker-width", "-1"], 2, "expected a positive number"),
])
def test_camera_options_that_do_not_fit_are_one_line(posed_clip, tmp_path, args, code, says):
    d, _ = posed_clip
    r = run_cli("markeredit", "track", d / "clip.mp4", "--marker", d / "marker.png", "-o", tmp_path / "t.json",
                "--quiet", *args)
    assert r.returncode == code and says in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) <= 2 and "Traceback" not in r.stderr   # usage line + error
    assert list(tmp_path.iterdir()) == []


def test_insert_ad_has_no_camera_export(posed_clip, tmp_path):
    d, _ = posed_clip
    r = run_cli("markeredit", "insert-ad", d / "clip.mp4", "--marker", d / "marker.png", "--ad", d / "marker.png",
                "-o", tmp_path / "o.mp4", "--export", "camera", "--quiet")
    assert r.returncode == 2 and "invalid choice: 'camera'" in r.stderr, r.stderr
