"""Independent brute-force reference for where the reflected light lands on the floor.

Pure numpy, float64.  Nothing here imports the library under test, and it was
written without reading it.  It does not use the library's route (closed-form or 2D
distance bookkeeping); it traces every 3D ray one by one, so that tests can compare
the two.

Scene
-----
A cup: its wall is a vertical cylinder over a convex 2D curve (a circle or an ellipse,
given as the wall dicts of tests/reference.py)::

    {"kind": "circle",  "radius": a,    "cx": 0, "cy": 0, "rotation": 0}
    {"kind": "ellipse", "a": a, "b": b, "cx": 0, "cy": 0, "rotation": 0}

standing on the floor plane z = 0, up to a rim at height W.  The inside of the wall
is a perfect mirror; from outside it is opaque.  Light is a dict:

    {"kind": "lamp", "x": .., "y": .., "H": ..}   point lamp at (x, y, H), its (x, y)
                                                  inside or outside the footprint
    {"kind": "sun", "from_angle": phi, "elevation": e}
        parallel light coming FROM azimuth phi: it travels horizontally along
        -(cos phi, sin phi) while descending at elevation e above the horizon.

The ray family
--------------
theta1 is the OUTWARD NORMAL ANGLE of the first wall hit x1 (for an ellipse x1 is the
boundary point whose outward normal has angle theta1, i.e. x(theta) = h n + h' t of
the support-function convention).  The family is every 3D light ray whose horizontal
projection meets the wall first at x1: for a lamp the 2D ray from (x, y) to x1, for
the sun the 2D direction -(cos phi, sin phi) through x1.  x1 must be lit from inside
the cup (n1 . u > 0 for the 2D travel direction u); for a lamp outside the footprint
or the sun this means the 2D line entered the footprint over the rim at the other
crossing x_e of its line, at 2D chord c = |x1 - x_e| before x1.

Each 3D ray is named by the height z in [0, W] at which it meets the wall at x1
(`heights` samples, evenly spaced, both ends included).  Admission, in 3D:

* the ray must descend or be level on its way to x1 (lamp rays with z > H go up:
  dropped; a level ray z == H is kept but never lands);
* lamp outside / sun: its height where it crosses the footprint boundary at x_e must
  be >= W (it passes over the rim; otherwise the opaque outside of the wall stops it);
* it must not reach the floor before x1 (a descending straight ray ending at height
  z >= 0 never does; a ray meeting x1 at z = 0 counts as reaching the wall there).

Tracing: at every wall hit the 3D direction v is reflected about the wall's
horizontal outward normal n (v <- v - 2 (v.n) n, so v_z is unchanged); the next wall
hit is the other root of the exact quadratic line/conic intersection (the current hit
is the zero root); the parameter at which the ray reaches z = 0 is -z / v_z.  If the
floor comes strictly first, the ray lands after k reflections (order k), at horizontal
distance s = |v_h| t_floor from the k-th hit X_k along the k-th outgoing 2D ray.
Otherwise it is reflected again, up to `bounces` reflections; rays that have not
landed by then are not recorded.  Nothing ever rises after a reflection.

landings() returns, per order k = 1..bounces, (min s, max s) over the sampled rays
landing at order k, or None.  Run this file for a self-check (closed-form circle
cross-check: on a circle all chords of one 2D ray are equal, L = 2 cos i, and the
horizontal run to the floor z / slope is split into whole chords plus s).
"""

import numpy as np

__all__ = ["landings", "trace_heights"]


# ---------------------------------------------------------------------------------
# Wall geometry (circle / ellipse, exact)
# ---------------------------------------------------------------------------------

def _pose(wall):
    return (float(wall.get("cx", 0.0)), float(wall.get("cy", 0.0)),
            float(wall.get("rotation", 0.0)))


def _semi_axes(wall):
    kind = wall["kind"]
    if kind == "circle":
        a = float(wall["radius"])
        return a, a
    if kind == "ellipse":
        return float(wall["a"]), float(wall["b"])
    raise ValueError(f"reference_lit supports circle and ellipse walls, not {kind!r}")


