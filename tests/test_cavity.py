"""Walls against closed forms and brute force: support derivatives, points, exits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from caustic_fit import Circle, Ellipse, Fourier, Pose, check_convex
from caustic_fit.optics.numerics import safe_arctan2, safe_div, safe_norm, safe_sqrt

THETA = np.linspace(-np.pi, np.pi, 997, endpoint=False)
FOURIER = dict(r0=10.0, c=[0.3, 0.1, -0.05], s=[0.1, 0.0, 0.02])


def fourier_closed_form(theta, r0, c, s, rotation=0.0, center=(0.0, 0.0)):
    """h, h', h'' of a Fourier wall, differentiated by hand (the series is trivial)."""
    phi = theta - rotation
    k = np.arange(2, 2 + len(c))[:, None]
    c, s = np.asarray(c)[:, None], np.asarray(s)[:, None]
    cos, sin = np.cos(k * phi), np.sin(k * phi)
    cx, cy = center
    h = r0 + (c * cos + s * sin).sum(0) + cx * np.cos(theta) + cy * np.sin(theta)
    h1 = (k * (-c * sin + s * cos)).sum(0) - cx * np.sin(theta) + cy * np.cos(theta)
    h2 = (-(k**2) * (c * cos + s * sin)).sum(0) - cx * np.cos(theta) - cy * np.sin(theta)
    return h, h1, h2


def test_fourier_derivatives_match_the_series_differentiated_by_hand():
    pose = Pose((1.5, -0.7), 0.4)
    wall = Fourier(**FOURIER, pose=pose)
    got = wall.support_derivatives(jnp.asarray(THETA))
    want = fourier_closed_form(THETA, **FOURIER, rotation=0.4, center=(1.5, -0.7))
    # float64 sums of a few terms: agreement to a few ulps of r0.
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), w, atol=1e-12)


@pytest.mark.parametrize("a, b, rotation", [(10.0, 7.0, 0.0), (10.0, 7.0, 0.7), (6.0, 9.0, -1.2)])
def test_ellipse_points_and_curvature_match_the_closed_forms(a, b, rotation):
    """ERRATA E4: x = (a^2 cos, b^2 sin) / h in the ellipse's frame; rho = a^2 b^2 / h^3."""
    center = np.array([2.0, -1.0])
    wall = Ellipse(a, b, Pose(center, rotation))
    phi = THETA - rotation
    h = np.sqrt((a * np.cos(phi)) ** 2 + (b * np.sin(phi)) ** 2)
    local = np.stack([a**2 * np.cos(phi), b**2 * np.sin(phi)], 1) / h[:, None]
    rot = np.array([[np.cos(rotation), -np.sin(rotation)], [np.sin(rotation), np.cos(rotation)]])
    want = local @ rot.T + center
    np.testing.assert_allclose(np.asarray(wall.point(jnp.asarray(THETA))), want, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(wall.curvature_radius(jnp.asarray(THETA))), a**2 * b**2 / h**3, rtol=1e-12
    )


def brute_force_exit(wall, p, u, samples=8192, steps=60):
    """Distance to the exit by bisection on an inside test over a dense grid of support lines."""
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    h = np.asarray(wall.support(jnp.asarray(theta)))
    n = np.stack([np.cos(theta), np.sin(theta)], 1)

    def inside(q):
        return np.all(n @ q <= h)

    lo, hi = 0.0, 4 * float(wall.mean_radius())
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(p + mid * u) else (lo, mid)
    return lo


WALLS = {
    "circle": Circle(10.0, Pose((1.0, 2.0))),
    "ellipse": Ellipse(10.0, 6.0, Pose((-1.0, 0.5), 0.6)),
    "fourier": Fourier(**FOURIER, pose=Pose((0.5, -0.5), 0.3)),
}


