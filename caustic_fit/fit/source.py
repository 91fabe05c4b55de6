"""The source fit: from ridge points to the light's azimuth and inverse distance.

The data are ridge points in the cavity frame (the caustic bias is corrected in the
extraction, so the model is the envelope itself); the residuals are in
``caustic_fit.fit.residuals``. The start grid over (from_angle, inverse_distance) is
scored in one vmapped batch on a few hundred of the points, then again on local grids
about the best; Levenberg-Marquardt then runs from the best distinct starts, one compiled
solve (``_source_core``, its trace kept across processes by ``caustic_fit.persistent``)
reused for every start and for the second pass that reweights the priors. Uncertainty:
s^2 (J^T J)^-1 from the Jacobian of the point and prior rows at the optimum, s^2 the
robust residual variance, inflated by the residuals' correlation along the ridges
(``correlation_factor``), plus what a systematic offset of each bounce order's ridge
points along its caustic's normal would move (``SourceFitOptions.ridge_bias``).
"""

__all__ = ["MAX_FRAME_SIGMAS", "MAX_LIGHT_SPREAD", "SourceFit", "SourceFitOptions",
           "correlation_factor", "fit_source", "frame_verdict", "light_spread", "normalized",
           "shadow_grid", "start_grid"]

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import ArrayLike, Float

from caustic_fit.config import require_x64
from caustic_fit.fit.residuals import (
    FitProblem,
    SourceParams,
    data_rows,
    distances,
    make_problem,
    nearest_orders,
    noise_scale,
    prior_rows,
    residuals,
    shadow_costs,
)
from caustic_fit.fit.solver import covariance_sigma, lm_solve, take, verdict
from caustic_fit.optics.numerics import safe_div, safe_sqrt
from caustic_fit.optics.wall import AbstractWall
from caustic_fit.persistent import persistent
from caustic_fit.stats import correlation_factor


@persistent
def _start_costs(starts, problem):
    return jax.vmap(lambda y: jnp.sum(residuals(y, problem) ** 2))(starts)


@persistent
def _source_core(y0, origin, problem, rtol, atol, max_steps):
    """One LM solve of ``residuals`` from ``y0`` and what the source fit reads at its end,
    in one compiled function that the loose solves and the polish share; its trace is
    kept across processes (``caustic_fit.persistent``), so the leaves of the pytrees
    go out as lists."""
    leaves = jax.tree_util.tree_leaves
    value, result, cost, steps = lm_solve(y0, problem, residuals, rtol, atol, max_steps)
    sigma, cov, jac = covariance_sigma(value, problem, data_rows, jnp.sum(problem.weight),
                                       jacobian=True)
    d = distances(value, problem)[0]
    return {"value": leaves(value), "result": leaves(result), "steps": steps, "cost": cost,
            "origin_cost": jnp.sum(residuals(origin, problem) ** 2),
            "noise": noise_scale(value, problem), "sigma": leaves(sigma), "covariance": cov,
            "distances": d, "bias_response": _bias_response(value, problem, jac, d)}


def _bias_response(params, problem, jac, d):
    """(N, F) for each bounce order k, the parameters' least-squares response
    -(J^T J)^+ J^T dr_k to moving the ridge points nearest order k a unit along their
    model normals (``ridge_bias``): a point's signed distance then changes by 1, its row
    by the Cauchy transform's slope there (the point rows come first among the data
    rows ``jac`` is of; the others do not move)."""
    c = problem.robust_scale
    u = (d / c) ** 2
    slope = jnp.where(u > 1e-24, safe_div(safe_sqrt(u), (1 + u) * safe_sqrt(jnp.log1p(u))),
                      1.0) * problem.weight
    order = nearest_orders(params, problem)
    moved = (order[None] == jnp.arange(1, problem.bounces + 1)[:, None]) * slope[None]
    solve = jnp.linalg.pinv(jac.T @ jac) @ jac[: d.shape[0]].T
    return -(solve @ moved.T).T


def _source_solve(y0, origin, problem, rtol, atol, max_steps):
    """``_source_core``, its pytrees rebuilt.

    Returns:
        dict: "value" (SourceParams), "result" (optx.RESULTS), "steps", "cost" (at the
        end), "origin_cost" (at ``origin``, the grid start), "noise" (``_noise`` at the
        end), "sigma" (SourceParams) and "covariance" (``_sigma`` of the data rows),
        "distances" (P,) at the end.
    """
    out = _source_core(y0, origin, problem, rtol, atol, max_steps)
    unflatten, like = jax.tree_util.tree_unflatten, jax.tree_util.tree_structure
    for name in ("value", "sigma"):
        out[name] = unflatten(like(y0), out[name])
    out["result"] = unflatten(like(optx.RESULTS.successful), out["result"])
    return out


