"""Dense polish: a classical refinement of any map by keypoints and optical flow on the
rectified marker.

The image is pulled back onto the marker along the map. Keypoints matched between the marker
and the pulled-back image say first whether the marker is flat (they all agree with one
homography: the map is corrected by it, and no flow runs) and otherwise where a bend went, as a
start beyond flow's reach. DIS optical flow (OpenCV) between the marker's fine detail and the
pulled-back image's then gives what misalignment is left. The flow is smoothed, weighted by
texture and by how well it explains the image (flow is only trustworthy where there is detail,
and not under an occluder): a penalised spline plus the local average of what it leaves, so a
bend carries on into untextured parts. It is composed with the map. In a video the last
frame's polished map is a second start. The polish is kept only where it aligns the fine detail
clearly better, so an exact homography on a flat poster is not traded for flow noise. Where
the keypoints find nothing at all (dim light, heavy noise) the last frame's map is carried
forward by the same flow, if the marker's detail is still there along it.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .classical import guided_matches, second_distances
from .correspondence import Correspondence, Matcher
from .filters import detail8, fine_detail, wide_blur
from .follow import FollowConfig, follow
from .geometry import (OFF_IMAGE, apply_homography, fit_homography, homography_map, inside, is_homography_map,
                       is_plausible_homography, normalised_homography, pixel_grid, resize_map, sample, sample_replicate, scale_matrix)
from .images import content_key, remembered
from .metrics import band_correlation, normalised_detail_error


@dataclass(frozen=True)
class PolishConfig:
    passes: int = 3          # flow passes, each on the image pulled back along the last
    max_side: int = 320      # longer side of the working grid the flow is computed on
    smooth: float = 0.03     # smoothing of the residual, as a share of the working diagonal
    accept: float = 0.8      # kept only if the alignment error falls below this share of before
    min_shift: float = 0.75  # ... and it moves the map by more than this (image px, mean): below,
                             # the flow's own noise is as large as what it corrects
    reach: float = 40.0      # keypoints of the pulled-back image are matched this far (working
                             # px; 0: off)
    planar_matches: int = 30 # with this many keypoint matches, 80% of them within 1 px of one
                             # homography tells a flat marker: flow is not run on it


def _bspline_weights(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic B-spline at positions ``t`` ``(n,)`` in control-point units (``1 <= t <= k-2``):
    the first of the four control points each depends on, and their weights ``(n, 4)``."""
    i = np.floor(t).astype(int)
    u = t - i
    return i - 1, np.stack([(1 - u) ** 3 / 6, (3 * u ** 3 - 6 * u ** 2 + 4) / 6,
                            (-3 * u ** 3 + 3 * u ** 2 + 3 * u + 1) / 6, u ** 3 / 6], 1)


def bspline_basis(x: np.ndarray, n: int, knots: int) -> np.ndarray:
    """Uniform cubic B-spline basis ``(len(x), knots)`` at pixel positions ``x`` over a side
    of ``n`` pixels, its ``knots`` control points spread so that pixels 0 .. n-1 span the
    middle ``knots - 3`` intervals."""
    t = np.clip(np.asarray(x, np.float64), 0, n - 1) / max(n - 1, 1) * (knots - 3) + 1.0
    i0, wts = _bspline_weights(np.minimum(t, knots - 2 - 1e-9))
    B = np.zeros((len(t), knots))
    rows = np.arange(len(t))
    for k in range(4):
        B[rows, i0 + k] = wts[:, k]
    return B


