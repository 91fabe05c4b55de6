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

With the light's 3D window (``FitProblem.shadowed``) each order is drawn only where 3D
rays reach the plane, and the window's ends are drawn too: where an order's light stops
landing (the rim's shadow in that light) it ends in a sharp edge, as bright as the
caustic near it, which a photo shows as a ridge. A ridge point may lie on an edge; an
edge within ``EDGE_BRIGHT`` of its order's caustic point along the ray is as bright as a
caustic and costs coverage like one; farther on, where it fades, nothing.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit.optics.caustic import caustics, theta_grid
from caustic_fit.optics.lit import lit_weight, window, window_edges
from caustic_fit.optics.numerics import dot, perp, safe_div, safe_sqrt
from caustic_fit.optics.source import Source
from caustic_fit.optics.wall import Circle

__all__ = ["FRAME_FREE", "UNLIT_COST", "FitProblem", "SourceParams", "cauchy",
           "data_rows", "distances", "lit_weights", "make_problem",
           "nearest_orders", "noise_scale", "point_distances", "prior_rows", "residuals",
           "on_edges", "rim_shadow_seen", "shadow_costs"]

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
        log_shadow: () log of the light's shadow p (``caustic_fit.optics.lit``): which
            part of each bounce's caustic reaches the plane in 3D. Used only by a
            problem with ``shadowed``.
    """

    from_angle: jax.Array
    inverse_distance: jax.Array
    shift: jax.Array
    rotation: jax.Array
    log_scale: jax.Array
    log_shadow: jax.Array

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
        visible: (3,) the disc of the plane the photo shows, (x, y, radius) in the data's
            frame (radius inf: all of it): seen at a tilt, the near wall hides the floor
            outside the wall top's shadow from the camera, and a model caustic there
            costs no coverage.
        bounces: number of bounces in the model (static).
        shadowed: whether the model draws only what the light's 3D window lets reach
            the plane (``caustic_fit.optics.lit``, with ``SourceParams.log_shadow``) or,
            as a plane seen with every order fully lit, all of it (static).
        hold_shadow: the shadow held (no gradient): LM then solves the rest at a given
            shadow (static).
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
    visible: jax.Array
    bounces: int = eqx.field(static=True)
    shadowed: bool = eqx.field(static=True, default=False)
    hold_shadow: bool = eqx.field(static=True, default=False)


def _seen(samples, problem):
    """(S,) whether model samples (S, 2), data frame, lie on the disc the photo shows."""
    d = samples - problem.visible[:2]
    return jnp.sum(d * d, axis=-1) <= problem.visible[2] ** 2


def cauchy(r, c):
    """sign(r) c sqrt(log(1 + (r/c)^2)): least squares on it is the Cauchy loss."""
    return jnp.sign(r) * c * safe_sqrt(jnp.log1p((r / c) ** 2))


def _curve(params, problem, wall, theta1, margin=0.0):
    """The model curves on ``theta1`` in the data's frame: (points (C, M, 2), drawn
    (C, M), lit (C, M), covered (C, M) weights). Without ``shadowed`` the curves are the N
    bounces' caustics, lit 1 and each drawn sample to be covered by a ridge point; with
    it the caustics with their lit weights (``lit_weights``), then the N orders' edges
    where their window closes and the N where it opens (``window_edges``, lit 1, to be
    covered as ``bright_edges`` weighs them): C = 3 N. Row c is of order c % N + 1."""
    source = params.source(wall)
    model = caustics(wall, source, theta1, problem.bounces)
    points = params.to_data_frame(model.points, problem.frame_free)
    if not problem.shadowed:
        return points, model.drawn, jnp.ones(model.drawn.shape), model.drawn
    weight = lit_weights(params, problem, model, wall, margin)
    edges, ok, along = window_edges(model, window(wall, source, model),
                                    _shadow(params, problem))
    n, m = model.drawn.shape
    bright = bright_edges(model, ok, along, wall).reshape(2 * n, m)
    edges = params.to_data_frame(edges.reshape(2 * n, m, 2), problem.frame_free)
    ok = ok.reshape(2 * n, m)
    return (jnp.concatenate([points, edges]), jnp.concatenate([model.drawn, ok]),
            jnp.concatenate([weight, jnp.ones(ok.shape)]),
            jnp.concatenate([model.drawn.astype(float), bright]))


# Along its ray, a 2D fan's light grows as 1 / |distance to its caustic point|: a window's
# edge within this share of R of it is at least as bright as the caustic is that far from
# its own fold, and a photo that shows the caustic shows the edge there too. The edge
# fades over EDGE_FADE of R beyond it: a hard cut made the fit's cost jump wherever an
# edge sample crossed it, and LM stopped in the steps (a low sun over a deep cup fitted
# at 15 of its sigmas).
EDGE_BRIGHT, EDGE_FADE = 0.1, 0.02


def bright_edges(model, ok, along, wall):
    """(2, N, M) how much each window edge (``window_edges``: ok, along) is to be covered
    by a ridge point: 1 within ``EDGE_BRIGHT`` R of its order's drawn caustic point on the
    same ray, fading to 0 over ``EDGE_FADE`` R beyond; 0 where there is no edge."""
    radius = wall.mean_radius()
    near = jax.nn.sigmoid((EDGE_BRIGHT * radius - jnp.abs(along - model.lam[None]))
                          / (EDGE_FADE * radius))
    return jnp.where(ok & model.drawn[None], near, 0.0)


def _shadow(params, problem):
    """The shadow p of ``params`` (without gradient where the problem holds it)."""
    log_shadow = params.log_shadow
    if problem.hold_shadow:
        log_shadow = jax.lax.stop_gradient(log_shadow)
    return jnp.exp(log_shadow)


def lit_weights(params, problem, model, wall=None, margin=0.0):
    """(N, M) the smooth lit weight (``caustic_fit.optics.lit``) of the samples of
    ``model``, a ``Caustic`` of ``params``' source, at its shadow: differentiable in the
    source and the shadow, its edges two noise widths of path wide (and moved outwards
    by ``margin`` noise widths)."""
    wall = problem.wall if wall is None else wall
    width = 2 * jax.lax.stop_gradient(problem.noise)
    return lit_weight(window(wall, params.source(wall), model), _shadow(params, problem),
                      width, margin * width)


# A ridge point is charged for lying on an unlit part of the caustic only this many edge
# widths beyond the window's end: a point at the edge itself is lit, its foot's path
# uncertain by a few noise widths (more where the path runs fast along the caustic).
POINT_MARGIN = 3.0


def distances(params, problem, wall=None, euclid=0.0):
    """Signed distances (P,) of the ridge points to the nearest drawn model caustic, the
    coverage gaps (N M,): for each drawn model sample, how far its nearest ridge point is
    beyond the dead zone of 3 noise widths (0 where it is not drawn; times its lit weight
    where ``shadowed``), and (P,) each point's unlit weight (1 - the lit weight of its
    foot on the curve; 0 unless ``shadowed``).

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
    curves, ok, lit, covered = _curve(params, problem, wall, problem.theta1)
    n, m = ok.shape
    samples = jax.lax.stop_gradient(curves).reshape(-1, 2)
    drawn = ok.reshape(-1)
    # One (P, S) table of squared distances serves both nearest searches (point to curve
    # and, for the coverage term, curve to point); written per component, it is fused
    # with the two argmins rather than stored as a (P, S, 2) array (3-4x faster).
    gap2 = ((points[:, :1] - samples[None, :, 0]) ** 2 + (points[:, 1:] - samples[None, :, 1]) ** 2
            + jnp.where(drawn, 0.0, jnp.inf)[None]
            + jnp.where(problem.weight > 0, 0.0, jnp.inf)[:, None])
    closest = jnp.argmin(gap2, axis=0)
    step = 2 * jnp.pi / m
    grid = samples.reshape(n, m, 2)
    lit_now = jax.lax.stop_gradient(lit) if problem.shadowed else None
    nearest, t0 = _nearest_segment(points, grid, ok, problem, lit_now)
    k, j = nearest // m, nearest % m
    # The tangent from the neighbouring samples of the same bounce (one-sided at the ends
    # of a drawn run): it sets the normal (a chord: steadier near a cusp than the
    # curve's own tangent, which vanishes there); a sample with no drawn neighbour has
    # none, and its distance is the Euclidean one.
    ahead, behind = (j + 1) % m, (j - 1) % m
    fwd = jnp.where(ok[k, ahead][:, None], grid[k, ahead], grid[k, j])
    bwd = jnp.where(ok[k, behind][:, None], grid[k, behind], grid[k, j])
    span = (ok[k, ahead].astype(float) + ok[k, behind]) * step
    tangent = safe_div(fwd - bwd, span[:, None])
    foot = grid[k, j]
    theta_star = jax.lax.stop_gradient(problem.theta1[j] + t0 * step)
    theta_star = _second_step(params, problem, wall, k, theta_star, step)
    exact, exact_ok, lit_exact, _ = _curve(params, problem, wall, theta_star, POINT_MARGIN)
    rows = jnp.arange(points.shape[0])
    refined = exact[k, rows]
    use = exact_ok[k, rows]
    normal = jax.lax.stop_gradient(perp(tangent))
    normal = safe_div(normal, safe_sqrt(dot(normal, normal))[:, None])
    base = jnp.where(use[:, None], refined, curves[k, j])
    distance = dot(points - base, normal)
    # A drawn sample with no drawn neighbour has no tangent, hence no normal: the distance
    # to it is the Euclidean one (else it would be 0).
    distance = jnp.where(span > 0, distance, safe_sqrt(dot(points - foot, points - foot)))
    if not (isinstance(euclid, float) and euclid == 0.0):
        # The nearer of the refined point and the sample: a step that overshoots (a cusp,
        # where the tangent vanishes) never lengthens the distance.
        sample = curves[k, j]
        d2 = jnp.minimum(dot(points - base, points - base), dot(points - sample, points - sample))
        distance = euclid * safe_sqrt(d2) + (1 - euclid) * distance
    distance = jnp.where(jnp.any(drawn), distance, 10 * problem.robust_scale)
    gap = safe_sqrt(jnp.sum((curves.reshape(-1, 2) - points[closest]) ** 2, axis=-1))
    seen = covered.reshape(-1) * _seen(curves.reshape(-1, 2), problem)
    coverage = seen * jnp.maximum(gap - 3 * problem.noise, 0.0)
    if not problem.shadowed:
        return distance * problem.weight, coverage, jnp.zeros_like(distance)
    # The light's 3D window: a lit sample with no ridge point near it costs coverage, a
    # ridge point on an unlit part of the caustic costs its unlit weight (at its refined
    # foot). The nearest search itself ignores the window, so a point near a window's
    # edge is measured to the curve going on, and the cost is smooth in the shadow.
    unlit = 1.0 - jnp.where(use, lit_exact[k, rows], lit[k, j])
    return distance * problem.weight, coverage * lit.reshape(-1), unlit * problem.weight


