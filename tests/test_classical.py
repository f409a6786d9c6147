import numpy as np
import pytest

import nm_core
from nm_core.metrics import endpoint_error
from nm_core.synth import ImagePool, make_pair
from nm_core.synth.flyingmarkers import config_for
from nm_core.synth.warps import WarpConfig
from dataclasses import replace


@pytest.mark.parametrize("method", ["sift-h", "orb-h"])
def test_baseline_recovers_a_known_homography(method):
    cfg = replace(config_for("none", (480, 640)), warp=WarpConfig(kinds=("homography",)))
    p = make_pair(ImagePool("builtin:test"), cfg, 2, 1)
    c = nm_core.load_matcher(method).match(p.marker, p.image)
    assert c.found and c.homography is not None
    epe = endpoint_error(c.map, p.map)[p.valid]
    assert np.median(epe) < 1.0 and (epe < 3).mean() > 0.95, (np.median(epe), (epe < 3).mean())
    assert c.map.dtype == np.float32 and c.map.shape == (480, 640, 2)
    assert c.confidence.dtype == np.float32 and 0 <= c.confidence.min() <= c.confidence.max() <= 1


@pytest.mark.parametrize("method", ["sift-h", "orb-h"])
def test_baseline_failure_is_nan_and_zero_not_an_exception(method):
    flat = np.full((120, 160, 3), 128, np.uint8)
    c = nm_core.load_matcher(method).match(flat, flat)
    assert not c.found and c.homography is None
    assert np.isnan(c.map).all() and (c.confidence == 0).all()


def test_unknown_method_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown method"):
        nm_core.load_matcher("nope")



def test_a_hint_narrows_the_search_and_a_wrong_hint_fails_instead_of_guessing():
    """Video tracking hands sift-h the last frame's map: keypoints are then detected only in a
    window around it. The marker near the hint is found as without one; a hint far from it
    (the marker jumped: a cut) finds nothing, and the tracker then searches the whole frame."""
    import cv2

    from nm_core.classical import search_window
    from nm_core.geometry import homography_map
    from nm_core.synth.flyingmarkers import render
    from nm_core.synth.pool import _skimage_photos
    from nm_core.synth.posters import make_poster
    from nm_core.synth.warps import Warp

    photos = _skimage_photos("test")
    poster = make_poster(np.random.default_rng(5), 150, 200, list(photos))
    bg = cv2.resize(photos[2], (640, 480), interpolation=cv2.INTER_AREA)
    H = np.array([[0.9, 0.1, 60], [-0.05, 1.0, 80], [1e-4, 0, 1.0]])     # in the upper left
    img, _ = render(poster, bg, Warp(H, (150, 200), None, "tps"))
    truth = homography_map(H, 150, 200)
    m = nm_core.load_matcher("sift-h")
    near = truth + np.float32([4, -3])                       # where it was one frame ago
    x0, y0, x1, y1 = search_window(near, 480, 640, 0.15)
    assert x0 % 16 == 0 and y0 % 16 == 0 and (x1 - x0) * (y1 - y0) < 0.5 * 480 * 640
    c = m.match(poster, img, init=near)
    assert c.found and np.median(endpoint_error(c.map, truth)) < 0.5
    far = truth + np.float32([380, 250])                     # the lower right: nothing there
    assert not m.match(poster, img, init=far).found
    assert m.match(poster, img).found
    assert search_window(np.full((4, 4, 2), np.nan), 480, 640, 0.15) is None


