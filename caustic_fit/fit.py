"""Fitting the caustic model to ridge points: residuals, solver, multi-start, uncertainty.

The data are ridge points in the cavity frame (the outline's plane map applied to the
bias-corrected ridge positions of ``caustic_fit.ridges``: the caustic bias is corrected
in the extraction, so the model here is the envelope itself).

Residuals (``residuals``): for each ridge point, its signed distance to the nearest drawn
model caustic of any bounce, the nearest sample refined by one Gauss-Newton step along
the model curve (so the distance is differentiable in every parameter and not snapped to
a sample), through a Cauchy transform. A coverage term makes a model caustic where the
photo shows nothing cost something (each drawn model sample should have a ridge point
near it; a dead zone of 3 noise widths keeps it from pulling on a good fit, and it is
kept out of the covariance: counted as data it biased q and made its sigma too small).
Small corrections of the outline's frame (shift, rotation, log scale) are fitted with
priors weighted by the measured residual scale; the rotation is held for a circle,
where it is the source azimuth again.

Solver: the start grid over (from_angle, inverse_distance) is scored in one vmapped
batch on a few hundred of the points, then again on local grids about the best;
Levenberg-Marquardt (optimistix, ``throw=False``, the result checked) then runs from the
best distinct starts, one compiled solve (``_source_core``, its trace kept across
processes by ``caustic_fit.persistent``) reused for every start and for the second pass
that reweights the priors. Uncertainty: s^2 (J^T J)^-1 from the Jacobian of
the point and prior rows at the optimum, s^2 the robust residual variance;
``benchmarks/bench_fit_uncertainty.py`` (model points) and ``bench_fit_sigma.py`` (renders,
with the correlation factor of ``correlation_factor``) check it against the spread over noise
realisations.

``caustic_fit.cavity_fit`` fits the wall's shape (ellipse axes, or Fourier coefficients)
jointly over several photos of one wall, each with its own source and frame.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from caustic_fit.caustic import caustics, theta_grid
from caustic_fit.cavity import Circle
from caustic_fit.numerics import dot, perp, safe_div, safe_sqrt
from caustic_fit.persistent import persistent
from caustic_fit.source import Source

# Frame flags (shift x, shift y, rotation, log scale): 1 free, 0 held.
FRAME_FREE = (1.0, 1.0, 1.0, 1.0)


class SourceParams(eqx.Module):
    """The unknowns of one photo: the source and a frame correction.

    Attributes (radians; lengths in the cavity unit):
        from_angle: () azimuth the light comes from, seen from the wall's centre.
        inverse_distance: () R / |S - c| (0 parallel light, 1 on the wall, > 1 inside).
        shift: (2,) where the model's origin lies in the data's frame.
        rotation: () rotation of the model in the data's frame.
        log_scale: () log of the model's scale in the data's frame.
    """

    from_angle: jax.Array
    inverse_distance: jax.Array
    shift: jax.Array
    rotation: jax.Array
    log_scale: jax.Array

    def source(self, wall):
        return Source.polar(self.from_angle, self.inverse_distance, wall)

    def frame(self, free):
        """(shift (2,), rotation, log_scale) with the held ones set to 0."""
        return self.shift * free[:2], self.rotation * free[2], self.log_scale * free[3]

    def to_data_frame(self, points, free):
        """Model points (..., 2) where the corrected frame puts them among the data.

        Distances are measured there, in the data's frame: measured in the model's frame
        a larger scale would shrink every residual and the fit would run away with it.
        """
        shift, angle, log_scale = self.frame(free)
        c, s = jnp.cos(angle), jnp.sin(angle)
        q = points * jnp.exp(log_scale)
        return jnp.stack([c * q[..., 0] - s * q[..., 1], s * q[..., 0] + c * q[..., 1]], -1) + shift


class FitProblem(eqx.Module):
    """Everything but the unknowns: the data and the settings (static where they must be).

    Attributes:
        wall: the wall (held here; ``fit_cavity`` passes its own).
        points: (P, 2) ridge points, cavity frame.
        weight: (P,) 1 for a point, 0 for padding (photos of a joint fit are stacked).
        theta1: (M,) first-hit grid of the model curves.
        robust_scale: c of the Cauchy loss, length units.
        coverage_weight: weight of the coverage residuals.
        frame_sigma: (3,) prior sigma of the frame correction: shift (length), rotation
            (rad), log scale; it keeps the correction small, as the outline is measured.
        noise: the data's residual scale (length), by which the prior rows are weighted
            so that s^2 (J^T J)^-1 gives them their own variance.
        frame_free: (4,) FRAME_FREE flags (a circle holds the rotation).
        bounces: number of bounces in the model (static).
    """

    wall: eqx.Module
    points: jax.Array
    weight: jax.Array
    theta1: jax.Array
    robust_scale: jax.Array
    coverage_weight: jax.Array
    frame_sigma: jax.Array
    noise: jax.Array
    frame_free: jax.Array
    bounces: int = eqx.field(static=True)


def cauchy(r, c):
    """sign(r) c sqrt(log(1 + (r/c)^2)): least squares on it is the Cauchy loss."""
    return jnp.sign(r) * c * safe_sqrt(jnp.log1p((r / c) ** 2))


def _curve(params, problem, wall, theta1):
    """The model caustics on ``theta1``, their points moved into the data's frame."""
    model = caustics(wall, params.source(wall), theta1, problem.bounces)
    return eqx.tree_at(lambda c: c.points, model,
                       params.to_data_frame(model.points, problem.frame_free))


