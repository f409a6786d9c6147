import cv2
import numpy as np

from nm_core.geometry import marker_corners
from markeredit.tracker import Smoother, TrackState

HW = (100, 150)


def state(i, H, visible=True):
    return TrackState(i, homography=H if visible else None, visible=visible, alpha=1.0, mean_confidence=1.0)


def pose(t):
    src = np.float32([[-0.5, -0.5], [149.5, -0.5], [149.5, 99.5], [-0.5, 99.5]])
    dst = src * (1 + 0.1 * np.sin(t / 5)) + [100 + 40 * np.sin(t / 7), 80 + 5 * t]
    return cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)


def run(states, radius=3):
    sm = Smoother(HW, radius, 2)
    out = []
    for s in states:
        out += sm.push(None, s)
    return [s for _, s in out + sm.flush()]


def errors(states, truth):
    e = np.stack([marker_corners(s.homography, *HW) - marker_corners(t, *HW) for s, t in zip(states, truth)])
    d2 = e[2:] - 2 * e[1:-1] + e[:-2]
    return np.sqrt((e ** 2).sum(-1).mean()), np.sqrt((d2 ** 2).sum(-1).mean())


def test_smoothing_reduces_error_and_jitter_without_lag():
    rng = np.random.default_rng(0)
    truth = [pose(t) for t in range(60)]
    noisy = []
    for i, H in enumerate(truth):
        c = marker_corners(H, *HW) + rng.normal(0, 0.5, (4, 2))
        src = marker_corners(np.eye(3), *HW)
        noisy.append(state(i, cv2.getPerspectiveTransform(src.astype(np.float32), c.astype(np.float32))))
    out = run(noisy)
    assert [s.index for s in out] == list(range(60))
    raw_rmse, raw_jit = errors(noisy, truth)
    rmse, jit = errors(out, truth)
    assert rmse < 0.75 * raw_rmse and jit < 0.5 * raw_jit


def test_smooth_motion_passes_nearly_unchanged_and_cuts_are_not_blended():
    truth = [pose(t) for t in range(20)]
    cut = truth[:10] + [np.array([[1, 0, 300.0], [0, 1, 0], [0, 0, 1]]) @ H for H in truth[10:]]
    out = run([state(i, H) for i, H in enumerate(cut)])
    for s, H in zip(out, cut):
        np.testing.assert_allclose(marker_corners(s.homography, *HW), marker_corners(H, *HW), atol=0.2)


def test_lost_frames_pass_through():
    truth = [pose(t) for t in range(12)]
    states = [state(i, H, visible=i not in (5, 6)) for i, H in enumerate(truth)]
    out = run(states)
    assert [s.visible for s in out] == [s.visible for s in states]


def test_the_tracker_follows_a_cut_and_a_marker_that_leaves_and_returns():
    """sift-h tracking searches around the last position; when the marker jumps across the
    frame (a cut) or leaves and comes back, it is found again by a full search."""
    import nm_core
    from nm_core.synth.flyingmarkers import render
    from nm_core.synth.pool import _skimage_photos
    from nm_core.synth.posters import make_poster
    from nm_core.synth.warps import Warp
    from markeredit.tracker import MarkerTracker

    photos = _skimage_photos("test")
    poster = make_poster(np.random.default_rng(5), 150, 200, list(photos))
    bg = cv2.resize(photos[2], (640, 480), interpolation=cv2.INTER_AREA)
    at = lambda x, y: np.array([[0.9, 0.05, x], [-0.05, 0.95, y], [0, 0, 1.0]])
    poses = [at(40 + 3 * i, 50 + 2 * i) for i in range(3)] + [at(400, 300), at(404, 298), None, at(60, 60)]
    tr = MarkerTracker(nm_core.load_matcher("sift-h"), poster, 30, shown=True)
    for i, H in enumerate(poses):
        frame = bg if H is None else render(poster, bg, Warp(H, (150, 200), None, "tps"))[0]
        s = tr.update(frame)
        assert s.visible == (H is not None), i
        if H is not None:
            err = np.abs(marker_corners(s.homography, 150, 200) - marker_corners(H, 150, 200)).max()
            assert err < 1.5, (i, err)
        assert s.reacquired == (i in (0, 3, 5, 6)), i