def test_only_homographies_that_can_show_the_marker_are_plausible():
    from nm_core.geometry import is_plausible_homography

    assert is_plausible_homography(np.eye(3), 100, 200)
    assert is_plausible_homography(np.array([[0.5, 0.1, 40], [0.0, 0.6, 30], [4e-4, 0, 1]]), 100, 200)
    assert not is_plausible_homography(np.diag([-1.0, 1.0, 1.0]), 100, 200)         # mirrored
    assert not is_plausible_homography(np.array([[1.0, 2.0, 0], [0.5, 1.0, 0], [0, 0, 1]]), 100, 200)  # a line
    assert not is_plausible_homography(np.diag([0.05, 0.05, 1.0]), 100, 200)        # a few pixels
    assert not is_plausible_homography(np.array([[1.0, 0, 0], [0, 1, 0], [-0.0099, 0, 1]]), 100, 200)  # near the horizon


def test_a_fit_that_cannot_show_the_marker_is_set_aside_for_the_true_one():
    """Matches on a repeated pattern or a cluster can agree on a homography that cannot show
    the marker (here: one that puts its left side near the horizon) with more inliers than
    the true one; it is rejected and the fit repeated on the rest."""
    from nm_core.classical import KeypointHomographyMatcher, SIFT_H
    from nm_core.geometry import apply_homography

    rng = np.random.default_rng(0)
    H = np.array([[0.8, 0.1, 50], [-0.1, 0.9, 40], [2e-4, 1e-4, 1]])
    src_true = rng.uniform(0, [200, 100], (30, 2))
    src_wrong = rng.uniform(0, [200, 100], (60, 2))
    wrong = np.array([[1.0, 0, 0], [0, 1, 0], [-0.0099, 0, 1]])
    src = np.concatenate([src_true, src_wrong])
    dst = np.concatenate([apply_homography(H, src_true), apply_homography(wrong, src_wrong)])
    dst += rng.normal(0, 0.3, dst.shape)
    got, n = KeypointHomographyMatcher(SIFT_H, "sift-h")._fit(src, dst, 100, 200)
    assert got is not None and 25 <= n <= 32
    corners = np.float64([[0, 0], [199, 0], [199, 99], [0, 99]])
    assert np.abs(apply_homography(got, corners) - apply_homography(H, corners)).max() < 1.0


def test_guided_matching_recovers_matches_the_ratio_test_drops_on_a_repeat():
    """A detail that repeats elsewhere in the image fails Lowe's ratio test (two equally
    good candidates); near where the homography puts it only the true one competes. A lone
    candidate there whose descriptor is not one of the two best anywhere is not taken."""
    from nm_core.classical import guided_matches

    rng = np.random.default_rng(1)
    k1 = rng.uniform(0, 100, (50, 2))
    d1 = rng.normal(size=(50, 32)).astype(np.float32)
    k2 = np.concatenate([k1 + [20, 10], k1 + [300, 0]])                 # every detail twice
    d2 = np.concatenate([d1, d1 + 0.01]).astype(np.float32)
    second = np.linalg.norm(d1 - (d1 + 0.01), axis=1)                   # the repeat's distance
    src, dst = guided_matches(k1, d1, k2, d2, k1 + [20, 10], 5.0, 0.8, second)
    assert len(src) == 50 and np.abs(dst - src - [20, 10]).max() < 1e-9
    far = rng.normal(size=(50, 32)).astype(np.float32)                   # unrelated descriptors there
    src, _ = guided_matches(k1, d1, k1 + [20, 10], far, k1 + [20, 10], 5.0, 0.8, second)
    assert len(src) == 0


def test_two_markers_matched_in_turn_keep_their_keypoints():
    """Several markers tracked through one video share a matcher: each marker's keypoints are
    found once, not again every time the other marker was matched in between."""
    from nm_core.synth.posters import make_poster

    m = nm_core.load_matcher("sift-h")
    a, b = (make_poster(np.random.default_rng(s), 120, 160) for s in (1, 2))
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[20:140, 10:170], frame[100:220, 150:310] = a, b
    calls = []
    detect = m._features
    m._features = lambda img: calls.append(img.shape) or detect(img)
    for _ in range(3):
        for marker in (a, b):
            assert m.match(marker, frame).homography is not None
    assert calls.count((120, 160, 3)) == 2, calls      # once per marker; the frame every time
