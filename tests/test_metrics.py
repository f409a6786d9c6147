import numpy as np

from nm_core.geometry import pixel_grid
from nm_core.metrics import endpoint_error, masked_psnr, masked_ssim, pck


def test_exact_map_gives_pck_one_and_epe_zero():
    gt = pixel_grid(20, 30).astype(np.float32)
    valid = np.ones((20, 30), bool)
    epe = endpoint_error(gt, gt)
    assert epe.max() == 0
    assert pck(epe, valid, 1) == 1.0


def test_known_shift_gives_known_epe():
    gt = pixel_grid(20, 30).astype(np.float32)
    pred = gt + np.float32([3.0, 4.0])  # a 5 px error everywhere
    valid = np.ones((20, 30), bool)
    epe = endpoint_error(pred, gt)
    np.testing.assert_allclose(epe, 5.0)
    assert pck(epe, valid, 3) == 0.0 and pck(epe, valid, 5.01) == 1.0


def test_nan_prediction_counts_as_wrong_and_invalid_pixels_are_ignored():
    gt = pixel_grid(10, 10).astype(np.float32)
    pred = gt.copy()
    pred[:5] = np.nan
    valid = np.ones((10, 10), bool)
    assert pck(endpoint_error(pred, gt), valid, 1) == 0.5
    valid[:5] = False
    assert pck(endpoint_error(pred, gt), valid, 1) == 1.0


def test_psnr_and_ssim_hand_cases():
    rng = np.random.default_rng(0)
    a = (rng.random((40, 40, 3)) * 200).astype(np.uint8)
    mask = np.ones((40, 40), bool)
    assert masked_psnr(a, a, mask) == float("inf")
    b = a + np.uint8(10)  # mse 100
    np.testing.assert_allclose(masked_psnr(a, b, mask), 10 * np.log10(255 ** 2 / 100))
    assert abs(masked_ssim(a, a, mask) - 1.0) < 1e-9
    assert masked_ssim(a, 255 - a, mask) < 0
