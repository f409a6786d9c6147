"""markeredit batch: many jobs from one jobs file, run in parallel, with logs, a summary and reruns."""
import csv
import json
import shutil
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from conftest import assert_clean_error, run_cli
from nm_core.images import save_image
from nm_core.synth.posters import make_poster

W, H, FRAMES = 160, 120, 10


def pose(t: int) -> np.ndarray:
    """The poster (W x H pixels) at frame t: half size, sliding right and down."""
    return np.array([[0.5, 0.02, 20.0 + 1.5 * t], [-0.02, 0.5, 15.0 + 0.5 * t], [0, 0, 1.0]])


def film(path, poster: np.ndarray, bg: np.ndarray) -> list[np.ndarray]:
    """A clip of the poster sliding over ``bg``, rendered at 4x and area-averaged as a camera would."""
    from markeredit.video import VideoWriter

    frames, up = [], np.diag([4.0, 4.0, 1.0])
    w = VideoWriter(path, W, H, 10, crf=8)
    for t in range(FRAMES):
        warped = cv2.warpPerspective(poster, up @ pose(t), (4 * W, 4 * H)).astype(np.float32)
        cover = cv2.warpPerspective(np.ones((H, W), np.float32), up @ pose(t), (4 * W, 4 * H))
        warped = cv2.resize(warped, (W, H), interpolation=cv2.INTER_AREA)
        a = cv2.resize(cover, (W, H), interpolation=cv2.INTER_AREA)[..., None]
        frames.append(np.clip(bg * (1 - a) + warped + 0.5, 0, 255).astype(np.uint8))
        w.write(frames[-1])
    w.close()
    return frames


@pytest.fixture(scope="module")
def media(tmp_path_factory):
    """Two clips of one poster over two backgrounds, the poster, an ad, a frame of clip a with
    a mark drawn on it (for propagate), and a "picture" that is not one."""
    d = tmp_path_factory.mktemp("media")
    poster = make_poster(np.random.default_rng(0), H, W)
    save_image(d / "poster.png", poster)
    save_image(d / "ad.png", make_poster(np.random.default_rng(5), H, W))
    frames = film(d / "a.mp4", poster, cv2.GaussianBlur(make_poster(np.random.default_rng(1), H, W), (0, 0), 4))
    film(d / "b.mp4", poster, cv2.GaussianBlur(make_poster(np.random.default_rng(2), H, W), (0, 0), 4))
    edit = frames[2].copy()
    cv2.circle(edit, (60, 45), 5, (255, 0, 0), -1)
    save_image(d / "edit.png", edit)
    (d / "broken.png").write_text("not a picture")
    return d


def jobs(media, broken: bool = True) -> list[dict]:
    """A mix of the three commands; with ``broken``, first a job whose ad cannot be read (it
    fails at once, while the others have yet to start)."""
    rows = [{"command": "track", "video": f"{media}/a.mp4", "output": "out/a.json", "marker": f"{media}/poster.png",
             "args": "--csv out/a.csv"},
            {"command": "insert-ad", "video": f"{media}/a.mp4", "output": "out/a_ad.mp4",
             "marker": f"{media}/poster.png", "ad": f"{media}/ad.png", "fit": "cover"},
            {"command": "insert-ad", "video": f"{media}/b.mp4", "output": "out/b_ad.mp4",
             "marker": f"{media}/poster.png", "ad": f"{media}/ad.png"},
            {"command": "propagate", "video": f"{media}/a.mp4", "output": "out/a_edit.mp4",
             "marker": f"{media}/edit.png", "keyframe": "2"}]
    if broken:
        rows.insert(0, {"command": "insert-ad", "video": f"{media}/b.mp4", "output": "out/b_broken.mp4",
                        "marker": f"{media}/poster.png", "ad": f"{media}/broken.png"})
    return rows


OUTPUTS = ("a.json", "a.csv", "a_ad.mp4", "b_ad.mp4", "a_edit.mp4")
COLUMNS = ("command", "video", "output", "marker", "ad", "fit", "keyframe", "args", "corners", "fix")


