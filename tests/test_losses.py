import numpy as np
import torch

from nm_core.losses import (fundamental_matrix, sed_loss, sequence_l1_loss,
                            symmetric_epipolar_distance, visibility_loss)


def two_cameras():
    """Points on a plane-free 3-D cloud seen by two cameras with a known relative pose."""
    g = torch.Generator().manual_seed(0)
    d = torch.float64
    X = torch.rand(200, 3, generator=g, dtype=d) * torch.tensor([4.0, 3.0, 4.0], dtype=d) \
        + torch.tensor([-2.0, -1.5, 4.0], dtype=d)
    K = torch.tensor([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]], dtype=d)
    a = 0.2
    R = torch.tensor([[np.cos(a), 0, np.sin(a)], [0, 1.0, 0], [-np.sin(a), 0, np.cos(a)]], dtype=d)
    t = torch.tensor([-0.8, 0.1, 0.2], dtype=d)
    x1 = (X @ K.T)
    x1 = x1[:, :2] / x1[:, 2:]
    X2 = X @ R.T + t
    x2 = X2 @ K.T
    x2 = x2[:, :2] / x2[:, 2:]
    F = fundamental_matrix(K[None], K[None], R[None], t[None])
    return x1[None], x2[None], F, R, t


def test_sed_is_zero_for_exact_correspondences_and_grows_off_the_line():
    x1, x2, F, _, _ = two_cameras()
    sed = symmetric_epipolar_distance(x1, x2, F)
    assert sed.abs().max() < 1e-9
    # move x2 perpendicular to its epipolar line by d pixels: ED grows by d
    line = torch.cat([x1, torch.ones_like(x1[..., :1])], -1) @ F.transpose(1, 2)
    n = line[..., :2] / line[..., :2].norm(dim=-1, keepdim=True)
    d1 = symmetric_epipolar_distance(x1, x2 + 1.0 * n, F)
    d3 = symmetric_epipolar_distance(x1, x2 + 3.0 * n, F)
    assert (d3 > d1).all() and (d1 > 0.9).all()
    ed_fwd = (d1 - symmetric_epipolar_distance(x1, x2, F))
    assert ed_fwd.min() > 1.0  # forward part alone is ~1, the reverse adds more


def test_sed_loss_gradients_are_finite_and_capped():
    H, W = 12, 16
    pred = (torch.rand(1, 2, H, W) * 100).requires_grad_()
    x1, x2, F, _, _ = two_cameras()
    loss = sed_loss(pred, F.float(), cap=5.0)
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    assert loss.item() <= 5.0


def test_l_syn_is_zero_for_the_exact_map_and_weights_late_stages_more():
    gt = torch.rand(2, 2, 8, 8)
    valid = torch.ones(2, 8, 8, dtype=torch.bool)
    assert sequence_l1_loss([gt, gt], gt, valid).item() == 0
    off = gt + 1
    early = sequence_l1_loss([off, gt], gt, valid, gamma=0.8)
    late = sequence_l1_loss([gt, off], gt, valid, gamma=0.8)
    np.testing.assert_allclose([early.item(), late.item()], [0.8 * 2, 1.0 * 2], rtol=1e-6)
    valid[0] = False
    assert sequence_l1_loss([gt + valid[:, None] * 0 + (~valid[:, None]) * 9], gt, valid).item() == 0


def test_visibility_loss_prefers_correct_logits():
    vis = torch.tensor([[[True, False]]])
    good = visibility_loss(torch.tensor([[[[5.0, -5.0]]]]), vis)
    bad = visibility_loss(torch.tensor([[[[-5.0, 5.0]]]]), vis)
    assert good < 0.01 < bad


def test_match_loss_targets_the_cell_of_the_truth():
    from nm_core.losses import match_loss
    from nm_core.model.network import identity_map

    gt = identity_map(1, 16, 16, (16, 16), "cpu").clone()   # identity: cell k -> cell k
    valid = torch.ones(1, 16, 16, dtype=torch.bool)
    right = torch.eye(4).view(1, 4, 4) * 20
    wrong = torch.eye(4).flip(1).view(1, 4, 4) * 20
    assert match_loss(right, gt, valid, (16, 16)) < 1e-6 < match_loss(wrong, gt, valid, (16, 16))
    valid[:] = False
    assert match_loss(wrong, gt, valid, (16, 16)) == 0
