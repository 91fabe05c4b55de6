"""Fitting the wall's shape jointly over photos of one wall lit from different places.

Each photo keeps its own source and frame correction (``caustic_fit.fit``'s
``SourceParams``); the wall's shape (ellipse axes and angle, or Fourier coefficients) is
shared. The residuals are those of the source fit, stacked over the photos, with a prior
row on the wall's mean radius and, for a Fourier wall, barrier rows that keep it convex.

The size: the caustic is scale-free (scale the wall and the source together and it
scales with them), so the photos measure the wall's shape, not its size; the size is the
cavity spec's (its mean radius), held by a tight prior. Each photo's frame scale is free
instead: the similarity map takes its scale from the outline, whose mean radius is off
by more than the ridge points are (an ellipse fitted to a wall that is none), and with
the frame scale held that error went into the wall's axes.

The start: for an ellipse the outline's wall is close, and the stages (``STAGES``: a wide
Cauchy scale, then the fit's own) take it from there; for a Fourier wall so is the
outline traced with its lobes (``pipeline.outline_start``). A Fourier wall of order 3 or
more has its curvature far off in an outline's ellipse (its higher orders are not in an
ellipse, and rho = h + h'' weighs order k by k^2 - 1), which deforms every caustic; from
there the joint fit lands in a wrong basin, even from the true sources. So from such a
template (``needs_search``) ``fit_cavity`` searches first:
each photo's source at a wide Cauchy scale (``search_sources``), then orders 3 and 4 over a
grid of walls ranked by their joint cost (``search_wall``), the sources again with the best
wall, the grid again, and the stages from the best walls in turn. A fit that ends with a
photo's caustics missing its ridges (``min_inliers``) is reported as not converged.
"""
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from caustic_fit.fit.residuals import (
    FitProblem,
    SourceParams,
    cauchy,
    data_rows,
    distances,
    residuals,
)
from caustic_fit.fit.solver import covariance_sigma, lm_solve, take, total_cost, verdict
from caustic_fit.fit.source import SourceFitOptions, fit_source, normalized
from caustic_fit.optics.wall import Ellipse, Fourier, Pose

__all__ = ["JOINT_FRAME_FREE", "SEARCH_SCALE", "STAGES", "CavityFit", "CavityFitOptions",
           "CavityParams", "CavityProblem", "cavity_data_rows", "cavity_residuals", "fit_cavity",
           "needs_search", "photo_costs", "photo_stats", "search_sources", "search_wall",
           "shape_of", "stack_problems", "wall_of", "wall_scores"]

# Frame flags of the joint fit (shift x, shift y, rotation, log scale): the scale is free
# (the size is the spec's, see the module docstring); the rotation is held, as the wall's
# angle (an ellipse's, or a Fourier wall's coefficients) carries it.
JOINT_FRAME_FREE = (1.0, 1.0, 0.0, 1.0)
# The default schedule (widen, euclid): a wide stage on Euclidean distances, then the
# fit's own scale on projected ones, and a polish with the noise measured about the fit.
STAGES = ((5.0, True), (1.0, False), (1.0, False))
# The Cauchy scale (fraction of R) of the source searches (``search_sources``).
SEARCH_SCALE = 0.1
# The wall search's grid (``search_wall``): per Fourier order above 2, no deformation or
# one of these amplitudes (fractions of the mean radius) at 8 phases.
WALL_AMPLITUDES = (0.006, 0.012)
WALL_PHASES = 8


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
    size: jax.Array  # (2,) the wall's mean radius (the spec's), and its sigma
    euclid: jax.Array  # () 1: the point rows are Euclidean distances, 0: projected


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


def _per_photo(params, problem, rows):
    """The wall, and the rows (F, Q) of every photo (``rows``: residuals or data_rows)."""
    wall = wall_of(params.shape, problem.template)
    return wall, jax.vmap(lambda s, p: rows(s, p, wall, problem.euclid))(params.sources,
                                                                          problem.photos)


def _joint_rows(params, problem, rows):
    """The wall, and the rows of every photo (``_per_photo``) with the prior row of the
    wall's size."""
    wall, per_photo = _per_photo(params, problem, rows)
    # The size is the spec's (the template's mean radius): the caustic is scale-free.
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


