import cv2
import numpy as np
import pytest

from nm_core.images import ImageError, load_image


@pytest.mark.parametrize("kind", ["gray", "rgba", "gray16", "rgb16", "palette", "cmyk"])
def test_formats_are_converted_to_rgb8(tmp_path, kind):
    rng = np.random.default_rng(0)
    base = (rng.random((20, 30, 3)) * 255).astype(np.uint8)
    p = tmp_path / f"{kind}.png"
    if kind == "gray":
        cv2.imwrite(str(p), base[..., 0])
    elif kind == "rgba":
        cv2.imwrite(str(p), np.dstack([base, np.full((20, 30), 255, np.uint8)]))
    elif kind == "gray16":
        cv2.imwrite(str(p), base[..., 0].astype(np.uint16) * 257)
    elif kind == "rgb16":
        cv2.imwrite(str(p), base.astype(np.uint16) * 257)
    elif kind == "palette":
        from PIL import Image

        Image.fromarray(base).convert("P").save(p)
    else:
        from PIL import Image

        p = tmp_path / "cmyk.jpg"
        Image.fromarray(base).convert("CMYK").save(p, quality=98)
    img = load_image(p)
    assert img.dtype == np.uint8 and img.shape == (20, 30, 3)
    if kind == "cmyk":  # the colours come back (not inverted, not gray)
        assert np.abs(img.astype(int) - base).mean() < 12
    if kind in ("rgb16", "rgba"):
        np.testing.assert_array_equal(img, base[..., ::-1])


def test_text_file_named_png_is_refused(tmp_path):
    p = tmp_path / "fake.png"
    p.write_text("hello")
    with pytest.raises(ImageError, match="not a readable image"):
        load_image(p)


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(ImageError, match="no such file"):
        load_image(tmp_path / "nope.png")
