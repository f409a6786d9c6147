import numpy as np
import pytest

import nm_core
from nm_core.model import MarkerNet
from nm_core.model.checkpoint import CheckpointError, save_model
from nm_core.neural import default_weights
from nm_core.synth import ImagePool, make_pair
from nm_core.synth.flyingmarkers import config_for
from nm_core.training import TINY_MODEL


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


def test_an_exact_start_survives_rectification_and_upsampling(tiny_weights):
    """Only the network's residual is upsampled and composed with the start: with its step
    zeroed, a right start comes back exactly at full resolution, through both passes,
    however coarse the network's working size."""
    from dataclasses import replace

    from nm_core.synth.warps import WarpConfig

    cfg = replace(config_for("none", (120, 160), (90, 120)), warp=WarpConfig(kinds=("homography",)))
    p = make_pair(ImagePool("builtin:test"), cfg, 0, 4)
    m = nm_core.load_matcher("neural-only", weights=str(tiny_weights))
    for q in m.model.update.step.parameters():
        q.data.zero_()
    c = m.match(p.marker, p.image, init=p.map)
    np.testing.assert_allclose(c.map, p.map, atol=2e-3)


def test_the_training_target_puts_each_marker_pixel_on_itself():
    """In the image rectified by a wrong start, the target of every visible marker pixel
    reads that pixel back (no photometric change, so only resampling differs)."""
    from nm_core.geometry import sample
    from nm_core.training import flying_sample, perturbed_homography

    p = make_pair(ImagePool("builtin:test"), config_for("none", (240, 320), (120, 160)), 3, 1)
    H0 = perturbed_homography(p.map, p.valid, np.random.default_rng(0), (10.0, 12.0, 14.0))
    s = flying_sample(p, H0, (64, 80))
    marker, rect = (s[k].permute(1, 2, 0).numpy() for k in ("marker", "rect"))
    target, valid = s["target"].permute(1, 2, 0).numpy(), s["valid"].numpy()
    assert valid.mean() > 0.5
    at_target = np.abs(sample(rect, target) - marker)[valid].mean()
    at_start = np.abs(rect - marker)[valid].mean()
    # resampling alone leaves a few levels; a target that missed would read as badly as the start
    assert at_target < 0.05 and at_target < 0.75 * at_start, (at_target, at_start)


def test_bad_weights_are_clear_errors(tmp_path, pair):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        nm_core.load_matcher("neural", weights=str(bad))


@pytest.mark.skipif(not default_weights().is_file(), reason="no shipped weights in this checkout")
@pytest.mark.long
def test_shipped_weights_find_a_planar_marker():
    from dataclasses import replace

    from nm_core.metrics import endpoint_error, pck
    from nm_core.synth.warps import WarpConfig

    from nm_core.geometry import homography_map
    from nm_core.training import perturbed_homography

    cfg = replace(config_for("none", (480, 640)), warp=WarpConfig(kinds=("homography",)))
    p = make_pair(ImagePool("builtin:test"), cfg, 11, 0)
    m = nm_core.load_matcher("neural")
    c = m.match(p.marker, p.image)
    assert pck(endpoint_error(c.map, p.map), p.valid, 3) > 0.9
    # The match above may be the SIFT+H start kept as it is; the network's own part is
    # the refinement: from starts whose corners are 4 px off, it must find the marker.
    score = lambda x, t: pck(endpoint_error(x, p.map), p.valid, t)
    for seed in range(2):
        H0 = perturbed_homography(p.map, p.valid, np.random.default_rng(seed), (4.0, 4.0, 4.0))
        refined, _ = m.refine(p.marker, p.image, H0)
        start = homography_map(H0, *p.marker.shape[:2])
        assert score(refined, 3) > 0.9 and score(refined, 1) > 0.5, (score(refined, 1), score(refined, 3))
        assert score(refined, 1) > score(start, 1) + 0.4


@pytest.mark.skipif(not default_weights().is_file(), reason="no shipped weights in this checkout")
@pytest.mark.long
def test_the_shipped_refinement_beats_its_sift_start_on_bent_pairs():
    """Thin-plate-spline pairs: a homography cannot follow the bend, the refinement can."""
    from dataclasses import replace

    from nm_core.metrics import endpoint_error, pck
    from nm_core.synth.warps import WarpConfig

    cfg = replace(config_for("none", (480, 640)), warp=WarpConfig(kinds=("tps",)))
    neural, sift = nm_core.load_matcher("neural"), nm_core.load_matcher("sift-h")
    gains = []
    for i in (0, 2):
        p = make_pair(ImagePool("builtin:test"), cfg, 11, i)
        a, b = (pck(endpoint_error(m.match(p.marker, p.image).map, p.map), p.valid, 3) for m in (neural, sift))
        gains.append(a - b)
    assert min(gains) > 0.2, gains


@pytest.mark.skipif(not default_weights().is_file(), reason="no shipped weights in this checkout")
def test_the_shipped_weights_are_the_default():
    from nm_core.matchers import default_method

    assert default_method() == "neural" and nm_core.load_matcher().name == "neural"


