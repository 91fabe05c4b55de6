"""The wall's reflectivity r from the brightness of the bounce orders along fitted caustics.

Given the fitted 2D geometry (wall, source), the brightness of the caustic of bounce k
is r^k times a factor the model computes. This module measures the caustics' amplitudes
in the photo's linear luminance, divides out that factor and fits r, with a sigma from a
jackknife over blocks of caustic.

Physics (the derivation; every factor was checked against renders, see below)
-------------------------------------------------------------------------------
Rays are labelled by theta, the first-hit normal angle. After k hits the projected
(horizontal) ray is X_k + lambda r_k; its 3D rays land at every point of it, one per
slope. Let w(theta, l) be the power landing per unit of theta and per unit horizontal
path length l along that projected ray (the 3D weighting, below). Near the caustic point
C(theta) = X_k + lambda_c r_k, a point at distance d on the lit (convex) side is reached
by two rays, tangent to the caustic at arc distances +-mu with d = mu^2 / (2 rho_c)
(rho_c the caustic's radius of curvature); the area element of the ray family is
|det(dX/dtheta + lambda dr/dtheta, r)| dtheta dlambda = |beta'| |mu| dtheta dlambda
(beta' = d(ray angle)/dtheta). So the irradiance is

    E(d) = 2 w / (|beta'| sqrt(2 rho_c d)) = A / sqrt(d),
    A = r^k sqrt(2) w / sqrt(|beta'| |s'|),          (rho_c = s' / beta')

with s' = |dC/dtheta| the caustic's arc length per unit theta. Both beta' and s' come
from the model by forward-mode autodiff of the caustic along theta (second derivatives
of the trace). A is independent of how the rays are labelled.

The 3D weighting w. An isotropic lamp of intensity I0 at height H: a ray leaving at polar
angle alpha from the downward vertical lands at horizontal distance l = H tan alpha, and
dOmega = sin alpha dalpha dphi gives

    w = I0 H l / (H^2 + l^2)^(3/2) |dphi/dtheta|,   dphi/dtheta = det(u, dX_1/dtheta) / l_1

(u the unit incident direction, l_1 the distance from the lamp's foot to the first hit,
l = l_1 + L_1 + ... + L_{k-1} + lambda_c the whole horizontal path). The sun: the rays
cross the rim plane uniformly, so w = E |det(u, dX_1/dtheta)| is uniform in l and does
not depend on the elevation. In either case w is zero outside the lit range of l (the 3D
ray must meet the first wall below the rim, and from a lamp outside or the sun enter over
the rim; ``caustic_fit.truth`` writes the conditions). Those ranges depend on the rim
height D and the lamp height H (the sun's elevation), which the 2D model cannot see.

In the photo. A top-down or rectified view maps the mm-normal of the caustic onto a pixel
normal with a stretch s_n (px per mm), so the profile in pixels is A sqrt(s_n) / sqrt(d).
Blurred by a Gaussian PSF of width sigma it becomes A sqrt(s_n / sigma) P g((d - x0) /
sigma), g = ``ridges.caustic_profile`` (peak 1) and P = 1.0211 (the peak of 1/sqrt(x)
blurred by a unit Gaussian). Each caustic point's luminance profile along its pixel
normal is fitted by B0 + B1 tau + B g((tau - x0) / sigma) (x0 free within +-1.5 px, a
single sigma for the image), and B / (sqrt(s_n) f) is r^k times a constant, f being the
model's factor for that point.

Checked on renders (r = 1, lamp inside, 800 px, R = 320 px, PSF 1.5 px): the fitted B
over the absolute prediction (exposure x albedo x I0 x the factor above) has a median of
0.965 for bounce 1 and 0.969 for bounce 2: the factor is right to 4% in absolute terms
and to 0.5% in the ratio of the bounces (the 3% common shortfall is the renderer's
bilinear splat, which widens the PSF a little).

What is unknown and how it is handled
-------------------------------------
- The lamp's height H enters w through l / (H^2 + l^2)^(3/2): fitted jointly with r. It
  is identified by the change of brightness along each caustic (l varies along it); for a
  lamp far below or far above the path lengths H cancels out (w ~ H / l^2 or l / H^2), so
  an unidentified H costs no accuracy there. The jackknife sigma includes H's share.
- The lit ranges (D, H, the sun's elevation): measured, not modelled in full. A point is
  bright where its fitted amplitude is significant; the one free lit parameter (for the
  sun t = D tan(e)^-1, the horizontal run from the rim to the floor; for a lamp q = 1 -
  D / H) is chosen so that the model's lit mask matches the bright points best, and only
  points whose two branches l +- mu (mu = sqrt(2 rho_c d_window), the arc length over
  which the fold's window sees the lit edge) are inside the lit range are used.
- Points are left out near cusps (rho_c short against the profile window), near the wall
  (``wall_band_px``), near other caustics (whose light would enter the window), out of the
  image, and where the image clips.

The fit. For the kept points, B_i = c r^k_i m_i(H) by weighted least squares (weights the
profile fits' formal errors; c profiled out, r and H by a grid then Nelder-Mead), with
outliers (crossings of unmodelled edges, higher orders the model has not got) rejected at
4 robust sigmas. sigma of r is the quadrature sum of (a) the delete-one-block jackknife
over blocks of about 40 px of caustic (neighbouring points share pixels, so points are
not independent), (b) for a lamp of unknown height, half the range of r over the heights
whose rss stays within one block-chi^2 of the best, and (c) a 3% systematic floor (the
accuracy to which the bounce ratio of the factor was verified). A bounce order counts as
visible when it keeps at least ``min_points`` points in at least two blocks; with fewer
than two visible orders r is not measurable: value None, with the reason.

Points are also left out when a step of the light field crosses their window: the ends of
each leg's lit range (leg 0 from the lamp to the first hit, leg j along r_j) land on the
floor along curves (the rim's shadow, the edges of each order's lit region), computed
from the model with the matched lit parameter.

Measured (benchmarks/bench_reflectivity.py: 800 px, R = 320 px, PSF 1.5 px, 2e7 rays, two
bounces, truth geometry), r_est +- sigma for r = 0.5 / 0.7 / 0.9:
  lamp inside (H = 30 fitted):  0.517 +- 0.035, 0.701 +- 0.050, 0.900 +- 0.060
  sun at 40 degrees:            0.494 +- 0.016, 0.691 +- 0.021, 0.888 +- 0.027
  lamp outside, H fitted:       0.467 +- 0.017, 0.660 +- 0.023, 0.853 +- 0.027
  lamp outside, rim D known:    0.502 +- 0.015, 0.707 +- 0.022, 0.906 +- 0.027
Points are chosen by the model (lit, clean windows), never by their measured amplitude,
and the profile shift is shared by a block: a faint order (r = 0.5 at low exposure, a
point's z ~1-4) was otherwise kept only where noise pushed it up (roundtrip/interior-07:
0.555 before, 0.478 after).
The outside lamp with a free H is the weak case: H comes out ~180 mm for 160 (the path
lengths are close to H, where w depends on H most, and the factor's ~3% trends along
bounce 1 pull it), r 0.03-0.05 low at 1.5-2 sigma. Knowing the rim height (or H) fixes it.
"""