def write_jobs(folder, rows, name: str = "jobs.csv"):
    """The rows as a jobs file (CSV or JSONL by ``name``), and an empty out/ beside it."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "out").mkdir(exist_ok=True)
    path = folder / name
    if name.endswith(".jsonl"):
        path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    else:
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)
    return path


def summary(path) -> dict[str, dict]:
    """The summary's rows by output."""
    with path.with_name(path.stem + ".summary.csv").open() as f:
        return {r["output"]: r for r in csv.DictReader(f)}


@pytest.fixture(scope="module")
def first_run(media, tmp_path_factory):
    """The batch with its failing job, two at a time."""
    path = write_jobs(tmp_path_factory.mktemp("batch"), jobs(media))
    return path, run_cli("markeredit", "batch", path, "--jobs", 2, "--quiet")


def test_a_failed_job_stops_no_other_and_is_reported(first_run):
    path, r = first_run
    out = path.parent / "out"
    assert r.returncode == 1, r.stderr
    for name in OUTPUTS:
        assert (out / name).stat().st_size > 0, name
    track = json.loads((out / "a.json").read_text())["tracks"][0]["frames"]
    assert len(track) == FRAMES and all(f["visible"] for f in track)
    assert not (out / "b_broken.mp4").exists()
    s = summary(path)
    assert [s[o]["status"] for o in ("out/a.json", "out/a_ad.mp4", "out/b_ad.mp4", "out/a_edit.mp4")] == ["ok"] * 4
    assert s["out/b_broken.mp4"]["status"] == "failed" and s["out/b_broken.mp4"]["exit_code"] == "1"
    # the failed job's log says why, in the command's own words; the table points at it
    log = path.parent / s["out/b_broken.mp4"]["log"]
    assert log == path.parent / "jobs.logs" / "002_b_broken.log"
    assert "broken.png: not a readable image" in log.read_text()
    assert "a_ad.mp4" in (path.parent / s["out/a_ad.mp4"]["log"]).read_text()    # the command's summary line
    line = next(l for l in r.stdout.splitlines() if "b_broken" in l)
    assert "failed" in line and "002_b_broken.log" in line
    assert "5 jobs: 4 ok, 1 failed, 0 skipped" in r.stdout


@pytest.mark.long
def test_a_rerun_skips_the_complete_jobs_and_runs_the_rest(first_run, media):
    path, _ = first_run
    out, logs = path.parent / "out", path.parent / "jobs.logs"
    stamps = {p: p.stat().st_mtime_ns for p in [*out.iterdir(), *logs.iterdir()]}
    again = run_cli("markeredit", "batch", path, "--quiet")
    assert again.returncode == 1, again.stderr
    s = summary(path)
    assert [r["status"] for r in s.values()] == ["failed"] + ["skipped"] * 4
    changed = {p.name for p, t in stamps.items() if p.stat().st_mtime_ns != t}
    assert changed == {"002_b_broken.log"}              # the failed job ran again, nothing else did

    # the ad repaired: the failed job runs, and the batch is done
    shutil.copy(media / "ad.png", path.parent / "fixed.png")
    rows = jobs(media)
    rows[0]["ad"] = "fixed.png"                         # relative to the jobs file's folder
    write_jobs(path.parent, rows)
    fixed = run_cli("markeredit", "batch", path, "--quiet")
    assert fixed.returncode == 0, fixed.stderr
    s = summary(path)
    assert s["out/b_broken.mp4"]["status"] == "ok" and (out / "b_broken.mp4").exists()
    assert [s[o]["status"] for o in list(s)[1:]] == ["skipped"] * 4

    # a row changed: that job runs again, replacing what the batch wrote before
    before = (out / "a_ad.mp4").read_bytes()
    rows[2]["args"] = "--crf 30"
    write_jobs(path.parent, rows)
    changed_row = run_cli("markeredit", "batch", path, "--quiet")
    assert changed_row.returncode == 0, changed_row.stderr
    s = summary(path)
    assert [r["status"] for r in s.values()] == ["skipped", "skipped", "ok", "skipped", "skipped"]
    assert (out / "a_ad.mp4").read_bytes() != before


