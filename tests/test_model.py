import dataclasses
import json

import numpy as np

import pytest
import torch

from nm_core.model import MarkerNet
from nm_core.model.checkpoint import CheckpointError, load_model, save_model
from nm_core.training import TINY_MODEL, TRAIN_PRESETS, train


def test_forward_shapes_and_warm_start():
    net = MarkerNet(TINY_MODEL).eval()
    m, i = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        out = net(m, i, iters=3)
        assert len(out.maps) == 4 and len(out.visibility) == 4
        assert out.maps[-1].shape == (2, 2, 64, 64) and out.visibility[-1].shape == (2, 1, 64, 64)
        init = torch.rand(2, 2, 64, 64) * 60
        warm = net(m, i, init, iters=2)
        # stage 0 of a warm start is the start itself, exactly, at full resolution
        torch.testing.assert_close(warm.maps[0], init)


def test_checkpoint_round_trip_is_strict(tmp_path):
    net = MarkerNet(TINY_MODEL)
    save_model(tmp_path / "a.pt", net, step=1)
    back, ck = load_model(tmp_path / "a.pt")
    for k, v in net.state_dict().items():
        torch.testing.assert_close(back.state_dict()[k], v)
    assert back.cfg == TINY_MODEL and ck["step"] == 1


def test_bad_checkpoints_are_clear_errors(tmp_path):
    net = MarkerNet(TINY_MODEL)
    save_model(tmp_path / "good.pt", net)
    data = (tmp_path / "good.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_model(tmp_path / "trunc.pt")
    ck = torch.load(tmp_path / "good.pt", weights_only=True)
    ck["model"].pop(next(iter(ck["model"])))
    torch.save(ck, tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(tmp_path / "missing.pt")
    other = dict(ck, model=MarkerNet(dataclasses.replace(TINY_MODEL, feature_dim=24)).state_dict())
    torch.save(other, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="no such weights file"):
        load_model(tmp_path / "nope.pt")


def _initial_weights(cfg):
    """The weights a run of ``cfg`` starts from (train seeds torch before building the net)."""
    torch.manual_seed(cfg.seed)
    return MarkerNet(cfg.model).state_dict()


def _distance(a: dict, b: dict) -> float:
    return float(sum((a[k].float() - b[k].float()).abs().sum() for k in a if a[k].is_floating_point()))


@pytest.mark.long
def test_interrupted_training_resumes_to_the_same_weights(tmp_path):
    cfg = TRAIN_PRESETS["tiny"]
    train(cfg, tmp_path / "full", quiet=True)
    train(cfg, tmp_path / "split", quiet=True, stop_after=3)
    train(cfg, tmp_path / "split", quiet=True, resume=True)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    # and the weights did train: equal runs that never moved would pass the above
    moved = _distance(a, _initial_weights(cfg))
    assert moved > 1e-3, moved
    log = [json.loads(l) for l in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, cfg.steps + 1))
    assert (tmp_path / "split" / "curve.png").exists() and (tmp_path / "split" / "config.json").exists()
    with pytest.raises(FileExistsError):
        train(cfg, tmp_path / "full", quiet=True)


@pytest.mark.long
def test_two_process_ddp_training_on_cpu(tmp_path):
    """torchrun with the gloo backend: two ranks share a batch; rank 0 writes the run."""
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_port", str(port), "-m", "nm_core", "train", "--preset", "tiny",
                        "-o", str(tmp_path / "ddp"), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    log = [json.loads(l) for l in (tmp_path / "ddp" / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log] == list(range(1, TRAIN_PRESETS["tiny"].steps + 1))
    assert all(np.isfinite(x["loss"]) for x in log)
    load_model(tmp_path / "ddp" / "last.pt")
    # the two ranks train what one process trains on the whole batch: the same path, up to
    # how the per-rank losses are averaged (a run whose ranks never share gradients ends
    # about half as far from it as from the start)
    cfg = TRAIN_PRESETS["tiny"]
    train(cfg, tmp_path / "single", quiet=True)
    a = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "single" / "last.pt", weights_only=True)["model"]
    apart, moved = _distance(a, b), _distance(b, _initial_weights(cfg))
    assert apart < 0.15 * moved, (apart, moved)


def test_a_nan_loss_stops_training_with_its_step(tmp_path, monkeypatch):
    import nm_core.training.objective as T

    real, calls = T.sequence_l1_loss, []

    def poisoned(*a, **k):
        calls.append(1)
        loss = real(*a, **k)
        return loss * float("nan") if len(calls) >= 3 else loss

    monkeypatch.setattr(T, "sequence_l1_loss", poisoned)
    cfg = dataclasses.replace(TRAIN_PRESETS["tiny"], p_sed=0.0, p_fine=0.0, ckpt_every=2)
    with pytest.raises(FloatingPointError, match="at step 2"):
        train(cfg, tmp_path / "nan", quiet=True)
    # its last checkpoint holds the two good steps: trained weights, no NaN in them
    ck = torch.load(tmp_path / "nan" / "last.pt", weights_only=True)
    assert ck["step"] == 2
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())
    assert _distance(ck["model"], _initial_weights(cfg)) > 1e-3


