"""Independent brute-force reference for caustic envelopes inside a convex wall.

Pure numpy, float64.  Nothing here imports the library under test, and it was
written without reading it: the point is to compute the same quantities by a different
route (ray tracing and secant intersections, no derivatives), so that the tests can
compare the two.

Geometry
--------
A wall is a strictly convex closed curve given by its support function h(theta) in the
world frame: theta is the outward normal angle, n = (cos, sin), t = (-sin, cos), the
boundary point is x(theta) = h n + h' t and the radius of curvature is rho = h + h''.
Walls are plain dicts (lengths in any unit, angles in radians)::

    {"kind": "circle",  "radius": a,            "cx": 0, "cy": 0, "rotation": 0}
    {"kind": "ellipse", "a": a, "b": b,         "cx": 0, "cy": 0, "rotation": 0}
    {"kind": "fourier", "r0": r0, "c": {k: c_k}, "s": {k: s_k}, "cx", "cy", "rotation"}

``rotation`` is the angle of the ellipse's major axis (or of the Fourier wall's local
frame); with a pose, h_world(theta) = h_local(theta - rotation) + cx cos theta +
cy sin theta.  Circles and ellipses use exact geometry (closed-form boundary points,
quadratic line intersections); Fourier walls use the analytic h, h' and a bracketed
bisection + Newton root solve for ray exits.

Sources are dicts: ``{"kind": "point", "x": .., "y": ..}`` (inside or outside the wall)
or ``{"kind": "parallel", "from_angle": phi}`` (light comes FROM direction
(cos phi, sin phi), so it travels along -(cos phi, sin phi)).

Ray family
----------
Rays are parametrised by the first-hit normal angle theta1.  Bounce k (k = 1..B) has
hit point X_k, unit outgoing direction r_k and chord L_k = |X_{k+1} - X_k|.  The
caustic point of bounce k is E_k = X_k + lam_k r_k, found by brute force: trace the rays
at theta1 -+ h, intersect their bounce-k lines and measure the intersection from X_k
along r_k.  That value is an even function of h, lam + c2 h^2 + c4 h^4 + ..., so it is
computed on a ladder of h (14 halvings from 0.01 / rate, rate = how fast the bounce-k
line turns and the hits move with theta1, how grazing the path is) and extrapolated to
h = 0 in a Richardson tableau; per ray the entry with the smallest robust error
estimate is kept, which balances truncation against roundoff.  The estimate comes
back as lam_err.  Everything runs in float64; envelope(..., dtype=np.longdouble)
repeats it in x87 extended precision where numpy has it (x86-64 Linux), for
ill-conditioned rays.

Public API
----------
mean_radius, support, boundary_point, radius_of_curvature, trace, envelope,
coddington_lambda (second, independent route: Coddington's tangential-focus equation),
and the closed forms cardioid, nephroid, circle_general, ellipse_focus,
ellipse_focus_image, circle_lambda_unnormalised.  Run this file to print the measured
accuracy of the brute force against the closed forms.
"""

import time

import numpy as np

__all__ = [
    "mean_radius", "support", "boundary_point", "radius_of_curvature", "trace",
    "envelope", "coddington_lambda", "cardioid", "nephroid", "circle_general",
    "ellipse_focus", "ellipse_focus_image", "circle_lambda_unnormalised",
]

# Defaults of the brute-force envelope (see envelope()).
H_START = 0.01    # first theta1 half-step of the ladder, divided by the rate
H_RATIO = 2.0     # ratio between successive half-steps (error ~ h^2: factor 4)
H_LEVELS = 14     # number of half-steps: H_START/rate ... H_START/rate/2^13
H_MAX_ORDER = 4   # highest Richardson order (removes h^2 .. h^8)
H_ERR_FACTOR = 4.0  # lam_err = H_ERR_FACTOR * estimate + H_ERR_FLOOR * R
H_ERR_FLOOR = 2e-12
H_WINDOW = 2      # an error estimate must hold over this many further rows
EPS_PILOT = 1e-6  # step of the pilot estimate of the turning rate


# ---------------------------------------------------------------------------------
# Walls
# ---------------------------------------------------------------------------------

def _float_array(x):
    """np.asarray keeping a floating dtype (float64 or longdouble), else float64."""
    x = np.asarray(x)
    return x if x.dtype.kind == "f" else x.astype(np.float64)


def _pose(wall):
    """(cx, cy, rotation) of a wall dict, defaults 0."""
    return (float(wall.get("cx", 0.0)), float(wall.get("cy", 0.0)),
            float(wall.get("rotation", 0.0)))


def _fourier_terms(wall):
    """List of (k, c_k, s_k) for a Fourier wall, k >= 1 (keys may be str or int)."""
    c = {int(k): float(v) for k, v in dict(wall.get("c", {}) or {}).items()}
    s = {int(k): float(v) for k, v in dict(wall.get("s", {}) or {}).items()}
    ks = sorted(set(c) | set(s))
    return [(k, c.get(k, 0.0), s.get(k, 0.0)) for k in ks]