def test_pass_grids_are_multiples_of_eight_and_capped():
    from nm_core.neural import MAX_PASS_SIDE, pass_size

    assert pass_size((192, 256), 1.0) == (192, 256)
    assert pass_size((192, 256), 2.0) == (384, 512)
    assert pass_size((190, 250), 1.5) == (288, 376)
    assert max(pass_size((480, 640), 2.0)) <= MAX_PASS_SIDE
    assert pass_size((480, 640), 2.0)[0] % 8 == 0


def test_the_fine_pass_target_puts_each_marker_pixel_on_itself():
    """The second pass's training crops: at twice the grid, along a start displaced by a
    smooth field, the target of every visible pixel reads that marker pixel back."""
    from nm_core.geometry import sample
    from nm_core.training import fine_sample

    p = make_pair(ImagePool("builtin:test"), config_for("none", (480, 640), (240, 320)), 3, 1)
    s = fine_sample(p, np.random.default_rng(0), (192, 256), 2.0, (8.0, 8.1))
    marker, rect = (s[k].permute(1, 2, 0).numpy() for k in ("marker", "rect"))
    target, valid = s["target"].permute(1, 2, 0).numpy(), s["valid"].numpy()
    assert marker.shape == rect.shape == (192, 256, 3) and valid.mean() > 0.5
    seen = valid & (target.min(-1) > 1) & (target[..., 0] < 254) & (target[..., 1] < 190)
    at_target = np.abs(sample(rect, target) - marker)[seen].mean()
    at_start = np.abs(rect - marker)[seen].mean()
    # (the crop's edge reads targets outside it: those are left out)
    assert at_target < 0.005 and at_target < 0.1 * at_start, (at_target, at_start)
    assert 0.2 < float(s["px"][valid].mean()) < 2.0


def test_a_smooth_displacement_is_inverted_exactly():
    from nm_core.geometry import pixel_grid, sample_replicate
    from nm_core.training import inverse_displacement, smooth_field

    d = smooth_field(np.random.default_rng(4), 192, 256, 12.0)
    assert np.sqrt((d ** 2).sum(-1).mean()) > 3   # the slope cap leaves a real displacement
    t = inverse_displacement(d)
    residual = np.linalg.norm(t + sample_replicate(d, t) - pixel_grid(192, 256), axis=-1)
    assert residual.max() < 0.05


@pytest.mark.skipif(not default_weights().is_file(), reason="no shipped weights in this checkout")
@pytest.mark.long
def test_the_fine_pass_sharpens_a_bend():
    """The second pass at twice the grid: the network's error is about as many working
    pixels at any size, so halving them brings more of a bend within a pixel than a second
    pass at the first one's size does."""
    from dataclasses import replace

    from nm_core.metrics import endpoint_error, pck
    from nm_core.classical import SIFT_H, KeypointHomographyMatcher
    from nm_core.neural import NeuralConfig, NeuralMatcher, RefinePass
    from nm_core.synth.warps import WarpConfig

    cfg = replace(config_for("default", (480, 640)), warp=WarpConfig(kinds=("tps",)))
    pairs = [make_pair(ImagePool("builtin:test"), cfg, 5, i) for i in range(3)]
    score = lambda m: np.mean([pck(endpoint_error(m.match(p.marker, p.image).map, p.map), p.valid, 1)
                               for p in pairs])
    sift = KeypointHomographyMatcher(SIFT_H, "sift-h")
    coarse = score(NeuralMatcher(start=sift, config=NeuralConfig(passes=(RefinePass(1.0), RefinePass(1.0)))))
    fine = score(NeuralMatcher(start=sift))
    assert fine > coarse + 0.05, (fine, coarse)


def test_the_simpler_candidate_wins_unless_a_richer_one_aligns_clearly_better(tiny_weights, monkeypatch):
    import nm_core.neural as neural

    m = neural.NeuralMatcher(tiny_weights, start=None)
    start, fitted, dense = (np.full((4, 4, 2), v, np.float32) for v in (0.0, 1.0, 2.0))
    errors = {}
    monkeypatch.setattr(neural, "detail_error", lambda mk, im, c, mask: errors[float(c[0, 0, 0])])
    pick = lambda: float(m.select(None, None, None, [start], [fitted], [dense])[0, 0, 0])
    errors.update({0.0: 10.0, 1.0: 9.9, 2.0: 9.5})   # 1% and 5% better: the start stays
    assert pick() == 0.0
    errors.update({1.0: 9.7, 2.0: 9.5})              # the fit 3% better; the dense map not 8% on it
    assert pick() == 1.0
    errors.update({1.0: 9.7, 2.0: 8.0})              # the dense map clearly better
    assert pick() == 2.0
    errors.update({1.0: 11.0, 2.0: 9.1})             # a worse fit is skipped, the dense map judged on the start
    assert pick() == 2.0