def _to_local(wall, P, is_vector=False):
    """World (..., 2) -> wall-local frame (centre at origin, major axis along x)."""
    cx, cy, rot = _pose(wall)
    P = np.asarray(P, dtype=np.float64)
    q = P if is_vector else P - np.array([cx, cy])
    cr, sr = np.cos(rot), np.sin(rot)
    return np.stack([cr * q[..., 0] + sr * q[..., 1],
                     -sr * q[..., 0] + cr * q[..., 1]], axis=-1)


def _boundary_point(wall, theta):
    """Point of the wall whose outward normal angle (world) is theta."""
    cx, cy, rot = _pose(wall)
    a, b = _semi_axes(wall)
    phi = float(theta) - rot
    cp, sp = np.cos(phi), np.sin(phi)
    # outward normal of x^2/a^2 + y^2/b^2 = 1 at (x, y) is along (x/a^2, y/b^2):
    # (x, y) = (a^2 cos, b^2 sin) / sqrt(a^2 cos^2 + b^2 sin^2)
    k = np.sqrt(a * a * cp * cp + b * b * sp * sp)
    xl, yl = a * a * cp / k, b * b * sp / k
    cr, sr = np.cos(rot), np.sin(rot)
    return np.array([cx + cr * xl - sr * yl, cy + sr * xl + cr * yl])


def _outward_normal(wall, X):
    """Unit outward normal (world) at wall points X (..., 2)."""
    a, b = _semi_axes(wall)
    rot = _pose(wall)[2]
    q = _to_local(wall, X)
    nl = np.stack([q[..., 0] / (a * a), q[..., 1] / (b * b)], axis=-1)
    nl = nl / np.linalg.norm(nl, axis=-1, keepdims=True)
    cr, sr = np.cos(rot), np.sin(rot)
    return np.stack([cr * nl[..., 0] - sr * nl[..., 1],
                     sr * nl[..., 0] + cr * nl[..., 1]], axis=-1)


def _inside(wall, P):
    a, b = _semi_axes(wall)
    q = _to_local(wall, P)
    return (q[..., 0] / a) ** 2 + (q[..., 1] / b) ** 2 < 1.0


def _other_crossing(wall, X, w):
    """X (..., 2) on the wall, w (..., 2) horizontal vector: parameter t of the other
    intersection X + t w of the line with the wall (exact quadratic, the zero root
    being X itself).  t > 0 when w points into the footprint."""
    a, b = _semi_axes(wall)
    q = _to_local(wall, X)
    wl = _to_local(wall, w, is_vector=True)
    A = (wl[..., 0] / a) ** 2 + (wl[..., 1] / b) ** 2
    B = q[..., 0] * wl[..., 0] / (a * a) + q[..., 1] * wl[..., 1] / (b * b)
    return -2.0 * B / A


# ---------------------------------------------------------------------------------
# The ray family and its 3D trace
# ---------------------------------------------------------------------------------

