import cv2
import numpy as np
import pytest

from markeredit.motionblur import Motion, Shutter
from nm_core.synth.photometric import motion_blur
from nm_core.synth.posters import make_poster


def _marker(seed=3, h=120, w=160):
    return make_poster(np.random.default_rng(seed), h, w).astype(np.float32)


def _length(frame, marker, motion):
    everywhere = np.ones(marker.shape[:2], bool)
    return Shutter().length(frame, marker, everywhere, everywhere, Motion(motion))


def test_the_frame_s_own_motion_blur_is_found():
    marker = _marker()
    blurred = motion_blur(marker, 6.0, 0.0)
    assert _length(blurred, marker, (8.0, 0.0)) == pytest.approx(6.0, abs=0.6)   # 3/4 of the motion
    assert _length(marker, marker, (8.0, 0.0)) == 0.0       # a sharp frame stays sharp
    assert _length(blurred, marker, (0.5, 0.0)) == 0.0      # no motion, no blur
    diagonal = motion_blur(marker, 10.0, np.pi / 4)
    assert _length(diagonal, marker, (-7.0, -7.0)) == pytest.approx(10.0, abs=1.0)


@pytest.mark.parametrize("camera", ["out of focus", "a pixel off", "compressed and noisy"])
def test_a_soft_or_misregistered_frame_is_not_taken_for_motion_blur(camera):
    """A hand-held camera's frame of a fast-moving print that is soft, or that the track puts
    a pixel off, has no motion blur to give the insert: blurring it would smear the insert
    along the motion and beyond the surface (the street sign's sharp pans got the whole motion)."""
    marker = _marker(5)
    if camera == "out of focus":
        frame = cv2.GaussianBlur(marker, (0, 0), 1.5)
    elif camera == "a pixel off":
        frame = cv2.warpAffine(marker, np.float32([[1, 0, 1.0], [0, 1, 0.7]]), marker.shape[1::-1],
                               borderMode=cv2.BORDER_REFLECT)
    else:
        ok, jpg = cv2.imencode(".jpg", np.clip(marker + np.random.default_rng(0).normal(0, 6, marker.shape), 0, 255)
                               .astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 40])
        frame = cv2.imdecode(jpg, cv2.IMREAD_UNCHANGED).astype(np.float32)
    for motion in ((20.0, 0.0), (0.0, 14.0), (12.0, -12.0)):
        assert _length(frame, marker, motion) < 2.0, motion


def test_the_shutter_is_learned_over_frames():
    """Frames of one camera (its shutter open half the frame interval) at changing speeds and
    directions, with sensor noise: each frame gets half its motion, within a pixel and a half,
    once a few frames have been seen."""
    rng = np.random.default_rng(1)
    marker = _marker(7)
    everywhere = np.ones(marker.shape[:2], bool)
    shutter, errors = Shutter(), []
    for t in range(12):
        speed, angle = rng.uniform(6, 20), rng.uniform(-np.pi, np.pi)
        frame = motion_blur(marker, 0.5 * speed, angle) + rng.normal(0, 4, marker.shape).astype(np.float32)
        L = shutter.length(frame, marker, everywhere, everywhere,
                           Motion((speed * np.cos(angle), speed * np.sin(angle))))
        errors.append(abs(L - 0.5 * speed))
    assert max(errors[3:]) < 1.5, np.round(errors, 2)


def test_a_turning_marker_is_read_along_each_part_s_own_motion():
    """A marker turning about its centre, the shutter open the whole frame interval: the centre
    hardly moves and each corner moves its own way. Read tile by tile along the motion there,
    the frame says the shutter was open throughout."""
    marker = _marker(9, 240, 320)
    h, w = marker.shape[:2]
    pad = 40
    turn = lambda deg: np.vstack([cv2.getRotationMatrix2D((w / 2 + pad - 0.5, h / 2 + pad - 0.5), deg, 1.0)
                                  @ np.array([[1, 0, pad], [0, 1, pad], [0, 0, 1.0]]), [0, 0, 1]])
    size = (w + 2 * pad, h + 2 * pad)
    frame = np.mean([cv2.warpPerspective(marker, turn(a), size, flags=cv2.INTER_LINEAR)
                     for a in np.linspace(0.0, 4.0, 33)], axis=0)          # 4 degrees: ~11 px at a corner
    now = turn(4.0)
    expected = cv2.warpPerspective(marker, now, size, flags=cv2.INTER_LINEAR)
    ys, xs = np.mgrid[:size[1], :size[0]]
    p = cv2.perspectiveTransform(np.stack([xs, ys], -1).reshape(-1, 1, 2).astype(np.float64),
                                 np.linalg.inv(now)).reshape(size[1], size[0], 2)
    on = (p[..., 0] > 0) & (p[..., 0] < w - 1) & (p[..., 1] > 0) & (p[..., 1] < h - 1)
    p[~on] = np.nan
    c = np.array([w / 2 - 0.5, h / 2 - 0.5])
    motion = Motion(tuple(cv2.perspectiveTransform(c.reshape(1, 1, 2), now)[0, 0]
                          - cv2.perspectiveTransform(c.reshape(1, 1, 2), turn(0.0))[0, 0]), turn(0.0), now)
    shutter = Shutter()
    shutter.length(frame.astype(np.float32), expected, on, on, motion, p)
    assert shutter.share == pytest.approx(1.0, abs=0.2)
    alike = Shutter()       # read as if every part moved as the centre did: nothing to see
    alike.length(frame.astype(np.float32), expected, on, on, motion)
    assert alike.share < 0.5


