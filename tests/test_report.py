"""The track report: one self-contained page, small, that a real browser renders with its plots."""
import base64
import os
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from markeredit.report import lost_spans, refound_frames, render_report, write_report
from markeredit.track import FrameTrack
from nm_core.outputs import OutputError

FPS = 30.0
LOST = set(range(40, 55)) | {90}
# matplotlib's first two line colours (the top-left and top-right corners), RGB
BLUE, ORANGE = (31, 119, 180), (255, 127, 14)


def _track(n: int = 150, seed: int = 0) -> list[FrameTrack]:
    rng = np.random.default_rng(seed)
    base = np.array([[100.0, 80], [300, 90], [310, 250], [95, 240]])
    out = []
    for i in range(n):
        seen = i not in LOST
        c = base + 15 * np.sin(i / 15 + seed) + rng.normal(0, 0.2, (4, 2))
        conf = (0.79 if 100 <= i < 105 else 0.8) if seen else 0.0     # five doubtful frames, just under
        out.append(FrameTrack(i, i / FPS, seen, conf, None, c.tolist() if seen else None))
    return out


def _frame(seed: int) -> np.ndarray:
    """A smooth picture, as a video frame is (a noisy one would not compress)."""
    g = np.linspace(0, 1, 640)[None, :, None] * np.linspace(0.3, 1, 360)[:, None, None]
    return np.round(255 * g * np.array([1.0, 0.6 + 0.1 * seed, 0.3])).astype(np.uint8).repeat(1, 0)


def _write(path, **kw):
    return write_report(path, [_track(), _track(seed=1)], FPS, (640, 360), [(200, 160), (120, 90)],
                        ["poster <A>", "sign"], coverage=[np.linspace(0, 1, 150), np.full(150, 0.5)],
                        thumbnails=[(45, _frame(0)), (90, _frame(1))], **kw)


def test_lost_and_refound_frames():
    v = np.array([1, 1, 0, 0, 1, 0, 1, 1, 0], bool)
    assert lost_spans(v) == [(2, 4), (5, 6), (8, 9)]
    assert refound_frames(v) == [4, 6]
    assert lost_spans(np.ones(3, bool)) == [] and refound_frames(np.zeros(3, bool)) == []


def test_report_is_one_small_page_with_no_external_reference(tmp_path):
    page = _write(tmp_path / "report.html").read_text()
    assert os.path.getsize(tmp_path / "report.html") < 1_000_000
    assert "http://" not in page and "https://" not in page
    srcs = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert len(srcs) == 4 and all(s.startswith(("data:image/png;base64,", "data:image/jpeg;base64,"))
                                  for s in srcs)   # 2 plots, 2 frames
    for s in srcs:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[1] in (648, 320)
    assert "poster &lt;A&gt;" in page and "<A>" not in page
    assert "<td>134 (89.3%)</td><td>2</td><td>2</td><td>5</td>" in page   # found, lost spans, found again, doubtful


def test_an_existing_report_is_refused(tmp_path):
    (tmp_path / "report.html").write_text("mine")
    with pytest.raises(OutputError, match="output exists"):
        _write(tmp_path / "report.html")
    assert (tmp_path / "report.html").read_text() == "mine"


def _screenshot(browser: str, page, shot, tmp_path) -> np.ndarray:
    r = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                        "--window-size=1000,1600", page.as_uri()],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "HOME": str(tmp_path)})
    assert shot.exists(), r.stderr[-2000:]
    return cv2.cvtColor(cv2.imread(str(shot)), cv2.COLOR_BGR2RGB).astype(int)


def _near(img: np.ndarray, colour) -> int:
    return int((np.abs(img - np.array(colour)).max(-1) < 24).sum())


def test_report_renders_its_plots_in_a_browser(tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("chromium is not installed: the report is not rendered (apt-get install chromium)")
    page = _write(tmp_path / "report.html")
    shot = _screenshot(browser, page, tmp_path / "shot.png", tmp_path)
    # the same page without its pictures: what a page whose images fail to decode shows
    bare = tmp_path / "bare.html"
    bare.write_text(re.sub(r'src="data:[^"]*"', 'src=""', page.read_text()))
    blank = _screenshot(browser, bare, tmp_path / "blank.png", tmp_path)
    # the first marker's plots sit below the table, in the page's left 700 px
    plots = shot[250:1500, :700]
    assert _near(plots, BLUE) > 500 and _near(plots, ORANGE) > 500, (_near(plots, BLUE), _near(plots, ORANGE))
    assert _near(blank, BLUE) == 0 and _near(blank, ORANGE) == 0
    drawn = (plots < 245).any(-1).mean()
    assert drawn > 5 * max((blank[250:1500, :700] < 245).any(-1).mean(), 0.001)


def test_render_without_coverage_or_thumbnails():
    page = render_report([_track(20)], FPS, (640, 360), [(200, 160)], ["m"])
    assert page.count("<img") == 1 and "Worst frames" not in page