def support(wall, theta):
    """Support function of the wall in the world frame and two derivatives.

    theta: array (...) of outward normal angles [rad].
    Returns (h, h', h''), each (...), in length units.
    """
    theta = _float_array(theta)
    cx, cy, rot = _pose(wall)
    ct, st = np.cos(theta), np.sin(theta)
    # translation part: h_T = c.n ; h_T' = c.t ; h_T'' = -c.n
    hT = cx * ct + cy * st
    hT1 = -cx * st + cy * ct
    kind = wall["kind"]
    if kind == "circle":
        a = float(wall["radius"])
        h, h1, h2 = a + 0 * theta, 0 * theta, 0 * theta
    elif kind == "ellipse":
        a, b = float(wall["a"]), float(wall["b"])
        phi = theta - rot
        h = np.sqrt(a * a * np.cos(phi) ** 2 + b * b * np.sin(phi) ** 2)
        g = 0.5 * (b * b - a * a) * np.sin(2 * phi)      # = h h'
        g1 = (b * b - a * a) * np.cos(2 * phi)           # = h'^2 + h h''
        h1 = g / h
        h2 = (g1 - h1 * h1) / h
    elif kind == "fourier":
        phi = theta - rot
        h = float(wall["r0"]) + 0 * theta
        h1 = 0 * theta
        h2 = 0 * theta
        for k, ck, sk in _fourier_terms(wall):
            ckp, skp = np.cos(k * phi), np.sin(k * phi)
            h = h + ck * ckp + sk * skp
            h1 = h1 + k * (-ck * skp + sk * ckp)
            h2 = h2 - k * k * (ck * ckp + sk * skp)
    else:
        raise ValueError(f"unknown wall kind {kind!r}")
    return h + hT, h1 + hT1, h2 - hT


def radius_of_curvature(wall, theta):
    """rho(theta) = h + h'' (...), length units; > 0 for a strictly convex wall."""
    theta = _float_array(theta)
    kind = wall["kind"]
    if kind == "circle":
        return float(wall["radius"]) + 0 * theta
    if kind == "ellipse":
        a, b = float(wall["a"]), float(wall["b"])
        phi = theta - _pose(wall)[2]
        hl = np.sqrt(a * a * np.cos(phi) ** 2 + b * b * np.sin(phi) ** 2)
        return a * a * b * b / hl ** 3
    h, _, h2 = support(wall, theta)
    return h + h2


def boundary_point(wall, theta):
    """Boundary point x(theta) with outward normal angle theta.

    theta: (...) [rad].  Returns (..., 2).  Exact for circle and ellipse; from the
    analytic h, h' for a Fourier wall.
    """
    theta = _float_array(theta)
    cx, cy, rot = _pose(wall)
    kind = wall["kind"]
    if kind == "circle":
        a = float(wall["radius"])
        return np.stack([cx + a * np.cos(theta), cy + a * np.sin(theta)], axis=-1)
    if kind == "ellipse":
        a, b = float(wall["a"]), float(wall["b"])
        phi = theta - rot
        cp, sp = np.cos(phi), np.sin(phi)
        hl = np.sqrt(a * a * cp * cp + b * b * sp * sp)
        xl, yl = a * a * cp / hl, b * b * sp / hl
        cr, sr = np.cos(rot), np.sin(rot)
        return np.stack([cx + cr * xl - sr * yl, cy + sr * xl + cr * yl], axis=-1)
    h, h1, _ = support(wall, theta)
    ct, st = np.cos(theta), np.sin(theta)
    return np.stack([h * ct - h1 * st, h * st + h1 * ct], axis=-1)


def mean_radius(wall):
    """Mean radius = perimeter / (2 pi) = mean of h over theta (float, length units)."""
    kind = wall["kind"]
    if kind == "circle":
        return float(wall["radius"])
    if kind == "fourier":
        return float(wall["r0"])   # cos/sin terms and the translation average to 0
    if kind == "ellipse":
        # periodic trapezoid rule: exponentially convergent for the analytic h
        th = np.arange(16384) * (2 * np.pi / 16384)
        return float(np.mean(support({**wall, "cx": 0, "cy": 0}, th)[0]))
    raise ValueError(f"unknown wall kind {kind!r}")


def _inside(wall, P):
    """Bool (...): P (..., 2) strictly inside the wall (sampled for Fourier)."""
    P = np.asarray(P, dtype=float)
    cx, cy, rot = _pose(wall)
    q = P - np.array([cx, cy])
    kind = wall["kind"]
    if kind == "circle":
        return np.sum(q * q, axis=-1) < float(wall["radius"]) ** 2
    if kind == "ellipse":
        cr, sr = np.cos(rot), np.sin(rot)
        xl = cr * q[..., 0] + sr * q[..., 1]
        yl = -sr * q[..., 0] + cr * q[..., 1]
        return (xl / float(wall["a"])) ** 2 + (yl / float(wall["b"])) ** 2 < 1
    th = np.linspace(0, 2 * np.pi, 1024, endpoint=False)
    h = support(wall, th)[0]
    proj = P[..., None, 0] * np.cos(th) + P[..., None, 1] * np.sin(th) - h
    return np.max(proj, axis=-1) < 0