import math

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from caustic_fit.optics import caustic as model
from caustic_fit.optics.numerics import safe_normalize
from caustic_fit.persistent import persistent
from caustic_fit.photo.ridges import caustic_profile

_CHUNK = model.CHUNK  # the model runs a batch of at most this many rays unsharded
LIT_MARGIN = 1.0  # the lit range's margin, in units of the window's reach mu
SYSTEMATIC = 0.03  # relative accuracy of the bounce ratio of the amplitude factor (renders)
PEAK = 1.0211303194942047  # max_t of the integral of x^-1/2 phi(t - x) over x > 0
_BOUNCE_AXIS = ("points", "dpoints", "directions", "ddirections", "hits", "chord", "lam",
                "drawn")


# ---------------------------------------------------------------------------------------
# Model side: the caustic, its theta-derivatives, the focusing factor
# ---------------------------------------------------------------------------------------


@persistent
def _jets(wall, source, theta1, bounces):
    """The caustic and its theta1-derivatives (forward mode) for one chunk of rays."""

    def f(t):
        c = model.caustics(wall, source, t, bounces)
        return c.points, c.directions, c.hits[0]

    (C, r, X1), (dC, dr, dX1) = jax.jvp(f, (theta1,), (jnp.ones_like(theta1),))
    c = model.caustics(wall, source, theta1, bounces)
    d, _ = safe_normalize(source.incident(X1), -jnp.stack([jnp.cos(theta1), jnp.sin(theta1)], -1))
    # the incoming 2D line backwards from the first hit: where it crossed the footprint
    _, _, back = wall.exit_hit(X1, -d)
    return dict(points=C, dpoints=dC, directions=r, ddirections=dr, hits=c.hits, chord=c.chord,
                lam=c.lam, drawn=c.drawn, lit=c.lit, x1=X1, dx1=dX1, incident=d, back=back)


def geometry(wall, source, bounces, samples=2048):
    """The model's caustics with their theta-derivatives on ``theta_grid(samples)``.

    Returns (theta (M,), dict of numpy arrays: bounce-first (N, M, ...) for points,
    dpoints, directions, ddirections, hits, chord, lam, drawn; (M, ...) for lit, x1, dx1,
    incident, back).
    """
    theta = model.theta_grid(samples)
    parts = []
    for i in range(0, samples, _CHUNK):  # fixed chunk shape: one compilation
        t = theta[i:i + _CHUNK]
        n = len(t)
        t = np.concatenate([t, np.full(_CHUNK - n, t[-1])])
        out = _jets(wall, source, jnp.asarray(t), bounces)
        parts.append({k: np.take(np.asarray(v), np.arange(n), axis=int(k in _BOUNCE_AXIS))
                      for k, v in out.items()})
    g = {k: np.concatenate([p[k] for p in parts], axis=int(k in _BOUNCE_AXIS)) for k in parts[0]}
    return theta, g