def test_a_hand_held_camera_s_shake_is_kept_not_smoothed_away():
    """A sharp clip whose camera shakes by a few pixels from frame to frame (a hand's jerks):
    no low-degree fit over 7 frames follows that, and the smoothed track was pixels off the
    print. Checked against the frames, the smoothing keeps the measured placement there; a
    smooth drift is still smoothed as before (the other tests)."""
    import nm_core
    from nm_core.synth.flyingmarkers import render
    from nm_core.synth.pool import _skimage_photos
    from nm_core.synth.posters import make_poster
    from nm_core.synth.warps import Warp
    from markeredit.tracker import MarkerTracker, TrackerConfig, track_many

    photos = _skimage_photos("test")
    poster = make_poster(np.random.default_rng(6), 150, 200, list(photos))
    bg = cv2.resize(photos[1], (480, 360), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(2)
    shake = np.cumsum(rng.normal(0, 3.0, (24, 2)), 0) + rng.normal(0, 3.0, (24, 2))
    poses = [np.array([[1.1, 0.08, 130 + 2 * i + dx], [-0.06, 1.05, 90 + dy], [0, 0, 1.0]])
             for i, (dx, dy) in enumerate(shake)]
    frames = [render(poster, bg, Warp(H, (150, 200), None, "tps"))[0] for H in poses]
    config = TrackerConfig(outline=False)
    tr = MarkerTracker(nm_core.load_matcher("sift-h+flow"), poster, 30, config, shown=True)
    out = [states[0] for _, states in track_many(((i, f) for i, f in enumerate(frames)), [tr], config)]
    err = [np.abs(marker_corners(s.homography, 150, 200) - marker_corners(H, 150, 200)).max()
           for s, H in zip(out, poses)]
    assert max(err) < 1.0 and np.median(err) < 0.2, np.round(err, 2)


def test_checked_against_the_frames_noise_is_still_smoothed():
    """The frames show the marker where it truly is and the measurements scatter around that
    by half a pixel: the check finds the smoothed placement at least as good and keeps it."""
    from nm_core.synth.posters import make_poster

    rng = np.random.default_rng(1)
    marker = make_poster(np.random.default_rng(8), *HW)
    truth = [pose(t) for t in range(30)]
    frames = [cv2.warpPerspective(marker, np.array([[1, 0, -60], [0, 1, -60], [0, 0, 1.0]]) @ H, (360, 380),
                                  flags=cv2.INTER_LINEAR) for H in truth]
    shift = np.array([[1, 0, -60], [0, 1, -60], [0, 0, 1.0]])
    truth = [shift @ H for H in truth]
    src = marker_corners(np.eye(3), *HW).astype(np.float32)
    noisy = [state(i, cv2.getPerspectiveTransform(src, (marker_corners(H, *HW) + rng.normal(0, 0.5, (4, 2)))
                                                  .astype(np.float32))) for i, H in enumerate(truth)]
    sm = Smoother(HW, 3, 2, marker)
    out = []
    for s, f in zip(noisy, frames):
        out += [x for _, x in sm.push(None, s, f)]
    out += [x for _, x in sm.flush()]
    raw_rmse, raw_jit = errors(noisy, truth)
    rmse, jit = errors(out, truth)
    assert rmse < 0.75 * raw_rmse and jit < 0.5 * raw_jit, (rmse, raw_rmse, jit, raw_jit)


def test_the_tally_counts_what_a_user_must_check():
    from markeredit.tracker import Tally

    H = np.eye(3)
    seen = lambda i, conf=1.0: TrackState(i, homography=H, visible=True, alpha=1.0, mean_confidence=conf,
                                          reacquired=True)
    states = [seen(0), TrackState(1), TrackState(2), seen(3), seen(4, conf=0.5), TrackState(5), seen(6)]
    t = Tally.of(states)
    # the first frame's cold start is no re-finding; each return after a loss is one
    assert (t.seen, t.refound, t.doubtful) == (4, 2, 1)
    # a marker that comes into view later was not lost before
    assert Tally.of([TrackState(0), TrackState(1), seen(2), seen(3)]).refound == 0


def test_a_folding_print_s_corners_stay_on_the_surface_in_a_fast_pan():
    """A bent marker's corners come from its map, where a fold makes them jump between frames;
    after smoothing, the corners every output carries (track file, CSV, AE, Nuke) must still be
    where the smoothed map (what insert-ad draws, what an STMap warps) puts the marker's corners."""
    from nm_core.geometry import homography_map, map_corners

    hm, wm = HW
    yy, xx = np.mgrid[0:hm, 0:wm].astype(np.float32)
    rng = np.random.default_rng(3)
    states = []
    for i in range(16):
        src = np.float32([[-0.5, -0.5], [wm - 0.5, -0.5], [wm - 0.5, hm - 0.5], [-0.5, hm - 0.5]])
        dst = src + [60 + 28 * i, 120] + rng.normal(0, 1.5, (4, 2))   # a fast pan, 28 px a frame
        H = cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)
        m = homography_map(H, hm, wm)
        # a fold whose depth changes sharply from frame to frame
        fold = rng.uniform(-25, 25) * (xx / wm) ** 2
        m = (m + np.stack([0 * fold, fold], -1)).astype(np.float32)
        # measured on the outline: up to 1.9 px from where the map puts them
        off = rng.normal(0, 1, (4, 2))
        off *= 1.9 / np.linalg.norm(off, axis=1, keepdims=True)
        states.append(TrackState(i, m, np.ones(HW, np.float32), H, visible=True, alpha=1.0,
                                 mean_confidence=1.0, corners=map_corners(m, H) + off))
    out = run(states)
    moved = max(np.abs(o.map - s.map).max() for o, s in zip(out, states))
    assert moved > 1.0                           # the smoothing did move the surface
    for o in out:
        gap = np.linalg.norm(o.corners - map_corners(o.map, o.homography), axis=1).max()
        assert gap <= 2.0 + 1e-6, (o.index, gap)
