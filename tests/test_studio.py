"""markeredit studio: the server's API and its security, tracked and exported as the page does it,
and the page itself in a real browser."""
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import film, run_cli
from nm_core.images import save_image
from nm_core.synth.posters import make_poster

W, H, N = 240, 180, 16
MH, MW = 90, 120


def pose(t: int) -> np.ndarray:
    return np.array([[0.8, 0.05, 50.0 + 2 * t], [-0.04, 0.8, 40.0 + t], [0, 0, 1.0]])


def truth(t: int) -> np.ndarray:
    from nm_core.geometry import marker_corners

    return marker_corners(pose(t), MH, MW)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    from markeredit.video import VideoWriter

    d = tmp_path_factory.mktemp("studio")
    poster = make_poster(np.random.default_rng(7), MH, MW)
    bg = make_poster(np.random.default_rng(8), H, W).astype(np.float32) * 0.5
    w = VideoWriter(d / "clip.mp4", W, H, 10, crf=8)
    for t in range(N):
        w.write(film(poster, bg, pose(t)))
    w.close()
    save_image(d / "ad.png", make_poster(np.random.default_rng(9), 60, 80))
    return d


def request(url, data=None, headers=None, method=None):
    r = urllib.request.Request(url, data=data, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(r, timeout=60) as f:
            return f.status, f.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


@pytest.fixture
def studio(clip, tmp_path):
    """A running studio on a copy of the clip (its project folder is tmp_path)."""
    from markeredit.studio import open_studio

    video = tmp_path / "clip.mp4"
    video.write_bytes((clip / "clip.mp4").read_bytes())
    with open_studio(video, method="sift-h+flow") as server:
        t = threading.Thread(target=server.serve_forever, daemon=True)
        t.start()
        base = server.url.split("?")[0]
        headers = {"X-Token": server.token}
        deadline = time.time() + 60
        while server.session.decoded < N and time.time() < deadline:
            time.sleep(0.05)
        yield server, base, headers
        server.shutdown()


def wait_job(base, headers) -> dict:
    deadline = time.time() + 300
    while time.time() < deadline:
        job = json.loads(request(base + "api/state", headers=headers)[1])["job"]
        if job["finished"]:
            return job
        time.sleep(0.2)
    raise AssertionError("the job did not finish")


def test_it_binds_127_0_0_1_and_refuses_a_request_without_the_token(studio):
    server, base, headers = studio
    assert server.server_address[0] == "127.0.0.1"
    assert request(base)[0] == 403
    assert request(base + "api/state")[0] == 403
    assert request(base + "api/state", headers={"X-Token": "wrong"})[0] == 403
    assert request(server.url)[0] == 200
    status, body = request(base + "api/state", headers=headers)
    assert status == 200 and json.loads(body)["frames"] == N


def test_it_serves_only_its_assets_and_the_project_s_own_files(studio, tmp_path):
    server, base, headers = studio
    assert request(base + "assets/studio.js", headers=headers)[0] == 200
    (tmp_path / "clip.notes.txt").write_text("mine")
    (tmp_path.parent / "secret.txt").write_text("not yours")
    (tmp_path / "other.txt").write_text("not the project's")
    os.symlink(tmp_path.parent / "secret.txt", tmp_path / "clip.link.txt")
    assert request(base + "files/clip.notes.txt", headers=headers) == (200, b"mine")
    for path in ("files/../secret.txt", "files/%2e%2e/secret.txt", "files//etc/passwd", "files/%2Fetc%2Fpasswd",
                 "files/clip.link.txt", "files/other.txt", "assets/../session.py", "assets/index.py",
                 "nowhere", "api/nothing", "api/frame/999", "api/frame/x"):
        assert request(base + path, headers=headers)[0] == 404, path


def test_a_bad_upload_is_a_clear_message_and_the_server_goes_on(studio, monkeypatch):
    from markeredit.studio import server as srv

    server, base, headers = studio
    status, body = request(base + "api/upload/ad?name=notes.txt", data=b"not a picture", headers=headers, method="POST")
    assert status == 400 and "notes.txt: not a picture" in json.loads(body)["error"]
    ad = make_poster(np.random.default_rng(1), 30, 40)
    import cv2

    png = cv2.imencode(".png", ad)[1].tobytes()
    status, body = request(base + "api/upload/edit?name=small.png", data=png, headers=headers, method="POST")
    assert status == 400 and "the frame's size" in json.loads(body)["error"]
    monkeypatch.setattr(srv, "MAX_UPLOAD", 100)
    status, body = request(base + "api/upload/ad?name=big.png", data=png, headers=headers, method="POST")
    assert status == 413 and "too large" in json.loads(body)["error"]
    assert request(base + "api/state", headers=headers)[0] == 200
    status, body = request(base + "api/track", data=b"{not json", headers=headers, method="POST")
    assert status == 400 and "not JSON" in json.loads(body)["error"]
    status, body = request(base + "api/track", data=json.dumps({"keyframe": 3}).encode(), headers=headers,
                           method="POST")
    assert status == 400 and "4 corners" in json.loads(body)["error"]


def test_track_fix_preview_export_and_the_project_reruns_on_the_command_line(studio, clip, tmp_path):
    server, base, headers = studio
    key = 5
    moved = (truth(9) + [[2.0, 1.0]] * 4).tolist()
    body = {"keyframe": key, "corners": truth(key).tolist(), "fixes": [{"frame": 9, "corners": moved}]}
    status, _ = request(base + "api/track", data=json.dumps(body).encode(), headers=headers, method="POST")
    assert status == 200
    job = wait_job(base, headers)
    assert job["error"] is None and job["done"] == N
    track = json.loads(request(base + "api/state", headers=headers)[1])["track"]
    assert sorted(map(int, track)) == list(range(N))
    assert np.abs(np.array(track[str(key)]["corners"]) - truth(key)).max() < 0.01
    assert np.abs(np.array(track["9"]["corners"]) - moved).max() < 0.01
    assert max(np.abs(np.array(track[str(t)]["corners"]) - truth(t)).max() for t in (0, 15)) < 1.5

    ad = (clip / "ad.png").read_bytes()
    assert request(base + "api/upload/ad?name=ad.png", data=ad, headers=headers, method="POST")[0] == 200
    status, jpeg = request(base + "api/preview/insert/12", headers=headers)
    assert status == 200 and jpeg[:2] == b"\xff\xd8"
    assert request(base + "api/export", data=b"{}", headers=headers, method="POST")[0] == 200
    job = wait_job(base, headers)
    assert job["error"] is None
    for name in ("clip.track.json", "clip.track_ae.txt", "clip.track.nk", "clip.track_stmap.0001.exr",
                 "clip.report.html", "clip.insert.mp4", "clip.project.json"):
        assert name in job["files"] and (tmp_path / name).is_file(), name
    exported = json.loads((tmp_path / "clip.track.json").read_text())
    assert exported["keyframe"] == key and exported["fixes"][0]["frame"] == 9

    # a second export asks before it replaces the first one's files
    status, body = request(base + "api/export", data=b"{}", headers=headers, method="POST")
    assert status == 409 and "clip.track.json" in json.loads(body)["exists"]
    status, _ = request(base + "api/export", data=b'{"replace": true}', headers=headers, method="POST")
    assert status == 200 and wait_job(base, headers)["error"] is None

    out = tmp_path / "again.json"
    r = run_cli("markeredit", "track", tmp_path / "clip.mp4", "--project", tmp_path / "clip.project.json",
                "-o", out, "--method", "sift-h+flow", "--quiet")
    assert r.returncode == 0, r.stderr
    again = json.loads(out.read_text())
    assert [f["corners"] for f in again["tracks"][0]["frames"]] == \
        [f["corners"] for f in exported["tracks"][0]["frames"]]
    # a keyframe given on the command line comes before the project's, 0 too
    r = run_cli("markeredit", "track", tmp_path / "clip.mp4", "--project", tmp_path / "clip.project.json",
                "--corners", ",".join(str(v) for v in truth(0).ravel()), "--keyframe", "0",
                "-o", tmp_path / "k0.json", "--method", "sift-h+flow", "--quiet")
    assert r.returncode == 0, r.stderr
    k0 = json.loads((tmp_path / "k0.json").read_text())
    assert k0["keyframe"] == 0 and np.abs(np.array(k0["tracks"][0]["frames"][0]["corners"]) - truth(0)).max() < 0.01


def test_a_refused_track_changes_nothing_and_a_new_track_replaces_a_running_one(studio):
    server, base, headers = studio
    first = {"keyframe": 2, "corners": truth(2).tolist(), "fixes": []}
    assert request(base + "api/track", data=json.dumps(first).encode(), headers=headers, method="POST")[0] == 200
    done = wait_job(base, headers)
    before = json.loads(request(base + "api/state", headers=headers)[1])
    bad = {"keyframe": 2, "corners": [[-50, 5], [100, 5], [100, 80], [5, 80]], "fixes": []}
    status, body = request(base + "api/track", data=json.dumps(bad).encode(), headers=headers, method="POST")
    assert status == 400 and "outside" in json.loads(body)["error"]
    after = json.loads(request(base + "api/state", headers=headers)[1])
    assert after["job"] == done and after["track"] == before["track"] and after["project"] == before["project"]
    # a track, then at once another from another keyframe: only the second one's frames remain
    other = {"keyframe": 12, "corners": truth(12).tolist(), "fixes": []}
    for body in (first, other):
        assert request(base + "api/track", data=json.dumps(body).encode(), headers=headers, method="POST")[0] == 200
    job = wait_job(base, headers)
    track = json.loads(request(base + "api/state", headers=headers)[1])["track"]
    assert job["done"] == N and len(track) == N
    assert np.abs(np.array(track["12"]["corners"]) - truth(12)).max() < 0.01


@pytest.mark.long
def test_the_command_prints_its_url_first_and_ctrl_c_leaves_no_temporary_files(clip, tmp_path):
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    video = tmp_path / "clip.mp4"
    video.write_bytes((clip / "clip.mp4").read_bytes())
    p = subprocess.Popen([sys.executable, "-m", "markeredit", "studio", str(video), "--no-browser"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "TMPDIR": str(scratch)})
    url = p.stdout.readline().strip()
    assert url.startswith("http://127.0.0.1:") and "?token=" in url
    token = url.split("?token=")[1]
    assert len(token) >= 24
    assert request(url)[0] == 200
    assert any(scratch.iterdir())          # the decoded frames
    # an export lands while the server runs (not when it stops)
    base, headers = url.split("?")[0], {"X-Token": token}
    body = {"keyframe": N - 1, "corners": truth(N - 1).tolist(), "fixes": []}
    assert request(base + "api/track", data=json.dumps(body).encode(), headers=headers, method="POST")[0] == 200
    assert wait_job(base, headers)["error"] is None
    assert request(base + "api/export", data=b"{}", headers=headers, method="POST")[0] == 200
    assert wait_job(base, headers)["error"] is None
    assert (tmp_path / "clip.track.json").is_file() and not list(tmp_path.glob(".*.part*"))
    # Ctrl-C while a track runs: the job stops with the server
    assert request(base + "api/track", data=json.dumps(body).encode(), headers=headers, method="POST")[0] == 200
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "studio stopped" in out and "Traceback" not in err
    assert list(scratch.iterdir()) == []
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(url, timeout=5)


# --- in a real browser ------------------------------------------------------------------------
# Headless chromium through Selenium, as a user works; skips where chromium, its driver or
# Selenium is missing (.ci/run installs them). MARKEREDIT_SCREENSHOTS: a folder to keep the
# page's screenshots in (docs/ has them).

def browser():
    webdriver = pytest.importorskip("selenium.webdriver", reason="Selenium is not installed (pip install selenium)")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not binary or not driver:
        pytest.skip("chromium or chromedriver is not installed (apt-get install chromium chromium-driver)")
    options = Options()
    options.binary_location = binary
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,900",
                 "--disable-dev-shm-usage"):
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=options)