@eqx.filter_jit
def _wall_facts(wall, source, wall_theta):
    """The mean radius, whether the (finite) source lies inside the wall, and the wall's
    points at ``wall_theta``, in one compiled call: op by op, each array operation is a
    compile (or a cache lookup) of its own in a new process (half a second in all)."""
    R = wall.mean_radius()
    inside = wall.signed_distance(source.position) >= -1e-9 * R
    return R, inside, wall.point(wall_theta)


def focusing(g, source, wall, inside):
    """The 2D part of the fold amplitude and the path lengths, per bounce and ray.

    Returns dict of numpy arrays: ``f2d`` (N, M) sqrt(2) |dphi/dtheta| / sqrt(|beta'| |s'|)
    (|dphi/dtheta| the perpendicular offset per theta for the sun); ``ell`` (N, M) the
    horizontal path length from the lamp (from the entry crossing for the sun) to the
    caustic point; ``ell1`` (M,) that to the first hit; ``ell_in`` (M,) from a lamp to
    where its ray crosses the footprint inwards (0 inside, the entry for the sun);
    ``lit_normal`` (N, M, 2) the unit normal toward the lit side (mm frame); ``rho``
    (N, M) the caustic's radius of curvature (mm). ``inside``: whether the lamp lies
    inside the wall.
    """
    dC, r, dr = g["dpoints"], g["directions"], g["ddirections"]
    beta1 = r[..., 0] * dr[..., 1] - r[..., 1] * dr[..., 0]  # d(ray angle)/d theta1
    s1 = np.sum(dC * r, -1)  # d(arc length)/d theta1, signed
    d, dX1 = g["incident"], g["dx1"]
    across = np.abs(d[:, 0] * dX1[:, 1] - d[:, 1] * dX1[:, 0])
    xyw = np.asarray(source.xyw)
    if xyw[2] == 0:
        ell1, dphi, ell_in = g["back"], across, np.zeros_like(across)
    else:
        S = xyw[:2] / xyw[2]
        ell1 = np.hypot(*(g["x1"] - S).T)
        dphi = across / np.maximum(ell1, 1e-300)
        ell_in = np.zeros_like(ell1) if inside else ell1 - g["back"]
    before = np.concatenate([np.zeros((1,) + ell1.shape), np.cumsum(g["chord"], 0)[:-1]])
    ell = ell1 + before + g["lam"]
    den = np.sqrt(np.abs(beta1 * s1))
    ok = np.isfinite(den) & (den > 0)
    f2d = np.where(ok, math.sqrt(2) * dphi / np.where(ok, den, 1.0), 0.0)
    perp_r = np.stack([-r[..., 1], r[..., 0]], -1)
    # the curvature vector is (beta'/s') perp(r): the lit side is the other one
    lit_normal = -np.sign(beta1 * s1)[..., None] * perp_r
    rho = np.abs(s1) / np.maximum(np.abs(beta1), 1e-300)
    return dict(f2d=f2d, ell=ell, ell1=ell1, ell_in=ell_in, lit_normal=lit_normal, rho=rho,
                s1=s1, beta1=beta1)


def lamp_weight(ell, height):
    """Power per unit horizontal path length and azimuth of an isotropic lamp at ``height``
    (units of its intensity): H l / (H^2 + l^2)^(3/2)."""
    return height * ell / (height * height + ell * ell) ** 1.5


# ---------------------------------------------------------------------------------------
# Image side: the fold amplitude of each caustic point
# ---------------------------------------------------------------------------------------


def _to_pixels(to_image, pts, dirs, scale):
    """Pixels of ``pts`` (..., 2) and the images of unit mm directions ``dirs`` (..., K, 2)."""
    px = np.asarray(to_image(pts), float)
    h = 1e-4 * scale
    out = []
    for k in range(dirs.shape[-2]):
        v = dirs[..., k, :]
        out.append((np.asarray(to_image(pts + h * v), float)
                    - np.asarray(to_image(pts - h * v), float)) / (2 * h))
    return px, out


