"""Footage first: the marker taken from its corners in a frame, tracks that start at any
keyframe and run both ways, and fixes that re-anchor a track around the frames they correct."""
import csv
import json
from dataclasses import replace

import cv2
import imageio_ffmpeg
import numpy as np
import pytest

from conftest import assert_clean_error, film, run_cli
from markeredit.anchors import (Anchor, corners_error, marker_from_corners, marker_size, parse_corners, parse_fix,
                                placement, read_fixes)
from markeredit.tracker import TrackerConfig
from nm_core.geometry import apply_homography, marker_corners
from nm_core.images import load_image, save_image
from nm_core.synth.posters import make_poster

W, H, N = 320, 240, 40
MH, MW = 150, 200
RELOCK = TrackerConfig().relock_frames


def pose(t: int) -> np.ndarray:
    """The poster's marker->frame homography in frame t: it slides, turns and tilts."""
    src = np.float32([[-0.5, -0.5], [MW - 0.5, -0.5], [MW - 0.5, MH - 0.5], [-0.5, MH - 0.5]])
    s = 0.55 + 0.002 * t
    a = 0.15 * np.sin(t / 9)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rel = (src - [MW / 2, MH / 2]) * s
    rel[:, 1] *= 1 + 0.12 * np.sin(t / 7) * np.sign(rel[:, 0])
    dst = rel @ R.T + [150 + 1.5 * t, 110 + 12 * np.sin(t / 6)]
    return cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)


def truth(t: int) -> np.ndarray:
    return marker_corners(pose(t), MH, MW)


