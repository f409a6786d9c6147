"""Property-based tests (hypothesis) of the geometry, the metrics and the command lines, and a
fuzz run over the image and video decoders."""
import argparse

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nm_core.geometry import (apply_homography, fit_homography, homography_map, invert_map, rectify,
                              resize_map, sample, scale_matrix)
from nm_core.metrics import endpoint_error, masked_psnr, masked_ssim, pck

FAST = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def homographies(draw):
    """Well-conditioned marker->image homographies of a 40x60 marker into a 120x160 image:
    the corners moved by up to 8 px from a centred placement (convex, not mirrored)."""
    src = np.float32([[0, 0], [59, 0], [59, 39], [0, 39]])
    base = src + np.float32([50, 40])
    jitter = np.array(draw(st.lists(st.floats(-8, 8), min_size=8, max_size=8)), np.float32).reshape(4, 2)
    return cv2.getPerspectiveTransform(src, base + jitter).astype(np.float64)


@FAST
@given(homographies())
def test_homography_round_trip(H):
    p = np.random.default_rng(0).uniform(0, 60, (50, 2))
    back = apply_homography(np.linalg.inv(H), apply_homography(H, p))
    np.testing.assert_allclose(back, p, atol=1e-6)


@FAST
@given(homographies())
def test_fit_homography_recovers_the_map_s_homography(H):
    m = homography_map(H, 40, 60)
    Hf = fit_homography(m)
    assert Hf is not None
    np.testing.assert_allclose(homography_map(Hf, 40, 60), m, atol=1e-2)


@FAST
@given(homographies())
def test_invert_map_inverts(H):
    m = homography_map(H, 40, 60)
    inv = invert_map(m, (120, 160), init_h=H)
    ok = np.isfinite(inv).all(-1)
    assert ok.sum() > 1000
    again = sample(m, inv)              # marker -> image of image -> marker: identity
    grid = np.stack(np.meshgrid(np.arange(160), np.arange(120)), -1).astype(np.float32)
    # where the inverse lands between marker pixel centres (bilinear sampling of m is exact there)
    inner = ok & (inv[..., 0] >= 0) & (inv[..., 0] <= 59) & (inv[..., 1] >= 0) & (inv[..., 1] <= 39)
    np.testing.assert_allclose(again[inner], grid[inner], atol=0.25)  # bilinear map between pixels


@FAST
@given(homographies(), st.integers(8, 40), st.integers(8, 60))
def test_resize_map_keeps_values_on_a_homography(H, h, w):
    """Resampling a homography's map onto another grid gives that grid's homography map."""
    S = scale_matrix(w / 60, h / 40)
    np.testing.assert_allclose(resize_map(homography_map(H, 40, 60), h, w),
                               homography_map(H @ np.linalg.inv(S), h, w), atol=0.05)


@FAST
@given(homographies())
def test_rectify_is_sampling_along_the_homography(H):
    noise = np.random.default_rng(1).random((120, 160, 3)).astype(np.float32) * 255
    img = np.clip(cv2.GaussianBlur(noise, (0, 0), 2) * 4 - 384, 0, 255).astype(np.uint8)  # smooth
    r = rectify(img, H, (40, 60))
    ref = sample(img, homography_map(H, 40, 60))
    err = np.abs(r.astype(int) - ref)
    # where the grid is no coarser than the image there is no prefilter, and warpPerspective
    # rounds to 1/32 px; where it is (at most 1.3x here), the prefilter of a smooth image
    # moves values little, and never the mean
    assert err.max() <= 12 and err.mean() <= 1.5, (err.max(), err.mean())
    assert abs(float(r.mean()) - float(ref.mean())) <= 1.0
    J = np.linalg.det(H[:2, :2] - np.outer(H[:2, 2], H[2, :2]))   # a first-order area ratio
    if J <= 0.9:
        assert err.max() <= 2, err.max()


@FAST
@given(st.integers(1, 30), st.integers(1, 30), st.floats(0.1, 10), st.integers(0, 2**31 - 1))
def test_pck_is_a_share_and_grows_with_the_threshold(h, w, t, seed):
    rng = np.random.default_rng(seed)
    pred, gt = rng.normal(0, 3, (h, w, 2)), rng.normal(0, 3, (h, w, 2))
    pred[rng.random((h, w)) < 0.1] = np.nan
    valid = rng.random((h, w)) < 0.7
    e = endpoint_error(pred, gt)
    assert (e >= 0).all()
    if valid.any():
        a, b = pck(e, valid, t), pck(e, valid, 2 * t)
        assert 0 <= a <= b <= 1
    else:
        assert np.isnan(pck(e, valid, t))


@FAST
@given(st.integers(0, 2**31 - 1))
def test_psnr_and_ssim_of_an_image_with_itself(seed):
    rng = np.random.default_rng(seed)
    a = (rng.random((24, 32, 3)) * 255).astype(np.uint8)
    mask = rng.random((24, 32)) < 0.5
    mask[10, 10] = True
    assert masked_psnr(a, a, mask) == float("inf")
    assert masked_ssim(a, a, mask) == pytest.approx(1.0)
    b = np.clip(a.astype(int) + rng.integers(-20, 21, a.shape), 0, 255).astype(np.uint8)
    assert masked_ssim(a, b, mask) < 1.0
    # PSNR is 10 log10(255^2 / MSE) over the masked pixels
    mse = float(((a.astype(float) - b)[mask] ** 2).mean())
    assert masked_psnr(a, b, mask) == pytest.approx(10 * np.log10(255 ** 2 / mse), rel=1e-9)
    # and more noise scores lower, on both
    c = np.clip(a.astype(int) + rng.integers(-60, 61, a.shape), 0, 255).astype(np.uint8)
    assert masked_psnr(a, c, mask) < masked_psnr(a, b, mask)
    assert masked_ssim(a, c, mask) < masked_ssim(a, b, mask)


