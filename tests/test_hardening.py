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