def start_grid(azimuths: int = 24,
               inverse_distances: tuple[float, ...] = (0.0, 0.4, 0.8, 1.25, 1.7, 2.4, 3.5, 6.0)
               ) -> SourceParams:
    """A batched SourceParams over the (from_angle, inverse_distance) grid (shadow p = 1:
    ``_scored`` sets each start's own where the shadow is scanned)."""
    a = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    aa, qq = np.meshgrid(a, np.asarray(inverse_distances, float), indexing="ij")
    n = aa.size
    # numpy leaves: taking one start is then no jax operation of its own (nor a compile)
    return SourceParams(aa.ravel(), qq.ravel(), np.zeros((n, 2)), np.zeros(n), np.zeros(n),
                        np.zeros(n))


def _distinct(starts, order, keep, angle=np.radians(20), q=0.3):
    """Indices of the ``keep`` best starts (in ``order``) that differ from each other."""
    a = np.asarray(starts.from_angle)
    b = np.asarray(starts.inverse_distance)
    out = []
    for i in order:
        far = all(abs(np.angle(np.exp(1j * (a[i] - a[o])))) > angle or abs(b[i] - b[o]) > q
                  for o in out)
        if far:
            out.append(int(i))
        if len(out) == keep:
            break
    return out


def _local_grids(starts, picks):
    """Local grids about the starts ``picks``, batched to the size of ``starts``: per pick,
    azimuths over one spacing of the grid's and inverse distances between the midpoints
    to the neighbouring grid values."""
    a = np.asarray(starts.from_angle, float)
    q = np.asarray(starts.inverse_distance, float)
    shadow = np.asarray(starts.log_shadow, float)
    qs = np.unique(q)
    da = 2 * np.pi / max(len(np.unique(a.round(12))), 1)
    n, per = len(a), len(a) // len(picks)
    na = max(2, int(round(np.sqrt(2 * per))))
    nq = max(1, per // na)
    out_a, out_q, out_s = [], [], []
    for i in picks:
        j = int(np.searchsorted(qs, q[i]))
        lo = (qs[j - 1] + q[i]) / 2 if j > 0 else q[i] - (qs[min(j + 1, len(qs) - 1)] - q[i]) / 2
        hi = (qs[j + 1] + q[i]) / 2 if j + 1 < len(qs) else q[i] + (q[i] - lo)
        aa, qq = np.meshgrid(a[i] + da * (np.arange(na) + 0.5 - na / 2) / na,
                             np.linspace(lo, hi, nq + 2)[1:-1] if nq > 1 else [q[i]],
                             indexing="ij")
        out_a.append(aa.ravel())
        out_q.append(qq.ravel())
        out_s.append(np.full(aa.size, shadow[i]))
    fa, fq, fs = (np.concatenate(v) for v in (out_a, out_q, out_s))
    fill = n - len(fa)  # the rest of the batch: the picks themselves again
    fa = np.concatenate([fa, np.resize(a[picks], fill)])
    fq = np.concatenate([fq, np.resize(q[picks], fill)])
    fs = np.concatenate([fs, np.resize(shadow[picks], fill)])
    return SourceParams(fa, fq, np.zeros((n, 2)), np.zeros(n), np.zeros(n), fs)


def normalized(params: SourceParams) -> SourceParams:
    """The same source with from_angle in (-pi, pi].

    inverse_distance is left as fitted, negative too: q < 0 is light converging toward a
    point, continuous through q = 0 with parallel light from the same azimuth (see
    ``caustic_fit.optics.source``). Folding it to (from_angle + pi, -q), the same homogeneous
    point, would reverse the light: a sun fitted at q = -0.001 came out 180 degrees off.
    """
    a = float(np.angle(np.exp(1j * float(params.from_angle))))
    return eqx.tree_at(lambda p: p.from_angle, params, jnp.asarray(a))


@dataclasses.dataclass(frozen=True)
class SourceFitOptions:
    """How ``fit_source`` searches and solves (the pipeline's settings, in model units).

    Attributes:
        samples: first-hit grid size of the model curves.
        robust_scale: Cauchy scale, length units (None: 1% of the mean radius).
        coverage_weight: weight of the coverage residuals against the point residuals.
        frame_sigma: prior sigma of the frame correction, as fractions: shift / mean
            radius, rotation (rad), log scale. A circle's rotation is held at 0.
        azimuths, inverse_distances: the start grid (``start_grid``), scored in one batch
            on ``score_points`` of the points (evenly thinned) with the Cauchy scale
            ``score_scale`` (fraction of the mean radius) and the coverage weight
            ``score_coverage`` (per ``REFERENCE_SAMPLES`` samples of each order); LM
            runs from the ``keep`` best that differ from each other, loosely, on
            ``loose_points`` of the points (evenly thinned; 0: all), then the best of
            them is polished on all.
        rtol, atol, max_steps: LM settings (the nearest-point assignment changes in
            jumps, so the last digits come slowly).
        polish_scale: the polish's Cauchy scale, in robust sigmas (1.4826 times the
            median absolute distance) of the points from the best loose solve; never
            above ``robust_scale``. 0 keeps ``robust_scale``.
        shadows: the light's 3D shadows p (``caustic_fit.optics.lit``) scanned, in
            increasing order (``shadow_grid``): each start is scored at its best of them,
            and the fit's p is profiled over them (``fit_source``); () draws every bounce
            in full (no 3D window).
        ridge_bias: sigma (length units) of a systematic offset of each bounce order's
            ridge points along the caustic's normal, the same along the whole order and
            independent between orders (what the extraction's bias correction leaves);
            its effect on the parameters is added to their covariance
            (``SourceFit.bias_covariance``). 0: noise only.
        visible: (x, y, radius) of the disc of the plane the photo shows (cavity frame,
            length units), None for all of it (``FitProblem.visible``).
        max_frame_sigmas: the most the fitted frame correction may lie from the
            outline's frame, in its prior sigmas, for the fit to count as converged
            (``frame_verdict``); inf: unchecked (a wall whose shape is being fitted).
    """

    samples: int = 720
    robust_scale: float | None = None
    coverage_weight: float = 0.05
    frame_sigma: tuple[float, float, float] = (0.005, 0.005, 0.005)
    azimuths: int = 24
    inverse_distances: tuple[float, ...] = (0.0, 0.4, 0.8, 1.25, 1.7, 2.4, 3.5, 6.0)
    keep: int = 3
    score_scale: float = 0.05
    score_coverage: float = 1.0
    score_points: int = 256
    loose_points: int = 0
    rtol: float = 1e-6
    atol: float = 1e-8
    max_steps: int = 200
    shadows: tuple[float, ...] = ()
    ridge_bias: float = 0.0
    polish_scale: float = 5.0
    visible: tuple[float, float, float] | None = None
    max_frame_sigmas: float = 5.0


@dataclasses.dataclass(frozen=True)
class SourceFit:
    """The result of ``fit_source``.

    Attributes:
        params: the best ``SourceParams`` (``normalized``).
        sigma: ``SourceParams`` of standard deviations (0 where held), inflated by the
            residuals' correlation along the ridges (``correlation``).
        converged, message: the verdict; the message is "" when converged.
        cost, start_cost: at the end and at the grid start (both with the final priors).
        alternatives: (SourceParams, cost ratio) of the other solved starts whose cost is
            within 5% of the best start's (the ratio of the two, both from the loose
            solves) and whose light differs: inverse_distance by more than 0.02 or
            from_angle by more than 1 degree.
        steps: LM steps over both passes.
        noise: the robust residual scale of the points, length units.
        covariance: in the order of ``ravel_pytree(params)``.
        distances: (P,) signed distances of the points to the fitted caustics, length.
        problem: the ``FitProblem`` of the last pass.
        profile: (shadows (S,), costs (S,)): the chamfer cost over the light's shadow p
            where the shadow was placed, the rest held (empty arrays without
            ``options.shadows``).
        first_cost: the best start's cost after its loose solve, to which the
            alternatives' cost ratios refer.
        shadow_bounded: whether the fit's cost bounds the shadow on both sides (then
            sigma.log_shadow is its sigma; else the photo does not tell it).
        correlation: the factor (``correlation_factor`` of the residuals within the
            Cauchy scale) by which the variances of independent rows were inflated.
        bias_covariance: the part of ``covariance`` that the ridges' systematic offset
            (``options.ridge_bias``) contributes (zeros without it); the rest is the
            noise's, which a spread over noise realisations measures.
        seconds: wall time of the fit's stages ("search", "loose solves", "polish" (with
            the shadow's profile), "sigmas").
    """

    params: SourceParams
    sigma: SourceParams
    converged: bool
    message: str
    cost: float
    start_cost: float
    alternatives: list
    steps: int
    noise: float
    covariance: np.ndarray
    distances: np.ndarray
    problem: FitProblem
    profile: tuple = (np.zeros(0), np.zeros(0))
    first_cost: float = float("nan")
    shadow_bounded: bool = False
    correlation: float = 1.0
    bias_covariance: np.ndarray | None = None
    seconds: dict = dataclasses.field(default_factory=dict)


def fit_source(points: Float[ArrayLike, "P 2"], wall: AbstractWall, bounces: int = 1,
               options: SourceFitOptions = SourceFitOptions()) -> SourceFit:
    """Estimate the source (and a frame correction) from ridge points.

    Arguments:
        points: (P, 2) ridge points in the cavity frame, length units.
        wall: the wall (held fixed).
        bounces: bounces in the model (with ``options.shadows``: the largest order
            considered; which of them reach the plane is the shadow's to say).
        options: ``SourceFitOptions``.

    Returns:
        A ``SourceFit``. A fit that does not converge is reported with converged False
        and the solver's message, never raised.
    """
    require_x64("fit_source")
    o = options
    points = np.asarray(points, float).reshape(-1, 2)
    shadowed = bool(o.shadows)
    problem = make_problem(points, wall, bounces, o.samples, o.robust_scale,
                           o.coverage_weight, o.frame_sigma, shadowed=shadowed,
                           visible=o.visible)
    clock = [time.perf_counter()]
    starts, chosen = _search(points, wall, bounces, o)
    clock.append(time.perf_counter())
    # The starts are solved loosely (their basins are told apart long before the last
    # digits), on a few of the points (a step's cost grows with them, and the basin is
    # the same), then the best is polished on all; the tolerances are traced, so one
    # compiled solver serves both where the counts are alike.
    loose = (jnp.asarray(max(o.rtol, 1e-3)), jnp.asarray(max(o.atol, 1e-5)), o.max_steps)
    rough = _thinned_problem(points, wall, bounces, o, problem)
    begin = [take(starts, i) for i in chosen]
    if shadowed:
        begin = [_walked(b, problem, o) for b in begin]
    solved = [_source_solve(b, b, rough, *loose) for b in begin]
    cost = np.array([float(s["cost"]) if np.isfinite(float(s["cost"])) else np.inf
                     for s in solved])
    best = int(np.argmin(cost))
    first = solved[best]
    clock.append(time.perf_counter())
    # Second pass: the priors weighted by the residual scale the data show.
    radius = float(wall.mean_radius())
    noise = max(float(first["noise"]), 1e-9 * radius)
    problem = eqx.tree_at(lambda p: p.noise, problem, jnp.asarray(noise))
    if o.polish_scale:
        # Ridge points of what the model does not draw (another order, a shadow's edge)
        # lie a few px off: within the search's Cauchy scale they still pull the light.
        # (the loose solve's points: a few hundred tell the spread as well as all do, and
        # a function of its own on all of them would be one more program to load)
        d = np.asarray(first["distances"])[: int(np.sum(np.asarray(rough.weight) > 0))]
        spread = 1.4826 * float(np.median(np.abs(d)))
        c = min(float(problem.robust_scale), max(o.polish_scale * spread, 1e-9 * radius))
        problem = eqx.tree_at(lambda p: p.robust_scale, problem, jnp.asarray(c))
    tight = (jnp.asarray(o.rtol), jnp.asarray(o.atol), o.max_steps)
    origin = begin[best]
    out = _source_solve(first["value"], origin, problem, *tight)
    steps = int(first["steps"]) + int(out["steps"])
    profile = (np.zeros(0), np.zeros(0))
    bounded = False
    if shadowed:
        out, profile, more, bounded = _profiled(out, origin, problem, o, tight)
        steps += more
    float(out["cost"])  # the polish's value is needed now: its time ends here
    clock.append(time.perf_counter())
    # Neighbouring ridge points share their noise: the sigmas of independent rows are
    # inflated by the residuals' correlation along the ridges (only the points within
    # the Cauchy scale: an outlier's offset is no noise).
    d = np.asarray(out["distances"])[: len(points)]
    tau = correlation_factor(d[np.abs(d) <= float(problem.robust_scale)])
    out = dict(out, sigma=jax.tree_util.tree_map(lambda v: v * np.sqrt(tau), out["sigma"]),
               covariance=np.asarray(out["covariance"]) * tau)
    if o.ridge_bias > 0:
        out = _with_ridge_bias(out, o.ridge_bias)
    params, sigma, final = out["value"], out["sigma"], float(out["cost"])
    failed = first["result"] if first["result"] != optx.RESULTS.successful else out["result"]
    converged, message = verdict(failed, final, float(out["origin_cost"]), (params, sigma))
    if converged:
        converged, message = _light_verdict(params, sigma, shadowed)
    if converged:
        converged, message = frame_verdict(params, problem, shadowed, o.max_frame_sigmas)
    close = [(normalized(solved[i]["value"]), float(cost[i] / cost[best]))
             for i in range(len(solved))
             if i != best and cost[i] <= 1.05 * cost[best] and _differs(solved[i]["value"], params)]
    return SourceFit(
        params=normalized(params), sigma=sigma, converged=converged, message=message,
        cost=final, start_cost=float(out["origin_cost"]), alternatives=close,
        steps=steps, noise=noise, covariance=np.asarray(out["covariance"]),
        distances=np.asarray(out["distances"])[: len(points)], problem=problem,
        profile=profile, first_cost=float(cost[best]),
        shadow_bounded=bounded, correlation=tau,
        bias_covariance=out.get("bias_covariance", np.zeros_like(out["covariance"])),
        seconds=dict(zip(("search", "loose solves", "polish", "sigmas"),
                         np.diff(clock + [time.perf_counter()]).tolist())))


def _thinned_problem(points, wall, bounces, o, problem):
    """The loose solves' problem: ``problem`` on ``o.loose_points`` of the points (evenly
    thinned), its coverage weight scaled with them so the two kinds of rows keep their
    balance; ``problem`` itself where there are no more points than that (or 0)."""
    if not o.loose_points or len(points) <= o.loose_points:
        return problem
    return make_problem(_evenly_thinned(points, o.loose_points), wall, bounces, o.samples,
                        float(problem.robust_scale),
                        o.coverage_weight * o.loose_points / len(points), o.frame_sigma,
                        shadowed=bool(o.shadows), visible=o.visible)


def _evenly_thinned(points, n):
    """At most ``n`` of ``points`` (P, 2), evenly spaced along their order."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).round().astype(int)]


def _light_verdict(params, sigma, shadowed=False):
    """(converged, message) of a converged fit's light: refused where it converges, where
    it lies on the wall within its sigma, or where the ridges do not pin it
    (``MAX_LIGHT_SPREAD``); what to try names the light's 3D window unless the fit
    (``shadowed``) had it."""
    q, sq = float(params.inverse_distance), float(sigma.inverse_distance)
    hint = ("the outline may be wrong, or the photo show other orders" if shadowed else
            "the model may draw orders the rim's shadow hides") + f" (try {_to_try(shadowed)})"
    if q < -3 * sq:
        # No lamp or sun sends converging light; within its sigma of 0 it is parallel light.
        return False, (f"the fitted light converges (inverse_distance {q:.4f} +- {sq:.4f} "
                       f"< 0): no lamp or sun fits the ridges; {hint}")
    if abs(q - 1.0) <= 3 * sq:
        # A lamp is not in the wall: a fit that puts it there within its sigma tells
        # neither a lamp inside nor one outside (its caustics sweep the whole cavity and
        # fit much a little: a tilted view's lamp inside, benchmarks/bench_oblique.py
        # t20-pp0-lamp_inside without the window, converged there 225 px off).
        return False, (f"the fitted lamp lies on the wall (inverse_distance {q:.4f} +- "
                       f"{sq:.4f}): no lamp inside or outside fits the ridges; {hint}")
    spread = light_spread(q, sq, float(sigma.from_angle))
    if spread > MAX_LIGHT_SPREAD:
        # (the first-order spread runs past 90 deg where the sigmas are huge: it is then
        # no angle any more, only "unpinned")
        by = f"{np.degrees(spread):.0f} deg" if spread < np.pi / 2 else "more than 90 deg"
        return False, (f"the ridges do not pin the light: its direction is uncertain by "
                       f"{by} (from_deg +- "
                       f"{np.degrees(float(sigma.from_angle)):.1f}, inverse_distance "
                       f"{q:.3f} +- {sq:.3f})")
    return True, ""


# The default of ``SourceFitOptions.max_frame_sigmas``: the prior sigmas are the
# outline's own accuracy, and a caustic that fits only with the outline moved farther is
# not this outline's (population 24680-0002: a lamp inside a deep cup fitted as the sun
# with the frame turned 28 deg against a 6 deg sigma and shifted 11 sigmas).
MAX_FRAME_SIGMAS = 5.0
FRAME_NAMES = ("shifted", "shifted", "turned", "scaled")


def frame_verdict(params, problem, shadowed=False, limit=MAX_FRAME_SIGMAS):
    """(converged, message) of a converged fit's frame correction: refused where any of
    its four parts lies more than ``limit`` of its prior sigmas from the outline's
    frame."""
    z = np.abs(np.asarray(prior_rows(params, problem))) / float(problem.noise)
    worst = int(np.argmax(z))
    if z[worst] <= limit:
        return True, ""
    return False, (f"the caustic fits only with the outline's frame {FRAME_NAMES[worst]} "
                   f"{z[worst]:.1f} of its sigmas: the outline or the model is wrong (give the "
                   f"outline by hand, or try {_to_try(shadowed)})")


def _to_try(shadowed):
    """What a refused fit may try: other bounces, and the light's 3D window unless the
    fit (``shadowed``) had it."""
    return ("another number of bounces" if shadowed else "the light's 3D window, the "
            "packaged pipeline settings light-3d, or another number of bounces")


# The most a light's direction (``light_spread``) may be uncertain, rad, for the fit to
# count as an answer: beyond it the sigmas span lamps inside, outside and the sun alike
# (population scene 7777-1: ten ridge points, inverse_distance 0 +- 3.4, from_deg
# +- 62 deg), and a number would only look like one.
MAX_LIGHT_SPREAD = np.radians(10.0)


def light_spread(q: float, sigma_q: float, sigma_angle: float) -> float:
    """The 1-sigma uncertainty (rad) of the light's direction as a point of the projective
    plane: the unit vector (cos a, sin a, q) / sqrt(1 + q^2) (q the inverse distance in
    mean radii, a the from angle) moves by sigma_q / (1 + q^2) along q and by
    sigma_angle / sqrt(1 + q^2) along a. One measure for every kind of light: a sun
    (q = 0) and a lamp over the centre (q large, its azimuth free) alike."""
    return float(np.hypot(sigma_q / (1 + q * q), sigma_angle / np.sqrt(1 + q * q)))


def _with_ridge_bias(out, bias):
    """``out`` (a solve's dict) with the covariance that independent offsets of sigma
    ``bias`` of each bounce order's ridges cause (bias^2 sum_k g_k g_k^T, g_k its
    "bias_response") added to its covariance and, in quadrature, to its sigmas.

    The ridge extraction corrects a fold's one-sided profile, but what it leaves is not
    noise: it is common to a whole order (the same PSF, the same profile), and averaging
    over a thousand points does not shrink it.
    """
    g = np.asarray(out["bias_response"])
    extra = bias**2 * g.T @ g
    _, unravel = jax.flatten_util.ravel_pytree(out["value"])
    add = unravel(jnp.asarray(np.diag(extra)))
    sigma = jax.tree_util.tree_map(lambda s, e: np.sqrt(np.asarray(s) ** 2 + np.asarray(e)),
                                   out["sigma"], add)
    return dict(out, sigma=sigma, covariance=np.asarray(out["covariance"]) + extra,
                bias_covariance=extra)


def _differs(a, b):
    """Whether two fitted lights are different answers (not one basin reached twice)."""
    turn = abs(float(np.angle(np.exp(1j * float(a.from_angle - b.from_angle)))))
    return (abs(float(a.inverse_distance - b.inverse_distance)) > 0.02
            or turn > np.radians(1.0))


# The scoring's coverage weight is per this many samples of each order: its rows are
# summed over the samples, so with more samples the weight is scaled down to keep the
# ranking's balance with the points (a finer model curve is no more evidence). The
# fit's own coverage weight is taken as given (its dead zone keeps it off a good fit).
REFERENCE_SAMPLES = 360


def _per_sample(o):
    return REFERENCE_SAMPLES / o.samples


def _search(points, wall, bounces, o):
    """The start grid scored on a few of the points, then local grids about the best:
    (starts, indices of the ``o.keep`` best distinct ones)."""
    starts = start_grid(o.azimuths, o.inverse_distances)
    # The starts are scored with a wider robust scale and the coverage counted in full (a
    # symmetric chamfer cost): with the fit's own narrow scale every point of a wrong
    # start saturates the loss and the ranking says little about the basin. A few hundred
    # points rank the basins as well as all of them, at a fraction of the cost.
    radius = float(wall.mean_radius())
    few = _evenly_thinned(points, o.score_points)
    scoring = make_problem(few, wall, bounces, o.samples, o.score_scale * radius,
                           o.score_coverage * _per_sample(o), o.frame_sigma,
                           noise=0.003 * radius, shadowed=bool(o.shadows), visible=o.visible)
    starts, score, full = _scored(starts, scoring, o.shadows)
    # A second round on local grids about twice as many candidates (the same batch size,
    # so the same compiled scorer): it ranks the basins better than the grid's spacing
    # lets the first round do, and the LM starts nearer their minima. With the shadow
    # scanned, half the candidates are the best of the model without the 3D window: on
    # a coarse grid a thinly lit model fits anything a little and would crowd out the
    # basin of a light that lights much (the search is then never narrower than the one
    # without the window).
    local = _local_grids(starts, _candidates(starts, score, full, 2 * o.keep))
    local, score, full = _scored(local, scoring, o.shadows)
    return local, _candidates(local, score, full, o.keep)


def _candidates(starts, score, full, keep):
    """Indices of the ``keep`` best distinct starts by ``score``; with ``full`` (the
    scores with every bounce drawn in full), half of them (rounded up) by it instead."""
    rank = lambda v: np.argsort(np.where(np.isfinite(v), v, np.inf))  # noqa: E731
    if full is None:
        return _distinct(starts, rank(score), keep)
    picks = _distinct(starts, rank(full), -(-keep // 2))
    for i in _distinct(starts, rank(score), keep):
        if len(picks) < keep and i not in picks:
            picks.append(i)
    return picks


@persistent
def _shadow_scores(starts, problem, log_shadows):
    # mapped in batches, not vmapped whole: each start holds a table of points by samples
    # for every shadow, and 192 of them at once took gigabytes
    return jax.lax.map(lambda y: shadow_costs(y, problem, log_shadows), starts, batch_size=16)


def _scored(starts, scoring, shadows):
    """(starts, costs (n,), costs with every bounce drawn in full (n,) or None): the
    starts scored; with ``shadows``, each start's shadow set to the best of them for it
    (``shadow_costs``) and its cost that one's, and the costs of the model without the
    3D window beside them."""
    if not shadows:
        return starts, np.asarray(_start_costs(starts, scoring)), None
    logs = np.log(np.asarray(shadows, float))
    table = np.asarray(_shadow_scores(starts, scoring, jnp.asarray(logs)))
    table = np.where(np.isfinite(table), table, np.inf)
    pick = np.argmin(table, axis=1)
    starts = eqx.tree_at(lambda p: p.log_shadow, starts, logs[pick])
    drawn_in_full = np.asarray(_start_costs(starts, dataclasses.replace(scoring, shadowed=False)))
    return starts, table[np.arange(len(pick)), pick], drawn_in_full


def shadow_grid(low: float, high: float) -> tuple[float, ...]:
    """The light's shadows p that the source fit scans: ratios of 1.3 from ``low`` up to
    1, then steps of 0.45 up to ``high``. A window's edge moves along a ray's path by
    R per unit of p (the sun), and a lit order is about 2 R of path: the steps keep it
    from jumping over one; below 1 the edges move less and a ratio serves."""
    if not 0 < low < high:
        raise ValueError(f"the shadow range must be 0 < low < high, got {low}, {high}")
    below = np.exp(np.arange(np.log(low), np.log(min(high, 1.0)), np.log(1.3)))
    above = np.arange(1.0, high, 0.45) if high > 1 else np.zeros(0)
    return tuple(float(v) for v in np.concatenate([below, above, [high]]))


def _shadow_costs(params, problem, grid):
    """(S,) the fit's cost at ``params`` with its shadow set to each of ``grid`` (S,)."""
    n = len(grid)
    batch = jax.tree_util.tree_map(
        lambda v: np.broadcast_to(np.asarray(v), (n, *np.shape(v))), params)
    batch = eqx.tree_at(lambda p: p.log_shadow, batch, np.log(grid))
    return np.asarray(_start_costs(batch, problem))


def _with_shadow(params, log_shadow):
    return eqx.tree_at(lambda p: p.log_shadow, params, jnp.asarray(float(log_shadow)))


def _placed(params, problem, grid):
    """The chamfer cost (``shadow_costs``) of ``params`` over the shadows ``grid`` (S,),
    the rest held: (costs (S,), the best log p on a fine grid between the best one's
    neighbours, its cost)."""
    chamfer = lambda g: np.asarray(_shadow_scores(  # noqa: E731
        jax.tree_util.tree_map(lambda v: np.asarray(v)[None], params), problem,
        jnp.asarray(np.log(g))))[0]
    costs = chamfer(grid)
    i = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    fine = np.geomspace(grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)], len(grid))
    near = np.where(np.isfinite(c := chamfer(fine)), c, np.inf)
    j = int(np.argmin(near))
    return costs, float(np.log(fine[j])), float(near[j])


