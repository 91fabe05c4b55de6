"""Reading photos: any common file or array -> linear luminance, float32, once.

``read_photo(path)`` decodes PNG, JPEG, TIFF and WebP files (8- or 16-bit; grey, RGB or
RGBA), turns the picture upright as its EXIF orientation says, undoes the transfer curve
(sRGB by default, or a power law) and mixes the channels into Rec. 709 luminance:
    Y = 0.2126 R + 0.7152 G + 0.0722 B  (linear light, 0..1).
``to_luminance(array)`` does the same for an array already in memory (any dtype). Every
later step works on that float32 image; nothing converts it again.

Failure: an unreadable file, an image that is empty or too small, or a bad option raise
``caustic_fit.errors.InputError`` with one line that names the file (exit code 2).
"""

import contextlib
import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Float

from caustic_fit.errors import InputError, RunError

__all__ = ["MIN_SIZE", "SUFFIXES", "decode", "read_photo", "require_contrast", "to_luminance"]

SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".webp")
MIN_SIZE = 16  # px: smaller than this no outline or ridge can be measured
_REC709 = np.array([0.0722, 0.7152, 0.2126], np.float32)  # B, G, R (OpenCV order)


def _decode_transfer(x, gamma):
    """Code values in [0, 1] (float32) -> linear light; ``gamma``: "srgb", "linear" or > 0."""
    if gamma == "linear":
        return x
    if gamma == "srgb":
        return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    return np.power(x, np.float32(gamma), dtype=np.float32)


def _check_gamma(gamma):
    if isinstance(gamma, str):
        if gamma.lower() in ("srgb", "linear"):
            return gamma.lower()
        try:
            gamma = float(gamma)
        except ValueError:
            raise InputError(f"gamma must be 'srgb', 'linear' or a number > 0, "
                             f"got {gamma!r}") from None
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not np.isfinite(gamma) \
            or gamma <= 0:
        raise InputError(f"gamma must be 'srgb', 'linear' or a number > 0, got {gamma!r}")
    return float(gamma)


def to_luminance(image: np.ndarray, gamma: str | float = "srgb",
                 name: str = "image") -> Float[np.ndarray, "H W"]:
    """Convert an image array of any dtype to linear luminance.

    Arguments:
        image: (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) array, channels in OpenCV order
            (B, G, R[, A]); uint8 and uint16 are code values over their full range, other
            integers over their dtype's range, floats are taken as code values in [0, 1].
            An alpha channel is ignored (the camera sees the colour, not the alpha).
        gamma: the transfer curve of the code values: "srgb" (default), "linear", or an
            exponent g (linear = code ** g; 2.2 for the renders of ``caustic-fit render``).
        name: what the messages call the image.

    Returns:
        (H, W) float32 array, linear luminance in [0, 1] (floats are clipped there).

    Raises:
        InputError: not an array of numbers, wrong shape, empty or smaller than
            ``MIN_SIZE`` px on a side, non-finite values, a bad ``gamma``.
    """
    gamma = _check_gamma(gamma)
    a = np.asarray(image)
    numeric = np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    if a.dtype == bool or not numeric:
        raise InputError(f"{name}: expected an array of numbers, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise InputError(f"{name}: expected a grey, RGB or RGBA image, got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"{name}: the image is empty ({a.shape[1]} x {a.shape[0]} px)")
    if min(a.shape[:2]) < MIN_SIZE:
        raise InputError(f"{name}: the image is {a.shape[1]} x {a.shape[0]} px; at least "
                         f"{MIN_SIZE} x {MIN_SIZE} px are needed")
    if a.ndim == 3:
        a = a[:, :, :3]
    if a.dtype == np.uint8 or a.dtype == np.uint16:
        # one lookup table per code value: the transfer curve is computed 256 or 65536 times,
        # not once per pixel
        top = np.iinfo(a.dtype).max
        lut = _decode_transfer(np.arange(top + 1, dtype=np.float32) / np.float32(top), gamma)
        lin = lut[a]
    elif np.issubdtype(a.dtype, np.integer):
        info = np.iinfo(a.dtype)
        x = (a.astype(np.float64) - info.min) / (info.max - info.min)
        lin = _decode_transfer(x.astype(np.float32), gamma)
    else:
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name}: the image holds NaN or infinite values")
        lin = _decode_transfer(np.clip(a, 0, 1).astype(np.float32), gamma)
    if lin.ndim == 3:
        lin = cv2.transform(np.ascontiguousarray(lin), _REC709[None, :])
        lin = lin.reshape(lin.shape[:2])
    return np.ascontiguousarray(lin, dtype=np.float32)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@contextlib.contextmanager
def _quiet_stderr():
    """Keep what C libraries print on file descriptor 2 (libpng's "libpng error: ...",
    libjpeg's warnings) out of the command's one line: it goes to a scratch file."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no descriptor 2 at all: nothing to keep quiet
        yield
        return
    try:
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def decode(path):
    """Decode an image file to its code values, upright (EXIF orientation applied).

    Returns:
        (H, W) or (H, W, 3) uint8 / uint16 / float32 array in OpenCV channel order.

    Raises:
        InputError: no such file, not a readable image, a truncated PNG, an unknown
            format.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        data = np.fromfile(str(path), np.uint8)
    except OSError as err:
        raise InputError(f"{path}: cannot be read ({err.strerror or err})") from None
    if data.size == 0:
        raise InputError(f"{path}: the file is empty, not an image")
    # ANYDEPTH keeps 16 bits, ANYCOLOR keeps grey as grey; unlike IMREAD_UNCHANGED these
    # flags let OpenCV apply the EXIF orientation (the alpha channel is dropped, unused)
    with _quiet_stderr():
        img = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if img is None and data[:8].tobytes() == _PNG_SIGNATURE and b"IEND" not in data.tobytes():
        raise InputError(f"{path}: a truncated PNG file (no IEND chunk at its end)")
    if img is None:
        raise InputError(f"{path}: not a readable image (expected PNG, JPEG, TIFF or WebP)")
    return img


def read_photo(path: str | os.PathLike, gamma: str | float = "srgb",
               camera=None) -> Float[np.ndarray, "H W"]:
    """Read a photo file as linear luminance float32 (see the module docstring).

    Arguments:
        path: the image file.
        gamma: the transfer curve, see ``to_luminance``.
        camera: a ``caustic_fit.camera.Camera`` or None; when given, the photo is
            undistorted with it (same size, same intrinsics).

    Returns:
        (H, W) float32 linear luminance.

    Raises:
        InputError: see ``decode`` and ``to_luminance``; a camera calibrated for another
            image size.
    """
    lum = to_luminance(decode(path), gamma=gamma, name=str(path))
    if camera is not None:
        lum = camera.undistort(lum, name=str(path))
    return lum


def require_contrast(lum):
    """Refuse a photo without any contrast: no cup and no caustic can be in it.

    Raises:
        RunError: the luminance is the same everywhere.
    """
    if float(lum.max()) - float(lum.min()) <= 0:
        raise RunError("the photo is uniform: no cup, no caustic")