def flat(c) -> str:
    return ",".join(f"{v:.4f}" for v in np.ravel(c))


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A 40-frame 320x240 video (10 fps) of a poster moving in perspective, the poster and an ad."""
    d = tmp_path_factory.mktemp("keyclip")
    poster = make_poster(np.random.default_rng(3), MH, MW)
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(4), H, W), (0, 0), 4)
    save_image(d / "poster.png", poster)
    save_image(d / "ad.png", make_poster(np.random.default_rng(9), 120, 160))
    w = imageio_ffmpeg.write_frames(str(d / "clip.mp4"), (W, H), fps=10, quality=None,
                                    output_params=["-crf", "8"], macro_block_size=1, ffmpeg_log_level="error")
    w.send(None)
    for t in range(N):
        w.send(np.ascontiguousarray(film(poster, bg, pose(t))))
    w.close()
    return d


def track(clip, tmp_path, name, *args):
    out = tmp_path / f"{name}.json"
    r = run_cli("markeredit", "track", clip / "clip.mp4", "-o", out, "--quiet", *args)
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    return data, data["tracks"][0]["frames"]


def errors(frames) -> np.ndarray:
    """Per frame, the largest corner error against the truth (px)."""
    return np.array([np.abs(np.array(f["corners"]) - truth(f["index"])).max() for f in frames])


def rmse(frames) -> float:
    return float(np.sqrt(np.mean([((np.array(f["corners"]) - truth(f["index"])) ** 2).sum(-1).mean()
                                  for f in frames])))


# --- the corners themselves ---------------------------------------------------------------

def test_corners_are_read_checked_and_placed_exactly():
    c = parse_corners("10.5, 20, 210,30,205,180,12,170")
    assert c.shape == (4, 2) and c[0, 0] == 10.5
    H = placement(c, (120, 160))
    assert np.abs(marker_corners(H, 120, 160) - c).max() < 1e-9
    for text, why in (("1,2,3", "X1,Y1"), ("0,0,0,10,10,10,10,0", "anticlockwise"),
                      ("0,0,10,0,0,10,10,10", "convex"), ("0,0,10,0,20,0,0,10", "line")):
        with pytest.raises(ValueError, match=why):
            parse_corners(text)
    assert corners_error(c) is None
    f = parse_fix("12:" + flat(c))
    assert f.index == 12 and np.allclose(f.corners, c, atol=1e-4)
    with pytest.raises(ValueError, match="N:X1"):
        parse_fix("x:" + flat(c))


def test_the_marker_taken_from_corners_is_the_quad_rectified_at_the_size_of_its_sides():
    poster = make_poster(np.random.default_rng(2), MH, MW)
    frame = film(poster, np.zeros((H, W, 3), np.float32), pose(5))
    c = truth(5)
    taken = marker_from_corners(frame, c)
    w, h = marker_size(c)
    assert taken.marker.shape == (h, w, 3)
    assert w == round((np.linalg.norm(c[1] - c[0]) + np.linalg.norm(c[2] - c[3])) / 2)
    assert np.abs(marker_corners(taken.homography, h, w) - c).max() < 1e-9
    # what it shows is the poster, seen face-on: compare with the poster resized to its size
    face = cv2.resize(poster, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    inner = (slice(4, h - 4), slice(4, w - 4))
    assert np.abs(taken.marker[inner].astype(np.float32) - face[inner]).mean() < 12
    assert marker_from_corners(frame, c, (100, 80)).marker.shape == (80, 100, 3)
    off = c.copy()
    off[2, 0] = W + 5
    with pytest.raises(ValueError, match="corner 3 .* outside the 320x240 frame"):
        marker_from_corners(frame, off)


def test_fix_files_in_json_and_csv(tmp_path):
    c = truth(3)
    (tmp_path / "f.json").write_text(json.dumps([{"frame": 3, "corners": c.tolist()}]))
    (tmp_path / "w.json").write_text(json.dumps({"fixes": [{"frame": 3, "corners": c.tolist()}]}))
    with (tmp_path / "f.csv").open("w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["frame", "x_tl", "y_tl", "x_tr", "y_tr", "x_br", "y_br", "x_bl", "y_bl"])
        wr.writerow([3, *c.reshape(-1)])
    for name in ("f.json", "w.json", "f.csv"):
        (a,) = read_fixes(tmp_path / name)
        assert a.index == 3 and np.allclose(a.corners, c)
    (tmp_path / "bad.csv").write_text("3,1,2,3\n")
    with pytest.raises(ValueError, match="bad.csv: row 1: give the frame index, then 8"):
        read_fixes(tmp_path / "bad.csv")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json: not JSON"):
        read_fixes(tmp_path / "bad.json")
    (tmp_path / "neg.json").write_text(json.dumps([{"frame": -1, "corners": c.tolist()}]))
    with pytest.raises(ValueError, match="whole number"):
        read_fixes(tmp_path / "neg.json")


# --- tracks from a keyframe ---------------------------------------------------------------

@pytest.mark.long
def test_a_track_from_the_middle_runs_both_ways_in_frame_order_as_exact_as_from_frame_0(clip, tmp_path):
    _, first = track(clip, tmp_path, "k0", "--marker", clip / "poster.png")
    data, mid = track(clip, tmp_path, "k20", "--marker", clip / "poster.png", "--keyframe", "20",
                      "--csv", tmp_path / "k20.csv")
    assert [f["index"] for f in mid] == list(range(N)) and all(f["visible"] for f in mid)
    assert data["keyframe"] == 20
    assert errors(mid).max() < 1.0, errors(mid).round(2)
    assert rmse(mid) <= 1.1 * rmse(first) + 0.05, (rmse(mid), rmse(first))
    assert [int(r["frame"]) for r in csv.DictReader((tmp_path / "k20.csv").open())] == list(range(N))


def test_corners_in_a_keyframe_give_the_marker_and_place_it_exactly_there(clip, tmp_path):
    key = 25
    data, frames = track(clip, tmp_path, "c", "--corners", flat(truth(key)), "--keyframe", str(key),
                         "--marker-out", tmp_path / "taken.png", "--export", "ae")
    size = data["tracks"][0]["marker_size"]
    assert load_image(tmp_path / "taken.png").shape[1::-1] == tuple(size) == marker_size(truth(key))
    at = frames[key]
    Hk = np.array(at["homography"])
    assert np.abs(marker_corners(Hk, size[1], size[0]) - truth(key)).max() < 0.1
    assert np.abs(np.array(at["corners"]) - truth(key)).max() < 0.01
    assert all(f["visible"] for f in frames) and errors(frames).max() < 1.5, errors(frames).round(2)
    assert np.allclose(data["corners"], [truth(key)], atol=1e-3) and data["keyframe"] == key
    # the exports key every frame by its own number, the frames before the keyframe included
    ae = (tmp_path / "c_ae.txt").read_text().split("Upper Left")[1].split("\n\n")[0]
    keyed = [int(line.split()[0]) for line in ae.splitlines()[2:] if line.strip()]
    assert keyed == list(range(N))


def test_insert_ad_from_corners_fills_the_quad_s_true_outline(clip, tmp_path):
    key = 10
    out = tmp_path / "ad.mp4"
    r = run_cli("markeredit", "insert-ad", clip / "clip.mp4", "--corners", flat(truth(key)), "--keyframe", str(key),
                "--ad", clip / "ad.png", "-o", out, "--quiet", "--occlusion", "off", "--relight", "off")
    assert r.returncode == 0, r.stderr
    from markeredit.video import read_frames

    ad = cv2.resize(load_image(clip / "ad.png"), (MW, MH), interpolation=cv2.INTER_AREA)
    for i, f in enumerate(read_frames(out)):
        if i in (0, key, N - 1):
            expected = film(ad, f.astype(np.float32), pose(i))
            quad = cv2.fillConvexPoly(np.zeros((H, W), np.uint8), np.round(truth(i)).astype(np.int32), 1)
            inner = cv2.erode(quad, np.ones((7, 7), np.uint8)).astype(bool)
            assert np.abs(f.astype(np.float32) - expected)[inner].mean() < 10, i


# --- fixes --------------------------------------------------------------------------------

@pytest.mark.long
def test_a_fix_is_exact_blends_in_without_a_jump_and_changes_nothing_beyond_the_relock_window(clip, tmp_path):
    _, base = track(clip, tmp_path, "base", "--marker", clip / "poster.png")
    at = 18
    moved = truth(at) + [[4.0, -3.0]] * 4     # a correction the track could not have found
    data, fixed = track(clip, tmp_path, "fixed", "--marker", clip / "poster.png", "--fix", f"{at}:{flat(moved)}")
    assert data["fixes"][0]["frame"] == at and np.allclose(data["fixes"][0]["corners"], moved, atol=1e-3)
    assert np.abs(np.array(fixed[at]["corners"]) - moved).max() < 0.01
    offset = np.array([np.array(f["corners"]) - np.array(b["corners"]) for f, b in zip(fixed, base)])
    for i in range(N):
        if abs(i - at) >= RELOCK:
            assert fixed[i] == base[i], i
    # the correction fades out: largest where it is given, smaller with every frame away
    size = np.abs(offset).max((1, 2))
    assert size[at] > 3.5
    assert all(size[at + d] <= size[at + d - 1] + 0.2 for d in range(1, RELOCK))
    assert np.abs(np.diff(offset, axis=0)).max() < 1.5, np.abs(np.diff(offset, axis=0)).max()


def test_a_fix_repairs_the_frames_around_a_bad_one(clip, tmp_path):
    """A fix given where the track is wrong: its neighbours, re-locked from it, end up nearer
    the truth than they were."""
    from markeredit.timeline import Keys, relocked
    from markeredit.tracker import MarkerTracker, track_many
    from markeredit.video import read_frames
    import nm_core

    poster = load_image(clip / "poster.png")
    frames = list(read_frames(clip / "clip.mp4"))
    matcher = nm_core.load_matcher("sift-h")
    cfg = TrackerConfig()
    base = list(track_many(((f, f) for f in frames), [MarkerTracker(matcher, poster, 10)], cfg))
    # the track knocked 10 px off over frames 14-22, as a bad stretch would be
    bad = set(range(14, 23))
    shift = np.array([[1, 0, 10.0], [0, 1, 0], [0, 0, 1]])
    broken = [(f, [replace(s, homography=shift @ s.homography, corners=None, map=None) if i in bad else s])
              for i, (f, (s,)) in enumerate(base)]
    keys = Keys(fixes=({18: pose(18)},))
    out = list(relocked(iter(broken), [poster], matcher, 10, cfg, keys))
    err = lambda st, i: np.abs(marker_corners(st.homography, MH, MW) - truth(i)).max()
    for i in sorted(bad):
        before = err(broken[i][1][0], i)
        after = err(out[i][1][0], i)
        assert after < before - 2.0 or after < 1.0, (i, before, after)
    assert err(out[18][1][0], 18) < 1e-6


def test_a_fix_near_the_keyframe_leaves_both_exact(clip, tmp_path):
    key, at = 20, 24
    moved = truth(at) + [[3.0, 0.0]] * 4
    _, frames = track(clip, tmp_path, "near", "--corners", flat(truth(key)), "--keyframe", str(key),
                      "--fix", f"{at}:{flat(moved)}")
    assert np.abs(np.array(frames[key]["corners"]) - truth(key)).max() < 0.01
    assert np.abs(np.array(frames[at]["corners"]) - moved).max() < 0.01
    # between them the fix's correction fades towards the keyframe, and stops there
    gap = [np.abs(np.array(frames[i]["corners"]) - truth(i)).max() for i in range(key, at + 1)]
    assert all(a <= b + 0.3 for a, b in zip(gap, gap[1:])), np.round(gap, 2)


@pytest.mark.long
def test_fixes_from_a_file_match_the_same_fixes_given_inline(clip, tmp_path):
    at = 30
    moved = truth(at) + [[2.0, 2.0]] * 4
    _, inline = track(clip, tmp_path, "inline", "--marker", clip / "poster.png", "--fix", f"{at}:{flat(moved)}")
    (tmp_path / "fixes.json").write_text(json.dumps([{"frame": at, "corners": np.round(moved, 4).tolist()}]))
    _, from_file = track(clip, tmp_path, "file", "--marker", clip / "poster.png", "--fix", tmp_path / "fixes.json")
    assert [f["corners"] for f in inline] == [f["corners"] for f in from_file]


@pytest.mark.long
def test_bad_corners_keyframes_and_fixes_are_one_line_errors(clip, tmp_path):
    out = tmp_path / "t.json"
    video, poster = clip / "clip.mp4", clip / "poster.png"
    c = flat(truth(0))
    cases = [
        (("--marker", poster, "--corners", c), "not both"),
        (("--keyframe", "3"), "give the marker"),
        (("--corners", c, "--keyframe", str(N)), f"outside its {N} frames"),
        (("--corners", "5,5,400,5,400,100,5,100"), "outside the 320x240 frame"),
        (("--marker", poster, "--fix", f"{N + 5}:{c}"), f"the fix at frame {N + 5} is outside"),
        (("--marker", poster, "--fix", f"3:{c}", "--fix", f"3:{c}"), "fixed twice"),
        (("--marker", poster, "--fix", tmp_path / "none.csv"), "none.csv"),
        (("--marker", poster, "--marker", poster, "--fix", f"3:{c}"), "one marker"),
        (("--marker", poster, "--marker-out", tmp_path / "m.png"), "--corners"),
        (("--corners", c, "--marker-out", tmp_path / "m.txt"), "m.txt"),
        (("--corners", c, "--keyframe", "0", "--fix", f"0:{c}"), "is the keyframe"),
        (("--marker", poster, "--fix", "3," + c), "a fix is N:X1"),
        (("--corners", "5,5,6,5,6,6,5,6"), "too small"),
        (("--corners", "0,0,1e300,0,1e300,1e300,0,1e300"), "more than"),
    ]
    for args, words in cases:
        r = run_cli("markeredit", "track", video, "-o", out, *args)
        assert_clean_error(r, words)
        assert not out.exists() and not (tmp_path / "m.png").exists()
    r = run_cli("markeredit", "track", video, "-o", out, "--corners", "1,2,3")
    assert r.returncode == 2 and "X1,Y1" in r.stderr


def test_propagate_on_corners_keeps_the_edit_on_the_surface(clip, tmp_path):
    key = 12
    from markeredit.video import read_frames

    frames = list(read_frames(clip / "clip.mp4"))
    edit = frames[key].copy()
    centre = apply_homography(pose(key), np.array([[MW / 2, MH / 2]]))[0]
    cv2.circle(edit, tuple(int(v) for v in centre), 12, (255, 0, 0), -1)
    save_image(tmp_path / "edit.png", edit)
    out = tmp_path / "p.mp4"
    r = run_cli("markeredit", "propagate", clip / "clip.mp4", "--marker", tmp_path / "edit.png", "--keyframe",
                str(key), "--corners", flat(truth(key)), "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    for i, f in enumerate(read_frames(out)):
        p = apply_homography(pose(i), np.array([[MW / 2, MH / 2]]))[0]
        x, y = int(round(p[0])), int(round(p[1]))
        assert f[y, x, 0] > 200 and f[y, x, 1] < 80, (i, f[y, x])
    assert Anchor(0, truth(0)).homography((MH, MW)).shape == (3, 3)


def test_the_region_check_tells_a_region_on_the_surface_from_one_that_takes_in_the_background():
    """propagate's warning: a region all on the poster moves as one; one grown onto the static
    backdrop around the moving poster does not."""
    from markeredit.regioncheck import RegionCheck
    from markeredit.tracker import TrackState

    poster = make_poster(np.random.default_rng(3), MH, MW)
    bg = make_poster(np.random.default_rng(4), H, W).astype(np.float32)
    frames = [film(poster, bg, pose(t)) for t in range(0, N, 4)]
    key = frames[0]

    def check(box):
        x, y, w, h = box                      # the region, in keyframe pixels
        marker = key[y:y + h, x:x + w]
        # the edit's own box: the middle of the poster, as the region's core
        centre = apply_homography(pose(0), np.array([[MW / 2, MH / 2]]))[0] - [x, y]
        core = (int(centre[0]) - 20, int(centre[1]) - 15, 40, 30)
        rc = RegionCheck(marker, core)
        crop = np.array([[1.0, 0, x], [0, 1, y], [0, 0, 1]])
        for t, f in zip(range(0, N, 4), frames):
            # the region moves as the poster does from the keyframe
            Hm = pose(t) @ np.linalg.inv(pose(0)) @ crop
            rc.add(f, TrackState(t, homography=Hm, visible=True))
        return rc

    c = truth(0)
    on = (int(c[:, 0].min()) + 6, int(c[:, 1].min()) + 8, 80, 50)
    assert not check(on).holds_more, (check(on).apart, check(on).seen)
    wide = check((max(0, int(c[:, 0].min()) - 40), max(0, int(c[:, 1].min()) - 30), 200, 160))
    assert wide.holds_more and wide.seen == len(frames)