# The walk's first step, as a share of the start grid's spacing of inverse distances
# there, and how many times it is halved.
WALK_STEP, WALK_HALVINGS = 1 / 16, 4


def _walked(start, problem, o):
    """``start`` with its inverse distance q walked downhill and its shadow placed anew
    (``_placed``) at each step, the rest held: the chamfer cost (``shadow_costs``) of the
    whole problem at the best shadow for each q.

    The light's distance moves the window's edges along the rays as its shadow does, and
    LM feels the shadow only within a few edge widths of where the ridges end: from a
    start off in q by a tenth of the grid's spacing it stays there, the shadow moved to
    match (a low sun over a deep cup, started at q = 0.04 with its shadow placed: q =
    0.0385 at 12 times the cost of the truth's basin, reached from q = 0). The step
    starts at ``WALK_STEP`` of the start grid's spacing about q (the search told lights no
    nearer apart), is halved ``WALK_HALVINGS`` times where neither side is lower, and the
    walk stays within one such spacing of where it began (which may take it past the
    neighbouring grid value: t30-pp0 walked from 4.39 to 3.34 across 3.5).
    """
    grid = np.asarray(o.shadows, float)
    _, best, least = _placed(start, problem, grid)
    q0 = q = float(start.inverse_distance)
    qs = np.asarray(o.inverse_distances, float)
    j = int(np.clip(np.searchsorted(qs, q), 1, len(qs) - 1))
    spacing = qs[j] - qs[j - 1]
    step = WALK_STEP * spacing
    for _ in range(WALK_HALVINGS + 1):
        moved = True
        while moved:
            moved = False
            for side in (step, -step):
                if abs(q + side - q0) > spacing:
                    continue
                trial = eqx.tree_at(lambda p: p.inverse_distance, start, np.asarray(q + side))
                _, log_p, cost = _placed(trial, problem, grid)
                if cost < least:
                    q, best, least, moved = q + side, log_p, cost, True
                    break
        step /= 2
    return eqx.tree_at(lambda p: (p.inverse_distance, p.log_shadow), start,
                       (np.asarray(q), np.asarray(best)))


