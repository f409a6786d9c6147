"""The options on the command line do what they say: --fit, --planar, --grain and --region
of markeredit, and --resume, --init, --stop-after and --sfm of nm_core train (a real
``kill -9`` included)."""
import json
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import torch

from conftest import run_cli
from nm_core.images import load_image, save_image
from nm_core.metrics import masked_psnr
from test_markeredit import BG, clip, render, shifted  # noqa: F401  (clip: the shared fixture)


def marker_region(t: int, y0: int, y1: int, x0: int = 0, x1: int = 320, erode: int = 5) -> np.ndarray:
    """Frame pixels of marker rows y0..y1 and columns x0..x1 at pose t, eroded."""
    m = np.zeros((240, 320), np.uint8)
    m[y0:y1, x0:x1] = 1
    w = cv2.warpPerspective(m, shifted(t), (320, 240), flags=cv2.INTER_NEAREST)
    return cv2.erode(w, np.ones((erode, erode), np.uint8)).astype(bool)


def insert(clip, photo, tmp_path, name, *opts):  # noqa: F811
    out = tmp_path / f"{name}.png"
    r = run_cli("markeredit", "insert-ad", photo, "--marker", clip / "marker.png", "--ad", tmp_path / "ad.png",
                "-o", out, "--relight", "off", "--occlusion", "off", *opts, "--quiet")
    assert r.returncode == 0, r.stderr
    return load_image(out)


def test_fit_contain_shows_the_marker_in_the_bars_and_cover_crops(clip, tmp_path):  # noqa: F811
    photo = render(load_image(clip / "marker.png"), BG, 3)
    save_image(tmp_path / "photo.png", photo)
    wide = cv2.resize(load_image(clip / "ad.png"), (320, 120), interpolation=cv2.INTER_AREA)   # 8:3
    save_image(tmp_path / "ad.png", wide)
    outs = {fit: insert(clip, tmp_path / "photo.png", tmp_path, fit, "--fit", fit)
            for fit in ("stretch", "contain", "cover")}
    bar, middle = marker_region(3, 8, 52), marker_region(3, 70, 170)
    same = lambda a, b, m: masked_psnr(a, b, m)
    # contain: the ad's 320x120 fills the middle rows; the bars keep the marker
    assert same(outs["contain"], photo, bar) > 35
    assert same(outs["stretch"], photo, bar) < 20 and same(outs["cover"], photo, bar) < 20
    assert same(outs["contain"], photo, middle) < 20
    # cover fills the marker with the ad's centre at twice the scale: not the stretched ad
    assert same(outs["cover"], outs["stretch"], middle) < 22
    twin = render(cv2.resize(wide, (320, 240), interpolation=cv2.INTER_CUBIC), BG, 3)
    assert same(outs["stretch"], twin, marker_region(3, 0, 240)) > 28


def test_grain_adds_the_frames_noise_to_the_ad(clip, tmp_path):  # noqa: F811
    rng = np.random.default_rng(3)
    clean = render(load_image(clip / "marker.png"), BG, 3).astype(np.float32)
    noisy = np.clip(clean + rng.normal(0, 8, clean.shape), 0, 255).astype(np.uint8)
    save_image(tmp_path / "noisy.png", noisy)
    save_image(tmp_path / "ad.png", cv2.GaussianBlur(load_image(clip / "ad.png"), (0, 0), 3))   # smooth
    on = insert(clip, tmp_path / "noisy.png", tmp_path, "on", "--grain", "on")
    off = insert(clip, tmp_path / "noisy.png", tmp_path, "off", "--grain", "off")
    inner = marker_region(3, 20, 220, 20, 300, erode=9)
    hf = lambda im: float(np.std(cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32),
                                               cv2.CV_32F)[inner]))
    noise = 8 * np.sqrt(20)                 # the Laplacian's spread of white noise of sigma 8
    off, on = hf(off), hf(on)
    assert on > 0.6 * noise and on > 2.5 * off, (on, off)   # the smooth ad, with the frame's noise


