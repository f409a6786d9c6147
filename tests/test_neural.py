import numpy as np
import pytest

import nm_core
from nm_core.model import MarkerNet
from nm_core.model.checkpoint import CheckpointError, save_model
from nm_core.neural import default_weights
from nm_core.synth import ImagePool, make_pair
from nm_core.synth.flyingmarkers import config_for
from nm_core.train import TINY_MODEL


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    p = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_model(p, MarkerNet(TINY_MODEL))
    return p


@pytest.fixture(scope="module")
def pair():
    return make_pair(ImagePool("builtin:test"), config_for("none", (120, 160), (90, 120)), 0, 4)


@pytest.mark.parametrize("method", ["neural", "neural-only"])
def test_neural_matchers_honour_the_contract(tiny_weights, pair, method):
    m = nm_core.load_matcher(method, weights=str(tiny_weights))
    c = m.match(pair.marker, pair.image)
    assert c.map.shape == (90, 120, 2) and c.map.dtype == np.float32
    assert c.confidence.shape == (90, 120) and c.confidence.dtype == np.float32
    assert 0 <= c.confidence.min() and c.confidence.max() <= 1
    assert c.homography is None or c.homography.shape == (3, 3)


def test_an_exact_warm_start_survives_upsampling(tiny_weights, pair):
    """Only the network's change is upsampled: with its step zeroed, the start comes back
    exactly at full resolution, however coarse the network's working size."""
    m = nm_core.load_matcher("neural-only", weights=str(tiny_weights))
    for p in m.model.update.step.parameters():
        p.data.zero_()
    c = m.match(pair.marker, pair.image, init=pair.map)
    np.testing.assert_allclose(c.map, pair.map, atol=1e-3)


def test_bad_weights_are_clear_errors(tmp_path, pair):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        nm_core.load_matcher("neural", weights=str(bad))


@pytest.mark.skipif(not default_weights().is_file(), reason="no shipped weights in this checkout")
def test_shipped_weights_find_a_planar_marker():
    from dataclasses import replace

    from nm_core.metrics import endpoint_error, pck
    from nm_core.synth.warps import WarpConfig

    cfg = replace(config_for("none", (480, 640)), warp=WarpConfig(kinds=("homography",)))
    p = make_pair(ImagePool("builtin:test"), cfg, 11, 0)
    c = nm_core.load_matcher("neural").match(p.marker, p.image)
    assert pck(endpoint_error(c.map, p.map), p.valid, 3) > 0.9