def _profiled(out, origin, problem, o, tight):
    """The shadow placed, then solved with the rest: the chamfer cost (``shadow_costs``)
    over ``o.shadows`` with the rest held, again on a fine grid between the best one's
    neighbours, and LM from there with the shadow free (the window's soft edges give it
    a gradient only within a few noise widths of where the ridges end, so LM must start
    that close).

    Returns (out, (grid, costs), LM steps added, bounded): the profile is the chamfer
    cost over ``o.shadows`` at the placement; ``bounded``: whether the ridges
    tell the shadow (``_shadow_told``).
    """
    grid = np.asarray(o.shadows, float)
    costs, best, _ = _placed(out["value"], problem, grid)
    steps = 0
    if abs(best - float(out["value"].log_shadow)) > 1e-12:
        again = _source_solve(_with_shadow(out["value"], best), origin, problem, *tight)
        steps = int(again["steps"])
        if float(again["cost"]) < float(out["cost"]):
            out = again
    bounded, out, more = _shadow_told(out, origin, problem, tight)
    return out, (grid, costs), steps + more, bounded


# The ridges tell the shadow when they bound log p to within this sigma.
SHADOW_TOLD = 0.3
# log p about the fit over which its profile is read, and the steps there.
PROFILE_SPAN, PROFILE_STEPS = 0.6, 121