@pytest.mark.long
def test_planar_follows_the_homography_only(clip, tmp_path):  # noqa: F811
    """A poster with a bend: the default follows it, --planar does not."""
    yy, xx = np.mgrid[0:240, 0:320].astype(np.float32)
    bend = (8.0 * np.sin(xx / 320 * 2 * np.pi)).astype(np.float32)   # rows displaced by a wave
    bent = lambda im: cv2.remap(render(im, BG, 3), xx, yy - bend, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    save_image(tmp_path / "bent.png", bent(load_image(clip / "marker.png")))
    save_image(tmp_path / "ad.png", load_image(clip / "ad.png"))
    twin = bent(load_image(clip / "ad.png"))
    inner = marker_region(3, 12, 228, 12, 308, erode=9)
    y = lambda im: cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
    follows = masked_psnr(y(insert(clip, tmp_path / "bent.png", tmp_path, "bendy")), y(twin), inner)
    planar = masked_psnr(y(insert(clip, tmp_path / "bent.png", tmp_path, "planar", "--planar")), y(twin), inner)
    assert follows > planar + 3, (follows, planar)


def test_region_sets_the_tracked_surface(clip, tmp_path):  # noqa: F811
    from markeredit.video import read_frames

    from test_markeredit import marker_corners_point

    frames = list(read_frames(clip / "clip.mp4"))
    edit = frames[0].copy()
    px, py = np.round(marker_corners_point(shifted(0), 150, 100)).astype(int)
    cv2.circle(edit, (px, py), 5, (255, 0, 0), -1)
    save_image(tmp_path / "edit.png", edit)
    # the poster's whole area at frame 0 (a surface that moves with it)
    x0, y0 = np.floor(marker_corners_point(shifted(0), 0, 0)).astype(int) + 2
    x1, y1 = np.floor(marker_corners_point(shifted(0), 319, 239)).astype(int) - 2
    region = f"{x0},{y0},{x1 - x0},{y1 - y0}"
    out = tmp_path / "o.mp4"
    r = run_cli("markeredit", "propagate", clip / "clip.mp4", "--marker", tmp_path / "edit.png",
                "--region", region, "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    for t, frame in enumerate(read_frames(out)):
        x, y = np.round(marker_corners_point(shifted(t), 150, 100)).astype(int)
        assert frame[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).mean(0)[0] > 200, t
    # one outside the frame is refused, naming it
    r = run_cli("markeredit", "propagate", clip / "clip.mp4", "--marker", tmp_path / "edit.png",
                "--region", "300,200,100,100", "-o", tmp_path / "x.mp4", "--quiet")
    assert r.returncode == 1 and "region 300,200,100,100 is not inside the 320x240 frame" in r.stderr, r.stderr
    assert not (tmp_path / "x.mp4").exists()


# ---------------------------------------------------------------------------- nm_core train
def _weights(path):
    return torch.load(path, weights_only=True)["model"]


def _same(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("train") / "full"
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", d, "--steps", 8, "--quiet")
    assert r.returncode == 0, r.stderr
    return d


@pytest.mark.long
def test_stop_after_then_resume_on_the_command_line(full_run, tmp_path):
    run = tmp_path / "split"
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", run, "--steps", 8, "--stop-after", 3, "--quiet")
    assert r.returncode == 0, r.stderr
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 3
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", run, "--steps", 8, "--quiet")
    assert r.returncode == 1 and "--resume" in r.stderr       # a run is never silently restarted
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", run, "--steps", 8, "--resume", "--quiet")
    assert r.returncode == 0, r.stderr
    assert _same(_weights(run / "last.pt"), _weights(full_run / "last.pt"))
    assert [json.loads(l)["step"] for l in (run / "log.jsonl").read_text().splitlines()] == list(range(1, 9))


@pytest.mark.long
def test_resume_after_a_real_kill(full_run, tmp_path):
    """kill -9 midway (no cleanup runs): --resume reaches the weights of the uninterrupted run."""
    run = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "nm_core", "train", "--preset", "tiny", "-o", str(run),
                          "--steps", "8", "--quiet"], stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (run / "last.pt").exists() and p.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    if p.returncode == 0:
        pytest.skip("the run ended before the kill")
    step = torch.load(run / "last.pt", weights_only=True)["step"]
    assert step < 8
    # it goes on from there: one more step is the checkpoint's next
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", run, "--steps", 8, "--resume", "--stop-after", 1,
                "--quiet")
    assert r.returncode == 0, r.stderr
    assert torch.load(run / "last.pt", weights_only=True)["step"] == step + 1
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", run, "--steps", 8, "--resume", "--quiet")
    assert r.returncode == 0, r.stderr
    assert _same(_weights(run / "last.pt"), _weights(full_run / "last.pt"))


@pytest.mark.long
def test_init_starts_from_the_given_weights(full_run, tmp_path):
    from test_model import _distance, _initial_weights
    from nm_core.training import TRAIN_PRESETS

    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", tmp_path / "tuned", "--steps", 2,
                "--init", full_run / "last.pt", "--quiet")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "tuned" / "config.json").read_text())["init"] == str(full_run / "last.pt")
    base, tuned = _weights(full_run / "last.pt"), _weights(tmp_path / "tuned" / "last.pt")
    assert 0 < _distance(tuned, base) < 0.5 * _distance(base, _initial_weights(TRAIN_PRESETS["tiny"]))
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", tmp_path / "t2", "--init", tmp_path / "none.pt")
    assert r.returncode == 1 and "none.pt" in r.stderr


