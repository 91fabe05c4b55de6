"""Fitting the caustic model to ridge points: residuals, solver, multi-start, uncertainty.

Status: a prototype for issue 5, not used by the command and not yet tested. Known
problems, measured on ridge points sampled from a circle's caustic (R = 300, noise
0.3): the frame rotation and the source azimuth are one degree of freedom for a circle
(the fit traded 0.013 rad between them, and the reported sigma, 0.0002, ignores it);
12 starts take 50 s on 2 cores, and LM stopped at its 100-step limit.

The data are ridge points in the cavity frame (from the ridge extractor, bias already
corrected). The parameters of a source fit are the source as (from_angle,
inverse_distance), which covers lamps inside and outside the wall and parallel light
continuously, and a small similarity correction of the frame the points were mapped
with (shift, rotation, log of the scale), because the outline that defined that frame is
itself a measurement.

Residuals, for each ridge point p: its signed distance to the nearest drawn model
caustic of any bounce, measured along the model curve's normal at the foot point. The
foot is the nearest model sample refined by one Gauss-Newton step along the curve and
re-evaluated exactly (not snapped to a sample). The foot's position and the normal are
held fixed under differentiation (the envelope theorem makes that the exact gradient of
the distance). Then, so that a model caustic lying where the photo shows nothing costs
something, for each drawn model sample its distance to the nearest ridge point. Both go
through a Cauchy loss, by transforming the residuals (optimistix has no robust loss):
r -> sign(r) c sqrt(log(1 + (r / c)^2)), whose square is the Cauchy cost.

The solver is optimistix's Levenberg-Marquardt with throw=False and the result checked;
a grid of starts over (from_angle, inverse_distance) is solved in one vmapped call and
the best robust cost wins. The covariance is (J^T J)^-1 scaled by the robust residual
variance at the optimum.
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

    @classmethod
    def start(cls, from_angle, inverse_distance):
        z = jnp.zeros(())
        return cls(jnp.asarray(from_angle, float), jnp.asarray(inverse_distance, float),
                   jnp.zeros(2), z, z)

    def source(self, wall):
        return Source.polar(self.from_angle, self.inverse_distance, wall)

    def to_data_frame(self, points):
        """Model points (..., 2) where the corrected frame puts them among the data.

        Distances are measured there, in the data's frame: measured in the model's frame
        a larger scale would shrink every residual and the fit would run away with it.
        """
        c, s = jnp.cos(self.rotation), jnp.sin(self.rotation)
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
        bounces: number of bounces in the model (static).
    """

    wall: eqx.Module
    points: jax.Array
    theta1: jax.Array
    robust_scale: jax.Array
    coverage_weight: jax.Array
    frame_sigma: jax.Array
    bounces: int = eqx.field(static=True)


def cauchy(r, c):
    """sign(r) c sqrt(log(1 + (r/c)^2)): least squares on it is the Cauchy loss."""
    return jnp.sign(r) * c * safe_sqrt(jnp.log1p((r / c) ** 2))


def _curve(params, problem, theta1):
    """The model caustics on ``theta1``, their points moved into the data's frame."""
    model = caustics(problem.wall, params.source(problem.wall), theta1, problem.bounces)
    return eqx.tree_at(
        lambda c: c.points, model, params.to_data_frame(model.points))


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
    coverage = jnp.where(drawn, safe_sqrt(jnp.sum((model.points.reshape(-1, 2)
                                                   - points[closest]) ** 2, axis=-1)), 0.0)
    c = problem.robust_scale
    frame = jnp.concatenate([params.shift, params.rotation[None], params.log_scale[None]])
    prior = frame / problem.frame_sigma[jnp.array([0, 0, 1, 2])]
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
    jac = jax.jacfwd(lambda v: residuals(unravel(v), problem))(flat)
    r = residuals(params, problem)
    used = jnp.sum(jnp.any(jac != 0, axis=1))
    dof = jnp.maximum(used - flat.size, 1)
    s2 = jnp.sum(r**2) / dof
    cov = s2 * jnp.linalg.pinv(jac.T @ jac)
    return cov


def fit_source(points, wall, bounces=1, samples=720, robust_scale=None, coverage_weight=0.05,
               frame_sigma=(0.005, 0.005, 0.005), starts=None, rtol=1e-8, atol=1e-10,
               max_steps=100):
    """Estimate the source (and a frame correction) from ridge points.

    Arguments:
        points: (P, 2) ridge points in the cavity frame, length units.
        wall: the wall (held fixed).
        bounces: bounces in the model.
        samples: first-hit grid size of the model curves.
        robust_scale: Cauchy scale, length units (default 1% of the mean radius).
        coverage_weight: weight of the coverage residuals against the point residuals.
        frame_sigma: prior sigma of the frame correction, as fractions: shift / mean
            radius, rotation (rad), log scale.
        starts: a batched SourceParams (default ``start_grid()``).

    Returns:
        dict with "params" (best SourceParams), "sigma" (SourceParams of standard
        deviations), "converged", "cost", "start_cost", "alternatives" (other starts
        within 1% of the best cost whose source differs), "steps".
        A fit that did not converge is reported with converged False, never raised.
    """
    points = jnp.asarray(points, float)
    radius = float(wall.mean_radius())
    scale = 0.01 * radius if robust_scale is None else float(robust_scale)
    sigma = np.asarray(frame_sigma, float) * np.array([radius, 1.0, 1.0])
    problem = FitProblem(wall, points, jnp.asarray(theta_grid(samples)), jnp.asarray(scale),
                         jnp.asarray(float(coverage_weight)), jnp.asarray(sigma), int(bounces))
    starts = start_grid() if starts is None else starts
    start_cost = jax.vmap(lambda y: jnp.sum(residuals(y, problem) ** 2))(starts)
    values, ok, cost, steps = solve_starts(starts, problem, rtol, atol, max_steps)
    cost = np.where(np.isfinite(np.asarray(cost)), np.asarray(cost), np.inf)
    best = int(np.argmin(cost))
    params = jax.tree_util.tree_map(lambda a: a[best], values)
    cov = covariance(params, problem)
    sigma_flat = jnp.sqrt(jnp.clip(jnp.diag(cov), 0.0))
    _, unravel = jax.flatten_util.ravel_pytree(params)
    close = [i for i in range(cost.size) if i != best and cost[i] <= 1.01 * cost[best]
             and abs(float(values.inverse_distance[i] - params.inverse_distance)) > 0.02]
    return {
        "params": params,
        "sigma": unravel(sigma_flat),
        "converged": bool(ok[best]) and np.isfinite(cost[best])
        and cost[best] <= float(start_cost[best]) + 1e-12,
        "cost": float(cost[best]),
        "start_cost": float(start_cost[best]),
        "alternatives": [jax.tree_util.tree_map(lambda a: a[i], values) for i in close],
        "steps": int(steps[best]),
    }