def _quadratic_exit(A, B, C):
    """Larger root of A s^2 + 2 B s + C = 0 (A > 0), computed without cancellation."""
    sq = np.sqrt(np.maximum(B * B - A * C, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(B < 0, (-B + sq) / A, -C / (B + sq))


def _exit(wall, p, u, on_wall=False, iters_bisect=6, max_newton=100):
    """Where the ray p + s u (p inside or on the wall, u unit) leaves the wall.

    p, u: (M, 2).  Returns s (M,) [length, = chord when p is on the wall],
    theta (M,) normal angle at the exit and X (M, 2) the exit point.  A start point on
    the wall is skipped automatically when u points inward (the exit is the other
    root); when u points outward the result is p itself (s ~ 0).
    on_wall: p is a previous hit, on the wall up to rounding; circle and ellipse then
    use the exact zero root (C = 0), which keeps near-grazing chords accurate.
    Fourier: bracketed solve, a few bisection steps then bracket-safeguarded Newton
    iterated (on the unconverged rays only) to full float64 precision.
    """
    cx, cy, rot = _pose(wall)
    kind = wall["kind"]
    if kind == "circle":
        a = float(wall["radius"])
        q = p - np.array([cx, cy])
        A = np.sum(u * u, axis=-1)
        B = np.sum(q * u, axis=-1)
        C = 0.0 * B if on_wall else np.sum(q * q, axis=-1) - a * a
        s = _quadratic_exit(A, B, C)
        X = p + s[:, None] * u
        th = np.arctan2(X[:, 1] - cy, X[:, 0] - cx)
        return s, th, X
    if kind == "ellipse":
        a, b = float(wall["a"]), float(wall["b"])
        cr, sr = np.cos(rot), np.sin(rot)
        q = p - np.array([cx, cy])
        px, py = cr * q[:, 0] + sr * q[:, 1], -sr * q[:, 0] + cr * q[:, 1]
        ux, uy = cr * u[:, 0] + sr * u[:, 1], -sr * u[:, 0] + cr * u[:, 1]
        ia, ib = 1.0 / (a * a), 1.0 / (b * b)
        A = ia * ux * ux + ib * uy * uy
        B = ia * px * ux + ib * py * uy
        C = 0.0 * B if on_wall else ia * px * px + ib * py * py - 1.0
        s = _quadratic_exit(A, B, C)
        xl, yl = px + s * ux, py + s * uy
        th = np.arctan2(yl * ib, xl * ia) + rot
        X = p + s[:, None] * u
        return s, th, X
    if kind != "fourier":
        raise ValueError(f"unknown wall kind {kind!r}")

    # Fourier: f(theta) = det(x(theta) - p, u) is strictly decreasing on the half
    # circle n(theta).u > 0 (f' = -rho n.u), f >= 0 at its start, <= 0 at its end.
    ux, uy = u[:, 0], u[:, 1]
    th_u = np.arctan2(uy, ux)
    lo, hi = th_u - np.pi / 2, th_u + np.pi / 2
    px, py = p[:, 0], p[:, 1]
    coef = _fourier_coef(wall)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(iters_bisect):
            mid = 0.5 * (lo + hi)
            x, y, _, _, _ = _fourier_eval(coef, mid, False)
            pos = (x - px) * uy - (y - py) * ux > 0
            lo = np.where(pos, mid, lo)
            hi = np.where(pos, hi, mid)
        th = 0.5 * (lo + hi)
        act = np.flatnonzero(np.isfinite(th))
        for _ in range(max_newton):
            if act.size == 0:
                break
            t, l, h = th[act], lo[act], hi[act]
            aux, auy = ux[act], uy[act]
            x, y, rho, ct, st = _fourier_eval(coef, t, True)
            fv = (x - px[act]) * auy - (y - py[act]) * aux
            fp = -rho * (ct * aux + st * auy)
            l = np.where(fv > 0, t, l)
            h = np.where(fv < 0, t, h)
            new = t - fv / fp
            ok = (new >= l) & (new <= h)
            t_new = np.where(fv == 0, t, np.where(ok, new, 0.5 * (l + h)))
            done = ((fv == 0) | (ok & (np.abs(new - t) <= 1e-12))
                    | (h - l <= 4 * np.finfo(t.dtype).eps * (1 + np.abs(t))))
            th[act], lo[act], hi[act] = t_new, l, h
            act = act[~done]
    x, y, _, _, _ = _fourier_eval(coef, th, False)
    X = np.stack([x, y], axis=-1)
    s = (x - px) * ux + (y - py) * uy
    return s, th, X


def _fourier_coef(wall):
    """Packed Fourier wall: (r0, [(k, c_k, s_k)], cx, cy, cos rot, sin rot, kmax)."""
    cx, cy, rot = _pose(wall)
    terms = _fourier_terms(wall)
    kmax = max([k for k, _, _ in terms], default=0)
    ck = np.zeros(kmax + 1)
    sk = np.zeros(kmax + 1)
    for k, c, s_ in terms:
        ck[k], sk[k] = c, s_
    return float(wall["r0"]), ck, sk, cx, cy, np.cos(rot), np.sin(rot), kmax


def _fourier_eval(coef, th, need_rho):
    """Fast x, y (and rho) of a Fourier wall at normal angles th (M,).

    cos k phi, sin k phi by the angle-addition recursion (2 trig calls per point).
    Returns x, y, rho (or None), cos th, sin th, each (M,).
    """
    r0, ck, sk, cx, cy, cr, sr, kmax = coef
    c1, s1 = np.cos(th), np.sin(th)
    cp, sp = c1 * cr + s1 * sr, s1 * cr - c1 * sr          # phi = th - rot
    h = r0 + cx * c1 + cy * s1
    h1 = -cx * s1 + cy * c1
    h2 = -(cx * c1 + cy * s1)
    ckp, skp = cp, sp
    for k in range(1, kmax + 1):
        if k > 1:
            ckp, skp = ckp * cp - skp * sp, skp * cp + ckp * sp
        if ck[k] == 0 and sk[k] == 0:
            continue
        a = ck[k] * ckp + sk[k] * skp
        h = h + a
        h1 = h1 + k * (sk[k] * ckp - ck[k] * skp)
        if need_rho:
            h2 = h2 - k * k * a
    x = h * c1 - h1 * s1
    y = h * s1 + h1 * c1
    return x, y, (h + h2) if need_rho else None, c1, s1


# ---------------------------------------------------------------------------------
# Ray tracing
# ---------------------------------------------------------------------------------

def _incident(wall, source, theta1, X1):
    """Incident direction at the first hit: d (M, 2), unit d_hat (M, 2)."""
    kind = source["kind"]
    if kind == "point":
        d = X1 - np.array([float(source["x"]), float(source["y"])])
    elif kind == "parallel":
        phi = np.asarray(float(source["from_angle"]), dtype=X1.dtype)
        d = np.broadcast_to(-np.stack([np.cos(phi), np.sin(phi)]), X1.shape).copy()
    else:
        raise ValueError(f"unknown source kind {kind!r}")
    with np.errstate(invalid="ignore", divide="ignore"):
        d_hat = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return d, d_hat


def _trace_raw(wall, source, theta1, depth, last_exit=True):
    """Unmasked trace of `depth` bounces for every theta1 (M,), lit or not.

    Returns dict: X (depth+1 or depth, M, 2) hit points X_1.., theta (same, M) their
    normal angles, r (depth, M, 2) unit outgoing directions, L (depth or depth-1, M)
    chords, d (M, 2) incident vector, d_hat (M, 2), cos1 (M,) = n1.d_hat.
    With last_exit=False the exit after the last bounce is not computed.
    """
    X = boundary_point(wall, theta1)
    d, d_hat = _incident(wall, source, theta1, X)
    din = d_hat
    th = theta1
    n = np.stack([np.cos(th), np.sin(th)], axis=-1)
    cos1 = np.sum(n * din, axis=-1)
    Xs, ths, rs, Ls = [X], [th], [], []
    with np.errstate(invalid="ignore", divide="ignore"):
        for k in range(depth):
            n = np.stack([np.cos(th), np.sin(th)], axis=-1)
            r = din - 2 * np.sum(din * n, axis=-1, keepdims=True) * n
            r = r / np.linalg.norm(r, axis=-1, keepdims=True)
            rs.append(r)
            if k == depth - 1 and not last_exit:
                break
            s, th, X = _exit(wall, X, r, on_wall=True)
            Xs.append(X)
            ths.append(th)
            Ls.append(s)
            din = r
    return {"X": np.array(Xs), "theta": np.array(ths), "r": np.array(rs),
            "L": np.array(Ls).reshape(len(Ls), theta1.size), "d": d, "d_hat": d_hat,
            "cos1": cos1}


def _as_theta1(theta1, dtype=np.float64):
    return np.atleast_1d(np.asarray(theta1, dtype=dtype)).ravel()


def trace(wall, source, theta1, bounces, dtype=np.float64):
    """Trace the ray family through `bounces` reflections.

    theta1: (M,) first-hit normal angles [rad] (a scalar or any shape is flattened).
    Returns dict of arrays (B = bounces):
      X      (B, M, 2) hit points X_1..X_B
      r      (B, M, 2) unit outgoing directions after each hit
      L      (B, M)    chord X_k -> X_{k+1}
      theta  (B, M)    normal angle of each hit, wrapped to (-pi, pi]
      lit    (M,)      first hit lit: n1.d > 0
      cos1   (M,)      n1.d_hat (cosine of the first angle of incidence, signed)
      d_hat  (M, 2)    unit incident direction at the first hit
    Entries of unlit rays are NaN.
    dtype: working precision (np.longdouble: 80-bit extended on x86-64 Linux, the
    same as float64 on some platforms); results are returned as float64.
    """
    theta1 = _as_theta1(theta1, dtype)
    raw = _trace_raw(wall, source, theta1, bounces)
    lit = np.isfinite(raw["cos1"]) & (raw["cos1"] > 0)
    out = {"X": raw["X"][:bounces].copy(), "r": raw["r"].copy(),
           "L": raw["L"][:bounces].copy(), "theta": _wrap(raw["theta"][:bounces])}
    for key in out:
        out[key][:, ~lit] = np.nan
    out["lit"] = lit
    out["cos1"] = raw["cos1"]
    out["d_hat"] = raw["d_hat"]
    return {k: v if v.dtype == bool else v.astype(np.float64) for k, v in out.items()}


def _wrap(a):
    """Wrap angles to (-pi, pi]."""
    return np.arctan2(np.sin(a), np.cos(a))


def _line_lambda(Xm, rm, Xp, rp, X0, r0):
    """Intersect lines Xm + s rm and Xp + s rp; signed distance of the intersection
    from X0 along the unit r0.  Inputs (..., 2); returns (...)."""
    am = Xm - X0
    ap = Xp - X0
    dp = ap - am
    den = rm[..., 0] * rp[..., 1] - rm[..., 1] * rp[..., 0]
    num = dp[..., 0] * rp[..., 1] - dp[..., 1] * rp[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = num / den
    Q = am + s[..., None] * rm
    return np.sum(Q * r0, axis=-1)


def _richardson_select(T0, fac, max_order=H_MAX_ORDER, window=H_WINDOW):
    """Vectorised Richardson/Neville extrapolation to h -> 0 of values even in h,
    with a per-column choice of the step (in the spirit of Ridders' method).

    T0: (n, M) values at half-steps h_0 > h_1 > ... with h_{i-1}/h_i = sqrt(fac).
    Entry T[i][j] (1 <= j <= max_order) removes the h^2..h^2j terms using rows
    i-j..i; its error estimate is the largest of |T[i][j] - T[i][j-1]|,
    |T[i][j] - T[i-1][j-1]| and |T[i][j] - T[i-1][j]|.  Row i's candidate is its entry
    of smallest estimate.  Noisy values (small h, roundoff) agree by chance now and
    then, so the estimate of row i is the largest over rows i..i+window, which a
    chance agreement does not survive; the row of smallest such estimate is chosen.
    Returns (value (M,), error estimate (M,), row index (M,)).
    """
    n, M = T0.shape
    vals = np.full((n, M), np.nan, dtype=T0.dtype)
    errs = np.full((n, M), np.inf, dtype=T0.dtype)
    prev = [T0[0]]
    with np.errstate(invalid="ignore"):
        for i in range(1, n):
            cur = [T0[i]]
            for j in range(1, min(i, max_order) + 1):
                t = cur[j - 1] + (cur[j - 1] - prev[j - 1]) / (fac ** j - 1.0)
                err = np.maximum(np.abs(t - cur[j - 1]), np.abs(t - prev[j - 1]))
                if j < len(prev):
                    err = np.maximum(err, np.abs(t - prev[j]))
                err = np.where(np.isfinite(err), err, np.inf)
                upd = err < errs[i]
                errs[i] = np.where(upd, err, errs[i])
                vals[i] = np.where(upd, t, vals[i])
                cur.append(t)
            prev = cur
    pad = np.concatenate([errs, np.full((window, M), np.inf, dtype=errs.dtype)])
    werr = errs.copy()
    for w in range(1, window + 1):
        werr = np.maximum(werr, pad[w:w + n])
    # rows whose window runs past the ladder are used only if nothing else is finite
    row = np.argmin(werr, axis=0)
    cols = np.arange(M)
    return vals[row, cols], werr[row, cols], row


def envelope(wall, source, theta1, bounces, h_start=H_START, h_ratio=H_RATIO,
             levels=H_LEVELS, eps_pilot=EPS_PILOT, dtype=np.float64):
    """Brute-force caustic (envelope) points of bounces 1..B for the ray family.

    theta1: (M,) first-hit normal angles [rad].
    For each ray and bounce k the rays at theta1 -+ h are traced, their bounce-k lines
    intersected and the intersection measured from X_k along r_k(theta1); this is
    lam(h) = lam + c2 h^2 + c4 h^4 + ...  It is evaluated on the ladder
    h = h0 / h_ratio^i (i < levels) and extrapolated to h = 0 by a Richardson
    (Neville) tableau whose entry of smallest robust error estimate is kept, which
    balances truncation against roundoff per ray (see _richardson_select).  The ladder
    starts at h0 = h_start / rate, rate = max(1, |d psi_k/d theta1|,
    max_{j<=k} |d theta_j/d theta1|, 1/min_{j<=k} cos(i_j), R/|x_1 - S|): how fast
    the bounce-k line turns, the hits move, how grazing the path is and how close the
    first hit is to a point source (rates from a pilot central difference).

    Returns everything from trace() plus (B = bounces):
      E        (B, M, 2) caustic points X_k + lam_k r_k
      lam      (B, M)    signed distance along r_k [length]; < 0: virtual (behind X_k)
      lam_err  (B, M)    error bound estimate of lam [length]: 4 x the tableau's
                         estimate + 2e-12 R.  Measured against Coddington it covered
                         all but ~0.1% of points, those with errors <= 5e-11 R.  Tests
                         should skip points whose lam_err exceeds their tolerance.
      eps      (B, M)    the half-step h of the chosen tableau entry [rad]
      drawn    (B, M)    lit & finite & 0 <= lam <= L
      margin   (B, M)    min(cos1, lam/R, (L-lam)/R), R = mean_radius; > 0 iff drawn.
                         Unlit rays: cos1 (< 0).  Lit rays with non-finite lam: NaN.
    Entries of unlit rays (E, lam, lam_err) are NaN.
    dtype: working precision, as in trace(); np.longdouble (x86-64) cuts the roundoff
    by ~2000x, useful at ill-conditioned rays.  Results are float64.
    """
    theta1 = _as_theta1(theta1, dtype)
    M = theta1.size
    B = int(bounces)
    R = mean_radius(wall)
    out = trace(wall, source, theta1, B, dtype=dtype)
    lit = out["lit"]
    cen = _trace_raw(wall, source, theta1, B)

    # pilot rates
    pil = _trace_raw(wall, source, np.concatenate([theta1 - eps_pilot,
                                                   theta1 + eps_pilot]), B,
                     last_exit=False)
    rm, rp = pil["r"][:, :M], pil["r"][:, M:]
    dpsi = np.arctan2(rm[..., 0] * rp[..., 1] - rm[..., 1] * rp[..., 0],
                      np.sum(rm * rp, axis=-1)) / (2 * eps_pilot)
    dth = _wrap(pil["theta"][:, M:] - pil["theta"][:, :M]) / (2 * eps_pilot)
    rate = np.maximum(np.abs(dpsi), np.maximum.accumulate(np.abs(dth), axis=0))
    nrm = np.stack([np.cos(cen["theta"][:B]), np.sin(cen["theta"][:B])], axis=-1)
    cosi = np.abs(np.sum(cen["r"] * nrm, axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        rate = np.maximum(rate, 1.0 / np.minimum.accumulate(cosi, axis=0))
        if source["kind"] == "point":
            rate = np.maximum(rate, R / np.linalg.norm(cen["d"], axis=-1))
    rate = np.where(np.isfinite(rate), np.maximum(rate, 1.0), 1.0)
    h0 = np.clip(h_start / rate, 1e-9, h_start)                    # (B, M)

    lam = np.full((B, M), np.nan)
    lam_err = np.full((B, M), np.nan)
    eps = np.full((B, M), np.nan)
    X0, r0 = cen["X"][:B], cen["r"]
    scale = h_ratio ** -np.arange(levels)[:, None]                 # (levels, 1)
    for k in range(B):
        hs = h0[k][None, :] * scale                                # (levels, M)
        th = np.concatenate([(theta1 - hs).ravel(), (theta1 + hs).ravel()])
        tr = _trace_raw(wall, source, th, k + 1, last_exit=False)
        n = levels * M
        Xk, rk = tr["X"][k], tr["r"][k]
        T0 = _line_lambda(Xk[:n].reshape(levels, M, 2), rk[:n].reshape(levels, M, 2),
                          Xk[n:].reshape(levels, M, 2), rk[n:].reshape(levels, M, 2),
                          X0[k][None], r0[k][None])
        lam[k], werr, row = _richardson_select(T0, h_ratio ** 2)
        lam_err[k] = H_ERR_FACTOR * werr + H_ERR_FLOOR * R
        eps[k] = hs[row, np.arange(M)]

    lam[:, ~lit] = np.nan
    lam_err[:, ~lit] = np.nan
    L = out["L"]
    finite = np.isfinite(lam)
    with np.errstate(invalid="ignore"):
        drawn = lit[None, :] & finite & (lam >= 0) & (lam <= L)
        margin = np.minimum(np.minimum(out["cos1"][None, :], lam / R), (L - lam) / R)
    margin = np.where(lit[None, :], margin, np.broadcast_to(out["cos1"], lam.shape))
    margin = np.where(lit[None, :] & ~finite, np.nan, margin)
    out.update({"E": out["X"] + lam[..., None] * out["r"], "lam": lam,
                "lam_err": lam_err, "eps": eps, "drawn": drawn, "margin": margin})
    return out


# ---------------------------------------------------------------------------------
# Second independent route: Coddington's tangential-focus equation
# ---------------------------------------------------------------------------------

def coddington_lambda(wall, source, tr):
    """lam_k (B, M) from 1/s + 1/s' = 2/(rho cos i), s_{k+1} = L_k - s'_k.

    tr: a trace() result.  s_1 = |x - S| for a point source (the source is real, inside
    or outside), 1/s_1 = 0 for parallel light.  Works with inverse distances so that
    infinities pass through.  Independent of the secant brute force (uses only the
    traced hits, chords and the analytic rho).
    """
    B, M = tr["L"].shape
    if source["kind"] == "point":
        S = np.array([float(source["x"]), float(source["y"])])
        v = 1.0 / np.linalg.norm(tr["X"][0] - S, axis=-1)
    else:
        v = np.zeros(M)
    din = tr["d_hat"]
    lam = np.empty((B, M))
    with np.errstate(invalid="ignore", divide="ignore"):
        for k in range(B):
            th = tr["theta"][k]
            n = np.stack([np.cos(th), np.sin(th)], axis=-1)
            cosi = np.abs(np.sum(din * n, axis=-1))
            w = 2.0 / (radius_of_curvature(wall, th) * cosi) - v   # 1/s'
            lam[k] = 1.0 / w
            v = w / (tr["L"][k] * w - 1.0)                         # 1/(L - s')
            din = tr["r"][k]
    return lam


# ---------------------------------------------------------------------------------
# Closed forms (ERRATA.md, "Reference values")
# ---------------------------------------------------------------------------------

def cardioid(a, phi):
    """Circle radius a at the origin, point source on the rim at (a, 0): the one-bounce
    caustic rho(phi) = (2a/3)(1 + cos phi) about the cusp (-a/3, 0).
    phi: (...) polar angle about the cusp.  Returns (..., 2)."""
    phi = _float_array(phi)
    rho = (2.0 * a / 3.0) * (1 + np.cos(phi))
    return np.stack([-a / 3.0 + rho * np.cos(phi), rho * np.sin(phi)], axis=-1)


def nephroid(a, t):
    """Circle radius a at the origin, parallel light travelling along -x
    (from_angle = 0): (a/4)(3 cos t - cos 3t, 3 sin t - sin 3t).  t (...) equals the
    first-hit normal angle theta1 (lit for cos t < 0).  Returns (..., 2)."""
    t = _float_array(t)
    return (a / 4.0) * np.stack([3 * np.cos(t) - np.cos(3 * t),
                                 3 * np.sin(t) - np.sin(3 * t)], axis=-1)


def circle_general(a, mu, t):
    """Circle radius a at the origin, point source at (mu a, 0); t (...) the polar
    angle of the hit point (= theta1).  One-bounce caustic point (..., 2):
      x = mu (1 - 3 mu cos t + 2 mu cos^3 t) / (3 mu cos t - 1 - 2 mu^2),
      y = 2 mu^2 sin^3 t / (1 + 2 mu^2 - 3 mu cos t),
    evaluated with u = 1 - cos t = 2 sin^2(t/2) so that the 0/0 at mu = 1, t -> 0
    does not cost digits: with D = -(1 - mu)(1 - 2 mu) - 3 mu u (the denominator of
    x), x = mu ((1 - mu) - 3 mu u + 6 mu u^2 - 2 mu u^3) / D, y = -2 mu^2 sin^3 t / D.
    """
    t = _float_array(t)
    mu = _float_array(mu)
    u = 2 * np.sin(t / 2) ** 2
    s = np.sin(t)
    D = -(1 - mu) * (1 - 2 * mu) - 3 * mu * u
    with np.errstate(invalid="ignore", divide="ignore"):
        x = mu * ((1 - mu) - 3 * mu * u + 6 * mu * u ** 2 - 2 * mu * u ** 3) / D
        y = -2 * mu ** 2 * s ** 3 / D
    return a * np.stack(np.broadcast_arrays(x, y), axis=-1)


def ellipse_focus(a, b, focus_sign, cx=0.0, cy=0.0, rotation=0.0):
    """Focus focus_sign * (sqrt(a^2-b^2), 0) of the (posed) ellipse, (..., 2)."""
    f = np.asarray(focus_sign, dtype=float) * np.sqrt(a * a - b * b)
    return np.stack(np.broadcast_arrays(cx + np.cos(rotation) * f,
                                        cy + np.sin(rotation) * f), axis=-1)


def ellipse_focus_image(a, b, focus_sign, cx=0.0, cy=0.0, rotation=0.0):
    """Source at the focus focus_sign * c: every first-bounce ray passes through the
    other focus, returned as (..., 2)."""
    return ellipse_focus(a, b, -np.asarray(focus_sign, dtype=float), cx, cy, rotation)


def circle_lambda_unnormalised(a, d, theta):
    """ERRATA E3: lam = a (d cos th - a) / (3 a d cos th - a^2 - 2 d^2) for a circle of
    radius a and source (d, 0), in the convention r = H (x - S) NOT normalised (the
    length along the unit ray is lam * |x - S|).  Broadcast over a, d, theta.
    Evaluated with u = 1 - cos th = 2 sin^2(th/2):
    lam = a ((d - a) - d u) / (-(a - d)(a - 2 d) - 3 a d u), exact 1/3 at d = a."""
    a, d, theta = (_float_array(v) for v in (a, d, theta))
    u = 2 * np.sin(theta / 2) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return a * ((d - a) - d * u) / (-(a - d) * (a - 2 * d) - 3 * a * d * u)


# ---------------------------------------------------------------------------------
# Self-check
# ---------------------------------------------------------------------------------

def _main():
    """Measure the brute force against the closed forms and Coddington; print errors
    as fractions of the wall's mean radius R."""
    M = 2000
    th = np.linspace(-np.pi, np.pi, M, endpoint=False) + 1e-3
    worst = {}
    t_start = time.perf_counter()

    def report(name, err):
        worst[name] = float(err)
        print(f"  {name:58s} {err:9.2e}")

    a = 10.0
    wall = {"kind": "circle", "radius": a}
    print("ERRATA circle lambda reference values (a = 10, theta = 1.1), unnormalised:")
    for dd, refv in [(10, 0.33333), (8, 0.53478), (6, 0.80556), (2, 1.12557)]:
        env = envelope(wall, {"kind": "point", "x": dd, "y": 0.0}, [1.1], 1)
        lu = env["lam"][0, 0] / np.linalg.norm(boundary_point(wall, 1.1) - [dd, 0])
        cf = circle_lambda_unnormalised(a, dd, 1.1)
        print(f"    d={dd:2d}: brute {lu:.12f}  closed form {cf:.12f}  ERRATA {refv}")
        assert abs(lu - refv) < 6e-6
        report(f"|brute - closed form| lambda, d={dd}", abs(lu - cf))

    print("one bounce, closed forms: max |E_brute - E_closed| / R over lit rays with E"
          " inside:")
    for mu in [0.0, 0.3, 0.5, 0.7, 0.9, 1.0, 1.5, 3.0]:
        env = envelope(wall, {"kind": "point", "x": mu * a, "y": 0.0}, th, 1)
        ok = env["lit"] & _inside(wall, env["E"][0])
        err = np.abs(env["E"][0] - circle_general(a, mu, th))[ok]
        report(f"circle_general mu={mu} (t = theta1; {ok.sum()} points)", err.max() / a)
    env = envelope(wall, {"kind": "point", "x": a, "y": 0.0}, th, 1)
    q = env["E"][0][env["lit"]] - [-a / 3, 0]
    phi = np.arctan2(q[:, 1], q[:, 0])
    res = np.abs(np.hypot(q[:, 0], q[:, 1]) - (2 * a / 3) * (1 + np.cos(phi)))
    report("cardioid: radial residual about the cusp (>= distance)", res.max() / a)
    env = envelope(wall, {"kind": "parallel", "from_angle": 0.0}, th, 1)
    lit = env["lit"]
    report("nephroid (t = theta1)",
           np.max(np.abs(env["E"][0][lit] - nephroid(a, th[lit]))) / a)
    env = envelope(wall, {"kind": "point", "x": 0.0, "y": 0.0}, th, 6)
    report("source at the centre: every bounce's E at the centre (6 bounces)",
           np.max(np.abs(env["E"])) / a)
    for ea, eb, pose in [(10.0, 6.0, dict(cx=0, cy=0, rotation=0)),
                         (10.0, 6.0, dict(cx=1.5, cy=-2.0, rotation=0.7)),
                         (10.0, 3.0, dict(cx=-1.0, cy=0.5, rotation=-2.0))]:
        for sign in (+1, -1):
            w = {"kind": "ellipse", "a": ea, "b": eb, **pose}
            F = ellipse_focus(ea, eb, sign, **pose)
            env = envelope(w, {"kind": "point", "x": F[0], "y": F[1]}, th, 1)
            assert env["drawn"][0].all()
            err = np.max(np.linalg.norm(env["E"][0] - ellipse_focus_image(
                ea, eb, sign, **pose), axis=-1)) / mean_radius(w)
            report(f"ellipse {ea:g}x{eb:g} focus {sign:+d} pose "
                   f"{tuple(float(v) for v in pose.values())}: E1 = other focus", err)

    print("bounces 1..6 against Coddington, max |lam_brute - lam_codd| / R per bounce")
    print("  over drawn points; then max over lit points with E inside the wall; the")
    print("  largest lam_err/R among drawn points; rays with lam_err > 1e-10 R; time:")
    walls = {
        "circle": {"kind": "circle", "radius": 10.0, "cx": 0.5, "cy": -0.3},
        "ellipse .7": {"kind": "ellipse", "a": 10.0, "b": 7.0, "cx": 0.4, "cy": 0.2,
                       "rotation": 0.5},
        "ellipse .4": {"kind": "ellipse", "a": 10.0, "b": 4.0, "cx": 0.4, "cy": 0.2,
                       "rotation": 0.5},
        "fourier": {"kind": "fourier", "r0": 10.0, "c": {2: 0.5, 4: 0.1},
                    "s": {3: -0.2}, "cx": -0.3, "cy": 0.4, "rotation": 0.3},
    }
    sources = {
        "centre-ish": {"kind": "point", "x": 1.0, "y": 0.5},
        "inside": {"kind": "point", "x": 4.0, "y": 2.0},
        "near rim": {"kind": "point", "x": 8.0, "y": -3.5},
        "outside": {"kind": "point", "x": -25.0, "y": 8.0},
        "parallel": {"kind": "parallel", "from_angle": 2.0},
    }
    timings = {}
    missed = 0
    for wname, w in walls.items():
        R = mean_radius(w)
        for sname, src in sources.items():
            t0 = time.perf_counter()
            env = envelope(w, src, th, 6)
            timings[(wname, sname)] = time.perf_counter() - t0
            dev = np.abs(env["lam"] - coddington_lambda(w, src, env)) / R
            drawn = env["drawn"]
            ins = env["lit"][None] & _inside(w, env["E"])
            per_d = [np.max(np.where(drawn[k], dev[k], 0)) for k in range(6)]
            per_i = np.max(np.where(ins, dev, 0))
            est = env["lam_err"] / R
            flagged = int((drawn & (est > 1e-10)).sum())
            good = drawn & (est <= 1e-10)
            missed += int((drawn & (dev > est)).sum())   # lam_err failed to cover
            print(f"  {wname:10s} {sname:10s} " + " ".join(f"{e:7.1e}" for e in per_d)
                  + f" | ins {per_i:7.1e} | est {np.max(np.where(drawn, est, 0)):7.1e}"
                  + f" | >1e-10: {flagged:3d} of {int(drawn.sum()):5d}"
                  + f" | {timings[(wname, sname)]:.2f}s")
            worst[f"{wname} {sname} drawn"] = max(per_d)
            worst[f"{wname} {sname} drawn, lam_err <= 1e-10 R"] = float(
                np.max(np.where(good, dev, 0)))
    print(f"  drawn points whose error exceeds lam_err: {missed}")
    w_ok = [v for k, v in worst.items() if k.endswith("<= 1e-10 R")]
    print(f"  worst error over drawn points with lam_err <= 1e-10 R: {max(w_ok):.2e}")

    print("ellipse 10x6, source at a focus: every bounce's caustic is a focus again,")
    print("  but the pencil contracts by ~(a-c)/(a+c) per bounce, so brute force loses")
    print("  about log10((a+c)/(a-c)) digits per bounce; max |E_k - focus| / R and")
    print("  max lam_err / R per bounce:")
    w = {"kind": "ellipse", "a": 10.0, "b": 6.0}
    F = ellipse_focus(10.0, 6.0, 1)
    env = envelope(w, {"kind": "point", "x": F[0], "y": F[1]}, th, 6)
    R = mean_radius(w)
    dF = np.minimum(np.linalg.norm(env["E"] - F, axis=-1),
                    np.linalg.norm(env["E"] + F, axis=-1)) / R
    print("  |E-F| " + " ".join(f"{np.max(np.where(env['drawn'][k], dF[k], 0)):7.1e}"
                             for k in range(6)))
    print("  est   " + " ".join(
        f"{np.max(np.where(env['drawn'][k], env['lam_err'][k], 0)) / R:7.1e}"
        for k in range(6)))

    if np.finfo(np.longdouble).eps < 1e-18:
        print("extended precision (np.longdouble) brute force, 400 rays x 6 bounces:")
        th4 = th[::5]
        for wname in ["ellipse .4", "fourier"]:
            w = walls[wname]
            R = mean_radius(w)
            for sname in ["centre-ish", "parallel"]:
                src = sources[sname]
                e64 = envelope(w, src, th4, 6)
                eld = envelope(w, src, th4, 6, dtype=np.longdouble)
                m = e64["drawn"] & eld["drawn"]
                lc = coddington_lambda(w, src, eld)
                d1 = np.max(np.where(m, np.abs(eld["lam"] - lc), 0)) / R
                d2 = np.max(np.where(m, np.abs(e64["lam"] - eld["lam"]), 0)) / R
                print(f"  {wname:10s} {sname:10s} |ld - Coddington| {d1:7.1e}"
                      f"   |float64 - ld| {d2:7.1e}")
    else:
        print("np.longdouble is float64 here: extended precision check skipped")

    print("Fourier solver against the exact circle (r0 only, posed), 6 bounces:")
    fw = {"kind": "fourier", "r0": 10.0, "cx": 0.5, "cy": -0.3}
    cw = {"kind": "circle", "radius": 10.0, "cx": 0.5, "cy": -0.3}
    for sname in ["inside", "outside", "parallel"]:
        ef = envelope(fw, sources[sname], th, 6)
        ec = envelope(cw, sources[sname], th, 6)
        report(f"max |X_fourier - X_circle| / R, {sname}",
               np.nanmax(np.abs(ef["X"] - ec["X"])) / 10)
        ok = ef["drawn"] & ec["drawn"]
        report(f"max |E_fourier - E_circle| / R (drawn), {sname}",
               np.max(np.abs(ef["E"] - ec["E"])[ok]) / 10)

    print(f"worst closed-form error: "
          f"{max(v for k, v in worst.items() if 'drawn' not in k):.2e}")
    print("timings for 2000 rays x 6 bounces: " + ", ".join(
        f"{w} {t:.2f}s" for (w, s), t in timings.items() if s == "inside"))
    print(f"total {time.perf_counter() - t_start:.1f}s")


if __name__ == "__main__":
    _main()
