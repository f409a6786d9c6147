import csv
import json
import subprocess

import cv2
import imageio_ffmpeg
import numpy as np
import pytest

from conftest import assert_clean_error, run_cli
from nm_core.images import load_image, save_image
from nm_core.synth.posters import make_poster
from nm_core.geometry import marker_corners


def shifted(t: int) -> np.ndarray:
    return np.array([[0.5, 0.02, 40.0 + 3 * t], [-0.02, 0.5, 30.0 + t], [0, 0, 1.0]])


def render(picture: np.ndarray, bg: np.ndarray, t: int) -> np.ndarray:
    """The picture filmed at pose t: rendered at 4x and area-averaged, as a camera would."""
    from nm_core.geometry import scale_matrix

    H4 = scale_matrix(4, 4) @ shifted(t)
    warped = cv2.warpPerspective(picture, H4, (1280, 960), flags=cv2.INTER_LINEAR).astype(np.float32)
    cover = cv2.warpPerspective(np.ones(picture.shape[:2], np.float32), H4, (1280, 960))
    warped = cv2.resize(warped, (320, 240), interpolation=cv2.INTER_AREA)
    a = cv2.resize(cover, (320, 240), interpolation=cv2.INTER_AREA)[..., None]
    return np.clip(bg * (1 - a) + warped + 0.5, 0, 255).astype(np.uint8)


BG = cv2.GaussianBlur(make_poster(np.random.default_rng(1), 240, 320), (0, 0), 5)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A 12-frame 320x240 video (10 fps, with a sound track) of a poster sliding over a
    static background, the poster, and an ad for it."""
    d = tmp_path_factory.mktemp("clip")
    marker = make_poster(np.random.default_rng(0), 240, 320)
    save_image(d / "marker.png", marker)
    save_image(d / "ad.png", cv2.GaussianBlur(make_poster(np.random.default_rng(5), 240, 320), (0, 0), 2))
    ff = imageio_ffmpeg.get_ffmpeg_exe()
    subprocess.run([ff, "-y", "-loglevel", "error", "-f", "lavfi", "-i", "sine=frequency=440:duration=1.2",
                    "-c:a", "aac", str(d / "tone.m4a")], check=True)
    w = imageio_ffmpeg.write_frames(str(d / "clip.mp4"), (320, 240), fps=10, quality=None,
                                    output_params=["-crf", "10"], macro_block_size=1,
                                    ffmpeg_log_level="error", audio_path=str(d / "tone.m4a"),
                                    audio_codec="copy")
    w.send(None)
    for t in range(12):
        w.send(np.ascontiguousarray(render(marker, BG, t)))
    w.close()
    return d


def test_track_writes_json_and_csv_that_follow_the_marker(clip, tmp_path):
    from markeredit.video import probe

    out, pins, dbg = tmp_path / "t.json", tmp_path / "t.csv", tmp_path / "debug.mp4"
    r = run_cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png",
                "-o", out, "--csv", pins, "--debug", dbg, "--quiet")
    assert r.returncode == 0, r.stderr
    assert probe(dbg).frames == 12
    data = json.loads(out.read_text())
    assert data["fps"] == 10 and len(data["tracks"]) == 1
    frames = data["tracks"][0]["frames"]
    assert len(frames) == 12 and data["tracks"][0]["marker_size"] == [320, 240]
    for f in frames:
        assert f["visible"]
        truth = marker_corners(shifted(f["index"]), 240, 320)
        assert np.abs(np.array(f["corners"]) - truth).max() < 2.0
    rows = list(csv.DictReader(pins.open()))
    assert len(rows) == 12 and abs(float(rows[5]["x_tl"]) - frames[5]["corners"][0][0]) < 1e-2


@pytest.mark.long
def test_track_marker_never_visible(clip, tmp_path):
    flat = np.full((60, 80, 3), 90, np.uint8)
    save_image(tmp_path / "flat.png", flat)
    r = run_cli("markeredit", "track", clip / "clip.mp4", "--marker", tmp_path / "flat.png",
                "-o", tmp_path / "t.json", "--quiet")
    assert r.returncode == 3 and "not found in" in r.stderr
    track = json.loads((tmp_path / "t.json").read_text())["tracks"][0]
    assert not any(f["visible"] for f in track["frames"])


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


def packets(path, stream: str) -> tuple[list[str], float]:
    """The packets of a file's first ``stream`` ("a" or "v") as ffmpeg copies them: one line
    each with its timestamps, size and MD5; and the first one's time in seconds."""
    from fractions import Fraction

    r = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(path), "-map", f"0:{stream}:0",
                        "-c", "copy", "-f", "framemd5", "-"], capture_output=True, text=True, check=True)
    lines = [l for l in r.stdout.splitlines() if not l.startswith("#software")]
    tb = Fraction(next(l for l in lines if l.startswith("#tb")).split(":")[1].strip())
    rows = [l for l in lines if not l.startswith("#")]
    return lines, float(int(rows[0].split(",")[2]) * tb)


