"""The 3D lit window (caustic_fit.optics.lit) against 3D rays traced one by one.

tests/reference_lit.py (written without reading the module) traces every 3D ray of a
2D path: over the rim, off the vertical wall, to the plane, and gives for each order
the range of distances from the order's wall hit where those rays land. A caustic point
is drawn on the plane exactly when it lies in that range. The reference samples the
rays' heights at the first hit in 4001 steps, so its ends are good to about one step's
landing shift (W / 4000 over the ray's slope, < 2e-3 R here); points that close to an
end are not compared.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_lit as ref

from caustic_fit import Circle, Ellipse, Pose, Source, caustics
from caustic_fit.optics.caustic import theta_grid
from caustic_fit.optics.lit import height_of, lit_weight, shadow_of, window, window_edges

R = 1.0
CIRCLE = (Circle(R), {"kind": "circle", "radius": R, "cx": 0.0, "cy": 0.0, "rotation": 0.0})
ELLIPSE = (Ellipse(1.15, 0.85, Pose((0.05, -0.02), 0.4)),
           {"kind": "ellipse", "a": 1.15, "b": 0.85, "cx": 0.05, "cy": -0.02, "rotation": 0.4})

# (wall, light dict, rim height W): lamps inside above and below the rim, lamps outside,
# a high and a low sun over shallow and deep cups.
CASES = [
    (CIRCLE, {"kind": "lamp", "x": 0.3, "y": 0.1, "H": 1.5}, 1.0),
    (CIRCLE, {"kind": "lamp", "x": -0.5, "y": 0.4, "H": 0.7}, 1.2),
    (CIRCLE, {"kind": "lamp", "x": 2.5, "y": 0.6, "H": 2.0}, 0.6),
    (CIRCLE, {"kind": "sun", "from_angle": 0.5, "elevation": 0.4}, 0.8),
    (CIRCLE, {"kind": "sun", "from_angle": -2.0, "elevation": np.radians(17)}, 1.5),
    (ELLIPSE, {"kind": "lamp", "x": 3.0, "y": 0.5, "H": 3.0}, 0.7),
    (ELLIPSE, {"kind": "lamp", "x": -0.2, "y": 0.3, "H": 2.5}, 1.1),
    (ELLIPSE, {"kind": "sun", "from_angle": 2.2, "elevation": 1.0}, 0.5),
]
BOUNCES = 3
TOL = 3e-3 * R


def _model(wall, light, W):
    if light["kind"] == "sun":
        source = Source.parallel(light["from_angle"])
        elevation, height = light["elevation"], None
    else:
        source = Source.point(light["x"], light["y"])
        elevation, height = None, light["H"]
    q = float(source.inverse_distance(wall))
    shadow = shadow_of(q, float(wall.mean_radius()), W, height, elevation)
    return source, shadow


@pytest.mark.parametrize("case", range(len(CASES)))
def test_window_matches_3d_rays(case):
    (wall, wall_dict), light, W = CASES[case]
    source, shadow = _model(wall, light, W)
    theta1 = theta_grid(90)
    c = caustics(wall, source, theta1, BOUNCES)
    lo, hi = (np.asarray(v) for v in window(wall, source, c).bounds(shadow))
    path = np.asarray(window(wall, source, c).path)
    lam, drawn = np.asarray(c.lam), np.asarray(c.drawn)
    compared = disagree = 0
    for j in np.flatnonzero(np.asarray(c.lit)):
        truth = ref.landings(wall_dict, light, W, float(theta1[j]), BOUNCES)
        for k in range(BOUNCES):
            if not drawn[k, j]:
                continue
            lit_model = lo[j] <= path[k, j] <= hi[j]
            if truth[k] is None:
                lit_ref, margin = False, np.inf
            else:
                smin, smax = truth[k]
                lit_ref = smin <= lam[k, j] <= smax
                margin = min(abs(lam[k, j] - smin), abs(lam[k, j] - smax))
            if margin < TOL:
                continue
            compared += 1
            disagree += lit_model != lit_ref
    assert compared > 40
    assert disagree == 0


@pytest.mark.parametrize("case", range(len(CASES)))
def test_window_edges_are_where_the_3d_rays_stop_landing(case):
    """Each order's edges (where its light starts and stops landing along a ray's
    segment) at the reference's nearest and farthest landing of that order, and none
    where the reference's landings reach the segment's ends (or no ray lands). A lamp
    below the rim has none: nothing clips its rays (the reference's own last landings
    there are those of its nearly level rays, as far apart as its steps leave them)."""
    (wall, wall_dict), light, W = CASES[case]
    source, shadow = _model(wall, light, W)
    theta1 = theta_grid(90)
    c = caustics(wall, source, theta1, BOUNCES)
    pts, ok, along = (np.asarray(v) for v in window_edges(c, window(wall, source, c), shadow))
    if not np.isfinite(shadow):
        assert not ok.any()
        return
    hits, dirs, chord = (np.asarray(v) for v in (c.hits, c.directions, c.chord))
    # the edge's distance along its segment, from the points themselves
    s = np.einsum("enmd,nmd->enm", pts - hits[None], dirs)
    assert np.allclose(np.where(ok, s, 0.0), along, atol=1e-9)
    compared = 0
    for j in np.flatnonzero(np.asarray(c.lit)):
        truth = ref.landings(wall_dict, light, W, float(theta1[j]), BOUNCES)
        for k in range(BOUNCES):
            if truth[k] is None:
                assert not ok[:, k, j].any(), (j, k)
                continue
            for e, end, inner in ((0, truth[k][1], truth[k][1] < chord[k, j] - TOL),
                                  (1, truth[k][0], truth[k][0] > TOL)):
                if min(abs(end), abs(end - chord[k, j])) < TOL:
                    continue  # an end that close to the segment's own is not told apart
                assert ok[e, k, j] == inner, (j, k, e)
                if inner:
                    assert s[e, k, j] == pytest.approx(end, abs=TOL)
                    compared += 1
    assert compared > 10


@pytest.mark.parametrize("q, height, elevation", [(0.0, None, 0.3), (0.0, None, 1.2),
                                                   (1.6, 90.0, None), (0.4, 150.0, None)])
def test_shadow_and_height_invert_each_other(q, height, elevation):
    W, radius = 50.0, 40.0
    p = shadow_of(q, radius, W, height, elevation)
    h, e = height_of(p, q, radius, W)
    if elevation is None:
        assert h == pytest.approx(height, rel=1e-12) and e is None
    else:
        assert e == pytest.approx(elevation, rel=1e-12) and h is None


def test_shadow_of_a_lamp_below_the_rim_is_unbounded():
    assert shadow_of(1.5, 40.0, 60.0, height=50.0) == np.inf
    assert height_of(np.inf, 1.5, 40.0, 60.0) == (None, None)


@pytest.mark.parametrize("source", [Source.parallel(0.3), Source.point(0.2, -0.1),
                                    Source.point(2.0, 1.0), Source.point(R, 0.0)])
def test_lit_weight_gradient_is_finite(source):
    """Parallel light, lamps inside and outside, and a lamp on the wall itself (where the
    first chord and the path vanish): the weight's gradient and the window edges' in the
    source and in the shadow are finite everywhere."""
    theta1 = jnp.asarray(theta_grid(64))

    def total(xyw, log_shadow):
        s = Source(xyw)
        c = caustics(CIRCLE[0], s, theta1, 2)
        win = window(CIRCLE[0], s, c)
        edges, ok, _ = window_edges(c, win, jnp.exp(log_shadow))
        return (jnp.sum(lit_weight(win, jnp.exp(log_shadow), 0.01))
                + jnp.sum(jnp.where(ok[..., None], edges, 0.0)))

    g = jax.grad(total, argnums=(0, 1))(source.xyw, jnp.asarray(0.2))
    assert all(np.all(np.isfinite(np.asarray(v))) for v in g)


def test_lit_weight_is_a_smooth_step_in_the_shadow():
    """d weight / d shadow by autodiff against a central difference (h = 1e-6; the
    weight's second derivative is O(1 / width^2), so the difference is good to ~1e-6)."""
    source = Source.parallel(0.7)
    c = caustics(CIRCLE[0], source, jnp.asarray(theta_grid(64)), 2)
    win = window(CIRCLE[0], source, c)
    f = lambda p: jnp.sum(lit_weight(win, p, 0.05))  # noqa: E731
    h = 1e-6
    numeric = (f(0.8 + h) - f(0.8 - h)) / (2 * h)
    assert float(jax.grad(f)(0.8)) == pytest.approx(float(numeric), rel=1e-5)
    assert float(jax.grad(f)(0.8)) != 0.0
