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


# The posed clip: a poster filmed by a camera circling it in perspective (test_camera, test_ar).
W, H, FPS, FRAMES = 320, 240, 10, 16
MW, MH = 240, 180
FOCAL = 360.0


@pytest.fixture(scope="session")
def posed_clip(tmp_path_factory):
    """A 16-frame 320x240 clip (10 fps, with a sound track) of a poster filmed by a camera
    circling it in perspective (focal length 360 px), the poster's picture, and the camera's
    truth."""
    import cv2
    import imageio_ffmpeg
    import numpy as np

    from nm_core.images import save_image
    from nm_core.synth.camera_path import CameraPathConfig, camera_path
    from nm_core.synth.posters import make_poster

    d = tmp_path_factory.mktemp("posed")
    marker = make_poster(np.random.default_rng(11), MH, MW)
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(12), H, W), (0, 0), 4).astype(np.float32)
    path = camera_path(7, MH / MW, CameraPathConfig(frames=FRAMES, size=(W, H), focal=(FOCAL, FOCAL), tilt=50,
                                                    fill=0.55, speed=2.0))
    save_image(d / "marker.png", marker)
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f", "lavfi", "-i",
                    f"sine=frequency=330:duration={FRAMES / FPS}", "-c:a", "aac", str(d / "tone.m4a")], check=True)
    w = imageio_ffmpeg.write_frames(str(d / "clip.mp4"), (W, H), fps=FPS, quality=None,
                                    output_params=["-crf", "10"], macro_block_size=1, ffmpeg_log_level="error",
                                    audio_path=str(d / "tone.m4a"), audio_codec="copy")
    w.send(None)
    for k in range(FRAMES):
        w.send(np.ascontiguousarray(film(marker, bg, path.homography(k, (MW, MH)))))
    w.close()
    return d, path