@pytest.mark.parametrize("name", WALLS)
def test_exit_lands_on_the_wall_where_brute_force_finds_it(name):
    wall = WALLS[name]
    rng = np.random.default_rng(1)
    center = np.asarray(wall.pose.center)
    p = center + rng.uniform(-4, 4, size=(12, 2))
    angle = rng.uniform(-np.pi, np.pi, 12)
    u = np.stack([np.cos(angle), np.sin(angle)], 1)
    theta, s = (np.asarray(v) for v in wall.exit(jnp.asarray(p), jnp.asarray(u)))
    x = np.asarray(wall.point(jnp.asarray(theta)))
    # Exact conditions of the exit: on the ray, ahead, and leaving (n . u > 0).
    np.testing.assert_allclose(x, p + s[:, None] * u, atol=1e-10)
    assert np.all(np.cos(theta) * u[:, 0] + np.sin(theta) * u[:, 1] > 0)
    # The brute force resolves the wall to about h * (pi / 8192)^2 / 2 ~ 7e-7 radius.
    want = np.array([brute_force_exit(wall, pi, ui) for pi, ui in zip(p, u)])
    np.testing.assert_allclose(s, want, atol=2e-6 * 10)


@pytest.mark.parametrize("name", WALLS)
def test_exit_from_a_wall_point_skips_the_start(name):
    wall = WALLS[name]
    theta0 = jnp.asarray([0.3, 2.0, -2.5])
    start = wall.point(theta0)
    inward = -jnp.stack([jnp.cos(theta0 + 0.4), jnp.sin(theta0 + 0.4)], -1)
    theta, s = wall.exit(start, inward)
    assert np.all(np.asarray(s) > 1.0)
    np.testing.assert_allclose(
        np.asarray(wall.point(theta)), np.asarray(start + s[:, None] * inward), atol=1e-10
    )


def test_mean_radius_is_perimeter_over_two_pi():
    # Perimeter of a dense polygon on the exact ellipse: error ~ a (2 pi / n)^2 / 24 ~ 1e-11.
    a, b = 10.0, 6.0
    t = np.linspace(0, 2 * np.pi, 200001)
    perimeter = np.sum(np.hypot(np.diff(a * np.cos(t)), np.diff(b * np.sin(t))))
    assert float(Ellipse(a, b, Pose((3.0, 1.0), 0.5)).mean_radius()) == pytest.approx(
        perimeter / (2 * np.pi), rel=1e-10
    )
    assert float(Fourier(**FOURIER).mean_radius()) == pytest.approx(10.0, rel=1e-14)


@pytest.mark.parametrize(
    "p, want", [((1.0, 2.0), 10.0), ((4.0, 6.0), 5.0), ((1.0, 17.0), -5.0), ((13.0, 2.0), -2.0)]
)
def test_signed_distance_of_a_circle(p, want):
    wall = Circle(10.0, Pose((1.0, 2.0)))
    assert float(wall.signed_distance(jnp.asarray(p))) == pytest.approx(want, abs=1e-12)


def test_a_wall_that_is_not_convex_is_refused_with_theta_and_rho():
    # rho = r0 - 3 c2 cos 2 theta is smallest at theta = 0 (and 180 deg): 10 - 3.6 * 3 = -0.8.
    with pytest.raises(ValueError, match=r"not convex: .*rho = -0\.8 at theta = (0\.000|-?180\.000) deg"):
        Fourier(10.0, [3.6])
    check_convex(Fourier(10.0, [3.3]))  # rho >= 0.1 > 0: accepted


@pytest.mark.parametrize(
    "make, match",
    [(lambda: Circle(-1.0), "radius must be positive"),
     (lambda: Ellipse(3.0, 0.0), "semi-axes must be positive")],
)
def test_impossible_sizes_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize(
    "fn, args",
    [(safe_sqrt, (0.0,)), (safe_div, (1.0, 0.0)), (safe_arctan2, (0.0, 0.0)),
     (lambda v: safe_norm(jnp.stack([v, v])), (0.0,))],
)
def test_safe_ops_have_finite_gradients_at_their_singular_point(fn, args):
    grads = jax.grad(lambda *a: fn(*a), argnums=tuple(range(len(args))))(*map(jnp.asarray, args))
    assert all(np.isfinite(np.asarray(g)) for g in grads)
