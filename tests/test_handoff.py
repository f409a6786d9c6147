"""The exports of the commands, read back as a compositing app would: the corner pins give the
track's corners, and an STMap warps an ad, by plain OpenCV, exactly as insert-ad places it
(the conventions: y flip, pixel centres, normalisation)."""
import json

import cv2
import numpy as np
import pytest

from conftest import assert_clean_error, run_cli
from nm_core.images import save_image
from nm_core.synth.flyingmarkers import render
from nm_core.synth.posters import make_poster
from nm_core.synth.warps import TPS, Warp

W, H, MH, MW, N = 320, 240, 100, 130, 8


def pose(t: float) -> np.ndarray:
    a, s = 0.02 * t, 1.25          # shown a little larger than printed: no minification filter
    return np.array([[s * np.cos(a), -s * np.sin(a), 70.0 + 4 * t], [s * np.sin(a), s * np.cos(a), 50.0 + 2 * t],
                     [0.0, 0.0, 1.0]])


def bend(t: float) -> TPS:
    g = np.linspace(-1, 1, 3)
    src = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    dst = src.copy()
    dst[[1, 4, 7], 0] += 0.08 * np.sin(0.6 * t + 0.5)
    dst[[3, 4, 5], 1] += 0.06 * np.cos(0.5 * t)
    return TPS.fit(src, dst)


def _film(d, bent: bool):
    """A print moving over a background (bending where ``bent``): the clip, the marker and an ad."""
    from markeredit.video import VideoWriter

    poster = make_poster(np.random.default_rng(5), MH, MW)
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(6), H, W), (0, 0), 3)
    w = VideoWriter(d / "clip.mp4", W, H, 10, crf=8)
    for i in range(N):
        w.write(render(poster, bg, Warp(pose(i), (MH, MW), bend(i) if bent else None, "tps"))[0])
    w.close()
    save_image(d / "poster.png", poster)
    ad = make_poster(np.random.default_rng(7), MH, MW)      # the marker's size: no resampling to fit
    save_image(d / "ad.png", ad)
    return d, poster, ad


@pytest.fixture(scope="module")
def bent(tmp_path_factory):
    return _film(tmp_path_factory.mktemp("bent"), bent=True)


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    return _film(tmp_path_factory.mktemp("flat"), bent=False)


def _plain_insert(clip, poster, ad, out, monkeypatch, exports, planar=False) -> list[np.ndarray]:
    """insert-ad with none of the effects (light, matte, blur, grain): the frames it writes."""
    from markeredit.options import RenderOptions
    from markeredit.pipeline import insert_ad
    from markeredit.video import VideoWriter
    from nm_core import load_matcher

    drawn, write = [], VideoWriter.write
    monkeypatch.setattr(VideoWriter, "write", lambda self, f: (drawn.append(f.copy()), write(self, f))[1])
    plain = RenderOptions(planar=planar, relight=False, occlusion=False, motion_blur=False, grain=False)
    insert_ad(clip, [poster], [ad], out, load_matcher("sift-h+flow"), render=plain, exports=exports)
    return drawn


def test_the_corner_pins_read_back_to_the_track(bent, tmp_path):
    from markeredit.exports import read_ae_corner_pin, read_nuke_corner_pin

    d, _, _ = bent
    r = run_cli("markeredit", "track", d / "clip.mp4", "--marker", d / "poster.png", "-o", tmp_path / "t.json",
                "--export", "ae", "--export", "nuke", "--export", "stmap", "--quiet")
    assert r.returncode == 0, r.stderr
    frames = json.loads((tmp_path / "t.json").read_text())["tracks"][0]["frames"]
    corners = {f["index"]: np.array(f["corners"]) for f in frames if f["visible"]}
    assert len(corners) == N
    ae = read_ae_corner_pin((tmp_path / "t_ae.txt").read_text())
    nk = read_nuke_corner_pin((tmp_path / "t.nk").read_text(), H)
    for got in (ae, nk):
        assert sorted(got) == sorted(corners)
        assert max(np.abs(got[i] - corners[i]).max() for i in corners) < 0.01
    assert len(list(tmp_path.glob("t_stmap.*"))) == N
    assert "t_ae.jsx" in {p.name for p in tmp_path.iterdir()}