def _nearest_segment(points, grid, ok, problem, lit):
    """For each point, the model segment (between a drawn sample and the next drawn one
    of its bounce) nearest to it: (P,) the flat index of the segment's first sample and
    (P,) the fraction along it of the point's projection (0 at a run's last sample).

    Segments, not samples: a higher order's caustic runs fast along theta1, its samples
    lie millimetres apart, and where two branches cross, the nearest *sample* is often
    on the wrong one. With ``lit`` (N, M) (a shadowed problem) a point's cost counts the
    unlit weight at its foot, so a point on a lit branch where an unlit one crosses it
    goes to the lit one. One (P, S) expression per component, fused with its argmin.
    """
    n, m, _ = grid.shape
    ahead = jnp.roll(grid, -1, axis=1).reshape(-1, 2)
    seg = (ok & jnp.roll(ok, -1, axis=1)).reshape(-1)
    start = grid.reshape(-1, 2)
    ex, ey = ahead[:, 0] - start[:, 0], ahead[:, 1] - start[:, 1]
    ee = jnp.where(seg, ex * ex + ey * ey, 0.0)
    px = points[:, :1] - start[None, :, 0]
    py = points[:, 1:] - start[None, :, 1]
    t = jnp.clip(safe_div(px * ex[None] + py * ey[None], ee[None]), 0.0, 1.0)
    d2 = ((px - t * ex[None]) ** 2 + (py - t * ey[None]) ** 2
          + jnp.where(ok.reshape(-1), 0.0, jnp.inf)[None]
          + jnp.where(problem.weight > 0, 0.0, jnp.inf)[:, None])
    if lit is not None:
        w0, w1 = lit.reshape(-1), jnp.roll(lit, -1, axis=1).reshape(-1)
        w = w0[None] + t * (w1 - w0)[None]
        d2 = d2 + (UNLIT_COST * problem.robust_scale * (1 - w)) ** 2
    nearest = jnp.argmin(d2, axis=1)
    rows = jnp.arange(points.shape[0])
    return nearest, t[rows, nearest]


