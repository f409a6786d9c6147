"""Bad input and faults: one line naming the file and the problem, a non-zero exit, and
nothing left behind (no output, no temporary file, the inputs untouched)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from test_markeredit import clip  # noqa: F401  (the shared 12-frame clip fixture)


def cli(module, *args, env=None, timeout=300, quiet=True):
    e = {k: v for k, v in os.environ.items() if k != "MARKEREDIT_DEBUG"}
    e.update(env or {})
    extra = ["--quiet"] if quiet else []
    return subprocess.run([sys.executable, "-m", module, *map(str, args), *extra], capture_output=True,
                          text=True, timeout=timeout, env=e)


def one_line(r, code, *words):
    """The failure a user sees: exit ``code``, one line on stderr holding every word."""
    assert r.returncode == code, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert str(w) in lines[0], lines[0]
    return lines[0]


def nothing_in(folder: Path, *keep):
    left = sorted(p.name for p in folder.iterdir() if p.name not in keep)
    assert left == [], left


@pytest.fixture
def out(tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    return d


# ---------------------------------------------------------------------------- wrong kinds of output
def test_a_photo_input_with_a_video_output(clip, out):  # noqa: F811
    r = cli("markeredit", "insert-ad", clip / "marker.png", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / "out.mp4")
    one_line(r, 1, out / "out.mp4", "is a photo", ".png")
    r = cli("markeredit", "track", clip / "marker.png", "--marker", clip / "marker.png",
            "-o", out / "t.json", "--debug", out / "d.mp4")
    one_line(r, 1, out / "d.mp4", "--debug", "is a photo")
    nothing_in(out)


def test_match_viz_must_be_a_picture(clip, out):  # noqa: F811
    r = cli("nm_core", "match", clip / "marker.png", clip / "marker.png", "-o", out / "m.npz",
            "--viz", out / "v.mp4", "--method", "sift-h", quiet=False)
    one_line(r, 1, out / "v.mp4", "--viz")
    nothing_in(out)


@pytest.mark.parametrize("name", ["out.txt", "out"])
def test_a_video_output_needs_a_video_suffix(clip, out, name):  # noqa: F811
    t0 = time.time()
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / name)
    one_line(r, 1, out / name, ".mp4")
    assert time.time() - t0 < 30       # refused before any frame is processed
    nothing_in(out)


@pytest.mark.parametrize("args, word", [(["--stride", 0], "--stride"), (["--stride", -4], "--stride"),
                                        (["--crf", 99], "--crf"), (["--crf", -3], "--crf")])
def test_out_of_range_numbers_are_usage_errors(clip, out, args, word):  # noqa: F811
    r = cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", out / "t.json",
            "--maps", out / "m.npz", *args)
    one_line(r, 2, word, str(args[1]))
    nothing_in(out)


@pytest.mark.long
def test_crf_limits_are_accepted(clip, out):  # noqa: F811
    from markeredit.video import probe

    for crf in (0, 51):
        r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
                "--ad", clip / "ad.png", "-o", out / f"c{crf}.mp4", "--crf", crf)
        assert r.returncode == 0, r.stderr
        assert probe(out / f"c{crf}.mp4").frames == 12
    # lossless is much larger than the worst quality
    assert (out / "c0.mp4").stat().st_size > 3 * (out / "c51.mp4").stat().st_size


# ---------------------------------------------------------------------------- bad inputs
def test_a_folder_given_as_a_marker(clip, out):  # noqa: F811
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", out, "--ad", clip / "ad.png",
            "-o", out / "o.mp4")
    one_line(r, 1, out, "is a folder")
    nothing_in(out)


def test_a_zero_frame_video_says_so(clip, out):  # noqa: F811
    import imageio_ffmpeg

    zero = out.parent / "zero.mp4"
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-i", clip / "clip.mp4",
                    "-an", "-c:v", "copy", "-frames:v", "0", zero], check=True)
    r = cli("markeredit", "insert-ad", zero, "--marker", clip / "marker.png", "--ad", clip / "ad.png",
            "-o", out / "o.mp4")
    one_line(r, 1, zero, "no frames")
    nothing_in(out)


def test_a_corrupt_map_in_eval_names_the_file(tmp_path):
    d = tmp_path / "set"
    r = cli("nm_core", "synth", "-o", d, "--n", 2, "--size", "64x48")
    assert r.returncode == 0, r.stderr
    bad = d / "0001" / "map.npy"
    bad.write_bytes(b"\x93NUMPY" + os.urandom(300))
    r = cli("nm_core", "eval", d, "--method", "sift-h")
    one_line(r, 1, bad, "not a readable map")
    import pickle

    bad.write_bytes(pickle.dumps({"a": 1}))
    r = cli("nm_core", "eval", d, "--method", "sift-h", "--json", tmp_path / "s.json")
    one_line(r, 1, bad, "pickled")
    assert not (tmp_path / "s.json").exists()


def test_a_wrong_size_edit_names_its_file(clip, out):  # noqa: F811
    from nm_core.images import save_image

    edit = out.parent / "small edit.png"
    save_image(edit, np.zeros((100, 120, 3), np.uint8))
    r = cli("markeredit", "propagate", clip / "clip.mp4", "--marker", edit, "-o", out / "o.mp4")
    one_line(r, 1, edit, "120x100", "320x240")
    nothing_in(out)


def _keyframe(clip):
    from markeredit.video import read_frames

    return next(iter(read_frames(clip / "clip.mp4")))


@pytest.mark.long
def test_a_jpeg_of_the_keyframe_is_no_edit(clip, out):  # noqa: F811
    import cv2

    from nm_core.images import load_image

    key = _keyframe(clip)
    plain, drawn = out.parent / "plain.jpg", out.parent / "drawn.jpg"
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(key, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 75])
    buf.tofile(plain)
    r = cli("markeredit", "propagate", clip / "clip.mp4", "--marker", plain, "-o", out / "o.mp4")
    one_line(r, 1, plain, "does not change the keyframe", "compression noise")
    nothing_in(out)
    # a real mark saved the same way is still carried, and only the mark
    marked = key.copy()
    cv2.circle(marked, (160, 120), 18, (255, 30, 30), -1)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(marked, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 75])
    buf.tofile(drawn)
    from markeredit.edits import edit_layer

    _, alpha = edit_layer(load_image(drawn), key)
    truth = np.zeros(key.shape[:2], np.uint8)
    cv2.circle(truth, (160, 120), 18, 1, -1)
    got = alpha > 0.5
    assert (got & truth.astype(bool)).sum() > 0.95 * truth.sum()
    assert got.sum() < 1.6 * truth.sum(), got.sum() / truth.sum()   # not the frame's noise
    r = cli("markeredit", "propagate", clip / "clip.mp4", "--marker", drawn, "-o", out / "o.mp4")
    assert r.returncode == 0, r.stderr


@pytest.mark.long
def test_device_cuda_without_cuda(clip, out):  # noqa: F811
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / "o.mp4", "--method", "neural", "--device", "cuda")
    one_line(r, 1, "--device cuda", "no CUDA")
    r = cli("nm_core", "match", clip / "marker.png", clip / "marker.png", "-o", out / "m.npz",
            "--device", "cuda", quiet=False)
    one_line(r, 1, "--device cuda", "no CUDA")
    nothing_in(out)


# ---------------------------------------------------------------------------- outputs against each other
def test_outputs_that_collide_are_refused_before_work(clip, out):  # noqa: F811
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / "a.mp4", "--debug", out / "a.mp4")
    one_line(r, 1, out / "a.mp4", "two outputs", "-o", "--debug")
    nothing_in(out)
    (out / "t.json").write_text("mine")
    r = cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png",
            "-o", out / "t.json", "--csv", out / "t.json", "--overwrite")
    one_line(r, 1, out / "t.json", "two outputs", "--csv")
    assert (out / "t.json").read_text() == "mine"


def test_a_secondary_output_over_an_input_is_refused(clip, out):  # noqa: F811
    before = (clip / "ad.png").read_bytes()
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / "a.mp4", "--debug", clip / "ad.png", "--overwrite")
    one_line(r, 1, clip / "ad.png", "same file as the input")
    assert (clip / "ad.png").read_bytes() == before
    import shutil

    mine = out.parent / "my marker.png"
    shutil.copy(clip / "marker.png", mine)
    before = mine.read_bytes()
    r = cli("markeredit", "track", clip / "clip.mp4", "--marker", mine,
            "-o", out / "t.json", "--csv", mine, "--overwrite")
    one_line(r, 1, mine, "same file as the input")
    assert mine.read_bytes() == before
    nothing_in(out)


def _unwritable(tmp_path: Path) -> Path:
    """A folder this process cannot create files in, as root too (root passes permission
    bits, so sysfs stands in for a read-only mount)."""
    if os.geteuid() == 0:
        if os.access("/sys", os.F_OK):
            try:
                open("/sys/.write-test", "w").close()
            except OSError:
                return Path("/sys")
        pytest.skip("no unwritable folder for root here")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return ro


def test_an_unwritable_output_folder_is_named_before_work(clip, tmp_path):  # noqa: F811
    ro = _unwritable(tmp_path)
    t0 = time.time()
    r = cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", ro / "t.json")
    line = one_line(r, 1, f"{ro}: folder is not writable")
    assert ".part" not in line
    assert time.time() - t0 < 30
    # a secondary output's folder too, and then the main one is not written either
    ok = tmp_path / "ok"
    ok.mkdir()
    r = cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", ok / "t.json",
            "--csv", ro / "t.csv")
    one_line(r, 1, f"{ro}: folder is not writable")
    nothing_in(ok)
    # a folder output too (synth, convert-oxford)
    r = cli("nm_core", "synth", "-o", ro / "fm", "--n", 1, "--size", "64x48")
    one_line(r, 1, f"{ro}: folder is not writable", "fm")


def _fake_ffmpeg(tmp_path: Path) -> dict:
    """An ffmpeg that fails, as a full disk or a broken encoder would, when it encodes to a
    file whose name holds FAIL (after two frames) or LATEFAIL (at the end, once every frame
    is in); every other call is the real one."""
    import imageio_ffmpeg

    script = tmp_path / "ffmpeg"
    script.write_text(f"""#!/bin/sh