@pytest.mark.long
def test_every_engine_writes_the_same_bytes(media, tmp_path):
    """One job at a time, two at a time, a Dask cluster the batch starts, one it is given (with
    the jobs as JSONL), and the command run on its own: the same files, byte for byte."""
    from distributed import LocalCluster

    rows = jobs(media, broken=False)
    runs = {"local-1": (write_jobs(tmp_path / "local-1", rows), ["--jobs", 1]),
            "local-2": (write_jobs(tmp_path / "local-2", rows), ["--jobs", 2]),
            "dask-local": (write_jobs(tmp_path / "dask-local", rows), ["--engine", "dask", "--jobs", 2])}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        runs["dask-address"] = (write_jobs(tmp_path / "dask-address", rows, "jobs.jsonl"),
                                ["--engine", "dask", "--address", cluster.scheduler_address])
        for name, (path, flags) in runs.items():
            r = run_cli("markeredit", "batch", path, *flags, "--quiet")
            assert r.returncode == 0, (name, r.stderr)
            assert [x["status"] for x in summary(path).values()] == ["ok"] * 4, name
        assert "markeredit" in cluster.scheduler.task_prefixes     # the jobs went through the cluster given
    alone = tmp_path / "alone"
    alone.mkdir()
    r = run_cli("markeredit", "insert-ad", media / "b.mp4", "--marker", media / "poster.png", "--ad",
                media / "ad.png", "-o", alone / "b_ad.mp4", "--quiet")
    assert r.returncode == 0, r.stderr
    assert (alone / "b_ad.mp4").read_bytes() == (tmp_path / "local-2" / "out" / "b_ad.mp4").read_bytes()
    for name in OUTPUTS:
        first = (tmp_path / "local-1" / "out" / name).read_bytes()
        for run in runs:
            assert (tmp_path / run / "out" / name).read_bytes() == first, (run, name)


def _valid(media) -> dict:
    return {"command": "track", "video": f"{media}/a.mp4", "output": "out/ok.json", "marker": f"{media}/poster.png"}


BAD = {
    "unknown command": ([{"command": "trak"}], ["row 3", "unknown command 'trak'"]),
    "missing ad": ([{"command": "insert-ad", "ad": ""}], ["row 3", "missing 'ad'"]),
    "duplicate output": ([{}], ["row 3", "out/ok.json is also the output of row 2"]),
    "missing video": ([{"video": "nowhere.mp4", "output": "out/x.json"}], ["row 3", "video nowhere.mp4 does not exist"]),
    "reads another's output": ([{"command": "insert-ad", "video": "out/ok.json", "output": "out/x.mp4",
                                 "ad": "a.png"}], ["row 3", "the output of row 2"]),
    "bad option": ([{"output": "out/x.json", "args": "--stride 0"}], ["row 3", "argument --stride"]),
    "overwrite in args": ([{"output": "out/x.json", "args": "--overwrite"}], ["row 3", "--force"]),
    "no marker nor corners": ([{"output": "out/x.json", "marker": ""}], ["row 3", "needs a marker or its corners"]),
    "a missing fix file": ([{"output": "out/x.json", "fix": "nofix.csv"}], ["row 3", "--fix nofix.csv does not exist"]),
    "bad corners": ([{"output": "out/x.json", "marker": "", "corners": "1,2,3"}], ["row 3", "X1,Y1"]),
}


