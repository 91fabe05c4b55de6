"""The wall's reflectivity r from the brightness of the bounce orders along fitted caustics.

Given the fitted 2D geometry (wall, source), the brightness of the caustic of bounce k
is r^k times a factor the model computes. This module measures the caustics' amplitudes
in the photo's linear luminance, divides out that factor and fits r, with a sigma from a
jackknife over blocks of caustic. ``estimate_reflectivity`` is the entry point; its
settings are a ``ReflectivityOptions`` and its result a ``ReflectivityEstimate``. The
estimator's accuracy on renders of known r is in docs/benchmarks.md (printed by
benchmarks/bench_reflectivity.py).

Physics (the derivation; the factors are checked against renders)
------------------------------------------------------------------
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
sigma), g = ``caustic_profile`` (the blurred fold profile, peak 1) and P = ``PEAK`` (the
peak of 1/sqrt(x) blurred by a unit Gaussian). Each caustic point's luminance profile
along its pixel normal is fitted by B0 + B1 tau + B g((tau - x0) / sigma) (x0 free within
+-1.5 px, a single sigma for the image), and B / (sqrt(s_n) f) is r^k times a constant,
f being the model's factor for that point. What r depends on is the ratio of that factor
between the bounce orders; ``SYSTEMATIC`` is the relative accuracy assumed for it.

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
- Points are also left out when a step of the light field crosses their window: the ends
  of each leg's lit range (leg 0 from the lamp to the first hit, leg j along r_j) land on
  the floor along curves (the rim's shadow, the edges of each order's lit region),
  computed from the model with the matched lit parameter.

The fit. For the kept points, B_i = c r^k_i m_i(H) by weighted least squares (weights the
profile fits' formal errors; c profiled out, r and H by a grid then Nelder-Mead), with
outliers (crossings of unmodelled edges, higher orders the model has not got) rejected at
4 robust sigmas. sigma of r is the quadrature sum of (a) the delete-one-block jackknife
over blocks of ``block_px`` of caustic (neighbouring points share pixels, so points are
not independent), (b) for a lamp of unknown height, half the range of r over the heights
whose rss stays within one block-chi^2 of the best, and (c) the systematic floor
``SYSTEMATIC`` times r. A bounce order counts as visible when it keeps at least
``min_points`` points in at least two blocks; with fewer than two visible orders r is not
measurable: value None, with the reason.

The points used are chosen by the model (lit, clean windows), never by their measured
amplitude, and the profile shift is shared by a block: for a faint order (a point's z of
a few), keeping the points that stand out of the noise, or choosing the shift per point,
keeps the ones the noise pushed up and biases r high.

The weak case is a lamp outside the cup with a free H: the path lengths are close to H,
where w depends on H most, and the factor's small trends along bounce 1 pull H, so r
comes out low; knowing the rim height (``wall_height``) or H fixes it.
"""

import dataclasses
import functools
import math

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares, minimize_scalar
from scipy.spatial import cKDTree

from caustic_fit.optics import caustic as model
from caustic_fit.optics.numerics import safe_normalize
from caustic_fit.persistent import persistent
from caustic_fit.photo.profile import caustic_profile

__all__ = ["LIT_MARGIN", "PEAK", "SYSTEMATIC", "ReflectivityEstimate", "ReflectivityOptions",
           "estimate_reflectivity", "focusing", "geometry", "lamp_weight"]

_CHUNK = model.CHUNK  # the model runs a batch of at most this many rays unsharded
LIT_MARGIN = 1.0  # the lit range's margin, in units of the window's reach mu
SYSTEMATIC = 0.03  # relative accuracy of the bounce ratio of the amplitude factor (renders)
PEAK = 1.0211303194942047  # max_t of the integral of x^-1/2 phi(t - x) over x > 0
_BOUNCE_AXIS = ("points", "dpoints", "directions", "ddirections", "hits", "chord", "lam",
                "drawn")
_WINDOW = (-3.0, 6.0)  # the profile window across the caustic, PSF sigmas (+ 1.5 px each end)


@dataclasses.dataclass(frozen=True)
class ReflectivityOptions:
    """How ``estimate_reflectivity`` measures.

    Attributes:
        psf_sigma_px: the PSF width in px (None: fitted to the caustic profiles).
        wall_band_px: the band along the wall left out, px (None: 3% of the outline's minor
            semi-axis, at least 5 px, as ``ridges.wall_band_px``).
        height: the lamp's height above the caustic plane, mm, if known (None: fitted with
            r; ignored for the sun).
        wall_height: the rim's height above the caustic plane, mm, if known: where the lit
            range shows q = 1 - D / H (a lamp above the rim), H = D / (1 - q) is used.
        samples: first-hit angles of the model's caustics.
        min_points: points a bounce order must keep to count as visible.
        block_px: jackknife block length along the caustic, px (the points of a block also
            share one profile shift).
        details: add the per-point measurements (``ReflectivityEstimate.points``).
    """

    psf_sigma_px: float | None = None
    wall_band_px: float | None = None
    height: float | None = None
    wall_height: float | None = None
    samples: int = 2048
    min_points: int = 20
    block_px: float = 40.0
    details: bool = False