@FAST
@given(st.integers(0, 10**6), st.integers(0, 10**6), st.integers(1, 10**6), st.integers(1, 10**6),
       st.sampled_from([",", ", ", " ,"]))
def test_a_region_round_trips(x, y, w, h, sep):
    from markeredit.cli import _region

    assert _region(sep.join(map(str, (x, y, w, h)))) == (x, y, w, h)


@pytest.mark.parametrize("text", ["", "1,2,3", "1,2,3,4,5", "a,b,c,d", "1.5,2,3,4", "1;2;3;4",
                                  "1,2,0,4", "1,2,3,-4", "-1,2,3,4", "1,,3,4"])
def test_a_bad_region_is_refused(text):
    from markeredit.cli import _region

    with pytest.raises(argparse.ArgumentTypeError, match="x,y,w,h"):
        _region(text)


@FAST
@given(st.text(alphabet="0123456789,-+ .x", max_size=20))
def test_the_region_parser_returns_a_region_or_a_usage_error(text):
    from markeredit.cli import _region

    try:
        got = _region(text)
    except argparse.ArgumentTypeError as e:
        assert "x,y,w,h" in str(e)
    else:
        assert len(got) == 4 and all(type(v) is int for v in got)
        assert got[0] >= 0 and got[1] >= 0 and got[2] >= 1 and got[3] >= 1


ARGS = st.lists(st.sampled_from(["track", "insert-ad", "propagate", "a.mp4", "--marker", "m.png", "--ad",
                                 "x.png", "-o", "out.mp4", "--fit", "cover", "bogus", "--crf", "-3",
                                 "--region", "1,2,3,4", "--keyframe", "x", "--relight", "off", "--quiet",
                                 "--occlusion", "--", "--method", "nope"]), max_size=10)


@FAST
@given(ARGS)
def test_markeredit_parser_never_raises_anything_but_a_usage_error(argv):
    from markeredit.cli import build_parser

    try:
        build_parser().parse_args(argv)
    except SystemExit as e:
        assert e.code == 2


def _fuzz(data: bytes, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 20))):
        op = rng.integers(0, 3)
        i = int(rng.integers(0, max(len(b), 1)))
        if op == 0 and b:
            b[i] = int(rng.integers(0, 256))
        elif op == 1:
            del b[i:i + int(rng.integers(1, 64))]
        else:
            b[i:i] = bytes(rng.integers(0, 256, int(rng.integers(1, 32)), dtype=np.uint8))
    return bytes(b)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(0, 2**31 - 1), st.sampled_from([".png", ".jpg", ".bmp", ".tif"]))
def test_image_decoder_fuzz(tmp_path_factory, seed, suffix):
    """Damaged image files either decode to uint8 RGB or raise ImageError, nothing else."""
    from nm_core.images import ImageError, load_image

    d = tmp_path_factory.mktemp("fuzz")
    img = (np.random.default_rng(seed).random((20, 30, 3)) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(suffix, img)
    p = d / f"f{suffix}"
    p.write_bytes(_fuzz(buf.tobytes(), seed))
    try:
        out = load_image(p)
    except ImageError as e:
        assert str(p) in str(e)
    else:
        assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3


@pytest.fixture(scope="module")
def tiny_video(tmp_path_factory):
    import imageio_ffmpeg

    p = tmp_path_factory.mktemp("v") / "v.mp4"
    w = imageio_ffmpeg.write_frames(str(p), (32, 24), fps=5, macro_block_size=1, ffmpeg_log_level="error")
    w.send(None)
    for i in range(5):
        w.send(np.full((24, 32, 3), 40 * i, np.uint8))
    w.close()
    return p.read_bytes()


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2**31 - 1))
def test_video_decoder_fuzz(tmp_path_factory, tiny_video, seed):
    """Damaged mp4 files either decode (some frames) or raise VideoError naming the file."""
    from markeredit.video import VideoError, probe, read_frames

    p = tmp_path_factory.mktemp("fuzzv") / "f.mp4"
    if seed % 2:   # anywhere: mostly an unreadable file
        p.write_bytes(_fuzz(tiny_video, seed))
    else:          # a few bytes of the coded frames: mostly decodable, with damaged pictures
        rng, b = np.random.default_rng(seed), bytearray(tiny_video)
        start, end = tiny_video.find(b"mdat") + 4, tiny_video.find(b"moov")
        end = end if end > start else len(b)
        for _ in range(int(rng.integers(1, 6))):
            b[int(rng.integers(start, end))] = int(rng.integers(0, 256))
        p.write_bytes(bytes(b))
    try:
        info = probe(p)
        frames = list(read_frames(p))
    except VideoError as e:
        assert str(p) in str(e)
    else:
        # probe refuses a file without frames; what it counts is what is decoded
        assert 1 <= info.frames <= 5 and len(frames) == info.frames, (info.frames, len(frames))
        assert all(f.shape == (info.height, info.width, 3) and f.dtype == np.uint8 for f in frames)
