import numpy as np
import pytest

from markeredit.composite import Layer, composite
from markeredit.motionblur import Motion
from markeredit.tracker import TrackState
from nm_core.synth.photometric import motion_blur
from nm_core.synth.posters import make_poster


def _state(H):
    return TrackState(5, homography=H, visible=True, alpha=1.0, mean_confidence=1.0)


def test_motion_blur_and_grain_reach_the_insert():
    """A blurred, noisy frame of the marker: the ad gets the same blur and noise."""
    rng = np.random.default_rng(0)
    marker = make_poster(np.random.default_rng(4), 120, 160)
    H = np.array([[1.0, 0, 40], [0, 1.0, 30], [0, 0, 1]])
    frame = np.full((200, 240, 3), 128, np.float32)
    frame[30:150, 40:200] = motion_blur(marker.astype(np.float32), 6.0, 0.0)
    frame = np.clip(frame + rng.normal(0, 4.0, frame.shape), 0, 255).astype(np.uint8)
    ad = np.full((120, 160, 3), 100, np.uint8)
    ad[:, ::16] = 255                      # thin vertical lines: blur spreads them
    layer = Layer(ad, np.ones((120, 160), np.float32))
    sharp = composite(frame, layer, _state(H), marker=marker, relight=False).frame.astype(float)
    moving = composite(frame, layer, _state(H), marker=marker, relight=False, motion=Motion((8.0, 0.0))).frame.astype(float)
    grainy = composite(frame, layer, _state(H), marker=marker, relight=False, grain=True).frame.astype(float)
    inner = (slice(50, 130), slice(60, 180))
    # the lines keep their peak when sharp and spread out with a 6-px blur (100 + 155/6 or so)
    assert sharp[inner].max() > 250 and moving[inner][..., 0].max() < 150
    # the added grain is about the frame's noise (4 levels)
    flat = grainy[inner][:, :, 0][:, [c for c in range(120) if (c + 60 - 40) % 16 not in (0, 15, 1)]]
    assert 2.5 < flat.std() < 6.0


def test_the_matte_keeps_occluders_and_drops_local_misregistration():
    import cv2

    from markeredit.occlusion import OcclusionConfig, OcclusionMatte

    rng = np.random.default_rng(9)
    marker = make_poster(rng, 160, 200).astype(np.float32)
    for _ in range(60):   # sharp lines: a misregistered patch of them is far off the marker
        x, y = (int(v) for v in rng.integers(0, 160, 2))
        cv2.line(marker, (x, y), (x + int(rng.integers(-40, 40)), y + int(rng.integers(-40, 40))),
                 tuple(float(v) for v in rng.integers(0, 255, 3)), 3)
    frame = marker.copy()
    frame[40:90, 20:80] = np.roll(marker, (4, -3), (0, 1))[40:90, 20:80]   # a patch off by 5 px
    frame[60:160, 120:180] = (205, 150, 120)             # a hand over the poster, from its lower edge
    p = np.stack(np.meshgrid(np.arange(200), np.arange(160)), -1).astype(np.float32)
    # one photo (no entry test: in a video the misfit's blobs, inside the outline, would go anyway)
    run = lambda cfg: OcclusionMatte((160, 200), cfg, still=True)(frame, marker, p)
    matte, naive = run(OcclusionConfig()), run(OcclusionConfig(shift=0))
    assert matte[70:110, 130:170].mean() > 0.9 and naive[70:110, 130:170].mean() > 0.9
    assert naive[45:85, 25:75].mean() > 0.1        # without the shift test the misfit shows
    assert matte[45:85, 25:75].mean() < 0.02