@dataclasses.dataclass(frozen=True)
class ReflectivityEstimate:
    """The result of ``estimate_reflectivity``: a value with its sigma, or the reason there
    is none. No field is NaN.

    Attributes:
        value: r, or None (then ``reason`` says why).
        sigma: r's standard deviation, or None (with a value: too few blocks of caustic for
            the jackknife, and ``reason`` says so).
        bounces_used: the bounce orders used (1-based); without a value, the orders still
            visible where fewer than two were (else empty).
        reason: None, or why there is no value (or no sigma).
        height: the fitted (or given) lamp height, mm; None for the sun or when not
            measured.
        psf_sigma_px: the PSF width used, px, to 4 decimals (None when the input was
            rejected).
        points_used: the points kept, per bounce order used.
        lit_param: the matched lit parameter (the sun: t = D / tan(elevation), mm; a lamp:
            q = 1 - D / H, -1 standing for a lamp below the rim, no lit limit); None
            without a value.
        sigma_height: the lamp height's share of sigma (None where H was not profiled).
        points: with ``ReflectivityOptions.details``, the per-point measurements as far
            as the estimate got (numpy arrays over the candidate points: ``bounce``,
            ``theta``, ``px``, ``amp``, ``err``, ``f``, ``ell``, ``x0``, ``z``,
            ``z_block``, ``bright``, ``lit``, ``good``); else None.
    """

    value: float | None = None
    sigma: float | None = None
    bounces_used: list[int] = dataclasses.field(default_factory=list)
    reason: str | None = None
    height: float | None = None
    psf_sigma_px: float | None = None
    points_used: list[int] = dataclasses.field(default_factory=list)
    lit_param: float | None = None
    sigma_height: float | None = None
    points: dict | None = None


# ---------------------------------------------------------------------------------------
# Model side: the caustic, its theta-derivatives, the focusing factor
# ---------------------------------------------------------------------------------------


def _rays_of(wall, source, bounces, theta1):
    """The caustic points, ray directions and first hits at ``theta1`` (for the jvp)."""
    c = model.caustics(wall, source, theta1, bounces)
    return c.points, c.directions, c.hits[0]


@persistent
def _jets(wall, source, theta1, bounces):
    """The caustic and its theta1-derivatives (forward mode) for one chunk of rays."""
    f = functools.partial(_rays_of, wall, source, bounces)
    (C, r, X1), (dC, dr, dX1) = jax.jvp(f, (theta1,), (jnp.ones_like(theta1),))
    c = model.caustics(wall, source, theta1, bounces)
    d, _ = safe_normalize(source.incident(X1), -jnp.stack([jnp.cos(theta1), jnp.sin(theta1)], -1))
    # the incoming 2D line backwards from the first hit: where it crossed the footprint
    _, _, back = wall.exit_hit(X1, -d)
    return dict(points=C, dpoints=dC, directions=r, ddirections=dr, hits=c.hits, chord=c.chord,
                lam=c.lam, drawn=c.drawn, lit=c.lit, x1=X1, dx1=dX1, incident=d, back=back)


def geometry(wall, source, bounces, samples=2048):
    """The model's caustics with their theta-derivatives on ``theta_grid(samples)``.

    Arguments:
        wall, source: the model (``caustic_fit.optics.wall``, ``caustic_fit.optics.source``).
        bounces: the number of bounce orders N.
        samples: the number of first-hit angles M.

    Returns:
        (theta (M,) rad, dict of numpy arrays): bounce-first (N, M, ...) for ``points``,
        ``dpoints``, ``directions``, ``ddirections``, ``hits``, ``chord``, ``lam`` (mm or
        mm per rad), ``drawn`` (bool); (M, ...) for ``lit``, ``x1``, ``dx1``, ``incident``,
        ``back``. Rays the model does not draw are flagged in ``drawn``, not removed.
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
    points at ``wall_theta``, in one compiled call: op by op, each array operation would be
    a compile (or a cache lookup) of its own in a new process."""
    R = wall.mean_radius()
    inside = wall.signed_distance(source.position) >= -1e-9 * R
    return R, inside, wall.point(wall_theta)