def distances(params, problem, wall=None, euclid=0.0):
    """Signed distances (P,) of the ridge points to the nearest drawn model caustic, and the
    coverage gaps (N M,): for each drawn model sample, how far its nearest ridge point is
    beyond the dead zone of 3 noise widths (0 where it is not drawn).

    The distance is the projection on the model curve's normal at the refined foot point;
    with ``euclid`` 1 (a traced 0/1 is allowed) it is unsigned and Euclidean instead: to
    the refined point or the nearest sample, whichever is nearer. Where the model is far
    off, points lie near its cusps and the ends of its drawn runs, where the normal turns
    with the slightest change of the parameters and the projection jumps (on model points
    of a Fourier wall: 0.1 to 2 mm for 1e-4 mm in a coefficient, and LM stopped where it
    started); the Euclidean distance is continuous there, but misses the foot along the
    curve by a little, which the projection does not feel (near the fit it is the less
    precise: 0.033% of R against 0.007%). ``caustic_fit.cavity_fit`` uses it while the
    wall is far off; Gauss-Newton on |d| is Gauss-Newton on d, so the two agree near the fit.
    """
    wall = problem.wall if wall is None else wall
    points = problem.points
    model = _curve(params, problem, wall, problem.theta1)
    n, m = model.drawn.shape
    samples = jax.lax.stop_gradient(model.points).reshape(-1, 2)
    drawn = model.drawn.reshape(-1)
    # One (P, S) table of squared distances serves both nearest searches (point to curve
    # and, for the coverage term, curve to point); written per component, it is fused
    # with the two argmins rather than stored as a (P, S, 2) array (3-4x faster).
    gap2 = ((points[:, :1] - samples[None, :, 0]) ** 2 + (points[:, 1:] - samples[None, :, 1]) ** 2
            + jnp.where(drawn, 0.0, jnp.inf)[None] + jnp.where(problem.weight > 0, 0.0, jnp.inf)[:, None])
    nearest = jnp.argmin(gap2, axis=1)
    closest = jnp.argmin(gap2, axis=0)
    k, j = nearest // m, nearest % m
    # The tangent from the neighbouring samples of the same bounce (one-sided at the ends
    # of a drawn run); held fixed: it only chooses the foot point and the normal.
    step = 2 * jnp.pi / m
    grid = samples.reshape(n, m, 2)
    ok = model.drawn
    ahead, behind = (j + 1) % m, (j - 1) % m
    fwd = jnp.where(ok[k, ahead][:, None], grid[k, ahead], grid[k, j])
    bwd = jnp.where(ok[k, behind][:, None], grid[k, behind], grid[k, j])
    span = (ok[k, ahead].astype(float) + ok[k, behind]) * step
    tangent = safe_div(fwd - bwd, span[:, None])
    foot = grid[k, j]
    dtheta = safe_div(dot(points - foot, tangent), dot(tangent, tangent))
    theta_star = jax.lax.stop_gradient(problem.theta1[j] + jnp.clip(dtheta, -step, step))
    exact = _curve(params, problem, wall, theta_star)
    rows = jnp.arange(points.shape[0])
    refined = exact.points[k, rows]
    use = exact.drawn[k, rows]
    normal = jax.lax.stop_gradient(perp(tangent))
    normal = safe_div(normal, jnp.sqrt(dot(normal, normal))[:, None])
    base = jnp.where(use[:, None], refined, model.points[k, j])
    distance = dot(points - base, normal)
    if not (isinstance(euclid, float) and euclid == 0.0):
        # The nearer of the refined point and the sample: a step that overshoots (a cusp,
        # where the tangent vanishes) never lengthens the distance.
        sample = model.points[k, j]
        d2 = jnp.minimum(dot(points - base, points - base), dot(points - sample, points - sample))
        distance = euclid * safe_sqrt(d2) + (1 - euclid) * distance
    distance = jnp.where(jnp.any(drawn), distance, 10 * problem.robust_scale)
    gap = safe_sqrt(jnp.sum((model.points.reshape(-1, 2) - points[closest]) ** 2, axis=-1))
    coverage = jnp.where(drawn, jnp.maximum(gap - 3 * problem.noise, 0.0), 0.0)
    return distance * problem.weight, coverage