@dataclass(frozen=True)
class Spline:
    """A smooth field on an ``h x w`` grid: control values ``(ky, kx, c)`` of a tensor cubic
    B-spline."""

    coef: np.ndarray
    h: int
    w: int

    @staticmethod
    def fit(points: np.ndarray, values: np.ndarray, weight: np.ndarray, h: int, w: int,
            knots: int = 8, stiffness: float = 1e-3) -> "Spline":
        """Weighted least squares to scattered ``values`` ``(n, c)`` at ``points`` ``(n, 2)``
        (x, y pixels), the second differences of the control values penalised by
        ``stiffness`` (relative to the data's weight): where there are no data, the field
        continues linearly from its neighbours."""
        kx, ky = min(knots, max(4, w // 8)), min(knots, max(4, h // 8))
        Bx, By = bspline_basis(points[:, 0], w, kx), bspline_basis(points[:, 1], h, ky)
        A = (By[:, :, None] * Bx[:, None, :]).reshape(len(points), ky * kx)
        AtW = A.T * weight.astype(np.float64)
        lhs = AtW @ A
        D2 = lambda k: np.diff(np.eye(k), 2, axis=0)
        P = np.kron(np.eye(ky), D2(kx).T @ D2(kx)) + np.kron(D2(ky).T @ D2(ky), np.eye(kx))
        lam = stiffness * max(float(np.trace(lhs)) / (kx * ky), 1e-12)
        coef = np.linalg.solve(lhs + lam * (P + 1e-9 * np.eye(kx * ky)), AtW @ values.astype(np.float64))
        return Spline(coef.reshape(ky, kx, -1), h, w)

    def grid(self) -> np.ndarray:
        """The field at every pixel, ``(h, w, c)`` float32 (``Y C X^T`` per channel)."""
        ky, kx, c = self.coef.shape
        X = bspline_basis(np.arange(self.w), self.w, kx)
        Y = bspline_basis(np.arange(self.h), self.h, ky)
        return np.stack([Y @ self.coef[..., k] @ X.T for k in range(c)], -1).astype(np.float32)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """The field at ``points`` ``(n, 2)`` -> ``(n, c)``."""
        ky, kx, c = self.coef.shape
        Bx, By = bspline_basis(points[:, 0], self.w, kx), bspline_basis(points[:, 1], self.h, ky)
        return np.einsum("ny,yxc,nx->nc", By, self.coef, Bx)


def smooth_surface(values: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """Smooth ``values`` ``(h, w, c)`` under ``weight`` ``(h, w)``: a penalised spline
    (``Spline.fit`` on every 4th pixel) plus the weighted local average (normalised
    convolution over ``sigma`` pixels) of what it leaves; ``(h, w, c)``.

    The spline follows a bend region by region (a paper's curl is not one polynomial), and
    where the weight vanishes (an untextured corner, the border band) it continues the bend
    from its neighbours, not flat as a local average alone would."""
    h, w, c = values.shape
    pts = pixel_grid(h, w, stride=4).reshape(-1, 2)
    surface = Spline.fit(pts, values[::4, ::4].reshape(-1, c), weight[::4, ::4].reshape(-1), h, w).grid()
    wt = weight.astype(np.float32)
    rest = wide_blur((values - surface) * wt[..., None], sigma).reshape(h, w, c) \
        / (wide_blur(wt, sigma)[..., None] + 1e-6)
    return surface + rest


@dataclass(frozen=True)
class KeypointOffsets:
    """Where the marker's keypoints lie in the image pulled back onto it along a rough map.

    field: the offsets as a smooth field ``(h, w, 2)`` (marker pixel -> pulled-back pixel);
    matches: robust matches; planar: the share of them within 1 px of the single homography
    ``G`` ``(3, 3)`` (marker -> pulled-back pixels) that fits them best."""

    field: np.ndarray
    matches: int
    planar: float
    G: np.ndarray


_MARKER_KEYPOINTS: dict[bytes, tuple[np.ndarray, np.ndarray | None]] = {}


def _marker_keypoints(marker: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """SIFT keypoints ``(n, 2)`` and descriptors of the (working-size) marker, remembered for
    the last few markers: a video polishes the same marker every frame."""
    def detect():
        k, d = cv2.SIFT_create(2000).detectAndCompute(cv2.cvtColor(marker, cv2.COLOR_RGB2GRAY), None)
        return np.float64([p.pt for p in k]).reshape(-1, 2), d
    return remembered(_MARKER_KEYPOINTS, content_key(marker), detect)


def keypoint_offsets(marker: np.ndarray, pulled: np.ndarray, valid: np.ndarray, reach: float,
                     min_matches: int = 12) -> KeypointOffsets | None:
    """SIFT keypoints of ``marker`` ``(h, w, 3)`` matched to those of ``pulled`` ``(h, w, 3)``
    (the image pulled back onto the marker along a rough map) within ``reach`` px, over
    ``valid`` ``(h, w)``; a penalised spline fitted to their offsets with robust reweighting.
    None with fewer than ``min_matches``.

    A homography fitted to a bent marker can be tens of pixels off at its far side, beyond
    what flow reaches; keypoints find those offsets wherever the marker has detail. And where
    they all agree with one homography the marker is flat, which the alignment error alone
    cannot tell: flow lowers it on a flat marker seen at a slant too, by fitting the slant's
    blur."""
    h, w = marker.shape[:2]
    p1, d1 = _marker_keypoints(marker)
    k2, d2 = cv2.SIFT_create(2000).detectAndCompute(cv2.cvtColor(pulled, cv2.COLOR_RGB2GRAY),
                                                    valid.astype(np.uint8))
    if d1 is None or d2 is None or len(p1) < min_matches or len(k2) < min_matches:
        return None
    p2 = np.float64([k.pt for k in k2])
    # the pulled-back image looks like the marker: nearest descriptors with the ratio test,
    # kept where they land within reach, give a first field; then each keypoint competes only
    # near where that puts it, which recovers the matches a repeated detail took out
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    pairs = [p for p in knn if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
    second = second_distances(knn, len(p1))
    src = p1[[p[0].queryIdx for p in pairs]].reshape(-1, 2)
    dst = p2[[p[0].trainIdx for p in pairs]].reshape(-1, 2)
    near = np.linalg.norm(dst - src, axis=1) < reach
    src, dst = src[near], dst[near]
    for guided in (False, True):
        if len(src) < min_matches:
            return None
        wt = np.ones(len(src))
        for _ in range(4):  # Cauchy reweighting: a wrong match counts less the farther it is off
            spline = Spline.fit(src, dst - src, wt, h, w, knots=6, stiffness=1e-2)
            wt = 1.0 / (1.0 + (np.linalg.norm(src + spline(src) - dst, axis=1) / 2.0) ** 2)
        if not guided:
            src, dst = guided_matches(p1, d1, p2, d2, p1 + spline(p1), 5.0, 0.8, second)
    inl = wt > 0.5
    if inl.sum() < min_matches:
        return None
    G = normalised_homography(cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 1.0, maxIters=5000,
                                                 confidence=0.999)[0])
    if G is None:
        return None
    planar = float((np.linalg.norm(apply_homography(G, src[inl]) - dst[inl], axis=1) < 1.0).mean())
    return KeypointOffsets(spline.grid(), int(inl.sum()), planar, G)


def polish_map(marker: np.ndarray, image: np.ndarray, m: np.ndarray, valid: np.ndarray,
               config: PolishConfig = PolishConfig(), start: np.ndarray | None = None) -> np.ndarray:
    """The map ``m`` ``(Hm, Wm, 2)`` (marker -> image pixels) polished by optical flow over the
    marker pixels ``valid`` ``(Hm, Wm)``; ``m`` itself where the polish does not help.
    start: another map ``(Hm, Wm, 2)`` to polish from where it aligns better than ``m`` (in a
    video, the last frame's polished map: a homography fitted to a bend can be tens of pixels
    off at the corners, further than flow reaches, while the bend moves little in a frame)."""
    hm, wm = marker.shape[:2]
    if valid.sum() < 64:
        return m
    # Work at the marker's resolution in the image (no finer): a marker shown smaller than its
    # pixels is blurred there, and flow between a sharp and a blurred copy fits the blur.
    gy, gx = np.gradient(np.where(valid[..., None], m, np.nan), axis=(0, 1))
    shown = float(np.sqrt(np.nanmedian(np.abs(gx[..., 0] * gy[..., 1] - gx[..., 1] * gy[..., 0]))))
    s = min(1.0, config.max_side / max(hm, wm), shown if np.isfinite(shown) and shown > 0 else 1.0)
    h, w = max(8, round(hm * s)), max(8, round(wm * s))
    mk = cv2.resize(marker, (w, h), interpolation=cv2.INTER_AREA) if s < 1 else marker
    ref = fine_detail(mk)
    ms = resize_map(m, h, w)
    ok = cv2.resize(valid.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    ok &= inside(ms, *image.shape[:2])
    if ok.sum() < 64:
        return m
    # flow is unreliable along the marker's border (half the patch is outside it, and the
    # frame there mixes in the background): the residual is continued from inside, and the
    # alignment is judged inside
    b = max(6, round(0.02 * max(h, w)))
    inner = np.zeros((h, w), bool)
    inner[b:-b, b:-b] = True
    ok &= inner
    if ok.sum() < 64:
        return m
    before = normalised_detail_error(ref, image, ms, ok)
    texture = cv2.GaussianBlur(np.abs(cv2.Laplacian(cv2.GaussianBlur(ref, (0, 0), 1), cv2.CV_32F)), (0, 0), 2)
    sigma = config.smooth * float(np.hypot(h, w))
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    grid = pixel_grid(h, w).astype(np.float32)

    def one_pass(cur: np.ndarray) -> np.ndarray:
        pulled = fine_detail(sample(image, cur))
        flow = dis.calc(detail8(ref), detail8(pulled), None)        # ref(x) ~ pulled(x + flow(x))
        q = grid + flow
        fit = np.abs(sample_replicate(pulled[..., None], q)[..., 0] - ref)
        wgt = texture * np.exp(-((fit / 0.5) ** 2)) * ok + 1e-6
        return cur + smooth_surface(sample_replicate(cur, q) - cur, wgt, sigma)

    starts = [(m, ms)]
    kp = keypoint_offsets(mk, sample(image, ms), ok, config.reach) if config.reach > 0 else None
    if kp is not None and kp.matches >= config.planar_matches and kp.planar >= 0.8 \
            and is_homography_map(m):
        # flat (the keypoints agree with one homography after a homography): G corrects the
        # map, where it needs correcting at all. After a dense map (a network's) the same
        # agreement says nothing about the marker, only that what is left is small.
        corners = np.float64([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
        if np.abs(apply_homography(kp.G, corners) - corners).max() < 1.0:
            return m
        return _snapped(m, sample_replicate(ms, apply_homography(kp.G, grid)), ok, hm, wm)
    if kp is not None and start is None:
        # (in a video the last frame's polished map is the better start: the keypoints' field
        # is only as good as their spread, and the last frame's is the bend itself, moved a
        # little)
        bent = sample_replicate(ms, grid + kp.field)
        starts.append((m + resize_map(bent - ms, hm, wm), bent))
    if start is not None:
        ss = resize_map(np.nan_to_num(start, nan=OFF_IMAGE), h, w)
        if inside(ss, *image.shape[:2])[ok].all():
            starts.append((start, ss))
    # one pass from each start tells whether there is anything to gain (a flat poster's exact
    # fit: no); the starts that gain go on to the last pass, and the best aligned is kept (the
    # keypoints' start can lead after one pass and still end behind the homography's)
    tried = [(normalised_detail_error(ref, image, c, ok), full, s0, c)
             for full, s0 in starts for c in [one_pass(s0)]]
    tried = [t for t in tried if t[0] < config.accept * before]
    if not tried:
        return m
    done = []
    for _, full, s0, cur in tried:
        for _ in range(config.passes - 1):
            cur = one_pass(cur)
        done.append((normalised_detail_error(ref, image, cur, ok), full, s0, cur))
    err, base, base_s, cur = min(done, key=lambda t: t[0])
    if not err < config.accept * before:
        return m
    if float(np.linalg.norm(cur - ms, axis=-1)[ok].mean()) <= config.min_shift:
        return m
    # compose the smooth residual at full resolution: upsampling the residual (not the map)
    # keeps the border exact
    return (base + resize_map(cur - base_s, hm, wm)).astype(np.float32)


def _snapped(m: np.ndarray, cur: np.ndarray, ok: np.ndarray, hm: int, wm: int) -> np.ndarray:
    """The homography map ``(hm, wm, 2)`` closest to the working-grid map ``cur`` over ``ok``;
    ``m`` where it cannot be fitted."""
    h, w = cur.shape[:2]
    Hw = fit_homography(cur, ok.astype(np.float32), robust=False, stride=2)
    if Hw is None:
        return m
    Hf = Hw @ scale_matrix(w / wm, h / hm)
    return homography_map(Hf / Hf[2, 2], hm, wm)


CARRY_MIN_SHOWN = 0.25   # share of the marker the last frame's map must keep in the image to carry it
CARRY_MIN_NCC = 0.5      # band-passed correlation of marker and image that says the marker is there
CARRY_CHECK = 0.8        # below this, an answer is doubtful: the carried map is tried beside it
CARRY_MARGIN = 0.15      # ... and taken if its correlation is higher by this much



class PolishedMatcher:
    """Any matcher followed by the dense polish (method names ``"<base>+flow"``)."""

    accepts_init = True     # the polish starts from it where it fits better

    def __init__(self, base: Matcher, config: PolishConfig = PolishConfig(),
                 follow: FollowConfig | None = FollowConfig()):
        """follow: how a flat marker is followed from frame to frame (None: keypoints every frame)."""
        self.base, self.config, self.follow = base, config, follow
        self.name = f"{base.name}+flow"

    def match(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray | None = None) -> Correspondence:
        """As every matcher; ``init`` ``(Hm, Wm, 2)``: the last frame's map, handed to the base
        matcher where it takes one, a second start for the polish, and carried forward by the
        flow where the base's answer is missing or doubtful (see ``carried``). After a flat
        frame, the marker is first followed without keypoints (``follow.py``)."""
        if init is not None and self.follow is not None:
            c = self.followed(marker, image, init)
            if c is not None:
                return c
        c = self.base.match(marker, image, init=init) if init is not None and self.base.accepts_init \
            else self.base.match(marker, image)
        if c.homography is not None:
            c = self._polished(marker, image, c, init)
        if init is None:
            return c
        # In a video, keypoints in a dim, noisy frame can fit a plausible wrong homography
        # as easily as none: the answer must show the marker's detail, or the last frame's
        # map carried by flow does if it shows it better.
        score = -1.0
        if c.homography is not None:
            score = band_correlation(marker, image, c.map, c.visible & inside(c.map, *image.shape[:2]))
            c = replace(c, score=score)
            if score >= CARRY_CHECK:
                return c
        carried, carried_score = self.carried(marker, image, init)
        # clearly better only: blur lowers both scores alike, and there a flow carried from
        # frame to frame drifts along the blur while its correlation barely moves
        better = carried_score >= (CARRY_MIN_NCC if score < 0 else score + CARRY_MARGIN)
        return replace(carried, score=carried_score) if better and carried_score >= CARRY_MIN_NCC else c

    def followed(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray) -> Correspondence | None:
        """The marker followed from the last frame's map ``init`` ``(Hm, Wm, 2)`` where that was
        a homography's and the answer shows the marker's detail (``follow``); else None."""
        hm, wm = marker.shape[:2]
        H0 = fit_homography(init, robust=False, stride=8)
        if H0 is None or not is_homography_map(init, H0):
            return None
        H = follow(marker, image, H0, self.follow)
        if H is None or not is_plausible_homography(H, hm, wm):
            return None
        m = homography_map(H, hm, wm)
        shown = inside(m, *image.shape[:2])
        score = band_correlation(marker, image, m, shown)
        if score < CARRY_CHECK:
            return None
        return Correspondence(m, shown.astype(np.float32), H, score)

    def _polished(self, marker: np.ndarray, image: np.ndarray, c: Correspondence,
                  init: np.ndarray | None) -> Correspondence:
        valid = c.visible & np.isfinite(c.map).all(-1)
        m0 = np.nan_to_num(c.map, nan=OFF_IMAGE)
        # the last frame's map is a second start only where that frame needed the polish (a
        # flat poster's frames are exact homographies: no second start, no extra cost)
        again = init if init is not None and not is_homography_map(init) else None
        m = polish_map(marker, image, m0, valid, self.config, start=again)
        if m is m0:
            return c
        m = np.where(np.isfinite(c.map), m, np.nan).astype(np.float32)
        # the homography of the surface the polished map describes: on a bend the base's fit
        # to sparse matches wobbles from frame to frame, and smoothing over time follows it
        H = fit_homography(m, c.confidence, robust=False)
        return Correspondence(m, c.confidence, H if H is not None else c.homography)

    def carried(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray) -> tuple[Correspondence, float]:
        """The last frame's map ``init`` ``(Hm, Wm, 2)`` polished by flow on light-normalised
        detail (no keypoints needed: dim light, heavy noise, blur), and its
        ``band_correlation``; a failed correspondence and -1 where too little of it is left
        in the image."""
        hm, wm = marker.shape[:2]
        valid = np.isfinite(init).all(-1) & inside(init, *image.shape[:2])
        if valid.mean() < CARRY_MIN_SHOWN:
            return Correspondence.failed(hm, wm), -1.0
        m = polish_map(marker, image, np.nan_to_num(init, nan=OFF_IMAGE).astype(np.float32), valid, self.config)
        shown = inside(m, *image.shape[:2])
        H = fit_homography(m, shown.astype(np.float32), robust=False)
        if shown.mean() < CARRY_MIN_SHOWN or H is None:
            return Correspondence.failed(hm, wm), -1.0
        m = np.where(np.isfinite(init), m, np.nan).astype(np.float32)
        return Correspondence(m, shown.astype(np.float32), H), band_correlation(marker, image, m, shown)
