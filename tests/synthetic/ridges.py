"""Where the brightest ridge of a rendered caustic lies relative to the model's curve.

Test helper: for each caustic point of the truth, sample the image along the curve's
normal and find the brightest point within a window. Offsets are signed toward the lit
side, which for a fold caustic (the envelope of the rays, which are its tangents) is its
convex side, away from its centre of curvature.
"""

import cv2
import numpy as np


def ridge_offsets(image, points, window=2.5, step=0.05):
    """Signed offsets (px) of the brightest point along the normal of a sampled curve.

    Arguments:
        image: (H, W) float array.
        points: (m, 2) consecutive curve points in pixels (u, v), spaced well under 1 px.
        window: half-width of the search along the normal, px.

    Returns:
        (offset (m,), at_edge (m,) bool, arc (m,) px of curve length per point,
        radius (m,) px radius of curvature); offsets are positive toward the convex side.
        The two end points get NaN.
    """
    p = np.asarray(points, float)
    m = len(p)
    off = np.full(m, np.nan)
    edge = np.zeros(m, bool)
    radius = np.full(m, np.inf)
    arc = np.zeros(m)
    if m < 3:
        return off, edge, arc, radius
    d1 = (p[2:] - p[:-2]) / 2
    d2 = p[2:] - 2 * p[1:-1] + p[:-2]
    speed = np.linalg.norm(d1, axis=1)
    tangent = d1 / np.maximum(speed, 1e-12)[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    curv = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(speed, 1e-12) ** 3
    # the centre of curvature lies along +normal where curv > 0: the lit side is -normal
    lit = -np.sign(curv)[:, None] * normal
    t = np.arange(-window, window + step / 2, step)
    q = p[1:-1, None, :] + t[None, :, None] * lit[:, None, :]
    prof = cv2.remap(image.astype(np.float32), q[..., 0].astype(np.float32),
                     q[..., 1].astype(np.float32), cv2.INTER_CUBIC)
    k = np.argmax(prof, axis=1)
    off[1:-1] = t[k]
    edge[1:-1] = (k == 0) | (k == len(t) - 1)
    radius[1:-1] = 1 / np.maximum(np.abs(curv), 1e-12)
    arc[1:-1] = speed
    return off, edge, arc, radius