def assert_same_audio_in_sync(src, dst):
    """The audio is the input's bit for bit, packet by packet at the same times, and it
    starts where it did relative to the video."""
    (a_in, t_in), (a_out, t_out) = packets(src, "a"), packets(dst, "a")
    assert len(a_out) == len(a_in) and a_out == a_in
    v_in, v_out = packets(src, "v")[1], packets(dst, "v")[1]
    assert abs((t_out - v_out) - (t_in - v_in)) < 1e-3, (t_in, v_in, t_out, v_out)


def test_insert_ad_keeps_the_video_and_lands_where_the_truth_says(clip, tmp_path):
    from markeredit.video import probe, read_frames
    from nm_core.images import load_image
    from nm_core.metrics import masked_psnr

    out = tmp_path / "ad.mp4"
    r = run_cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
                "--ad", clip / "ad.png", "-o", out, "--crf", 0, "--quiet")
    assert r.returncode == 0, r.stderr
    src, dst = probe(clip / "clip.mp4"), probe(out)
    assert (dst.width, dst.height, dst.frames, dst.rate) == (src.width, src.height, src.frames, src.rate)
    assert_same_audio_in_sync(clip / "clip.mp4", out)
    ad = load_image(clip / "ad.png")
    for t, frame in enumerate(read_frames(out)):
        twin = render(ad, BG, t)
        inner = cv2.erode(cv2.warpPerspective(np.ones((240, 320), np.uint8), shifted(t), (320, 240)),
                          np.ones((5, 5), np.uint8)).astype(bool)
        # Luma only: --crf 0 keeps it lossless while 4:2:0 chroma would dominate the score.
        # On this sharp content a 1-px misplacement of the ad scores about 32 dB.
        y = lambda im: cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
        assert masked_psnr(y(frame), y(twin), inner) > 30, t


def test_propagate_carries_a_mark_to_the_right_place(clip, tmp_path):
    from markeredit.video import probe, read_frames

    frames = list(read_frames(clip / "clip.mp4"))
    key = 4
    edit = frames[key].copy()
    # a mark on the poster at marker pixel (150, 100)
    px, py = np.round(marker_corners_point(shifted(key), 150, 100)).astype(int)
    cv2.circle(edit, (px, py), 6, (255, 0, 0), -1)
    save_image(tmp_path / "edit.png", edit)
    out = tmp_path / "prop.mp4"
    r = run_cli("markeredit", "propagate", clip / "clip.mp4", "--marker", tmp_path / "edit.png",
                "--keyframe", key, "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    assert probe(out).frames == 12
    assert_same_audio_in_sync(clip / "clip.mp4", out)
    for t, frame in enumerate(read_frames(out)):
        x, y = np.round(marker_corners_point(shifted(t), 150, 100)).astype(int)
        patch = frame[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).mean(0)
        assert patch[0] > 200 and patch[1] < 60 and patch[2] < 60, (t, patch)


def marker_corners_point(H, x, y):
    from nm_core.geometry import apply_homography

    return apply_homography(H, np.array([[x, y]], float))[0]


def test_track_saves_dense_maps(clip, tmp_path):
    from nm_core.geometry import homography_map

    r = run_cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o",
                tmp_path / "t.json", "--maps", tmp_path / "maps.npz", "--stride", 16, "--quiet")
    assert r.returncode == 0, r.stderr
    z = np.load(tmp_path / "maps.npz")
    assert z["maps_0"].shape == (12, 15, 20, 2) and int(z["stride"]) == 16
    assert list(z["marker_size_0"]) == [320, 240]
    truth = homography_map(shifted(7), 240, 320)[::16, ::16]
    assert np.abs(z["maps_0"][7] - truth).max() < 2.0


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_midway_leaves_nothing_behind(clip, tmp_path, sig):
    import signal
    import sys
    import time

    out = tmp_path / "out.mp4"
    p = subprocess.Popen([sys.executable, "-m", "markeredit", "insert-ad", str(clip / "clip.mp4"), "--marker",
                          str(clip / "marker.png"), "--ad", str(clip / "ad.png"), "-o", str(out), "--quiet"],
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not any(tmp_path.iterdir()) and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)  # wait until the temporary output exists: the run is midway
    p.send_signal(getattr(signal, sig))
    rc = p.wait(timeout=60)
    if rc == 0:
        pytest.skip("the run finished before the signal arrived")
    assert rc == (130 if sig == "SIGINT" else 143)
    assert "Traceback" not in p.stderr.read()
    assert list(tmp_path.iterdir()) == []


