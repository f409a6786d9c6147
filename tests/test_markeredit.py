import csv
import json

import cv2
import imageio_ffmpeg
import numpy as np
import pytest

from conftest import assert_clean_error, run_cli
from nm_core.images import save_image
from nm_core.synth.posters import make_poster
from markeredit.track import marker_corners


def shifted(t: int) -> np.ndarray:
    return np.array([[0.5, 0.02, 40.0 + 3 * t], [-0.02, 0.5, 30.0 + t], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A 12-frame 320x240 video of a poster sliding over a static background."""
    d = tmp_path_factory.mktemp("clip")
    rng = np.random.default_rng(0)
    marker = make_poster(rng, 240, 320)
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(1), 240, 320), (0, 0), 5)
    save_image(d / "marker.png", marker)
    w = imageio_ffmpeg.write_frames(str(d / "clip.mp4"), (320, 240), fps=10, quality=9,
                                    macro_block_size=1, ffmpeg_log_level="error")
    w.send(None)
    for t in range(12):
        warped = cv2.warpPerspective(marker, shifted(t), (320, 240))
        mask = cv2.warpPerspective(np.ones((240, 320), np.uint8), shifted(t), (320, 240)) > 0
        frame = bg.copy()
        frame[mask] = warped[mask]
        w.send(np.ascontiguousarray(frame))
    w.close()
    return d


def test_track_writes_json_and_csv_that_follow_the_marker(clip, tmp_path):
    out, pins = tmp_path / "t.json", tmp_path / "t.csv"
    r = run_cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png",
                "-o", out, "--csv", pins, "--quiet")
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert len(data["frames"]) == 12 and data["fps"] == 10
    for f in data["frames"]:
        assert f["visible"]
        truth = marker_corners(shifted(f["index"]), 240, 320)
        assert np.abs(np.array(f["corners"]) - truth).max() < 2.0
    rows = list(csv.DictReader(pins.open()))
    assert len(rows) == 12 and abs(float(rows[5]["x_tl"]) - data["frames"][5]["corners"][0][0]) < 1e-2


def test_track_marker_never_visible(clip, tmp_path):
    flat = np.full((60, 80, 3), 90, np.uint8)
    save_image(tmp_path / "flat.png", flat)
    r = run_cli("markeredit", "track", clip / "clip.mp4", "--marker", tmp_path / "flat.png",
                "-o", tmp_path / "t.json", "--quiet")
    assert r.returncode == 3 and "not found in any frame" in r.stderr
    assert not any(f["visible"] for f in json.loads((tmp_path / "t.json").read_text())["frames"])


def test_track_bad_inputs(clip, tmp_path):
    txt = tmp_path / "notes.mp4"
    txt.write_text("not a video")
    assert_clean_error(run_cli("markeredit", "track", txt, "--marker", clip / "marker.png",
                               "-o", tmp_path / "t.json"), "notes.mp4", "not a readable video")
    assert_clean_error(run_cli("markeredit", "track", tmp_path / "none.mp4", "--marker",
                               clip / "marker.png", "-o", tmp_path / "t.json"), "no such file")
    assert_clean_error(run_cli("markeredit", "track", clip / "clip.mp4", "--marker", txt,
                               "-o", tmp_path / "t.json"), "not a readable image")
    before = (clip / "clip.mp4").read_bytes()
    assert_clean_error(run_cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png",
                               "-o", clip / "clip.mp4", "--overwrite"), "same file as the input")
    assert (clip / "clip.mp4").read_bytes() == before
    assert not (tmp_path / "t.json").exists()
