"""fit-cavity's pipeline: each photo's source with the outline's wall, then the wall's
shape fitted jointly over the photos (``fit.cavity``), and the JSON document."""

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from caustic_fit.fit.cavity import SEARCH_SCALE, CavityFitOptions, fit_cavity, needs_search
from caustic_fit.optics.wall import Ellipse, Fourier, Pose
from caustic_fit.photo.outline import find_outline
from caustic_fit.photo.plane import footprint_ellipse
from caustic_fit.pipeline.estimate import estimate_photo, finite_or_null
from caustic_fit.pipeline.measure import px_per_unit, similarity_map
from caustic_fit.specs import wall_to_dict

__all__ = ["cavity_doc", "estimate_cavity_photo", "fit_photos", "outline_wall", "support_px"]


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


def support_px(wall, pmap, samples=360):
    """The support function in pixels about the wall's centre: (theta (deg), h (px))."""
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    h = np.asarray(wall.support(jnp.asarray(theta))) - np.asarray(
        jnp.sum(jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1) * wall.pose.center, -1))
    return np.degrees(theta), h * px_per_unit(pmap)


def _estimate_with_outline_wall(lum, wall, settings, family, order, bounces=None, outline=None,
                          photo="photo"):
    """estimate-source with the similarity map (the scale from ``wall``'s mean radius) and
    the outline's own wall as the model's wall."""
    if outline is None:
        cx, cy, A, B, _ = footprint_ellipse(wall)
        outline = find_outline(lum, cavity_aspect=B / A)
    start = outline_wall(outline, similarity_map(outline, wall), family, order)
    return estimate_photo(lum, start, settings, bounces, outline, photo, similarity=True,
                          reflectivity=False)


def estimate_cavity_photo(lum, wall, settings, family, order, bounces=None, outline=None,
                          photo="photo"):
    """estimate-source on one photo of a wall to be fitted, for ``fit_photos``: the
    similarity map (the scale from ``wall``'s mean radius), the outline's own wall
    (``outline_wall``) as the model's wall, and the source fitted at the Cauchy scale
    ``SEARCH_SCALE`` (ranked at it too) where ``fit_cavity`` searches (``needs_search``):
    with the outline's wall the caustics are deformed everywhere, and at the fit's own
    scale the source lands in a wrong basin with too few points on its caustics for
    fit-cavity's rule (the photo would be dropped as "no caustic ridges found"). Such a
    photo's problem gets
    the fit's own scale back for the joint fit; the rule that its points lie on the fitted
    caustics is then the joint fit's (``min_inliers``)."""
    if not needs_search(family, order):
        return _estimate_with_outline_wall(lum, wall, settings, family, order, bounces,
                                           outline, photo)
    wide = dataclasses.replace(
        settings, robust=dataclasses.replace(settings.robust, scale=SEARCH_SCALE),
        starts=dataclasses.replace(settings.starts,
                                   score_scale=max(SEARCH_SCALE, settings.starts.score_scale)))
    pf = _estimate_with_outline_wall(lum, wall, wide, family, order, bounces, outline, photo)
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