for a in "$@"; do last="$a"; done
case "$last" in
  *LATEFAIL*) cat > /dev/null
          echo "Error writing trailer: No space left on device (simulated)" >&2
          exit 1;;
  *FAIL*) head -c 500000 > /dev/null
          echo "[libx264 @ 0x5555] frame I:1 Avg QP:20" >&2
          echo "Error writing trailer: No space left on device (simulated)" >&2
          exit 1;;
esac
exec "{imageio_ffmpeg.get_ffmpeg_exe()}" "$@"
""")
    script.chmod(0o755)
    return {"IMAGEIO_FFMPEG_EXE": str(script)}


def test_an_encoder_that_dies_is_one_line_with_its_message(clip, out):  # noqa: F811
    env = _fake_ffmpeg(out.parent)
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / "FAIL.mp4", env=env)
    line = one_line(r, 1, out / "FAIL.mp4", "No space left on device (simulated)")
    assert "Broken pipe" not in line and ".part" not in line
    nothing_in(out)


@pytest.mark.long
def test_all_outputs_land_or_none(clip, out):  # noqa: F811
    """The debug video fails after the main output is complete: neither lands, and a rerun
    without it is not refused as 'output exists'."""
    env = _fake_ffmpeg(out.parent)
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / "a.mp4", "--debug", out / "FAIL debug.mp4", env=env)
    one_line(r, 1, "FAIL debug.mp4")
    nothing_in(out)
    for when in ("FAIL", "LATEFAIL"):    # midway, and after the track files are written
        r = cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png", "-o", out / "t.json",
                "--csv", out / "t.csv", "--maps", out / "m.npz", "--debug", out / f"{when}.mp4", env=env)
        one_line(r, 1, f"{when}.mp4", "No space left on device (simulated)")
        nothing_in(out)
    r = cli("markeredit", "insert-ad", clip / "clip.mp4", "--marker", clip / "marker.png",
            "--ad", clip / "ad.png", "-o", out / "a.mp4")
    assert r.returncode == 0, r.stderr


def test_a_full_disk_on_a_longer_clip_names_the_output(tmp_path):
    """300 frames of noise under a file-size limit: the encoder dies midway."""
    import resource

    import imageio_ffmpeg

    from nm_core.images import save_image

    d = tmp_path / "in"
    d.mkdir()
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f", "lavfi", "-i",
                    "nullsrc=s=96x64:r=30,geq=random(1)*255:128:128", "-frames:v", "300",
                    "-c:v", "libx264", "-crf", "30", "-pix_fmt", "yuv420p", d / "noise.mp4"], check=True)
    save_image(d / "m.png", np.random.default_rng(0).integers(0, 255, (40, 40, 3), dtype=np.uint8))
    out = tmp_path / "out"
    out.mkdir()

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    r = subprocess.run([sys.executable, "-m", "markeredit", "insert-ad", str(d / "noise.mp4"), "--marker",
                        str(d / "m.png"), "--ad", str(d / "m.png"), "-o", str(out / "a.mp4"), "--crf", "0",
                        "--method", "sift-h", "--quiet"],
                       capture_output=True, text=True, preexec_fn=limit, timeout=600)
    line = one_line(r, 1, out / "a.mp4", "writing")
    assert "Broken pipe" not in line and ".part" not in line
    nothing_in(out)


# ---------------------------------------------------------------------------- signals
@pytest.fixture(scope="module")
def long_clip(tmp_path_factory):
    """90 frames of the sliding poster: long enough to interrupt midway."""
    import imageio_ffmpeg

    from test_markeredit import BG, render
    from nm_core.images import save_image
    from nm_core.synth.posters import make_poster

    d = tmp_path_factory.mktemp("long")
    marker = make_poster(np.random.default_rng(0), 240, 320)
    save_image(d / "marker.png", marker)
    w = imageio_ffmpeg.write_frames(str(d / "clip.mp4"), (320, 240), fps=10, quality=None,
                                    output_params=["-crf", "16"], macro_block_size=1, ffmpeg_log_level="error")
    w.send(None)
    frames = [render(marker, BG, t % 12) for t in range(90)]
    for f in frames:
        w.send(np.ascontiguousarray(f))
    w.close()
    edit = frames[60].copy()
    edit[100:130, 140:180] = (250, 20, 20)
    save_image(d / "edit.png", edit)
    return d


@pytest.mark.parametrize("command", ["insert-ad", "propagate"])
@pytest.mark.parametrize("sig", ["SIGHUP", "SIGTERM", "SIGINT"])
def test_a_signal_midway_removes_every_temporary_file(long_clip, tmp_path, command, sig):
    out, tmp = tmp_path / "out", tmp_path / "tmp"
    out.mkdir()
    tmp.mkdir()
    if command == "insert-ad":
        args = ["insert-ad", long_clip / "clip.mp4", "--marker", long_clip / "marker.png",
                "--ad", long_clip / "marker.png"]
    else:    # the keyframe late in the clip: the frames before it go to a temporary file
        args = ["propagate", long_clip / "clip.mp4", "--marker", long_clip / "edit.png", "--keyframe", 60]
    p = subprocess.Popen([sys.executable, "-m", "markeredit", *map(str, args), "-o", str(out / "o.mp4"),
                          "--method", "sift-h", "--quiet"],
                         stderr=subprocess.PIPE, text=True, env=dict(os.environ, TMPDIR=str(tmp)),
                         # a suite run as a background job inherits SIGINT ignored, as shells do
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    watch = tmp if command == "propagate" else out
    while not any(watch.rglob("*")) and time.time() < deadline and p.poll() is None:
        time.sleep(0.02)   # the temporary data exists: the run is midway
    time.sleep(0.3)
    p.send_signal(getattr(signal, sig))
    rc = p.wait(timeout=120)
    err = p.stderr.read()
    assert rc == 128 + getattr(signal, sig), (rc, err)
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    nothing_in(out)
    assert list(tmp.rglob("*")) == []


@pytest.mark.parametrize("command", ["insert-ad", "track"])
@pytest.mark.long
def test_ctrl_c_at_any_moment_exits_130_in_one_line_or_the_run_lands_whole(clip, tmp_path, command):  # noqa: F811
    """Ctrl-C swept over a whole run, once or twice in a row: while the modules load, mid-run,
    as the encoder flushes and the outputs land. Each try either stops (130, one line, nothing
    left behind) or, when the signal comes too late, finishes with every output in place.
    Never an abort (134) nor a traceback."""
    def start(out: Path) -> subprocess.Popen:
        extra = (["insert-ad", "--ad", clip / "ad.png", "-o", out / "o.mp4"] if command == "insert-ad"
                 else ["track", "-o", out / "o.json", "--report", out / "r.html", "--export", "ae", "--export", "nuke"])
        args = [extra[0], clip / "clip.mp4", "--marker", clip / "marker.png", *extra[1:]]
        return subprocess.Popen([sys.executable, "-m", "markeredit", *map(str, args), "--method", "sift-h",
                                 "--quiet"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))

    whole = tmp_path / "whole"
    whole.mkdir()
    t0 = time.time()
    p = start(whole)
    assert p.wait(timeout=300) == 0, p.stderr.read()
    took, outputs = time.time() - t0, sorted(f.name for f in whole.iterdir())
    stopped = 0
    for k, at in enumerate([0.1, 0.15, 0.2, 0.3] + [share * took for share in (0.3, 0.6, 0.85, 0.95, 1.0, 1.1)]):
        out = tmp_path / f"try{k}"
        out.mkdir()
        p = start(out)
        time.sleep(max(at, 0.1))
        p.send_signal(signal.SIGINT)
        if k % 2:                     # pressed twice: the second must not cut into the cleanup
            time.sleep(0.05)
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=300)
        err = p.stderr.read()
        if err.startswith("Fatal Python error: init_import_site"):
            continue          # the interpreter itself was still starting: no program runs yet
        assert "Traceback" not in err, (at, err)
        if rc == 0:
            assert sorted(f.name for f in out.iterdir()) == outputs and err == "", (at, err)
        else:
            assert rc == 130 and err.strip() == "markeredit: error: interrupted", (at, rc, err)
            nothing_in(out)
            stopped += 1
    assert stopped >= 3, stopped


@pytest.mark.parametrize("where", ["weakref-callback", "exec-string"])
def test_a_ctrl_c_that_python_would_drop_still_stops_the_command(tmp_path, where):
    """Ctrl-C landing where Python cannot raise it on (a weakref callback, as importlib's
    module locks have) or inside code run by exec() of a string (as dataclasses build their
    methods): the command still stops with 130 and one line, and says nothing else."""
    body = {"weakref-callback": """