def focusing(g, source, wall, inside):
    """The 2D part of the fold amplitude and the path lengths, per bounce and ray.

    Arguments:
        g: the dict of ``geometry`` (N bounces, M rays).
        source, wall: the model.
        inside: whether the lamp lies inside the wall (True for the sun).

    Returns:
        dict of numpy arrays: ``f2d`` (N, M) sqrt(2) |dphi/dtheta| / sqrt(|beta'| |s'|)
        (|dphi/dtheta| the perpendicular offset per theta for the sun; 0 where the caustic
        degenerates); ``ell`` (N, M) the horizontal path length (mm) from the lamp (from
        the entry crossing for the sun) to the caustic point; ``ell1`` (M,) that to the
        first hit; ``ell_in`` (M,) from a lamp to where its ray crosses the footprint
        inwards (0 inside, the entry for the sun); ``lit_normal`` (N, M, 2) the unit normal
        toward the lit side (mm frame); ``rho`` (N, M) the caustic's radius of curvature
        (mm); ``s1``, ``beta1`` (N, M) the signed s' and beta'.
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
    """Power per unit horizontal path length and azimuth of an isotropic lamp.

    Arguments:
        ell: array (any shape), horizontal path length from the lamp's foot, mm.
        height: the lamp's height above the caustic plane, mm.

    Returns:
        H l / (H^2 + l^2)^(3/2), the shape of ``ell``, in units of the lamp's intensity
        per mm.
    """
    return height * ell / (height * height + ell * ell) ** 1.5


# ---------------------------------------------------------------------------------------
# The model's caustics in the image
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Caustics:
    """The model's caustics seen in the image, per bounce and ray (N, M).

    ``g`` and ``F`` are the dicts of ``geometry`` and ``focusing``; ``px`` (N, M, 2) the
    pixels, ``npx`` (N, M, 2) the unit pixel normal toward the lit side, ``s_n`` the
    stretch across the caustic (px per mm), ``rho_px`` its radius of curvature in px;
    ``drawn`` the points usable at all, ``arc`` the arc length along each bounce's caustic
    (px), ``run_id`` the drawn run a point belongs to (1-based, 0 undrawn), ``cusp_dist``
    the arc length to the nearest cusp or run end (px).
    """

    theta: np.ndarray
    g: dict
    F: dict
    px: np.ndarray
    npx: np.ndarray
    s_n: np.ndarray
    rho_px: np.ndarray
    drawn: np.ndarray
    arc: np.ndarray
    run_id: np.ndarray
    cusp_dist: np.ndarray
    parallel: bool
    inside: bool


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


def _pixel_normals(to_image, g, F, scale):
    """The caustic points' pixels, their unit pixel normals toward the lit side and the
    stretch s_n across the caustic (px per mm)."""
    pts, r_dir, nl = g["points"], g["directions"], F["lit_normal"]
    px, (Jr, Jn) = _to_pixels(to_image, pts, np.stack([r_dir, nl], -2), scale)
    tlen = np.hypot(*np.moveaxis(Jr, -1, 0))
    npx = np.stack([-Jr[..., 1], Jr[..., 0]], -1) / np.maximum(tlen, 1e-300)[..., None]
    npx *= np.where(np.sum(npx * Jn, -1) < 0, -1.0, 1.0)[..., None]
    s_n = np.abs(np.sum(npx * Jn, -1))  # px per mm across the caustic
    return px, npx, s_n


def _runs(mask):
    """Start and stop indices of the runs of True in a 1D mask (not periodic)."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _drawn_runs(drawn_model, F, px, s_n):
    """The usable points (drawn and finite), the arc length along each bounce's caustic in
    px (restarting at every undrawn gap), the run of each point and its distance to the
    nearest cusp or run end."""
    finite = (np.isfinite(px).all(-1) & np.isfinite(F["f2d"]) & (F["f2d"] > 0)
              & np.isfinite(s_n) & (s_n > 0) & np.isfinite(F["ell"]))
    drawn = drawn_model & finite
    N, M = drawn_model.shape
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
    return drawn, arc, run_id, cusp_dist


def _model_caustics(to_image, wall, source, bounces, samples):
    """The model's caustics, their focusing factor and their pixels (``_Caustics``), and
    the wall's outline in pixels (K, 2)."""
    wt = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    R, inside, wall_points = _wall_facts(wall, source, jnp.asarray(wt))
    R = float(R)
    parallel = bool(np.asarray(source.xyw)[2] == 0)
    inside = parallel or bool(inside)
    theta, g = geometry(wall, source, bounces, samples)
    F = focusing(g, source, wall, inside)
    px, npx, s_n = _pixel_normals(to_image, g, F, R)
    rho_px = F["rho"] * s_n
    wall_px = np.asarray(to_image(np.asarray(wall_points)), float)
    drawn, arc, run_id, cusp_dist = _drawn_runs(g["drawn"], F, px, s_n)
    caustics = _Caustics(theta=theta, g=g, F=F, px=px, npx=npx, s_n=s_n, rho_px=rho_px,
                         drawn=drawn, arc=arc, run_id=run_id, cusp_dist=cusp_dist,
                         parallel=parallel, inside=inside)
    return caustics, wall_px


def _wall_band(wall_px, wall_band_px):
    """The width of the band along the wall left out (px) and the outline as a contour."""
    (_, _), (ea, eb), _ = cv2.fitEllipse(wall_px.astype(np.float32))
    band = max(5.0, 0.03 * min(ea, eb) / 2) if wall_band_px is None else float(wall_band_px)
    contour = wall_px.astype(np.float32).reshape(-1, 1, 2)
    return band, contour


# ---------------------------------------------------------------------------------------
# Image side: the points to measure and the fold amplitude of each
# ---------------------------------------------------------------------------------------


def _candidates(c, shape, band, contour, sig):
    """The caustic points (idx (P, 2) of bounce, ray) whose profile window [lo, hi] (px)
    for the PSF width ``sig`` sees a clean fold: inside the image, away from the wall,
    cusps and strong curvature. Returns (idx, lo, hi)."""
    Hh, Ww = shape
    lo_f, hi_f = _WINDOW
    px = c.px
    lo, hi = lo_f * sig - 1.5, hi_f * sig + 1.5
    margin = max(abs(lo), hi) + 2
    # the fold's 1/sqrt form: the window well inside the caustic's curvature, and the
    # window's reach along the caustic (mu) well away from a cusp
    mu_px = np.sqrt(2 * c.rho_px * 2 * sig)  # where the rays at the peak (d ~ 2 sigma) touch
    ok = c.drawn & (c.rho_px >= 3 * hi) & (c.cusp_dist >= np.maximum(2 * hi, mu_px))
    ok &= (px[..., 0] > margin) & (px[..., 0] < Ww - 1 - margin)
    ok &= (px[..., 1] > margin) & (px[..., 1] < Hh - 1 - margin)
    idx = np.argwhere(ok)
    if len(idx):
        dist = np.array([cv2.pointPolygonTest(contour, (float(u), float(v)), True)
                         for u, v in px[idx[:, 0], idx[:, 1]]])
        idx = idx[dist > band + max(abs(lo), hi)]
    return idx, lo, hi