def _shadow_told(out, origin, problem, tight):
    """Whether the ridges bound the shadow, and out with its sigma and covariance.

    First the run of log p about the fit over which the fit's cost (coverage included:
    a lit stretch of caustic without ridge points bounds the window from one side, a
    ridge point beyond its end from the other) stays within noise^2 (one unit of chi^2
    before the correlation factor) of its least, the rest held; half of it is a first
    sigma. Then the rest is solved again with the shadow held at log p +- sigma: where
    that cost still rises by less than noise^2 the sigma is doubled (twice at most), and
    the rest's change across +-sigma is its covariance with log p (the light's inverse
    distance moves the window's edges too, so the two trade off). A run that reaches
    either end of the span, or a sigma above ``SHADOW_TOLD``, does not bound it: then
    log p's sigma is 0 and the shadow is not reported.
    """
    centre = float(out["value"].log_shadow)
    logs = centre + np.linspace(-PROFILE_SPAN, PROFILE_SPAN, PROFILE_STEPS)
    costs = _shadow_costs(out["value"], problem, np.exp(logs))
    costs = np.where(np.isfinite(costs), costs, np.inf)
    best = int(np.argmin(costs))
    ok = costs <= costs[best] + float(problem.noise) ** 2
    lo = best
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = best
    while hi < len(ok) - 1 and ok[hi + 1]:
        hi += 1
    sigma = max(0.5 * (logs[hi] - logs[lo]), logs[1] - logs[0])
    bounded = lo > 0 and hi < len(ok) - 1
    cov = np.array(out["covariance"], float)
    cov[-1, :] = cov[:, -1] = 0.0  # log_shadow, the last leaf of SourceParams
    steps = 0
    if bounded:
        held = dataclasses.replace(problem, hold_shadow=True)
        flat = lambda v: np.asarray(jax.flatten_util.ravel_pytree(v)[0])  # noqa: E731
        for _ in range(3):
            sides = [_source_solve(_with_shadow(out["value"], centre + d), origin, held, *tight)
                     for d in (-sigma, sigma)]
            steps += sum(int(t["steps"]) for t in sides)
            rise = min(float(t["cost"]) for t in sides) - float(out["cost"])
            if rise >= float(problem.noise) ** 2 or sigma > SHADOW_TOLD:
                break
            sigma *= 2
        slope = (flat(sides[1]["value"]) - flat(sides[0]["value"])) / (2 * sigma)
        slope[-1] = 1.0
        cov = cov + sigma**2 * np.outer(slope, slope)
        bounded = sigma < SHADOW_TOLD
    if not bounded:
        cov[-1, :] = cov[:, -1] = 0.0
    unravel = jax.flatten_util.ravel_pytree(out["value"])[1]
    sigma_tree = unravel(jnp.asarray(np.sqrt(np.clip(np.diag(cov), 0, None))))
    return bool(bounded), dict(out, covariance=cov, sigma=sigma_tree), steps
