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