@pytest.mark.parametrize("case", BAD)
def test_a_bad_jobs_file_is_one_line_and_runs_nothing(media, tmp_path, case):
    changes, words = BAD[case]
    rows = [_valid(media)] + [{**_valid(media), **c} for c in changes]
    for r in rows:
        if r.get("ad") == "a.png":
            r["ad"] = f"{media}/ad.png"
    path = write_jobs(tmp_path, rows)
    r = run_cli("markeredit", "batch", path, "--quiet")
    assert_clean_error(r, "jobs.csv", *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jobs.csv", "out"]    # no log, no summary
    assert not any((tmp_path / "out").iterdir())                                 # the valid job did not run


def test_a_jobs_file_without_an_output_column(media, tmp_path):
    path = tmp_path / "jobs.csv"
    path.write_text(f"command,video,marker\ntrack,{media}/a.mp4,{media}/poster.png\n")
    assert_clean_error(run_cli("markeredit", "batch", path), "jobs.csv: row 1", "missing column 'output'")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jobs.csv"]


def test_the_dask_engine_without_dask_is_one_clean_error(media, tmp_path, monkeypatch):
    from markeredit.batch import BatchError, BatchOptions, run_batch

    path = write_jobs(tmp_path, [_valid(media)])
    monkeypatch.setitem(sys.modules, "distributed", None)       # as if not installed
    with pytest.raises(BatchError, match=r"pip install 'markeredit\[dask\]'"):
        run_batch(path, BatchOptions(engine="dask"))
    assert not (tmp_path / "jobs.logs").exists()


@pytest.mark.long
def test_a_marker_never_found_fails_and_its_outputs_are_replaced_on_a_rerun(media, tmp_path):
    """Exit 3 (the marker in no frame): the track is still written, the job counts as failed,
    and a rerun runs it again over its own outputs instead of refusing them."""
    save_image(tmp_path / "flat.png", np.full((H, W, 3), 90, np.uint8))
    path = write_jobs(tmp_path, [{**_valid(media), "marker": "flat.png"}])
    for _ in range(2):
        r = run_cli("markeredit", "batch", path, "--quiet")
        assert r.returncode == 1, r.stderr
        s = summary(path)["out/ok.json"]
        assert (s["status"], s["exit_code"]) == ("failed", "3")
        assert "was not found" in (tmp_path / s["log"]).read_text()
        assert (tmp_path / "out" / "ok.json").exists()


@pytest.mark.long
def test_a_worker_that_dies_fails_its_own_job_only(media, tmp_path):
    """A worker process killed mid-job (as the out-of-memory killer would): that job is failed,
    and the next one runs in a new worker."""
    import psutil      # comes with distributed

    from markeredit.video import VideoWriter

    long_clip = tmp_path / "long.mp4"
    poster = make_poster(np.random.default_rng(0), H, W)
    frames = film(tmp_path / "short.mp4", poster, np.zeros((H, W, 3), np.float32))
    w = VideoWriter(long_clip, W, H, 10, crf=8)
    for _ in range(60):
        for f in frames:
            w.write(f)
    w.close()
    rows = [{**_valid(media), "video": "long.mp4", "output": "out/long.json"}, _valid(media)]
    path = write_jobs(tmp_path, rows)
    batch = subprocess.Popen([sys.executable, "-m", "markeredit", "batch", str(path), "--jobs", "1", "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "jobs.logs" / "002_long.log"
    deadline = time.monotonic() + 60
    while not log.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = [p for p in psutil.Process(batch.pid).children() if "spawn_main" in " ".join(p.cmdline())]
    assert len(workers) == 1 and log.exists()
    workers[0].kill()
    out, err = batch.communicate(timeout=120)
    assert batch.returncode == 1, err
    s = summary(path)
    assert (s["out/long.json"]["status"], s["out/long.json"]["exit_code"]) == ("failed", "")
    assert "worker process died" in log.read_text()
    assert s["out/ok.json"]["status"] == "ok" and (tmp_path / "out" / "ok.json").exists()


def test_rows_take_the_marker_by_its_corners_and_fixes(media, tmp_path):
    """The corners and fix columns: text in CSV, and in JSONL also numbers, read as the options."""
    from markeredit.batch import load_jobs

    quad = [[20, 15], [100, 17], [98, 75], [21, 74]]
    text = ",".join(str(v) for xy in quad for v in xy)
    fixes = tmp_path / "fixes.csv"
    fixes.parent.mkdir(parents=True, exist_ok=True)
    fixes.write_text(f"4,{text}\n")
    rows = [{"command": "track", "video": f"{media}/a.mp4", "output": "out/c.json", "corners": text,
             "keyframe": "2", "fix": f"6:{text};fixes.csv"},
            {"command": "insert-ad", "video": f"{media}/a.mp4", "output": "out/c.mp4", "corners": quad,
             "ad": f"{media}/ad.png", "keyframe": 2}]
    jobs = load_jobs(write_jobs(tmp_path, rows, "jobs.jsonl"))
    assert f"--corners={text}" in jobs[0].argv and f"--fix=6:{text}" in jobs[0].argv
    assert "--fix=fixes.csv" in jobs[0].argv and fixes.resolve() in jobs[0].inputs
    assert any(a.startswith("--corners=20,15,100,17") for a in jobs[1].argv) and "--keyframe=2" in jobs[1].argv
    r = run_cli("markeredit", "batch", tmp_path / "jobs.jsonl", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    track = json.loads((tmp_path / "out" / "c.json").read_text())
    assert track["keyframe"] == 2 and [f["frame"] for f in track["fixes"]] == [4, 6]
