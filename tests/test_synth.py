from dataclasses import replace

import cv2
import numpy as np
import pytest

from nm_core.geometry import pixel_grid, sample
from nm_core.synth import ImagePool, make_pair
from nm_core.synth.flyingmarkers import config_for
from nm_core.synth.warps import TPS, WarpConfig, random_warp


@pytest.fixture(scope="module")
def pool():
    return ImagePool("builtin:test")


def test_pairs_are_deterministic(pool):
    cfg = config_for("default", (96, 128))
    a, b = make_pair(pool, cfg, 5, 3), make_pair(pool, cfg, 5, 3)
    for k in ("marker", "image", "image_ref", "map", "valid"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    c = make_pair(pool, cfg, 5, 4)
    assert not np.array_equal(a.image, c.image)


class SmoothPool:
    """Markers without high frequencies, so resampling them twice is nearly lossless."""

    def __init__(self, pool):
        self.pool, self.photos = pool, pool.photos

    def marker(self, rng, h, w):
        marker, source = self.pool.marker(rng, h, w)
        return cv2.GaussianBlur(marker, (0, 0), 6), source

    def background(self, rng, h, w, exclude=-1):
        return self.pool.background(rng, h, w, exclude)


@pytest.mark.parametrize("index", range(6))
def test_sampling_the_image_at_the_truth_reproduces_the_marker(pool, index):
    cfg = config_for("none", (240, 320))
    p = make_pair(SmoothPool(pool), cfg, 0, index)
    assert p.valid.mean() > 0.3
    rec = sample(p.image, p.map).astype(np.float64)
    # the marker's outermost pixels blend with the background (anti-aliased edge)
    inner = cv2.erode(p.valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    err = np.abs(rec - p.marker)[inner]
    assert err.mean() < 1.0, (p.kind, err.mean())
    np.testing.assert_array_equal(p.image, p.image_ref)  # photometric none changes nothing


def test_occluded_and_outside_pixels_are_invalid(pool):
    cfg = config_for("harsh", (120, 160))
    cfg = replace(cfg, photometric=replace(cfg.photometric, p_occluder=1.0))
    p = make_pair(pool, cfg, 1, 0)
    inside = (p.map[..., 0] >= -0.5) & (p.map[..., 0] <= 159.5) & \
             (p.map[..., 1] >= -0.5) & (p.map[..., 1] <= 119.5)
    assert not (p.valid & ~inside).any()
    assert (inside & ~p.valid).sum() > 0  # some marker pixels are hidden by occluders


def test_all_warp_kinds_are_drawn_and_bends_invert():
    rng = np.random.default_rng(0)
    kinds = set()
    for _ in range(30):
        w = random_warp(rng, WarpConfig(), (60, 80), (120, 160))
        kinds.add(w.kind)
        p = pixel_grid(60, 80)[::7, ::7].reshape(-1, 2)
        back = w.inverse(w.forward(p))
        np.testing.assert_allclose(back, p, atol=1e-3)
    assert kinds == {"affine", "homography", "tps"}


def test_tps_interpolates_its_control_points():
    rng = np.random.default_rng(3)
    src = rng.uniform(-1, 1, (6, 2))
    dst = src + rng.uniform(-0.2, 0.2, (6, 2))
    t = TPS.fit(src, dst)
    np.testing.assert_allclose(t(src), dst, atol=1e-9)
    p = rng.uniform(-1, 1, (5, 2))
    eps = 1e-6
    num = np.stack([(t(p + [eps, 0]) - t(p - [eps, 0])) / (2 * eps),
                    (t(p + [0, eps]) - t(p - [0, eps])) / (2 * eps)], -1)
    np.testing.assert_allclose(t.jacobian(p), num, atol=1e-5)


def test_user_folder_pool(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"{i}.png"), (rng.random((50, 70, 3)) * 255).astype(np.uint8))
    p = make_pair(ImagePool(tmp_path), config_for("default", (64, 96)), 0, 0)
    assert p.image.shape == (64, 96, 3)


def test_the_background_is_never_cut_from_the_markers_photo(tmp_path):
    """A background cut from the marker's own photo shows the marker twice (once unwarped),
    and a matcher that finds that copy is marked wrong: every pair's background comes from
    another photo than its marker."""
    rng = np.random.default_rng(0)
    for i, colour in enumerate([(0, 0, 255), (0, 255, 0), (255, 0, 0)]):
        noise = rng.integers(0, 40, (60, 80, 3))
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.clip(np.array(colour) * 0.8 + noise, 0, 255).astype(np.uint8))
    cfg = config_for("none", (64, 96), marker_size=(32, 48))
    for index in range(30):
        p = make_pair(ImagePool(tmp_path), cfg, 0, index)
        covered = np.zeros(p.image.shape[:2], np.uint8)
        hull = cv2.convexHull(p.map.reshape(-1, 2).astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(covered, hull, 1)
        behind = cv2.dilate(covered, np.ones((5, 5), np.uint8)) == 0
        assert behind.sum() > 50, index
        assert p.image[behind].mean(0).argmax() != p.marker.reshape(-1, 3).mean(0).argmax(), index