def _second_step(params, problem, wall, k, theta, step):
    """A Gauss-Newton step of the feet ``theta`` (P,) along their bounces ``k``, the
    tangent by a central difference at the foot itself. Values only: the feet carry no
    gradient."""
    params, theta = jax.lax.stop_gradient((params, theta))
    h = step / 8
    rows = jnp.arange(theta.shape[0])

    def at(t):
        return _curve(params, problem, wall, t)[0][k, rows]

    x, tangent = at(theta), (at(theta + h) - at(theta - h)) / (2 * h)
    dtheta = safe_div(dot(problem.points - x, tangent), dot(tangent, tangent))
    return theta + jnp.clip(dtheta, -step, step)


def prior_rows(params, problem):
    """(4,) prior residuals of the frame correction, in units of the data's noise."""
    shift, rotation, log_scale = params.frame(problem.frame_free)
    frame = jnp.concatenate([shift, rotation[None], log_scale[None]])
    return problem.noise * frame / problem.frame_sigma[jnp.array([0, 0, 1, 2])]


# A ridge point on an unlit part of the caustic costs (this x the Cauchy scale)^2: about
# what an outlier far from every curve costs, c^2 log(1 + 10^2).
UNLIT_COST = 2.0


def residuals(params, problem, wall=None, euclid=0.0):
    """Robust residuals: P point distances, N M coverage gaps, P unlit weights of the
    points (``UNLIT_COST``; 0 unless ``shadowed``), 4 frame priors (``euclid`` as in
    ``distances``)."""
    distance, coverage, unlit = distances(params, problem, wall, euclid)
    c = problem.robust_scale
    return jnp.concatenate([cauchy(distance, c),
                            jnp.sqrt(problem.coverage_weight) * cauchy(coverage, c),
                            UNLIT_COST * c * unlit, prior_rows(params, problem)])


