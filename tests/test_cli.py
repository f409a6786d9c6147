import json
import re

import cv2
import numpy as np
import pytest

from conftest import assert_clean_error, run_cli


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("fm") / "set"
    r = run_cli("nm_core", "synth", "-o", d, "--n", 3, "--seed", 4, "--size", "320x240", "--quiet")
    assert r.returncode == 0, r.stderr
    return d


def test_synth_writes_the_pair_format(tiny_set):
    pairs = sorted(p for p in tiny_set.iterdir() if p.is_dir())
    assert len(pairs) == 3
    for p in pairs:
        for f in ("marker.png", "image.png", "map.npy", "valid.png", "image_ref.png"):
            assert (p / f).exists()
        m = np.load(p / "map.npy")
        assert m.dtype == np.float32 and m.shape == (240, 320, 2)
    assert json.loads((tiny_set / "synth.json").read_text())["seed"] == 4


@pytest.mark.long
def test_eval_prints_a_table_for_every_method(tiny_set, tmp_path):
    out = tmp_path / "scores.json"
    r = run_cli("nm_core", "eval", tiny_set, "--method", "sift-h,orb-h", "--json", out, "--quiet")
    assert r.returncode == 0, r.stderr
    rows = [l for l in r.stdout.splitlines() if l.startswith("| sift-h") or l.startswith("| orb-h")]
    assert len(rows) == 2
    data = json.loads(out.read_text())
    assert {s["method"] for s in data["summary"]} == {"sift-h", "orb-h"}
    assert len(data["pairs"]["sift-h"]) == 3
    assert all(0 <= s["pck3"] <= 1 for s in data["summary"])


def test_match_writes_arrays_and_a_picture(tiny_set, tmp_path):
    p = sorted(x for x in tiny_set.iterdir() if x.is_dir())[0]
    out, viz = tmp_path / "m.npz", tmp_path / "m.png"
    r = run_cli("nm_core", "match", p / "marker.png", p / "image.png", "-o", out, "--viz", viz,
                "--method", "sift-h")
    assert r.returncode == 0, r.stderr
    z = np.load(out)
    assert z["map"].shape == (240, 320, 2) and z["confidence"].shape == (240, 320)
    assert z["homography"].shape == (3, 3) and np.isfinite(z["homography"]).all()
    # the arrays are the match: on the valid pixels most land within 3 px of the truth
    from nm_core.metrics import endpoint_error, pck

    truth, valid = np.load(p / "map.npy"), cv2.imread(str(p / "valid.png"), 0) > 127
    assert pck(endpoint_error(z["map"], truth), valid, 3) > 0.8
    assert cv2.imread(str(viz)).shape == (240, 640, 3)
    again = run_cli("nm_core", "match", p / "marker.png", p / "image.png", "-o", out)
    assert_clean_error(again, "exists")


def test_match_refuses_to_write_over_its_input(tiny_set):
    p = sorted(x for x in tiny_set.iterdir() if x.is_dir())[0]
    before = (p / "image.png").read_bytes()
    r = run_cli("nm_core", "match", p / "marker.png", p / "image.png", "-o", p / "image.png",
                "--overwrite")
    assert_clean_error(r, "same file as the input")
    assert (p / "image.png").read_bytes() == before


def test_bad_inputs_give_one_line_errors(tmp_path):
    fake = tmp_path / "fake.png"
    fake.write_text("not an image")
    assert_clean_error(run_cli("nm_core", "match", tmp_path / "missing.png", fake, "-o", tmp_path / "o.npz"),
                       "missing.png", "no such file")
    assert_clean_error(run_cli("nm_core", "match", fake, fake, "-o", tmp_path / "o.npz"),
                       "fake.png", "not a readable image")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_clean_error(run_cli("nm_core", "eval", empty), "no pairs found")
    assert_clean_error(run_cli("nm_core", "eval", tmp_path / "nowhere"), "does not exist")
    assert not (tmp_path / "o.npz").exists()


def test_synth_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    r = run_cli("nm_core", "synth", "-o", tmp_path, "--n", 1, "--size", "64x48", "--quiet")
    assert_clean_error(r, "not empty")
    assert (tmp_path / "keep.txt").read_text() == "mine"


def _fake_oxford(d, H):
    d.mkdir()
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((120, 160, 3)) * 255).astype(np.uint8), (0, 0), 2)
    cv2.imwrite(str(d / "img1.ppm"), img)
    for k in range(2, 4):
        cv2.imwrite(str(d / f"img{k}.ppm"), cv2.warpPerspective(img, H, (160, 120)))
        np.savetxt(d / f"H1to{k}p", H)


def test_convert_oxford_layout(tmp_path):
    H = np.array([[1.0, 0.02, 3.0], [-0.01, 1.0, 2.0], [0, 0, 1.0]])
    _fake_oxford(tmp_path / "seq", H)
    out = tmp_path / "pairs"
    r = run_cli("nm_core", "convert-oxford", tmp_path / "seq", "-o", out)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["seq_1to2", "seq_1to3"]
    np.testing.assert_allclose(np.loadtxt(out / "seq_1to2" / "H.txt"), H)
    r = run_cli("nm_core", "eval", out, "--method", "sift-h", "--quiet")
    assert r.returncode == 0, r.stderr


def test_convert_real_oxford(shared_data, tmp_path):
    out = tmp_path / "graf"
    r = run_cli("nm_core", "convert-oxford", shared_data / "oxford" / "graf", "-o", out)
    assert r.returncode == 0, r.stderr
    assert len(list(out.iterdir())) == 5


def test_help_has_examples():
    r = run_cli("nm_core", "--help")
    assert r.returncode == 0 and "examples:" in r.stdout


def test_train_help_names_every_preset():
    from nm_core.training import TRAIN_PRESETS

    r = run_cli("nm_core", "train", "--help")
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())   # argparse wraps the help text
    missing = [n for n in TRAIN_PRESETS if not re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", text)]
    assert not missing, text