def trace_heights(wall, light, W, theta1, bounces, heights=4001):
    """Trace the 3D rays meeting the wall at x1(theta1) at heights z = linspace(0, W).

    Returns a dict of arrays over the samples (M = heights):
      z       (M,)  height at x1
      ok      (M,)  admitted (really reaches x1, see the module docstring)
      order   (M,)  number of reflections before landing, 0 = did not land
                    within `bounces` (or not admitted)
      s       (M,)  horizontal distance of the landing from X_order along the
                    outgoing 2D ray (NaN if not landed)
      run     (M,)  total horizontal path from x1 to the landing (NaN if not landed)
      land    (M, 2) landing point (NaN if not landed)
    and scalars x1, u (2D travel direction into x1), lit, chord_entry (2D chord from
    the entry crossing back on the line to x1), D (2D lamp distance, NaN for the sun).
    """
    W = float(W)
    z = np.linspace(0.0, W, int(heights))
    M = z.size
    theta1 = float(theta1)
    x1 = _boundary_point(wall, theta1)
    n1 = np.array([np.cos(theta1), np.sin(theta1)])
    kind = light["kind"]
    out = {"z": z, "x1": x1, "ok": np.zeros(M, bool), "order": np.zeros(M, int),
           "s": np.full(M, np.nan), "run": np.full(M, np.nan),
           "land": np.full((M, 2), np.nan), "u": np.full(2, np.nan), "lit": False,
           "chord_entry": np.nan, "D": np.nan}

    if kind == "lamp":
        Lxy = np.array([float(light["x"]), float(light["y"])])
        H = float(light["H"])
        d = x1 - Lxy
        D = float(np.linalg.norm(d))
        if D == 0.0:
            return out
        u = d / D
        lit = bool(u @ n1 > 0)
        c = float(_other_crossing(wall, x1, -u))          # back along the line
        # 3D ray from the lamp (Lxy, H) to (x1, z); unit direction
        V = np.stack([np.full(M, d[0]), np.full(M, d[1]), z - H], axis=-1)
        V /= np.linalg.norm(V, axis=-1, keepdims=True)
        ok = np.full(M, lit) & (z <= H)                   # upgoing rays dropped
        if not bool(_inside(wall, Lxy)):
            # lamp outside: the entry crossing lies between lamp and x1 (D > c);
            # the ray's height there, 2D distance D - c from the lamp:
            s_e = D - c
            with np.errstate(invalid="ignore"):
                z_e = H + (z - H) * (s_e / D)
            ok &= (s_e > 0) & (z_e >= W)
        # no floor hit before x1: straight segment from height H to height z
        ok &= np.minimum(H, z) >= 0.0
        out["D"] = D
    elif kind == "sun":
        phi = float(light["from_angle"])
        e = float(light["elevation"])
        u = -np.array([np.cos(phi), np.sin(phi)])
        lit = bool(u @ n1 > 0)
        c = float(_other_crossing(wall, x1, -u))
        V = np.tile(np.array([np.cos(e) * u[0], np.cos(e) * u[1], -np.sin(e)]),
                    (M, 1))
        # going back along the ray from (x1, z) by the 2D chord c to the entry
        # crossing: parameter t = c / |v_h|, height z - t v_z
        t_e = c / np.cos(e)
        z_e = z - t_e * V[:, 2]
        ok = np.full(M, lit) & (z_e >= W) & (z >= 0.0)
    else:
        raise ValueError(f"unknown light kind {kind!r}")

    out.update({"u": u, "lit": lit, "chord_entry": c, "ok": ok})
    if not ok.any():
        return out

    X = np.tile(x1, (M, 1))
    Z = z.copy()
    alive = ok.copy()
    run = np.zeros(M)
    for k in range(1, int(bounces) + 1):
        n = _outward_normal(wall, X)
        vh = V[:, :2] - 2.0 * np.sum(V[:, :2] * n, axis=-1, keepdims=True) * n
        V = np.concatenate([vh, V[:, 2:3]], axis=1)       # 3D reflection, v_z kept
        speed_h = np.linalg.norm(vh, axis=-1)
        t_wall = _other_crossing(wall, X, vh)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(V[:, 2] < 0, Z / -V[:, 2], np.inf)
        land = alive & (t_floor < t_wall)
        if land.any():
            out["order"][land] = k
            out["s"][land] = speed_h[land] * t_floor[land]
            out["run"][land] = run[land] + out["s"][land]
            out["land"][land] = X[land] + t_floor[land, None] * vh[land]
        alive &= ~land
        if not alive.any():
            break
        run = run + speed_h * t_wall
        X = X + t_wall[:, None] * vh
        Z = Z + t_wall * V[:, 2]
    return out


def landings(wall, light, W, theta1, bounces, heights=4001):
    """Per order k = 1..bounces: (min s, max s) over the sampled 3D rays that land
    after exactly k reflections, or None if none do.  See the module docstring."""
    tr = trace_heights(wall, light, W, theta1, bounces, heights)
    res = []
    for k in range(1, int(bounces) + 1):
        sel = tr["order"] == k
        if sel.any():
            res.append((float(np.min(tr["s"][sel])), float(np.max(tr["s"][sel]))))
        else:
            res.append(None)
    return res


# ---------------------------------------------------------------------------------
# Self-check
# ---------------------------------------------------------------------------------

