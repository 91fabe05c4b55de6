"""Walls: strictly convex curves given by their support function.

A wall is described by its support function h(theta), theta the angle of the outward
normal n = (cos, sin); t = (-sin, cos). Everything else follows from h and its
derivatives, which are taken by autodiff (never by hand):

- boundary point   x(theta) = h n + h' t
- radius of curvature rho(theta) = h + h''  (> 0 for a strictly convex wall)

A pose (centre c, rotation a) acts on the support function as
h(theta) = h_local(theta - a) + c . n(theta), so the formulas above hold in the cavity
frame with no further bookkeeping (a translation adds nothing to rho).

All methods are pure functions of the wall's array fields, broadcast over ``theta`` and
are safe under ``jit``, ``vmap`` and ``grad``.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit.optics.numerics import (
    cross,
    dot,
    perp,
    safe_arctan2,
    safe_div,
    safe_norm,
    safe_sqrt,
    unit,
)

__all__ = ["AbstractWall", "Circle", "Ellipse", "Fourier", "Pose", "check_convex"]

# The exit solve's bracketed Newton iteration stops once no normal turns by more than the
# tolerance, or after the step limit: every step that Newton does not take halves the
# bracket, and a taken step lies strictly inside it, so the bracket never stops shrinking
# unless Newton converges; the second-order correction in ``exit_hit`` then takes the
# error to machine precision.
_NEWTON_STEPS = 60
_NEWTON_TOLERANCE = 1e-9
# Newton steps taken before the bracketed loop, without its bookkeeping: from the start
# of ``_exit_start`` four reach 1e-9 rad on the walls of the tests, and the loop then
# only confirms it (benchmarks/bench_caustic.py prints the throughput).
_FREE_STEPS = 4
# A Newton step turns the normal by a rotation of at most this (radians); the rotation's
# Taylor series below turns it by 2e-7 rad less there (1e-10 at 0.5, 4e-13 at 0.3), which
# only moves the next step's start. The bracketed loop bisects instead of a clipped step.
_MAX_TURN = 1.0


def _is_traced(*values):
    return any(isinstance(v, jax.core.Tracer) for v in values)


class Pose(eqx.Module):
    """Where a wall sits in the cavity frame.

    Attributes:
        center: (2,) position of the wall's own origin, in length units.
        rotation: () rotation of the wall's own x axis, radians counter-clockwise.
    """

    center: jax.Array
    rotation: jax.Array

    def __init__(self, center=(0.0, 0.0), rotation=0.0):
        self.center = jnp.asarray(center, dtype=float)
        self.rotation = jnp.asarray(rotation, dtype=float)


class AbstractWall(eqx.Module):
    """A strictly convex wall given by its support function (see the module docstring)."""

    pose: eqx.AbstractVar[Pose]

    @abc.abstractmethod
    def local_support(self, phi):
        """Support function in the wall's own frame, at normal angles ``phi`` (radians)."""

    def support(self, theta):
        """Support function h(theta) in the cavity frame, length units."""
        return self.local_support(theta - self.pose.rotation) + dot(unit(theta), self.pose.center)

    def _support_and_slope(self, theta):
        return jax.jvp(self.support, (theta,), (jnp.ones_like(theta),))

    def support_derivatives(self, theta):
        """(h, h', h'') at ``theta``, by forward-mode autodiff of ``support``."""
        (h, h1), (_, h2) = jax.jvp(
            self._support_and_slope, (theta,), (jnp.ones_like(theta),)
        )
        return h, h1, h2

    def point(self, theta):
        """Boundary point x(theta) = h n + h' t; shape ``theta.shape + (2,)``."""
        h, h1 = self._support_and_slope(theta)
        n = unit(theta)
        c, s = n[..., 0], n[..., 1]
        return jnp.stack([h * c - h1 * s, h * s + h1 * c], axis=-1)

    def normal(self, theta):
        """Outward unit normal n(theta); shape ``theta.shape + (2,)``."""
        return unit(theta)

    def curvature_radius(self, theta):
        """Radius of curvature rho = h + h'' at ``theta``, length units."""
        h, _, h2 = self.support_derivatives(theta)
        return h + h2

    def mean_radius(self):
        """Perimeter / (2 pi), which is the mean of h over theta (Cauchy's formula).

        The trapezoid rule on 256 angles is exact for a Fourier wall of order < 256 and
        spectrally accurate for an ellipse.
        """
        phi = jnp.linspace(0.0, 2 * jnp.pi, 256, endpoint=False)
        return jnp.mean(self.local_support(phi))

    def signed_distance(self, p):
        """Distance from ``p`` (..., 2) to the wall: > 0 inside, < 0 outside.

        Inside, it is the distance to the nearest support line; outside, minus the
        distance to the wall (both are min over theta of h(theta) - n . p). A grid of
        2048 angles brackets the minimum and four Newton steps on its slope polish it.
        """
        p = jnp.asarray(p, dtype=float)
        grid = jnp.linspace(-jnp.pi, jnp.pi, 2048, endpoint=False)
        gap = self.support(grid) - jnp.einsum("...i,ji->...j", p, unit(grid))
        theta = grid[jnp.argmin(gap, axis=-1)]

        def slope_and_curvature(theta):
            h, h1, h2 = self.support_derivatives(theta)
            n = unit(theta)
            return h1 - dot(perp(n), p), h + h2 - (h - dot(n, p))

        for _ in range(4):
            g, g1 = slope_and_curvature(theta)
            theta = theta - safe_div(g, g1)
        return self.support(theta) - dot(unit(theta), p)

    def min_curvature_radius(self, samples=None):
        """(theta, rho) where rho = h + h'' is smallest on a dense grid of angles."""
        samples = samples or self._convexity_samples()
        theta = jnp.linspace(-jnp.pi, jnp.pi, samples, endpoint=False)
        rho = self.curvature_radius(theta)
        i = jnp.argmin(rho)
        return theta[i], rho[i]

    def _convexity_samples(self):
        return 64

    def exit(self, p, u):
        """Where the ray p + s u, from a point inside or on the wall, leaves it.

        Arguments:
            p: (..., 2) start point, inside the wall or on it.
            u: (..., 2) unit direction; from a point on the wall it must point inwards.

        Returns:
            (theta, s): the normal angle of the exit point and the distance to it.
        """
        _, normal, s = self.exit_hit(p, u)
        return safe_arctan2(normal[..., 1], normal[..., 0]), s

    def normal_form(self, normal):
        """(h, h', rho, rho') where the outward normal is the unit vector ``normal`` (..., 2).

        rho = h + h'' is the radius of curvature and rho' its slope in theta. This generic
        version takes the angle of ``normal`` and forward-mode derivatives of ``support``;
        a wall with a closed form in cos and sin (Fourier) overrides it without any
        trigonometry, which is what makes its exit solve cheap.
        """
        theta = safe_arctan2(normal[..., 1], normal[..., 0])
        (h, h1, h2), (_, _, h3) = jax.jvp(self.support_derivatives, (theta,),
                                          (jnp.ones_like(theta),))
        return h, h1, h + h2, h1 + h3

    def exit_hit(self, p, u, normal=None):
        """Like ``exit``, but returns (point (..., 2), outward normal (..., 2), distance).

        Arguments:
            p, u: as for ``exit``.
            normal: (..., 2) the outward normal at ``p`` where ``p`` is on the wall (the
                bounce tracer's case), or None. It only makes a better start.

        The bounce tracer uses this form: circles and ellipses give it in closed form
        without any trigonometry, which is most of the cost of a bounce.

        This generic version solves f(theta) = det(x(theta) - p, u) = 0 by Newton's
        method safeguarded by bisection, on the half turn where n . u > 0: there
        f' = -rho (n . u) < 0, so f is monotone and the exit is its only root. The
        iterate is the unit normal itself, turned by each step and halved between the
        bracket's ends by their normalised sum, so that no step takes a cosine or a sine.
        The root is then moved by a second-order correction that carries the derivatives
        (see ``_exit_correction``).
        """
        p0, u0, wall0, n0 = jax.lax.stop_gradient((p, u, self, normal))
        c, s = wall0._exit_start(p0, u0, n0)
        c, s = wall0._exit_solve(p0, u0, c, s)
        return self._exit_correction(p, u, jax.lax.stop_gradient(jnp.stack([c, s], -1)))

    def _exit_residual(self, p, u, c, s):
        """f = det(x - p, u) and its slope -rho (n . u) in theta, at the normal (c, s)."""
        h, h1, rho, _ = self.normal_form(jnp.stack([c, s], -1))
        x, y = h * c - h1 * s, h * s + h1 * c
        ux, uy = u[..., 0], u[..., 1]
        return (x - p[..., 0]) * uy - (y - p[..., 1]) * ux, -rho * (c * ux + s * uy)

    def _exit_start(self, p, u, normal):
        """A start (c, s) inside the half turn n . u > 0.

        From a wall point with normal n0, the exit normal of any circle tangent to the
        wall there: n0 reflected along the chord, n0 - 2 (n0 . u) u, right to second
        order for short chords (grazing rays) whatever the curvature. From an interior
        point, the exit from the circle of mean radius.
        """
        if normal is not None:
            k = 2 * dot(normal, u)
            c, s = normal[..., 0] - k * u[..., 0], normal[..., 1] - k * u[..., 1]
        else:
            q = p - self.pose.center
            b = dot(q, u)
            hit = q + (-b + safe_sqrt(b * b - dot(q, q) + self.mean_radius() ** 2))[..., None] * u
            norm = safe_norm(hit)
            c, s = safe_div(hit[..., 0], norm, 1.0), safe_div(hit[..., 1], norm)
        inside = c * u[..., 0] + s * u[..., 1] > 1e-12
        return jnp.where(inside, c, u[..., 0]), jnp.where(inside, s, u[..., 1])

    def _exit_solve(self, p, u, c, s):
        """The exit normal (c, s) from the start (c, s), to ``_NEWTON_TOLERANCE`` rad."""
        ux, uy = u[..., 0], u[..., 1]
        change = jnp.max(jnp.full_like(c, jnp.inf))
        for _ in range(_FREE_STEPS):
            f, f1 = self._exit_residual(p, u, c, s)
            step = -safe_div(f, f1)
            nc, ns = _turned(c, s, step)
            stays = nc * ux + ns * uy > 0
            c, s = jnp.where(stays, nc, c), jnp.where(stays, ns, s)
            # A step that would leave the half turn is not taken: that lane is not done.
            change = jnp.max(jnp.where(stays, jnp.abs(step), jnp.inf))

        def newton_or_bisect(state):
            i, c, s, lo_c, lo_s, hi_c, hi_s, _ = state
            f, f1 = self._exit_residual(p, u, c, s)
            up = f > 0  # f falls with theta: the root lies counter-clockwise of (c, s)
            lo_c, lo_s = jnp.where(up, c, lo_c), jnp.where(up, s, lo_s)
            hi_c, hi_s = jnp.where(up, hi_c, c), jnp.where(up, hi_s, s)
            step = -safe_div(f, f1)
            nc, ns = _turned(c, s, step)
            # Newton's step is taken where it lands strictly inside the bracket (an arc of
            # less than a half turn) and was not clipped; else the bracket is halved. A
            # step onto a bracket end would let the iterate cycle between the two ends
            # without the bracket ever shrinking (clipped steps do that on walls near
            # their convexity limit). A step too small to matter is always taken: rounding
            # in the test must not throw a converged lane out.
            inside = ((lo_c * ns - lo_s * nc > 0) & (nc * hi_s - ns * hi_c > 0)
                      & (jnp.abs(step) < _MAX_TURN))
            inside = inside | (jnp.abs(step) < _NEWTON_TOLERANCE)
            mid_c, mid_s = lo_c + hi_c, lo_s + hi_s
            mid = jnp.sqrt(jnp.maximum(mid_c * mid_c + mid_s * mid_s, 1e-300))
            nc = jnp.where(inside, nc, mid_c / mid)
            ns = jnp.where(inside, ns, mid_s / mid)
            return i + 1, nc, ns, lo_c, lo_s, hi_c, hi_s, jnp.max(jnp.abs(c * ns - s * nc))

        def not_done(state):
            i, *_, change = state
            return (i < _NEWTON_STEPS) & (change > _NEWTON_TOLERANCE)

        # The bracket starts as the half turn's ends, u turned by -90 and +90 degrees; the
        # loop does not run where the free steps have converged everywhere. (The start
        # change is built from c so that it varies like it: a shard_map over devices
        # needs the carry types to match.)
        _, c, s, *_ = jax.lax.while_loop(
            not_done, newton_or_bisect, (0, c, s, uy, -ux, -uy, ux, change)
        )
        return c, s

    def _exit_correction(self, p, u, n):
        """The exit (point, normal, distance) at the root n, with derivatives.

        n holds no derivatives; the root theta* + d moves with the wall, p and u. Two
        Newton steps with the slope held at its value, written out to second order in d:
        d1 = -F / F'0, d = d1 - ((F' - F'0) d1 + F'' d1^2 / 2) / F'0, with F and its
        theta-derivatives at n (F' = -rho (n . u), F'' = -rho' (n . u) - rho (t . u)).
        Then x = x(n) + x' d + x'' d^2 / 2 (x' = rho t, x'' = rho' t - rho n) and the
        normal n + t d - n d^2 / 2. The value is the root's; first and second derivatives
        in any parameter are those of the exact solution (each step adds one order),
        which the envelope's forward derivative and a gradient of it need. Written at n,
        no derivative passes through a cosine or through the iteration.
        """
        c, s = n[..., 0], n[..., 1]
        t = jnp.stack([-s, c], -1)
        h, h1, rho, rho1 = self.normal_form(n)
        x = h[..., None] * n + h1[..., None] * t
        nu, tu = dot(n, u), dot(t, u)
        f = cross(x - p, u)
        f1 = -rho * nu
        f2 = -rho1 * nu - rho * tu
        f1_0 = jax.lax.stop_gradient(f1)
        d1 = -safe_div(f, f1_0)
        d = d1 - safe_div((f1 - f1_0) * d1 + 0.5 * f2 * d1 * d1, f1_0)
        half = 0.5 * d * d
        x = x + (rho * d + rho1 * half)[..., None] * t - (rho * half)[..., None] * n
        normal = (1 - half)[..., None] * n + d[..., None] * t
        return x, normal, dot(x - p, u)

    def curvature_radius_at(self, normal):
        """Radius of curvature where the outward normal is the unit vector ``normal``."""
        return self.normal_form(normal)[2]