def _remap_through(stmap: np.ndarray, ad: np.ndarray) -> np.ndarray:
    """What a compositing app does with an STMap (Nuke's convention: s, t in [0, 1] of the
    source's width and height, t = 0 at the bottom, pixel centres at half pixels)."""
    hm, wm = ad.shape[:2]
    x = stmap[..., 0] * wm - 0.5
    y = (1 - stmap[..., 1]) * hm - 0.5
    return cv2.remap(ad.astype(np.float32), x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


@pytest.mark.parametrize("kind", ["exr", "png"])
def test_an_stmap_warps_the_ad_exactly_as_insert_ad_draws_it(bent, tmp_path, monkeypatch, kind):
    import markeredit.exports as exports
    from markeredit.video import read_frames

    if kind == "exr" and exports.exr_writer() is None:
        pytest.skip("no EXR writer here (pip install OpenEXR)")
    if kind == "png":
        monkeypatch.setattr(exports, "exr_writer", lambda: None)
    d, poster, ad = bent
    drawn = _plain_insert(d / "clip.mp4", poster, ad, tmp_path / "out.mp4", monkeypatch, ("stmap",))
    maps = sorted(tmp_path.glob(f"out_stmap.*.{kind}"))
    assert len(maps) == len(drawn) == N
    checked = 0
    for frame, out, path in zip(read_frames(d / "clip.mp4"), drawn, maps):
        if kind == "exr":
            stmap = exports.read_exr(path)
        else:  # a 16-bit RGBA PNG, read as any app would
            bgra = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            stmap = bgra[..., [2, 1, 0, 3]].astype(np.float64) / 65535
        alpha = stmap[..., 3:4]
        mine = frame * (1 - alpha) + _remap_through(stmap, ad) * alpha
        inner = (alpha[..., 0] == 0) | (alpha[..., 0] == 1)       # not the outline's anti-aliased pixels
        err = np.abs(np.clip(mine + 0.5, 0, 255).astype(np.int16) - out.astype(np.int16)).max(-1)
        assert (alpha[..., 0] == 1).sum() > 0.6 * MH * MW * 1.25 ** 2    # the ad covers the surface
        # 16-bit PNG holds coordinates to 0.008 marker px: at the sharpest edges of the print that
        # is a level or two, on a few pixels
        assert (err[inner] <= 1).mean() >= (1.0 if kind == "exr" else 0.995), np.sort(err[inner])[-20:]
        checked += 1
    assert checked == N


def _ae_pins(text: str) -> dict[int, np.ndarray]:
    """The Corner Pin keys of After Effects keyframe text, read as AE does: per section (Upper
    Left, Upper Right, Lower Left, Lower Right), rows of frame, x, y in AE's pixels (0, 0 the
    top-left corner of the top-left pixel)."""
    order = {"Upper Left": 0, "Upper Right": 1, "Lower Right": 2, "Lower Left": 3}
    pins: dict[int, np.ndarray] = {}
    corner = None
    for line in text.splitlines():
        cells = [c for c in line.split("\t") if c]
        if line.startswith("Effects") and len(cells) >= 3:
            corner = order[cells[2].split(" #")[0]]
        elif corner is not None and len(cells) == 3 and cells[0].isdigit():
            pins.setdefault(int(cells[0]), np.zeros((4, 2)))[corner] = [float(cells[1]), float(cells[2])]
    return pins


def test_a_corner_pin_warps_the_ad_exactly_as_insert_ad_draws_a_flat_one(flat, tmp_path, monkeypatch):
    from markeredit.video import read_frames

    d, poster, ad = flat
    drawn = _plain_insert(d / "clip.mp4", poster, ad, tmp_path / "out.mp4", monkeypatch, ("ae",), planar=True)
    pins = _ae_pins((tmp_path / "out_ae.txt").read_text())
    assert sorted(pins) == list(range(N))
    # the ad's own corners in AE's pixels, pinned where AE puts them
    own = np.float32([[0, 0], [MW, 0], [MW, MH], [0, MH]])
    for i, (frame, out) in enumerate(zip(read_frames(d / "clip.mp4"), drawn)):
        Hae = cv2.getPerspectiveTransform(own, pins[i].astype(np.float32))
        # OpenCV's pixel centres sit at integers, AE's at halves
        shift = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
        Hcv = np.linalg.inv(shift) @ Hae @ shift
        warped = cv2.warpPerspective(ad.astype(np.float32), Hcv, (W, H), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        inside = cv2.warpPerspective(np.ones((MH, MW), np.float32), Hcv, (W, H), flags=cv2.INTER_NEAREST)
        # away from the outline (where the insert's edge is anti-aliased)
        core = cv2.erode(inside, np.ones((3, 3), np.uint8)) > 0
        outside = cv2.dilate(inside, np.ones((3, 3), np.uint8)) == 0
        err = np.abs(np.clip(warped + 0.5, 0, 255).astype(np.int16) - out.astype(np.int16)).max(-1)
        assert core.sum() > 0.8 * MH * MW * 1.25 ** 2
        assert (err[core] <= 1).mean() >= 0.999, np.sort(err[core])[-10:]
        assert (out[outside] == frame[outside]).all()


def test_an_unknown_export_or_one_over_an_input_is_refused(bent, tmp_path):
    d, _, _ = bent
    r = run_cli("markeredit", "track", d / "clip.mp4", "--marker", d / "poster.png", "-o", tmp_path / "t.json",
                "--export", "fusion")
    assert r.returncode != 0 and "fusion" in r.stderr
    (tmp_path / "poster_ae.txt").write_text("mine")
    r = run_cli("markeredit", "track", d / "clip.mp4", "--marker", d / "poster.png", "-o", tmp_path / "poster.json",
                "--export", "ae", "--quiet")
    assert_clean_error(r, "poster_ae.txt")
    assert (tmp_path / "poster_ae.txt").read_text() == "mine" and not (tmp_path / "poster.json").exists()


@pytest.mark.long
def test_the_report_shows_the_frames_that_deserve_a_look(tmp_path):
    """The worst frames the report shows are those a user would want to see: the one where the
    marker was lost, and the jolt, not simply the first few."""
    import re

    from markeredit.video import VideoWriter

    poster = make_poster(np.random.default_rng(5), MH, MW)
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(6), H, W), (0, 0), 3)
    w = VideoWriter(tmp_path / "clip.mp4", W, H, 10, crf=8)
    n, jolt, gone = 16, 9, 13
    for i in range(n):
        Hm = pose(i)
        if i == jolt:                      # the camera knocked for one frame
            Hm = np.array([[1, 0, 30.0], [0, 1, -18.0], [0, 0, 1]]) @ Hm
        w.write(bg if i == gone else render(poster, bg, Warp(Hm, (MH, MW), None, "tps"))[0])
    w.close()
    save_image(tmp_path / "poster.png", poster)
    r = run_cli("markeredit", "track", tmp_path / "clip.mp4", "--marker", tmp_path / "poster.png",
                "-o", tmp_path / "t.json", "--report", tmp_path / "report.html", "--quiet")
    assert r.returncode == 0, r.stderr
    page = (tmp_path / "report.html").read_text()
    shown = {int(f) for f in re.findall(r"<figcaption>frame (\d+)</figcaption>", page)}
    assert len(shown) == 6 and gone in shown and jolt in shown, shown
    assert "http://" not in page and "https://" not in page
