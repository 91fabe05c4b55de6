"""The floor and the focal length of an oblique view taken without a camera file.

A straight round wall's top (the rim band's inner edge, or a thin rim's ring, seen all
round) and the floor's edge (its near half hidden behind the wall) are images of two
coaxial circles of the wall's radius R, the floor a depth h below the top. For a focal
length f (square pixels, the principal point at the image centre), the top's pose
(``plane.circle_poses``, two solutions) and h predict the floor's image exactly, so the
floor has two unknowns, (f, h), where a free ellipse has five: ``coaxial_floor`` finds
the pair whose predicted floor the photo's edges support best (a grid on the edge
coverage), then fits it by least squares to the subpixel edges along the predicted
floor's normals. The fit's sigma of f, with the top's own uncertainty added, is the
evidence the two circles give; ``focal.combined`` adds the prior.

A near top-down view leaves f poorly fixed (the floor's image hardly changes with it):
the sigma then grows, and the prior takes over.
"""

import dataclasses
import math

import numpy as np
from scipy.optimize import least_squares

from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.focal import EDGE_SIGMA_PX, Focal, intrinsics
from caustic_fit.photo.outline import batch_coverage, edge_points, normal_edges
from caustic_fit.photo.plane import circle_image, circle_poses
from caustic_fit.stats import correlation_factor

__all__ = ["CoaxialFloor", "coaxial_floor"]


@dataclasses.dataclass(frozen=True)
class CoaxialFloor:
    """The floor found below a wall's top: its ``ImageEllipse``, the ``Focal`` (origin
    "two circles") and the depth below the top (length units) with its sigma."""

    floor: ImageEllipse
    focal: Focal
    depth: float
    depth_sigma: float


def _pose(top, log_f, shape, R, k):
    K = intrinsics(math.exp(log_f), shape)
    up, centre = circle_poses(top, K, R)[k]
    return K, up, centre


def _floor_image(top, theta, shape, R, k):
    K, up, centre = _pose(top, theta[0], shape, R, k)
    return circle_image(K, centre - theta[1] * up, up, R)


def _radial(theta, top, uv, shape, R, k):
    """Each pixel's ray met with the floor's plane: its distance from the floor's centre
    less R (length units), 0 on the floor's edge."""
    K, up, centre = _pose(top, theta[0], shape, R, k)
    c = centre - theta[1] * up
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(len(uv))]).T).T
    X = rays * (float(up @ c) / (rays @ up))[:, None]
    return np.linalg.norm(X - c, axis=1) - R


def _fit(lum, top, theta, shape, R, k, half_px=3.0, rounds=3):
    """(theta, its covariance) of the least-squares fit of (log f, h) to the subpixel
    edges along the predicted floor's normals: each round looks for the edges along the
    floor the last one predicted, then drops those over 3 robust sigmas off it in three
    passes; None where fewer than 20 edge points are left."""
    for _ in range(rounds):
        ell = _floor_image(top, theta, shape, R, k)
        uv, found = normal_edges(lum, *ell.points(720), half_px)
        uv = uv[found]
        keep = np.ones(len(uv), bool)
        for _ in range(3):
            if keep.sum() < 20:
                return None
            sol = least_squares(_radial, theta, args=(top, uv[keep], shape, R, k),
                                x_scale=[0.05, 0.05 * R], diff_step=1e-6)
            theta = sol.x
            r = _radial(theta, top, uv, shape, R, k)
            mad = 1.4826 * np.median(np.abs(r[keep])) + 1e-9
            keep = np.abs(r) < max(3 * mad, 1e-3 * R)
    r, J = sol.fun, sol.jac
    cov = np.linalg.pinv(J.T @ J) * float(r @ r) / max(len(r) - 2, 1) * correlation_factor(r)
    return theta, cov


def _nudged(e: ImageEllipse, k: int, h: float) -> ImageEllipse:
    (u, v), (a, b), ang = e.center, e.axes, e.angle_deg
    p = [u, v, a, b]
    if k < 4:
        p[k] += h
        return ImageEllipse.make(p[:2], p[2:], ang)
    return ImageEllipse.make((u, v), (a, b), ang + math.degrees(h / max(a - b, h)))


def coaxial_floor(lum, top: ImageEllipse, wall, prior: Focal, depths=None, tol=1.5,
                  min_coverage=0.3, top_sigma_px=EDGE_SIGMA_PX / 2) -> CoaxialFloor | None:
    """The floor below a round wall's top, and the focal length, from the photo's edges.

    Arguments:
        lum: (H, W) float32 luminance. top: the wall's top circle's ``ImageEllipse`` (the
            rim band's inner edge, refined). wall: a ``Circle`` (its radius R).
        prior: the focal length's prior: the grid spans 2.5 of its sigmas either side.
        depths: the depths below the top to try on the grid (default 0.1 R to 3 R).
        tol: inlier distance of the grid's edge coverage, px.
        min_coverage: the least coverage (``outline.batch_coverage``) to accept.
        top_sigma_px: the top's uncertainty per ellipse parameter, px (seen all round,
            it is refined on twice the edge the floor has).

    Returns:
        ``CoaxialFloor``, or None where no (f, h) on the grid has ``min_coverage`` or the
        fit keeps fewer than 20 edge points (no error).
    """
    R = float(wall.mean_radius())
    shape = lum.shape
    depths = np.linspace(0.1 * R, 3 * R, 88) if depths is None else np.asarray(depths, float)
    span = 2.5 * prior.sigma_px / prior.f_px
    log_fs = math.log(prior.f_px) + np.linspace(-span, span, 11)
    pts, grad, _ = edge_points(lum)
    best = (min_coverage, None)
    for log_f in log_fs:
        for k in (0, 1):
            K, up, centre = _pose(top, log_f, shape, R, k)
            ells = [circle_image(K, centre - h * up, up, R, n=90) for h in depths]
            params = [np.array(v, float) for v in zip(*[
                (e.center[0], e.center[1], e.axes[0], e.axes[1], math.radians(e.angle_deg))
                for e in ells])]
            score = batch_coverage(params, pts, grad, tol, 1.0)
            i = int(np.argmax(score))
            if score[i] > best[0]:
                best = (float(score[i]), (np.array([log_f, depths[i]]), k))
    if best[1] is None:
        return None
    theta, k = best[1]
    fitted = _fit(lum, top, theta, shape, R, k)
    if fitted is None:
        return None
    theta, cov = fitted
    # The top is held fixed in the fit: its own uncertainty, each of its five parameters
    # moved by its sigma, is added in quadrature.
    var = cov.copy()
    for j in range(5):
        moved = _fit(lum, _nudged(top, j, top_sigma_px), theta, shape, R, k)
        if moved is not None:
            step = moved[0] - theta
            var += np.outer(step, step)
    f = math.exp(theta[0])
    return CoaxialFloor(_floor_image(top, theta, shape, R, k),
                        Focal(f, f * math.sqrt(var[0, 0]), "two circles"),
                        float(theta[1]), math.sqrt(var[1, 1]))
