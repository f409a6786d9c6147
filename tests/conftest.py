import os
import subprocess
import sys
from pathlib import Path

import pytest

# An optional folder of test footage (the Oxford sequences, real photos and videos):
# NM_TEST_DATA, else a "shared/data" folder beside the checkout. Tests that need it skip
# without it.
SHARED = Path(os.environ.get("NM_TEST_DATA")
              or Path(__file__).resolve().parents[2] / "shared" / "data")


@pytest.fixture
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"no test footage folder at {SHARED} (set NM_TEST_DATA)")
    return SHARED


def run_cli(module: str, *args, cwd=None) -> subprocess.CompletedProcess:
    """Run ``python -m module args`` and capture its output."""
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def assert_clean_error(r: subprocess.CompletedProcess, *words: str) -> None:
    """A user-facing failure: non-zero exit, one line on stderr, no traceback."""
    assert r.returncode != 0
    err = r.stderr.strip()
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err


def film(picture, background, H, supersample: int = 4):
    """``picture`` ``(h, w, 3)`` uint8 filmed over ``background`` ``(H, W, 3)`` at the
    marker->frame homography ``H``, as a camera would: rendered ``supersample`` times finer
    and area-averaged, so its edges are anti-aliased."""
    import cv2
    import numpy as np

    from nm_core.geometry import scale_matrix

    h, w = background.shape[:2]
    big = (w * supersample, h * supersample)
    Hs = scale_matrix(supersample, supersample) @ H
    warped = cv2.warpPerspective(picture, Hs, big, flags=cv2.INTER_LINEAR).astype(np.float32)
    cover = cv2.warpPerspective(np.ones(picture.shape[:2], np.float32), Hs, big)
    warped = cv2.resize(warped, (w, h), interpolation=cv2.INTER_AREA)
    a = cv2.resize(cover, (w, h), interpolation=cv2.INTER_AREA)[..., None]
    return np.clip(background * (1 - a) + warped + 0.5, 0, 255).astype(np.uint8)
