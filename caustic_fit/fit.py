"""Fitting the caustic model to ridge points: residuals, solver, multi-start, uncertainty.

Status: a prototype for issue 5, not used by the command; tests/test_fit.py recovers two
known sources within 4 reported sigmas. Checked at the model level only
(ridge points sampled from a circle's own first-bounce caustic, R = 300,
Gaussian noise 0.3, 600 points): ``benchmarks/bench_fit_uncertainty.py`` prints, over 30
noise realisations at (from, q) = (-1, 0.5), a spread of 1.5e-4 rad and 2.1e-3 against
mean reported sigmas of 1.4e-4 and 2.4e-3 (ratios 1.11 and 0.87), 2.2 s per warm fit and
about 20 s for the first (compilation). What it took: the frame rotation is held at 0
for circles (there it is the source azimuth again); the frame priors are weighted by the
measured residual scale; the coverage term has a dead zone of 3 noise widths and is kept
out of the covariance (counted as data it biased q and made its sigma too small). Not done: renders and real ridge
points, q >= 0, bounces > 1, fit-cavity, reflectivity, the commands.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from caustic_fit.caustic import caustics, theta_grid
from caustic_fit.numerics import dot, perp, safe_div, safe_sqrt
from caustic_fit.source import Source


class SourceParams(eqx.Module):
    """The unknowns of a source fit (radians; lengths in the cavity unit)."""

    from_angle: jax.Array
    inverse_distance: jax.Array
    shift: jax.Array
    rotation: jax.Array
    log_scale: jax.Array

    def source(self, wall):
        return Source.polar(self.from_angle, self.inverse_distance, wall)

    def to_data_frame(self, points, rotation_free=1.0):
        """Model points (..., 2) where the corrected frame puts them among the data.

        Distances are measured there, in the data's frame: measured in the model's frame
        a larger scale would shrink every residual and the fit would run away with it.
        ``rotation_free`` = 0 holds the rotation at 0 (a circle: it is the azimuth again).
        """
        angle = self.rotation * rotation_free
        c, s = jnp.cos(angle), jnp.sin(angle)
        q = points * jnp.exp(self.log_scale)
        return jnp.stack([c * q[..., 0] - s * q[..., 1], s * q[..., 0] + c * q[..., 1]], -1) + self.shift


class FitProblem(eqx.Module):
    """Everything but the unknowns: the data and the settings (static where they must be).

    Attributes:
        wall: the wall (not fitted here).
        points: (P, 2) ridge points, cavity frame.
        theta1: (M,) first-hit grid of the model curves.
        robust_scale: c of the Cauchy loss, length units.
        coverage_weight: weight of the coverage residuals.
        frame_sigma: (3,) prior sigma of the frame correction: shift (length), rotation
            (rad), log scale; it keeps the correction small, as the outline is measured.
        noise: the data's residual scale (length), by which the prior rows are weighted
            so that s^2 (J^T J)^-1 gives them their own variance.
        rotation_free: 1.0, or 0.0 to hold the frame rotation (a circular wall).
        bounces: number of bounces in the model (static).
    """

    wall: eqx.Module
    points: jax.Array
    theta1: jax.Array
    robust_scale: jax.Array
    coverage_weight: jax.Array
    frame_sigma: jax.Array
    noise: jax.Array
    rotation_free: jax.Array
    bounces: int = eqx.field(static=True)


def cauchy(r, c):
    """sign(r) c sqrt(log(1 + (r/c)^2)): least squares on it is the Cauchy loss."""
    return jnp.sign(r) * c * safe_sqrt(jnp.log1p((r / c) ** 2))


def _curve(params, problem, theta1):
    """The model caustics on ``theta1``, their points moved into the data's frame."""
    model = caustics(problem.wall, params.source(problem.wall), theta1, problem.bounces)
    return eqx.tree_at(lambda c: c.points, model,
                       params.to_data_frame(model.points, problem.rotation_free))