def data_rows(params, problem, wall=None, euclid=0.0):
    """The rows that are data (points, their unlit weights and the priors; not the
    coverage penalty)."""
    distance, _, unlit = distances(params, problem, wall, euclid)
    c = problem.robust_scale
    return jnp.concatenate([cauchy(distance, c), UNLIT_COST * c * unlit,
                            prior_rows(params, problem)])


def shadow_costs(params, problem, log_shadows):
    """(S,) a chamfer cost of ``params`` for each of the light's shadows ``log_shadows``
    (S,), the rest of ``params`` as given (its own log_shadow unused): the ridge points'
    Euclidean distances to the nearest lit model sample or window edge (``_curve``) and
    the coverage gaps of the lit samples, through the Cauchy transform, the coverage
    weighted as in ``residuals`` (the bright edges' too).

    The caustics, their window and the table of point-sample distances are computed once
    for all S shadows, which change only which samples are lit: this is what lets the
    source fit's search scan the shadow finely (a window's edge moves by p R along a
    ray's path per unit of p, a lit order only about 2 R long); the edges move with the
    shadow and are measured for each.
    """
    wall, points, c = problem.wall, problem.points, problem.robust_scale
    source = params.source(wall)
    model = caustics(wall, source, problem.theta1, problem.bounces)
    win = window(wall, source, model)
    samples = params.to_data_frame(model.points, problem.frame_free).reshape(-1, 2)
    drawn = model.drawn.reshape(-1)
    gap2 = ((points[:, :1] - samples[None, :, 0]) ** 2 + (points[:, 1:] - samples[None, :, 1]) ** 2
            + jnp.where(problem.weight > 0, 0.0, jnp.inf)[:, None])
    # each sample's nearest point does not depend on the shadow, only whether it counts
    gap = safe_sqrt(jnp.min(gap2, axis=0))
    coverage = cauchy(jnp.maximum(gap - 3 * problem.noise, 0.0), c) ** 2
    seen = _seen(samples, problem)

    pad = jnp.where(problem.weight > 0, 0.0, jnp.inf)[:, None]

    def one(log_shadow):
        lit = drawn & (lit_weight(win, jnp.exp(log_shadow), problem.noise).reshape(-1) > 0.5)
        edges, ok, along = window_edges(model, win, jnp.exp(log_shadow))
        bright = bright_edges(model, ok, along, wall).reshape(-1)
        edges = params.to_data_frame(edges, problem.frame_free).reshape(-1, 2)
        edge2 = ((points[:, :1] - edges[None, :, 0]) ** 2
                 + (points[:, 1:] - edges[None, :, 1]) ** 2 + pad)
        near = jnp.minimum(jnp.min(jnp.where(lit[None], gap2, jnp.inf), axis=1),
                           jnp.min(jnp.where(ok.reshape(-1)[None], edge2, jnp.inf), axis=1))
        edge_gap = safe_sqrt(jnp.min(edge2, axis=0))
        edge_cover = cauchy(jnp.maximum(edge_gap - 3 * problem.noise, 0.0), c) ** 2
        edge_cover = bright * _seen(edges, problem) * edge_cover
        d = jnp.where(jnp.any(lit) | jnp.any(ok),
                      safe_sqrt(jnp.where(jnp.isfinite(near), near, 0.0)), 10 * c)
        return (jnp.sum(problem.weight * cauchy(d, c) ** 2)
                + problem.coverage_weight * (jnp.sum(jnp.where(lit & seen, coverage, 0.0))
                                             + jnp.sum(edge_cover)))

    return jax.lax.map(one, log_shadows)


