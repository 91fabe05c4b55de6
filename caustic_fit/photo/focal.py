"""The focal length of a photo taken without a calibrated camera: its prior and how the
evidence is combined.

The photo itself fixes the focal length where it shows two coaxial circles, the wall's
top and the floor (``photo.uncalibrated``); a near top-down view leaves it loose (the
constraint vanishes with the tilt), so that estimate is combined with a prior
(``focal_prior``): the 35 mm equivalent focal length in the file's EXIF where it has
one, else a typical phone's field of view. ``Focal.origin`` says which evidence the
value rests on; ``Perspective`` keeps what an oblique view's map was made from.
"""

import dataclasses
import math
import os

import numpy as np

from caustic_fit.photo.ellipse import ImageEllipse

__all__ = ["PHONE_35MM", "PRINCIPAL_SIGMA", "Focal", "Perspective", "combined", "exif_35mm",
           "focal_prior", "intrinsics"]

# mm, 35 mm equivalent: phones' main cameras are 23-28 mm; a crop or a second lens moves
# it, hence the width of the prior (one sigma).
PHONE_35MM = (26.0, 6.0)
# share of the image width: how far an uncropped photo's principal point lies from the
# image centre (lens and sensor assembly; calibrated phone cameras are within about 1%).
# A crop moves it farther, which no sigma here covers (benchmarks/bench_oblique.py).
PRINCIPAL_SIGMA = 0.01
_DIAGONAL_35MM = math.hypot(36.0, 24.0)


@dataclasses.dataclass(frozen=True)
class Focal:
    """A focal length in px with its sigma, and what it rests on: "camera file", "EXIF",
    "phone prior", "two circles" or "two circles and <prior>"."""

    f_px: float
    sigma_px: float
    origin: str

    def to_dict(self):
        return {"focal_px": self.f_px, "sigma_px": self.sigma_px, "origin": self.origin}


@dataclasses.dataclass(frozen=True)
class Perspective:
    """What an oblique view's plane homography was made from: the intrinsics K (3, 3),
    the ``Focal`` (sigma 0 for a camera file's), the wall's top (the rim band's inner
    edge; the rim where that was not found), an ``ImageEllipse`` or None, and the
    principal point's sigma per axis, px (0 for a camera file's)."""

    K: np.ndarray
    focal: Focal
    top: ImageEllipse | None
    principal_sigma_px: float = 0.0

    def tilt_deg(self, H) -> float:
        """The angle between the camera's axis and the plane's normal, deg, of the plane
        homography H = K [r1 r2 t] (up to scale)."""
        r = np.linalg.solve(self.K, np.asarray(H, float))
        n = np.cross(r[:, 0], r[:, 1])
        return math.degrees(math.acos(min(1.0, abs(n[2]) / np.linalg.norm(n))))

    def moved(self, df=0.0, du=0.0, dv=0.0) -> np.ndarray:
        """K with its focal length longer by ``df`` and its principal point moved by
        (du, dv), px."""
        K = np.array(self.K, float)
        K[0, 0] += df
        K[1, 1] += df
        K[:2, 2] += (du, dv)
        return K


def intrinsics(f_px, shape):
    """(3, 3) K of square pixels with the principal point at the centre of an (H, W) image
    (pixel centres at integers)."""
    H, W = shape[:2]
    return np.array([[f_px, 0.0, (W - 1) / 2], [0.0, f_px, (H - 1) / 2], [0.0, 0.0, 1.0]])


def exif_35mm(path: str | os.PathLike) -> float | None:
    """The 35 mm equivalent focal length (mm) in an image file's EXIF, or None (no EXIF,
    no such tag, or a file Pillow cannot read: the prior then falls back)."""
    from PIL import Image, UnidentifiedImageError  # only this reads EXIF: import on use

    try:
        with Image.open(path) as im:
            value = im.getexif().get_ifd(0x8769).get(0xA405)  # FocalLengthIn35mmFilm
    except (OSError, UnidentifiedImageError, ValueError):
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if value > 0 else None


def focal_prior(shape, f35_mm: float | None = None) -> Focal:
    """The focal length a photo of this size most likely has (px), with a sigma.

    Arguments:
        shape: the image's (H, W).
        f35_mm: the 35 mm equivalent focal length from EXIF, or None for a phone's
            typical ``PHONE_35MM``. The equivalent is defined on the frame's diagonal,
            so f_px = f35 * diagonal_px / 43.27 mm; an EXIF value is taken to 3%
            (rounding to whole mm, and a crop the file does not record).
    """
    diag = math.hypot(*shape[:2])
    if f35_mm is not None:
        f = f35_mm * diag / _DIAGONAL_35MM
        return Focal(f, 0.03 * f, "EXIF")
    m, s = PHONE_35MM
    return Focal(m * diag / _DIAGONAL_35MM, s * diag / _DIAGONAL_35MM, "phone prior")


def combined(estimate: Focal | None, prior: Focal) -> Focal:
    """The inverse-variance mean of the two circles' focal length and the prior's; the
    prior alone where there is no estimate."""
    if estimate is None:
        return prior
    w1, w2 = estimate.sigma_px ** -2, prior.sigma_px ** -2
    f = (w1 * estimate.f_px + w2 * prior.f_px) / (w1 + w2)
    origin = estimate.origin if w2 < 0.1 * w1 else f"{estimate.origin} and {prior.origin}"
    return Focal(f, (w1 + w2) ** -0.5, origin)