def _colmap(root, images: bool = True):
    """A two-view COLMAP text project whose views share 150 points."""
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "images").mkdir()
    if images:
        for name, seed in (("a.png", 1), ("b.png", 2)):
            rng = np.random.default_rng(seed)
            save_image(root / "images" / name,
                       cv2.GaussianBlur((rng.random((96, 128, 3)) * 255).astype(np.uint8), (0, 0), 1.5))
    (root / "sparse" / "0" / "cameras.txt").write_text("1 PINHOLE 128 96 100 100 64 48\n")
    pts = " ".join(f"{10 + i % 50} {10 + i // 50} {i + 1}" for i in range(150))
    (root / "sparse" / "0" / "images.txt").write_text(
        f"1 1 0 0 0 0 0 0 1 a.png\n{pts}\n2 0.999 0 0.0436 0 -0.3 0 0 1 b.png\n{pts}\n")


@pytest.mark.long
def test_sfm_trains_on_the_given_reconstruction(tmp_path):
    _colmap(tmp_path / "proj")
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", tmp_path / "run", "--sfm", tmp_path / "proj",
                "--quiet")
    assert r.returncode == 0, r.stderr
    log = [json.loads(l) for l in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert any(x["sed"] for x in log) and all(np.isfinite(x["loss"]) for x in log)
    # its images are what the posed steps read: without them the run stops, naming one
    _colmap(tmp_path / "bare", images=False)
    r = run_cli("nm_core", "train", "--preset", "tiny", "-o", tmp_path / "run2", "--sfm", tmp_path / "bare",
                "--quiet")
    assert r.returncode == 1 and str(tmp_path / "bare" / "images") in r.stderr, r.stderr


def test_the_occlusion_check_is_the_network_unless_turned_off():
    """insert-ad and propagate have MarkerNet confirm the matte by default; `--occlusion-check
    off` (or no matte at all) leaves the matte alone."""
    from markeredit.cli import _render_options, build_parser

    base = ["insert-ad", "v.mp4", "--marker", "m.png", "--ad", "a.png", "-o", "o.mp4"]
    judge = lambda *extra: _render_options(build_parser().parse_args([*base, *extra])).judge
    assert hasattr(judge(), "visibility")
    assert judge("--occlusion-check", "off") is None and judge("--occlusion", "off") is None
    with pytest.raises(ValueError, match="no such weights file"):    # before any frame, not mid-video
        judge("--weights", "/nonexistent/best.pt")