def _psf_and_candidates(lum, c, band, contour, psf_sigma_px):
    """The PSF width (given, or fitted to the profiles of up to 400 candidate points found
    with a 1.5 px guess) and the candidate points for it. Returns (idx, lo, hi, sigma)."""
    sig0 = 1.5 if psf_sigma_px is None else float(psf_sigma_px)
    idx, lo, hi = _candidates(c, lum.shape, band, contour, sig0)
    if psf_sigma_px is None and len(idx):
        pick = idx[np.linspace(0, len(idx) - 1, min(len(idx), 400)).astype(int)]
        sig = _estimate_sigma(lum, c.px[pick[:, 0], pick[:, 1]], c.npx[pick[:, 0], pick[:, 1]],
                              *_WINDOW)
        idx, lo, hi = _candidates(c, lum.shape, band, contour, sig)
    else:
        sig = sig0
    return idx, lo, hi, sig


def _max_gap(px, drawn):
    """Half the typical spacing of consecutive drawn caustic points, px (the tree's slack)."""
    d = np.hypot(*np.moveaxis(np.diff(px, axis=1), -1, 0))
    both = drawn[:, 1:] & drawn[:, :-1] & np.isfinite(d)
    return float(min(0.5 * np.median(d[both]), 3.0)) if both.any() else 1.0


def _uncrowded(c, kk, jj, lo, hi, sig):
    """Which points' windows no other caustic comes near (the point's own curve within
    3 window lengths excepted). Returns (clean (P,) bool, windows (P, T, 2): the pixels
    sampled along each window, 1 px apart)."""
    N, M = c.drawn.shape
    px, drawn, arc, run_id = c.px, c.drawn, c.arc, c.run_id
    bounce_all = np.repeat(np.arange(N)[:, None], M, 1)
    dense_px, dense_b, dense_run, dense_arc = (px[drawn], bounce_all[drawn], run_id[drawn],
                                               arc[drawn])
    # other caustics near the window: query the drawn caustic points, the point's own
    # curve excepted
    tree = cKDTree(dense_px)
    steps = np.arange(lo, hi + 1e-9, 1.0)
    P = px[kk, jj][:, None, :] + steps[None, :, None] * c.npx[kk, jj][:, None, :]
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
    return clean, P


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


@dataclasses.dataclass(frozen=True)
class _Points:
    """The measured caustic points (P of them).

    ``kk``, ``jj`` the bounce (0-based) and ray; ``a`` the arc length (px); ``block`` the
    block id; ``B``, ``err`` the fitted profile amplitude and its formal error (luminance);
    ``ok`` whether the fit is usable; ``amp``, ``aerr`` B and err over sqrt(s_n); ``f``
    the model's factor; ``ell`` the path length (mm); ``z`` B / err.
    """

    kk: np.ndarray
    jj: np.ndarray
    a: np.ndarray
    block: np.ndarray
    B: np.ndarray
    err: np.ndarray
    ok: np.ndarray
    amp: np.ndarray
    aerr: np.ndarray
    f: np.ndarray
    ell: np.ndarray
    z: np.ndarray


def _measure_points(lum, c, kk, jj, window, block_px):
    """Fit the fold profile of every point (one shift per block of ``block_px``) and
    divide out the stretch. ``window`` is (sigma, lo, hi) in px. Returns (``_Points``,
    the per-point details dict)."""
    sig, lo, hi = window
    a = c.arc[kk, jj]
    block = kk * 100000 + c.run_id[kk, jj] * 1000 + np.floor(a / block_px).astype(int)
    B, err, x0, top = _fit_profiles(lum, c.px[kk, jj], c.npx[kk, jj], sig, lo, hi,
                                    groups=block)
    # clipped pixels (saturation) bias the amplitude low
    vmax = float(lum.max())
    clipped = np.mean(lum >= 0.999 * vmax) > 1e-4
    ok = np.isfinite(B) & np.isfinite(err) & (err > 0)
    if clipped:
        ok &= top < 0.98 * vmax
    amp = np.where(ok, B / np.sqrt(c.s_n[kk, jj]), 0.0)
    aerr = np.where(ok, err / np.sqrt(c.s_n[kk, jj]), np.inf)
    f = c.F["f2d"][kk, jj]
    ell = c.F["ell"][kk, jj]
    z = np.where(ok, B / np.maximum(err, 1e-300), 0.0)
    info = dict(bounce=kk + 1, theta=c.theta[jj], px=c.px[kk, jj], amp=amp, err=aerr, f=f,
                ell=ell, x0=x0, z=z)
    points = _Points(kk=kk, jj=jj, a=a, block=block, B=B, err=err, ok=ok, amp=amp, aerr=aerr,
                     f=f, ell=ell, z=z)
    return points, info