def _turned(c, s, angle):
    """The unit vector (c, s) turned by ``angle`` (clipped to +-_MAX_TURN), no cosine.

    cos and sin of the angle by their Taylor series to the 8th and 9th power (an angle
    short by 2e-7 rad at the clip, 1e-17 at 0.1 rad), and the result renormalised: it is
    a unit vector whatever the angle's error, and the iteration corrects that error at
    its next step.
    """
    a = jnp.clip(angle, -_MAX_TURN, _MAX_TURN)
    a2 = a * a
    ca = 1 - a2 / 2 * (1 - a2 / 12 * (1 - a2 / 30 * (1 - a2 / 56)))
    sa = a * (1 - a2 / 6 * (1 - a2 / 20 * (1 - a2 / 42 * (1 - a2 / 72))))
    c, s = c * ca - s * sa, s * ca + c * sa
    norm = jnp.sqrt(c * c + s * s)
    return c / norm, s / norm


def _exit_distance_quadratic(a, b, c):
    """Larger root of a s^2 + 2 b s + c = 0 with c <= 0, without cancellation."""
    disc = safe_sqrt(b * b - a * c)
    # b <= 0: the usual formula adds two non-negative terms; b > 0: rationalised.
    return jnp.where(b <= 0, safe_div(-b + disc, a), safe_div(-c, b + disc))