def wait_for(condition, what, timeout: float = 180):
    """Poll ``condition`` until it is true; ``what`` (text, or a function giving it) says what
    was awaited when it never is."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")


@pytest.mark.long
def test_a_user_clicks_the_corners_tracks_fixes_a_frame_and_exports(clip, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from markeredit.studio import open_studio

    video = tmp_path / "clip.mp4"
    video.write_bytes((clip / "clip.mp4").read_bytes())
    shots = Path(os.environ["MARKEREDIT_SCREENSHOTS"]) if os.environ.get("MARKEREDIT_SCREENSHOTS") else tmp_path
    with open_studio(video, method="sift-h+flow") as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        base, headers = server.url.split("?")[0], {"X-Token": server.token}
        state = lambda: json.loads(request(base + "api/state", headers=headers)[1])
        d = browser()
        try:
            d.get(server.url)
            canvas = d.find_element(By.ID, "view")
            wait_for(lambda: state()["decoded"] == N, "the frames")
            wait_for(lambda: d.execute_script("return image.naturalWidth > 0"), "the first frame")

            def at(p):
                """Where frame pixel p is on the canvas, as an offset from its centre."""
                r = canvas.rect
                return ((p[0] + 0.5) * r["width"] / W - r["width"] / 2,
                        (p[1] + 0.5) * r["width"] / W - r["height"] / 2)

            key = 0
            for p in truth(key):
                ActionChains(d).move_to_element_with_offset(canvas, *at(p)).click().perform()
            assert d.find_element(By.ID, "status").text == "4 corners: press Track"
            d.save_screenshot(str(shots / "studio_corners.png"))
            d.find_element(By.ID, "track").click()
            wait_for(lambda: d.find_element(By.ID, "status").text == "track done", "the track")
            placed = state()["track"]
            assert len(placed) == N
            # the clicks land within a pixel of the true corners (the canvas is drawn scaled)
            assert np.abs(np.array(placed[str(key)]["corners"]) - truth(key)).max() < 1.0

            # to frame 9 with the arrow keys, then drag its top-left corner 3 px right
            canvas.send_keys(*[Keys.ARROW_RIGHT] * 9)
            assert d.find_element(By.ID, "frame-no").text == "9"
            tl = placed["9"]["corners"][0]
            step = canvas.rect["width"] / W
            ActionChains(d).move_to_element_with_offset(canvas, *at(tl)).click_and_hold() \
                .move_by_offset(round(3 * step), 0).release().perform()
            assert d.find_element(By.ID, "fixes").text == "9"
            d.find_element(By.ID, "track").click()
            done = lambda s: s["project"]["fixes"] and s["job"]["finished"] and s
            fixed = wait_for(lambda: done(state()), "the track with the fix")["track"]
            wait_for(lambda: d.find_element(By.ID, "status").text == "track done", "the page to say so")
            assert fixed["9"]["corners"][0][0] == pytest.approx(tl[0] + 3, abs=1.0)
            assert fixed["0"] == placed["0"]        # far from the fix: unchanged
            d.save_screenshot(str(shots / "studio_fix.png"))

            d.find_element(By.ID, "ad").send_keys(str(clip / "ad.png"))
            wait_for(lambda: d.find_element(By.ID, "status").text.startswith("loaded"), "the ad")
            d.find_element(By.ID, "export").click()
            said = lambda: (d.find_element(By.ID, "status").text, d.find_element(By.ID, "error").text)
            wait_for(lambda: said()[0] in ("export done", "export failed"), lambda: f"the export (the page says {said()})", timeout=30)
            assert said() == ("export done", ""), said()
            links = [a.text for a in d.find_elements(By.CSS_SELECTOR, "#files a")]
            for name in ("clip.track.json", "clip.track_ae.txt", "clip.track.nk", "clip.insert.mp4"):
                assert name in links and (tmp_path / name).is_file(), name
            exported = json.loads((tmp_path / "clip.track.json").read_text())
            assert exported["fixes"][0]["frame"] == 9
            assert d.find_element(By.ID, "error").text == ""
            d.save_screenshot(str(shots / "studio_export.png"))
        finally:
            d.quit()
            server.shutdown()