class A: pass
a = A()
def cb(ref):
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(1000): pass      # the interrupt is raised here, inside the callback
ref = weakref.ref(a, cb)
del a
""", "exec-string": """
exec("os.kill(os.getpid(), signal.SIGINT)\\nfor _ in range(1000): pass")
"""}[where]
    (tmp_path / "stops.py").write_text("import os, signal, time, weakref\n" + body + """
for _ in range(100):
    time.sleep(0.01)
def main():
    print("ran to the end")
    return 0
""")
    # run as the console commands are, with -m (``python -c`` exits by another path)
    (tmp_path / "x.py").write_text("import sys\nfrom nm_core.entry import run\nsys.exit(run('x', 'stops'))\n")
    r = subprocess.run([sys.executable, "-m", "x"], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                       preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert (r.returncode, r.stderr, r.stdout) == (130, "x: error: interrupted\n", "")


def test_ffmpeg_killed_after_we_asked_it_to_stop_is_not_the_user_s_line(capsys):
    """imageio-ffmpeg notes that it had to kill an ffmpeg slow to stop (after Ctrl-C on a busy
    machine): the command's one line must stay one. Its other warnings read as ours."""
    import logging

    from nm_core.cli import setup_logging

    setup_logging("markeredit", False)
    logging.getLogger("imageio_ffmpeg").warning("We had to kill ffmpeg to stop it.")
    logging.getLogger("imageio_ffmpeg").warning("input image is not divisible by macro_block_size")
    err = capsys.readouterr().err
    assert err == "markeredit: warning: input image is not divisible by macro_block_size\n", err