def prior_rows(params, problem):
    """(4,) prior residuals of the frame correction, in units of the data's noise."""
    shift, rotation, log_scale = params.frame(problem.frame_free)
    frame = jnp.concatenate([shift, rotation[None], log_scale[None]])
    return problem.noise * frame / problem.frame_sigma[jnp.array([0, 0, 1, 2])]


def residuals(params, problem, wall=None, euclid=0.0):
    """Robust residuals: P point distances, N M coverage gaps, 4 frame priors (``euclid``
    as in ``distances``)."""
    distance, coverage = distances(params, problem, wall, euclid)
    c = problem.robust_scale
    return jnp.concatenate([cauchy(distance, c),
                            jnp.sqrt(problem.coverage_weight) * cauchy(coverage, c),
                            prior_rows(params, problem)])


def data_rows(params, problem, wall=None, euclid=0.0):
    """The rows that are data (points and priors; not the coverage penalty)."""
    distance, _ = distances(params, problem, wall, euclid)
    return jnp.concatenate([cauchy(distance, problem.robust_scale), prior_rows(params, problem)])


@eqx.filter_jit
def _cost(y, problem, fn):
    return jnp.sum(fn(y, problem) ** 2)


@eqx.filter_jit
def _noise(params, problem):
    """The robust residual scale of the points (length units)."""
    r = cauchy(distances(params, problem)[0], problem.robust_scale)
    return jnp.sqrt(jnp.sum(r**2) / jnp.sum(problem.weight))


@persistent
def _start_costs(starts, problem):
    return jax.vmap(lambda y: jnp.sum(residuals(y, problem) ** 2))(starts)


@eqx.filter_jit
def _solve(y0, problem, fn, rtol, atol, max_steps):
    """One Levenberg-Marquardt solve; compiled once per problem shape and reused."""
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(fn, solver, y0, problem, max_steps=max_steps, throw=False)
    cost = jnp.sum(fn(sol.value, problem) ** 2)
    return sol.value, sol.result, cost, sol.stats["num_steps"]


@eqx.filter_jit
def _sigma(params, problem, rows, points):
    """Standard deviations (a pytree like ``params``; 0 where held) from the covariance
    s^2 (J^T J)^-1 of the data rows, s^2 the robust residual variance over ``points``
    data points less the free parameters; and the covariance itself, in the order of
    ``jax.flatten_util.ravel_pytree(params)``."""
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    jac = jax.jacfwd(lambda v: rows(unravel(v), problem))(flat)
    r = rows(params, problem)
    free = jnp.sum(jnp.any(jac != 0, axis=0))
    s2 = jnp.sum(r**2) / jnp.maximum(points - free, 1.0)
    cov = s2 * jnp.linalg.pinv(jac.T @ jac)
    return unravel(jnp.sqrt(jnp.clip(jnp.diag(cov), 0.0))), cov