@eqx.filter_jit
def photo_stats(params, problem):
    """Per photo (F,): the robust residual scale of its points about the joint fit, and
    the fraction of its points within the Cauchy scale of the fitted caustics."""
    wall = wall_of(params.shape, problem.template)

    def one(source, photo):
        d = distances(source, photo, wall, problem.euclid)[0]
        r = cauchy(d, photo.robust_scale)
        n = jnp.sum(photo.weight)
        inside = jnp.sum(jnp.where(jnp.abs(d) <= photo.robust_scale, photo.weight, 0.0))
        return jnp.sqrt(jnp.sum(r**2) / n), inside / n

    return jax.vmap(one)(params.sources, problem.photos)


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


@eqx.filter_jit
def photo_costs(params, problem):
    """(F,) each photo's robust cost (its rows' sum of squares) with the wall of ``params``."""
    return jnp.sum(_per_photo(params, problem, residuals)[1] ** 2, axis=1)


def search_sources(photos, wall, scale):
    """Each photo's source and frame fitted again with ``wall`` held, by
    ``fit.fit_source``'s multi-start at a Cauchy scale of ``scale`` (fraction of the
    mean radius), its starts ranked at that scale too.

    With a wall far off (the order-2 part of an order-4 wall), the model caustic is
    deformed everywhere, and at the fit's own narrow scale only the parts that happen to
    match count: the source lands in a wrong basin. At a wide scale nearly every point
    counts and the deformations average out.
    """
    R = float(wall.mean_radius())
    out = []
    for p in photos:
        points = np.asarray(p.points)[np.asarray(p.weight) > 0]
        sigma = np.asarray(p.frame_sigma) / np.array([R, 1.0, 1.0])
        options = SourceFitOptions(
            samples=int(p.theta1.shape[0]), robust_scale=scale * R,
            coverage_weight=float(p.coverage_weight),
            frame_sigma=tuple(float(v) for v in sigma), score_scale=max(scale, 0.05))
        out.append(fit_source(points, wall, p.bounces, options).params)
    return out


def needs_search(wall):
    """Whether ``fit_cavity`` searches for its start from ``wall`` by default (and
    ``estimate_cavity_photo`` fits the sources wide): a Fourier wall of order 3 or more
    without terms above order 2 (the outline's ellipse as a Fourier wall: its curvature
    is far off the wall's, rho = h + h'' weighing order k by k^2 - 1)."""
    return (isinstance(wall, Fourier) and wall.c.shape[0] >= 2
            and not np.any(np.asarray(wall.c[1:])) and not np.any(np.asarray(wall.s[1:])))


def _order_two(wall):
    """A Fourier wall with its terms above order 2 set to zero (other walls as they are);
    None where that wall is not convex (a strongly elongated one held convex by them)."""
    if not isinstance(wall, Fourier):
        return wall
    keep = jnp.zeros_like(wall.c).at[0].set(1.0)
    try:
        return Fourier(wall.r0, wall.c * keep, wall.s * keep, pose=wall.pose)
    except ValueError:
        return None


def _ring(radius, amplitudes, phases):
    a = np.arange(phases) * 2 * np.pi / phases
    return [(0.0, 0.0)] + [(f * radius * np.cos(t), f * radius * np.sin(t))
                           for f in amplitudes for t in a]


def _with_order(shapes, k, cs, order):
    """``shapes`` (N, D) with order ``k``'s (c, s) set to ``cs``, for a wall of ``order``."""
    out = np.array(shapes, float)
    out[:, k - 1], out[:, order + k - 2] = cs
    return out


def _convex(shapes, order, samples=512):
    """(N,) whether each Fourier shape vector has rho = h + h'' > 0 everywhere."""
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    k = np.arange(2, order + 1)
    cos, sin = np.cos(np.outer(k, theta)), np.sin(np.outer(k, theta))
    c, s = shapes[:, 1:order], shapes[:, order:]
    rho = shapes[:, :1] + ((1 - k**2) * c) @ cos + ((1 - k**2) * s) @ sin
    return rho.min(axis=1) > 0


@eqx.filter_jit
def wall_scores(shapes, sources, problem):
    """(N,) the joint robust cost of each wall shape (N, D) with the sources held."""
    one = lambda shape: jnp.sum(photo_costs(CavityParams(shape, sources), problem))  # noqa: E731
    return jax.lax.map(one, shapes, batch_size=16)


