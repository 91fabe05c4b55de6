"""The focal length of a photo taken without a calibrated camera.

The top of a straight wall (the rim band's inner edge, or a thin rim's ring) and the
caustic plane's outline below it are images of two coaxial circles of one radius. For a
trial focal length f (square pixels, the principal point at the image centre: what an
uncropped photo has), ``plane.circle_poses`` gives each circle's two candidate plane
normals and centres; only the right f makes a normal of one agree with a normal of the
other and puts the second centre on the first's axis (Colombo, Comanducci and Del Bimbo,
"Camera calibration with two arbitrary coaxial circles", ECCV 2006, who solve the same
constraint in closed form from the conics' pencil). ``coaxial_focal`` finds that f by a
one-dimensional search and its sigma by propagating the outlines' own uncertainty.

A near top-down view leaves f poorly fixed (the constraint vanishes with the tilt), so
the estimate is combined with a prior (``focal_prior``): the 35 mm equivalent focal
length in the file's EXIF where it has one, else a typical phone's field of view.
``Focal.origin`` says which evidence the value rests on.
"""

import dataclasses
import math
import os

import numpy as np
from scipy.optimize import minimize_scalar

from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.plane import circle_poses

__all__ = ["EDGE_SIGMA_PX", "PHONE_35MM", "Focal", "Perspective", "coaxial_focal", "combined",
           "exif_35mm", "focal_prior", "intrinsics"]

# px: the uncertainty of an outline ellipse's centre and semi-axes. The refined outlines'
# own scatter is a few hundredths of a px; their systematic offsets (a floor edge half
# hidden, antialiasing toward the darker side) are what is left, a few tenths.
EDGE_SIGMA_PX = 0.2
# mm, 35 mm equivalent: phones' main cameras are 23-28 mm; a crop or a second lens moves
# it, hence the width of the prior (one sigma).
PHONE_35MM = (26.0, 6.0)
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
    the ``Focal`` (sigma 0 for a camera file's) and the rim's ``ImageEllipse`` or None."""

    K: np.ndarray
    focal: Focal
    rim: ImageEllipse | None

    def tilt_deg(self, H) -> float:
        """The angle between the camera's axis and the plane's normal, deg, of the plane
        homography H = K [r1 r2 t] (up to scale)."""
        r = np.linalg.solve(self.K, np.asarray(H, float))
        n = np.cross(r[:, 0], r[:, 1])
        return math.degrees(math.acos(min(1.0, abs(n[2]) / np.linalg.norm(n))))

    def with_focal(self, f_px) -> np.ndarray:
        """K with its focal length set to ``f_px`` (the principal point kept)."""
        K = np.array(self.K, float)
        K[0, 0] = K[1, 1] = f_px
        return K


def intrinsics(f_px, shape):
    """(3, 3) K of square pixels with the principal point at the centre of an (H, W) image
    (pixel centres at integers)."""
    H, W = shape[:2]
    return np.array([[f_px, 0.0, (W - 1) / 2], [0.0, f_px, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _mismatch(log_f, floor, top, shape):
    """The two circles' disagreement at focal length exp(log_f): the squared angle between
    their normals plus the squared angle between the normal and the line of their
    centres, the smallest over the 2 x 2 pose pairs (rad^2)."""
    K = intrinsics(math.exp(log_f), shape)
    best = math.inf
    for n_a, c_a in circle_poses(floor, K, 1.0):
        for n_b, c_b in circle_poses(top, K, 1.0):
            d = c_b - c_a
            d = d / max(np.linalg.norm(d), 1e-300)
            turn = math.acos(min(1.0, abs(float(n_a @ n_b))))
            off_axis = math.acos(min(1.0, abs(float(d @ n_a))))
            best = min(best, turn * turn + off_axis * off_axis)
    return best


def _solve(floor, top, shape, around=None):
    """The focal length (px) that makes the two outlines coaxial: a coarse grid over
    0.2-10 image diagonals (or a factor 1.5 about ``around``), then Brent's method."""
    diag = math.hypot(*shape[:2])
    if around is None:
        grid = np.linspace(math.log(0.2 * diag), math.log(10 * diag), 60)
    else:
        grid = np.linspace(math.log(around / 1.5), math.log(around * 1.5), 13)
    cost = [_mismatch(g, floor, top, shape) for g in grid]
    i = int(np.clip(np.argmin(cost), 1, len(grid) - 2))
    out = minimize_scalar(_mismatch, bracket=(grid[i - 1], grid[i], grid[i + 1]),
                          args=(floor, top, shape), method="brent",
                          options={"xtol": 1e-7})
    return math.exp(float(out.x)), float(out.fun)


def _nudged(e: ImageEllipse, k: int, h: float) -> ImageEllipse:
    """``e`` with its k-th parameter (u, v, a, b, angle) moved by h px (the angle by the
    turn that moves the major axis' end by h px)."""
    (u, v), (a, b), ang = e.center, e.axes, e.angle_deg
    p = [u, v, a, b]
    if k < 4:
        p[k] += h
        return ImageEllipse.make(p[:2], p[2:], ang)
    return ImageEllipse.make((u, v), (a, b), ang + math.degrees(h / max(a - b, h)))


def coaxial_focal(floor: ImageEllipse, top: ImageEllipse, shape,
                  edge_sigma_px: float = EDGE_SIGMA_PX) -> Focal | None:
    """The focal length that makes ``floor`` and ``top`` images of coaxial circles of one
    radius (module docstring).

    Arguments:
        floor: the caustic plane's outline (``ImageEllipse``, px, undistorted image).
        top: the wall's top, the same wall curve higher up.
        shape: the image's (H, W); the principal point is taken at its centre.
        edge_sigma_px: the uncertainty of each ellipse's centre and semi-axes, px.

    Returns:
        ``Focal`` (origin "two circles") with the sigma that the ellipses' uncertainty
        gives (each of their ten parameters moved by its sigma, the changes added in
        quadrature); None where the two outlines are one circle's (centres and axes
        within 1 px: no perspective to read) or no focal length makes them coaxial
        (the least disagreement over 2 deg).
    """
    gap = max(math.dist(floor.center, top.center),
              abs(floor.axes[0] - top.axes[0]), abs(floor.axes[1] - top.axes[1]))
    if gap < 1.0:
        return None
    f, worst = _solve(floor, top, shape)
    if worst > math.radians(2.0) ** 2:
        return None
    var = 0.0
    for which in (0, 1):
        for k in range(5):
            pair = [floor, top]
            pair[which] = _nudged(pair[which], k, edge_sigma_px)
            var += (_solve(*pair, shape, around=f)[0] - f) ** 2
    return Focal(f, math.sqrt(var), "two circles")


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