def test_insert_ad_on_a_photo_writes_a_photo(clip, tmp_path):
    from nm_core.images import load_image
    from nm_core.metrics import masked_psnr

    frame = render(load_image(clip / "marker.png"), BG, 3)
    save_image(tmp_path / "photo.png", frame)
    r = run_cli("markeredit", "insert-ad", tmp_path / "photo.png", "--marker", clip / "marker.png",
                "--ad", clip / "ad.png", "-o", tmp_path / "out.png", "--quiet")
    assert r.returncode == 0, r.stderr
    out = load_image(tmp_path / "out.png")
    twin = render(load_image(clip / "ad.png"), BG, 3)
    inner = cv2.erode(cv2.warpPerspective(np.ones((240, 320), np.uint8), shifted(3), (320, 240)),
                      np.ones((5, 5), np.uint8)).astype(bool)
    y = lambda im: cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
    assert masked_psnr(y(out), y(twin), inner) > 30


def insert_on_and_off(clip, photo, tmp_path, option: str) -> dict:
    """insert-ad of the clip's ad on a photo with ``option on`` and ``off``: the two results."""
    from nm_core.images import load_image

    outs = {}
    for mode in ("on", "off"):
        out = tmp_path / f"{mode}.png"
        r = run_cli("markeredit", "insert-ad", photo, "--marker", clip / "marker.png",
                    "--ad", clip / "ad.png", "-o", out, option, mode, "--quiet")
        assert r.returncode == 0, r.stderr
        outs[mode] = load_image(out)
    return outs


def test_the_ad_takes_the_light_on_the_marker(clip, tmp_path):
    from nm_core.images import load_image
    from nm_core.metrics import masked_psnr

    ramp = np.linspace(0.25, 0.45, 320, dtype=np.float32)[None, :, None]   # dim, brighter to the right
    dim = lambda im: np.clip(im * ramp + 0.5, 0, 255).astype(np.uint8)
    save_image(tmp_path / "dark.png", dim(render(load_image(clip / "marker.png"), BG, 2)))
    twin = dim(render(load_image(clip / "ad.png"), BG, 2))
    inner = cv2.erode(cv2.warpPerspective(np.ones((240, 320), np.uint8), shifted(2), (320, 240)),
                      np.ones((9, 9), np.uint8)).astype(bool)
    outs = insert_on_and_off(clip, tmp_path / "dark.png", tmp_path, "--relight")
    scores = {mode: masked_psnr(o, twin, inner) for mode, o in outs.items()}
    assert scores["on"] > 30 and scores["off"] < 20, scores


