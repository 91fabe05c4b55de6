"""Shading of each pixel in closed form: what the camera sees there and how it is lit.

The table, the inner and outer faces of the wall and the rim get their direct light in
closed form (with the cup's shadow), per pixel at its centre; the floor's light comes
from the Monte Carlo tracer (``tracer``). Irradiance is measured in units of E_ref, the
direct irradiance the source would give an unshadowed horizontal surface at the
footprint's centre (point source) or any horizontal surface (sun).

Antialiasing. Each photon is splatted bilinearly (a tent kernel of 1 px), so a pixel on
the floor's edge gets the floor's light of the part of its footprint that is floor; the
other surfaces add their radiance weighted by the rest of the same footprint (the tent's
share, in closed form from the pixel's signed distance to the floor's outline curve), so
the edge is antialiased like the splat (``shade``, ``floor_share``). The other edges (the
rim's outer edge, the table) are shaded at pixel centres: hard, but with no dark line.
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from caustic_fit.render.camera import Orthographic
from caustic_fit.render.kernel import TINY, WallKernel

__all__ = ["FLOOR", "INNER", "OUTER", "RIM", "SKY", "TABLE", "floor_share", "rim_glints",
           "shade", "tent_share"]

FLOOR, TABLE, INNER, OUTER, RIM, SKY = range(6)


@eqx.filter_jit
def _see(kernel, camera, D, rim_gauge, plane_density=False):
    """What each pixel sees: (surface (H, W) int, point (H, W, 3) mm, normal (H, W, 2)),
    and with ``plane_density`` the floor's pixels per mm^2 where each pixel's ray meets the
    plane z = 0, seen or not (meaningless for the sky's pixels).

    The camera's ray comes down to the rim plane z = D (nothing is higher); from there its
    horizontal line either lies inside the footprint (it goes on to the far inner wall or
    to the floor) or outside (to the outer face or to the table). The rim top is the band
    of the plane z = D just outside the footprint, ``rim_gauge`` = 1 + width / R wide.
    """
    H, W = camera.height, camera.width
    v, u = jnp.meshgrid(jnp.arange(H, dtype=float), jnp.arange(W, dtype=float), indexing="ij")
    origin, d = camera.pixel_rays(jnp.stack([u, v], -1), D + 1.0)
    down = -d[..., 2]
    t = (origin[..., 2] - D) / jnp.maximum(down, TINY)
    P = origin + t[..., None] * d
    hn = jnp.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    vertical = hn < 1e-9
    safe = jnp.maximum(hn, TINY)
    ux, uy = jnp.where(vertical, 1.0, d[..., 0] / safe), jnp.where(vertical, 0.0, d[..., 1] / safe)
    to_floor = jnp.where(vertical, 0.0, D * hn / jnp.maximum(down, TINY))
    lx, ly = kernel.to_local(P[..., 0], P[..., 1])
    lux, luy = kernel.dir_to_local(ux, uy)
    s_in, s_out, hit, n_in, n_out = kernel.chord(lx, ly, lux, luy)
    inside = kernel.inside(lx, ly)
    rim = ~inside & (kernel.gauge(lx, ly) < rim_gauge)
    to_inner = inside & ~vertical & (s_out < to_floor)
    to_outer = ~inside & ~vertical & hit & (s_in > 0) & (s_in < to_floor)
    surface = jnp.where(inside, FLOOR, TABLE)
    surface = jnp.where(to_inner, INNER, surface)
    surface = jnp.where(to_outer, OUTER, surface)
    surface = jnp.where(rim, RIM, surface)
    surface = jnp.where(down <= 0, SKY, surface)
    run = jnp.where(to_inner, s_out, jnp.where(to_outer, s_in, to_floor))
    run = jnp.where(rim, 0.0, run)
    z = jnp.where(to_inner | to_outer, D - run * down / safe, jnp.where(rim, D, 0.0))
    point = jnp.stack([P[..., 0] + run * ux, P[..., 1] + run * uy, z], -1)
    nx = jnp.where(to_inner, -n_out[0], n_in[0])  # the inner face looks into the cup
    ny = jnp.where(to_inner, -n_out[1], n_in[1])
    normal = jnp.stack(kernel.dir_to_world(nx, ny), -1)
    if plane_density:  # pixels per mm^2 of z = 0 where each ray meets it, seen or not
        t0 = origin[..., 2] / jnp.maximum(down, TINY)
        return surface, point, normal, _floor_density(camera, origin + t0[..., None] * d)
    return surface, point, normal


def _irradiance(scene, kernel, surface, point, normal):
    """Direct irradiance (units of E_ref) of the table, walls and rim at ``point`` (closed form).

    The floor is left at 0: its light comes from the Monte Carlo tracer.
    """
    D = scene.wall_height
    x, y, z = point[..., 0], point[..., 1], point[..., 2]
    if scene.is_parallel:
        e = scene.elevation
        frm = float(scene.source.from_angle(scene.wall))
        toward = np.array([math.cos(frm) * math.cos(e), math.sin(frm) * math.cos(e), math.sin(e)])
        wx = jnp.full_like(x, toward[0])
        wy = jnp.full_like(x, toward[1])
        wz = jnp.full_like(x, toward[2])
        scale = 1 / math.sin(e)  # E_ref is the horizontal irradiance
        falloff = scale
        h_dist = None
    else:
        sx, sy = scene.source_xy
        Hs = scene.height
        d_c = math.sqrt((sx - float(scene.wall.pose.center[0])) ** 2
                        + (sy - float(scene.wall.pose.center[1])) ** 2 + Hs * Hs)
        I0 = d_c**3 / Hs
        vx, vy, vz = sx - x, sy - y, Hs - z
        dist = jnp.sqrt(vx * vx + vy * vy + vz * vz)
        wx, wy, wz = vx / dist, vy / dist, vz / dist
        falloff = I0 / dist**2
        h_dist = jnp.sqrt(vx * vx + vy * vy)
    hx = jnp.sqrt(wx * wx + wy * wy)
    safe = jnp.maximum(hx, TINY)
    # the horizontal line from the point toward the light, and where it crosses the wall
    lx, ly = kernel.to_local(x, y)
    dx, dy = kernel.dir_to_local(wx / safe, wy / safe)
    s_in, s_out, hit, _, _ = kernel.chord(lx, ly, dx, dy)
    climb = wz / safe  # height gained per unit of horizontal distance toward the light
    nx, ny = normal[..., 0], normal[..., 1]
    cos_wall = nx * wx + ny * wy
    far = jnp.inf if h_dist is None else h_dist
    # table: shadowed where its line to the light meets the wall below the rim
    cross_in = hit & (s_in > 0) & (s_in < far)
    table_lit = ~(cross_in & (z + climb * s_in < D))
    # inner wall: its line leaves the footprint at s_out; lit if the light is nearer, or
    # if the line passes over the rim there
    inner_lit = (cos_wall > 0) & ((far <= s_out) | (z + climb * s_out >= D))
    outer_lit = cos_wall > 0
    E = jnp.zeros_like(x)
    E = jnp.where(surface == TABLE, jnp.where(table_lit, falloff * wz, 0.0), E)
    E = jnp.where(surface == INNER, jnp.where(inner_lit, falloff * cos_wall, 0.0), E)
    E = jnp.where(surface == OUTER, jnp.where(outer_lit, falloff * cos_wall, 0.0), E)
    E = jnp.where(surface == RIM, falloff * jnp.maximum(wz, 0.0), E)
    return E


def _floor_density(camera, point):
    """Pixels per mm^2 of the floor at ``point`` (the Jacobian of the projection)."""
    if isinstance(camera, Orthographic):
        return jnp.full(point.shape[:-1], camera.scale**2)
    h = 1e-3
    dx = jnp.array([h, 0.0, 0.0])
    dy = jnp.array([0.0, h, 0.0])
    ju = (camera.project(point + dx) - camera.project(point - dx)) / (2 * h)
    jv = (camera.project(point + dy) - camera.project(point - dy)) / (2 * h)
    return jnp.abs(ju[..., 0] * jv[..., 1] - ju[..., 1] * jv[..., 0])


def _table_texture(point, extras, seed):
    """Albedo of a wooden table at floor points (..., 3): straight grain, gently bent, with
    rings of varying width and a slow change of tone (texture 0 gives a plain table)."""
    rng = np.random.default_rng([seed, 7])
    x, y = np.asarray(point[..., 0]), np.asarray(point[..., 1])
    period = extras["texture_period_mm"]
    a = rng.uniform(0, np.pi)
    along = x * math.cos(a) + y * math.sin(a)
    across = -x * math.sin(a) + y * math.cos(a)

    def smooth(scale, terms=5):
        out = np.zeros_like(x)
        for _ in range(terms):
            k = rng.normal(size=2) / scale
            out += np.sin(2 * np.pi * (k[0] * along + k[1] * across) + rng.uniform(0, 2 * np.pi))
        return out / math.sqrt(terms)

    phase = (across + 0.35 * period * smooth(25 * period)) / period
    rings = np.sin(2 * np.pi * phase + 1.5 * smooth(8 * period)) ** 2
    pattern = 0.8 * (rings - 0.5) * 2 + 0.4 * smooth(40 * period)
    return extras["table_albedo"] * (
        1 + extras["table_texture"] * 0.5 * np.clip(pattern, -1.5, 1.5))


def rim_glints(scene, samples=4096):
    """Specular glints on the rim, a rounded lip at height D along the footprint curve.

    The lip's normals at a rim point sweep the vertical half-plane through the wall's
    outward normal n (from n through +z to -n); a glint is where the half vector of the
    directions to the light and to the camera lies in that half-plane.

    Returns:
        (K, 3) glint points in mm (the rim points where it happens).
    """
    wall, D = scene.wall, scene.wall_height
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    x = np.asarray(wall.point(jnp.asarray(theta)))
    n = np.stack([np.cos(theta), np.sin(theta)], -1)
    X = np.concatenate([x, np.full((samples, 1), D)], -1)
    if scene.is_parallel:
        frm, e = float(scene.source.from_angle(wall)), scene.elevation
        ws = np.broadcast_to([math.cos(frm) * math.cos(e), math.sin(frm) * math.cos(e),
                              math.sin(e)], X.shape)
    else:
        ws = np.array([*scene.source_xy, scene.height]) - X
        ws = ws / np.linalg.norm(ws, axis=-1, keepdims=True)
    C = scene.camera.position()
    if C is None:
        wc = np.broadcast_to([0.0, 0.0, 1.0], X.shape)
    else:
        wc = np.asarray(C) - X
        wc = wc / np.linalg.norm(wc, axis=-1, keepdims=True)
    h = ws + wc
    f = h[:, 0] * n[:, 1] - h[:, 1] * n[:, 0]  # det(h_xy, n): zero when h is in the plane
    idx = np.flatnonzero((np.sign(f) != np.sign(np.roll(f, -1))) & (h[:, 2] > 0))
    return X[idx]


_EDGE_STEP_PX = 0.25  # spacing of the floor's outline polyline, px


def tent_share(d, nx, ny):
    """Share of the splat's footprint on one side of a line: the integral of the tent
    kernel T(x) T(y), T(t) = max(0, 1 - |t|), over n . (x, y) < d (n unit).

    n . (X, Y) with X and Y tent-distributed is the sum of four uniform variables, of widths
    |nx|, |nx|, |ny|, |ny|; its distribution function is the second central differences
    (steps a = |nx| and b = |ny|) of z_+^4 / (24 a^2 b^2). Widths below 1e-3 are raised to
    1e-3 (a change of the distribution below 1e-6 px^2 in variance, no cancellation).
    """
    a = np.maximum(np.abs(nx), 1e-3)
    b = np.maximum(np.abs(ny), 1e-3)
    out = 0.0
    for sa, wa in ((-1, 1.0), (0, -2.0), (1, 1.0)):
        for sb, wb in ((-1, 1.0), (0, -2.0), (1, 1.0)):
            out = out + wa * wb * np.maximum(d + sa * a + sb * b, 0.0) ** 4
    return np.clip(out / (24 * a * a * b * b), 0.0, 1.0)


def _outline_px(scene, z):
    """The footprint curve at height z in pixels: a closed polyline, spacing <= 0.25 px."""
    wall, cam = scene.wall, scene.camera

    def project(n):
        theta = np.linspace(-np.pi, np.pi, n, endpoint=False)
        xy = np.asarray(wall.point(jnp.asarray(theta)), float)
        X = np.concatenate([xy, np.full((n, 1), float(z))], -1)
        return np.asarray(cam.project(jnp.asarray(X)), float)

    coarse = project(1024)
    step = np.max(np.hypot(*(np.roll(coarse, -1, 0) - coarse).T))
    # a power of two: few array sizes, so that JAX compiles its operations few times
    return project(1024 * 2 ** max(0, math.ceil(math.log2(step / _EDGE_STEP_PX))))


def _signed_distance_px(curve, q):
    """Signed distance (px, > 0 inside), outward normal and inward curvature (1/px) of the
    closed polyline ``curve`` (n, 2), dense and convex-like, at the points ``q`` (m, 2)."""
    from scipy.spatial import cKDTree

    nxt, prv = np.roll(curve, -1, 0), np.roll(curve, 1, 0)
    orient = np.sign(np.sum(curve[:, 0] * nxt[:, 1] - nxt[:, 0] * curve[:, 1]))
    seg = nxt - curve  # segment i runs from vertex i to i + 1
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    tangent = seg / seg_len[:, None]
    normal = orient * np.stack([tangent[:, 1], -tangent[:, 0]], -1)  # outward
    a, b = curve - prv, nxt - curve  # the circle through three vertices: curvature
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    kappa = orient * 2 * cross / (np.hypot(*a.T) * np.hypot(*b.T) * np.hypot(*(nxt - prv).T))
    _, i = cKDTree(curve).query(q)
    n = len(curve)
    best_d = np.full(len(q), np.inf)
    best_s = np.zeros(len(q), int)
    for s in (i, (i - 1) % n):  # the two segments at the nearest vertex
        t = np.clip(np.sum((q - curve[s]) * tangent[s], -1), 0, seg_len[s])
        foot = curve[s] + t[:, None] * tangent[s]
        dist = np.hypot(*(q - foot).T)
        better = dist < best_d
        best_d, best_s = np.where(better, dist, best_d), np.where(better, s, best_s)
    sd = np.sum((curve[best_s] - q) * normal[best_s], -1)  # the segment's line, > 0 inside
    return sd, normal[best_s], 0.5 * (kappa[best_s] + kappa[(best_s + 1) % n])


def floor_share(scene, surface):
    """Share of each pixel's footprint (the splat's tent kernel) that sees the floor.

    The floor the camera sees is the image of the footprint at z = 0 intersected with the
    image of the footprint at z = D (the opening it is seen through; the same curve for a
    top-down camera). Pixels within 2 px of either curve get the tent's share of the
    curve's inner side, from their signed distance to a dense polyline of the curve, its
    normal and, to first order, its curvature (the disc is smaller than its tangent
    half-plane: d - kappa Var(t) / 2 with Var(t) = 1/6 px^2 along the tangent). Where the
    two curves cross (both within 1.5 px: a few pixels of an oblique view) the share is that
    of the wedge between both lines. Elsewhere the share is 1 on the floor, 0 off.

    Returns:
        (H, W) float64.
    """
    H, W = surface.shape
    share = (surface == FLOOR).astype(float)
    heights = [0.0] if isinstance(scene.camera, Orthographic) else [0.0, scene.wall_height]
    curves = [_outline_px(scene, z) for z in heights]
    offsets = np.arange(-2, 3)
    cand = []
    for c in curves:  # pixels within 2 px of a vertex (every 4th: 1 px apart at most)
        base = np.rint(c[::4]).astype(np.int64)
        u, v = np.broadcast_arrays(base[:, 0, None, None] + offsets[None, :, None],
                                   base[:, 1, None, None] + offsets[None, None, :])
        u, v = u.ravel(), v.ravel()
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        cand.append(v[ok] * W + u[ok])
    idx = np.unique(np.concatenate(cand))
    if len(idx) == 0:
        return share
    q = np.stack([idx % W, idx // W], -1).astype(float)
    lines = []
    for c in curves:
        d, n, kappa = _signed_distance_px(c, q)
        lines.append((d - kappa / 12, n))
    f = np.prod([tent_share(d, n[:, 0], n[:, 1]) for d, n in lines], 0)
    if len(lines) == 2:
        # where the two curves cross, the footprint meets both lines: the tent's share of
        # the wedge, by a 64 x 64 tent-weighted midpoint rule (a few pixels)
        (d0, n0), (d1, n1) = lines
        both = np.flatnonzero((np.abs(d0) < 1.5) & (np.abs(d1) < 1.5))
        t = (np.arange(64) + 0.5) / 32 - 1
        w = 1 - np.abs(t)
        w2 = (w[:, None] * w[None, :] / np.sum(w) ** 2).ravel()
        x, y = np.meshgrid(t, t, indexing="ij")
        x, y = x.ravel(), y.ravel()
        for k in np.array_split(both, max(1, len(both) // 256)):
            inside = ((n0[k, 0, None] * x + n0[k, 1, None] * y < d0[k, None])
                      & (n1[k, 0, None] * x + n1[k, 1, None] * y < d1[k, None]))
            f[k] = inside @ w2
    share.ravel()[idx] = f
    return share


def shade(scene, floor_flux, antialias=True):
    """Compose the linear image: every surface's albedo times its irradiance.

    The floor's light comes from the splat (``trace_floor``: each photon spread over the
    pixels by a tent kernel), so a pixel on the floor's edge receives the floor's light of
    the part of its footprint that is floor. It receives the other surface's radiance
    (shaded at its centre, or for a floor pixel at the nearest pixel that is not floor)
    weighted by the rest of the same footprint (``floor_share``): the floor's edge is
    antialiased like the splat, with no dark line along it.

    Arguments:
        scene: the ``Scene``. floor_flux: (H, W) flux per pixel from ``trace_floor``.
        antialias: False shades every pixel at its centre only, the floor's light kept on
            floor pixels (the renderer before antialiasing, for comparisons).

    Returns:
        (radiance (H, W) float32 in units of a white surface at E_ref, surface (H, W)).
    """
    cam, ex = scene.camera, scene.extras
    kernel = WallKernel.from_wall(scene.wall, dtype=jnp.float64)
    rim_gauge = 1 + ex["rim_width_mm"] / float(scene.wall.mean_radius())
    if isinstance(cam, Orthographic) or not antialias:
        surface, point, normal = _see(kernel, cam, jnp.asarray(scene.wall_height), rim_gauge)
        density = _floor_density(cam, point)
    else:  # the floor's density where each pixel's ray meets z = 0, seen or not
        surface, point, normal, density = _see(kernel, cam, jnp.asarray(scene.wall_height),
                                               rim_gauge, True)
    E = _irradiance(scene, kernel, surface, point, normal)
    surface, point, E, density = (np.asarray(a) for a in (surface, point, E, density))
    floor = np.where(floor_flux > 0, floor_flux * density, 0.0)  # no 0 * inf (the sky)
    albedo = np.select(
        [surface == FLOOR, surface == TABLE, surface == RIM, surface == SKY],
        [ex["floor_albedo"], _table_texture(point, ex, scene.seed),
         0.9 * ex["wall_albedo"] + 0.1, 0],
        ex["wall_albedo"])
    if not antialias:
        light = np.where(surface == FLOOR, floor, E) + ex["ambient"]
        return (albedo * light).astype(np.float32), surface
    from scipy import ndimage

    share = floor_share(scene, surface)
    other = albedo * (E + ex["ambient"])  # the surface that is not floor, where it is seen
    on_floor = surface == FLOOR
    edge = on_floor & (share < 1)
    if edge.any() and not on_floor.all():
        _, (jj, ii) = ndimage.distance_transform_edt(on_floor, return_indices=True)
        other[edge] = other[jj[edge], ii[edge]]
    radiance = ex["floor_albedo"] * (floor + ex["ambient"] * share) + (1 - share) * other
    return radiance.astype(np.float32), surface
