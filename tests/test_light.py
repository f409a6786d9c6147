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