class Circle(AbstractWall):
    """Circle of radius ``radius`` (length units), h = radius."""

    radius: jax.Array
    pose: Pose

    def __init__(self, radius, pose=None):
        self.radius = jnp.asarray(radius, dtype=float)
        self.pose = pose if pose is not None else Pose()

    def __check_init__(self):
        if not _is_traced(self.radius) and not float(self.radius) > 0:
            raise ValueError(f"circle radius must be positive, got {float(self.radius)}")

    def local_support(self, phi):
        return self.radius + 0.0 * phi

    def exit_hit(self, p, u, normal=None):
        q = p - self.pose.center
        s = _exit_distance_quadratic(dot(u, u), dot(q, u), dot(q, q) - self.radius**2)
        hit = q + s[..., None] * u
        return hit + self.pose.center, hit / self.radius, s

    def curvature_radius_at(self, normal):
        return self.radius + 0.0 * normal[..., 0]


class Ellipse(AbstractWall):
    """Ellipse with semi-axis ``a`` along the rotation angle and ``b`` across it.

    Its support function (ERRATA E4) is h(phi) = sqrt(a^2 cos^2 phi + b^2 sin^2 phi).
    """

    a: jax.Array
    b: jax.Array
    pose: Pose

    def __init__(self, a, b, pose=None):
        self.a = jnp.asarray(a, dtype=float)
        self.b = jnp.asarray(b, dtype=float)
        self.pose = pose if pose is not None else Pose()

    def __check_init__(self):
        if not _is_traced(self.a, self.b) and not (float(self.a) > 0 and float(self.b) > 0):
            raise ValueError(
                f"ellipse semi-axes must be positive, got a={float(self.a)}, b={float(self.b)}"
            )

    def local_support(self, phi):
        return jnp.sqrt((self.a * jnp.cos(phi)) ** 2 + (self.b * jnp.sin(phi)) ** 2)

    def support(self, theta):
        # The same function as the generic one, written with the normal vector so that
        # the cos and sin of theta are the only trigonometry (they are shared with n).
        n = unit(theta)
        m = self._rotate(n, -1.0)
        return jnp.sqrt((self.a * m[..., 0]) ** 2 + (self.b * m[..., 1]) ** 2) + dot(
            n, self.pose.center
        )

    def _rotate(self, v, sign):
        c, s = jnp.cos(self.pose.rotation), sign * jnp.sin(self.pose.rotation)
        return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)

    def exit_hit(self, p, u, normal=None):
        q = self._rotate(p - self.pose.center, -1.0)
        w = self._rotate(u, -1.0)
        inv = jnp.stack([1 / self.a**2, 1 / self.b**2])
        s = _exit_distance_quadratic(dot(w * inv, w), dot(q * inv, w), dot(q * inv, q) - 1.0)
        hit = q + s[..., None] * w
        # The gradient of x^2/a^2 + y^2/b^2 is along the normal; it is never zero on the wall.
        grad = hit * inv
        normal = grad / jnp.sqrt(dot(grad, grad))[..., None]
        return self._rotate(hit, 1.0) + self.pose.center, self._rotate(normal, 1.0), s

    def curvature_radius_at(self, normal):
        # rho = a^2 b^2 / h^3, with h the support along the normal (in the local frame).
        m = self._rotate(normal, -1.0)
        h = jnp.sqrt((self.a * m[..., 0]) ** 2 + (self.b * m[..., 1]) ** 2)
        return (self.a * self.b) ** 2 / h**3


