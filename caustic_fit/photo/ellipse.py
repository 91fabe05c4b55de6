"""An ellipse in an image (OpenCV's angle convention), the shape of every outline.

``angle_deg`` is the direction of the major axis ``a``, measured from +u toward +v.
"""

import dataclasses
import math

import cv2
import numpy as np

from caustic_fit.errors import InputError, OutlineOffPhoto

__all__ = ["ImageEllipse", "check_inside", "parse_outline"]


@dataclasses.dataclass(frozen=True)
class ImageEllipse:
    """An ellipse in pixels: centre (u, v), semi-axes a >= b, major-axis angle (deg, OpenCV)."""

    center: tuple
    axes: tuple
    angle_deg: float

    @classmethod
    def make(cls, center, axes, angle_deg):
        a, b = float(axes[0]), float(axes[1])
        ang = float(angle_deg)
        if b > a:
            a, b, ang = b, a, ang + 90.0
        return cls((float(center[0]), float(center[1])), (a, b), (ang + 90.0) % 180.0 - 90.0)

    @classmethod
    def from_cv(cls, box):
        (cu, cv), (w, h), ang = box
        return cls.make((cu, cv), (w / 2, h / 2), ang)

    def scaled(self, k, shift=0.0):
        """This ellipse scaled by ``k`` about its centre and moved ``shift`` px along its
        minor axis (toward +v at angle 0): the image of the same wall curve farther away."""
        t = math.radians(self.angle_deg)
        return ImageEllipse.make((self.center[0] - shift * math.sin(t),
                                  self.center[1] + shift * math.cos(t)),
                                 (self.axes[0] * k, self.axes[1] * k), self.angle_deg)

    def to_dict(self):
        return {"center_px": list(self.center), "axes_px": list(self.axes),
                "angle_deg": self.angle_deg}

    def local(self, uv):
        """(..., 2) pixels -> coordinates along the major and minor axes, unscaled."""
        t = math.radians(self.angle_deg)
        du = np.asarray(uv)[..., 0] - self.center[0]
        dv = np.asarray(uv)[..., 1] - self.center[1]
        return du * math.cos(t) + dv * math.sin(t), -du * math.sin(t) + dv * math.cos(t)

    def gauge(self, uv):
        """sqrt((x/a)^2 + (y/b)^2): < 1 inside, 1 on the ellipse."""
        x, y = self.local(uv)
        return np.hypot(x / self.axes[0], y / self.axes[1])

    def points(self, n=720):
        """(n, 2) pixels on the ellipse and (n, 2) unit outward normals."""
        s = np.linspace(0, 2 * np.pi, n, endpoint=False)
        a, b = self.axes
        t = math.radians(self.angle_deg)
        c, sn = math.cos(t), math.sin(t)
        x, y = a * np.cos(s), b * np.sin(s)
        nx, ny = np.cos(s) / a, np.sin(s) / b
        nn = np.hypot(nx, ny)
        p = np.stack([self.center[0] + x * c - y * sn, self.center[1] + x * sn + y * c], 1)
        n_ = np.stack([(nx * c - ny * sn) / nn, (nx * sn + ny * c) / nn], 1)
        return p, n_

    def mask(self, shape, shrink_px=0.0):
        """(H, W) bool: inside the ellipse shrunk by ``shrink_px`` (the wall band)."""
        a, b = self.axes[0] - shrink_px, self.axes[1] - shrink_px
        out = np.zeros(shape, np.uint8)
        if a > 0 and b > 0:
            cv2.ellipse(out, ((self.center[0], self.center[1]), (2 * a, 2 * b), self.angle_deg),
                        1, -1)
        return out.view(bool)  # 0/1 bytes: no copy of a 12 MP mask


def parse_outline(text):
    """``"cx,cy,a,b,angle_deg"`` (pixels, degrees) -> ``ImageEllipse``; ``InputError`` if bad."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 5 or not all(math.isfinite(v) for v in vals):
        raise InputError(f"outline {text!r}: expected cx,cy,a,b,angle_deg (five numbers)")
    if vals[2] <= 0 or vals[3] <= 0:
        raise InputError(f"outline {text!r}: the semi-axes a and b must be > 0")
    return ImageEllipse.make(vals[:2], vals[2:4], vals[4])


def check_inside(outline, shape, name=None):
    """Refuse an outline given by hand whose centre lies off the image.

    Arguments:
        outline: an ``ImageEllipse``. shape: the image's (H, W[, ...]).
        name: the photo, put before the message where given.

    Raises:
        OutlineOffPhoto: the centre is not inside the image (an ``InputError``).
    """
    h, w = shape[:2]
    u, v = outline.center
    if not (0 <= u < w and 0 <= v < h):
        where = f"{name}: " if name else ""
        raise OutlineOffPhoto(f"{where}the outline's centre ({u:g}, {v:g}) px lies outside the "
                         f"{w} x {h} px photo")