def residuals(params, problem):
    """Robust residuals: P point-to-curve distances, N M coverage distances, 4 priors."""
    points = problem.points
    model = _curve(params, problem, problem.theta1)
    n, m = model.drawn.shape
    samples = jax.lax.stop_gradient(model.points).reshape(-1, 2)
    drawn = model.drawn.reshape(-1)
    gap2 = jnp.sum((points[:, None, :] - samples[None]) ** 2, axis=-1)
    gap2 = jnp.where(drawn[None], gap2, jnp.inf)
    nearest = jnp.argmin(gap2, axis=1)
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
    exact = _curve(params, problem, theta_star)
    rows = jnp.arange(points.shape[0])
    refined = exact.points[k, rows]
    use = exact.drawn[k, rows]
    normal = jax.lax.stop_gradient(perp(tangent))
    normal = safe_div(normal, jnp.sqrt(dot(normal, normal))[:, None])
    base = jnp.where(use[:, None], refined, model.points[k, j])
    distance = dot(points - base, normal)
    has_curve = jnp.any(drawn)
    distance = jnp.where(has_curve, distance, 10 * problem.robust_scale)
    # Coverage: each drawn model sample should have a ridge point near it.
    closest = jnp.argmin(jnp.sum((samples[:, None] - points[None]) ** 2, axis=-1), axis=1)
    gap = safe_sqrt(jnp.sum((model.points.reshape(-1, 2) - points[closest]) ** 2, axis=-1))
    # A dead zone of 3 noise widths: a model curve the data cover costs nothing, so the
    # term only stops a caustic from running where the photo shows none, without pulling
    # on (or claiming information about) a good fit.
    coverage = jnp.where(drawn, jnp.maximum(gap - 3 * problem.noise, 0.0), 0.0)
    c = problem.robust_scale
    frame = jnp.concatenate([params.shift, (params.rotation * problem.rotation_free)[None],
                             params.log_scale[None]])
    prior = problem.noise * frame / problem.frame_sigma[jnp.array([0, 0, 1, 2])]
    return jnp.concatenate([cauchy(distance, c),
                            jnp.sqrt(problem.coverage_weight) * cauchy(coverage, c), prior])


def _solve_one(y0, problem, rtol, atol, max_steps):
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(residuals, solver, y0, problem, max_steps=max_steps, throw=False)
    r = residuals(sol.value, problem)
    return sol.value, sol.result == optx.RESULTS.successful, jnp.sum(r**2), sol.stats["num_steps"]


@eqx.filter_jit
def solve_starts(starts, problem, rtol=1e-8, atol=1e-10, max_steps=100):
    """Solve from each start (a batched SourceParams) at once; vmapped LM.

    Returns (params, converged, cost, steps), each batched over the starts.
    """
    return jax.vmap(_solve_one, in_axes=(0, None, None, None, None))(
        starts, problem, rtol, atol, max_steps
    )


def start_grid(azimuths=12, inverse_distances=(0.0, 0.5, 1.3, 3.0)):
    """A batched SourceParams over the (from_angle, inverse_distance) grid."""
    a = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    aa, qq = np.meshgrid(a, np.asarray(inverse_distances, float), indexing="ij")
    n = aa.size
    return SourceParams(jnp.asarray(aa.ravel()), jnp.asarray(qq.ravel()), jnp.zeros((n, 2)),
                        jnp.zeros(n), jnp.zeros(n))


def covariance(params, problem):
    """(J^T J)^-1 s^2 at ``params``, s^2 the robust residual variance; and its order.

    Returns (cov (p, p), names): the parameters in the order of ``names``.
    """
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    p = problem.points.shape[0]
    # The point rows and the prior rows: the coverage rows are a penalty, not data.
    rows = lambda v: (lambda r: jnp.concatenate([r[:p], r[-4:]]))(residuals(unravel(v), problem))
    jac = jax.jacfwd(rows)(flat)
    r = residuals(params, problem)[:p]
    dof = jnp.maximum(p - flat.size, 1)
    s2 = jnp.sum(r**2) / dof
    return s2 * jnp.linalg.pinv(jac.T @ jac)


