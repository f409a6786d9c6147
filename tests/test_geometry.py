import numpy as np

from nm_core.geometry import (apply_homography, fit_homography, homography_map, invert_map,
                              pixel_grid, resize_map, sample, scale_matrix, warp_marker)

H = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, 10.0], [1e-4, 2e-4, 1.0]])


def test_homography_round_trip():
    pts = np.random.default_rng(0).uniform(0, 300, (50, 2))
    back = apply_homography(np.linalg.inv(H), apply_homography(H, pts))
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_homography_map_matches_hand_computation():
    m = homography_map(H, 4, 5)
    x, y = 3, 2
    p = H @ [x, y, 1]
    np.testing.assert_allclose(m[y, x], p[:2] / p[2], rtol=1e-6)


def test_scale_matrix_maps_pixel_edges():
    S = scale_matrix(0.5, 0.5)
    # the left edge of pixel 0 (-0.5) stays at the left edge; pixel centres 0 and 1 meet at 0
    np.testing.assert_allclose(apply_homography(S, np.array([[-0.5, -0.5], [0.5, 0.5]])),
                               [[-0.5, -0.5], [0.0, 0.0]])


def test_resize_map_keeps_a_homography():
    big = homography_map(H, 40, 60)
    small = resize_map(big, 20, 30)
    S = scale_matrix(60 / 30, 40 / 20)  # small-grid pixel -> big-grid pixel
    expect = homography_map(H @ S, 20, 30)
    np.testing.assert_allclose(small, expect, atol=0.05)


def test_fit_homography_recovers_h():
    m = homography_map(H, 60, 80)
    Hf = fit_homography(m)
    np.testing.assert_allclose(apply_homography(Hf, pixel_grid(60, 80)), m, atol=1e-3)


def test_invert_map_inverts_a_homography():
    m = homography_map(H, 60, 80)
    inv = invert_map(m, (120, 140))
    ok = np.isfinite(inv).all(-1)
    assert ok.sum() > 0.2 * ok.size
    expect = apply_homography(np.linalg.inv(H), pixel_grid(120, 140))
    # bilinear interpolation of a projective map is exact only to a few hundredths
    np.testing.assert_allclose(inv[ok], expect[ok], atol=0.05)


def test_sample_and_warp_marker_agree():
    rng = np.random.default_rng(1)
    marker = (rng.random((30, 40, 3)) * 255).astype(np.uint8)
    Hs = np.array([[1.0, 0, 5.0], [0, 1.0, 7.0], [0, 0, 1.0]])  # integer shift: exact
    m = homography_map(Hs, 30, 40)
    warped, cov = warp_marker(marker, m, (50, 60))
    np.testing.assert_array_equal(warped[7:37, 5:45], marker)
    assert cov[7:37, 5:45].all() and not cov[:7].any()
    np.testing.assert_array_equal(sample(warped, m), marker)


def test_nan_points_sample_border():
    img = np.full((5, 5), 200, np.uint8)
    m = np.full((2, 2, 2), np.nan, np.float32)
    assert (sample(img, m) == 0).all()


def test_homography_map_is_apply_homography_on_the_grid_points_at_infinity_included():
    H = np.array([[0.9, 0.1, 30.0], [0.05, 1.1, -20.0], [-0.01, 0.0, 1.0]])   # x = 100: at infinity
    want = apply_homography(H, pixel_grid(40, 150)).astype(np.float32)
    got = homography_map(H, 40, 150)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    assert np.isnan(got[:, 100]).all()
    np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(pixel_grid(40, 150, stride=8), pixel_grid(40, 150)[::8, ::8])
