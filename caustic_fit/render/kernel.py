"""The per-chunk ray kernel: the footprint curve as fast ray kernels, the sampling of the
source, and the trace of one chunk of rays to the floor.

The wall kernels give exits and chords in the wall's own frame, in float32, with no
angles for conics: closed-form exits for circles and ellipses and a safeguarded Newton
iteration for Fourier walls.

How a ray is traced. A vertical wall keeps a ray's vertical component, so a 3D ray is its
horizontal projection (a 2D ray, unit direction u) plus the height, which falls linearly
with the horizontal path length. A ray therefore carries ``ell``, the horizontal distance
it still has to go before it reaches z = 0. Each leg runs to the next crossing of the
footprint curve, at distance s: if ell <= s the ray lands on the plane at p + ell u,
otherwise it meets the wall there, at height ell * slope in (0, D), reflects (the 2D
mirror law about the wall's normal), and goes on with ell - s. A ray that meets the
footprint curve above the rim (height >= D) passes over it: from inside, it leaves the
cup; from outside, it enters. A ray from outside that meets the curve below the rim hits
the outer face and is dropped (the wall is opaque).

Sampling (as the physics says). A point source emits uniformly in solid angle: directions
are drawn uniformly inside a cone that contains every ray able to reach the floor inside
the cup (the lower hemisphere for a lamp inside the footprint, otherwise the cone tangent
to a sphere around the opening); every ray carries the same weight I0 * Omega / N.
Parallel light crosses the rim plane uniformly over the opening (rejection sampling in
the footprint's bounding box), weight E * A / N. Rays that do not land on the floor
inside the cup (the table outside, the sky) are dropped from the Monte Carlo: the table
and the walls are shaded in closed form per pixel (``shading``), which costs no rays and
no noise.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit.optics.wall import Circle, Ellipse, Fourier

__all__ = ["F32", "TINY", "Light", "WallKernel", "make_light", "trace_chunk"]

F32 = jnp.float32
_FOURIER_STEPS = 12  # Newton steps of the Fourier exit (converged in float64 from any start)
TINY = 1e-30
"""A floor for denominators and norms, so that nothing divides by zero."""


def _cos_sin(d):
    """cos and sin of |d| <= pi/2 by Taylor series to order 13 (error < 1e-9), renormalised."""
    d2 = d * d
    c = 1 + d2 * (-1 / 2 + d2 * (1 / 24 + d2 * (-1 / 720 + d2 * (1 / 40320 + d2 * (
        -1 / 3628800 + d2 * (1 / 479001600))))))
    s = d * (1 + d2 * (-1 / 6 + d2 * (1 / 120 + d2 * (-1 / 5040 + d2 * (1 / 362880 + d2 * (
        -1 / 39916800 + d2 * (1 / 6227020800)))))))
    norm = jax.lax.rsqrt(c * c + s * s)
    return c * norm, s * norm


class WallKernel(eqx.Module):
    """The footprint curve as fast ray kernels, in the wall's own frame.

    ``params``: circle [R]; ellipse [a, b]; fourier [r0, c2..cK, s2..sK]. Points go to the
    local frame with ``to_local`` (subtract the centre, undo the rotation).
    """

    kind: str = eqx.field(static=True)
    order: int = eqx.field(static=True)
    params: jax.Array
    center: jax.Array
    rot: jax.Array  # (cos, sin) of the wall's rotation

    @classmethod
    def from_wall(cls, wall, dtype=F32):
        a = float(wall.pose.rotation)
        rot = jnp.asarray([math.cos(a), math.sin(a)], dtype)
        center = jnp.asarray(np.asarray(wall.pose.center), dtype)
        if isinstance(wall, Circle):
            return cls("circle", 0, jnp.asarray([float(wall.radius)], dtype), center, rot)
        if isinstance(wall, Ellipse):
            params = jnp.asarray([float(wall.a), float(wall.b)], dtype)
            return cls("ellipse", 0, params, center, rot)
        if isinstance(wall, Fourier):
            c, s = np.asarray(wall.c), np.asarray(wall.s)
            p = np.concatenate([[float(wall.r0)], c, s])
            return cls("fourier", len(c), jnp.asarray(p, dtype), center, rot)
        raise TypeError(f"no ray kernel for {type(wall).__name__}")

    # frames -----------------------------------------------------------------------------
    def to_local(self, x, y):
        x, y = x - self.center[0], y - self.center[1]
        return self.rot[0] * x + self.rot[1] * y, -self.rot[1] * x + self.rot[0] * y

    def dir_to_local(self, x, y):
        return self.rot[0] * x + self.rot[1] * y, -self.rot[1] * x + self.rot[0] * y

    def to_world(self, x, y):
        return (self.rot[0] * x - self.rot[1] * y + self.center[0],
                self.rot[1] * x + self.rot[0] * y + self.center[1])

    def dir_to_world(self, x, y):
        return self.rot[0] * x - self.rot[1] * y, self.rot[1] * x + self.rot[0] * y

    # Fourier series ----------------------------------------------------------------------
    def _series(self, c1, s1):
        """h, h', h'' of the Fourier wall at the angle whose (cos, sin) is (c1, s1)."""
        K = self.order
        r0, cs, ss = self.params[0], self.params[1:1 + K], self.params[1 + K:]
        h, h1, h2 = r0 + 0 * c1, 0 * c1, 0 * c1
        ck, sk = c1, s1  # cos k theta, sin k theta by the angle-addition recurrence
        for k in range(2, K + 2):
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
            a, b = cs[k - 2], ss[k - 2]
            h = h + a * ck + b * sk
            h1 = h1 + k * (b * ck - a * sk)
            h2 = h2 - k * k * (a * ck + b * sk)
        return h, h1, h2

    # kernels (local frame) ---------------------------------------------------------------
    def exit(self, px, py, ux, uy):
        """Exit of the ray p + s u (u unit) from inside or from a wall point heading inwards.

        Returns (s, nx, ny): the distance and the outward unit normal at the exit.
        """
        if self.kind == "circle":
            R = self.params[0]
            b = px * ux + py * uy
            c = px * px + py * py - R * R
            disc = jnp.sqrt(jnp.maximum(b * b - c, 0))
            # larger root without cancellation (as in caustic_fit.optics.wall)
            s = jnp.where(b <= 0, disc - b, -c / jnp.maximum(b + disc, TINY))
            return s, (px + s * ux) / R, (py + s * uy) / R
        if self.kind == "ellipse":
            ia, ib = 1 / self.params[0], 1 / self.params[1]
            wx, wy, qx, qy = ux * ia, uy * ib, px * ia, py * ib
            A = wx * wx + wy * wy
            B = qx * wx + qy * wy
            C = qx * qx + qy * qy - 1
            disc = jnp.sqrt(jnp.maximum(B * B - A * C, 0))
            s = jnp.where(B <= 0, (disc - B) / A, -C / jnp.maximum(B + disc, TINY))
            nx, ny = (px + s * ux) * ia * ia, (py + s * uy) * ib * ib
            norm = jnp.sqrt(nx * nx + ny * ny)
            return s, nx / norm, ny / norm
        return self._fourier_exit(px, py, ux, uy)

    def _fourier_exit(self, px, py, ux, uy):
        # f(theta) = det(x(theta) - p, u) is decreasing on the half turn where n . u > 0
        # (f' = -rho n.u) and the exit is its only root there: Newton, kept inside a
        # shrinking bracket by bisection; the start is the exit from the circle r0. The
        # angle is theta = phi + d with phi the direction of u and |d| <= pi/2, and
        # (cos, sin) theta is u turned by d with polynomial cos and sin of d: XLA's own
        # trigonometric functions are slow on the CPU and its fusion repeats them.
        r0 = self.params[0]
        b = px * ux + py * uy
        c = px * px + py * py - r0 * r0
        s0 = jnp.sqrt(jnp.maximum(b * b - c, 0)) - b
        hx, hy = px + s0 * ux, py + s0 * uy
        half = np.float32(np.pi / 2)
        d = jnp.clip(jnp.arctan2(ux * hy - uy * hx, ux * hx + uy * hy), -half, half)

        def turn(d):
            cd, sd = _cos_sin(d)
            return ux * cd - uy * sd, uy * cd + ux * sd

        lo, hi = -half + 0 * d, half + 0 * d
        for _ in range(_FOURIER_STEPS):
            c1, s1 = turn(d)
            h, h1, h2 = self._series(c1, s1)
            f = (h * c1 - h1 * s1 - px) * uy - (h * s1 + h1 * c1 - py) * ux
            fp = -(h + h2) * (c1 * ux + s1 * uy)
            lo, hi = jnp.where(f > 0, d, lo), jnp.where(f > 0, hi, d)
            new = d - f / jnp.where(fp == 0, -TINY, fp)
            # inclusive: once converged, the step lands on the bracket's end it just set
            d = jnp.where((new >= lo) & (new <= hi), new, 0.5 * (lo + hi))
        c1, s1 = turn(d)
        h, h1, _ = self._series(c1, s1)
        s = (h * c1 - h1 * s1 - px) * ux + (h * s1 + h1 * c1 - py) * uy
        return s, c1, s1

    def chord(self, px, py, ux, uy):
        """Both crossings of the whole line p + s u (u unit) with the footprint curve.

        Returns (s_in, s_out, hit, (nx_in, ny_in), (nx_out, ny_out)): the line enters at
        s_in and leaves at s_out (s_in < s_out) when ``hit``; outward normals there.
        Where the line misses, ``hit`` is False and the rest is finite but meaningless.
        """
        if self.kind in ("circle", "ellipse"):
            ia = 1 / self.params[0]
            ib = ia if self.kind == "circle" else 1 / self.params[1]
            wx, wy, qx, qy = ux * ia, uy * ib, px * ia, py * ib
            A = wx * wx + wy * wy
            B = qx * wx + qy * wy
            C = qx * qx + qy * qy - 1
            disc2 = B * B - A * C
            hit = disc2 > 0
            disc = jnp.sqrt(jnp.maximum(disc2, 0))
            s_in, s_out = (-B - disc) / A, (-B + disc) / A

            def normal(s):
                nx, ny = (px + s * ux) * ia * ia, (py + s * uy) * ib * ib
                norm = jnp.maximum(jnp.sqrt(nx * nx + ny * ny), TINY)
                return nx / norm, ny / norm

            return s_in, s_out, hit, normal(s_in), normal(s_out)
        # Fourier: the support points x(theta_m), x(theta_m + pi) of the line's normal m
        # bound the width of the body across the line; the point of their segment on the
        # line is inside (convexity), and the exits from it both ways are the crossings.
        mx, my = -uy, ux
        cpos = mx * px + my * py
        hp, hp1, _ = self._series(mx, my)
        hm, hm1, _ = self._series(-mx, -my)
        xp, yp = hp * mx - hp1 * my, hp * my + hp1 * mx
        xm, ym = -hm * mx + hm1 * my, -hm * my - hm1 * mx
        width = hp + hm
        hit = (cpos > -hm) & (cpos < hp)
        t = jnp.clip((cpos + hm) / width, 0.0, 1.0)
        qx, qy = xm + t * (xp - xm), ym + t * (yp - ym)
        qx, qy = jnp.where(hit, qx, 0 * qx), jnp.where(hit, qy, 0 * qy)
        sq = (qx - px) * ux + (qy - py) * uy
        sf, nxo, nyo = self._fourier_exit(qx, qy, ux, uy)
        sb, nxi, nyi = self._fourier_exit(qx, qy, -ux, -uy)
        return sq - sb, sq + sf, hit, (nxi, nyi), (nxo, nyo)

    def inside(self, px, py):
        """Whether p (local frame) is strictly inside the footprint."""
        if self.kind == "circle":
            return px * px + py * py < self.params[0] ** 2
        if self.kind == "ellipse":
            return (px / self.params[0]) ** 2 + (py / self.params[1]) ** 2 < 1
        s_in, s_out, hit, _, _ = self.chord(px, py, 1.0 + 0 * px, 0 * px)
        return hit & (s_in < 0) & (s_out > 0)

    def gauge(self, px, py):
        """|p| / (distance from the centre to the wall toward p): < 1 inside, > 1 outside."""
        r = jnp.sqrt(px * px + py * py)
        safe = jnp.maximum(r, TINY)
        ux, uy = jnp.where(r > 0, px / safe, 1.0), jnp.where(r > 0, py / safe, 0.0)
        s, _, _ = self.exit(0 * px, 0 * py, ux, uy)
        return r / s


