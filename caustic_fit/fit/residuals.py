"""The source fit's unknowns, its data and its residuals.

For each ridge point, its signed distance to the nearest drawn model caustic of any
bounce, the nearest sample refined by one Gauss-Newton step along the model curve (so
the distance is differentiable in every parameter and not snapped to a sample), through
a Cauchy transform. A coverage term makes a model caustic where the photo shows nothing
cost something (each drawn model sample should have a ridge point near it; a dead zone
of 3 noise widths keeps it from pulling on a good fit, and it is kept out of the
covariance: counted as data it biased q and made its sigma too small). Small corrections
of the outline's frame (shift, rotation, log scale) are fitted with priors weighted by
the measured residual scale; the rotation is held for a circle, where it is the source
azimuth again.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit.optics.caustic import caustics, theta_grid
from caustic_fit.optics.numerics import dot, perp, safe_div, safe_sqrt
from caustic_fit.optics.source import Source
from caustic_fit.optics.wall import Circle

__all__ = ["FRAME_FREE", "FitProblem", "SourceParams", "cauchy", "data_rows", "distances",
           "make_problem", "noise_scale", "prior_rows", "residuals"]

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
    with ``euclid`` 1 (a traced 0/1 is allowed) it is unsigned and Euclidean instead: to the
    refined point or the nearest sample, whichever is nearer. Where the model is far off,
    points lie near its cusps and the ends of its drawn runs, where the normal turns with
    the slightest change of the parameters and the projection jumps (LM then stops where it
    started); the Euclidean distance is continuous there, but misses the foot along the
    curve by a little, which the projection does not feel (so near the fit it is the less
    precise). ``caustic_fit.fit.cavity`` uses it while the wall is far off; Gauss-Newton on
    |d| is Gauss-Newton on d, so the two agree near the fit.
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
            + jnp.where(drawn, 0.0, jnp.inf)[None]
            + jnp.where(problem.weight > 0, 0.0, jnp.inf)[:, None])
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
def noise_scale(params, problem):
    """The robust residual scale of the points (length units)."""
    r = cauchy(distances(params, problem)[0], problem.robust_scale)
    return jnp.sqrt(jnp.sum(r**2) / jnp.sum(problem.weight))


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