@pytest.mark.long
def test_fine_tuning_starts_from_the_given_weights(tmp_path):
    cfg = TRAIN_PRESETS["tiny"]
    train(cfg, tmp_path / "base", quiet=True)
    # lr 0: the fine-tuned run must end exactly where it started, i.e. at the init weights
    train(dataclasses.replace(cfg, init=str(tmp_path / "base" / "last.pt"), lr=0.0, steps=2),
          tmp_path / "tuned", quiet=True)
    a = torch.load(tmp_path / "base" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "tuned" / "last.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    # with a learning rate it moves from there, a little: far less than the base run moved
    # from the fresh weights (a run that ignored --init would start from those)
    train(dataclasses.replace(cfg, init=str(tmp_path / "base" / "last.pt"), steps=2),
          tmp_path / "tuned2", quiet=True)
    c = torch.load(tmp_path / "tuned2" / "last.pt", weights_only=True)["model"]
    fresh = _initial_weights(cfg)
    assert 0 < _distance(c, a) < 0.5 * _distance(a, fresh), (_distance(c, a), _distance(a, fresh))
    other = dataclasses.replace(cfg, model=dataclasses.replace(TINY_MODEL, hidden_dim=24),
                                init=str(tmp_path / "base" / "last.pt"))
    with pytest.raises(ValueError, match="another model config"):
        train(other, tmp_path / "bad", quiet=True)


def test_points_on_the_horizon_stay_finite_under_the_sed_loss():
    """A prediction on the rectifying homography's horizon (w = 0) gave NaN at step 206 of a
    fine-tuning run; the capped SED must stay finite, and so must its gradient."""
    from nm_core.losses import sed_loss
    from nm_core.model.network import warp_points

    M = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0.01, 0, 1.0]]])
    m = torch.zeros(1, 2, 2, 2, requires_grad=True)
    pts = m + torch.tensor([-100.0, 5.0]).view(1, 2, 1, 1)          # x = -100: w = 0
    F_ = torch.tensor([[[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]])      # a pure x-translation
    loss = sed_loss(warp_points(M, pts), F_, cap=20.0)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(m.grad).all()


def test_step_kinds_take_their_shares_and_tiny_runs_all_three():
    from nm_core.training import step_kind

    cfg = dataclasses.replace(TRAIN_PRESETS["cpu-small"], p_sed=0.2, p_fine=0.5)
    kinds = [step_kind(cfg, s) for s in range(4000)]
    assert abs(kinds.count("sed") / 4000 - 0.2) < 0.03
    assert abs(kinds.count("fine") / 4000 - 0.5) < 0.03
    assert {step_kind(TRAIN_PRESETS["tiny"], s) for s in range(TRAIN_PRESETS["tiny"].steps)} \
        == {"sed", "fine", "flying"}
    # without either share every step is a plain FlyingMarkers step, as before
    plain = dataclasses.replace(cfg, p_sed=0.0, p_fine=0.0)
    assert {step_kind(plain, s) for s in range(100)} == {"flying"}


@pytest.mark.long
def test_training_lowers_the_validation_error_from_its_start(tmp_path):
    """Forty steps of the tiny model: the refinement's PCK-3 on the fixed validation set
    grows several times over the untrained network's, and past the start it refines."""
    from nm_core.training import validate, validation_set

    cfg = dataclasses.replace(TRAIN_PRESETS["tiny"], steps=40, val_every=40, p_sed=0.0, p_fine=0.0, lr=2e-3)
    val = validation_set(cfg)
    torch.manual_seed(cfg.seed)
    before = validate(MarkerNet(cfg.model), val)
    train(cfg, tmp_path / "run", quiet=True)
    after = validate(load_model(tmp_path / "run" / "last.pt")[0], val)
    assert after["pck3"] > 3 * before["pck3"], (before, after)
    assert after["pck3"] > after["pck3_start"], after
    log = [json.loads(l) for l in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["pck3"] == pytest.approx(after["pck3"])