def test_the_global_match_never_starts_from_a_folded_marker(tiny_weights, pair, monkeypatch):
    """A fit to a few stray cells can mirror the marker or send it past the horizon (on one
    FlyingMarkers test pair such a start put the map 8,600 px off): the network's own start is
    then no start, and the match fails rather than answering far off."""
    import nm_core.neural as neural

    m = neural.NeuralMatcher(tiny_weights, start=None)
    mirrored = np.diag([-1.0, 1.0, 1.0])
    monkeypatch.setattr(neural.cv2, "findHomography",
                        lambda src, dst, *a, **k: (mirrored, np.ones((len(src), 1), np.uint8)))
    assert m.global_homography(pair.marker, pair.image) is None
    assert not m.match(pair.marker, pair.image).found
    monkeypatch.setattr(neural.cv2, "findHomography",
                        lambda src, dst, *a, **k: (np.eye(3), np.ones((len(src), 1), np.uint8)))
    assert m.global_homography(pair.marker, pair.image) is not None


def test_a_warm_start_refines_the_last_map_in_one_short_pass(monkeypatch):
    """In a video the last frame's map is a far better start than a fresh fit: the network
    refines along it once, with few iterations (RAFT's warm start), and does not lose it."""
    from dataclasses import replace

    import nm_core.neural as neural
    from nm_core.metrics import endpoint_error, pck
    from nm_core.synth.warps import WarpConfig

    cfg = replace(config_for("none", (480, 640)), warp=WarpConfig(kinds=("tps",)))
    p = make_pair(ImagePool("builtin:test"), cfg, 11, 0)
    m = nm_core.load_matcher("neural-only")
    steps, refine = [], m.refine
    monkeypatch.setattr(m, "refine", lambda *a, **k: (steps.append(a[4] if len(a) > 4 else k["step"]), refine(*a, **k))[1])
    last = p.map + np.float32([2.0, -1.5])         # where the marker was a frame ago
    c = m.match(p.marker, p.image, init=last)
    assert steps == list(neural.NeuralConfig().warm_passes)
    before, after = (pck(endpoint_error(x, p.map), p.valid, 1) for x in (last, c.map))
    assert after > before + 0.3, (before, after)


@pytest.mark.long
def test_a_video_track_does_not_drift_when_each_frame_starts_from_the_last():
    """Fed its own answer as the next frame's start, again and again, the network must not
    pile its errors up: each frame's error is measured afresh from the classical start, so
    the tenth answer is as good as the first."""
    from dataclasses import replace

    from nm_core.metrics import endpoint_error
    from nm_core.synth.warps import WarpConfig

    cfg = replace(config_for("none", (480, 640)), warp=WarpConfig(kinds=("tps",)))
    p = make_pair(ImagePool("builtin:test"), cfg, 11, 0)
    m = nm_core.load_matcher("neural")
    err = lambda c: float(np.median(endpoint_error(c.map, p.map)[p.valid]))
    cold = err(m.match(p.marker, p.image))
    errs, last = [], p.map
    for _ in range(10):
        c = m.match(p.marker, p.image, init=last)
        errs.append(err(c))
        last = c.map
    assert errs[-1] <= errs[0] + 0.05 and max(errs) <= 1.1 * cold + 0.05, (cold, errs)


def test_the_marker_encoding_kept_between_frames_gives_the_same_answer(pair):
    """A video reuses the marker's half of the network; the answer must be the one the whole
    network gives, for every output it is read from."""
    import torch

    from nm_core.neural import NeuralMatcher

    torch.manual_seed(0)
    net = MarkerNet(TINY_MODEL).eval()
    h, w = TINY_MODEL.work_size
    marker, image = torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)
    init = torch.rand(1, 2, h, w) * w
    with torch.no_grad():
        whole = net(marker, image, init, 3)
        reused = net(marker, image, init, 3, encoded=net.encode_marker(marker))
    for a, b in ((whole.maps[-1], reused.maps[-1]), (whole.visibility[-1], reused.visibility[-1])):
        assert torch.allclose(a, b, atol=1e-4)
    assert not torch.allclose(whole.maps[-1], net(marker, image, init, 3, encoded=net.encode_marker(image)).maps[-1])

    m = NeuralMatcher(default_weights())
    mk = np.ascontiguousarray(pair.marker[:64, :64])
    assert m.encoding(mk) is m.encoding(mk.copy())        # kept by content, not by object
    assert m.encoding(mk) is not m.encoding(mk[::-1].copy())


def test_inference_refine_is_the_forward_pass_last_stage():
    """``MarkerNet.refine`` skips what only training reads; what it returns is the forward
    pass's last map and visibility, for a warm start anywhere."""
    import torch

    torch.manual_seed(1)
    net = MarkerNet(TINY_MODEL).eval()
    h, w = TINY_MODEL.work_size
    marker, image = torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)
    init = torch.rand(1, 2, h, w) * w
    enc = net.encode_marker(marker)
    with torch.no_grad():
        for iters in (1, 3):
            whole = net(marker, image, init, iters, encoded=enc)
            fine, vis = net.refine(image, enc, init, iters)
            assert torch.allclose(fine, whole.maps[-1], atol=1e-5)
            assert torch.allclose(vis, whole.visibility[-1], atol=1e-5)
        with pytest.raises(ValueError, match="at least one iteration"):
            net.refine(image, enc, init, 0)