def fit_source(points, wall, bounces=1, samples=720, robust_scale=None, coverage_weight=0.05,
               frame_sigma=(0.005, 0.005, 0.005), starts=None, keep=3, rtol=1e-8, atol=1e-10,
               max_steps=300):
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
        starts: a batched SourceParams (default ``start_grid()``); the ``keep`` with the
            lowest starting cost are solved.
        max_steps: LM step limit per stage (the nearest-point assignment changes in
            jumps, so the last digits come slowly: 100 steps were seen to be too few).

    Returns:
        dict with "params" (best SourceParams), "sigma" (SourceParams of standard
        deviations; 0 for a parameter held fixed), "converged", "cost", "start_cost",
        "alternatives" (other solved starts within 1% of the best cost whose source
        differs), "steps". A fit that did not converge is reported with converged False,
        never raised.
    """
    from caustic_fit.cavity import Circle

    points = jnp.asarray(points, float)
    radius = float(wall.mean_radius())
    scale = 0.01 * radius if robust_scale is None else float(robust_scale)
    sigma = np.asarray(frame_sigma, float) * np.array([radius, 1.0, 1.0])
    problem = FitProblem(wall, points, jnp.asarray(theta_grid(samples)), jnp.asarray(scale),
                         jnp.asarray(float(coverage_weight)), jnp.asarray(sigma),
                         jnp.asarray(scale), jnp.asarray(0.0 if isinstance(wall, Circle) else 1.0),
                         int(bounces))
    starts = start_grid() if starts is None else starts
    start_cost = np.asarray(_start_costs(starts, problem))
    chosen = np.argsort(np.where(np.isfinite(start_cost), start_cost, np.inf))[:keep]
    starts = jax.tree_util.tree_map(lambda a: a[chosen], starts)
    values, ok, cost, steps = solve_starts(starts, problem, rtol, atol, max_steps)
    cost = np.where(np.isfinite(np.asarray(cost)), np.asarray(cost), np.inf)
    best = int(np.argmin(cost))
    params = jax.tree_util.tree_map(lambda a: a[best], values)
    # Second stage: weight the priors by the residual scale the data show, and polish.
    r = np.asarray(residuals(params, problem))[: points.shape[0]]
    noise = max(float(np.sqrt(np.mean(r**2))), 1e-12 * radius)
    problem = eqx.tree_at(lambda p: p.noise, problem, jnp.asarray(noise))
    values2, ok2, cost2, steps2 = solve_starts(
        jax.tree_util.tree_map(lambda a: a[None], params), problem, rtol, atol, max_steps)
    params = jax.tree_util.tree_map(lambda a: a[0], values2)
    cov = covariance(params, problem)
    sigma_flat = jnp.sqrt(jnp.clip(jnp.diag(cov), 0.0))
    _, unravel = jax.flatten_util.ravel_pytree(params)
    close = [i for i in range(cost.size) if i != best and cost[i] <= 1.01 * cost[best]
             and abs(float(values.inverse_distance[i] - params.inverse_distance)) > 0.02]
    final = float(cost2[0])
    first = float(start_cost[chosen[best]])
    return {
        "params": params,
        "sigma": unravel(sigma_flat),
        "converged": bool(ok[best]) and bool(ok2[0]) and np.isfinite(final),
        "cost": final,
        "start_cost": first,
        "alternatives": [jax.tree_util.tree_map(lambda a: a[i], values) for i in close],
        "steps": int(steps[best]) + int(steps2[0]),
        "noise": noise,
    }


@eqx.filter_jit
def _start_costs(starts, problem):
    return jax.vmap(lambda y: jnp.sum(residuals(y, problem) ** 2))(starts)
