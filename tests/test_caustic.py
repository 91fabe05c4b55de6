"""The caustic model against closed forms, a brute-force envelope, and finite differences.

Tolerances: the closed forms and the brute force (tests/reference.py, rays at
theta1 +- eps intersected with Richardson extrapolation) are good to ~1e-11 of the
radius, so the model is held to the acceptance bounds 1e-9 and 1e-8 of the radius with
room to spare but no slack for a wrong formula (a wrong one is off by >= 1e-3).
"""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

from caustic_fit import Circle, Ellipse, Fourier, Pose, Source, caustics
from caustic_fit.optics.caustic import theta_grid

A = 10.0
SAMPLES = 2000


def drawn_points(result, k=0):
    m = np.asarray(result.drawn[k])
    return np.asarray(result.theta1)[m], np.asarray(result.points[k])[m]


@pytest.mark.parametrize("method", ["autodiff", "coddington"])
@pytest.mark.parametrize("mu", [0.0, 0.2, 0.5, 0.8, 1.0, 1.5, 3.0, 10.0])
def test_general_circle_formula(method, mu):
    """ERRATA: source at (mu a, 0); the hit at polar angle t focuses at the closed form."""
    result = caustics(Circle(A), Source.point(mu * A, 0.0), theta_grid(SAMPLES), 1, method=method)
    t, pts = drawn_points(result)
    assert len(t) > SAMPLES // 4
    c = np.cos(t)
    x = mu * (1 - 3 * mu * c + 2 * mu * c**3) / (3 * mu * c - 1 - 2 * mu**2)
    y = 2 * mu**2 * np.sin(t) ** 3 / (1 + 2 * mu**2 - 3 * mu * c)
    np.testing.assert_allclose(pts, A * np.stack([x, y], 1), atol=1e-9 * A)


@pytest.mark.parametrize("method", ["autodiff", "coddington"])
def test_cardioid_for_a_source_on_the_rim(method):
    """rho(phi) = (2a/3)(1 + cos phi) about (-a/3, 0), as a point set (no parametrisation)."""
    result = caustics(Circle(A), Source.point(A, 0.0), theta_grid(SAMPLES), 1, method=method)
    _, pts = drawn_points(result)
    q = pts - [-A / 3, 0.0]
    r, phi = np.hypot(*q.T), np.arctan2(q[:, 1], q[:, 0])
    away_from_cusp = r > 1e-6 * A  # at the cusp itself phi is undefined
    assert away_from_cusp.sum() > 0.99 * SAMPLES
    np.testing.assert_allclose(r[away_from_cusp], (2 * A / 3) * (1 + np.cos(phi[away_from_cusp])),
                               atol=1e-9 * A)


@pytest.mark.parametrize("method", ["autodiff", "coddington"])
def test_nephroid_for_parallel_light(method):
    """Light travelling along -x: (a/4)(3 cos t - cos 3t, 3 sin t - sin 3t), t the hit angle."""
    result = caustics(Circle(A), Source.parallel(0.0), theta_grid(SAMPLES), 1, method=method)
    t, pts = drawn_points(result)
    # Lit hits are the half facing the light: n . (-x) > 0.
    assert len(t) == SAMPLES // 2 - 1 and np.all(np.cos(t) < 0)
    want = (A / 4) * np.stack([3 * np.cos(t) - np.cos(3 * t), 3 * np.sin(t) - np.sin(3 * t)], 1)
    np.testing.assert_allclose(pts, want, atol=1e-9 * A)


@pytest.mark.parametrize("method", ["autodiff", "coddington"])
@pytest.mark.parametrize("a, b", [(10.0, 8.0), (13.0, 5.0), (29.0, 21.0)])
def test_ellipse_focus_images_onto_the_other_focus(method, a, b):
    c = np.sqrt(a * a - b * b)
    rotation, center = 0.5, np.array([1.0, -2.0])
    u = np.array([np.cos(rotation), np.sin(rotation)])
    wall = Ellipse(a, b, Pose(center, rotation))
    focus = center + c * u
    result = caustics(wall, Source.point(*focus), theta_grid(SAMPLES), 2, method=method)
    for k, want in enumerate([center - c * u, focus]):
        _, pts = drawn_points(result, k)
        assert len(pts) > 0.9 * SAMPLES
        np.testing.assert_allclose(pts, np.broadcast_to(want, pts.shape), atol=1e-9 * a)


@pytest.mark.parametrize("d, want", [(10, 0.33333), (8, 0.53478), (6, 0.80556), (2, 1.12557)])
def test_lambda_reference_values(d, want):
    """ERRATA's values are in units of |x - S| (unnormalised r); ours are lengths."""
    theta = jnp.asarray([1.1])
    result = caustics(Circle(A), Source.point(float(d), 0.0), theta, 1)
    x = A * np.array([np.cos(1.1), np.sin(1.1)])
    assert float(result.lam[0, 0]) / np.linalg.norm(x - [d, 0]) == pytest.approx(want, abs=5e-6)