def _block_significance(p, sig):
    """Each point's block's significance: the block's weighted mean amplitude over its
    error, the error widened for the points' shared pixels (about one independent profile
    per 2 sigma of caustic). For a faint order (a point's own z of a few) significance is
    judged per block."""
    zb = np.zeros(len(p.kk))
    for b in np.unique(p.block):
        m = (p.block == b) & p.ok
        if m.sum() == 0:
            continue
        wgt = 1.0 / p.err[m] ** 2
        n_ind = max(1.0, (p.a[m].max() - p.a[m].min()) / (2 * sig))
        zb[p.block == b] = (np.sum(wgt * p.B[m]) / np.sum(wgt)) * np.sqrt(np.sum(wgt)) \
            / math.sqrt(m.sum() / min(n_ind, m.sum()))
    return zb


def _bright_points(p, zb, n_bounces, min_points):
    """The points that stand out of the noise, and the bounce orders with any (usable).

    The lit edges are located as finely as the data allow: per point where the points
    typically stand out of the noise one by one, else per block (significant at 3 sigma;
    a faint order's brightness varies along it by more than the per-point rule's 4:1).
    Returns (bright (P,) bool, usable (N,) bool).
    """
    bright = np.zeros(len(p.kk), bool)
    usable = np.zeros(n_bounces, bool)
    for k in range(n_bounces):
        sel = p.kk == k
        if sel.sum() < min_points:
            continue
        per_point = np.median(p.z[sel]) >= 5
        zk = p.z[sel] if per_point else zb[sel]
        z90 = np.percentile(zk, 90)
        if z90 < 5:
            continue  # nothing of this order stands out of the noise
        usable[k] = True
        bright[sel] = zk > (max(3.0, 0.25 * z90) if per_point else 3.0)
    return bright, usable


# ---------------------------------------------------------------------------------------
# The lit range
# ---------------------------------------------------------------------------------------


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