@eqx.filter_jit
def rim_shadow_seen(params, problem):
    """Whether the ridges show where the light's window ends: some lit, drawn sample
    with a ridge point within 3 noise widths of it lies within 5 edge widths of path
    after the window opens (the rim's shadow on the plane; a light inside has no such
    end, its window opens at the lamp), or at least ``EDGE_POINTS`` ridge points lie on
    the window's edges (``on_edges``), at either end."""
    wall = problem.wall
    source = params.source(wall)
    model = caustics(wall, source, problem.theta1, problem.bounces)
    win = window(wall, source, model)
    lo, _ = win.bounds(jnp.exp(params.log_shadow))
    _, coverage, _ = distances(params, problem)
    n, m = model.drawn.shape
    seen = (model.drawn & (lit_weights(params, problem, model) > 0.5)
            & (coverage[: n * m].reshape(n, m) == 0))
    near = (win.path - lo[None]) < 10 * problem.noise
    return (jnp.any(seen & near & (win.start > 0)[None])
            | (jnp.sum(on_edges(params, problem)) >= EDGE_POINTS))


# Ridge points on a window's edge that show where it ends: one or two could be a caustic's
# points near where it crosses the edge.
EDGE_POINTS = 10


def on_edges(params, problem):
    """(P,) whether each ridge point's nearest drawn model curve is a window's edge
    (``_curve``) and it lies within 3 noise widths of it; all False unless
    ``shadowed``."""
    if not problem.shadowed:
        return jnp.zeros(problem.points.shape[0], bool)
    row, gap2, _ = _nearest_curve(params, problem)
    return (problem.weight > 0) & (gap2 < (3 * problem.noise) ** 2) & (row >= problem.bounces)


def _nearest_curve(params, problem):
    """For each ridge point the row of ``_curve`` whose drawn, lit sample is nearest it,
    the squared distance to that sample, and whether anything is drawn at all."""
    curves, ok, lit, _ = _curve(params, problem, problem.wall, problem.theta1)
    drawn = (ok & (lit > 0.5)).reshape(-1)
    gap2 = (jnp.sum((problem.points[:, None] - curves.reshape(-1, 2)[None]) ** 2, axis=-1)
            + jnp.where(drawn, 0.0, jnp.inf)[None])
    nearest = jnp.argmin(gap2, axis=1)
    rows = jnp.arange(problem.points.shape[0])
    return nearest // ok.shape[1], gap2[rows, nearest], jnp.any(drawn)


@eqx.filter_jit
def point_distances(params, problem):
    """(P,) signed distances of the ridge points to the drawn model caustics (padded
    rows included), as ``distances`` gives them."""
    return distances(params, problem)[0]


@eqx.filter_jit
def nearest_orders(params, problem):
    """(P,) the bounce order (1..N) of the drawn model caustic (or its window's edge)
    nearest each ridge point (0 where nothing is drawn)."""
    row, _, anything = _nearest_curve(params, problem)
    return jnp.where(anything, row % problem.bounces + 1, 0)


@eqx.filter_jit
def noise_scale(params, problem):
    """The robust residual scale of the points (length units)."""
    r = cauchy(distances(params, problem)[0], problem.robust_scale)
    return jnp.sqrt(jnp.sum(r**2) / jnp.sum(problem.weight))


def make_problem(points, wall, bounces, samples=720, robust_scale=None, coverage_weight=0.05,
                 frame_sigma=(0.005, 0.005, 0.005), noise=None, shadowed=False, visible=None):
    """A ``FitProblem`` for ridge points (P, 2) in the cavity frame.

    ``robust_scale`` defaults to 1% of the mean radius; ``frame_sigma`` is (shift / mean
    radius, rotation in rad, log scale); a circle's frame rotation is held; ``visible``:
    (x, y, radius) of the disc the photo shows, None for all of the plane.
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
    free = np.array(FRAME_FREE, float)
    if isinstance(wall, Circle):
        free[2] = 0.0
    return FitProblem(wall, jnp.asarray(points), jnp.asarray(weight),
                      jnp.asarray(theta_grid(samples)), jnp.asarray(scale),
                      jnp.asarray(float(coverage_weight)), jnp.asarray(sigma),
                      jnp.asarray(scale if noise is None else float(noise)), jnp.asarray(free),
                      jnp.asarray((0.0, 0.0, np.inf) if visible is None else visible, float),
                      int(bounces), bool(shadowed))