def test_reflectivity_weights_each_bounce():
    result = caustics(Circle(A), Source.point(3.0, 1.0), theta_grid(16), 4, 0.6)
    np.testing.assert_allclose(np.asarray(result.intensity), 0.6 ** np.arange(1, 5), rtol=1e-15)


# --- against the brute-force envelope (tests/reference.py) -----------------------------

FOURIER_COEFFS = dict(r0=10.0, c=[0.3, 0.15, -0.08], s=[0.1, -0.05, 0.04])  # order K = 4
WALL_CASES = {
    "circle": (Circle(10.0, Pose((1.0, 2.0))),
               {"kind": "circle", "radius": 10.0, "cx": 1.0, "cy": 2.0}),
    "ellipse": (Ellipse(10.0, 7.0, Pose((1.0, -0.5), 0.6)),
                {"kind": "ellipse", "a": 10.0, "b": 7.0, "cx": 1.0, "cy": -0.5, "rotation": 0.6}),
    "fourier": (Fourier(**FOURIER_COEFFS, pose=Pose((-0.5, 0.3), 0.25)),
                {"kind": "fourier", "r0": 10.0,
                 "c": dict(enumerate(FOURIER_COEFFS["c"], start=2)),
                 "s": dict(enumerate(FOURIER_COEFFS["s"], start=2)),
                 "cx": -0.5, "cy": 0.3, "rotation": 0.25}),
}
SOURCE_CASES = {
    "inside": (Source.point(3.0, 1.5), {"kind": "point", "x": 3.0, "y": 1.5}),
    "outside": (Source.point(-25.0, 14.0), {"kind": "point", "x": -25.0, "y": 14.0}),
    "parallel": (Source.parallel(2.2), {"kind": "parallel", "from_angle": 2.2}),
}
BOUNCES = 6
CASES = [(w, s) for w in WALL_CASES for s in SOURCE_CASES]
_REFERENCE = {}


def reference_envelope(wall_name, source_name):
    key = (wall_name, source_name)
    if key not in _REFERENCE:
        _REFERENCE[key] = ref.envelope(WALL_CASES[wall_name][1], SOURCE_CASES[source_name][1],
                                       theta_grid(SAMPLES), BOUNCES)
    return _REFERENCE[key]


def model(wall_name, source_name, method="autodiff"):
    return caustics(WALL_CASES[wall_name][0], SOURCE_CASES[source_name][0],
                    theta_grid(SAMPLES), BOUNCES, method=method)


@pytest.mark.parametrize("method", ["autodiff", "coddington"])
@pytest.mark.parametrize("wall_name, source_name", CASES)
def test_envelope_matches_brute_force(wall_name, source_name, method):
    """max |dE| <= 1e-8 R over every drawn point the brute force can certify.

    The brute force reports its own error bound lam_err; it loses digits on rays
    near unstable periodic orbits at high bounces, so points whose bound exceeds 1e-9 R
    are left out, and the test asserts that they are few (< 3% per bounce).
    """
    R = ref.mean_radius(WALL_CASES[wall_name][1])
    want = reference_envelope(wall_name, source_name)
    got = model(wall_name, source_name, method)
    for k in range(BOUNCES):
        both = np.asarray(got.drawn[k]) & want["drawn"][k]
        certified = both & (want["lam_err"][k] <= 1e-9 * R)
        assert certified.sum() >= 0.97 * both.sum() and both.sum() > 0.2 * SAMPLES
        err = np.linalg.norm(np.asarray(got.points[k])[certified] - want["E"][k][certified], axis=1)
        assert err.max() <= 1e-8 * R, f"bounce {k + 1}: max |dE| / R = {err.max() / R:.2e}"


@pytest.mark.parametrize("wall_name, source_name", CASES)
def test_autodiff_and_coddington_agree(wall_name, source_name):
    R = float(WALL_CASES[wall_name][0].mean_radius())
    a, b = model(wall_name, source_name), model(wall_name, source_name, "coddington")
    drawn_a, drawn_b = np.asarray(a.drawn), np.asarray(b.drawn)
    both = drawn_a & drawn_b
    assert (drawn_a != drawn_b).mean() < 1e-3  # only points exactly at a validity boundary
    err = np.linalg.norm(np.asarray(a.points) - np.asarray(b.points), axis=-1)[both]
    assert err.max() <= 1e-9 * R, f"max |dE| / R = {err.max() / R:.2e}"


@pytest.mark.parametrize("wall_name, source_name", CASES)
def test_drawn_masks_match_brute_force_away_from_validity_boundaries(wall_name, source_name):
    R = ref.mean_radius(WALL_CASES[wall_name][1])
    want = reference_envelope(wall_name, source_name)
    got = np.asarray(model(wall_name, source_name).drawn)
    margin = np.nan_to_num(want["margin"], nan=-np.inf)
    # A margin is only known to the brute force's own precision.
    clear = np.abs(margin) > 1e-6 + np.nan_to_num(want["lam_err"], nan=0.0) / R
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(got[clear], want["drawn"][clear])


# --- gradients --------------------------------------------------------------------------

GRAD_SAMPLES = 96
GRAD_BOUNCES = 3


def _raw_points(result):
    """Hit + lam * direction: smooth in every parameter wherever the point is drawn."""
    return result.hits + result.lam[..., None] * result.directions