def _match_lit_range(c, p, bright, use, hi):
    """The lit parameter whose lit mask matches the bright points best, and which points
    are lit.

    The candidates (the sun: t from 0 to the longest path; a lamp: q = -1, no limit, and q
    in [0, 0.999]) are scored by the points of the usable orders (``use``) whose lit
    mask, taken without margin, agrees with ``bright``; the middle of the best plateau is
    taken. A point is lit when both its branches l +- mu (mu the window's reach along the
    caustic, ``LIT_MARGIN`` times sqrt(2 rho_c d_window)) lie inside that lit range.
    Returns (lit_param, lit (P,) bool).
    """
    F, kk, jj = c.F, p.kk, p.jj
    mu = LIT_MARGIN * np.sqrt(2 * F["rho"][kk, jj] * (hi / c.s_n[kk, jj]))  # mm: window's reach
    if c.parallel:
        cands = np.linspace(0, float(np.max(F["ell"][c.drawn])), 801)
    else:
        cands = np.concatenate([[-1.0], np.linspace(0, 0.999, 400)])
    sub = {"ell": p.ell[None], "ell1": F["ell1"][jj], "ell_in": F["ell_in"][jj]}
    scores = [np.sum((_lit_model(sub, q, 0.0, c.parallel, c.inside)[0] == bright)[use])
              for q in cands]
    best = int(np.argmax(scores))
    # the middle of the best plateau
    top = np.flatnonzero(np.asarray(scores) == scores[best])
    lit_param = float(cands[top[len(top) // 2]])
    lit = _lit_model(sub, lit_param, mu[None], c.parallel, c.inside)[0]
    return lit_param, lit


def _clear_of_light_steps(c, source, to_image, lit_param, windows, sig):
    """Which points' windows no step in the light comes near: where some leg's lit range
    ends (the rim's shadow among them) inside a profile window, it spoils the amplitude.
    ``windows`` (P, T, 2) are the pixels sampled along each window. Returns (P,) bool."""
    edges = _densify(_lit_edges(c.g, c.F, source, lit_param, c.parallel, c.inside), to_image)
    clear = np.ones(len(windows), bool)
    if len(edges):
        T = windows.shape[1]
        near_edge = cKDTree(edges).query_ball_point(windows.reshape(-1, 2), 2 * sig + 2.0)
        clear = np.array([not any(near_edge[i * T:(i + 1) * T]) for i in range(len(windows))])
    return clear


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


# ---------------------------------------------------------------------------------------
# The fit
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _FitSetup:
    """What the fits of one estimate share: sunlight or a lamp, the lamp's height if known
    (mm; None: fitted), the model's bounce orders and the points an order must keep."""

    parallel: bool
    height: float | None
    n_bounces: int
    min_points: int


# log r is searched within r 1e-3 to 10: a solver's step may try anything, and exp of it
# must stay finite (an estimate above 1 is refused later, with its reason)
LOG_R_RANGE = (math.log(1e-3), math.log(10.0))


def _profiled_model(logr, logH, B, wgt, k, f, ell, parallel):
    """The amplitudes m = r^k f w(ell; H) (w = 1 for the sun) and the common factor c that
    fits B = c m best in weighted least squares. logr and logH broadcast against each
    other (a grid of them) before the points' axis, which comes last: (m (..., P),
    c (...))."""
    m = np.exp(k * logr) * f
    if not parallel:
        m = m * lamp_weight(ell, np.exp(logH))
    c = np.sum(wgt * B * m, -1) / np.maximum(np.sum(wgt * m * m, -1), 1e-300)
    return m, c


def _profiled_rss(x, B, wgt, k, f, ell, parallel):
    """The weighted rss of B = c r^k f w(ell; H) at x = (log r, log H), c profiled out.
    Returns (rss, c)."""
    m, c = _profiled_model(x[0], 0.0 if parallel else x[1], B, wgt, k, f, ell, parallel)
    return float(np.sum(wgt * (B - c * m) ** 2)), float(c)


def _weighted_residuals(x, cost, log_h_range):
    """The weighted residuals sqrt(wgt) (B - c m) of ``cost`` (a ``_profiled_rss``
    partial) at x = (log r, log H), c profiled out; log H held within ``log_h_range``
    (beyond it H has no say) and log r within ``LOG_R_RANGE``."""
    a = cost.keywords
    m, c = _profiled_model(float(np.clip(x[0], *LOG_R_RANGE)), float(np.clip(x[1], *log_h_range)),
                           **a)
    return np.sqrt(a["wgt"]) * (a["B"] - c * m)


def _grid_start(B, wgt, k, f, ell, parallel, scale):
    """The best (log r, log H) of a grid (r 0.05-1.3; H 0.02-50 times ``scale``, 0 for
    the sun), c profiled out, in one array expression."""
    lr = np.log(np.linspace(0.05, 1.3, 26))
    lh = np.zeros(1) if parallel else np.log(scale * np.geomspace(0.02, 50, 41))
    m, c = _profiled_model(lr[:, None, None], lh[None, :, None], B, wgt, k, f, ell, parallel)
    rss = np.sum(wgt * (B - c[..., None] * m) ** 2, -1)
    i, j = np.unravel_index(np.argmin(rss), rss.shape)
    return float(lr[i]), float(lh[j])


def _rss_of_log_r(log_r, cost, log_h):
    """``cost``'s rss at log r with log H held at ``log_h`` (inf beyond ``LOG_R_RANGE``,
    where exp of it need not stay finite)."""
    if not LOG_R_RANGE[0] - 1 <= log_r <= LOG_R_RANGE[1] + 1:
        return np.inf
    return cost((log_r, log_h))[0]


def _best_log_r(cost, log_h, start):
    """The log r that minimises ``cost`` with log H held at ``log_h``: Brent's method from
    a bracket about ``start`` (a one-dimensional search takes a few tens of evaluations
    where a Nelder-Mead simplex took a few hundred), kept within ``LOG_R_RANGE``."""
    with np.errstate(invalid="ignore"):  # Brent's parabola through the range's inf walls
        res = minimize_scalar(_rss_of_log_r, bracket=(start - 0.05, start + 0.05),
                              args=(cost, log_h), method="brent", options=dict(xtol=1e-8))
    if not (np.isfinite(res.x) and LOG_R_RANGE[0] <= res.x <= LOG_R_RANGE[1]):
        # the bracket ran off (a cost that keeps falling): the bounded search instead
        res = minimize_scalar(_rss_of_log_r, bounds=LOG_R_RANGE, args=(cost, log_h),
                              method="bounded", options=dict(xatol=1e-8))
    return float(res.x)


def _fit(B, err, k, f, ell, parallel, start=None, height=None):
    """Weighted least squares B = c r^k f w(ell; H); returns (r, H, c, rss, x), x being
    (log r, log H) (log H 0 for the sun, H None)."""
    wgt = 1.0 / np.maximum(err, 1e-30) ** 2
    cost = functools.partial(_profiled_rss, B=B, wgt=wgt, k=k, f=f, ell=ell, parallel=parallel)
    scale = float(np.median(ell))
    if height is not None and not parallel:  # a known lamp height: fit r alone
        lh = math.log(height)
        x = (_best_log_r(cost, lh, 0.0 if start is None else start[0]), lh)
        rss, c = cost(x)
        return math.exp(x[0]), height, c, rss, x
    if start is None:
        start = _grid_start(B, wgt, k, f, ell, parallel, scale)
    if parallel:
        x = (_best_log_r(cost, 0.0, start[0]), 0.0)
    else:
        # Levenberg-Marquardt on the weighted residuals, c profiled out (variable
        # projection): a few tens of evaluations where a Nelder-Mead simplex took hundreds
        # H is kept within the searched range: outside it, H has no say (it cancels)
        log_h_range = (math.log(scale * 0.01), math.log(scale * 100))
        res = least_squares(_weighted_residuals, np.asarray(start, float), method="lm",
                            args=(cost, log_h_range), xtol=1e-10, ftol=1e-12)
        x = (float(np.clip(res.x[0], *LOG_R_RANGE)), float(np.clip(res.x[1], *log_h_range)))
    rss, c = cost(x)
    return math.exp(x[0]), (None if parallel else math.exp(x[1])), c, rss, x


def _solve(p, mask, setup, start=None):
    """``_fit`` over the points in ``mask``."""
    return _fit(p.amp[mask], p.aerr[mask], p.kk[mask] + 1, p.f[mask], p.ell[mask],
                setup.parallel, start, setup.height)


def _visible_bounces(mask, p, setup):
    """The bounce orders (0-based) that keep at least ``min_points`` points of ``mask`` in
    at least two blocks."""
    vis = []
    for k in range(setup.n_bounces):
        m = mask & (p.kk == k)
        if m.sum() >= setup.min_points and len(np.unique(p.block[m])) >= 2:
            vis.append(k)
    return vis


def _orders_reason(n_visible):
    """The reason for fewer than two visible bounce orders."""
    return "only one bounce order is visible" if n_visible == 1 else "no bounce order is visible"


def _known_height(options, parallel, lit_param):
    """The lamp's height if known: given, or from the rim's height and the matched lit
    range (q = 1 - D / H, trusted within 0.02 < q < 0.98); None: fitted."""
    height = options.height
    if (height is None and options.wall_height is not None and not parallel
            and 0.02 < lit_param < 0.98):
        height = float(options.wall_height) / (1 - lit_param)
    return height


def _reject_outliers(p, good, info, setup):
    """Drop the points further than 4 robust sigmas from the fit (crossings of shadow
    edges, orders the model lacks), refitting up to four times, and the orders that stop
    being visible. ``good`` is narrowed in place while the visible orders are unchanged
    (``info["good"]`` follows it).

    Returns (good, the visible orders (0-based), None), or with fewer than two visible
    orders (good, those orders, the reason).
    """
    vis = _visible_bounces(good, p, setup)
    if len(vis) < 2:
        return good, vis, _orders_reason(len(vis))
    good &= np.isin(p.kk, vis)
    for _ in range(4):
        r_est, H_est, c, rss, x = _solve(p, good, setup)
        m = c * r_est ** (p.kk + 1) * p.f * (1.0 if setup.parallel else lamp_weight(p.ell, H_est))
        res = (p.amp - m) / p.aerr
        scale = 1.4826 * np.median(np.abs(res[good]))
        new = good & (np.abs(res) <= 4 * max(scale, 1e-300))
        if new.sum() == good.sum():
            break
        good = new
        info["good"] = good
        vis = _visible_bounces(good, p, setup)
        if len(vis) < 2:
            return good, vis, "only one bounce order is left after outlier rejection"
        good &= np.isin(p.kk, vis)
    return good, vis, None


def _jackknife(p, good, x, setup):
    """r with each block of ``good`` left out in turn (where two orders stay visible),
    each fit started at x. Returns (nb,) array."""
    jack = []
    for b in np.unique(p.block[good]):
        m = good & (p.block != b)
        if len(_visible_bounces(m, p, setup)) < 2:
            continue
        jack.append(_solve(p, m, setup, start=x)[0])
    return np.asarray(jack)


def _height_share(p, good, x, rss, nb, parallel):
    """Half the range of r over the lamp heights whose rss stays within one "block chi^2"
    of the best (rss scaled to nb - 3 degrees of freedom), or None if none does.

    The points of a block are correlated and the factor's small trends along a caustic are
    coherent over blocks, which the jackknife misses; so H is also profiled.
    """
    rs = []
    limit = rss * (1 + 1 / max(nb - 3, 1))
    for lh in x[1] + np.linspace(-2.5, 2.5, 41):
        r_h, _, _, rss_h, _ = _fit(p.amp[good], p.aerr[good], p.kk[good] + 1, p.f[good],
                                   p.ell[good], parallel, (x[0], lh), math.exp(lh))
        if rss_h <= limit:
            rs.append(r_h)
    return 0.5 * (max(rs) - min(rs)) if rs else None


def _sigma(p, good, fit, setup):
    """The sigma of r: the block jackknife, the lamp height's share (a lamp of unknown
    height) and the systematic floor, in quadrature. ``fit`` is ``_solve``'s result on
    ``good``. Returns (sigma or None with fewer than 3 jackknife blocks, the height's
    share or None)."""
    r_est, _, _, rss, x = fit
    jack = _jackknife(p, good, x, setup)
    nb = len(jack)
    sigma = sigma_h = None
    if nb >= 3:
        sigma = float(np.sqrt((nb - 1) / nb * np.sum((jack - jack.mean()) ** 2)))
        if setup.height is None and not setup.parallel:
            sigma_h = _height_share(p, good, x, rss, nb, setup.parallel)
            if sigma_h is not None:
                sigma = math.hypot(sigma, sigma_h)
        sigma = math.hypot(sigma, SYSTEMATIC * r_est)
    return sigma, sigma_h


# ---------------------------------------------------------------------------------------
# The estimate
# ---------------------------------------------------------------------------------------


def _input_problem(lum, bounces):
    """Why the luminance image or the bounce count cannot give a value, or None."""
    if lum.ndim != 2 or lum.size == 0 or not np.all(np.isfinite(lum)):
        return "the luminance image must be a finite 2D array"
    if not isinstance(bounces, int) or bounces < 1:
        return f"bounces must be an integer >= 1, got {bounces!r}"
    if bounces < 2:
        return "only one bounce order is visible (the model has one bounce)"
    return None


def estimate_reflectivity(lum, to_image, wall, source, bounces, options=ReflectivityOptions()):
    """Estimate the wall's reflectivity from the brightness of the bounce orders.

    Arguments:
        lum: (H, W) linear luminance (converted to float32).
        to_image: maps (..., 2) cavity-frame points (mm) to (..., 2) pixels.
        wall, source: the fitted model (``caustic_fit.optics.wall``, ``caustic_fit.optics.source``).
        bounces: the number of bounce orders in the model (an int).
        options: ``ReflectivityOptions``.

    Returns:
        ``ReflectivityEstimate``. Failure is reported, never raised: value None (and
        sigma None) with the reason when the input is not a finite 2D image or the model
        has fewer than two orders, when no caustic point can be measured, or when fewer
        than two bounce orders are visible (``bounces_used`` then lists those that are);
        a value with sigma None and the reason when there are too few blocks for the
        jackknife; value None with the reason when the estimate is above 1 (no wall
        reflects more than all the light). Never NaN.
    """
    o = options
    lum = np.ascontiguousarray(np.asarray(lum, np.float32))
    reason = _input_problem(lum, bounces)
    if reason is not None:
        return ReflectivityEstimate(reason=reason)
    c, wall_px = _model_caustics(to_image, wall, source, bounces, o.samples)
    band, contour = _wall_band(wall_px, o.wall_band_px)
    idx, lo, hi, sig = _psf_and_candidates(lum, c, band, contour, o.psf_sigma_px)
    psf = round(sig, 4)
    if len(idx) == 0:
        return ReflectivityEstimate(
            reason="no caustic point of the model lies in the image away from the wall",
            psf_sigma_px=psf)
    kk, jj = idx[:, 0], idx[:, 1]
    clean, windows = _uncrowded(c, kk, jj, lo, hi, sig)
    kk, jj, windows = kk[clean], jj[clean], windows[clean]
    if len(kk) == 0:
        return ReflectivityEstimate(
            reason="every caustic point of the model is crowded by another caustic",
            psf_sigma_px=psf)

    # blocks along the caustics: the jackknife's unit, and one profile shift per block
    p, info = _measure_points(lum, c, kk, jj, (sig, lo, hi), o.block_px)
    details = info if o.details else None  # filled in further as the estimate goes on
    zb = _block_significance(p, sig)
    info["z_block"] = zb
    n_bounces = len(c.drawn)
    bright, usable = _bright_points(p, zb, n_bounces, o.min_points)
    if usable.sum() < 2:
        return ReflectivityEstimate(bounces_used=[int(k) + 1 for k in np.flatnonzero(usable)],
                                    reason=_orders_reason(usable.sum()), psf_sigma_px=psf,
                                    points=details)
    use = usable[kk]
    lit_param, lit = _match_lit_range(c, p, bright, use, hi)
    lit &= _clear_of_light_steps(c, source, to_image, lit_param, windows, sig)
    # The points used are chosen by the model (lit, clean windows), never by their measured
    # amplitude: keeping only the points that stand out of the noise keeps the ones the
    # noise pushed up, and biases a faint order high. Dark lit points (crowded by something
    # unmodelled) are left to the outlier rejection.
    good = p.ok & use & lit
    info.update(bright=bright, lit=lit, good=good)

    setup = _FitSetup(parallel=c.parallel, height=_known_height(o, c.parallel, lit_param),
                      n_bounces=n_bounces, min_points=o.min_points)
    good, vis, reason = _reject_outliers(p, good, info, setup)
    if reason is not None:
        return ReflectivityEstimate(bounces_used=[k + 1 for k in vis], reason=reason,
                                    psf_sigma_px=psf, points=details)
    fit = _solve(p, good, setup)
    sigma, sigma_h = _sigma(p, good, fit, setup)
    r_est, H_est = fit[0], fit[1]
    if not (np.isfinite(r_est) and r_est > 0):
        return ReflectivityEstimate(reason="the fit did not give a finite reflectivity",
                                    psf_sigma_px=psf, points=details)
    sigma = sigma if sigma is not None and np.isfinite(sigma) else None
    if r_est > 1:
        # No wall reflects more than all the light: the orders' brightness is not the
        # model's (saturation, glints, light the model does not have), so no number.
        spread = "" if sigma is None else f" +- {sigma:.2f}"
        return ReflectivityEstimate(
            bounces_used=[k + 1 for k in vis], psf_sigma_px=psf, points=details,
            reason=f"the bounce orders' brightness gives r = {r_est:.2f}{spread} > 1, which "
            "no wall reflects (saturated or unmodelled light?)")
    if math.log(r_est) <= LOG_R_RANGE[0] + 1e-6:
        # The search's floor: the higher orders are darker than any wall makes them (a
        # caustic the model does not draw there), and r is no measurement (population
        # 24680-0002: r = 0.001 +- 3e-5 reported for a wall of 0.95).
        return ReflectivityEstimate(
            bounces_used=[k + 1 for k in vis], psf_sigma_px=psf, points=details,
            reason=f"the bounce orders' brightness falls faster than any wall's: r ran to "
            f"the search's floor ({math.exp(LOG_R_RANGE[0]):g}; light the model does not "
            "draw?)")
    return ReflectivityEstimate(
        value=float(r_est), sigma=sigma, bounces_used=[k + 1 for k in vis],
        reason=None if sigma is not None else "too few blocks of caustic for a jackknife sigma",
        height=None if H_est is None else float(H_est), psf_sigma_px=psf,
        points_used=[int(np.sum(good & (p.kk == k))) for k in vis], lit_param=lit_param,
        sigma_height=sigma_h, points=details)
