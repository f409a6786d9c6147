"""The hybrid matcher: the network is asked only where the classical answer is doubtful, and
its answer is taken only where it shows the marker better; the tracker starts a search after
a loss from where the marker was last seen."""
from dataclasses import replace

import cv2
import numpy as np

from markeredit.tracker import MarkerTracker, TrackerConfig
from nm_core.correspondence import Correspondence
from nm_core.geometry import homography_map
from nm_core.hybrid import HybridMatcher

# a print with detail at every place and no repeats: shifted, it no longer lines up
_noise = cv2.GaussianBlur(np.random.default_rng(5).normal(0, 1, (120, 160, 3)).astype(np.float32), (0, 0), 2.0)
MARKER = np.clip(128 + _noise / _noise.std() * 50, 0, 255).astype(np.uint8)
RIGHT = np.array([[1.0, 0, 50], [0, 1.0, 40], [0, 0, 1]])
WRONG = np.array([[1.0, 0, 80], [0, 1.0, 55], [0, 0, 1]])   # the marker slid 30 px off


def _image() -> np.ndarray:
    img = np.random.default_rng(1).integers(0, 255, (240, 320, 3)).astype(np.uint8)
    img[40:160, 50:210] = MARKER
    return img


def _answer(H) -> Correspondence:
    if H is None:
        return Correspondence.failed(120, 160)
    return Correspondence(homography_map(H, 120, 160), np.ones((120, 160), np.float32), H)


class Fixed:
    """A matcher that always gives the same answer, and counts its calls and their starts."""

    accepts_init = True

    def __init__(self, H, name="fixed"):
        self.H, self.name, self.inits = H, name, []

    def match(self, marker, image, init=None):
        self.inits.append(init)
        return _answer(self.H)


def test_the_network_is_not_built_while_the_classical_answer_is_sure():
    built = []
    h = HybridMatcher(Fixed(RIGHT), lambda: built.append(1) or Fixed(RIGHT))
    c = h.match(MARKER, _image())
    assert not built and h.asked == 0
    assert c.score > 0.9 and np.allclose(c.homography, RIGHT)


def test_where_the_classical_path_loses_or_slides_off_the_marker_the_network_answers():
    for classical in (None, WRONG):
        h = HybridMatcher(Fixed(classical), lambda: Fixed(RIGHT, "net"))
        c = h.match(MARKER, _image(), init=homography_map(RIGHT, 120, 160))
        assert h.asked == 1 and np.allclose(c.homography, RIGHT)
        assert h.network.inits[0] is not None       # from the same start


class Scored(Fixed):
    """An answer with the score its matcher measured."""

    def __init__(self, H, s, name="scored"):
        super().__init__(H, name)
        self.s = s

    def match(self, marker, image, init=None):
        self.inits.append(init)
        return replace(_answer(self.H), score=self.s)


def test_the_network_must_show_the_marker_clearly_better_to_be_taken():
    for net, taken in ((0.53, False), (0.56, True)):     # classical 0.5: doubtful
        h = HybridMatcher(Scored(RIGHT, 0.5), lambda: Scored(WRONG, net, "net"))
        c = h.match(MARKER, _image())
        assert h.asked == 1 and np.allclose(c.homography, WRONG if taken else RIGHT), net


def test_a_network_answer_that_shows_the_marker_worse_is_not_taken():
    h = HybridMatcher(Fixed(None), lambda: Fixed(WRONG, "net"))
    assert not h.match(MARKER, _image()).found          # a wrong answer is no answer
    h = HybridMatcher(Fixed(RIGHT), lambda: Fixed(WRONG, "net"))
    assert np.allclose(h.match(MARKER, _image()).homography, RIGHT)


class Blinking(Fixed):
    """Finds the marker, except in the calls listed."""

    def __init__(self, lost):
        super().__init__(RIGHT)
        self.lost = lost    # indices of the calls that find nothing

    def match(self, marker, image, init=None):
        self.inits.append(init)
        return _answer(None if len(self.inits) - 1 in self.lost else RIGHT)


def test_after_a_loss_the_search_starts_where_the_marker_was_last_seen_for_a_while():
    m = Blinking(lost={1, 2})     # calls: frame 0; frame 1 warm, then cold; frame 2 from the last map
    t = MarkerTracker(m, MARKER, fps=2.0, config=TrackerConfig(remember_seconds=1.0))
    states = [t.update(_image()) for _ in range(3)]
    assert [s.visible for s in states] == [True, False, True]
    assert m.inits[0] is None and m.inits[1] is not None and m.inits[2] is None
    assert np.array_equal(m.inits[3], homography_map(RIGHT, 120, 160)) and states[2].reacquired   # frame 0's
    m = Blinking(lost=set(range(1, 9)))
    t = MarkerTracker(m, MARKER, fps=2.0, config=TrackerConfig(remember_seconds=1.0))
    for _ in range(6):
        t.update(_image())
    # frame 1: warm, then cold; frame 2 (within 1 s = 2 frames of frame 0): from the last map, then
    # cold; from frame 3 on: cold only
    assert [i is not None for i in m.inits] == [False, True, False, True, False, False, False, False]


class Bent(Fixed):
    """A map that lines the detail up while its homography has slid off the marker: what the
    flow makes of a flat print in dim light."""

    def match(self, marker, image, init=None):
        self.inits.append(init)
        return Correspondence(homography_map(RIGHT, 120, 160), np.ones((120, 160), np.float32), WRONG)


def test_a_marker_flat_a_frame_ago_is_not_credited_a_bend():
    flat_before = homography_map(RIGHT, 120, 160)
    h = HybridMatcher(Bent(None), lambda: Fixed(RIGHT, "net"))
    c = h.match(MARKER, _image(), init=flat_before)
    assert h.asked == 1 and np.allclose(c.homography, RIGHT)
    # a marker already bent (or not seen) a frame ago keeps its bend: no network
    bent_before = flat_before + np.sin(np.arange(160) / 20.0)[None, :, None].astype(np.float32)
    for init in (bent_before, None):
        h = HybridMatcher(Bent(None), lambda: Fixed(RIGHT, "net"))
        c = h.match(MARKER, _image(), init=init)
        assert h.asked == 0 and np.allclose(c.homography, WRONG) and c.score > 0.9
