"""Training losses: L_syn (paper eq. 1), L_SED (eqs. 2-3) and a visibility loss."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def sequence_l1_loss(maps: list[torch.Tensor], gt: torch.Tensor, valid: torch.Tensor,
                     gamma: float = 0.8) -> torch.Tensor:
    """L_syn over refinement stages with exponentially growing weights (RAFT).

    maps: stages of ``(B, 2, H, W)``; gt ``(B, 2, H, W)``; valid ``(B, H, W)`` bool.
    Each stage is the mean L1 over valid pixels; stage i of n weighs ``gamma^(n-1-i)``.
    """
    n = len(maps)
    v = valid.unsqueeze(1).float()
    denom = v.sum().clamp_min(1.0)
    loss = gt.new_zeros(())
    for i, m in enumerate(maps):
        err = (m - gt).abs() * v
        loss = loss + gamma ** (n - 1 - i) * err.sum() / denom
    return loss


def match_loss(logits: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
               image_hw: tuple[int, int]) -> torch.Tensor:
    """Cross-entropy of the global match (LoFTR-style coarse supervision).

    logits: ``(B, hm*wm, hi*wi)`` for the 1/8 marker cells against the 1/8 image cells;
    gt ``(B, 2, Hm, Wm)`` truth map in image pixels; valid ``(B, Hm, Wm)``; image_hw the
    image's ``(H, W)``. The target of a marker cell is the image cell its centre's truth
    falls in; cells that are mostly invalid or land outside the image are skipped.
    """
    B, n, m = logits.shape
    H, W = image_hw
    hi, wi = H // 8, W // 8
    g = F.avg_pool2d(gt * valid.unsqueeze(1), 8) / F.avg_pool2d(valid.unsqueeze(1).float(), 8).clamp_min(1e-6)
    ok = F.avg_pool2d(valid.unsqueeze(1).float(), 8)[:, 0] > 0.5
    cx = torch.floor((g[:, 0] + 0.5) / 8).long()
    cy = torch.floor((g[:, 1] + 0.5) / 8).long()
    ok &= (cx >= 0) & (cx < wi) & (cy >= 0) & (cy < hi)
    target = (cy.clamp(0, hi - 1) * wi + cx.clamp(0, wi - 1)).flatten(1)
    ok = ok.flatten(1)
    if not ok.any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits[ok], target[ok])


def visibility_loss(logits: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of ``(B, 1, H, W)`` logits against ``(B, H, W)`` visibility truth."""
    return F.binary_cross_entropy_with_logits(logits.squeeze(1), visible.float())


def fundamental_matrix(K1: torch.Tensor, K2: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """F ``(B, 3, 3)`` with ``x2^T F x1 = 0`` for cameras ``K1``, ``K2`` ``(B, 3, 3)`` and the
    relative pose ``X2 = R X1 + t`` (``R (B, 3, 3)``, ``t (B, 3)``)."""
    tx = torch.zeros_like(R)
    tx[:, 0, 1], tx[:, 0, 2] = -t[:, 2], t[:, 1]
    tx[:, 1, 0], tx[:, 1, 2] = t[:, 2], -t[:, 0]
    tx[:, 2, 0], tx[:, 2, 1] = -t[:, 1], t[:, 0]
    E = tx @ R
    return torch.linalg.inv(K2).transpose(1, 2) @ E @ torch.linalg.inv(K1)


def epipolar_distance(x: torch.Tensor, x2: torch.Tensor, F_: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """ED: distance of ``x2`` to the epipolar line ``F x`` of ``x``.

    x, x2: ``(B, N, 2)`` pixel coordinates; F_: ``(B, 3, 3)``. Returns ``(B, N)``.
    """
    xh = F.pad(x, (0, 1), value=1.0)
    x2h = F.pad(x2, (0, 1), value=1.0)
    line = xh @ F_.transpose(1, 2)                  # (B, N, 3): F x
    num = (line * x2h).sum(-1).abs()
    return num / (line[..., :2].pow(2).sum(-1) + eps).sqrt()


def symmetric_epipolar_distance(x: torch.Tensor, x2: torch.Tensor, F_: torch.Tensor) -> torch.Tensor:
    """SED(x, x', F) = ED(x, x', F) + ED(x', x, F^T) (paper eq. 2). Shapes as epipolar_distance."""
    return epipolar_distance(x, x2, F_) + epipolar_distance(x2, x, F_.transpose(1, 2))


def sed_loss(pred: torch.Tensor, F_: torch.Tensor, mask: torch.Tensor | None = None,
             cap: float = 20.0) -> torch.Tensor:
    """L_SED (paper eq. 3) with a robust cap: mean over pixels of ``min(SED, cap)``.

    pred: ``(B, 2, H, W)`` predicted locations in image B of every pixel of image A;
    F_: ``(B, 3, 3)`` from A to B; mask: optional ``(B, H, W)`` pixels to count.
    """
    B, _, H, W = pred.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=pred.dtype, device=pred.device),
                            torch.arange(W, dtype=pred.dtype, device=pred.device), indexing="ij")
    x = torch.stack([xs, ys], -1).view(1, -1, 2).expand(B, -1, -1)
    x2 = pred.flatten(2).transpose(1, 2)
    sed = symmetric_epipolar_distance(x, x2, F_).clamp(max=cap)
    if mask is None:
        return sed.mean()
    m = mask.flatten(1).float()
    return (sed * m).sum() / m.sum().clamp_min(1.0)
