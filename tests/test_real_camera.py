"""What a real camera does to an uncovered surface is not an occluder, and what really covers it
stays in front; the insert never leaves the surface.

The clips are rendered the way a hand-held phone films a bending print: the surface bends and
moves fast enough to blur (sub-frame renders averaged over the shutter), a specular highlight
slides across it, the light falls off across it, and the sensor adds noise.
"""
import cv2
import numpy as np
import pytest

from conftest import run_cli
from nm_core.images import save_image
from nm_core.synth.flyingmarkers import render
from nm_core.synth.posters import make_poster
from nm_core.synth.warps import TPS, Warp

W, H, MH, MW, N = 320, 240, 120, 160, 14
BOX = (122, 96, 76, 44)          # x, y, w, h of the edit drawn on frame 0 (inside the print)


def pose(t: float, speed: float) -> np.ndarray:
    """Marker -> frame homography at time t (frames): sliding ``speed`` px a frame, turning a little."""
    a = 0.01 * t
    return np.array([[np.cos(a), -np.sin(a), 60.0 + speed * t], [np.sin(a), np.cos(a), 50.0 + 0.3 * speed * t],
                     [0.0, 0.0, 1.0]])


def bend(t: float) -> TPS:
    g = np.linspace(-1, 1, 3)
    src = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    dst = src.copy()
    dst[[1, 4, 7], 0] += 0.10 * np.sin(0.5 * t)
    dst[[3, 4, 5], 1] += 0.07 * np.cos(0.4 * t)
    return TPS.fit(src, dst)


def hand(t: float) -> np.ndarray:
    """Coverage ``(H, W)`` of a hand-like blob that comes in from the left, outside the print,
    and moves over it (and over the edit)."""
    m = np.zeros((4 * H, 4 * W), np.uint8)
    cx = 4 * (20 + 17 * t)
    cv2.ellipse(m, (int(cx), 4 * 118), (4 * 18, 4 * 12), 10, 0, 360, 1, -1)
    cv2.rectangle(m, (0, 4 * 111), (int(cx), 4 * 125), 1, -1)          # the finger behind it
    return cv2.resize(m.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)


