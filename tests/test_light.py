"""The light a frame shows on the marker: the camera's tone curve, read from the print."""
import numpy as np
import pytest

from markeredit.light import tone_curve

GAMMAS = np.array([0.6, 1.0, 1.8])   # per channel: lifted, linear, darkened


def _fitted(lut: np.ndarray) -> np.ndarray:
    """Each channel's exponent, read back from its lookup table at mid-grey."""
    return np.log(lut[:, 128] / 255) / np.log(128 / 255)


@pytest.mark.parametrize("covered_share", [0.0, 0.1])
def test_the_tone_curve_is_the_cameras_even_where_something_covers_the_print(covered_share):
    """A camera with a different gamma per channel films every level of a print; a white
    occluder over a tenth of it, which the matte has not found yet, barely moves the curve
    (bin medians, not means)."""
    rng = np.random.default_rng(0)
    marker = rng.integers(0, 256, (120, 160, 3)).astype(np.uint8)
    frame = (255 * (marker / 255.0) ** GAMMAS).astype(np.float32)
    frame[:, :int(covered_share * 160)] = 250.0
    got = _fitted(tone_curve(frame, marker, np.ones(marker.shape[:2], bool)))
    assert np.abs(got - GAMMAS).max() < (1e-3 if covered_share == 0 else 0.04), got


def test_each_bin_takes_the_median_of_its_own_pixels():
    """The curve's points are the medians of the frame values whose marker level falls in each
    bin (the runs in any order, odd and even), exactly as np.median gives them."""
    from markeredit.light import TONE_BINS, _bin_medians

    rng = np.random.default_rng(1)
    m = rng.integers(0, 256, 5001).astype(np.uint8)
    f = (rng.random(m.size) * 255).astype(np.float32)
    b = (m * (TONE_BINS / 256.0)).astype(np.int64)
    order = np.argsort(b, kind="stable")
    n = np.bincount(b, minlength=TONE_BINS)
    bounds, use = np.concatenate([[0], np.cumsum(n)]), np.arange(TONE_BINS)
    want = [np.median(f[b == i].astype(np.float64)) for i in use]
    assert {len(f[b == i]) % 2 for i in use} == {0, 1}
    np.testing.assert_array_equal(_bin_medians(f[order], bounds, use), want)