# ---------------------------------------------------------------------------- training
def test_train_refuses_no_steps_and_a_missing_checkpoint(tmp_path):
    for steps in (0, -3):
        r = cli("nm_core", "train", "--preset", "tiny", "-o", tmp_path / "run", "--steps", steps)
        one_line(r, 2, "--steps", str(steps))
    assert not (tmp_path / "run").exists()
    r = cli("nm_core", "train", "--preset", "tiny", "-o", tmp_path / "run", "--resume")
    one_line(r, 1, tmp_path / "run" / "last.pt", "no checkpoint to resume")
    assert not (tmp_path / "run").exists()


@pytest.mark.long
def test_a_truncated_log_is_named_and_a_checkpoint_warns_nothing(tmp_path):
    run = tmp_path / "run"
    r = cli("nm_core", "train", "--preset", "tiny", "-o", run, "--stop-after", 4)
    assert r.returncode == 0, r.stderr
    assert "Warning" not in r.stderr and "legend" not in r.stderr, r.stderr
    assert r.stderr.strip() == "", r.stderr
    text = (run / "log.jsonl").read_text()
    assert [json.loads(l)["step"] for l in text.splitlines()] == [1, 2, 3, 4]
    (run / "log.jsonl").write_text(text[: len(text) - 25])
    r = cli("nm_core", "train", "--preset", "tiny", "-o", run, "--resume")
    one_line(r, 1, run / "log.jsonl", "line 4")
    assert not any(p.name.startswith(".") for p in run.iterdir())


