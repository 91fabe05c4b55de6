"""Independent brute-force reference for caustic envelopes inside a convex wall.

Pure numpy, float64.  Nothing here imports the library under test; the point of this
module is to compute the same quantities by a different route, so that the tests can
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
at theta1 -+ eps, intersect their bounce-k lines, measure the intersection from X_k
along r_k, and Richardson-extrapolate over eps, eps/2, eps/4 (the symmetric secant
intersection is an even function of eps).  eps is chosen per ray and per bounce from a
pilot estimate of how fast the bounce-k line turns with theta1.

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
EPS_PILOT = 1e-6  # step of the pilot estimate of the turning rate


# ---------------------------------------------------------------------------------
# Walls
# ---------------------------------------------------------------------------------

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
    theta = np.asarray(theta, dtype=float)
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
    theta = np.asarray(theta, dtype=float)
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
    theta = np.asarray(theta, dtype=float)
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
    """Bool (...): point(s) P (..., 2) strictly inside the wall (sampled for Fourier)."""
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


def _exit(wall, p, u, iters_bisect=6, iters_newton=8):
    """Where the ray p + s u (p inside or on the wall, u unit) leaves the wall.

    p, u: (M, 2).  Returns s (M,) [length, = chord when p is on the wall],
    theta (M,) normal angle at the exit and X (M, 2) the exit point.  A start point on
    the wall is skipped automatically when u points inward (the exit is the other
    root); when u points outward the result is p itself (s ~ 0).
    """
    cx, cy, rot = _pose(wall)
    kind = wall["kind"]
    if kind == "circle":
        a = float(wall["radius"])
        q = p - np.array([cx, cy])
        A = np.sum(u * u, axis=-1)
        B = np.sum(q * u, axis=-1)
        C = np.sum(q * q, axis=-1) - a * a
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
        C = ia * px * px + ib * py * py - 1.0
        s = _quadratic_exit(A, B, C)
        xl, yl = px + s * ux, py + s * uy
        th = np.arctan2(yl * ib, xl * ia) + rot
        X = p + s[:, None] * u
        return s, th, X
    if kind != "fourier":
        raise ValueError(f"unknown wall kind {kind!r}")

    # Fourier: f(theta) = det(x(theta) - p, u) is strictly decreasing on the half
    # circle n(theta).u > 0 (f' = -rho n.u), f >= 0 at its start, <= 0 at its end.
    # A few bisection steps, then Newton safeguarded by the bracket.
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
        for _ in range(iters_newton):
            x, y, rho, ct, st = _fourier_eval(coef, th, True)
            fv = (x - px) * uy - (y - py) * ux
            fp = -rho * (ct * ux + st * uy)
            lo = np.where(fv > 0, th, lo)
            hi = np.where(fv < 0, th, hi)
            new = th - fv / fp
            ok = (new >= lo) & (new <= hi)
            th = np.where(fv == 0, th, np.where(ok, new, 0.5 * (lo + hi)))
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
        phi = float(source["from_angle"])
        d = np.broadcast_to(-np.array([np.cos(phi), np.sin(phi)]), X1.shape).copy()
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
            s, th, X = _exit(wall, X, r)
            Xs.append(X)
            ths.append(th)
            Ls.append(s)
            din = r
    return {"X": np.array(Xs), "theta": np.array(ths), "r": np.array(rs),
            "L": np.array(Ls).reshape(len(Ls), theta1.size), "d": d, "d_hat": d_hat,
            "cos1": cos1}


def _as_theta1(theta1):
    return np.atleast_1d(np.asarray(theta1, dtype=float)).ravel()


def trace(wall, source, theta1, bounces):
    """Trace the ray family through `bounces` reflections.

    theta1: (M,) first-hit normal angles [rad] (a scalar or any shape is flattened).
    Returns dict of arrays (B = bounces):
      X      (B, M, 2) hit points X_1..X_B
      r      (B, M, 2) unit outgoing directions after each hit
      L      (B, M)    chord X_k -> X_{k+1}
      theta  (B, M)    normal angle of each hit
      lit    (M,)      first hit lit: n1.d > 0
      cos1   (M,)      n1.d_hat (cosine of the first angle of incidence, signed)
      d_hat  (M, 2)    unit incident direction at the first hit
    Entries of unlit rays are NaN.
    """
    theta1 = _as_theta1(theta1)
    raw = _trace_raw(wall, source, theta1, bounces)
    lit = np.isfinite(raw["cos1"]) & (raw["cos1"] > 0)
    out = {"X": raw["X"][:bounces].copy(), "r": raw["r"].copy(),
           "L": raw["L"][:bounces].copy(), "theta": raw["theta"][:bounces].copy()}
    for key in out:
        out[key][:, ~lit] = np.nan
    out["lit"] = lit
    out["cos1"] = raw["cos1"]
    out["d_hat"] = raw["d_hat"]
    return out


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


def _ridders(T0, fac, max_order=H_MAX_ORDER):
    """Vectorised Richardson/Neville extrapolation to h -> 0 of values even in h,
    choosing per column the tableau entry with the smallest estimated error (as in
    Ridders' method, but over the whole ladder: no early stop).

    T0: (n, M) values at half-steps h_0 > h_1 > ... with h_{i-1}/h_i = sqrt(fac).
    Entry T[i][j] (j >= 1) removes the h^2..h^2j terms using rows i-j..i; its error
    estimate is the largest of |T[i][j] - T[i][j-1]|, |T[i][j] - T[i-1][j-1]| and
    |T[i][j] - T[i-1][j]| (four values must agree, so that a chance crossing at a
    too large h is not mistaken for convergence).
    Returns (value (M,), error estimate (M,), row index of the chosen entry (M,)).
    """
    n, M = T0.shape
    best = np.full(M, np.inf)
    ans = np.full(M, np.nan)
    row = np.zeros(M, dtype=int)
    prev = [T0[0]]
    with np.errstate(invalid="ignore"):
        for i in range(1, n):
            cur = [T0[i]]
            for j in range(1, min(i, max_order) + 1):
                t = cur[j - 1] + (cur[j - 1] - prev[j - 1]) / (fac ** j - 1.0)
                err = np.maximum(np.abs(t - cur[j - 1]), np.abs(t - prev[j - 1]))
                if j < len(prev):
                    err = np.maximum(err, np.abs(t - prev[j]))
                upd = err < best
                best = np.where(upd, err, best)
                ans = np.where(upd, t, ans)
                row = np.where(upd, i, row)
                cur.append(t)
            prev = cur
    return ans, best, row


def envelope(wall, source, theta1, bounces, h_start=H_START, h_ratio=H_RATIO,
             levels=H_LEVELS, eps_pilot=EPS_PILOT):
    """Brute-force caustic (envelope) points of bounces 1..B for the ray family.

    theta1: (M,) first-hit normal angles [rad].
    For each ray and bounce k the rays at theta1 -+ h are traced, their bounce-k lines
    intersected and the intersection measured from X_k along r_k(theta1); this is
    lam(h) = lam + c2 h^2 + c4 h^4 + ...  It is evaluated on the ladder
    h = h0 / h_ratio^i (i < levels) and extrapolated to h = 0 with Ridders' method,
    which also picks the step where truncation and roundoff balance.  The ladder
    starts at h0 = h_start / rate, rate = max(1, |d psi_k/d theta1|,
    max_{j<=k} |d theta_j/d theta1|, 1/min_{j<=k} cos(i_j), R/|x_1 - S|): how fast
    the bounce-k line turns, the hits move, how grazing the path is and how close the
    first hit is to a point source (rates from a pilot central difference).

    Returns everything from trace() plus (B = bounces):
      E        (B, M, 2) caustic points X_k + lam_k r_k
      lam      (B, M)    signed distance along r_k [length]; < 0: virtual (behind X_k)
      lam_err  (B, M)    Ridders' error estimate of lam [length]
      eps      (B, M)    the half-step h of the chosen tableau entry [rad]
      drawn    (B, M)    lit & finite & 0 <= lam <= L
      margin   (B, M)    min(cos1, lam/R, (L-lam)/R), R = mean_radius; > 0 iff drawn.
                         Unlit rays: cos1 (< 0).  Lit rays with non-finite lam: NaN.
    Entries of unlit rays (E, lam, lam_err) are NaN.
    """
    theta1 = _as_theta1(theta1)
    M = theta1.size
    B = int(bounces)
    R = mean_radius(wall)
    out = trace(wall, source, theta1, B)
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
        lam[k], lam_err[k], row = _ridders(T0, h_ratio ** 2)
        eps[k] = hs[row, np.arange(M)]

    lam[:, ~lit] = np.nan
    lam_err[:, ~lit] = np.nan
    L = out["L"]
    finite = np.isfinite(lam)
    with np.errstate(invalid="ignore"):
        drawn = lit[None, :] & finite & (lam >= 0) & (lam <= L)
        margin = np.minimum(np.minimum(out["cos1"][None, :], lam / R), (L - lam) / R)
    margin = np.where(lit[None, :], margin, out["cos1"][None, :] + 0 * lam)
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
    phi = np.asarray(phi, dtype=float)
    rho = (2.0 * a / 3.0) * (1 + np.cos(phi))
    return np.stack([-a / 3.0 + rho * np.cos(phi), rho * np.sin(phi)], axis=-1)


def nephroid(a, t):
    """Circle radius a at the origin, parallel light travelling along -x
    (from_angle = 0): (a/4)(3 cos t - cos 3t, 3 sin t - sin 3t).  t (...) equals the
    first-hit normal angle theta1 (lit for cos t < 0).  Returns (..., 2)."""
    t = np.asarray(t, dtype=float)
    return (a / 4.0) * np.stack([3 * np.cos(t) - np.cos(3 * t),
                                 3 * np.sin(t) - np.sin(3 * t)], axis=-1)


def circle_general(a, mu, t):
    """Circle radius a at the origin, point source at (mu a, 0); t (...) the polar
    angle of the hit point (= theta1).  One-bounce caustic point (..., 2)."""
    t = np.asarray(t, dtype=float)
    mu = np.asarray(mu, dtype=float)
    c, s = np.cos(t), np.sin(t)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = mu * (1 - 3 * mu * c + 2 * mu * c ** 3) / (3 * mu * c - 1 - 2 * mu ** 2)
        y = 2 * mu ** 2 * s ** 3 / (1 + 2 * mu ** 2 - 3 * mu * c)
    return a * np.stack(np.broadcast_arrays(x, y), axis=-1)


def ellipse_focus(a, b, focus_sign, cx=0.0, cy=0.0, rotation=0.0):
    """Focus (+-sqrt(a^2-b^2), 0) of the (posed) ellipse, (..., 2)."""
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
    length along the unit ray is lam * |x - S|).  Broadcast over a, d, theta."""
    a, d, theta = (np.asarray(v, dtype=float) for v in (a, d, theta))
    c = np.cos(theta)
    with np.errstate(invalid="ignore", divide="ignore"):
        return a * (d * c - a) / (3 * a * d * c - a * a - 2 * d * d)


# ---------------------------------------------------------------------------------
# Self-check
# ---------------------------------------------------------------------------------

def _main():
    np.set_printoptions(precision=3)
    M = 2000
    th = np.linspace(-np.pi, np.pi, M, endpoint=False) + 1e-3
    worst = {}

    def report(name, err):
        worst[name] = err
        print(f"  {name:55s} {err:9.2e}")

    print("circle lambda reference values (a = 10, theta = 1.1):")
    a = 10.0
    wall = {"kind": "circle", "radius": a}
    for dd, ref in [(10, 0.33333), (8, 0.53478), (6, 0.80556), (2, 1.12557)]:
        src = {"kind": "point", "x": dd, "y": 0.0}
        env = envelope(wall, src, [1.1], 1)
        x = boundary_point(wall, 1.1)
        lu = env["lam"][0, 0] / np.linalg.norm(x - [dd, 0])
        cf = circle_lambda_unnormalised(a, dd, 1.1)
        print(f"    d={dd:2d}: brute {lu:.10f}  closed form {cf:.10f}  ERRATA {ref}"
              f"  |brute-cf| {abs(lu - cf):.1e}")
        assert abs(round(float(lu), 5) - ref) <= 1e-5 + 1e-12
        worst[f"lambda d={dd}"] = abs(lu - cf)

    print("max |E_brute - E_closed| / radius (one bounce, E inside the wall):")
    for mu in [0.0, 0.3, 0.5, 0.7, 0.9, 1.0, 1.5, 3.0]:
        src = {"kind": "point", "x": mu * a, "y": 0.0}
        env = envelope(wall, src, th, 1)
        E, ok = env["E"][0], env["lit"] & _inside(wall, env["E"][0])
        ref = circle_general(a, mu, th)
        report(f"circle_general mu={mu}", np.nanmax(np.abs(E - ref)[ok]) / a)
    env = envelope(wall, {"kind": "point", "x": a, "y": 0.0}, th, 1)
    E = env["E"][0][env["lit"]]
    q = E - [-a / 3, 0]
    rad = np.hypot(q[:, 0], q[:, 1])
    res = np.abs(rad - np.linalg.norm(cardioid(a, np.arctan2(q[:, 1], q[:, 0]))
                                      - [-a / 3, 0], axis=-1))
    report("cardioid (radial residual about the cusp)", res.max() / a)
    dense = cardioid(a, np.linspace(-np.pi, np.pi, 200001))
    dist = np.min(np.linalg.norm(E[::10, None] - dense[None, ::1], axis=-1), axis=1)
    report("cardioid (distance to 2e5-sampled curve, every 10th)", dist.max() / a)
    env = envelope(wall, {"kind": "parallel", "from_angle": 0.0}, th, 1)
    lit = env["lit"]
    report("nephroid (t = theta1)", np.max(np.abs(env["E"][0][lit]
                                                   - nephroid(a, th[lit]))) / a)

    print("ellipse, source at a focus -> first-bounce point at the other focus:")
    for pose in [dict(cx=0, cy=0, rotation=0), dict(cx=1.5, cy=-2.0, rotation=0.7)]:
        for sign in (+1, -1):
            ea, eb = 10.0, 6.0
            w = {"kind": "ellipse", "a": ea, "b": eb, **pose}
            F = ellipse_focus(ea, eb, sign, **pose)
            env = envelope(w, {"kind": "point", "x": F[0], "y": F[1]}, th, 1)
            assert env["drawn"][0].all()
            err = np.max(np.linalg.norm(env["E"][0] - ellipse_focus_image(
                ea, eb, sign, **pose), axis=-1)) / mean_radius(w)
            report(f"ellipse focus sign={sign:+d} pose={tuple(pose.values())}", err)

    print("bounces 1..6: max |lam_brute - lam_Coddington| / R over drawn points")
    print("  (and over all lit points with E inside the wall), per bounce:")
    walls = {
        "circle": {"kind": "circle", "radius": 10.0, "cx": 0.5, "cy": -0.3},
        "ellipse": {"kind": "ellipse", "a": 10.0, "b": 7.0, "cx": 0.4, "cy": 0.2,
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
    for wname, w in walls.items():
        R = mean_radius(w)
        for sname, src in sources.items():
            t0 = time.perf_counter()
            env = envelope(w, src, th, 6)
            timings[(wname, sname)] = time.perf_counter() - t0
            lc = coddington_lambda(w, src, env)
            dev = np.abs(env["lam"] - lc) / R
            ins = env["lit"][None] & _inside(w, env["E"])
            per_d = [np.nanmax(np.where(env["drawn"][k], dev[k], 0)) for k in range(6)]
            per_i = [np.nanmax(np.where(ins[k], dev[k], 0)) for k in range(6)]
            est = np.nanmax(np.where(env["drawn"], env["lam_err"], 0)) / R
            print(f"  {wname:8s} {sname:10s} drawn " + " ".join(f"{e:8.1e}" for e in per_d)
                  + f" | inside {max(per_i):8.1e} | est {est:7.1e}"
                  + f" | {timings[(wname, sname)]:.2f}s")
            worst[f"{wname} {sname} drawn"] = max(per_d)
            worst[f"{wname} {sname} inside"] = max(per_i)

    print("Fourier solver vs exact circle (r0 only, posed), 6 bounces:")
    fw = {"kind": "fourier", "r0": 10.0, "cx": 0.5, "cy": -0.3}
    cw = {"kind": "circle", "radius": 10.0, "cx": 0.5, "cy": -0.3}
    src = sources["inside"]
    ef, ec = envelope(fw, src, th, 6), envelope(cw, src, th, 6)
    report("max |X_fourier - X_circle| / R", np.nanmax(np.abs(ef["X"] - ec["X"])) / 10)
    ok = ef["drawn"] & ec["drawn"]
    report("max |E_fourier - E_circle| / R (drawn)",
           np.nanmax(np.abs(ef["E"] - ec["E"])[ok]) / 10)

    print(f"worst of everything above: {max(worst.values()):.2e}")
    print("timings for 2000 rays x 6 bounces: " + ", ".join(
        f"{w}/{s} {t:.2f}s" for (w, s), t in timings.items() if s == "inside"))


if __name__ == "__main__":
    _main()
