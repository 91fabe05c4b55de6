"""Photo input: formats, bit depths, channels, EXIF orientation, the transfer curve, bad input.

References: the sRGB and power-law curves in closed form, Rec. 709 weights, an EXIF tag
written by hand into a JPEG.
"""

import struct

import cv2
import numpy as np
import pytest

from caustic_fit import cli
from caustic_fit.errors import InputError
from caustic_fit.photo import image as imageio


def srgb_to_linear(c):
    c = np.asarray(c, float)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


@pytest.mark.parametrize("suffix", [".png", ".tif", ".webp", ".jpg"])
@pytest.mark.parametrize("channels", [1, 3, 4])
def test_formats_give_linear_luminance(tmp_path, suffix, channels):
    """A flat patch of known code values decodes to the closed-form luminance (JPEG and
    lossy WebP to within their quantisation on a flat patch: 2 code values)."""
    if suffix == ".jpg" and channels == 4:
        pytest.skip("JPEG has no alpha")
    bgr = np.array([40, 128, 200], np.uint8)
    img = np.zeros((32, 48, channels), np.uint8)
    img[:] = bgr[0] if channels == 1 else np.r_[bgr, 255][:channels]
    path = tmp_path / f"p{suffix}"
    params = [cv2.IMWRITE_WEBP_QUALITY, 101] if suffix == ".webp" else []
    assert cv2.imwrite(str(path), img if channels > 1 else img[:, :, 0], params)
    lum = imageio.read_photo(path)
    assert lum.dtype == np.float32 and lum.shape == (32, 48)
    lin = srgb_to_linear(bgr / 255.0)
    want = lin[0] if channels == 1 else 0.0722 * lin[0] + 0.7152 * lin[1] + 0.2126 * lin[2]
    tol = 0.0 if suffix in (".png", ".tif", ".webp") else 2 / 255
    assert abs(float(np.median(lum)) - want) <= tol + 1e-6


@pytest.mark.parametrize("dtype,top", [(np.uint8, 255), (np.uint16, 65535), (np.int32, None),
                                       (np.float64, 1.0)])
def test_any_dtype_power_law(dtype, top):
    """Code value c of full scale T -> (c / T) ** gamma exactly (gamma 2.2 as the renders)."""
    x = np.linspace(0, 1, 20 * 20).reshape(20, 20)
    if top is None:
        info = np.iinfo(dtype)
        a = (info.min + x * (info.max - info.min)).astype(dtype)
        want = ((a.astype(float) - info.min) / (info.max - info.min)) ** 2.2
    else:
        a = (x * top).astype(dtype) if top != 1.0 else x.astype(dtype)
        want = (a.astype(float) / top) ** 2.2
    np.testing.assert_allclose(imageio.to_luminance(a, gamma=2.2), want, atol=2e-6)


def test_sixteen_bit_png(tmp_path):
    a = np.full((20, 20), 30000, np.uint16)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    assert imageio.read_photo(tmp_path / "a.png", gamma="linear")[0, 0] == pytest.approx(30000 / 65535)


def _jpeg_with_orientation(img, orientation):
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 100])
    # a minimal EXIF APP1: TIFF header (little-endian), IFD0 with one entry (0x0112)
    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1)
    tiff += struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    app1 = b"Exif\x00\x00" + tiff
    seg = b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1
    data = buf.tobytes()
    return data[:2] + seg + data[2:]


@pytest.mark.parametrize("orientation,op", [(1, lambda a: a), (3, lambda a: a[::-1, ::-1]),
                                            (6, lambda a: np.rot90(a, -1)), (8, lambda a: np.rot90(a, 1))])
def test_exif_orientation_is_honoured(tmp_path, orientation, op):
    """A bright corner block lands where the EXIF orientation turns it (6: 90 deg clockwise)."""
    img = np.full((40, 64), 20, np.uint8)
    img[:10, :10] = 240
    path = tmp_path / "o.jpg"
    path.write_bytes(_jpeg_with_orientation(img, orientation))
    lum = imageio.read_photo(path)
    want = op(img)
    assert lum.shape == want.shape
    assert np.corrcoef(lum.ravel(), want.ravel().astype(float))[0, 1] > 0.95


@pytest.mark.parametrize("content,message", [
    (b"", "empty, not an image"),
    (b"hello, not an image at all", "not a readable image"),
])
def test_bad_files(tmp_path, content, message):
    path = tmp_path / "x.png"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        imageio.read_photo(path)


@pytest.mark.parametrize("shape,message", [((1, 1), "at least 16 x 16"), ((0, 5), "empty"),
                                           ((20, 20, 2), "grey, RGB or RGBA")])
def test_bad_arrays(shape, message):
    with pytest.raises(InputError, match=message):
        imageio.to_luminance(np.zeros(shape, np.uint8))


def test_bad_gamma():
    with pytest.raises(InputError, match="gamma must be"):
        imageio.to_luminance(np.zeros((20, 20)), gamma="nope")


@pytest.mark.parametrize("make,code", [("text", 2), ("tiny", 2), ("missing", 2)])
def test_command_bad_photo_is_one_line_exit_2(tmp_path, capsys, make, code):
    path = tmp_path / "p.png"
    if make == "text":
        path.write_text("not an image")
    elif make == "tiny":
        cv2.imwrite(str(path), np.zeros((1, 1), np.uint8))
    assert cli.main(["ridges", str(path), "--cavity", "circle:radius=40"]) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
