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


def test_a_video_s_light_keeps_its_model_where_a_frame_alone_would_flip():
    """Errors of the two light models that hover around the margin do not flip the choice
    each frame; the other model winning clearly frame after frame takes over within a few."""
    from markeredit.light import CURVE_MARGIN, SWITCH_AFTER, LightMemory

    mem = LightMemory()
    hover = [CURVE_MARGIN - 0.02, CURVE_MARGIN + 0.03] * 6
    assert [mem.choose(r) for r in hover] == [True] * len(hover)
    changed = [mem.choose(1.05) for _ in range(SWITCH_AFTER + 2)]
    assert changed.index(False) == SWITCH_AFTER - 1 and all(not c for c in changed[SWITCH_AFTER - 1:])
    mem.reset()
    assert mem.choose(CURVE_MARGIN + 0.03) is False     # a fresh start decides on the frame alone


def _print_and_camera():
    """A print whose left half spans every red level and whose right half only a few, filmed
    by a camera whose red is lifted (gamma 0.7)."""
    rng = np.random.default_rng(2)
    marker = rng.integers(0, 256, (96, 128, 3)).astype(np.uint8)
    marker[:, 64:, 0] = rng.integers(120, 160, (96, 64))
    gammas = np.array([0.7, 1.0, 1.0])
    frame = (255 * (marker / 255.0) ** gammas).astype(np.float32)
    return marker, frame, gammas


def test_the_tone_curve_holds_where_a_frame_cannot_measure_it():
    """Where a hand hides the part of the print that spans the red levels, that frame cannot
    measure red's curve: a video keeps the one the frames before measured (alone, the frame
    would fall back to a linear red, and the insert's red would jump)."""
    from markeredit.light import LightMemory, estimate_light

    marker, frame, gammas = _print_and_camera()
    whole = np.ones(marker.shape[:2], bool)
    right = whole.copy()
    right[:, :64] = False
    mem = LightMemory()
    with_memory, alone = [], []
    for k in range(8):
        covered = whole if k % 2 == 0 else right
        with_memory.append(_fitted(estimate_light(frame, marker, covered, 6.0, curve=True, memory=mem).tone)[0])
        alone.append(_fitted(estimate_light(frame, marker, covered, 6.0, curve=True).tone)[0])
    assert np.abs(np.array(with_memory) - gammas[0]).max() < 0.03, with_memory
    assert np.abs(np.array(alone[1::2]) - 1.0).max() < 1e-3            # the frame alone: linear red


def test_a_one_frame_misreading_of_the_curve_is_held_and_a_real_change_passes():
    from markeredit.light import GAMMA_STEP, SWITCH_AFTER, LightMemory

    mem = LightMemory()
    steady = np.array([0.8, 1.0, 1.2])
    used = []
    for g in [steady] * 4 + [steady + [3 * GAMMA_STEP, 0, 0]] + [steady] * 3 + [steady - [0.3, 0, 0]] * 5:
        used.append(mem.fill(g)[0])
        mem.remember(g)
    assert used[4] == pytest.approx(0.8)          # the one-frame jump is not taken
    assert used[8:8 + SWITCH_AFTER - 1] == pytest.approx([0.8] * (SWITCH_AFTER - 1))
    assert used[8 + SWITCH_AFTER - 1:] == pytest.approx([0.5] * (5 - SWITCH_AFTER + 1))   # the change passes


def test_a_video_s_renderer_remembers_each_surface_s_light_and_forgets_it_when_lost():
    """The renderer keeps one light memory per surface: after a frame it holds that frame's
    choice, and a frame where the marker is lost clears it."""
    from markeredit.composite import Layer
    from markeredit.options import RenderOptions
    from markeredit.render import Renderer, Surface
    from markeredit.tracker import TrackState
    from nm_core.synth.posters import make_poster

    marker = make_poster(np.random.default_rng(3), 120, 160)
    frame = np.full((180, 220, 3), 40, np.uint8)
    frame[30:150, 30:190] = (255 * (marker / 255.0) ** 0.7).astype(np.uint8)   # a lifted camera
    H = np.array([[1.0, 0, 30], [0, 1.0, 30], [0, 0, 1]])
    r = Renderer([Surface(marker, Layer(marker, np.ones((120, 160), np.float32)))], RenderOptions())
    r.draw(frame, [TrackState(0, homography=H, visible=True, alpha=1.0, mean_confidence=1.0)])
    assert r.lights[0].curved is True and r.lights[0].gammas is not None
    r.draw(frame, [TrackState(1)])
    assert r.lights[0].curved is None and r.lights[0].gammas is None


def test_right_after_a_change_passes_a_one_frame_misreading_is_still_held():
    from markeredit.light import SWITCH_AFTER, LightMemory

    mem = LightMemory()
    seq = [np.array([0.8, 1.0, 1.0])] * 3 + [np.array([0.5, 1.0, 1.0])] * SWITCH_AFTER + [np.array([0.8, 1.0, 1.0])]
    used = []
    for g in seq:
        used.append(mem.fill(g)[0])
        mem.remember(g)
    assert used[3 + SWITCH_AFTER - 1] == pytest.approx(0.5)   # the change has passed ...
    assert used[-1] == pytest.approx(0.5)                      # ... and a jump back at once is held