class Fourier(AbstractWall):
    """Wall with h(phi) = r0 + sum_{k=2}^{K} c_k cos(k phi) + s_k sin(k phi).

    Orders 0 and 1 are left out on purpose: order 1 is a translation, which the pose
    carries. ``c`` and ``s`` hold the coefficients of orders 2..K, in length units.
    Constructing a wall that is not strictly convex (min rho <= 0) raises ValueError
    naming the angle and rho there.
    """

    r0: jax.Array
    c: jax.Array
    s: jax.Array
    pose: Pose

    def __init__(self, r0, c=(), s=(), pose=None):
        self.r0 = jnp.asarray(r0, dtype=float)
        c = jnp.atleast_1d(jnp.asarray(c, dtype=float))
        s = jnp.atleast_1d(jnp.asarray(s, dtype=float))
        order = max(c.shape[0], s.shape[0], 1)
        self.c = jnp.zeros(order).at[: c.shape[0]].set(c)
        self.s = jnp.zeros(order).at[: s.shape[0]].set(s)
        self.pose = pose if pose is not None else Pose()

    def __check_init__(self):
        if not _is_traced(self.r0, self.c, self.s):
            check_convex(self)

    @property
    def orders(self):
        return jnp.arange(2, 2 + self.c.shape[0])

    def local_support(self, phi):
        # cos k phi and sin k phi by the angle-addition recurrence: one cos and one sin
        # instead of 2 (K - 1), with an error of a few ulps per order.
        return self.r0 + self._orders(jnp.cos(phi), jnp.sin(phi))[0]

    def _orders(self, c1, s1):
        """The orders' sum g = sum c_k cos k phi + s_k sin k phi, g', g + g'' and
        g' + g''' (their parts of h, h', rho and rho'), from cos phi and sin phi by the
        angle-addition recurrence. (XLA drops the parts a caller does not use.)"""
        ck, sk = c1, s1
        even = odd = curv = curv1 = 0.0 * c1
        for j in range(self.c.shape[0]):
            k = j + 2
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
            term = self.c[j] * ck + self.s[j] * sk
            slope = k * (self.s[j] * ck - self.c[j] * sk)
            even, odd = even + term, odd + slope
            curv, curv1 = curv + (1 - k * k) * term, curv1 + (1 - k * k) * slope
        return even, odd, curv, curv1

    def _support_and_slope(self, theta):
        h, h1, _ = self._closed_form(theta)
        return h, h1

    def _closed_form(self, theta):
        """(h, h', (cos theta, sin theta)) of the posed wall at ``theta``, from one cosine
        and one sine of theta: the generic forms (forward-mode derivatives of ``support``)
        evaluate the trigonometry of theta and of theta - rotation several times over, on
        every ray. The exit solve needs no theta at all: see ``normal_form``."""
        c, s = jnp.cos(theta), jnp.sin(theta)
        h, h1, _, _ = self._posed(c, s)
        return h, h1, (c, s)

    def _posed(self, c, s):
        """(h, h', rho, rho') of the posed wall where the normal is (c, s)."""
        cr, sr = jnp.cos(self.pose.rotation), jnp.sin(self.pose.rotation)
        # cos and sin of phi = theta - rotation by angle addition
        even, odd, curv, curv1 = self._orders(c * cr + s * sr, s * cr - c * sr)
        cx, cy = self.pose.center[0], self.pose.center[1]
        # the centre's part: centre . n and its slope (a translation adds nothing to rho)
        return (self.r0 + even + c * cx + s * cy, odd + c * cy - s * cx, self.r0 + curv,
                curv1)

    def normal_form(self, normal):
        # From the normal's own components: no angle, no cosine (the exit solve's loop).
        return self._posed(normal[..., 0], normal[..., 1])

    def point(self, theta):
        h, h1, (c, s) = self._closed_form(theta)
        return jnp.stack([h * c - h1 * s, h * s + h1 * c], axis=-1)

    def _convexity_samples(self):
        # rho is a trigonometric polynomial of order K: 64 samples per order find its
        # minimum to well under 1e-3 of its range.
        return 64 * (int(self.c.shape[0]) + 2)


def check_convex(wall):
    """Raise ValueError unless the wall is strictly convex (rho > 0 everywhere).

    The message names the angle (degrees) and the value of rho where it is smallest.
    """
    theta, rho = (float(v) for v in wall.min_curvature_radius())
    if not np.isfinite(rho) or rho <= 0:
        raise ValueError(
            f"wall is not convex: radius of curvature rho = {rho:.6g} "
            f"at theta = {np.degrees(theta):.3f} deg (rho = h + h'' must be > 0)"
        )
    return wall