def search_wall(template, sources, problem, amplitudes=WALL_AMPLITUDES, phases=WALL_PHASES):
    """Fourier shape vectors (N, D) ranked by their joint cost with the sources held, best
    first: the template's r0 and order 2 (the outline measures those), and for
    orders 3 and 4 every pair of points of the grid (``_ring``); higher orders then one at
    a time, each over the grid with the best so far.

    The outline's wall has no orders above 2, and the stages from it end in a wrong
    basin; ranked by the joint cost, the grid point nearest the truth comes out near the
    top and the outline's wall near the bottom, so the stages start from the best few.
    """
    order = int(template.c.shape[0]) + 1
    ring = _ring(float(template.mean_radius()), amplitudes, phases)

    def ranked(shapes):
        shapes = shapes[_convex(shapes, order)]
        cost = np.asarray(wall_scores(jnp.asarray(shapes), sources, problem))
        return shapes[np.argsort(np.where(np.isfinite(cost), cost, np.inf))]

    shapes = np.asarray(shape_of(template), float)[None]
    for k in range(3, min(order, 4) + 1):
        shapes = np.concatenate([_with_order(shapes, k, cs, order) for cs in ring])
    shapes = ranked(shapes)
    for k in range(5, order + 1):
        more = np.concatenate([_with_order(shapes[:1], k, cs, order) for cs in ring])
        shapes = np.concatenate([ranked(more), shapes[1:]])
    return shapes


@dataclasses.dataclass(frozen=True)
class CavityFitOptions:
    """How ``fit_cavity`` searches and solves.

    Attributes:
        rtol, atol, max_steps: Levenberg-Marquardt settings of every stage.
        stages: (widen, euclid) per stage: the Cauchy scale as a multiple of each photo's
            own (a wide stage smooths the nearest-point landscape while the wall is still
            far off) and whether the point rows are Euclidean distances (see
            ``distances``). After each stage every photo's noise (the prior rows' weight
            and the coverage rows' dead zone) is measured again about the fit.
        search: whether to search for a start first (True, False, or "auto": for a
            Fourier template of order 3 or more without terms above order 2, an
            outline's ellipse, ``needs_search``): each photo's source again with the
            template held at the Cauchy scale ``search_scale`` (fraction of R;
            ``search_sources``; per photo the better of the two starts at the first
            stage's scale is kept), then the wall over a grid
            of its higher orders (``search_wall``), and the stages from the best ``tries``
            walls in turn until one ends with ``good_inliers`` of every photo's points on
            its caustics (else the try of the least cost is kept); a try that ends with
            some photo short of that gets that photo's source searched again with the
            fitted wall, and runs once more. With "auto", a Fourier template that has
            its higher orders (a traced outline's) is fitted from as it is, and where its
            stages end short of ``good_inliers`` the search runs from its order-2 part.
        template_search: whether the search starts by searching each photo's source with
            the template (False where the sources come from such a search already, as
            ``estimate_photo``'s do).
        size_sigma: prior sigma of the wall's mean radius about the template's, as a
            fraction: the size is the spec's (the caustic does not measure it).
        frame_free: the frame flags (``fit.FRAME_FREE`` order) of every photo in the
            joint fit; by default the scale is free and the rotation held.
        min_inliers: the least fraction of each photo's points within the Cauchy scale
            of the fitted caustics for the fit to count as converged (estimate-source's
            rule for "no caustic").
        good_inliers: the fraction that ends the tries (a fit in the right basin has
            nearly all of every photo's points on its caustics, one in a wrong basin far
            fewer).
    """

    rtol: float = 1e-6
    atol: float = 1e-8
    max_steps: int = 200
    stages: tuple = STAGES
    search: bool | str = "auto"
    search_scale: float = SEARCH_SCALE
    template_search: bool = True
    tries: int = 3
    size_sigma: float = 1e-5
    frame_free: tuple = JOINT_FRAME_FREE
    min_inliers: float = 0.5
    good_inliers: float = 0.8


@dataclasses.dataclass(frozen=True)
class CavityFit:
    """The result of ``fit_cavity``.

    Attributes:
        wall: the fitted wall. shape, shape_sigma: its parameters and sigmas (the order
            of ``shape_of``). sources, sources_sigma: per photo, ``SourceParams``.
        noise, inliers: per photo, the residual scale (length) and the fraction of points
            on the fitted caustics.
        converged, message: the verdict ("" when converged).
        cost, start_cost, steps: of the kept try; tries: the starts the stages ran from.
        seconds: wall time of the fit's stages ("search" (the starts), "tries" (the
            stages from them), "sigmas"), compilation included where it happened.
    """

    wall: eqx.Module
    shape: np.ndarray
    shape_sigma: np.ndarray
    sources: list
    sources_sigma: list
    noise: np.ndarray
    inliers: np.ndarray
    converged: bool
    message: str
    cost: float
    start_cost: float
    steps: int
    tries: int
    seconds: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class _Joint:
    """The photos of a joint fit, stacked, and the problems built from them."""

    photos: list
    stacked: FitProblem
    template: eqx.Module
    size: jax.Array

    def at(self, factor, noise, euclid):
        """The ``CavityProblem`` at ``factor`` times each photo's Cauchy scale."""
        photos = eqx.tree_at(lambda p: (p.robust_scale, p.noise), self.stacked,
                             (self.stacked.robust_scale * factor, noise))
        return CavityProblem(photos, self.template, self.size, jnp.asarray(float(euclid)))