def _scalar(params, static, theta1, mask, weights):
    wall, source = eqx.combine(params, static)
    result = caustics(wall, source, theta1, GRAD_BOUNCES)
    return jnp.sum(jnp.where(mask[..., None], _raw_points(result), 0.0) * weights)


@pytest.mark.parametrize("wall_name, source_name", CASES)
def test_gradients_match_central_finite_differences(wall_name, source_name):
    """Every parameter (shape, pose, source): relative 1e-5.

    Central differences with a step of 1e-5 of the parameter's scale carry a truncation
    error ~1e-10 and a roundoff ~1e-16 |f| / step ~1e-9 relative, far below the bound.
    """
    wall, source = WALL_CASES[wall_name][0], SOURCE_CASES[source_name][0]
    theta1 = jnp.asarray(theta_grid(GRAD_SAMPLES))
    mask = caustics(wall, source, theta1, GRAD_BOUNCES).drawn
    weights = jnp.asarray(np.random.default_rng(0).normal(size=mask.shape + (2,)))
    params, static = eqx.partition((wall, source), eqx.is_inexact_array)
    grads = jax.grad(_scalar)(params, static, theta1, mask, weights)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    g = np.asarray(jax.flatten_util.ravel_pytree(grads)[0])
    f = jax.jit(lambda v: _scalar(unravel(v), static, theta1, mask, weights))
    fd = np.empty_like(g)
    for i in range(flat.size):
        step = 1e-5 * max(1.0, abs(float(flat[i])))
        e = jnp.zeros_like(flat).at[i].set(step)
        fd[i] = (float(f(flat + e)) - float(f(flat - e))) / (2 * step)
    assert np.all(np.isfinite(g))
    scale = np.abs(fd).max()
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9 * scale)


@pytest.mark.parametrize(
    "wall, source",
    [
        (Circle(10.0), Source.point(10.0, 0.0)),  # on the wall: the ray at theta1 = 0 is singular
        (Circle(10.0), Source.point(0.0, 0.0)),  # at the centre: every bounce focuses there
        (Ellipse(10.0, 8.0), Source.point(6.0, 0.0)),  # at a focus
        (Circle(10.0), Source.parallel(0.0)),  # grazing rays at theta1 = +-pi/2
        (Fourier(**FOURIER_COEFFS), Source.point(30.0, 0.0)),  # lamp outside
    ],
)
def test_gradients_are_finite_at_singular_points(wall, source):
    """Over all points, masked ones included: the double-where keeps every gradient finite."""
    theta1 = jnp.asarray(theta_grid(64))  # contains 0, +-pi/2 and -pi exactly

    def total(wall, source):
        # Two bounces: the second starts from every kind of first hit; a third would only
        # add compile time (the finite-difference test goes to three).
        result = caustics(wall, source, theta1, 2)
        return jnp.sum(result.points) + jnp.sum(result.lam) + jnp.sum(result.chord)

    grads = eqx.filter_grad(total)(wall, source)
    leaves = jax.tree_util.tree_leaves(grads)
    assert leaves and all(np.all(np.isfinite(np.asarray(v))) for v in leaves)
    values = caustics(wall, source, theta1, 2)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree_util.tree_leaves(values))


def test_vmap_over_sources_matches_one_at_a_time():
    wall = Ellipse(10.0, 7.0, Pose((0.5, 0.0), 0.3))
    sources = [Source.point(2.0, 1.0), Source.point(-30.0, 4.0), Source.parallel(1.0)]
    theta1 = jnp.asarray(theta_grid(256))
    batch = Source(jnp.stack([s.xyw for s in sources]))
    many = eqx.filter_vmap(lambda s: caustics(wall, s, theta1, 2), in_axes=eqx.if_array(0))(batch)
    for i, s in enumerate(sources):
        one = caustics(wall, s, theta1, 2)
        np.testing.assert_array_equal(np.asarray(many.drawn[i]), np.asarray(one.drawn))
        np.testing.assert_allclose(np.asarray(many.points[i]), np.asarray(one.points), atol=1e-12)


def test_large_batches_shared_over_devices_match_small_ones():
    """A batch big enough to be chunked (and split over CPU devices) equals its pieces."""
    wall = Fourier(**FOURIER_COEFFS, pose=Pose((0.2, 0.1), 0.4))
    source = Source.point(-2.0, 3.0)
    theta1 = jnp.asarray(theta_grid(9001))  # not a multiple of the chunk: padding is cut
    whole = caustics(wall, source, theta1, 2)
    pieces = [caustics(wall, source, theta1[i:i + 500], 2) for i in range(0, 9001, 500)]
    for name in ("points", "lam", "chord", "drawn"):
        got = np.asarray(getattr(whole, name))
        want = np.concatenate([np.asarray(getattr(p, name)) for p in pieces], axis=1)
        np.testing.assert_allclose(got, want, atol=1e-12, err_msg=name)
    np.testing.assert_array_equal(np.asarray(whole.lit),
                                  np.concatenate([np.asarray(p.lit) for p in pieces]))