def test_a_grey_marker_is_judged_by_luma_not_by_colour():
    """A grey scan of a coloured print: the frame's colours, which the marker does not have,
    are not an occluder when the matte knows the marker is grey."""
    from markeredit.occlusion import OcclusionMatte, is_grey

    grey = np.repeat(make_poster(np.random.default_rng(5), 120, 160).mean(-1, keepdims=True), 3, -1)
    assert is_grey(grey.astype(np.uint8)) and not is_grey(make_poster(np.random.default_rng(5), 20, 20))
    frame = grey + np.float32([40.0, 0.0, -40.0])          # a coloured print: same luma
    p = np.stack(np.meshgrid(np.arange(160), np.arange(120)), -1).astype(np.float32)
    run = lambda g: OcclusionMatte((120, 160), grey=g, still=True)(frame, grey.astype(np.float32), p)
    assert run(True).mean() < 0.01 and run(False).mean() > 0.5


def test_no_rim_of_the_marker_is_left_round_the_insert():
    """The outline crosses pixels that are part marker, part background: the insert must
    replace the marker's part there too, so the result matches the ad filmed in its place."""
    import cv2

    from nm_core.synth.flyingmarkers import render
    from nm_core.synth.warps import Warp

    marker = np.full((120, 160, 3), (150, 40, 200), np.uint8)      # a purple print
    marker[20:100, 20:140] = make_poster(np.random.default_rng(5), 80, 120)
    ad = np.full((120, 160, 3), (230, 200, 60), np.uint8)
    H = np.array([[1.05, 0.12, 60.3], [-0.08, 0.97, 41.7], [2e-4, 1e-4, 1.0]])
    bg = np.full((240, 320, 3), (30, 60, 120), np.uint8)
    frame, alpha = render(marker, bg, Warp(H, (120, 160)))
    twin, _ = render(ad, bg, Warp(H, (120, 160)))
    out = composite(frame, Layer(ad, np.ones((120, 160), np.float32)), _state(H), marker=marker).frame
    rim = (alpha > 0.02) & (alpha < 0.98)
    assert rim.sum() > 400
    err = np.abs(out.astype(float) - twin)[rim].max(-1)
    assert err.mean() < 6 and np.percentile(err, 95) < 16, (err.mean(), np.percentile(err, 95))
    # the whole poster is replaced: nothing purple within two pixels of the outline
    near = cv2.dilate(rim.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert np.abs(out.astype(float) - twin)[near].max(-1).mean() < 6


def test_a_second_opinion_drops_what_it_sees_uncovered_and_is_asked_only_when_needed():
    """The matte's blobs stay only where the judge sees some of them covered (the network
    finds part of a real occluder, and none of what blur or glare do to a print); a frame
    where the matte finds nothing costs no second opinion."""
    from markeredit.occlusion import OcclusionMatte

    marker = make_poster(np.random.default_rng(3), 120, 160).astype(np.float32)
    frame = marker.copy()
    frame[20:60, 20:60] = (205, 150, 120)       # two blobs plainly not the print
    frame[70:110, 100:150] = (30, 200, 40)
    p = np.stack(np.meshgrid(np.arange(160), np.arange(120)), -1).astype(np.float32)
    vis = np.ones((120, 160), np.float32)
    vis[30:40, 30:40] = 0.1                     # the judge sees a part of the first covered
    asked = []
    judge = lambda v: lambda: (asked.append(1), v)[1]
    run = lambda j: OcclusionMatte((120, 160), still=True)(frame, marker, p, judge=j)
    alone, checked = run(None), run(judge(vis))
    assert alone[25:55, 25:55].mean() > 0.9 and alone[75:105, 105:145].mean() > 0.9
    assert checked[25:55, 25:55].mean() > 0.9 and checked[75:105, 105:145].mean() < 0.01
    assert OcclusionMatte((120, 160), still=True)(marker, marker, p, judge=judge(vis)).max() == 0
    assert len(asked) == 1


@pytest.mark.long
def test_the_shipped_network_sees_an_occluder_and_not_a_blurred_print():
    """The second opinion insert-ad asks for by default: along the right map, MarkerNet's
    visibility marks most of a pasted occluder hidden and a motion-blurred, unevenly lit print
    seen."""
    import cv2

    from nm_core.correspondence import VISIBLE
    from nm_core.neural import NeuralMatcher
    from nm_core.synth import ImagePool, make_pair
    from nm_core.synth.flyingmarkers import config_for

    judge = NeuralMatcher()
    for seed, index in ((5, 1), (3, 0), (9, 4)):
        p = make_pair(ImagePool("builtin:test"), config_for("none", (480, 640)), seed, index)
        hm, wm = p.marker.shape[:2]
        cx, cy = (float(v) for v in p.map[hm // 2, wm // 2])
        covered = p.image.copy()
        cv2.circle(covered, (int(cx), int(cy)), 40, (200, 140, 120), -1)
        hidden = np.linalg.norm(p.map - [cx, cy], axis=-1) < 30
        vis = judge.visibility(p.marker, covered, p.map)
        k = np.full((1, 9), 1 / 9, np.float32)
        lit = cv2.filter2D(p.image, -1, k) * np.linspace(0.7, 1.2, p.image.shape[1])[None, :, None]
        seen = judge.visibility(p.marker, np.clip(lit, 0, 255).astype(np.uint8), p.map)
        # (on one of the three, 5% of the print's darker side is taken for hidden: a hidden
        # pixel too many only keeps a blob the matte found)
        assert (vis[hidden] < VISIBLE).mean() > 0.3 and (seen[p.valid] < VISIBLE).mean() < 0.1, (seed, index)


def test_in_a_sharp_frame_only_what_appears_inside_the_surface_is_checked():
    """Something crossing the outline of a sharp frame is plainly in front and needs no second
    opinion (the network finds less of a sharp occluder than the matte); a blob inside the
    surface, away from the outline, is still checked."""
    from markeredit.occlusion import Blurs, OcclusionMatte

    marker = make_poster(np.random.default_rng(4), 120, 160).astype(np.float32)
    frame = marker.copy()
    frame[60:120, 0:40] = (205, 150, 120)       # over the lower left edge: a hand coming in
    frame[30:70, 90:130] = (30, 200, 40)        # inside the surface
    p = np.stack(np.meshgrid(np.arange(160), np.arange(120)), -1).astype(np.float32)
    asked = []
    seen = lambda: (asked.append(1), np.ones((120, 160), np.float32))[1]
    run = lambda f, every: OcclusionMatte((120, 160), still=True)(f, marker, p, judge=seen,
                                                                       blurs=lambda: Blurs((), every))
    sharp = run(frame, False)
    assert sharp[70:115, 5:35].mean() > 0.9 and sharp[35:65, 95:125].mean() < 0.01 and len(asked) == 1
    blurred = run(frame, True)
    assert blurred.max() == 0 and len(asked) == 2
    edge_only = frame.copy()
    edge_only[30:70, 90:130] = marker[30:70, 90:130]
    assert run(edge_only, False)[70:115, 5:35].mean() > 0.9 and len(asked) == 2   # nothing to ask


def test_the_clear_frame_shortcut_gives_the_full_matte_s_answer():
    """A frame whose sharp misfit leaves nothing for the core skips the matte's other tests;
    a hand that fades to under the first threshold but over the kept one (hysteresis) must
    still be covered, exactly as without the shortcut."""
    from markeredit.occlusion import OcclusionMatte

    marker = make_poster(np.random.default_rng(5), 120, 160).astype(np.float32)
    marker[40:120, 0:70] = 128        # plain paper where the hand is: a known misfit per strength
    p = np.stack(np.meshgrid(np.arange(160), np.arange(120)), -1).astype(np.float32)
    skin = np.float32([205, 150, 120])
    frames = []
    for strength in (0.0, 1.0, 1.0, 0.22, 0.0):     # 0.22: 17 levels, between the two thresholds
        f = marker.copy()
        f[50:120, 0:60] = (1 - strength) * marker[50:120, 0:60] + strength * skin   # over the lower edge
        frames.append(f)
    full, short = OcclusionMatte((120, 160)), OcclusionMatte((120, 160))
    full._nothing_covers = lambda score, on: False
    got = [(full(f, marker, p), short(f, marker, p)) for f in frames]
    for a, b in got:
        np.testing.assert_array_equal(a, b)
    assert got[2][1][60:115, 5:55].mean() > 0.9 and got[3][1][60:115, 5:55].mean() > 0.5
    assert got[0][1].max() == 0 and got[4][1].max() == 0


def test_an_ad_fitted_to_cover_covers_the_whole_marker():
    """--fit cover: whatever the ad's shape, every marker pixel is the ad's, fully opaque
    (none of its edge pixels half the marker's), and --fit contain leaves the bars to the marker."""
    from markeredit.composite import fit_ad

    ad = np.random.default_rng(0).integers(0, 255, (173, 241, 3), dtype=np.uint8)
    assert fit_ad(ad, 200, 160, "cover").alpha.min() == 1.0      # enlarged: its edge rows fall between pixels
    contain = fit_ad(ad, 200, 200, "contain").alpha
    assert contain[100, 100] == 1.0 and contain[5, 100] == 0.0


def test_a_small_edit_on_a_dimmed_surface_is_not_matted_away():
    """An edit covering the middle of a print dimmed to a quarter under a side light, with
    the sensor's noise: nothing covers the surface, so the matte must find nothing on it (the
    layer's light, extrapolated beyond the edit, read the rest of the surface as covered)."""
    from markeredit.occlusion import OcclusionMatte

    rng = np.random.default_rng(3)
    marker = make_poster(np.random.default_rng(11), 150, 200)
    H = np.array([[1.0, 0, 30], [0, 1.0, 25], [0, 0, 1]])
    ramp = np.linspace(0.18, 0.32, 200, dtype=np.float32)[None, :, None]   # a quarter, lit from one side
    alpha = np.zeros((150, 200), np.float32)
    alpha[55:95, 75:125] = 1.0                                               # the edit: its middle
    layer = Layer(np.full((150, 200, 3), (220, 30, 30), np.uint8), alpha)
    matte = OcclusionMatte((150, 200))
    for i in range(3):
        frame = np.full((200, 260, 3), 20.0, np.float32)
        frame[25:175, 30:230] = marker * ramp
        frame = np.clip(frame + rng.normal(0, 3.0, frame.shape), 0, 255).astype(np.uint8)
        got = composite(frame, layer, _state(H), marker=marker, occlusion=matte)
    assert got.matte is not None and float(got.matte.mean()) < 0.01
    edit = got.frame[25 + 60:25 + 90, 30 + 80:30 + 120].astype(float)
    assert edit[..., 0].mean() > 2 * edit[..., 1].mean()    # the red edit shows, dimmed


def test_a_print_lit_beyond_full_scale_is_white_not_covered():
    """Light at 130%: the print's pale parts clip to white in the frame. That is the sensor,
    not an occluder (the expected marker, unclipped, is far brighter there)."""
    from markeredit.occlusion import OcclusionMatte

    marker = make_poster(np.random.default_rng(6), 160, 200).astype(np.float32)
    marker[40:120, 50:150] = np.maximum(marker[40:120, 50:150], 230)    # a pale patch
    expected = marker * 1.3
    frame = np.clip(expected, 0, 255)
    p = np.stack(np.meshgrid(np.arange(200), np.arange(160)), -1).astype(np.float32)
    matte = OcclusionMatte((160, 200), still=True)(frame, expected, p)
    assert float(matte.mean()) < 0.005


def test_the_matte_s_edge_follows_the_occluder_s_own_outline():
    """A disk over a poster whose colours it shares in places: the residual comes in blocks,
    but the matte's edge is refitted to the frame's colours and lands on the disk's outline."""
    import cv2

    from markeredit.occlusion import OcclusionConfig, OcclusionMatte

    marker = make_poster(np.random.default_rng(12), 160, 200).astype(np.float32)
    disk = np.zeros((640, 800), np.uint8)
    cv2.circle(disk, (420, 330), 170, 1, -1)       # drawn at 4x, area-averaged: anti-aliased
    alpha = cv2.resize(disk.astype(np.float32), (200, 160), interpolation=cv2.INTER_AREA)
    frame = marker * (1 - alpha[..., None]) + np.float32([200, 140, 110]) * alpha[..., None]
    p = np.stack(np.meshgrid(np.arange(200), np.arange(160)), -1).astype(np.float32)
    truth = alpha > 0.5
    to_truth = cv2.distanceTransform((~(truth ^ cv2.erode(truth.view(np.uint8), np.ones((3, 3))).astype(bool)))
                                     .astype(np.uint8), cv2.DIST_L2, 5)

    def edge_error(cfg):
        m = OcclusionMatte((160, 200), cfg, still=True)(frame, marker, p) > 0.5
        edge = m & ~cv2.erode(m.view(np.uint8), np.ones((3, 3))).astype(bool)
        return float(to_truth[edge].mean()), float((m & truth).sum() / (m | truth).sum())

    (refined, iou), (raw, _) = edge_error(OcclusionConfig()), edge_error(OcclusionConfig(refine=0))
    assert refined <= 0.75 and refined < raw and iou >= 0.97, (refined, raw, iou)



def test_a_hand_over_a_print_in_dim_light_is_matted():
    """A skin-coloured hand comes in over the outline of a print lit at a quarter of full
    light, under the sensor's noise. It is plain to see, but never far from the print in
    levels, and a gain per channel would read it as a patch of coloured light: the matte must
    still find it, and nothing else."""
    from markeredit.occlusion import OcclusionMatte

    rng = np.random.default_rng(5)
    hm, wm = 150, 200
    marker = make_poster(np.random.default_rng(2), hm, wm)
    H = np.array([[1.0, 0, 30], [0, 1.0, 25], [0, 0, 1]])
    ramp = np.linspace(0.22, 0.32, wm, dtype=np.float32)[None, :, None]   # a quarter, lit from one side
    layer = Layer(np.full((hm, wm, 3), (40, 160, 60), np.uint8), np.ones((hm, wm), np.float32))
    matte = OcclusionMatte((hm, wm))
    ys, xs = np.mgrid[0:200, 0:260]
    for i in range(6):
        frame = np.full((200, 260, 3), 15.0, np.float32)
        frame[25:175, 30:230] = marker * ramp
        hand = ((xs - (10 + 14 * i)) / 34.0) ** 2 + ((ys - 100) / 26.0) ** 2 <= 1   # from the left, over the outline
        frame[hand] = np.float32([200, 140, 110]) * 0.27
        frame = np.clip(frame + rng.normal(0, 5.0, frame.shape), 0, 255).astype(np.uint8)
        got = composite(frame, layer, _state(H), marker=marker, occlusion=matte)
    x0, y0, x1, y1 = got.roi
    covered = np.zeros((200, 260), bool)
    covered[y0:y1, x0:x1] = got.matte > 0.5
    on = np.zeros((200, 260), bool)
    on[25:175, 30:230] = True
    truth = hand & on
    assert (covered & truth).sum() / (covered | truth).sum() >= 0.7
    assert (covered & ~truth).sum() < 0.02 * on.sum()


@pytest.mark.parametrize("sigma", [1.5, 4.0, 8.0])
def test_the_frame_s_noise_is_read_past_the_print_and_an_occluder(sigma):
    """The matte's noise is the sensor's: read from the frame against the print, neither the
    print's edges (slightly misregistered) nor a flat occluder over a fifth of it count."""
    from markeredit.occlusion import sensor_noise

    rng = np.random.default_rng(1)
    marker = make_poster(np.random.default_rng(8), 150, 200).astype(np.float32)
    frame = np.roll(marker, 1, axis=1) + rng.normal(0, sigma, marker.shape).astype(np.float32)
    frame[40:110, 60:120] = 90.0 + rng.normal(0, sigma, (70, 60, 3))
    got = sensor_noise(frame, marker, np.ones((150, 200), bool))
    assert 0.75 * sigma <= got <= 1.35 * sigma, got
