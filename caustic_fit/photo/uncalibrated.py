"""The floor and the focal length of an oblique view, with or without a camera file.

A straight round wall's top (the rim band's inner edge, or a thin rim's ring, seen all
round) and the floor's edge (its near part hidden behind the wall) are images of two
coaxial circles of the wall's radius R, the floor a depth h below the top. For a focal
length f (square pixels, the principal point at the image centre unless a camera file
says otherwise), the top's pose (``plane.circle_poses``, two solutions) and h predict
the floor's image exactly, so the floor adds two unknowns, (f, h), where a free ellipse
has five. ``coaxial_floor`` finds the pair whose predicted floor the photo's edges
support best (a grid on the edge coverage), then fits the top's ellipse and (f, h)
together by least squares to the subpixel edges along both: the top all round, the
floor where it shows through the top. The fit's sigma of f is the evidence the two
circles give; ``focal.combined`` adds the prior. A camera file holds f, and only the
depth is fitted.

A near top-down view leaves f poorly fixed (the floor's image hardly changes with it):
the sigma then grows, and the prior takes over.
"""

import dataclasses
import math

import numpy as np
from scipy.optimize import least_squares

from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.focal import Focal, intrinsics
from caustic_fit.photo.outline import batch_coverage, edge_points, ellipse_params, normal_edges
from caustic_fit.photo.plane import circle_image, circle_poses
from caustic_fit.stats import correlation_factor

__all__ = ["EDGE_BIAS_PX", "CoaxialFloor", "coaxial_floor"]

# px: how far one outline's edges may sit, as a whole, off the circle's image along its
# normals: the blur moves a step's steepest point toward the darker side unless the
# light is linear, and the floor's edge is antialiased against the wall's foot.
EDGE_BIAS_PX = 0.1


@dataclasses.dataclass(frozen=True)
class CoaxialFloor:
    """The floor found below a wall's top: its ``ImageEllipse``, the top's refitted with
    it, the ``Focal`` (origin "two circles", or "camera file" with sigma 0) and the depth
    below the top (length units). For a floor given in the top's place (negative
    depths), ``floor`` is the top found above it and ``top`` the floor refitted."""

    floor: ImageEllipse
    top: ImageEllipse
    focal: Focal
    depth: float


def _pose(top, log_f, K0, R, k):
    """(K, up, centre): ``K0`` with the focal length exp(log_f), and the top's k-th pose."""
    K = np.array(K0, float)
    K[0, 0] = K[1, 1] = math.exp(log_f)
    up, centre = circle_poses(top, K, R)[k]
    return K, up, centre


def _floor_image(top, theta, K0, R, k):
    K, up, centre = _pose(top, theta[0], K0, R, k)
    return circle_image(K, centre - theta[1] * up, up, R)


def _radial(theta, top, uv, K0, R, k):
    """Each pixel's ray met with the floor's plane: its distance from the floor's centre
    less R (length units), 0 on the floor's edge."""
    K, up, centre = _pose(top, theta[0], K0, R, k)
    c = centre - theta[1] * up
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(len(uv))]).T).T
    X = rays * (float(up @ c) / (rays @ up))[:, None]
    return np.linalg.norm(X - c, axis=1) - R


def _ellipse(q):
    """The ``ImageEllipse`` of (u, v, a, b, angle in rad)."""
    return ImageEllipse.make(q[:2], q[2:4], math.degrees(q[4]))


def _gap(e, uv):
    """Distances (px, signed, to first order) of pixels uv from the ellipse e."""
    x, y = e.local(uv)
    return (np.hypot(x / e.axes[0], y / e.axes[1]) - 1) * e.axes[1]


def _edges(lum, e, inside=None, half_px=3.0):
    """Subpixel edges along e's normals; with ``inside``, only where the normal starts
    two search lengths inside that ellipse (the floor's edge shows through the top only:
    behind the near wall the normals would find the top's own edge)."""
    p, nrm = e.points(720)
    if inside is not None:
        shows = inside.gauge(p) < 1 - 2 * half_px / inside.axes[1]
        p, nrm = p[shows], nrm[shows]
    uv, found = normal_edges(lum, p, nrm, half_px)
    return uv[found]


