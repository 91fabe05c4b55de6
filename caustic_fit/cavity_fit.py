"""Fitting the wall's shape jointly over photos of one wall lit from different places.

Each photo keeps its own source and frame correction (``caustic_fit.fit``'s
``SourceParams``); the wall's shape (ellipse axes and angle, or Fourier coefficients) is
shared. The residuals are those of the source fit, stacked over the photos, with a prior
row on the wall's mean radius (the caustic is nearly scale-free, the outline measures
the size) and, for a Fourier wall, barrier rows that keep it convex.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit.cavity import Ellipse, Fourier, Pose
from caustic_fit.fit import (FitProblem, SourceParams, _cost, _sigma, _solve, _take,
                             _verdict, data_rows, normalized, residuals)


class CavityParams(eqx.Module):
    """The unknowns of a joint wall fit: the wall's shape and one SourceParams per photo.

    Attributes:
        shape: ellipse (a, b, angle in rad); Fourier (r0, c_2..c_K, s_2..s_K); length
            units.
        sources: SourceParams batched over the F photos.
    """

    shape: jax.Array
    sources: SourceParams


class CavityProblem(eqx.Module):
    """The photos' problems stacked (points padded to one length, weight 0) and the wall
    family: ``template`` gives the family and the held pose."""

    photos: FitProblem
    template: eqx.Module
    size: jax.Array  # (2,) the wall's mean radius from the outline, and its sigma


def wall_of(shape, template):
    """The wall of ``template``'s family with the fitted ``shape`` and the template's pose."""
    if isinstance(template, Ellipse):
        return Ellipse(shape[0], shape[1], pose=Pose(template.pose.center, shape[2]))
    k = (shape.shape[0] - 1) // 2
    return Fourier(shape[0], shape[1:1 + k], shape[1 + k:], pose=template.pose)


def shape_of(wall):
    """The ``shape`` vector of a wall (inverse of ``wall_of``)."""
    if isinstance(wall, Ellipse):
        return jnp.stack([wall.a, wall.b, wall.pose.rotation])
    return jnp.concatenate([wall.r0[None], wall.c, wall.s])


def _joint_rows(params, problem, rows):
    """The wall, and the rows of every photo (``rows``: residuals or data_rows) with the
    prior row of the wall's size."""
    wall = wall_of(params.shape, problem.template)
    per_photo = jax.vmap(lambda s, p: rows(s, p, wall))(params.sources, problem.photos)
    # The size comes from the outline (the similarity map's scale): the caustic is nearly
    # scale-free, and left to itself it moved both axes of an ellipse by 0.27% on renders.
    noise = jnp.mean(problem.photos.noise)
    size = noise * (wall.mean_radius() - problem.size[0]) / problem.size[1]
    return wall, [per_photo.reshape(-1), size[None]]


def cavity_residuals(params, problem):
    wall, out = _joint_rows(params, problem, residuals)
    if isinstance(problem.template, Fourier):
        # Convex by construction in practice: rows that grow without bound as the radius
        # of curvature falls below 5% of r0 (zero above it), so no step can cross rho = 0.
        theta = jnp.linspace(-jnp.pi, jnp.pi, 256, endpoint=False)
        rho = wall.curvature_radius(theta)
        floor = 0.05 * params.shape[0]
        out.append(jnp.maximum(floor - rho, 0.0) / jnp.maximum(rho, 1e-3 * floor))
    return jnp.concatenate(out)


def cavity_data_rows(params, problem):
    return jnp.concatenate(_joint_rows(params, problem, data_rows)[1])


def stack_problems(problems):
    """One batched FitProblem from several, the points padded with weight 0."""
    n = max(p.points.shape[0] for p in problems)

    def pad(p):
        extra = n - p.points.shape[0]
        pts = jnp.concatenate([p.points, jnp.zeros((extra, 2)) + p.points[:1]])
        w = jnp.concatenate([p.weight, jnp.zeros(extra)])
        return eqx.tree_at(lambda q: (q.points, q.weight), p, (pts, w))

    padded = [pad(p) for p in problems]
    arrays = [eqx.filter(p, eqx.is_array) for p in padded]
    static = eqx.filter(padded[0], eqx.is_array, inverse=True)
    return eqx.combine(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *arrays), static)


def fit_cavity(photos, template, sources, rtol=1e-6, atol=1e-8, max_steps=200,
               widen=(5.0, 1.0), size_sigma=3e-4):
    """Fit the wall's shape jointly over photos of one wall lit from different places.

    Arguments:
        photos: list of FitProblem, one per photo (``make_problem``; their wall is only
            the starting guess), each with the noise of its own source fit.
        template: the starting wall (Ellipse or Fourier). Its centre is held (each
            photo's frame correction carries it), and a Fourier wall's rotation too (its
            coefficients carry it).
        sources: list of SourceParams, the per-photo starts (from ``fit_source``).
        widen: the stages' Cauchy scales, as multiples of each photo's own: a wide first
            stage smooths the nearest-point landscape while the wall is still far off.
        size_sigma: prior sigma of the wall's mean radius about the template's, as a
            fraction (the outline measures it to a few 1e-4).

    Returns:
        dict with "wall" (the fitted wall), "shape", "shape_sigma" (same order as
        ``shape_of``), "sources" (list of SourceParams), "sources_sigma", "converged",
        "message", "cost", "start_cost", "steps". Not converged is reported, never raised.
    """
    if not isinstance(template, (Ellipse, Fourier)):
        raise ValueError("fit_cavity fits an Ellipse or a Fourier wall")
    stacked = stack_problems([eqx.tree_at(lambda p: p.wall, p, template) for p in photos])
    batched = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *sources)
    params = y0 = CavityParams(shape_of(template), batched)
    steps = 0
    radius = template.mean_radius()
    for factor in widen:
        problem = CavityProblem(eqx.tree_at(lambda p: p.robust_scale, stacked,
                                            stacked.robust_scale * factor),
                                template, jnp.stack([radius, size_sigma * radius]))
        params, result, final, n = _solve(params, problem, cavity_residuals, jnp.asarray(rtol),
                                          jnp.asarray(atol), max_steps)
        steps += int(n)
    start_cost = float(_cost(y0, problem, cavity_residuals))
    sigma, _ = _sigma(params, problem, cavity_data_rows,
                      jnp.sum(stacked.weight))
    final = float(final)
    wall = wall_of(params.shape, template)
    converged, message = _verdict(result, final, start_cost, (params, sigma))
    if converged and not float(wall.min_curvature_radius()[1]) > 0:
        converged, message = False, "the fitted wall is not convex"
    n = len(photos)
    return {
        "wall": wall,
        "shape": np.asarray(params.shape),
        "shape_sigma": np.asarray(sigma.shape),
        "sources": [normalized(_take(params.sources, i)) for i in range(n)],
        "sources_sigma": [_take(sigma.sources, i) for i in range(n)],
        "converged": converged,
        "message": message,
        "cost": final,
        "start_cost": start_cost,
        "steps": steps,
    }