class Light(eqx.Module):
    """What the tracer kernel needs about the source, in the wall's local frame (float32).

    mode: "inside" (lamp inside the footprint or on it), "outside" (lamp outside, above
    the rim) or "parallel". For lamps: S, H and the sampling cone (axis, e1, e2, cos_a);
    for the sun: the travel direction u (unit, 2D), the slope tan(e) and the bounding box.
    """

    mode: str = eqx.field(static=True)
    S: jax.Array
    H: jax.Array
    D: jax.Array
    axis: jax.Array
    e1: jax.Array
    e2: jax.Array
    cos_a: jax.Array
    u: jax.Array
    slope: jax.Array
    box: jax.Array
    weight: jax.Array  # flux per sampled ray, in E_ref * mm^2


def make_light(scene, kernel, rays):
    """Set up the sampling of the source for ``rays`` rays (float64 geometry here)."""
    wall, D = scene.wall, scene.wall_height
    c = np.asarray(wall.pose.center, float)
    a = float(wall.pose.rotation)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])  # to local
    theta = np.linspace(-np.pi, np.pi, 2048, endpoint=False)
    pts = (np.asarray(wall.point(jnp.asarray(theta))) - c) @ rot.T
    r_max = float(np.max(np.hypot(pts[:, 0], pts[:, 1]))) * 1.001
    box = np.array([pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max()])
    box = box + np.array([-1, 1, -1, 1]) * 1e-3 * r_max
    zeros3 = np.zeros(3)
    if scene.is_parallel:
        e = scene.elevation
        frm = float(scene.source.from_angle(wall))
        u = rot @ -np.array([math.cos(frm), math.sin(frm)])
        area = (box[1] - box[0]) * (box[3] - box[2])
        mode = "parallel"
        S, H, axis, e1, e2, cos_a = np.zeros(2), 0.0, zeros3, zeros3, zeros3, 0.0
        slope = min(math.tan(e), 1e12)
        weight = area / rays
    else:
        S = rot @ (np.asarray(scene.source.position, float) - c)
        H = scene.height
        gap = float(wall.signed_distance(scene.source.position))
        mode = "inside" if gap >= -1e-9 * float(wall.mean_radius()) else "outside"
        to_opening = np.array([-S[0], -S[1], D - H])
        dist = float(np.linalg.norm(to_opening))
        if mode == "inside" or dist <= r_max:
            axis, cos_a = np.array([0.0, 0.0, -1.0]), 0.0  # the lower hemisphere
        else:
            axis, cos_a = to_opening / dist, math.sqrt(1 - (r_max / dist) ** 2)
        e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        d_c = math.sqrt(float(S @ S) + H * H)  # distance to the footprint centre's foot
        intensity = d_c**3 / H  # radiant intensity giving E_ref = 1 at the centre
        weight = intensity * 2 * math.pi * (1 - cos_a) / rays
        u, slope = np.array([1.0, 0.0]), 1.0
    f = lambda v: jnp.asarray(v, F32)  # noqa: E731
    return Light(mode, f(S), f(H), f(D), f(axis), f(e1), f(e2), f(cos_a), f(u), f(slope),
                 f(box), f(weight))