def _fit_profiles(lum, p, n, sigma, lo, hi, groups=None):
    """Fit B0 + B1 tau + B g((tau - x0) / sigma) along p + tau n, tau in [lo, hi] (px).

    The shift x0 (within +-1.5 px) is chosen on a grid by the least rss; with ``groups``
    (an id per point) it is one shift per group, the least summed rss over its points
    (neighbouring points of one caustic share the model's offset from the photo). A shift
    chosen per point at low SNR lands where the noise adds to the profile and biases B up
    (the largest of ~25 correlated amplitudes); shared by a block of points, the shift's
    choice is dominated by the offset, not by any one point's noise.

    Returns (B, err, x0, peak_value): the amplitude, its formal standard error (from the
    residual, in units that are the same for every point), the shift and the largest
    sample of the profile.
    """
    tau = np.arange(lo, hi + 1e-9, 0.5)
    q = p[:, None, :] + tau[None, :, None] * n[:, None, :]
    prof = np.concatenate([
        cv2.remap(lum, q[i:i + 30000, :, 0].astype(np.float32),
                  q[i:i + 30000, :, 1].astype(np.float32),
                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) for i in range(0, len(p), 30000)]
    ).astype(float) if len(p) else np.zeros((0, tau.size))
    T = tau.size
    shifts = np.linspace(-1.5, 1.5, 25)
    rss_all, B_all, err_all = [], [], []
    for x0 in shifts:
        h = caustic_profile((tau - x0) / sigma)
        X = np.stack([np.ones(T), tau / max(hi, 1.0), h], 1)
        XtX_inv = np.linalg.inv(X.T @ X)
        coef = prof @ (X @ XtX_inv)  # (P, 3)
        rss = np.sum((prof - coef @ X.T) ** 2, 1)
        rss_all.append(rss)
        B_all.append(coef[:, 2])
        err_all.append(np.sqrt(rss / (T - 4) * XtX_inv[2, 2]))
    rss_all, B_all, err_all = (np.stack(v, 1) for v in (rss_all, B_all, err_all))  # (P, S)
    if groups is None or len(p) == 0:
        pick = np.argmin(rss_all, 1) if len(p) else np.zeros(0, int)
    else:
        _, inv = np.unique(groups, return_inverse=True)
        tot = np.zeros((inv.max() + 1, len(shifts)))
        np.add.at(tot, inv, rss_all)
        pick = np.argmin(tot, 1)[inv]
    rows = np.arange(len(p))
    B, err, x0 = B_all[rows, pick], err_all[rows, pick], shifts[pick]
    return B, err, x0, prof.max(axis=1) if len(p) else np.zeros(0)


def _estimate_sigma(lum, p, n, lo_f, hi_f):
    """The PSF width (px) that fits the profiles best, over the given points."""
    grid = np.geomspace(0.5, 4.0, 15)
    total = []
    for s in grid:
        tau = np.arange(lo_f * s, hi_f * s + 1e-9, 0.5)
        q = p[:, None, :] + tau[None, :, None] * n[:, None, :]
        prof = cv2.remap(lum, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).astype(float)
        best = np.full(len(p), np.inf)
        for x0 in np.linspace(-1.5, 1.5, 13):
            X = np.stack([np.ones(tau.size), tau, caustic_profile((tau - x0) / s)], 1)
            coef, *_ = np.linalg.lstsq(X, prof.T, rcond=None)
            r = prof.T - X @ coef
            # residual over the profile's own spread: comparable across window lengths
            var = np.sum(r * r, 0) / np.maximum(np.sum((prof.T - prof.T.mean(0)) ** 2, 0), 1e-30)
            best = np.minimum(best, var)
        total.append(np.median(best))
    k = int(np.argmin(total))
    if 0 < k < len(grid) - 1:  # parabola in log sigma
        a, b, c = total[k - 1], total[k], total[k + 1]
        den = a - 2 * b + c
        step = math.log(grid[1] / grid[0])
        off = 0.5 * (a - c) / den if den > 0 else 0.0
        return float(math.exp(math.log(grid[k]) + np.clip(off, -1, 1) * step))
    return float(grid[k])


