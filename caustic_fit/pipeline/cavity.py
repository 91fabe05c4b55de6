"""fit-cavity's pipeline: each photo's source with the outline's wall, then the wall's
shape fitted jointly over the photos (``fit.cavity``), and the JSON document."""

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from caustic_fit.fit.cavity import SEARCH_SCALE, CavityFitOptions, fit_cavity, needs_search
from caustic_fit.optics.wall import Ellipse, Fourier, Pose
from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.outline import find_outline
from caustic_fit.photo.plane import footprint_ellipse
from caustic_fit.photo.register import trace_outline
from caustic_fit.pipeline.estimate import estimate_photo, finite_or_null
from caustic_fit.pipeline.measure import ellipse_mean_radius, px_per_unit, similarity_map
from caustic_fit.specs import wall_to_dict

__all__ = ["TRACE_ORDER", "cavity_doc", "estimate_cavity_photo", "fit_photos", "outline_start",
           "outline_wall", "support_px", "traced_wall"]

# The traced outline's radius series has this many times the wall's Fourier order: its
# lobes in the radius to second order in their size.
TRACE_ORDER = 2


def outline_wall(ellipse, pmap, family, order=None):
    """The wall the outline alone gives, in the cavity frame of the similarity ``pmap``:
    the outline's ellipse, or for a Fourier family its order-2 terms (the first-order
    expansion of an ellipse's support function: c2 + i s2 = (a - b)/2 e^(2 i psi))."""
    s = px_per_unit(pmap)
    a, b = (v / s for v in ellipse.axes)
    psi = -math.radians(ellipse.angle_deg)  # v down in the picture, y up in the cavity
    centre = pmap.to_plane(np.asarray(ellipse.center)[None])[0]
    if family == "ellipse":
        return Ellipse(a, b, pose=Pose(centre, psi))
    c, sn = np.zeros(order - 1), np.zeros(order - 1)
    c[0], sn[0] = (a - b) / 2 * math.cos(2 * psi), (a - b) / 2 * math.sin(2 * psi)
    r0 = float(Ellipse(a, b).mean_radius())
    return Fourier(r0, c, sn, pose=Pose(centre, 0.0))


def traced_wall(curve, radius, order, samples=360):
    """The Fourier wall of ``order`` and mean radius ``radius`` whose shape is a traced
    outline's (``photo.register.trace_outline``), and the ``ImageEllipse`` that anchors
    its similarity map: the curve's centre (its support's order-1 terms) and its mean
    radius (order 0), the order-2 terms as its axes and angle. With both,
    ``measure.similarity_map(ellipse, wall)`` maps the wall onto the curve.

    Arguments:
        curve: (n, 2) px, the closed curve in order. radius: the wall's mean radius
            (the spec's; the caustic is scale-free). order: the wall's Fourier order.

    Returns:
        (ImageEllipse, Fourier), or None where the curve's wall is not convex.
    """
    q = np.asarray(curve, float) * np.array([1.0, -1.0])  # y up
    q0 = q.mean(axis=0)
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    n = np.stack([np.cos(theta), np.sin(theta)], 1)
    h = np.max((q - q0) @ n.T, axis=0)  # the support function about q0, px
    k = np.arange(order + 1)
    cos, sin = np.cos(np.outer(k, theta)), np.sin(np.outer(k, theta))
    ck, sk = 2 * cos @ h / samples, 2 * sin @ h / samples
    mean_px = ck[0] / 2
    centre = q0 + np.array([ck[1], sk[1]])
    d, psi = math.hypot(ck[2], sk[2]), math.atan2(sk[2], ck[2]) / 2
    m = mean_px  # the axes m +- d about a mean m whose perimeter (as similarity_map
    for _ in range(8):  # takes it) is the curve's: a fixed point
        m *= mean_px / ellipse_mean_radius(m + d, m - d)
    ellipse = ImageEllipse.make((centre[0], -centre[1]), (m + d, m - d), -math.degrees(psi))
    scale = mean_px / radius
    try:  # the series cut at ``order`` may ring below rho = 0 (a rounded square's corners)
        wall = Fourier(radius, ck[2:] / scale, sk[2:] / scale, pose=Pose(np.zeros(2), 0.0))
    except ValueError:
        return None
    return ellipse, wall


def support_px(wall, pmap, samples=360):
    """The support function in pixels about the wall's centre: (theta (deg), h (px))."""
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    h = np.asarray(wall.support(jnp.asarray(theta))) - np.asarray(
        jnp.sum(jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1) * wall.pose.center, -1))
    return np.degrees(theta), h * px_per_unit(pmap)