# ---------------------------------------------------------------------------- reporting
def test_verbose_and_the_debug_variable_show_the_traceback(clip, out):  # noqa: F811
    args = ["track", clip / "clip.mp4", "--marker", out / "missing.png", "-o", out / "t.json"]
    one_line(cli("markeredit", *args), 1, "missing.png", "no such file")
    for r in (cli("markeredit", *args, "--verbose"), cli("markeredit", *args, env={"MARKEREDIT_DEBUG": "1"})):
        assert r.returncode == 1
        assert "Traceback (most recent call last)" in r.stderr and "ImageError" in r.stderr, r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith("markeredit: error:")


def test_an_unexpected_exception_is_one_line_that_says_so(capsys):
    import argparse

    from nm_core.cli import dispatch

    def buggy(a):
        raise TypeError("unsupported operand")

    p = argparse.ArgumentParser(prog="tool")
    p.add_subparsers(dest="command").add_parser("go")
    assert dispatch("markeredit", p, {"go": buggy}, ["go"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["markeredit: error: internal error, TypeError: unsupported operand "
                   "(run with --verbose for the traceback)"]
    p = argparse.ArgumentParser(prog="tool")
    p.add_subparsers(dest="command").add_parser("go")
    assert dispatch("markeredit", p, {"go": buggy}, ["--verbose", "go"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "in buggy" in err


def test_version():
    import markeredit
    import nm_core

    r = cli("markeredit", "--version", quiet=False)
    assert r.returncode == 0 and r.stdout.strip() == f"markeredit {markeredit.__version__}"
    r = cli("nm_core", "--version", quiet=False)
    assert r.returncode == 0 and r.stdout.strip() == f"nm_core {nm_core.__version__}"


@pytest.mark.long
def test_warnings_go_through_logging(clip, out):  # noqa: F811
    """A marker never found: one warning line, as the logging formatter writes it."""
    from nm_core.images import save_image

    save_image(out.parent / "flat.png", np.full((60, 80, 3), 90, np.uint8))
    r = cli("markeredit", "track", clip / "clip.mp4", "--marker", out.parent / "flat.png", "-o", out / "t.json")
    assert r.returncode == 3
    assert r.stderr.strip() == f"markeredit: warning: the marker {out.parent / 'flat.png'} was not found in {clip / 'clip.mp4'}"


# ---------------------------------------------------------------------------- posed pairs a user brings
def _scene(root: Path, extra=None) -> Path:
    """A MegaDepth scene_info file in the D2-Net / LoFTR layout (object arrays)."""
    (root / "scene_info").mkdir(parents=True)
    def objects(*items):
        a = np.empty(len(items), dtype=object)
        a[:] = list(items)
        return a

    paths = objects("a.jpg", None, "b.jpg")
    K = objects(np.eye(3) * 500, None, np.eye(3) * 400)
    T = objects(np.eye(4), None, np.eye(4))
    pairs = np.empty(2, dtype=object)
    pairs[0] = ((0, 2), np.float64(0.5), np.arange(4))
    pairs[1] = ((0, 1), 0.9, None)
    arrays = dict(image_paths=paths, intrinsics=K, poses=T, pair_infos=pairs, depth_paths=paths)
    if extra is not None:
        arrays["depth_paths"] = objects("a.h5", extra, "b.h5")
    f = root / "scene_info" / "0001.npz"
    np.savez(f, **arrays)
    return f


class _Payload:
    """What a crafted scene file would hide: a call run on unpickling."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def test_scene_files_are_read_without_unpickling_code(tmp_path):
    from nm_core.sfm import UntrustedPickle, read_megadepth

    _scene(tmp_path / "good")
    views, pairs = read_megadepth(tmp_path / "good")
    assert pairs == [(0, 2)]
    assert views[0].path == tmp_path / "good" / "a.jpg" and views[2].K[0, 0] == 400
    marker = tmp_path / "ran"
    f = _scene(tmp_path / "bad", extra=_Payload(str(marker)))
    with pytest.raises(UntrustedPickle, match="--trust-sfm") as e:
        read_megadepth(tmp_path / "bad")
    assert str(f) in str(e.value) and "system" in str(e.value)
    assert not marker.exists()
    # trusted, a file with objects beyond numpy's is read as before
    from fractions import Fraction

    _scene(tmp_path / "odd", extra=Fraction(1, 3))
    with pytest.raises(UntrustedPickle):
        read_megadepth(tmp_path / "odd")
    views, _ = read_megadepth(tmp_path / "odd", trust=True)
    assert len(views) == 3


@pytest.mark.long
def test_train_names_an_untrusted_scene_file(tmp_path):
    f = _scene(tmp_path / "bad", extra=_Payload(str(tmp_path / "ran")))
    r = cli("nm_core", "train", "--preset", "tiny", "-o", tmp_path / "run", "--sfm", tmp_path / "bad")
    one_line(r, 1, f, "--trust-sfm")
    assert not (tmp_path / "ran").exists()


# ---------------------------------------------------------------------------- landing outputs
def _closed_pipe():
    """A pipe whose reading end is closed: every write to the other end fails (EPIPE)."""
    r, w = os.pipe()
    os.close(r)
    return w


@pytest.mark.parametrize("stdout", ["closed pipe", "full device"])
def test_a_summary_that_cannot_be_printed_keeps_the_outputs(clip, out, stdout):  # noqa: F811
    """The summary line is printed after the outputs land: a closed pipe (``| true``) or a
    full device (``> /dev/full``) on stdout costs the line, never the outputs."""
    e = {k: v for k, v in os.environ.items() if k != "MARKEREDIT_DEBUG"}
    fd = _closed_pipe() if stdout == "closed pipe" else os.open("/dev/full", os.O_WRONLY)
    try:
        r = subprocess.run([sys.executable, "-m", "markeredit", "track", str(clip / "marker.png"),
                            "--marker", str(clip / "marker.png"), "-o", str(out / "t.json"),
                            "--csv", str(out / "t.csv"), "--quiet"],
                           stdout=fd, stderr=subprocess.PIPE, text=True, timeout=300, env=e)
    finally:
        os.close(fd)
    one_line(r, 1, "stdout", "the outputs are in place")
    assert sorted(p.name for p in out.iterdir()) == ["t.csv", "t.json"]
    assert json.loads((out / "t.json").read_text())


# ---------------------------------------------------------------------------- resuming a run
def _steps_of(run):
    import torch

    return torch.load(run / "last.pt", weights_only=True)["step"]


@pytest.mark.long
def test_a_resume_goes_on_with_the_runs_own_config(tmp_path):
    """--resume takes the run's config from its folder: no flags go on to the run's steps
    (not the preset's), a flag that would change the run is refused and leaves it as it was,
    a larger --steps extends it."""
    run = tmp_path / "run"
    r = cli("nm_core", "train", "--preset", "tiny", "-o", run, "--steps", 4, "--stop-after", 2)
    assert r.returncode == 0, r.stderr
    config = (run / "config.json").read_bytes()
    r = cli("nm_core", "train", "-o", run, "--resume")
    assert r.returncode == 0, r.stderr
    assert _steps_of(run) == 4                          # the run's 4 steps, not tiny's 6
    assert (run / "config.json").read_bytes() == config
    for flags, word in ((["--seed", 5], "seed 0, not 5"), (["--batch", 4], "batch 2, not 4"),
                        (["--preset", "cpu-small"], "--preset cpu-small"),
                        (["--steps", 3], "not shorten it to 3")):
        before = {p.name: p.read_bytes() for p in run.iterdir()}
        r = cli("nm_core", "train", "-o", run, "--resume", *flags)
        one_line(r, 1, word)
        assert {p.name: p.read_bytes() for p in run.iterdir()} == before, flags
    r = cli("nm_core", "train", "--preset", "tiny", "-o", run, "--resume", "--steps", 6)
    assert r.returncode == 0, r.stderr
    assert _steps_of(run) == 6
    assert json.loads((run / "config.json").read_text())["steps"] == 6
    r = cli("nm_core", "train", "-o", run, "--resume", "--steps", 7, "--stop-after", 1)
    assert r.returncode == 0, r.stderr
    assert _steps_of(run) == 7


@pytest.mark.parametrize("keep", [2, 0])
@pytest.mark.long
def test_a_shortened_log_is_refused_on_resume(tmp_path, keep):
    """A log that lost its last records (or all of them) while last.pt is at a later step is
    refused, naming the log, and a refused resume leaves the run as it was (a larger
    --steps is not written into config.json)."""
    run = tmp_path / "run"
    r = cli("nm_core", "train", "--preset", "tiny", "-o", run, "--stop-after", 4)
    assert r.returncode == 0, r.stderr
    lines = (run / "log.jsonl").read_text().splitlines(keepends=True)
    (run / "log.jsonl").write_text("".join(lines[:keep]))
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    r = cli("nm_core", "train", "--preset", "tiny", "-o", run, "--resume", "--steps", 8)
    one_line(r, 1, run / "log.jsonl", "step 4", "records were lost")
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


@pytest.mark.parametrize("links", [True, False])
def test_a_failed_landing_with_overwrite_restores_the_old_outputs(tmp_path, monkeypatch, links):
    """--overwrite and a rename that fails after another output landed: the outputs that
    landed are taken back and the user's old files restored (kept aside by a hard link, or
    by a rename where links fail), and the error names the output that failed."""
    from nm_core import outputs

    if not links:
        def no_link(*a, **k):
            raise OSError(1, "links not supported here")
        monkeypatch.setattr(outputs.os, "link", no_link)
    a, b = tmp_path / "a.json", tmp_path / "b.csv"
    a.write_text("old a")
    b.write_text("old b")
    with pytest.raises(OSError) as e:
        with outputs.output_group():
            for p in (a, b):
                with outputs.atomic_output(p, overwrite=True) as t:
                    t.write_text("new")
            os.unlink(t)                 # b's temporary file vanishes: its rename fails
    assert e.value.filename == str(b)
    assert (a.read_text(), b.read_text()) == ("old a", "old b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.csv"]
    # and when every rename works, the new files land and nothing is left aside
    with outputs.output_group():
        for p in (a, b):
            with outputs.atomic_output(p, overwrite=True) as t:
                t.write_text("new")
    assert (a.read_text(), b.read_text()) == ("new", "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.csv"]


def test_an_output_that_is_not_a_regular_file_is_refused(clip, out):  # noqa: F811
    """A FIFO (or a device such as /dev/null) given as an output is refused, naming it, even
    with --overwrite: it would be replaced by a regular file."""
    fifo = out / "corners.csv"
    os.mkfifo(fifo)
    for extra in ([], ["--overwrite"]):
        r = cli("markeredit", "track", clip / "marker.png", "--marker", clip / "marker.png",
                "-o", out / "t.json", "--csv", fifo, *extra)
        one_line(r, 1, fifo, "not a regular file")
        assert fifo.is_fifo()
        nothing_in(out, "corners.csv")
    r = cli("nm_core", "match", clip / "marker.png", clip / "marker.png", "-o", out / "m.npz",
            "--viz", fifo, "--method", "sift-h", "--overwrite", quiet=False)
    one_line(r, 1, fifo, "not a regular file")
    assert fifo.is_fifo()
    nothing_in(out, "corners.csv")


@pytest.mark.parametrize("args, bad, need", [
    (["-o", "track.mp4"], "track.mp4", ".json"),
    (["-o", "t.json", "--csv", "corners.txt"], "corners.txt", ".csv"),
    (["-o", "t.json", "--maps", "maps.png"], "maps.png", ".npz"),
    (["-o", "t.json", "--maps", "maps"], "maps", "no suffix"),
])
def test_a_data_output_needs_its_suffix(clip, out, args, bad, need):  # noqa: F811
    """Track files, CSV and map archives are checked by suffix before any work, as video and
    picture outputs are: a zip named .png or JSON named .mp4 is refused."""
    t0 = time.time()
    args = [out / x if i % 2 else x for i, x in enumerate(args)]
    r = cli("markeredit", "track", clip / "clip.mp4", "--marker", clip / "marker.png", *args)
    one_line(r, 1, out / bad, need)
    assert time.time() - t0 < 30
    nothing_in(out)


def test_nm_core_data_outputs_need_their_suffix(clip, out, tmp_path):  # noqa: F811
    r = cli("nm_core", "match", clip / "marker.png", clip / "marker.png", "-o", out / "m.png",
            "--method", "sift-h", quiet=False)
    one_line(r, 1, out / "m.png", ".npz")
    r = cli("nm_core", "synth", "-o", tmp_path / "fm", "--n", 1, "--size", "64x48")
    assert r.returncode == 0, r.stderr
    r = cli("nm_core", "eval", tmp_path / "fm", "--json", out / "scores.txt")
    one_line(r, 1, out / "scores.txt", ".json")
    nothing_in(out)


def test_a_stale_temporary_file_of_a_killed_run_is_removed(clip, out):  # noqa: F811
    """kill -9 leaves a hidden .part beside the output: the next run of the same command
    removes it (unlocked, and a minute old); one that a live process holds, or that was
    written just now, is left alone."""
    stale, held, fresh = (out / f".t.{x}.part.json" for x in ("abcd1234", "held5678", "fresh901"))
    for p in (stale, held, fresh):
        p.write_text("{partial")
    old = time.time() - 300
    for p in (stale, held):
        os.utime(p, (old, old))
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys, time\n"
                               f"fd = os.open({str(held)!r}, os.O_RDONLY)\n"
                               "fcntl.flock(fd, fcntl.LOCK_EX)\nprint('locked', flush=True)\n"
                               "time.sleep(120)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        r = cli("markeredit", "track", clip / "marker.png", "--marker", clip / "marker.png",
                "-o", out / "t.json")
        one_line(r, 0, stale, "killed run")
    finally:
        holder.kill()
        holder.wait()
    assert sorted(p.name for p in out.iterdir()) == sorted([held.name, fresh.name, "t.json"])
    assert json.loads((out / "t.json").read_text())
