"""Faults while writing: a full disk (simulated by a file-size limit) loses nothing."""
import resource
import signal
import subprocess
import sys

import pytest

from test_markeredit import clip  # noqa: F401  (the shared 12-frame clip fixture)


def _full_disk(limit: int):
    def setup():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # writes then fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return setup


@pytest.mark.parametrize("command", ["insert-ad", "track", "photo"])
def test_a_full_disk_midway_is_a_clean_error_and_leaves_nothing(clip, tmp_path, command):  # noqa: F811
    out = tmp_path / "out"
    out.mkdir()
    before = (clip / "clip.mp4").read_bytes()
    if command == "insert-ad":
        args = ["insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png", "--ad", clip / "ad.png",
                "-o", out / "a.mp4"]
    elif command == "track":
        args = ["track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", out / "t.json",
                "--maps", out / "m.npz", "--stride", 1]
    else:
        args = ["insert-ad", clip / "marker.png", "--marker", clip / "marker.png", "--ad", clip / "ad.png",
                "-o", out / "a.png"]
    r = subprocess.run([sys.executable, "-m", "markeredit", *map(str, args), "--quiet"], capture_output=True,
                       text=True, preexec_fn=_full_disk(20_000), timeout=300)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    # named: the output, or for track the temporary data it streams to disk first
    assert "writing" in lines[0] and (str(out / "a.") in lines[0] or "temporary data" in lines[0]), lines[0]
    assert ".part" not in lines[0]
    assert list(out.iterdir()) == []
    assert (clip / "clip.mp4").read_bytes() == before


# ---------------------------------------------------------------------------- bad and odd inputs
def _ffmpeg(*args):
    import imageio_ffmpeg

    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", *map(str, args)], check=True)


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "markeredit", *map(str, args), "--quiet"],
                          capture_output=True, text=True, timeout=timeout)


def _clean_error(r, *words):
    assert r.returncode == 1, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_a_zero_frame_video_is_a_clean_error(clip, tmp_path):  # noqa: F811
    _ffmpeg("-i", clip / "clip.mp4", "-an", "-c:v", "copy", "-frames:v", "0", tmp_path / "zero.mp4")
    r = _cli("insert-ad", tmp_path / "zero.mp4", "--marker", clip / "marker.png", "--ad", clip / "ad.png",
             "-o", tmp_path / "o.mp4")
    _clean_error(r, str(tmp_path / "zero.mp4"), "no frames")
    assert not (tmp_path / "o.mp4").exists()


def test_variable_frame_rate_keeps_every_frame(clip, tmp_path):  # noqa: F811
    from markeredit.video import probe

    # frames 6.. come twice as fast: a variable-rate file
    _ffmpeg("-i", clip / "clip.mp4", "-vf", "setpts='if(lt(N,6),N/10,0.6+(N-6)/20)/TB'", "-fps_mode", "vfr",
            "-c:v", "libx264", "-crf", "12", tmp_path / "vfr.mp4")
    n = probe(tmp_path / "vfr.mp4").frames
    r = _cli("insert-ad", tmp_path / "vfr.mp4", "--marker", clip / "marker.png", "--ad", clip / "ad.png",
             "-o", tmp_path / "o.mp4")
    assert r.returncode == 0, r.stderr
    assert n >= 10 and probe(tmp_path / "o.mp4").frames == n


def test_a_video_replaced_in_place_is_probed_afresh(clip, tmp_path):  # noqa: F811
    """probe remembers a file's answer; a file rewritten at the same path (shorter, in place,
    or swapped in by a rename) is read again, not answered from memory."""
    import os

    from markeredit.video import VideoError, probe

    v = tmp_path / "v.mp4"
    _ffmpeg("-i", clip / "clip.mp4", "-c", "copy", v)
    assert probe(v).frames == 12 and probe(str(v)).frames == 12
    _ffmpeg("-i", clip / "clip.mp4", "-c", "copy", "-frames:v", "7", tmp_path / "short.mp4")
    os.replace(tmp_path / "short.mp4", v)
    assert probe(v).frames == 7
    with open(v, "r+b") as f:      # the same inode, rewritten: longer again
        f.write((clip / "clip.mp4").read_bytes())
    assert probe(v).frames == 12
    # the same size, the modification time put back (as cp -p does): no longer a video
    st = v.stat()
    v.write_bytes(bytes(st.st_size))
    os.utime(v, ns=(st.st_atime_ns, st.st_mtime_ns))
    with pytest.raises(VideoError, match="not a readable video"):
        probe(v)


@pytest.mark.parametrize("size", [(321, 241), (64, 1)])
@pytest.mark.long
def test_odd_and_one_pixel_tall_videos_keep_their_size(clip, tmp_path, size):  # noqa: F811
    from markeredit.video import probe

    w, h = size
    _ffmpeg("-i", clip / "clip.mp4", "-vf", f"scale={w}:{h}", "-c:v", "libx264", "-pix_fmt", "yuv444p",
            tmp_path / "odd.mp4")
    r = _cli("insert-ad", tmp_path / "odd.mp4", "--marker", clip / "marker.png", "--ad", clip / "ad.png",
             "-o", tmp_path / "o.mp4")
    if h == 1:   # a 1-px strip shows no marker: exit 3, with the warning naming it
        assert r.returncode == 3, r.stderr
        assert r.stderr.strip() == f"markeredit: warning: the marker {clip / 'marker.png'} was not found in {tmp_path / 'odd.mp4'}"
    else:
        assert r.returncode == 0, r.stderr
    info = probe(tmp_path / "o.mp4")
    assert (info.width, info.height, info.frames) == (w, h, 12)


