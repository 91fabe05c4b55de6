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


def test_fourier_normal_form_matches_the_series_differentiated_by_hand():
    """h, h', rho = h + h'' and rho' = h' + h''' from the normal vector, no angle."""
    wall = Fourier(**FOURIER, pose=Pose((1.5, -0.7), 0.4))
    normal = np.stack([np.cos(THETA), np.sin(THETA)], 1)
    got = [np.asarray(v) for v in wall.normal_form(jnp.asarray(normal))]
    h, h1, h2 = fourier_closed_form(THETA, **FOURIER, rotation=0.4, center=(1.5, -0.7))
    # rho' by hand: the orders' (1 - k^2) k (s_k cos k phi - c_k sin k phi); the centre's
    # part of h' + h''' is zero.
    k = np.arange(2, 2 + len(FOURIER["c"]))[:, None]
    c, s = np.asarray(FOURIER["c"])[:, None], np.asarray(FOURIER["s"])[:, None]
    phi = THETA - 0.4
    rho1 = ((1 - k**2) * k * (-c * np.sin(k * phi) + s * np.cos(k * phi))).sum(0)
    for g, w in zip(got, (h, h1, h + h2, rho1)):
        np.testing.assert_allclose(g, w, atol=1e-12)


# Walls near their convexity limit too: rho down to 0.4 and 0.1 (r0 = 10).
EXIT_WALLS = {
    "fourier": dict(**FOURIER, rotation=0.3, center=(0.5, -0.5)),
    "fourier, rho 0.4": dict(r0=10.0, c=[3.2], s=[0.0], rotation=0.7, center=(-1.0, 0.5)),
    "fourier, rho 0.1": dict(r0=10.0, c=[3.3], s=[0.0]),
    "fourier, order 4, rho 1": dict(r0=10.0, c=[0.0, 0.0, 0.6], s=[0.0, 0.0, 0.0]),
}


def _exit_wall(params):
    return Fourier(params["r0"], params["c"], params["s"],
                   pose=Pose(params.get("center", (0.0, 0.0)), params.get("rotation", 0.0)))


def bisected_exit(params, p, u, steps=100):
    """The exits' normal angles (M,) by bisection of det(x(theta) - p, u) on the half
    turn n . u > 0, where it falls monotonically; x from the series differentiated by
    hand. p, u: (M, 2)."""
    phi = np.arctan2(u[:, 1], u[:, 0])
    lo, hi = phi - np.pi / 2, phi + np.pi / 2
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        h, h1, _ = fourier_closed_form(mid, **params)
        x = h * np.cos(mid) - h1 * np.sin(mid)
        y = h * np.sin(mid) + h1 * np.cos(mid)
        f = (x - p[:, 0]) * u[:, 1] - (y - p[:, 1]) * u[:, 0]
        lo, hi = np.where(f > 0, mid, lo), np.where(f > 0, hi, mid)
    return 0.5 * (lo + hi)


def _assert_exits(params, p, u, normal=None):
    wall = _exit_wall(params)
    args = [jnp.asarray(p), jnp.asarray(u)] + ([] if normal is None else [jnp.asarray(normal)])
    x, n, s = (np.asarray(v) for v in wall.exit_hit(*args))
    np.testing.assert_allclose(x, p + s[:, None] * u, atol=1e-10)
    assert np.all(s > 0)
    want = bisected_exit(params, p, u)
    got = np.arctan2(n[:, 1], n[:, 0])
    # float64 rounding of f near the root: ~1e-15 R over a slope rho (n . u) >= 1e-4 R.
    np.testing.assert_allclose(np.angle(np.exp(1j * (got - want))), 0.0, atol=1e-9)


@pytest.mark.parametrize("name", EXIT_WALLS)
def test_exit_from_a_wall_point_with_its_normal_down_to_grazing_rays(name):
    """The tracer's case: from x(theta0) with the normal there, at angles from head-on
    to 1e-4 rad off the tangent (chords down to 1e-5 R), the exit is where bisection on
    the hand-written series puts it (to 1e-9 rad), never the start point, which is also
    a root of the exit's equation. 2000 rays: on walls near their convexity limit a
    clipped Newton step once made a few in a thousand cycle between two wrong angles."""
    params = EXIT_WALLS[name]
    rng = np.random.default_rng(3)
    theta0 = rng.uniform(-np.pi, np.pi, 2000)
    off = np.pi / 2 - np.concatenate([rng.uniform(0, 1.5, 1500), np.full(500, 1e-4)])
    off *= rng.choice([-1.0, 1.0], off.size)
    start = np.asarray(_exit_wall(params).point(jnp.asarray(theta0)))
    normal = np.stack([np.cos(theta0), np.sin(theta0)], 1)
    u = -np.stack([np.cos(theta0 + off), np.sin(theta0 + off)], 1)  # inward, |off| < pi/2
    _assert_exits(params, start, u, normal)


@pytest.mark.parametrize("name", EXIT_WALLS)
def test_exit_from_interior_points_in_every_direction(name):
    """From points anywhere inside (a fraction 0 to 1 of the way from the centre to the
    wall, half of them within 1e-12 to 0.1 of it) in every direction, without a normal:
    the start from the mean circle."""
    params = EXIT_WALLS[name]
    rng = np.random.default_rng(4)
    wall = _exit_wall(params)
    center = np.asarray(wall.pose.center)
    rim = np.asarray(wall.point(jnp.asarray(rng.uniform(-np.pi, np.pi, 2000))))
    fraction = np.concatenate([rng.uniform(0, 1, 1000), 1 - 10 ** rng.uniform(-12, -1, 1000)])
    p = center + fraction[:, None] * (rim - center)
    angle = rng.uniform(-np.pi, np.pi, 2000)
    _assert_exits(params, p, np.stack([np.cos(angle), np.sin(angle)], 1))


def test_exit_second_derivatives_match_central_differences():
    """d/de and d2/de2 of the exit point, e moving wall coefficients, pose and start.

    Central differences with step 1e-3 carry a truncation error ~1e-6 (third and fourth
    derivatives of order one), far below the 1e-4 bound; a correction right only to first
    order would miss the second derivative by its own size."""
    theta0 = jnp.asarray([0.3, 2.0, -2.5])
    normal = jnp.stack([jnp.cos(theta0), jnp.sin(theta0)], -1)
    inward = -jnp.stack([jnp.cos(theta0 + 0.4), jnp.sin(theta0 + 0.4)], -1)
    base = Fourier(10.0, [0.3, 0.1], [0.1, 0.0], pose=Pose((0.0, 0.0), 0.3))

    def exit_point(e):
        wall = Fourier(10.0, [0.3 + e, 0.1], [0.1, 0.05 * e], pose=Pose((0.2 * e, 0.0), 0.3))
        start = base.point(theta0) + e * jnp.asarray([0.1, -0.2])
        return wall.exit_hit(start, inward, normal)[0]

    first = jax.jacfwd(exit_point)
    second = jax.jacfwd(first)
    step = 1e-3
    fd1 = (exit_point(step) - exit_point(-step)) / (2 * step)
    fd2 = (exit_point(step) - 2 * exit_point(0.0) + exit_point(-step)) / step**2
    np.testing.assert_allclose(np.asarray(first(0.0)), np.asarray(fd1), atol=1e-4)
    np.testing.assert_allclose(np.asarray(second(0.0)), np.asarray(fd2), atol=1e-4)
    assert np.abs(np.asarray(fd2)).max() > 0.05  # a second derivative that matters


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
