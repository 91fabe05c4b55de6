"""scikit-image as the independent reference: the outline against marching squares.

scikit-image's ``find_contours`` (marching squares, subpixel) and ``EllipseModel`` (a
direct least-squares conic fit) share no code with ``photo.outline`` (OpenCV's Canny, a
RANSAC of 5-point conics, then normal-profile refinement), so agreement between the two
on an image with a known ellipse is a check of the outline finder from outside.
"""

import math

import cv2
import numpy as np
import pytest
from skimage.measure import EllipseModel, find_contours

from caustic_fit.photo import outline


def _disc(shape, center, axes, angle_deg, supersample=8):
    """An ellipse's exact pixel coverage (supersampled), floor 0.8 inside, table 0.1."""
    h, w = shape
    s = supersample
    v, u = np.mgrid[0:h * s, 0:w * s].astype(np.float64)
    u, v = (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5
    t = math.radians(angle_deg)
    x = (u - center[0]) * math.cos(t) + (v - center[1]) * math.sin(t)
    y = -(u - center[0]) * math.sin(t) + (v - center[1]) * math.cos(t)
    inside = ((x / axes[0]) ** 2 + (y / axes[1]) ** 2 < 1).astype(np.float32)
    cover = inside.reshape(h, s, w, s).mean((1, 3))
    return 0.1 + 0.7 * cover


@pytest.mark.parametrize("center, axes, angle_deg", [
    ((301.3, 248.7), (210.0, 180.0), 25.0),
    ((290.6, 310.2), (160.0, 152.0), -60.0),
])
def test_outline_agrees_with_marching_squares(center, axes, angle_deg):
    """Blurred by a 1.2 px PSF with 1% noise: scikit-image's ellipse through the half-level
    contour and ``find_outline``'s agree within 0.05 px in the centre, 0.05% in the axes
    and 0.05 deg in the angle, and both lie that close to the drawn ellipse (the
    half-level contour of a symmetric blur of a straight edge is the edge; the curvature
    moves it by about sigma^2 / (2 R) = 0.004 px here, and 1% noise over ~1000 contour
    points moves an ellipse fit by a few thousandths of a px)."""
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(_disc((560, 600), center, axes, angle_deg), (0, 0), 1.2)
    img = (img + rng.normal(0, 0.01, img.shape)).astype(np.float32)
    contour = max(find_contours(img, 0.45), key=len)  # (row, col) = (v, u)
    ref = EllipseModel.from_estimate(contour[:, ::-1])
    ref_axes = sorted(ref.axis_lengths, reverse=True)
    found = outline.find_outline(img)
    truth = np.array(center)
    for c, ax in ((np.array(ref.center), ref_axes), (np.array(found.center), found.axes)):
        assert np.hypot(*(c - truth)) < 0.05
        assert np.all(np.abs(np.array(ax) / np.array(axes) - 1) < 5e-4)
    assert np.hypot(*(np.array(found.center) - ref.center)) < 0.05
    assert np.all(np.abs(np.array(found.axes) / np.array(ref_axes) - 1) < 5e-4)
    turn = (found.angle_deg - np.degrees(ref.theta) + 90) % 180 - 90
    assert abs(turn) < 0.05