@pytest.mark.parametrize("share", [0.125, 0.5])
def test_a_short_shutter_is_read_too(share):
    """A bright day's short shutter blurs a fast print by an eighth of its motion, a few
    pixels: that is read as such, not as none (nor as half), and a half-open one as half."""
    rng = np.random.default_rng(2)
    marker = _marker(4)
    everywhere = np.ones(marker.shape[:2], bool)
    shutter = Shutter()
    for t in range(9):
        speed, angle = rng.uniform(28, 40), rng.uniform(-np.pi, np.pi)
        frame = motion_blur(marker, share * speed, angle) + rng.normal(0, 3, marker.shape).astype(np.float32)
        shutter.length(frame, marker, everywhere, everywhere, Motion((speed * np.cos(angle), speed * np.sin(angle))))
    assert shutter.share == pytest.approx(share, abs=0.05)


@pytest.mark.parametrize("share, gamma", [(0.75, 1.0), (0.0, 1.0), (0.0, 2.2)])
def test_a_small_edit_gets_the_blur_its_surface_shows(share, gamma):
    """propagate: a small box drawn on a print that moves 16 px a frame, lit from one side,
    is blurred as the print is when the shutter is open 3/4 of the frame interval, and stays
    sharp when it is short, also where the frame shows the print through a gamma. The shutter
    is read on the whole surface where it shows, against the light measured there: under the
    box alone there is too little to read, and the box's light, extrapolated over the print,
    read no blur at all."""
    from markeredit.composite import Layer, composite
    from markeredit.motionblur import marker_motion
    from markeredit.tracker import TrackState

    marker = make_poster(np.random.default_rng(11), 160, 200)
    box = np.zeros(marker.shape[:2], np.float32)
    box[70:90, 90:110] = 1.0
    edited = np.where(box[..., None] > 0, np.uint8([230, 20, 20]), marker)
    layer = Layer(edited, box)

    def film(picture, x):
        Hm = np.array([[1.0, 0, x], [0, 1.0, 60], [0, 0, 1]])
        f = np.full((300, 480, 3), 128, np.uint8)
        cover = cv2.warpPerspective(np.ones(marker.shape[:2], np.uint8), Hm, (480, 300)) > 0
        f[cover] = cv2.warpPerspective(picture, Hm, (480, 300))[cover]
        f = motion_blur(f.astype(np.float32), 16 * share, 0.0) if share else f.astype(np.float32)
        side = np.linspace(0.5, 1.1, f.shape[1], dtype=np.float32)[None, :, None]   # light from one side
        return Hm, np.clip(side * 255 * (f / 255) ** gamma + 0.5, 0, 255).astype(np.uint8)

    shutter, last = Shutter(), None
    for t in range(8):
        Hm, frame = film(marker, 40 + 16 * t)
        state = TrackState.placed(t, Hm)
        out = composite(frame, layer, state, planar=True, marker=marker,
                        motion=marker_motion(last, state, marker.shape[:2]), shutter=shutter).frame
        last = state
    assert shutter.share == pytest.approx(share, abs=0.1)
    if share:
        _, twin = film(edited, 40 + 16 * 7)                  # the box as the camera would have filmed it
        near = cv2.dilate(cv2.warpPerspective(box, Hm, (480, 300)), np.ones((1, 25), np.uint8)) > 0
        err = np.abs(out.astype(np.float32) - twin)[near].mean()
        sharp = composite(frame, layer, state, planar=True, marker=marker).frame   # no blur
        assert err < 0.5 * np.abs(sharp.astype(np.float32) - twin)[near].mean(), err


@pytest.mark.parametrize("true", [0.2, 0.3, 0.6])
def test_the_share_is_refined_between_the_uneven_steps(true):
    """Readings that fit best between two steps of the shares give the share in between."""
    from markeredit.motionblur import SHARES

    shutter = Shutter()
    shutter.cost, shutter.weight = (SHARES - true) ** 2, 1.0
    assert shutter.share == pytest.approx(true, abs=1e-6)


def test_a_surface_all_outline_reads_nothing_quietly():
    """A sliver of surface, all of it within a blur's reach of its outline: nothing to read,
    and nothing to warn about."""
    import warnings

    marker = _marker()
    sliver = np.zeros(marker.shape[:2], bool)
    sliver[:, 70:76] = True
    shutter = Shutter()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert shutter.length(motion_blur(marker, 12.0, 0.0), marker, sliver, sliver, Motion((16.0, 0.0))) == 0.0
    assert shutter.weight == 0.0