def trace_chunk(kernel, light, key, n, valid, bounces):
    """Trace ``n`` rays; the first ``valid`` of them count (the rest weigh nothing).

    Returns (x, y, order, weight) of the landing points in the wall's local frame, mm:
    ``order`` is the number of wall hits before landing on the floor inside the cup, -1
    for rays that never land there (their weight is 0). ``weight`` is before the
    reflectivity (the caller multiplies by r^order).
    """
    xi = jax.random.uniform(key, (2, n), dtype=F32)
    live = jnp.arange(n) < valid
    if light.mode == "parallel":
        # uniform over the opening: the rim plane z = D crossed inside the footprint
        b = light.box
        px = b[0] + (b[1] - b[0]) * xi[0]
        py = b[2] + (b[3] - b[2]) * xi[1]
        ux, uy = light.u[0] + 0 * px, light.u[1] + 0 * px
        live = live & kernel.inside(px, py)
        ell = light.D / light.slope + 0 * px  # horizontal way left to the plane z = 0
        s, nx, ny = kernel.exit(px, py, ux, uy)
        escape = jnp.zeros(n, bool)
    else:
        # uniform in solid angle inside the cone (axis, cos_a)
        cz = 1 - xi[0] * (1 - light.cos_a)
        sz = jnp.sqrt(jnp.maximum(1 - cz * cz, 0))
        phi = np.float32(2 * np.pi) * xi[1]
        cp, sp = jnp.cos(phi), jnp.sin(phi)
        d = [cz * light.axis[i] + sz * (cp * light.e1[i] + sp * light.e2[i]) for i in range(3)]
        hn = jnp.sqrt(d[0] * d[0] + d[1] * d[1])
        down = -d[2]
        live = live & (down > 0)
        safe_hn = jnp.maximum(hn, TINY)
        ux, uy = jnp.where(hn > 0, d[0] / safe_hn, 1.0), jnp.where(hn > 0, d[1] / safe_hn, 0.0)
        run = hn / jnp.maximum(down, TINY)  # horizontal distance per unit of height
        ell = light.H * run
        ell_rim = (light.H - light.D) * run  # where the ray is at the rim's height
        px, py = light.S[0] + 0 * ux, light.S[1] + 0 * ux
        if light.mode == "inside":
            s, nx, ny = kernel.exit(px, py, ux, uy)
            escape = s <= ell_rim  # meets the curve above the rim: leaves the cup
        else:
            s_in, s, hit, _, (nx, ny) = kernel.chord(px, py, ux, uy)
            # enters over the near rim (height >= D there) and before it lands
            live = live & hit & (s_in > 0) & (s_in <= ell_rim) & (ell > s_in)
            escape = s <= ell_rim  # passes over the far rim too
    order = jnp.full(n, -1, jnp.int32)
    lx, ly = jnp.zeros(n, F32), jnp.zeros(n, F32)
    alive = live
    for k in range(bounces + 1):
        land = alive & (ell <= s)
        lx, ly = jnp.where(land, px + ell * ux, lx), jnp.where(land, py + ell * uy, ly)
        order = jnp.where(land, k, order)
        alive = alive & ~land
        if k == 0:
            alive = alive & ~escape
        if k == bounces:
            break
        px, py, ell = px + s * ux, py + s * uy, ell - s
        dn = 2 * (ux * nx + uy * ny)
        ux, uy = ux - dn * nx, uy - dn * ny
        s, nx, ny = kernel.exit(px, py, ux, uy)
    weight = jnp.where(order >= 0, light.weight, 0.0).astype(F32)
    return lx, ly, order, weight