@persistent
def _source_core(y0, origin, problem, rtol, atol, max_steps):
    """One LM solve of ``residuals`` from ``y0`` and what the source fit reads at its end,
    in one compiled function that the loose solves and the polish share; its trace is
    kept across processes (``caustic_fit.persistent``), so the leaves of the pytrees
    go out as lists."""
    leaves = jax.tree_util.tree_leaves
    value, result, cost, steps = _solve(y0, problem, residuals, rtol, atol, max_steps)
    sigma, cov = _sigma(value, problem, data_rows, jnp.sum(problem.weight))
    return {"value": leaves(value), "result": leaves(result), "steps": steps, "cost": cost,
            "origin_cost": jnp.sum(residuals(origin, problem) ** 2),
            "noise": _noise(value, problem), "sigma": leaves(sigma), "covariance": cov,
            "distances": distances(value, problem)[0]}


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


def _verdict(result, final, start_cost, tree):
    """(converged, message) of a solve: the solver's result, a finite end (cost and every
    leaf of ``tree``), and a cost that ended at or below the start's."""
    if result != optx.RESULTS.successful:
        return False, optx.RESULTS[result]
    if not (np.isfinite(final) and all(np.all(np.isfinite(np.asarray(v)))
                                       for v in jax.tree_util.tree_leaves(tree))):
        return False, "the fit ended with a non-finite value"
    if final > start_cost:
        return False, "the fit ended above its starting cost"
    return True, ""


def start_grid(azimuths=24, inverse_distances=(0.0, 0.4, 0.8, 1.25, 1.7, 2.4, 3.5, 6.0)):
    """A batched SourceParams over the (from_angle, inverse_distance) grid."""
    a = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    aa, qq = np.meshgrid(a, np.asarray(inverse_distances, float), indexing="ij")
    n = aa.size
    # numpy leaves: taking one start is then no jax operation of its own (nor a compile)
    return SourceParams(aa.ravel(), qq.ravel(), np.zeros((n, 2)), np.zeros(n), np.zeros(n))