def _stack(sources):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *sources)


def fit_cavity(photos: list[FitProblem], template: Ellipse | Fourier, sources: list[SourceParams],
               options: CavityFitOptions = CavityFitOptions()) -> CavityFit:
    """Fit the wall's shape jointly over photos of one wall lit from different places.

    Arguments:
        photos: list of FitProblem, one per photo (``make_problem``; their wall is only
            the starting guess), each with the noise of its own source fit.
        template: the starting wall (Ellipse or Fourier), with the wall's size (its mean
            radius is the spec's). Its centre is held (each photo's frame correction
            carries it), and a Fourier wall's rotation too (its coefficients carry it).
        sources: list of SourceParams, the per-photo starts (from ``fit_source``).
        options: ``CavityFitOptions``.

    Returns:
        A ``CavityFit``. Not converged is reported, never raised.
    """
    o = options
    if not isinstance(template, (Ellipse, Fourier)):
        raise ValueError("fit_cavity fits an Ellipse or a Fourier wall")
    free = jnp.asarray(o.frame_free, float)
    stacked = stack_problems([eqx.tree_at(lambda p: (p.wall, p.frame_free), p, (template, free))
                              for p in photos])
    y0 = CavityParams(shape_of(template), _stack(sources))
    radius = template.mean_radius()
    joint = _Joint(photos, stacked, template, jnp.stack([radius, o.size_sigma * radius]))
    search = o.search
    if search == "auto":
        search = needs_search(template)
    # Every photo's noise (the prior rows' weight, the coverage rows' dead zone) measured
    # at the start, at the fit's own scale: the given problems carry their source fit's,
    # which depends on the scale that fit ran at.
    noise = photo_stats(y0, joint.at(o.stages[-1][0], stacked.noise, True))[0]
    noise = jnp.maximum(noise, 1e-9 * radius)
    first = joint.at(o.stages[0][0], noise, True)
    clock = [time.perf_counter()]

    def lap():
        clock.append(time.perf_counter())
        return clock[-1] - clock[-2]

    starts = _search_starts(y0, joint, first, o) if search else [y0]
    seconds = {"search": lap()}
    best, steps, tried = _run_tries(starts, joint, first, noise, radius, search, o)
    flat = _order_two(template)
    if (o.search == "auto" and not search and best["inliers"].min() < o.good_inliers
            and needs_search(flat)):
        # A start with its higher orders (a traced outline's) whose stages end short: the
        # search from its order-2 part, as from an outline's ellipse, each photo's source
        # searched too (the given ones were fitted with the start's lobes).
        flat = CavityParams(shape_of(flat), y0.sources)
        more = _search_starts(flat, joint, first, dataclasses.replace(o, template_search=True))
        other, n, t = _run_tries(more, joint, first, noise, radius, True, o)
        steps, tried = steps + n, tried + t
        if other["judged"] < best["judged"]:
            best = other
    seconds["tries"] = lap()
    result = _result(best, stacked, template, len(photos), steps, tried, o)
    seconds["sigmas"] = lap()
    return dataclasses.replace(result, seconds=seconds)


def _better_sources(y, joint, first, o):
    """``y`` with each photo's source searched again with y's wall where that costs less
    at the first stage's scale."""
    found = search_sources(joint.photos, wall_of(y.shape, joint.template), o.search_scale)
    other = CavityParams(y.shape, _stack(found))
    better = np.asarray(photo_costs(other, first)) < np.asarray(photo_costs(y, first))
    return CavityParams(y.shape, jax.tree_util.tree_map(
        lambda a, b: jnp.where(better.reshape((-1,) + (1,) * (a.ndim - 1)), b, a),
        y.sources, other.sources))