def film(print_: np.ndarray, bg: np.ndarray, with_hand: bool, speed: float,
         bent: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The frames, and the hand's coverage in each; the surface slides ``speed`` px a frame,
    blurred over as much, and bends where ``bent``."""
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    frames, hands = [], []
    for i in range(N):
        f = np.zeros((H, W, 3), np.float32)
        alpha = np.zeros((H, W), np.float32)
        for k in range(5):                                    # an open shutter: motion blur
            t = i + (k / 4 - 0.5)
            img, al = render(print_, bg, Warp(pose(t, speed), (MH, MW), bend(t) if bent else None, "tps"))
            f += img.astype(np.float32) / 5
            alpha += al / 5
        shade = 1.05 - 0.45 * (xs / W) * (0.8 + 0.2 * np.sin(0.3 * i))     # light falls off across it
        glare = 110 * np.exp(-((xs - 90 - 12 * i) ** 2 + (ys - 110) ** 2) / (2 * 16.0 ** 2))
        f = f * shade[..., None] + (glare * alpha)[..., None]              # a highlight slides over the print
        a = hand(i) if with_hand else np.zeros((H, W), np.float32)
        skin = np.float32([112, 72, 58]) * (0.9 + 0.1 * np.sin(xs / 7.0))[..., None]
        f = f * (1 - a[..., None]) + skin * a[..., None]
        f += np.random.default_rng(i).normal(0, 2.0, f.shape)
        frames.append(np.clip(f + 0.5, 0, 255).astype(np.uint8))
        hands.append(a)
    return frames, hands


def write(frames: list[np.ndarray], path) -> None:
    from markeredit.video import VideoWriter

    w = VideoWriter(path, W, H, 10, crf=8)
    for f in frames:
        w.write(f)
    w.close()


@pytest.fixture(scope="module")
def surface():
    rng = np.random.default_rng(11)
    print_ = make_poster(rng, MH, MW)
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(12), H, W), (0, 0), 4)
    return print_, bg


def propagate_on_and_off(frames, tmp_path) -> dict[str, list[np.ndarray]]:
    from markeredit.video import read_frames

    write(frames, tmp_path / "clip.mp4")
    edit = frames[0].copy()
    x, y, w, h = BOX
    cv2.rectangle(edit, (x, y), (x + w - 1, y + h - 1), (220, 30, 30), -1)
    cv2.putText(edit, "EDIT", (x + 8, y + 31), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    save_image(tmp_path / "edit.png", edit)
    out = {}
    for occ in ("on", "off"):
        o = tmp_path / f"prop_{occ}.mp4"
        r = run_cli("markeredit", "propagate", tmp_path / "clip.mp4", "--marker", tmp_path / "edit.png",
                    "--region", "66,54,150,112", "--occlusion", occ, "--crf", "10", "-o", o, "--quiet")
        assert r.returncode == 0, r.stderr
        out[occ] = list(read_frames(o))
    return out


def footprints(frames, runs) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per frame: (the edit's footprint, its change with the matte, its change without)."""
    got = []
    for f, on, off in zip(frames, runs["on"], runs["off"]):
        d_off = np.abs(off.astype(np.int16) - f).max(-1)
        d_on = np.abs(on.astype(np.int16) - f).max(-1)
        foot = cv2.morphologyEx((d_off > 40).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
        got.append((foot, d_on, d_off))
    return got


@pytest.mark.long
def test_blur_glare_and_shading_on_a_bend_do_not_eat_the_edit(surface, tmp_path):
    """No occluder: the edit survives in every frame, whole (an eaten edit is a ruined shot)."""
    frames, _ = film(*surface, with_hand=False, speed=7.0, bent=True)
    runs = propagate_on_and_off(frames, tmp_path)
    shown, total, worst = 0, 0, 1.0
    for i, (foot, d_on, d_off) in enumerate(footprints(frames, runs)):
        assert foot.sum() > 1500, (i, foot.sum())             # the edit is there in every frame
        kept = 2 * d_on[foot] >= d_off[foot]
        shown, total, worst = shown + int(kept.sum()), total + int(foot.sum()), min(worst, float(kept.mean()))
    assert shown / total >= 0.98 and worst >= 0.94, (shown / total, worst)


@pytest.mark.long
def test_a_hand_that_comes_in_over_the_outline_stays_in_front(surface, tmp_path):
    """A hand moves in from outside the print and across the edit: where it covers the edit
    the hand shows, and the rest of the edit still does, glare and blur and all. (A flat
    print: on a bend, the flow that follows the surface is dragged by a hand moving over it,
    and the matte, measured against a dragged map, lags behind the hand.)"""
    frames, hands = film(*surface, with_hand=True, speed=3.0, bent=False)
    runs = propagate_on_and_off(frames, tmp_path)
    crossed, covered, in_front = 0, 0, 0
    for i, ((foot, d_on, d_off), a) in enumerate(zip(footprints(frames, runs), hands)):
        under = foot & (cv2.erode((a > 0.5).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0)
        free = foot & (cv2.dilate((a > 0.02).astype(np.uint8), np.ones((9, 9), np.uint8)) == 0)
        if under.sum() > 100:
            crossed += 1
            kept = d_on[under] < 20                             # the frame (the hand) shows there
            covered, in_front = covered + int(under.sum()), in_front + int(kept.sum())
            assert kept.mean() >= 0.65, (i, kept.mean())
        if free.sum() > 100:
            shown = float((2 * d_on[free] >= d_off[free]).mean())
            assert shown >= 0.97, (i, shown)
    assert crossed >= 4                                        # the hand did cross the edit
    # (the first frame it reaches the edit, its tip is new and partly the print's colour)
    assert in_front / covered >= 0.85, in_front / covered


def test_a_folded_map_draws_nothing_off_the_surface():
    """A dense map whose corner runs off across the frame (a fold, as flow extrapolated past
    the print can make): the insert stays inside the surface's outline."""
    from markeredit.composite import Layer, composite
    from markeredit.tracker import TrackState
    from nm_core.geometry import homography_map

    Hm = np.array([[1.0, 0.05, 80.0], [-0.03, 1.0, 60.0], [0, 0, 1.0]])
    m = homography_map(Hm, MH, MW)
    yy, xx = np.mgrid[0:MH, 0:MW]
    pull = np.clip((xx - 140) / 20, 0, 1) * np.clip((yy - 100) / 20, 0, 1)   # the last 20x20 corner
    m[..., 0] += 120 * pull ** 2                                             # streaks far to the right
    m[..., 1] -= 30 * pull
    state = TrackState(3, m, np.ones((MH, MW), np.float32), Hm, visible=True, alpha=1.0, mean_confidence=1.0)
    frame = np.full((H, W, 3), 90, np.uint8)
    layer = Layer(np.full((MH, MW, 3), 250, np.uint8), np.ones((MH, MW), np.float32))
    out = composite(frame, layer, state).frame
    surface = cv2.warpPerspective(np.ones((MH, MW), np.uint8), Hm, (W, H), flags=cv2.INTER_NEAREST)
    near = cv2.dilate(surface, np.ones((5, 5), np.uint8)).astype(bool)       # the outline + 2 px
    changed = np.abs(out.astype(int) - frame).max(-1) > 8
    assert changed.sum() > 0.9 * surface.sum()                                # the insert is drawn
    assert not (changed & ~near).any(), int((changed & ~near).sum())
