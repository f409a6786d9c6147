"""Following a flat marker from frame to frame without keypoint detection (nm_core/follow.py)."""
import numpy as np

from nm_core.follow import follow
from nm_core.geometry import homography_map, marker_corners, pixel_grid, warp_marker
from nm_core.synth.posters import make_poster

HM, WM = 240, 320
H = np.array([[1.1, 0.05, 60.0], [-0.03, 1.05, 40.0], [2e-5, 1e-5, 1.0]])


def _moved(H0: np.ndarray, dx: float, dy: float, degrees: float) -> np.ndarray:
    """``H0`` moved in the image by a rotation about (260, 200) and a shift."""
    a = np.radians(degrees)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    T = np.array([[1, 0, 260 + dx], [0, 1, 200 + dy], [0, 0, 1]]) @ R @ np.array([[1, 0, -260], [0, 1, -200], [0, 0, 1]])
    return T @ H0


def _image(marker, m, light: float = 1.0, noise: float = 0.0, seed: int = 0):
    bg = np.random.default_rng(1).integers(60, 120, (400, 520, 3)).astype(np.uint8)
    warped, covered = warp_marker(marker, m, bg.shape[:2])
    img = np.where(covered[..., None], warped, bg).astype(np.float64) * light
    img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _corner_error(Ha, Hb) -> float:
    return float(np.abs(marker_corners(Ha, HM, WM) - marker_corners(Hb, HM, WM)).max())


MARKER = make_poster(np.random.default_rng(7), HM, WM)


def test_a_flat_marker_is_followed_to_where_it_moved():
    image = _image(MARKER, homography_map(H, HM, WM))
    last = _moved(H, 7.0, -4.0, 1.5)                  # where it was in the last frame
    assert _corner_error(last, H) > 8.0
    got = follow(MARKER, image, last)
    assert got is not None and _corner_error(got, H) < 0.15, None if got is None else _corner_error(got, H)


def test_it_is_followed_in_dim_noisy_light():
    image = _image(MARKER, homography_map(H, HM, WM), light=0.25, noise=3.0)
    got = follow(MARKER, image, _moved(H, -5.0, 3.0, -1.0))
    assert got is not None and _corner_error(got, H) < 0.3, None if got is None else _corner_error(got, H)


def test_following_its_own_answer_does_not_drift():
    """Each frame is measured against the marker, not the last frame: 30 frames of a poster
    drifting 3 px a frame end as exact as the first."""
    est, truth = H, H
    for k in range(30):
        truth = _moved(truth, 3.0, 1.0 if k % 2 else -1.0, 0.2)
        est = follow(MARKER, _image(MARKER, homography_map(truth, HM, WM), noise=2.0, seed=k), est)
        assert est is not None
    assert _corner_error(est, truth) < 0.2, _corner_error(est, truth)


def test_a_bent_marker_is_not_followed():
    """Points that do not agree with one homography give no answer: the caller's keypoints and
    flow then follow the bend."""
    g = pixel_grid(HM, WM)
    bump = np.sin(np.pi * g[..., 0] / (WM - 1)) * np.sin(np.pi * g[..., 1] / (HM - 1))
    bent = (homography_map(H, HM, WM) + 12.0 * bump[..., None] * np.array([0.6, 1.0])).astype(np.float32)
    assert follow(MARKER, _image(MARKER, bent), H) is None


def test_nothing_is_followed_where_the_marker_is_not():
    other = make_poster(np.random.default_rng(11), HM, WM)
    assert follow(MARKER, _image(other, homography_map(H, HM, WM)), H) is None


# A print larger than it is shown: followed on a working grid a third of its size, where the
# pixel-centre scaling between the two matters.
BIG = make_poster(np.random.default_rng(7), 720, 960)
H_BIG = np.array([[0.34, 0.02, 100.0], [-0.01, 0.33, 80.0], [1e-5, 5e-6, 1.0]])


def _big_error(Ha, Hb) -> float:
    return float(np.abs(marker_corners(Ha, 720, 960) - marker_corners(Hb, 720, 960)).max())


def test_a_large_print_is_followed_on_its_working_grid():
    image = _image(BIG, homography_map(H_BIG, 720, 960))
    got = follow(BIG, image, _moved(H_BIG, 5.0, 3.0, 0.5))
    assert got is not None and _big_error(got, H_BIG) < 0.15, None if got is None else _big_error(got, H_BIG)


def test_a_turn_is_followed_without_lag():
    """One Lucas-Kanade pass under-shoots a turn; the correction is followed once more."""
    image = _image(BIG, homography_map(H_BIG, 720, 960))
    for degrees in (1.5, 4.0):
        got = follow(BIG, image, _moved(H_BIG, 0.0, 0.0, degrees))
        assert got is not None and _big_error(got, H_BIG) < 0.15, (degrees, None if got is None else _big_error(got, H_BIG))


def test_the_video_matcher_follows_a_flat_marker_and_checks_it():
    """In a video the matcher's answer after a flat frame is the followed one, exact, and a
    frame where the marker is gone is not followed (its detail does not correlate)."""
    from nm_core import load_matcher

    matcher = load_matcher("sift-h+flow")
    truth, last = H, homography_map(_moved(H, 4.0, -2.0, 1.0), HM, WM)
    for k in range(5):
        truth = _moved(truth, 2.0, 1.0, 0.5)
        image = _image(MARKER, homography_map(truth, HM, WM), noise=2.0, seed=k)
        assert matcher.followed(MARKER, image, last) is not None
        c = matcher.match(MARKER, image, init=last)
        assert _corner_error(c.homography, truth) < 0.15, _corner_error(c.homography, truth)
        last = c.map
    other = _image(make_poster(np.random.default_rng(11), HM, WM), homography_map(truth, HM, WM))
    assert matcher.followed(MARKER, other, last) is None