def test_rotation_metadata_is_applied_as_players_do(clip, tmp_path):  # noqa: F811
    """A phone video stored landscape with a 90-degree display rotation: frames are processed
    upright (as ffmpeg and players show them) and the output is upright, without the flag."""
    from markeredit.video import probe, read_frames

    _ffmpeg("-display_rotation", "90", "-i", clip / "clip.mp4", "-c", "copy", tmp_path / "phone.mp4")
    info = probe(tmp_path / "phone.mp4")
    frames = list(read_frames(tmp_path / "phone.mp4"))
    assert (info.width, info.height) == (240, 320) and frames[0].shape == (320, 240, 3)
    r = _cli("track", tmp_path / "phone.mp4", "--marker", clip / "marker.png", "-o", tmp_path / "t.json")
    assert r.returncode == 0, r.stderr
    # upright frames: the marker is found in every one, at its place in the upright picture
    import json

    track = json.loads((tmp_path / "t.json").read_text())
    assert track["size"] == [240, 320] and all(f["visible"] for f in track["tracks"][0]["frames"])
    r = _cli("insert-ad", tmp_path / "phone.mp4", "--marker", clip / "marker.png", "--ad", clip / "ad.png",
             "-o", tmp_path / "o.mp4")
    assert r.returncode == 0, r.stderr
    out = probe(tmp_path / "o.mp4")
    assert (out.width, out.height, out.frames) == (240, 320, 12)


def test_paths_with_spaces_and_non_ascii(clip, tmp_path):  # noqa: F811
    import shutil

    d = tmp_path / "mes vidéos ü"
    d.mkdir()
    shutil.copy(clip / "clip.mp4", d / "clip 1 ☃.mp4")
    shutil.copy(clip / "marker.png", d / "affiche é.png")
    r = _cli("insert-ad", d / "clip 1 ☃.mp4", "--marker", d / "affiche é.png", "--ad", clip / "ad.png",
             "-o", d / "sortie ü.mp4")
    assert r.returncode == 0, r.stderr
    from markeredit.video import probe

    assert probe(d / "sortie ü.mp4").frames == 12
    assert sorted(p.name for p in d.iterdir()) == ["affiche é.png", "clip 1 ☃.mp4", "sortie ü.mp4"]


@pytest.mark.long
def test_a_marker_larger_than_the_frame_and_an_unknown_method(clip, tmp_path):  # noqa: F811
    import cv2

    from nm_core.images import load_image, save_image

    big = cv2.resize(load_image(clip / "marker.png"), (1280, 960), interpolation=cv2.INTER_CUBIC)
    save_image(tmp_path / "big.png", big)
    r = _cli("track", clip / "clip.mp4", "--marker", tmp_path / "big.png", "-o", tmp_path / "t.json")
    assert r.returncode == 0, r.stderr             # found at a quarter of its size
    r = _cli("track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", tmp_path / "u.json",
             "--method", "magic")
    _clean_error(r, "unknown method", "magic")
    assert not (tmp_path / "u.json").exists()


def test_output_in_a_missing_or_read_only_folder(clip, tmp_path):  # noqa: F811
    r = _cli("track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", tmp_path / "nope" / "t.json")
    _clean_error(r, f"folder {tmp_path / 'nope'} does not exist")
    from test_faults import _unwritable

    ro = _unwritable(tmp_path)    # root writes through permission bits: then sysfs
    try:
        r = _cli("track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", ro / "t.json")
        _clean_error(r, f"{ro}: folder is not writable")
        assert ".part" not in r.stderr
    finally:
        if ro.is_relative_to(tmp_path):
            ro.chmod(0o755)


@pytest.mark.slow
def test_an_8k_photo_and_video_work(tmp_path):
    """7680x4320: keypoints on a reduced copy, the insert and the track at full resolution."""
    import json

    import cv2
    import numpy as np

    from nm_core.images import load_image, save_image
    from nm_core.synth.posters import make_poster

    W, H = 7680, 4320
    marker = make_poster(np.random.default_rng(2), 960, 1280)
    Hm = np.array([[2.0, 0.1, 2200.0], [-0.05, 2.0, 1100.0], [0, 0, 1.0]])
    bg = cv2.resize(make_poster(np.random.default_rng(3), 270, 480), (W, H), interpolation=cv2.INTER_LINEAR)
    photo = cv2.warpPerspective(marker, Hm, (W, H), dst=bg.copy(), borderMode=cv2.BORDER_TRANSPARENT)
    save_image(tmp_path / "photo.png", photo)
    save_image(tmp_path / "marker.png", marker)
    save_image(tmp_path / "ad.png", make_poster(np.random.default_rng(4), 960, 1280))
    r = _cli("insert-ad", tmp_path / "photo.png", "--marker", tmp_path / "marker.png", "--ad", tmp_path / "ad.png",
             "-o", tmp_path / "out.png", timeout=1500)
    assert r.returncode == 0, r.stderr
    assert load_image(tmp_path / "out.png").shape == (H, W, 3)
    _ffmpeg("-loop", "1", "-i", tmp_path / "photo.png", "-frames:v", 2, "-c:v", "libx264", "-crf", 12,
            "-pix_fmt", "yuv420p", tmp_path / "clip.mp4")
    r = _cli("track", tmp_path / "clip.mp4", "--marker", tmp_path / "marker.png", "-o", tmp_path / "t.json", timeout=1500)
    assert r.returncode == 0, r.stderr
    frames = json.loads((tmp_path / "t.json").read_text())["tracks"][0]["frames"]
    from nm_core.geometry import marker_corners

    truth = marker_corners(Hm, 960, 1280)
    assert len(frames) == 2 and all(f["visible"] for f in frames)
    for f in frames:
        assert np.abs(np.array(f["corners"]) - truth).max() < 3.0