def _runs(mask):
    """Start and stop indices of the runs of True in a 1D mask (not periodic)."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


# ---------------------------------------------------------------------------------------
# The fit
# ---------------------------------------------------------------------------------------


def _fit(B, err, k, f, ell, parallel, start=None, height=None):
    """Weighted least squares B = c r^k f w(ell; H); returns (r, H, c, rss)."""
    wgt = 1.0 / np.maximum(err, 1e-30) ** 2

    def model_of(logr, logH):
        m = np.exp(k * logr) * f
        if not parallel:
            m = m * lamp_weight(ell, math.exp(logH))
        return m

    def cost(x):
        m = model_of(x[0], 0.0 if parallel else x[1])
        c = np.sum(wgt * B * m) / max(np.sum(wgt * m * m), 1e-300)
        return float(np.sum(wgt * (B - c * m) ** 2)), c

    scale = float(np.median(ell))
    if height is not None and not parallel:  # a known lamp height: fit r alone
        lh = math.log(height)
        res = minimize(lambda x: cost((x[0], lh))[0], [0.0 if start is None else start[0]],
                       method="Nelder-Mead", options=dict(xatol=1e-6, fatol=1e-12, maxiter=400))
        x = (res.x[0], lh)
        rss, c = cost(x)
        return math.exp(x[0]), height, c, rss, x
    if start is None:
        lr = np.log(np.linspace(0.05, 1.3, 26))
        lh = [0.0] if parallel else np.log(scale * np.geomspace(0.02, 50, 41))
        grid = [(cost((a, b))[0], a, b) for a in lr for b in lh]
        _, a, b = min(grid)
        start = (a, b)
    if parallel:
        res = minimize(lambda x: cost((x[0], 0.0))[0], [start[0]], method="Nelder-Mead",
                       options=dict(xatol=1e-6, fatol=1e-12, maxiter=400))
        x = (res.x[0], 0.0)
    else:
        res = minimize(lambda x: cost(x)[0], list(start), method="Nelder-Mead",
                       options=dict(xatol=1e-6, fatol=1e-12, maxiter=800))
        # keep H within the searched range: outside it, H has no say (it cancels)
        x = (res.x[0], float(np.clip(res.x[1], math.log(scale * 0.01), math.log(scale * 100))))
    rss, c = cost(x)
    return math.exp(x[0]), (None if parallel else math.exp(x[1])), c, rss, x


def _lit_model(F, lit_param, mu, parallel, inside):
    """Whether both branches (l +- mu) of every point are inside the lit range."""
    ell, ell1, ell_in = F["ell"], F["ell1"][None], F["ell_in"][None]
    if parallel:
        t = lit_param
        return (ell - mu >= t) & (ell + mu - ell1 < t)
    q = lit_param  # 1 - D / H
    ok = (ell + mu) * q < ell1
    if not inside:
        ok &= ell_in <= (ell - mu) * q
    return ok


def _lit_edges(g, F, source, lit_param, parallel, inside):
    """Points (mm) of the plane where the lit range of some leg ends: steps in the light.

    Leg 0 runs from the lamp (the entry crossing for the sun) to the first hit, leg j from
    hit j along r_j for the chord L_j; a ray of that leg lands at path length l where the
    lit range says, so each end of the range draws an edge curve on the floor.
    """
    ell1, ell_in, lit = F["ell1"], F["ell_in"], g["lit"]
    d = g["incident"]
    if parallel:
        t = lit_param
        ends = [np.full_like(ell1, t), t + ell1]
        start0 = g["x1"] - ell1[:, None] * d
    else:
        q = lit_param
        ends = [] if q <= 0 else [ell1 / q] + ([] if inside else [ell_in / q])
        xyw = np.asarray(source.xyw)
        start0 = np.broadcast_to(xyw[:2] / xyw[2], g["x1"].shape)
    legs = [(start0, d, np.zeros_like(ell1), ell1, ell_in)]
    before = ell1.copy()
    for j in range(g["hits"].shape[0]):
        legs.append((g["hits"][j], g["directions"][j], before.copy(), g["chord"][j], None))
        before = before + g["chord"][j]
    curves = []
    for start, u, l0, length, floor_from in legs:
        for e in ends:
            a = e - l0
            ok = lit & np.isfinite(a) & (a >= 0) & (a <= length)
            if floor_from is not None:
                ok &= e >= floor_from
            curves.append((start + np.where(ok, a, 0.0)[:, None] * u, ok))
    return curves


def _densify(curves, to_image, step=1.0, jump=30.0):
    """Pixel points along the given (points (M, 2), ok (M,)) curves, at most ``step`` apart
    (consecutive samples further than ``jump`` px apart are not joined)."""
    out = []
    for pts, ok in curves:
        if not ok.any():
            continue
        px = np.asarray(to_image(pts), float)
        out.append(px[ok])
        both = ok[1:] & ok[:-1]
        a, b = px[:-1][both], px[1:][both]
        dist = np.hypot(*(b - a).T)
        sel = (dist > step) & (dist < jump) & np.isfinite(dist)
        for p0, p1, n in zip(a[sel], b[sel], np.ceil(dist[sel] / step).astype(int)):
            f = np.linspace(0, 1, n + 1)[1:-1, None]
            out.append(p0 + f * (p1 - p0))
    return np.concatenate(out) if out else np.zeros((0, 2))


def estimate_reflectivity(lum, to_image, wall, source, bounces, *, psf_sigma_px=None,
                          wall_band_px=None, height=None, wall_height=None, samples=2048,
                          min_points=20,
                          block_px=40.0, details=False):
    """Estimate the wall's reflectivity from the brightness of the bounce orders.

    Arguments:
        lum: (H, W) float32 linear luminance.
        to_image: maps (..., 2) cavity-frame points (mm) to (..., 2) pixels.
        wall, source: the fitted model (``caustic_fit.cavity``, ``caustic_fit.source``).
        bounces: the number of bounce orders in the model.
        psf_sigma_px: the PSF width in px (None: fitted to the caustic profiles).
        wall_band_px: the band along the wall left out, px (None: 3% of the outline's minor
            semi-axis, at least 5 px, as ``ridges.wall_band_px``).
        height: the lamp's height above the caustic plane, mm, if known (None: fitted with
            r; ignored for the sun).
        wall_height: the rim's height above the caustic plane, mm, if known: where the lit
            range shows q = 1 - D / H (a lamp above the rim), H = D / (1 - q) is used.
        samples: first-hit angles of the model's caustics.
        min_points: points a bounce order must keep to count as visible.
        block_px: jackknife block length along the caustic, px.
        details: add the per-point measurements under "points" (for tests, plots).

    Returns:
        dict with ``value`` (r, or None), ``sigma`` (or None), ``bounces_used`` (list of
        bounce orders, 1-based), ``reason`` (None, or why there is no value), and
        ``height`` (the fitted lamp height, mm, None for the sun or when not measured),
        ``psf_sigma_px`` (the width used), ``points_used`` (per bounce used). Never NaN.
    """
    out = dict(value=None, sigma=None, bounces_used=[], reason=None, height=None,
               psf_sigma_px=None, points_used=[])
    lum = np.ascontiguousarray(np.asarray(lum, np.float32))
    if lum.ndim != 2 or lum.size == 0 or not np.all(np.isfinite(lum)):
        out["reason"] = "the luminance image must be a finite 2D array"
        return out
    if not isinstance(bounces, int) or bounces < 1:
        out["reason"] = f"bounces must be an integer >= 1, got {bounces!r}"
        return out
    if bounces < 2:
        out["reason"] = "only one bounce order is visible (the model has one bounce)"
        return out
    Hh, Ww = lum.shape
    wt = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    R, inside, wall_points = _wall_facts(wall, source, jnp.asarray(wt))
    R = float(R)
    parallel = bool(np.asarray(source.xyw)[2] == 0)
    inside = parallel or bool(inside)

    theta, g = geometry(wall, source, bounces, samples)
    F = focusing(g, source, wall, inside)
    N, M = g["drawn"].shape
    pts, r_dir, nl = g["points"], g["directions"], F["lit_normal"]
    px, (Jr, Jn) = _to_pixels(to_image, pts, np.stack([r_dir, nl], -2), R)
    tlen = np.hypot(*np.moveaxis(Jr, -1, 0))
    npx = np.stack([-Jr[..., 1], Jr[..., 0]], -1) / np.maximum(tlen, 1e-300)[..., None]
    npx *= np.where(np.sum(npx * Jn, -1) < 0, -1.0, 1.0)[..., None]
    s_n = np.abs(np.sum(npx * Jn, -1))  # px per mm across the caustic
    rho_px = F["rho"] * s_n

    # wall outline in pixels, the band left out
    wall_px = np.asarray(to_image(np.asarray(wall_points)), float)
    (_, _), (ea, eb), _ = cv2.fitEllipse(wall_px.astype(np.float32))
    band = max(5.0, 0.03 * min(ea, eb) / 2) if wall_band_px is None else float(wall_band_px)
    contour = wall_px.astype(np.float32).reshape(-1, 1, 2)

    finite = (np.isfinite(px).all(-1) & np.isfinite(F["f2d"]) & (F["f2d"] > 0)
              & np.isfinite(s_n) & (s_n > 0) & np.isfinite(F["ell"]))
    drawn = g["drawn"] & finite
    # arc length along each bounce's caustic in px (restarting at every undrawn gap)
    seg = np.hypot(*np.moveaxis(np.diff(px, axis=1), -1, 0))
    arc = np.concatenate([np.zeros((N, 1)), np.cumsum(np.where(np.isfinite(seg), seg, 0), 1)], 1)
    run_id = np.zeros((N, M), int)
    cusp_dist = np.full((N, M), np.inf)
    for k in range(N):
        for j, (a, b) in enumerate(_runs(drawn[k])):
            run_id[k, a:b] = j + 1
            # cusps: where the caustic's arc length turns back (s' changes sign); the ends
            # of a drawn run count too (a cusp, the wall, or where the model stops drawing)
            sgn = np.sign(F["s1"][k, a:b])
            ends = np.flatnonzero(sgn[1:] != sgn[:-1])
            marks = np.concatenate([arc[k, a + ends], arc[k, a + ends + 1],
                                    [arc[k, a], arc[k, b - 1]]])
            cusp_dist[k, a:b] = np.min(np.abs(arc[k, a:b, None] - marks[None, :]), axis=1)

    # the PSF width
    sig0 = 1.5 if psf_sigma_px is None else float(psf_sigma_px)
    lo_f, hi_f = -3.0, 6.0

    def candidates(sig):
        lo, hi = lo_f * sig - 1.5, hi_f * sig + 1.5
        margin = max(abs(lo), hi) + 2
        # the fold's 1/sqrt form: the window well inside the caustic's curvature, and the
        # window's reach along the caustic (mu) well away from a cusp
        mu_px = np.sqrt(2 * rho_px * 2 * sig)  # where the rays at the peak (d ~ 2 sigma) touch
        ok = drawn & (rho_px >= 3 * hi) & (cusp_dist >= np.maximum(2 * hi, mu_px))
        ok &= (px[..., 0] > margin) & (px[..., 0] < Ww - 1 - margin)
        ok &= (px[..., 1] > margin) & (px[..., 1] < Hh - 1 - margin)
        idx = np.argwhere(ok)
        if len(idx):
            dist = np.array([cv2.pointPolygonTest(contour, (float(u), float(v)), True)
                             for u, v in px[idx[:, 0], idx[:, 1]]])
            idx = idx[dist > band + max(abs(lo), hi)]
        return idx, lo, hi

    idx, lo, hi = candidates(sig0)
    if psf_sigma_px is None and len(idx):
        pick = idx[np.linspace(0, len(idx) - 1, min(len(idx), 400)).astype(int)]
        sig = _estimate_sigma(lum, px[pick[:, 0], pick[:, 1]], npx[pick[:, 0], pick[:, 1]],
                              lo_f, hi_f)
        idx, lo, hi = candidates(sig)
    else:
        sig = sig0
    out["psf_sigma_px"] = round(sig, 4)
    if len(idx) == 0:
        out["reason"] = "no caustic point of the model lies in the image away from the wall"
        return out
    kk, jj = idx[:, 0], idx[:, 1]
    bounce_all = np.repeat(np.arange(N)[:, None], M, 1)
    dense_px, dense_b, dense_run, dense_arc = (px[drawn], bounce_all[drawn], run_id[drawn],
                                               arc[drawn])
    # other caustics near the window: query the drawn caustic points, the point's own
    # curve excepted
    tree = cKDTree(dense_px)
    steps = np.arange(lo, hi + 1e-9, 1.0)
    P = px[kk, jj][:, None, :] + steps[None, :, None] * npx[kk, jj][:, None, :]
    near = tree.query_ball_point(P.reshape(-1, 2), 2 * sig + 2.0 + _max_gap(px, drawn))
    clean = np.ones(len(kk), bool)
    span = 3 * (hi - lo)
    for i in range(len(kk)):
        hits = set()
        for h in near[i * len(steps):(i + 1) * len(steps)]:
            hits.update(h)
        if hits:
            h = np.fromiter(hits, int)
            own = (dense_b[h] == kk[i]) & (dense_run[h] == run_id[kk[i], jj[i]]) \
                & (np.abs(dense_arc[h] - arc[kk[i], jj[i]]) <= span)
            clean[i] = bool(own.all())
    kk, jj = kk[clean], jj[clean]
    clean_rows = (np.flatnonzero(clean)[:, None] * len(steps) + np.arange(len(steps))).ravel()
    if len(kk) == 0:
        out["reason"] = "every caustic point of the model is crowded by another caustic"
        return out

    # blocks along the caustics: the jackknife's unit, and one profile shift per block
    a = arc[kk, jj]
    block = kk * 100000 + run_id[kk, jj] * 1000 + np.floor(a / block_px).astype(int)
    B, err, x0, top = _fit_profiles(lum, px[kk, jj], npx[kk, jj], sig, lo, hi, groups=block)
    # clipped pixels (saturation) bias the amplitude low
    vmax = float(lum.max())
    clipped = np.mean(lum >= 0.999 * vmax) > 1e-4
    ok = np.isfinite(B) & np.isfinite(err) & (err > 0)
    if clipped:
        ok &= top < 0.98 * vmax
    amp = np.where(ok, B / np.sqrt(s_n[kk, jj]), 0.0)
    aerr = np.where(ok, err / np.sqrt(s_n[kk, jj]), np.inf)
    f = F["f2d"][kk, jj]
    ell = F["ell"][kk, jj]
    z = np.where(ok, B / np.maximum(err, 1e-300), 0.0)
    info = dict(bounce=kk + 1, theta=theta[jj], px=px[kk, jj], amp=amp, err=aerr, f=f, ell=ell,
                x0=x0, z=z)
    if details:
        out["points"] = info

    # bright points, and the lit range that matches them best. For a faint order (a
    # point's own z ~1-3) significance is judged per block: the block's weighted mean amplitude
    # over its error, the error widened for the points' shared pixels (about one
    # independent profile per 2 sigma of caustic).
    zb = np.zeros(len(kk))
    for b in np.unique(block):
        m = (block == b) & ok
        if m.sum() == 0:
            continue
        wgt = 1.0 / err[m] ** 2
        n_ind = max(1.0, (a[m].max() - a[m].min()) / (2 * sig))
        zb[block == b] = (np.sum(wgt * B[m]) / np.sum(wgt)) * np.sqrt(np.sum(wgt)) \
            / math.sqrt(m.sum() / min(n_ind, m.sum()))
    info["z_block"] = zb
    bright = np.zeros(len(kk), bool)
    usable = np.zeros(N, bool)
    for k in range(N):
        sel = kk == k
        if sel.sum() < min_points:
            continue
        # the lit edges are located as finely as the data allow: per point where the
        # points typically stand out of the noise one by one, else per block
        # (per block: significant at 3 sigma; a faint order's brightness varies along it
        # by more than the per-point rule's 4:1)
        per_point = np.median(z[sel]) >= 5
        zk = z[sel] if per_point else zb[sel]
        z90 = np.percentile(zk, 90)
        if z90 < 5:
            continue  # nothing of this order stands out of the noise
        usable[k] = True
        bright[sel] = zk > (max(3.0, 0.25 * z90) if per_point else 3.0)
    if usable.sum() < 2:
        out["bounces_used"] = [int(k) + 1 for k in np.flatnonzero(usable)]
        out["reason"] = ("only one bounce order is visible" if usable.sum() == 1
                         else "no bounce order is visible")
        return out
    mu = LIT_MARGIN * np.sqrt(2 * F["rho"][kk, jj] * (hi / s_n[kk, jj]))  # mm: the window's reach
    use = usable[kk]
    if parallel:
        cands = np.linspace(0, float(np.max(F["ell"][drawn])), 801)
    else:
        cands = np.concatenate([[-1.0], np.linspace(0, 0.999, 400)])
    sub = {"ell": ell[None], "ell1": F["ell1"][jj], "ell_in": F["ell_in"][jj]}
    scores = [np.sum((_lit_model(sub, c, 0.0, parallel, inside)[0] == bright)[use]) for c in cands]
    best = int(np.argmax(scores))
    # the middle of the best plateau
    top_ = np.flatnonzero(np.asarray(scores) == scores[best])
    lit_param = float(cands[top_[len(top_) // 2]])
    lit = _lit_model(sub, lit_param, mu[None], parallel, inside)[0]
    # steps in the light (where some leg's lit range ends, the rim's shadow among them)
    # inside a profile window spoil its amplitude
    edges = _densify(_lit_edges(g, F, source, lit_param, parallel, inside), to_image)
    if len(edges):
        near_edge = cKDTree(edges).query_ball_point(P.reshape(-1, 2)[clean_rows], 2 * sig + 2.0)
        T = len(steps)
        lit &= np.array([not any(near_edge[i * T:(i + 1) * T]) for i in range(len(kk))])
    # The points used are chosen by the model (lit, clean windows), never by their measured
    # amplitude: keeping only the points that stand out of the noise keeps the ones the
    # noise pushed up, and biases a faint order high (at r = 0.5 the second order's median
    # z was 3.5: keeping z > 3 raised its mean amplitude by 10%). Dark lit points (crowded
    # by something unmodelled) are left to the outlier rejection below.
    good = ok & use & lit
    info.update(bright=bright, lit=lit, good=good)

    H_fixed = height
    if H_fixed is None and wall_height is not None and not parallel and 0.02 < lit_param < 0.98:
        H_fixed = float(wall_height) / (1 - lit_param)

    def solve(mask, start=None):
        return _fit(amp[mask], aerr[mask], kk[mask] + 1, f[mask], ell[mask], parallel, start,
                    H_fixed)

    def visible(mask):
        vis = []
        for k in range(N):
            m = mask & (kk == k)
            if m.sum() >= min_points and len(np.unique(block[m])) >= 2:
                vis.append(k)
        return vis

    vis = visible(good)
    if len(vis) < 2:
        out["bounces_used"] = [k + 1 for k in vis]
        out["reason"] = ("only one bounce order is visible" if len(vis) == 1
                         else "no bounce order is visible")
        return out
    good &= np.isin(kk, vis)
    for _ in range(4):  # outliers: crossings of shadow edges, orders the model lacks
        r_est, H_est, c, rss, x = solve(good)
        m = c * r_est ** (kk + 1) * f * (1.0 if parallel else lamp_weight(ell, H_est))
        res = (amp - m) / aerr
        scale = 1.4826 * np.median(np.abs(res[good]))
        new = good & (np.abs(res) <= 4 * max(scale, 1e-300))
        if new.sum() == good.sum():
            break
        good = new
        info["good"] = good
        vis = visible(good)
        if len(vis) < 2:
            out["bounces_used"] = [k + 1 for k in vis]
            out["reason"] = "only one bounce order is left after outlier rejection"
            return out
        good &= np.isin(kk, vis)
    r_est, H_est, c, rss, x = solve(good)

    blocks = np.unique(block[good])
    jack = []
    for b in blocks:
        m = good & (block != b)
        if len(visible(m)) < 2:
            continue
        jack.append(solve(m, start=x)[0])
    jack = np.asarray(jack)
    nb = len(jack)
    sigma = sigma_h = None
    if nb >= 3:
        sigma = float(np.sqrt((nb - 1) / nb * np.sum((jack - jack.mean()) ** 2)))
        # the lamp height: the points of a block are correlated and the factor's small
        # trends along a caustic are coherent over blocks, which the jackknife misses, so
        # H is also profiled: the range of r over the heights whose rss stays within
        # one "block chi^2" of the best (rss scaled to nb - 3 degrees of freedom)
        if H_fixed is None and not parallel:
            rs = []
            limit = rss * (1 + 1 / max(nb - 3, 1))
            for lh in x[1] + np.linspace(-2.5, 2.5, 41):
                r_h, _, _, rss_h, _ = _fit(amp[good], aerr[good], kk[good] + 1, f[good],
                                           ell[good], parallel, (x[0], lh), math.exp(lh))
                if rss_h <= limit:
                    rs.append(r_h)
            if rs:
                sigma_h = 0.5 * (max(rs) - min(rs))
                sigma = math.hypot(sigma, sigma_h)
        sigma = math.hypot(sigma, SYSTEMATIC * r_est)
    if not (np.isfinite(r_est) and r_est > 0):
        out["reason"] = "the fit did not give a finite reflectivity"
        return out
    sigma = sigma if sigma is not None and np.isfinite(sigma) else None
    out.update(value=float(r_est), sigma=sigma,
               bounces_used=[k + 1 for k in vis], height=None if H_est is None else float(H_est),
               points_used=[int(np.sum(good & (kk == k))) for k in vis], lit_param=lit_param,
               sigma_height=sigma_h)
    if out["sigma"] is None:
        out["reason"] = "too few blocks of caustic for a jackknife sigma"
    return out


def _max_gap(px, drawn):
    """Half the typical spacing of consecutive drawn caustic points, px (the tree's slack)."""
    d = np.hypot(*np.moveaxis(np.diff(px, axis=1), -1, 0))
    both = drawn[:, 1:] & drawn[:, :-1] & np.isfinite(d)
    return float(min(0.5 * np.median(d[both]), 3.0)) if both.any() else 1.0