def _circle_closed_form(z, slope, L, bounces):
    """Circle: every chord of the 2D path equals L; horizontal run r = z / slope from
    x1 to the floor; order k = floor(r / L) + 1, s = r - (k - 1) L."""
    with np.errstate(divide="ignore"):
        r = np.where(slope > 0, z / slope, np.inf)
    k = np.floor(r / L).astype(float) + 1
    s = r - (k - 1) * L
    res = []
    for j in range(1, bounces + 1):
        sel = k == j
        res.append((float(s[sel].min()), float(s[sel].max())) if sel.any() else None)
    return res


if __name__ == "__main__":
    circ = {"kind": "circle", "radius": 1.0, "cx": 0.0, "cy": 0.0, "rotation": 0.0}

    # 1. lamp inside, circle radius 1
    lamp = {"kind": "lamp", "x": 0.3, "y": 0.1, "H": 1.5}
    W, th1, B = 1.0, 2.0, 3
    res = landings(circ, lamp, W, th1, B)
    tr = trace_heights(circ, lamp, W, th1, B)
    print("lamp inside (0.3, 0.1, H=1.5), circle R=1, W=1, theta1=2.0:")
    for k, iv in enumerate(res, 1):
        print(f"  order {k}: {iv}")
    n1 = np.array([np.cos(th1), np.sin(th1)])
    L = 2 * float(tr["u"] @ n1)                            # circle chord 2 R cos i
    zz = tr["z"][tr["ok"]]
    cf = _circle_closed_form(zz, (lamp["H"] - zz) / tr["D"], L, B)
    print(f"  D = {tr['D']:.6f}, chord L = {L:.6f}; closed form: {cf}")
    got = tr["order"] > 0
    # the 2D path lamp -> landing is H D / (H - z) (straight descent from height H)
    want = lamp["H"] * tr["D"] / (lamp["H"] - tr["z"][got])
    print("  max |D + run - H D/(H-z)| =",
          float(np.max(np.abs(tr["D"] + tr["run"][got] - want))))
    print("  landing radii in [0, 1]:",
          bool(np.all(np.linalg.norm(tr["land"][got], axis=1) <= 1 + 1e-12)))

    # 2. sun from 0.5 rad, elevation 0.4 rad, W = 0.8 (theta1 = 3.0 is lit)
    sun = {"kind": "sun", "from_angle": 0.5, "elevation": 0.4}
    W, th1, B = 0.8, 3.0, 3
    res = landings(circ, sun, W, th1, B)
    tr = trace_heights(circ, sun, W, th1, B)
    c = tr["chord_entry"]
    te = np.tan(sun["elevation"])
    print("sun from 0.5 rad at elevation 0.4 rad, circle R=1, W=0.8, theta1=3.0:")
    for k, iv in enumerate(res, 1):
        print(f"  order {k}: {iv}")
    got = tr["order"] > 0
    total = c + tr["run"][got]                            # rim entry -> landing
    print(f"  entry chord c = {c:.6f}; admitted z in "
          f"[{tr['z'][tr['ok']].min():.6f}, {tr['z'][tr['ok']].max():.6f}] "
          f"(expect [W - c tan e, W] = [{W - c * te:.6f}, {W:.6f}])")
    print(f"  total 2D path entry -> landing in [{total.min():.6f}, {total.max():.6f}]"
          f"; expect within [W/tan e, W/tan e + c] = [{W / te:.6f}, {W / te + c:.6f}]")
    zz = tr["z"][tr["ok"]]
    cf = _circle_closed_form(zz, np.full(zz.shape, te), c, B)  # here L = c
    print(f"  closed form: {cf}")
    print(f"  rays not landing within {B} bounces: {int(np.sum(tr['ok'] & ~got))}")

    # 3. an off-centre rotated ellipse with an outside lamp, just to exercise it
    ell = {"kind": "ellipse", "a": 1.3, "b": 0.8, "cx": 0.2, "cy": -0.1,
           "rotation": 0.4}
    out_lamp = {"kind": "lamp", "x": 3.0, "y": 0.5, "H": 3.0}
    print("outside lamp (3, 0.5, 3), ellipse, W=0.7, theta1=2.8:",
          landings(ell, out_lamp, 0.7, 2.8, 4))