def outline_start(lum, wall, family, order, outline=None):
    """The outline and the start wall of one photo of a wall to be fitted, in the
    similarity map of both (``measure.similarity_map``; the scale from ``wall``'s mean
    radius): for a Fourier family the outline traced with its lobes
    (``photo.register.trace_outline``, ``traced_wall``), else (or where the trace holds no
    curve) the outline's ellipse as the family's wall (``outline_wall``).

    Arguments:
        lum: (H, W) float32 linear luminance. wall: the cavity spec's wall (its size).
        family: "ellipse" or "fourier"; order: the Fourier order. outline: an
            ``ImageEllipse`` given by hand, or None to find it.

    Returns:
        (ImageEllipse, wall). ``RunError`` (``OutlineNotFound``) where no outline is found.
    """
    if outline is None:
        cx, cy, A, B, _ = footprint_ellipse(wall)
        outline = find_outline(lum, cavity_aspect=B / A)
    if family == "fourier":
        # the outline's lobes, which an ellipse cannot follow, are the joint fit's start
        curve = trace_outline(lum, outline, TRACE_ORDER * order)
        traced = None if curve is None else traced_wall(curve, float(wall.mean_radius()), order)
        if traced is not None:
            return traced
    return outline, outline_wall(outline, similarity_map(outline, wall), family, order)


def estimate_cavity_photo(lum, wall, settings, family, order, bounces=None, outline=None,
                          photo="photo"):
    """estimate-source on one photo of a wall to be fitted, for ``fit_photos``: the
    outline and start wall of ``outline_start`` (the similarity map), and where that wall
    lacks orders the joint fit must search for (``needs_search``: the outline's ellipse
    as an order-3+ Fourier wall) the source fitted at the Cauchy scale ``SEARCH_SCALE``
    (ranked at it too): with such a wall the caustics are deformed everywhere, and at the
    fit's own scale the source lands in a wrong basin with too few points on its caustics
    for fit-cavity's rule (the photo would be dropped as "no caustic ridges found"). Such
    a photo's problem gets the fit's own scale back for the joint fit; the rule that its
    points lie on the fitted caustics is then the joint fit's (``min_inliers``)."""
    outline, start = outline_start(lum, wall, family, order, outline)
    if not needs_search(start):
        return estimate_photo(lum, start, settings, bounces, outline, photo, similarity=True,
                              reflectivity=False)
    wide = dataclasses.replace(
        settings, robust=dataclasses.replace(settings.robust, scale=SEARCH_SCALE),
        starts=dataclasses.replace(settings.starts,
                                   score_scale=max(SEARCH_SCALE, settings.starts.score_scale)))
    pf = estimate_photo(lum, start, wide, bounces, outline, photo, similarity=True,
                        reflectivity=False)
    own = settings.robust.scale * float(pf.wall.mean_radius())
    problem = eqx.tree_at(lambda p: p.robust_scale, pf.fit.problem, jnp.asarray(own))
    return dataclasses.replace(pf, fit=dataclasses.replace(pf.fit, problem=problem))


def fit_photos(fits, settings):
    """The joint wall fit of fit-cavity over ``PhotoFit``-like objects (``.fit.problem``,
    ``.fit.params`` of a converged source fit, ``.wall`` the outline's wall) from
    ``estimate_photo``, from the first photo's outline wall, whose mean radius is the
    spec's (``pipeline.outline_wall`` in the similarity map); ``settings`` is
    ``pipeline.load_settings("fit-cavity")``."""
    so = settings.solver
    return fit_cavity([f.fit.problem for f in fits], fits[0].wall, [f.fit.params for f in fits],
                      CavityFitOptions(rtol=so.rtol, atol=so.atol, max_steps=so.max_steps,
                                       template_search=False))


def cavity_doc(res, fits, docs):
    """The JSON document of fit-cavity from its ``CavityFit``, the photos' ``PhotoFit``s and
    every photo's document (failed ones too)."""
    pmap = fits[0].plane_map
    theta, h = support_px(res.wall, pmap)
    names = (["a", "b", "angle"] if res.wall.__class__.__name__ == "Ellipse"
             else ["r0"] + [f"c{k}" for k in range(2, 2 + res.wall.c.shape[0])]
             + [f"s{k}" for k in range(2, 2 + res.wall.c.shape[0])])
    sig = dict(zip(names, (float(v) for v in res.shape_sigma)))
    if "angle" in sig:
        sig["angle_deg"] = math.degrees(sig.pop("angle"))
    return finite_or_null({"cavity": wall_to_dict(res.wall), "sigma": sig,
            "support_px": {"theta_deg": theta.round(4).tolist(), "h": h.round(5).tolist()},
            "photos": docs,
            "fit": {"converged": res.converged, "cost": res.cost,
                    "start_cost": res.start_cost, "steps": res.steps,
                    "photos": len(fits), "starts": res.tries,
                    "inliers": [round(float(v), 4) for v in res.inliers],
                    "message": res.message or "converged"}})