def _take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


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
    qs = np.unique(q)
    da = 2 * np.pi / max(len(np.unique(a.round(12))), 1)
    n, per = len(a), len(a) // len(picks)
    na = max(2, int(round(np.sqrt(2 * per))))
    nq = max(1, per // na)
    out_a, out_q = [], []
    for i in picks:
        j = int(np.searchsorted(qs, q[i]))
        lo = (qs[j - 1] + q[i]) / 2 if j > 0 else q[i] - (qs[min(j + 1, len(qs) - 1)] - q[i]) / 2
        hi = (qs[j + 1] + q[i]) / 2 if j + 1 < len(qs) else q[i] + (q[i] - lo)
        aa, qq = np.meshgrid(a[i] + da * (np.arange(na) + 0.5 - na / 2) / na,
                             np.linspace(lo, hi, nq + 2)[1:-1] if nq > 1 else [q[i]],
                             indexing="ij")
        out_a.append(aa.ravel())
        out_q.append(qq.ravel())
    fa, fq = np.concatenate(out_a), np.concatenate(out_q)
    fill = n - len(fa)  # the rest of the batch: the picks themselves again
    fa = np.concatenate([fa, np.resize(a[picks], fill)])
    fq = np.concatenate([fq, np.resize(q[picks], fill)])
    return SourceParams(fa, fq, np.zeros((n, 2)), np.zeros(n), np.zeros(n))


def normalized(params):
    """The same source with from_angle in (-pi, pi].

    inverse_distance is left as fitted, negative too: q < 0 is light converging toward a
    point, continuous through q = 0 with parallel light from the same azimuth (see
    ``caustic_fit.source``). Folding it to (from_angle + pi, -q), the same homogeneous
    point, would reverse the light: a sun fitted at q = -0.001 came out 180 degrees off.
    """
    a = float(np.angle(np.exp(1j * float(params.from_angle))))
    return eqx.tree_at(lambda p: p.from_angle, params, jnp.asarray(a))


def make_problem(points, wall, bounces, samples=720, robust_scale=None, coverage_weight=0.05,
                 frame_sigma=(0.005, 0.005, 0.005), frame_free=None, noise=None):
    """A ``FitProblem`` for ridge points (P, 2) in the cavity frame.

    ``robust_scale`` defaults to 1% of the mean radius; ``frame_sigma`` is (shift / mean
    radius, rotation in rad, log scale); a circle's frame rotation is held.
    """
    points = np.asarray(points, float).reshape(-1, 2)
    weight = np.ones(len(points))
    # Padded (weight 0) to a size of 256 2^k, so that photos with different numbers of
    # ridge points share a few compiled solvers instead of compiling one each (~20 s).
    size = 256
    while size < len(points):
        size *= 2
    if len(points):
        pad = size - len(points)
        points = np.concatenate([points, np.repeat(points[:1], pad, 0)])
        weight = np.concatenate([weight, np.zeros(pad)])
    radius = float(wall.mean_radius())
    scale = 0.01 * radius if robust_scale is None else float(robust_scale)
    sigma = np.asarray(frame_sigma, float) * np.array([radius, 1.0, 1.0])
    free = np.array(FRAME_FREE if frame_free is None else frame_free, float)
    if isinstance(wall, Circle):
        free[2] = 0.0
    return FitProblem(wall, jnp.asarray(points), jnp.asarray(weight),
                      jnp.asarray(theta_grid(samples)), jnp.asarray(scale),
                      jnp.asarray(float(coverage_weight)), jnp.asarray(sigma),
                      jnp.asarray(scale if noise is None else float(noise)), jnp.asarray(free),
                      int(bounces))


def fit_source(points, wall, bounces=1, samples=720, robust_scale=None, coverage_weight=0.05,
               frame_sigma=(0.005, 0.005, 0.005), starts=None, keep=3, score_scale=0.05,
               score_coverage=1.0, score_points=256, rtol=1e-6, atol=1e-8, max_steps=200):
    """Estimate the source (and a frame correction) from ridge points.

    Arguments:
        points: (P, 2) ridge points in the cavity frame, length units.
        wall: the wall (held fixed).
        bounces: bounces in the model.
        samples: first-hit grid size of the model curves.
        robust_scale: Cauchy scale, length units (default 1% of the mean radius).
        coverage_weight: weight of the coverage residuals against the point residuals.
        frame_sigma: prior sigma of the frame correction, as fractions: shift / mean
            radius, rotation (rad), log scale. A circle's rotation is held at 0.
        starts: a batched SourceParams (default ``start_grid()``), scored in one batch
            on ``score_points`` of the points (evenly thinned) with the Cauchy scale
            ``score_scale`` (fraction of the mean radius) and the coverage weight
            ``score_coverage``; LM runs from the ``keep`` best that differ from each other.
        rtol, atol, max_steps: LM settings (the nearest-point assignment changes in
            jumps, so the last digits come slowly).

    Returns:
        dict with "params" (best SourceParams, see ``normalized``), "sigma"
        (SourceParams of standard deviations; 0 where held), "converged", "message",
        "cost", "start_cost" (both with the final prior weights), "alternatives" (other
        solved starts within 1% of the best cost whose source differs), "steps",
        "noise" (the robust residual scale, length units), "covariance" (in the order of
        ``ravel_pytree(params)``), "distances" ((P,) signed distances of the points to the
        fitted caustics, length units), "problem". A fit that does not converge is
        reported with converged False and the solver's message, never raised.
    """
    points = np.asarray(points, float).reshape(-1, 2)
    problem = make_problem(points, wall, bounces, samples, robust_scale, coverage_weight,
                           frame_sigma)
    starts = start_grid() if starts is None else starts
    # The starts are scored with a wider robust scale and the coverage counted in full (a
    # symmetric chamfer cost): with the fit's own narrow scale every point of a wrong
    # start saturates the loss and the ranking says little about the basin. A few hundred
    # points rank the basins as well as all of them, at a fraction of the cost.
    radius = float(wall.mean_radius())
    few = points[np.linspace(0, len(points) - 1, min(len(points), score_points)).round()
                 .astype(int)] if len(points) else points
    scoring = make_problem(few, wall, bounces, samples, score_scale * radius, score_coverage,
                           frame_sigma, noise=0.003 * radius)
    score = np.asarray(_start_costs(starts, scoring))
    order = np.argsort(np.where(np.isfinite(score), score, np.inf))
    # A second round on local grids about twice as many candidates (the same batch size,
    # so the same compiled scorer): it ranks the basins better than the grid's spacing
    # lets the first round do, and the LM starts nearer their minima.
    local = _local_grids(starts, _distinct(starts, order, 2 * keep))
    score = np.asarray(_start_costs(local, scoring))
    starts = local
    order = np.argsort(np.where(np.isfinite(score), score, np.inf))
    chosen = _distinct(starts, order, keep)
    # The starts are solved loosely (their basins are told apart long before the last
    # digits), then the best is polished; the tolerances are traced, so one compiled
    # solver serves both.
    loose = (jnp.asarray(max(rtol, 1e-3)), jnp.asarray(max(atol, 1e-5)), max_steps)
    solved = [_source_solve(_take(starts, i), _take(starts, i), problem, *loose)
              for i in chosen]
    cost = np.array([float(s["cost"]) if np.isfinite(float(s["cost"])) else np.inf
                     for s in solved])
    best = int(np.argmin(cost))
    first = solved[best]
    # Second pass: the priors weighted by the residual scale the data show.
    noise = max(float(first["noise"]), 1e-9 * radius)
    problem = eqx.tree_at(lambda p: p.noise, problem, jnp.asarray(noise))
    out = _source_solve(first["value"], _take(starts, chosen[best]), problem,
                        jnp.asarray(rtol), jnp.asarray(atol), max_steps)
    params, sigma, final = out["value"], out["sigma"], float(out["cost"])
    failed = first["result"] if first["result"] != optx.RESULTS.successful else out["result"]
    converged, message = _verdict(failed, final, float(out["origin_cost"]), (params, sigma))
    q, sq = float(params.inverse_distance), float(sigma.inverse_distance)
    if converged and q < -3 * sq:
        # No lamp or sun sends converging light; within its sigma of 0 it is parallel light.
        converged, message = False, (f"the fitted light converges (inverse_distance {q:.4f} "
                                     f"+- {sq:.4f} < 0): no lamp or sun fits the ridges")
    close = [normalized(solved[i]["value"]) for i in range(len(solved)) if i != best
             and cost[i] <= 1.01 * cost[best]
             and abs(float(solved[i]["value"].inverse_distance - params.inverse_distance)) > 0.02]
    return {
        "params": normalized(params),
        "sigma": sigma,
        "converged": converged,
        "message": message,
        "cost": final,
        "start_cost": float(out["origin_cost"]),
        "alternatives": close,
        "steps": int(first["steps"]) + int(out["steps"]),
        "noise": noise,
        "covariance": np.asarray(out["covariance"]),
        "distances": np.asarray(out["distances"])[: len(points)],
        "problem": problem,
    }


def correlation_factor(residuals, max_lag=30):
    """Variance inflation 1 + 2 sum_k rho_k of residuals in their order along the ridges.

    Ridge points are spaced about a pixel apart while the noise that moves them is blurred
    over the PSF and the extractor's scale, so neighbours move together and the
    covariance of independent rows is too small by about this factor (the sum stops at
    the first lag whose autocorrelation is not positive). Returns a float >= 1.
    """
    r = np.asarray(residuals, float)
    r = r[np.isfinite(r)] - np.median(r[np.isfinite(r)]) if r.size else r
    if r.size < 4 * max_lag:
        return 1.0
    var = float(np.mean(r * r))
    if var <= 0:
        return 1.0
    tau = 1.0
    for k in range(1, max_lag + 1):
        rho = float(np.mean(r[k:] * r[:-k])) / var
        if rho <= 0:
            break
        tau += 2 * rho
    return tau