def _search_starts(y0, joint, first, o):
    """The starts of the stages after the search (see ``CavityFitOptions.search``)."""
    if o.template_search:
        y0 = _better_sources(y0, joint, first, o)
    if not isinstance(joint.template, Fourier):
        return [y0]
    # Sources and wall searched in turn: the sources with the template, the wall with
    # those, the sources again with the best wall (a source in a wrong basin with the
    # template can find the right one with a wall that is nearer), and the wall again.
    shapes = search_wall(joint.template, y0.sources, first)
    y0 = _better_sources(CavityParams(jnp.asarray(shapes[0]), y0.sources), joint, first, o)
    shapes = search_wall(joint.template, y0.sources, first)
    return [CavityParams(jnp.asarray(sh), y0.sources) for sh in shapes[:o.tries]]


def _run_tries(starts, joint, first, noise, radius, search, o):
    """The stages from each start in turn until one ends with ``good_inliers`` of every
    photo's points on its caustics; returns (the best try, steps, tries)."""
    # The tries are compared by their cost in one problem (the fit's own scale, the first
    # noise): each try's last stage has its own noise weights.
    judge = joint.at(o.stages[-1][0], noise, o.stages[-1][1])
    best, steps, tried = None, 0, 0

    def run(start):
        nonlocal best, steps, tried
        out = _run_stages(start, joint.at, noise, o.stages, o.rtol, o.atol, o.max_steps,
                          radius)
        out["start_cost"] = float(total_cost(start, out["problem"], cavity_residuals))
        out["judged"] = float(total_cost(out["params"], judge, cavity_residuals))
        steps, tried = steps + out["steps"], tried + 1
        if best is None or out["judged"] < best["judged"]:
            best = out
        return out["inliers"].min() >= o.good_inliers, out["params"]

    for start in starts:
        ok, end = run(start)
        if not ok and search:
            # A photo whose source stayed in a wrong basin while the others brought the
            # wall near: its source searched again with the fitted wall.
            ok, _ = run(_better_sources(end, joint, first, o))
        if ok:
            break
    return best, steps, tried


def _result(best, stacked, template, n, steps, tried, o):
    """The ``CavityFit`` of the best try, with its verdict."""
    params, problem, final, start_cost = (best[k] for k in ("params", "problem", "cost",
                                                            "start_cost"))
    sigma, _ = covariance_sigma(params, problem, cavity_data_rows, jnp.sum(stacked.weight))
    wall = wall_of(params.shape, template)
    converged, message = verdict(best["result"], final, start_cost, (params, sigma))
    if converged and not float(wall.min_curvature_radius()[1]) > 0:
        converged, message = False, "the fitted wall is not convex"
    inliers = best["inliers"]
    if converged and inliers.min() < o.min_inliers:
        # A joint fit stuck in a wrong basin ends "successfully" with caustics that miss
        # most of a photo's ridges (on model points: 0.6-0.7 of R / 100 off, 20x the noise).
        i = int(np.argmin(inliers))
        converged, message = False, (f"the fitted caustics miss photo {i + 1}'s ridges: only "
                                     f"{100 * inliers[i]:.0f}% of its points lie on them")
    return CavityFit(
        wall=wall, shape=np.asarray(params.shape), shape_sigma=np.asarray(sigma.shape),
        sources=[normalized(take(params.sources, i)) for i in range(n)],
        sources_sigma=[take(sigma.sources, i) for i in range(n)], noise=best["noise"],
        inliers=inliers, converged=converged, message=message, cost=final,
        start_cost=start_cost, steps=steps, tries=tried)


def _run_stages(params, problem_at, noise, stages, rtol, atol, max_steps, radius):
    """The stages of ``fit_cavity`` from ``params``: a dict with "params", "problem" (the
    last stage's), "result" (the first unsuccessful solver result, else successful),
    "cost", "steps", "noise" and "inliers" (per photo, about the end)."""
    steps, failed = 0, optx.RESULTS.successful
    for factor, euclid in stages:
        problem = problem_at(factor, noise, euclid)
        params, result, final, n = lm_solve(params, problem, cavity_residuals, jnp.asarray(rtol),
                                          jnp.asarray(atol), max_steps)
        steps += int(n)
        if result != optx.RESULTS.successful:
            failed = result
        noise, inliers = photo_stats(params, problem)
        noise = jnp.maximum(noise, 1e-9 * radius)
    return {"params": params, "problem": problem, "result": failed, "cost": float(final),
            "steps": steps, "noise": np.asarray(noise), "inliers": np.asarray(inliers)}