def test_videos_without_frames_or_cut_short(clip, tmp_path):
    ff = imageio_ffmpeg.get_ffmpeg_exe()
    subprocess.run([ff, "-y", "-loglevel", "error", "-i", str(clip / "tone.m4a"), "-c:a", "copy",
                    str(tmp_path / "sound.mp4")], check=True)
    (tmp_path / "empty.mp4").write_bytes(b"")
    data = (clip / "clip.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[: len(data) // 3])
    for name, words in (("sound.mp4", "no video stream"), ("empty.mp4", "file is empty"),
                        ("cut.mp4", "cut.mp4")):
        r = run_cli("markeredit", "insert-ad", tmp_path / name, "--marker", clip / "marker.png",
                    "--ad", clip / "ad.png", "-o", tmp_path / f"out_{name}", "--quiet")
        assert_clean_error(r, words)
        assert not (tmp_path / f"out_{name}").exists()


def two_posters(t: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two posters moving apart, a up and b down; rendered at 4x and area-averaged."""
    from nm_core.geometry import scale_matrix

    Ha = np.array([[0.84, 0, 10.0], [0, 0.84, 60.0 - 4 * t], [0, 0, 1]])
    Hb = np.array([[0.84, 0.06, 175.0], [-0.06, 0.84, 40.0 + 8 * t], [0, 0, 1]])
    out = BG.astype(np.float32)
    for pic, H in ((a, Ha), (b, Hb)):
        H4 = scale_matrix(4, 4) @ H
        w = cv2.warpPerspective(pic, H4, (1280, 960)).astype(np.float32)
        m = cv2.warpPerspective(np.ones(pic.shape[:2], np.float32), H4, (1280, 960))
        w = cv2.resize(w, (320, 240), interpolation=cv2.INTER_AREA)
        m = cv2.resize(m, (320, 240), interpolation=cv2.INTER_AREA)[..., None]
        out = out * (1 - m) + w
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), Ha, Hb


@pytest.fixture(scope="module")
def pair_clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("pair")
    a = make_poster(np.random.default_rng(11), 120, 160)
    b = make_poster(np.random.default_rng(12), 120, 160)
    save_image(d / "a.png", a)
    save_image(d / "b.png", b)
    save_image(d / "ad_a.png", np.full((120, 160, 3), (250, 20, 20), np.uint8))
    save_image(d / "ad_b.png", np.full((120, 160, 3), (20, 20, 250), np.uint8))
    w = imageio_ffmpeg.write_frames(str(d / "pair.mp4"), (320, 240), fps=10, quality=None,
                                    output_params=["-crf", "10"], macro_block_size=1, ffmpeg_log_level="error")
    w.send(None)
    for t in range(8):
        w.send(np.ascontiguousarray(two_posters(t, a, b)[0]))
    w.close()
    return d, a, b


def test_several_markers_in_one_pass(pair_clip, tmp_path):
    """Two markers, each with its own ad and track, moving apart."""
    from markeredit.video import read_frames
    from nm_core.geometry import apply_homography

    d, a, b = pair_clip
    r = run_cli("markeredit", "track", d / "pair.mp4", "--marker", d / "a.png", "--marker", d / "b.png",
                "-o", tmp_path / "t.json", "--csv", tmp_path / "t.csv", "--quiet")
    assert r.returncode == 0, r.stderr
    tracks = json.loads((tmp_path / "t.json").read_text())["tracks"]
    assert [t["marker"] for t in tracks] == [str(d / "a.png"), str(d / "b.png")]
    for k, t in enumerate(tracks):
        for f in t["frames"]:
            H = two_posters(f["index"], a, b)[1 + k]
            assert np.abs(np.array(f["corners"]) - marker_corners(H, 120, 160)).max() < 2.0
    rows = list(csv.DictReader((tmp_path / "t.csv").open()))
    assert sorted({r["marker"] for r in rows}) == ["0", "1"] and len(rows) == 16

    out = tmp_path / "ads.mp4"
    r = run_cli("markeredit", "insert-ad", d / "pair.mp4", "--marker", d / "a.png", "--ad", d / "ad_a.png",
                "--marker", d / "b.png", "--ad", d / "ad_b.png", "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    for t, frame in enumerate(read_frames(out)):
        _, Ha, Hb = two_posters(t, a, b)
        for H, channel in ((Ha, 0), (Hb, 2)):
            x, y = np.round(apply_homography(H, np.array([[80.0, 60.0]]))[0]).astype(int)
            px = frame[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).mean(0)
            assert px[channel] > 200 and px[2 - channel] < 60, (t, channel, px)
    r = run_cli("markeredit", "insert-ad", d / "pair.mp4", "--marker", d / "a.png", "--ad", d / "ad_a.png",
                "--marker", d / "b.png", "-o", tmp_path / "x.mp4", "--quiet")
    assert_clean_error(r, "one --ad per --marker")


def test_track_on_a_photo(pair_clip, tmp_path):
    d, a, b = pair_clip
    photo, Ha, Hb = two_posters(3, a, b)
    save_image(tmp_path / "photo.png", photo)
    r = run_cli("markeredit", "track", tmp_path / "photo.png", "--marker", d / "a.png", "--marker", d / "b.png",
                "-o", tmp_path / "t.json", "--maps", tmp_path / "m.npz", "--debug", tmp_path / "d.png", "--quiet")
    assert r.returncode == 0, r.stderr
    assert load_image(tmp_path / "d.png").shape == photo.shape
    tracks = json.loads((tmp_path / "t.json").read_text())["tracks"]
    for t, H in zip(tracks, (Ha, Hb)):
        assert len(t["frames"]) == 1 and t["frames"][0]["visible"]
        assert np.abs(np.array(t["frames"][0]["corners"]) - marker_corners(H, 120, 160)).max() < 2.0
    z = np.load(tmp_path / "m.npz")
    assert z["maps_1"].shape == (1, 15, 20, 2)


def test_an_occluder_stays_in_front_of_the_ad(clip, tmp_path):
    """A hand-like blob over the poster: with the matte the blob survives the insert,
    without it the ad covers it."""
    from nm_core.images import load_image

    frame = render(load_image(clip / "marker.png"), BG, 3)
    occluder = np.zeros(frame.shape[:2], np.uint8)
    cv2.ellipse(occluder, (150, 110), (22, 40), 20, 0, 360, 1, -1)
    frame[occluder > 0] = (205, 160, 130)   # skin-like, flat
    save_image(tmp_path / "photo.png", frame)
    inside = cv2.erode(occluder, np.ones((7, 7), np.uint8)).astype(bool)
    ring = (cv2.dilate(occluder, np.ones((25, 25), np.uint8)) - cv2.dilate(occluder, np.ones((9, 9), np.uint8))).astype(bool)
    ad = load_image(clip / "ad.png")
    twin = render(ad, BG, 3)
    err = {mode: (np.abs(o.astype(float) - frame)[inside].mean(), np.abs(o.astype(float) - twin)[ring].mean())
           for mode, o in insert_on_and_off(clip, tmp_path / "photo.png", tmp_path, "--occlusion").items()}
    assert err["on"][0] < 5 and err["off"][0] > 30, err       # the occluder kept, or painted over
    assert err["on"][1] < 6, err                               # the ad still shows around it


def test_a_propagated_edit_darkens_with_the_surface_under_it(clip, tmp_path):
    """The lights go down to 40% after frame 5: a white mark drawn on frame 2 is carried into
    the dark frames as the surface shows it there, dim, not pasted at full white."""
    from markeredit.video import VideoWriter, read_frames

    marker = load_image(clip / "marker.png")
    video = tmp_path / "dim.mp4"
    w = VideoWriter(video, 320, 240, 10, crf=8)
    for t in range(12):
        f = render(marker, BG, t).astype(np.float32) * (0.4 if t > 5 else 1.0)
        w.write(np.clip(f + 0.5, 0, 255).astype(np.uint8))
    w.close()
    key = 2
    edit = next(f for i, f in enumerate(read_frames(video)) if i == key).copy()
    px, py = np.round(marker_corners_point(shifted(key), 150, 100)).astype(int)
    cv2.circle(edit, (px, py), 7, (255, 255, 255), -1)
    save_image(tmp_path / "edit.png", edit)
    out = tmp_path / "prop.mp4"
    r = run_cli("markeredit", "propagate", video, "--marker", tmp_path / "edit.png",
                "--keyframe", key, "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    for t, frame in enumerate(read_frames(out)):
        x, y = np.round(marker_corners_point(shifted(t), 150, 100)).astype(int)
        level = float(frame[y - 2:y + 3, x - 2:x + 3].mean())
        if t > 5:
            assert 255 * 0.4 * 0.75 < level < 255 * 0.4 * 1.3, (t, level)
        else:
            assert level > 220, (t, level)
