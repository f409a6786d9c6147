"""Correspondence and alignment metrics (paper section 4)."""
from __future__ import annotations

import cv2
import numpy as np

from .filters import band_pass, fine_detail
from .geometry import sample
from .images import content_key, remembered


def endpoint_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-pixel EPE ``(h, w)`` between maps ``(h, w, 2)``; +inf where ``pred`` is NaN."""
    e = np.linalg.norm(pred.astype(np.float64) - gt, axis=-1)
    return np.where(np.isfinite(e), e, np.inf)


def pck(epe: np.ndarray, valid: np.ndarray, threshold: float) -> float:
    """Share of valid pixels with EPE below ``threshold`` pixels (NaN when none are valid)."""
    n = int(valid.sum())
    return float((epe[valid] < threshold).sum() / n) if n else float("nan")


def ssim_map(a: np.ndarray, b: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """Windowed SSIM (Wang et al. 2004, Gaussian window sigma 1.5) of two grayscale
    images ``(H, W)`` in 0..255. Returns ``(H, W)``."""
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    blur = lambda x: cv2.GaussianBlur(x, (11, 11), sigma, borderType=cv2.BORDER_REFLECT)
    mu_a, mu_b = blur(a), blur(b)
    va = blur(a * a) - mu_a ** 2
    vb = blur(b * b) - mu_b ** 2
    cov = blur(a * b) - mu_a * mu_b
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (va + vb + c2))


def masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM over ``mask`` of RGB images ``(H, W, 3)``, computed on luma.

    Windows straddling the mask's edge mix in uncovered pixels, so the map is averaged
    only over mask pixels whose whole window lies inside (erosion by the window radius),
    falling back to the mask itself when that leaves nothing.
    """
    if not mask.any():
        return float("nan")
    ga = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
    gb = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)
    s = ssim_map(ga, gb)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
    m = inner if inner.any() else mask
    return float(s[m].mean())


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR in dB over ``mask`` of uint8 images ``(H, W[, C])``."""
    if not mask.any():
        return float("nan")
    d = a.astype(np.float64)[mask] - b.astype(np.float64)[mask]
    mse = float((d ** 2).mean())
    return float("inf") if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def detail_error(marker: np.ndarray, image: np.ndarray, m: np.ndarray, mask: np.ndarray) -> float:
    """Mean absolute difference of fine detail (not normalised) between the marker
    ``(hm, wm, 3)`` and the image pulled back along the map ``m`` ``(hm, wm, 2)``, over
    ``mask`` ``(hm, wm)``."""
    return float(np.abs(fine_detail(sample(image, m), False) - fine_detail(marker, False))[mask].mean())


def normalised_detail_error(marker_detail: np.ndarray, image: np.ndarray, m: np.ndarray,
                            valid: np.ndarray) -> float:
    """Mean absolute difference of normalised fine detail between the marker's, given as
    ``marker_detail`` ``(h, w)`` (``fine_detail``), and the image pulled back along ``m``
    ``(h, w, 2)``, over ``valid`` ``(h, w)``: unmoved by the light's level and contrast."""
    return float(np.abs(fine_detail(sample(image, m)) - marker_detail)[valid].mean())


_MARKER_BANDS: dict[bytes, np.ndarray] = {}   # the last few markers' bands (a video asks every frame)


def band_correlation(marker: np.ndarray, image: np.ndarray, m: np.ndarray, valid: np.ndarray) -> float:
    """Normalised correlation of the marker's mid-frequency detail with the image's pulled
    back along ``m`` ``(Hm, Wm, 2)``, over ``valid`` ``(Hm, Wm)``: near 0 where the marker is
    not there, and unaffected by the light's level (a band-pass, then a correlation). The
    band starts above the finest scale, where a dim frame holds mostly sensor noise."""
    a = remembered(_MARKER_BANDS, content_key(marker), lambda: band_pass(marker))[valid]
    b = band_pass(sample(image, m))[valid]
    a, b = a - a.mean(), b - b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0
