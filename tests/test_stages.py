"""The staged video path: the same output as one step after another, and a failure in any
stage stops them all cleanly."""
import threading

import numpy as np
import pytest

from markeredit.stages import pipelined


def _threads() -> set[str]:
    return {t.name for t in threading.enumerate() if t.name.startswith("stage-")}


def test_stages_keep_the_order_and_the_state_of_each_step():
    def running_sum(xs):
        total = 0
        for x in xs:
            total += x
            yield total

    def lagged(xs):   # yields later than it reads, as the tracker's smoothing does
        held = []
        for x in xs:
            held.append(x)
            if len(held) > 3:
                yield held.pop(0)
        yield from held

    out = list(pipelined(range(200), [running_sum, lagged, lambda xs: (2 * x for x in xs)], depth=2))
    assert out == [2 * v for v in np.cumsum(range(200))]
    assert not _threads()


@pytest.mark.parametrize("where", ["source", "first", "last"])
def test_an_error_in_any_stage_is_raised_and_stops_every_stage(where):
    class Broken(Exception):
        pass

    def fails_at(n, xs):
        for i, x in enumerate(xs):
            if i == n:
                raise Broken(f"at {n}")
            yield x

    def source():
        yield from fails_at(50, iter(range(10 ** 6))) if where == "source" else range(10 ** 6)

    steps = [lambda xs: fails_at(30, xs) if where == "first" else xs,
             lambda xs: fails_at(40, xs) if where == "last" else xs]
    got = []
    with pytest.raises(Broken):
        for x in pipelined(source(), steps):
            got.append(x)
    assert got == list(range(len(got))) and len(got) <= 50
    assert not _threads()


def test_a_consumer_that_stops_early_stops_the_stages():
    gen = pipelined(iter(range(10 ** 6)), [lambda xs: (x + 1 for x in xs)])
    assert [next(gen) for _ in range(5)] == [1, 2, 3, 4, 5]
    gen.close()
    assert not _threads()


def test_a_failing_stage_in_a_command_leaves_no_output(tmp_path, monkeypatch):
    """A compositing error midway through a staged insert-ad: the error reaches the caller and
    nothing is left behind."""
    import markeredit.render as render
    from markeredit.options import RunOptions
    from markeredit.pipeline import insert_ad
    from nm_core import load_matcher
    from test_handoff import _film

    d, poster, ad = _film(tmp_path, bent=False)
    real, calls = render.composite, []

    def breaks(*a, **k):
        calls.append(1)
        if len(calls) == 4:
            raise MemoryError("out of memory while compositing")
        return real(*a, **k)

    monkeypatch.setattr(render, "composite", breaks)
    with pytest.raises(MemoryError):
        insert_ad(d / "clip.mp4", [poster], [ad], tmp_path / "out.mp4", load_matcher("sift-h"),
                  run=RunOptions(jobs=2))
    assert not (tmp_path / "out.mp4").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    assert not _threads()


@pytest.mark.parametrize("command", ["insert-ad", "propagate", "track", "ar"])
@pytest.mark.long
def test_staged_and_one_after_another_write_the_same_bytes(tmp_path, command):
    import cv2

    from conftest import run_cli
    from markeredit.video import read_frames
    from nm_core.images import save_image
    from test_handoff import _film

    d, _, _ = _film(tmp_path, bent=True)
    args = {"insert-ad": ["--marker", d / "poster.png", "--ad", d / "ad.png"],
            "track": ["--marker", d / "poster.png"], "ar": ["--marker", d / "poster.png"]}.get(command)
    if command == "propagate":
        key = next(iter(read_frames(d / "clip.mp4"))).copy()
        cv2.circle(key, (150, 110), 14, (255, 0, 0), -1)
        save_image(d / "edit.png", key)
        args = ["--marker", d / "edit.png", "--keyframe", "0"]
    suffix = ".json" if command == "track" else ".mp4"
    extra = {"propagate": [], "ar": ["--export", "camera"]}.get(command, ["--export", "stmap"])
    outs = []
    for jobs in (1, 2):
        out = tmp_path / f"out{jobs}{suffix}"
        r = run_cli("markeredit", command, d / "clip.mp4", *args, "-o", out, "--jobs", jobs, "--quiet", *extra)
        assert r.returncode == 0, r.stderr
        outs.append(out)
    assert outs[0].read_bytes() == outs[1].read_bytes()
    for a, b in zip(sorted(tmp_path.glob("out1_stmap.*")), sorted(tmp_path.glob("out2_stmap.*"))):
        assert a.read_bytes() == b.read_bytes()