def _fit(lum, ref, theta, K0, R, k, hold_focal=False, rounds=3):
    """(theta, ref, the covariance (2, 2) of theta) of the joint least-squares fit of the
    reference circle's ellipse ``ref`` and theta = (log f, h) (h alone with
    ``hold_focal``) to the edges along ``ref`` and along the other circle it predicts
    (h > 0: ``ref`` is the top; h < 0: a floor given as ``ref``, the top above it).
    Each round looks for the edges along the ellipses of the last, then drops those
    over 3 robust sigmas off them in three passes; None where fewer than 20 edge points
    of either are left."""
    free = np.array([not hold_focal, True] + [True] * 5)
    x = np.concatenate([theta, ref.center, ref.axes, [math.radians(ref.angle_deg)]])
    scale = ref.axes[1] / R  # px per length unit, to weigh the two kinds of rows alike

    def rows(z, a_uv, b_uv):
        full = x.copy()
        full[free] = z
        e = _ellipse(full[2:])
        try:
            far = scale * _radial(full[:2], e, b_uv, K0, R, k)
        except ValueError:  # a trial step past any cone's pose: far off, the step refused
            far = np.full(len(b_uv), 1e3)
        return np.concatenate([_gap(e, a_uv), far])

    for _ in range(rounds):
        e = _ellipse(x[2:])
        other = _floor_image(e, x[:2], K0, R, k)
        upper = e if x[1] > 0 else other
        a_uv = _edges(lum, e, None if e is upper else upper)
        b_uv = _edges(lum, other, None if other is upper else upper)
        keep = np.ones(len(a_uv) + len(b_uv), bool)
        for _ in range(3):
            ka, kb = keep[:len(a_uv)], keep[len(a_uv):]
            if ka.sum() < 20 or kb.sum() < 20:
                return None
            sol = least_squares(rows, x[free], args=(a_uv[ka], b_uv[kb]), diff_step=1e-7,
                                x_scale=np.array([0.05, 0.05 * R, 1, 1, 1, 1, 0.01])[free])
            x[free] = sol.x
            r = rows(sol.x, a_uv, b_uv)
            mad = 1.4826 * np.median(np.abs(r[keep])) + 1e-9
            keep = np.abs(r) < max(3 * mad, 0.3)
    r, J = sol.fun, sol.jac
    n_top = int(ka.sum())
    # edge points a pixel apart move together over the blur: each curve's own factor
    tau = max(correlation_factor(r[:n_top]), correlation_factor(r[n_top:]))
    # inverted at unit diagonal: the columns' units (px per rad, per mm) span decades
    d = 1 / np.sqrt(np.maximum(np.sum(J * J, axis=0), 1e-300))
    inv = d[:, None] * np.linalg.pinv((J * d).T @ (J * d)) * d[None]
    cov = np.zeros((7, 7))
    cov[np.ix_(free, free)] = inv * float(r @ r) / max(len(r) - len(sol.x), 1) * tau
    # Each curve's edges may sit EDGE_BIAS_PX off along its normals as a whole (no
    # number of points averages that away): the step it makes is added for each.
    for rows_of in (slice(0, n_top), slice(n_top, None)):
        step = np.zeros(7)
        step[free] = inv @ J[rows_of].sum(axis=0) * EDGE_BIAS_PX
        cov += np.outer(step, step)
    return x[:2], _ellipse(x[2:]), cov[:2, :2]


def coaxial_floor(lum, top: ImageEllipse, wall, focal: Focal | np.ndarray, depths=None,
                  tol=1.5, min_coverage=0.3) -> CoaxialFloor | None:
    """The floor below a round wall's top, and the focal length, from the photo's edges.

    Arguments:
        lum: (H, W) float32 luminance. top: the wall's top circle's ``ImageEllipse`` (the
            rim band's inner edge, refined). wall: a ``Circle`` (its radius R).
        focal: the focal length's prior (``Focal``: the grid spans 2.5 of its sigmas
            either side, the principal point at the image centre), or a camera's
            intrinsics K (3, 3), which hold it: then only the depth is fitted.
        depths: the depths below the top to try on the grid (default 0.1 R to 3 R;
            negative ones look above a floor given in the top's place).
        tol: inlier distance of the grid's edge coverage, px.
        min_coverage: the least coverage (``outline.batch_coverage``) to accept.

    Returns:
        ``CoaxialFloor``, or None where no (f, h) on the grid has ``min_coverage`` or the
        fit keeps fewer than 20 edge points of either circle (no error).
    """
    R = float(wall.mean_radius())
    held = not isinstance(focal, Focal)
    K0 = np.asarray(focal, float) if held else intrinsics(focal.f_px, lum.shape)
    depths = np.linspace(0.1 * R, 3 * R, 88) if depths is None else np.asarray(depths, float)
    span = 0.0 if held else 2.5 * focal.sigma_px / focal.f_px
    log_fs = math.log(K0[0, 0]) + np.linspace(-span, span, 1 if held else 11)
    pts, grad, _ = edge_points(lum)
    best = (min_coverage, None)
    for log_f in log_fs:
        for k in (0, 1):
            try:
                K, up, centre = _pose(top, log_f, K0, R, k)
            except ValueError:  # no pose at this focal length (circle_poses)
                continue
            ells = [circle_image(K, centre - h * up, up, R, n=90) for h in depths]
            score = batch_coverage(ellipse_params(ells), pts, grad, tol, 1.0)
            i = int(np.argmax(score))
            if score[i] > best[0]:
                best = (float(score[i]), (np.array([log_f, depths[i]]), k))
    if best[1] is None:
        return None
    theta, k = best[1]
    fitted = _fit(lum, top, theta, K0, R, k, held)
    if fitted is None:
        return None
    theta, ref, cov = fitted
    f = math.exp(theta[0])
    found = Focal(f, f * math.sqrt(cov[0, 0]), "camera file" if held else "two circles")
    return CoaxialFloor(_floor_image(ref, theta, K0, R, k), ref, found, float(theta[1]))
