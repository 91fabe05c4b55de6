"""Subpixel caustic ridges: multi-scale Hessian, Steger points, hysteresis, links, bias fix.

Pipeline (``extract_ridges``), on a linear-luminance float32 image:

1. Multi-scale Hessian. At scales s (px) the image is blurred with a Gaussian and its
   Hessian eigenvalues computed; a bright ridge has a strongly negative eigenvalue across
   it. Strength s^1.5 * (-lambda_min) picks each pixel's scale (gamma = 3/4 normalisation,
   which makes the best scale about the line's own width); its signal-to-noise ratio is
   that strength over the response of white noise of the image's noise level (measured
   from the image, median absolute deviation of a second difference).
2. Steger points. Along the normal n (eigenvector of lambda_min) the second-order Taylor
   expansion has its maximum at t = -(g . n) / lambda_min; a pixel is a ridge pixel when
   that maximum lies inside it (|t n_x|, |t n_y| <= 0.5). This is the non-maximum
   suppression, and it rejects step edges by construction (a step has no maximum across
   it). Blobs (specular glints, both eigenvalues negative and alike) are rejected with
   lambda_max / lambda_min > ``blob_ratio``.
3. Hysteresis (ridge pixels above the low SNR, in components that reach the high SNR) and
   linking into polylines (an 8-connected walk along each component's contour); short
   polylines (glints, noise) are dropped. On real photos the second-difference noise
   estimate is far too low (JPEG/WebP flattens it, texture is not white), so (a) the noise
   level is raised until the median SNR over the mask is that of white noise (about 1),
   (b) the thresholds have relative floors, fractions of the 99th percentile SNR of the
   ridge pixels, and (c) polylines shorter than ``min_length`` px are dropped. On clean
   renders (a) does nothing and (b), (c) remove short streaks only.
4. Bias correction. A fold caustic's profile is one-sided: I ~ 1/sqrt(d) on its lit side,
   dark on the other; blurred by a PSF of width sigma it peaks 0.765 sigma on the lit side
   of the true caustic. For every point the profile along the normal is sampled from the
   image and fitted by B0 + B1 tau + A g((tau - x0) / sigma) with
   g(t) = exp(-t^2 / 4) D_{-1/2}(-t) (the 1/sqrt profile blurred by a unit Gaussian; D the
   parabolic cylinder function), on both sides, keeping the better side: that is the lit
   side, where the blurred profile stays bright beyond the maximum. sigma is fitted per
   point and replaced by the median along each polyline (a stable width), then x0 is
   refitted per point with that sigma. With ``correct_bias=True`` (the default) the
   reported point is the fitted caustic position x0: the fit receives unbiased points and
   needs no offset model. With ``correct_bias=False`` it is the maximum of the fitted
   profile (x0 + 0.765 sigma toward the lit side), what an uncorrected extractor reports.

Outputs are in pixels (u right, v down, centres at integers). Normals point to the lit
side. Failure: bad arguments raise ``InputError``; finding nothing is not an error here
(an empty ``Ridges``), the command turns it into ``RunError``.
"""

import dataclasses

import cv2
import numpy as np

from caustic_fit.io import InputError, RunError

PEAK_OFFSET = 0.765  # argmax of g, in units of sigma: the bias of an uncorrected ridge point
SCALES = (1.0, 1.6, 2.5)  # px; Hessian scales (PSF widths ~0.8-2 px and somewhat beyond)
_CHUNK = 128  # points per block of the profile fits
REL_LOW, REL_HIGH, REL_PERCENTILE = 0.02, 0.1, 99.0  # relative threshold floors (extract_ridges)
_WHITE_MEDIAN = 1.0  # median Hessian SNR (best scale) of pure white noise
MIN_LENGTH = 15.0  # px: shortest polyline kept
_NOISE_GAIN = 0.244  # std of s^1.5 * d2/dx2 (Gaussian s) of unit white noise, times s^1.5


def _profile_table():
    from scipy.special import pbdv

    t = np.linspace(-8.0, 40.0, 9601)
    g = np.exp(-t * t / 4) * pbdv(-0.5, -t)[0]
    return t, (g / g.max()).astype(np.float64)


_T, _G = _profile_table()


def caustic_profile(t):
    """The unit-sigma blurred fold profile g(t) (peak 1 at t = 0.765), for any array t."""
    # a uniform table: index arithmetic is several times faster than np.interp
    x = (np.clip(t, _T[0], _T[-1]) - _T[0]) * ((len(_T) - 1) / (_T[-1] - _T[0]))
    i = np.minimum(x.astype(np.int32), len(_T) - 2)
    f = x - i
    g0 = _G.take(i)
    return g0 + f * (_G.take(i + 1) - g0)


@dataclasses.dataclass
class Ridges:
    """Ridge points of one image.

    Attributes:
        points: (N, 2) float64 subpixel positions (u, v), px (bias-corrected unless asked).
        normal: (N, 2) unit normals toward the lit side.
        strength: (N,) Hessian signal-to-noise ratio at the point's scale.
        sigma: (N,) fitted PSF width of the caustic's profile, px (per polyline median).
        scale: (N,) the Hessian scale that found the point, px.
        polylines: list of int arrays, indices into ``points`` in order along each curve.
        noise: the image's noise level (std of linear luminance) used for the thresholds.
    """

    points: np.ndarray
    normal: np.ndarray
    strength: np.ndarray
    sigma: np.ndarray
    scale: np.ndarray
    polylines: list
    noise: float

    def __len__(self):
        return len(self.points)


def estimate_noise(image, mask=None):
    """Noise std of an image from the MAD of its second difference (robust to structure).

    For white noise of std n, I[x-1] - 2 I[x] + I[x+1] has std n sqrt(6).
    """
    d = image[:, :-2] - 2 * image[:, 1:-1] + image[:, 2:]
    if mask is not None:
        d = d[mask[:, 1:-1]]
    d = d.ravel()
    if d.size > 400_000:  # a subsample is as good and much faster on a 12 MP photo
        d = d[:: d.size // 400_000]
    if d.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(6))


def _hessian_strength(blurred):
    """-lambda_min of the Hessian (central differences) of a blurred image, float32."""
    k2 = np.array([1, -2, 1], np.float32)
    k1 = np.array([-0.5, 0, 0.5], np.float32)
    k0 = np.array([1], np.float32)
    gxx = cv2.sepFilter2D(blurred, cv2.CV_32F, k2, k0, borderType=cv2.BORDER_REFLECT)
    gyy = cv2.sepFilter2D(blurred, cv2.CV_32F, k0, k2, borderType=cv2.BORDER_REFLECT)
    gxy = cv2.sepFilter2D(blurred, cv2.CV_32F, k1, k1, borderType=cv2.BORDER_REFLECT)
    half = cv2.subtract(gxx, gyy)
    half *= 0.5
    root = cv2.magnitude(half, gxy)
    mean = cv2.add(gxx, gyy)
    mean *= -0.5
    return cv2.add(mean, root)  # -lambda_min = -(gxx + gyy)/2 + sqrt(((gxx-gyy)/2)^2 + gxy^2)


def _sparse_hessian(blurred, r, c):
    """Gradient and Hessian of ``blurred`` at integer pixels (r, c) (interior points)."""
    f = lambda dr, dc: blurred[r + dr, c + dc].astype(np.float64)  # noqa: E731
    f0 = f(0, 0)
    gx = (f(0, 1) - f(0, -1)) / 2
    gy = (f(1, 0) - f(-1, 0)) / 2
    gxx = f(0, 1) - 2 * f0 + f(0, -1)
    gyy = f(1, 0) - 2 * f0 + f(-1, 0)
    gxy = (f(1, 1) - f(1, -1) - f(-1, 1) + f(-1, -1)) / 4
    return gx, gy, gxx, gxy, gyy


def _link(mask):
    """Polylines of an 8-connected thin mask: walk each component's outer contour and keep
    each pixel at its first visit; a jump in the walk (the contour coming back along a
    branch) ends a polyline. Returns lists of flat pixel ids (r * W + c)."""
    H, W = mask.shape
    contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    seen = np.zeros(H * W, bool)
    lines = []
    for cnt in contours:
        xy = cnt[:, 0, :]
        ids = xy[:, 1].astype(np.int64) * W + xy[:, 0]
        _, first = np.unique(ids, return_index=True)
        first.sort()
        first = first[~seen[ids[first]]]
        if len(first) == 0:
            continue
        seen[ids[first]] = True
        breaks = np.flatnonzero(np.diff(first) != 1) + 1
        for part in np.split(first, breaks):
            lines.append(ids[part])
    return lines


def _arc_length(pts):
    """Length of a polyline (M, 2), px."""
    return float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0


def _sample_profiles(image, p, n, tau):
    """Image values at p + tau n: (N, T) float32 (bilinear)."""
    q = p[:, None, :] + tau[None, :, None] * n[:, None, :]
    return cv2.remap(image, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _parabola_min(values, grid):
    """Per row, the grid position of the minimum refined by a parabola through 3 points."""
    k = np.clip(np.argmin(values, axis=1), 1, values.shape[1] - 2)
    rows = np.arange(len(values))
    a, b, c = values[rows, k - 1], values[rows, k], values[rows, k + 1]
    den = a - 2 * b + c
    frac = np.where(den > 0, 0.5 * (a - c) / np.where(den > 0, den, 1), 0.0)
    step = grid[1] - grid[0]
    return grid[k] + np.clip(frac, -1, 1) * step


def _fit_profiles(image, p, n, width, polylines, correct_bias, symmetric_ratio):
    """Lit side, sigma and caustic position along the normal (module docstring, step 4).

    Returns (position (N, 2), normal to the lit side (N, 2), sigma (N,), ok (N,) bool).
    """
    N = len(p)
    tau = np.linspace(-1.0, 1.0, 33)[None, :] * width[:, None]  # (N, T), per-point window
    q = (p[:, None, :] + tau[..., None] * n[:, None, :]).astype(np.float32)
    prof = np.concatenate([  # remap takes fewer than 32767 rows at a time
        cv2.remap(image, q[i:i + 30000, :, 0], q[i:i + 30000, :, 1], cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REFLECT) for i in range(0, N, 30000)]).astype(np.float64)
    sig_grid = np.geomspace(0.35, 4.0, 12)  # px
    shifts = np.linspace(-0.8, 0.8, 9)  # px: where the maximum may sit around the Steger point
    S, D = np.meshgrid(sig_grid, shifts, indexing="ij")
    sig = np.broadcast_to(S.ravel(), (N, S.size))
    rows = np.arange(N)
    best = None
    for side in (1.0, -1.0):
        x0 = -side * PEAK_OFFSET * sig + D.ravel()[None, :]
        rss, A = _fit_rows(prof, tau, x0, sig, side)
        rss = np.where(A > 0, rss, np.inf).reshape(N, *S.shape)  # a caustic is bright: A > 0
        k = np.argmin(rss.reshape(N, -1), axis=1)
        ks, kd = np.unravel_index(k, S.shape)
        # refine sigma by a parabola in log sigma through the best shift's column
        col = rss[rows, :, kd]
        col = np.where(np.isfinite(col), col, np.nanmax(np.where(np.isfinite(col), col, 0)) + 1)
        logs = _parabola_min(col, np.log(sig_grid))
        cand = [rss[rows, ks, kd], np.full(N, side), np.exp(logs)]
        if best is None:
            best = cand
        else:
            better = cand[0] < best[0]
            best = [np.where(better, a, b) for a, b in zip(cand, best)]
    rss0, side, sigma = best
    ok = np.isfinite(rss0)
    # a fold is one-sided: where a symmetric bump fits clearly better (the streak beyond a
    # cusp, a glint's flank, a thin bright line that is no caustic) the point is rejected
    widths = np.geomspace(0.5, 4.0, 7)
    Wg, Dg = np.meshgrid(widths, shifts, indexing="ij")
    rss_g = np.empty(N)
    for i in range(0, N, _CHUNK):
        j = slice(i, i + _CHUNK)
        u = (tau[j, None, :] - Dg.ravel()[None, :, None]) / Wg.ravel()[None, :, None]
        r_, A_ = _fit_basis(prof[j], tau[j], np.exp(-0.5 * u * u))
        rss_g[j] = np.where(A_ > 0, r_, np.inf).min(axis=1)
    ok &= rss0 <= symmetric_ratio * rss_g
    # one width per polyline: the median is stable where single fits are noisy
    sig_line = sigma.copy()
    for line in polylines:
        good = line[ok[line]]
        if len(good):
            sig_line[line] = np.median(sigma[good])
    # refit x0 with sigma fixed, on a fine grid, then a parabola
    fine = np.linspace(-1.2, 1.2, 25)
    x0c = -side[:, None] * PEAK_OFFSET * sig_line[:, None] + fine[None, :]
    sigc = np.broadcast_to(sig_line[:, None], x0c.shape)
    rss_p, A_p = _fit_rows(prof, tau, x0c, sigc, side[:, None])
    rss_p = np.where(A_p > 0, rss_p, np.inf)
    k = np.argmin(rss_p, axis=1)
    # a minimum at the end of the grid (or none) is not a caustic profile
    ok &= np.isfinite(rss_p[np.arange(N), k]) & (k > 0) & (k < len(fine) - 1)
    rss_p = np.where(np.isfinite(rss_p), rss_p, 0.0)
    x_best = -side * PEAK_OFFSET * sig_line + _parabola_min(rss_p, fine)
    if not correct_bias:
        x_best = x_best + side * PEAK_OFFSET * sig_line  # the fitted profile's maximum
    pos = p + x_best[:, None] * n
    return pos, n * side[:, None], sig_line, ok


def _fit_rows(prof, tau, x0, sigma, side):
    """Fit the fold profile with x0, sigma (N, K) candidates on per-point grids tau (N, T)."""
    side = np.broadcast_to(side, x0.shape)
    sigma = np.broadcast_to(sigma, x0.shape)
    rss, A = np.empty(x0.shape), np.empty(x0.shape)
    for i in range(0, len(x0), _CHUNK):  # chunks: the (n, K, T) arrays stay in the cache
        j = slice(i, i + _CHUNK)
        u = side[j, :, None] * (tau[j, None, :] - x0[j, :, None]) / sigma[j, :, None]
        rss[j], A[j] = _fit_basis(prof[j], tau[j], caustic_profile(u))
    return rss, A


def _fit_basis(prof, tau, h):
    """Least squares of prof (N, T) by B0 + B1 tau + A h for each of K shapes h (N, K, T).

    Returns (rss (N, K), A (N, K)).
    """
    t = tau - tau.mean(axis=1, keepdims=True)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    one = np.full_like(t, 1 / np.sqrt(t.shape[1]))
    # remove the linear background (orthonormal basis [one, t] per point)
    hp = h - np.einsum("nkt,nt->nk", h, one)[..., None] * one[:, None, :] \
        - np.einsum("nkt,nt->nk", h, t)[..., None] * t[:, None, :]
    yp = prof - (prof * one).sum(1, keepdims=True) * one - (prof * t).sum(1, keepdims=True) * t
    hh = np.einsum("nkt,nkt->nk", hp, hp)
    hy = np.einsum("nkt,nt->nk", hp, yp)
    A = hy / np.maximum(hh, 1e-30)
    rss = (yp * yp).sum(1)[:, None] - A * hy
    return rss, A


def extract_ridges(image, mask=None, scales=SCALES, low=4.0, high=8.0, blob_ratio=0.5,
                   min_points=6, correct_bias=True, noise=None, symmetric_ratio=1.2,
                   rel_low=REL_LOW, rel_high=REL_HIGH, rel_percentile=REL_PERCENTILE,
                   min_length=MIN_LENGTH, adapt_noise=True):
    """Find the caustic ridges of a linear-luminance image (see the module docstring).

    Arguments:
        image: (H, W) float32 linear luminance (``imageio``).
        mask: (H, W) bool, where ridges may lie (inside the outline, less the wall band);
            None for the whole image.
        scales: Hessian scales, px, increasing.
        low, high: hysteresis thresholds on the Hessian signal-to-noise ratio.
        rel_low, rel_high: relative floors on those thresholds, as fractions of the
            ``rel_percentile`` percentile of the signal-to-noise ratio over the ridge pixels
            (after the Steger test): the thresholds used are max(low, rel_low * P) and
            max(high, rel_high * P). The noise estimate comes from a second difference,
            which JPEG/WebP compression flattens, so on real photos the absolute thresholds
            alone come out far too low; the floors scale with the brightest ridges. 0
            disables them.
        rel_percentile: the percentile P is taken at (0-100).
        adapt_noise: raise the noise level (never lower it) by the median SNR over the mask
            divided by that of white noise (about 1): JPEG texture and compression leave a
            second difference that underestimates the noise of the Hessian response.
        blob_ratio: reject points where lambda_max / lambda_min exceeds it (glints).
        min_points: shortest polyline kept, in points (about px).
        min_length: shortest polyline kept, in px of arc length along its points (texture
            and compression noise leave many short ridges; caustics are long curves).
        correct_bias: move each point from the profile's maximum to the fitted caustic.
        noise: the image's noise std; measured from the image when None.
        symmetric_ratio: reject a point whose one-sided fold fit leaves more than this
            times the residual of a symmetric Gaussian bump (not a fold caustic).

    Returns:
        A ``Ridges`` (possibly empty).

    Raises:
        InputError: an image that is not 2-D, a mask of another shape, bad scales.
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim != 2:
        raise InputError(f"ridges: expected a 2-D luminance image, got shape {img.shape}")
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != img.shape:
            raise InputError(f"ridges: mask shape {mask.shape} != image shape {img.shape}")
    scales = tuple(float(s) for s in scales)
    if not scales or min(scales) <= 0:
        raise InputError(f"ridges: scales must be positive, got {scales}")
    empty = Ridges(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), [],
                   0.0)
    # work on the bounding box of the mask (plus a margin for the filters)
    H, W = img.shape
    if mask is not None:
        rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
        if len(rows) == 0:
            return empty
        m = int(4 * max(scales)) + 10
        r0, r1 = max(rows[0] - m, 0), min(rows[-1] + m + 1, H)
        c0, c1 = max(cols[0] - m, 0), min(cols[-1] + m + 1, W)
    else:
        r0, r1, c0, c1 = 0, H, 0, W
    roi = img[r0:r1, c0:c1]
    roi_mask = mask[r0:r1, c0:c1] if mask is not None else np.ones(roi.shape, bool)
    if noise is None:
        noise = estimate_noise(roi, roi_mask)
    noise = max(float(noise), 1e-6 * max(float(roi.max()), 1e-12))
    best = None
    blurred = []
    for i, s in enumerate(scales):
        b = cv2.GaussianBlur(roi, (0, 0), s, borderType=cv2.BORDER_REFLECT)
        blurred.append(b)
        snr = _hessian_strength(b)
        snr *= np.float32(s ** 3 / (_NOISE_GAIN * noise))  # SNR at this scale
        strength = snr * np.float32(s ** -1.5)  # s^1.5 * (-lambda), in noise units
        if best is None:
            best, best_snr = strength, snr
            which = np.zeros(roi.shape, np.uint8)
        else:
            up = strength > best
            best = np.where(up, strength, best)
            best_snr = np.where(up, snr, best_snr)
            which[up] = i
    if adapt_noise:
        # the median SNR over the mask is about 1 for white noise (measured on renders:
        # 0.9-1.0); compression and texture make it several times larger: raise the noise
        # level by that factor (never lower it)
        sel = best_snr[roi_mask]
        if sel.size > 400_000:
            sel = sel[:: sel.size // 400_000]
        factor = max(1.0, float(np.median(sel)) / _WHITE_MEDIAN) if sel.size else 1.0
        if factor > 1.0:
            best_snr /= np.float32(factor)
            noise *= factor
    border = 2
    cand = best_snr > low
    cand &= roi_mask
    cand[:border], cand[-border:], cand[:, :border], cand[:, -border:] = False, False, False, False
    r, c = np.nonzero(cand)
    if len(r) == 0:
        return empty
    sc = which[r, c]
    grads = [np.empty(len(r)) for _ in range(5)]
    for i in range(len(scales)):
        sel = sc == i
        if sel.any():
            vals = _sparse_hessian(blurred[i], r[sel], c[sel])
            for g, v in zip(grads, vals):
                g[sel] = v
    gx, gy, gxx, gxy, gyy = grads
    half = (gxx - gyy) / 2
    root = np.hypot(half, gxy)
    lam_min = (gxx + gyy) / 2 - root
    lam_max = (gxx + gyy) / 2 + root
    # eigenvector of lam_min: (gxy, lam_min - gxx) or (lam_min - gyy, gxy), the better one
    v1 = np.stack([gxy, lam_min - gxx], 1)
    v2 = np.stack([lam_min - gyy, gxy], 1)
    v = np.where((np.abs(gxx - lam_min) > np.abs(gyy - lam_min))[:, None], v2, v1)
    nrm = np.linalg.norm(v, axis=1)
    v = np.where(nrm[:, None] > 0, v / np.maximum(nrm, 1e-30)[:, None], [1.0, 0.0])
    t = -(gx * v[:, 0] + gy * v[:, 1]) / np.where(lam_min < 0, lam_min, -1e-30)
    keep = (lam_min < 0) & (np.abs(t * v[:, 0]) <= 0.5) & (np.abs(t * v[:, 1]) <= 0.5)
    keep &= lam_max / np.where(lam_min < 0, lam_min, -1) < blob_ratio
    if not keep.any():
        return empty
    r, c, v, t, sc = r[keep], c[keep], v[keep], t[keep], sc[keep]
    snr = best_snr[r, c].astype(np.float64)
    # relative floors on the thresholds (compression flattens the noise estimate)
    if rel_low > 0 or rel_high > 0:
        top = float(np.percentile(snr, rel_percentile))
        low_eff, high_eff = max(low, rel_low * top), max(high, rel_high * top)
        keep = snr > low_eff
        r, c, v, t, sc, snr = r[keep], c[keep], v[keep], t[keep], sc[keep], snr[keep]
    else:
        high_eff = high
    # hysteresis on the ridge pixels
    ridge = np.zeros(roi.shape, np.uint8)
    ridge[r, c] = 1
    n_lab, labels = cv2.connectedComponents(ridge, connectivity=8)
    strong = np.zeros(n_lab, bool)
    strong[labels[r, c][snr > high_eff]] = True
    strong[0] = False
    keep = strong[labels[r, c]]
    r, c, v, t, sc, snr = r[keep], c[keep], v[keep], t[keep], sc[keep], snr[keep]
    if len(r) == 0:
        return empty
    ridge[:] = 0
    ridge[r, c] = 1
    index = np.full(roi.size, -1, np.int64)
    Wr = roi.shape[1]
    index[r.astype(np.int64) * Wr + c] = np.arange(len(r))
    lines = [index[ids] for ids in _link(ridge)]
    lines = [ln for ln in lines if len(ln) >= min_points]
    if not lines:
        return empty
    used = np.concatenate(lines)
    # renumber to the points kept, in polyline order
    order = used
    remap = np.full(len(r), -1, np.int64)
    remap[order] = np.arange(len(order))
    polylines = [remap[ln] for ln in lines]
    r, c, v, t, sc, snr = r[order], c[order], v[order], t[order], sc[order], snr[order]
    p = np.stack([c + t * v[:, 0], r + t * v[:, 1]], 1).astype(np.float64)
    scale = np.asarray(scales)[sc]
    width = np.clip(1.5 + 2.5 * scale, 3.0, 9.0)
    pos, normal, sigma, ok = _fit_profiles(roi, p, v, width, polylines, correct_bias,
                                           symmetric_ratio)
    # drop failed fits, then polylines that became too short
    new = np.full(len(pos), -1, np.int64)
    new[ok] = np.arange(ok.sum())
    out_lines = []
    pos_ok = pos[ok]
    for ln in polylines:
        ln = new[ln[ok[ln]]]
        if len(ln) >= min_points and _arc_length(pos_ok[ln]) >= min_length:
            out_lines.append(ln)
    if not out_lines:
        return empty
    used = np.concatenate(out_lines)
    remap = np.full(ok.sum(), -1, np.int64)
    remap[used] = np.arange(len(used))
    sel = np.flatnonzero(ok)[used]
    pos = pos[sel] + [c0, r0]
    return Ridges(pos, normal[sel], snr[sel], sigma[sel], scale[sel],
                  [remap[ln] for ln in out_lines], float(noise))


# ---------------------------------------------------------------------------------------
# From a photo file to ridges, and the command
# ---------------------------------------------------------------------------------------


def wall_band_px(ellipse):
    """Width of the band along the outline left out (the wall, its reflections): 3% of the
    minor semi-axis, at least 5 px."""
    return max(5.0, 0.03 * ellipse.axes[1])


def photo_ridges(lum, wall, outline=None, correct_bias=True, **options):
    """Outline, plane map and ridges of one luminance image.

    Arguments:
        lum: (H, W) float32 linear luminance (undistorted if a camera is known).
        wall: the cavity (``caustic_fit.io.wall_from_spec``).
        outline: an ``outline.ImageEllipse`` given by hand, or None to find it.
        options: keyword options of ``extract_ridges`` (min_length, rel_low, ...).

    Returns:
        (ellipse, plane_map, Ridges).

    Raises:
        RunError: no outline found. InputError: the cavity does not fit the outline.
    """
    from caustic_fit import outline as ol

    if outline is None:
        cx, cy, A, B, _ = ol.footprint_ellipse(wall)
        outline = ol.find_outline(lum, cavity_aspect=B / A)
    pmap = ol.plane_map(outline, wall)
    mask = outline.mask(lum.shape, wall_band_px(outline))
    if not mask.any():
        raise RunError("the outline leaves no floor inside its wall band")
    return outline, pmap, extract_ridges(lum, mask, correct_bias=correct_bias, **options)


def ridges_json(ellipse, pmap, r):
    """The JSON document of ``caustic-fit ridges`` (see the README)."""
    return {
        "outline": ellipse.to_dict(),
        "map": {"kind": pmap.kind, "plane_to_image": pmap.H.tolist()},
        "points_px": r.points.round(4).tolist(),
        "points": pmap.to_plane(r.points).round(5).tolist() if len(r) else [],
        "normal_px": r.normal.round(5).tolist(),
        "strength": r.strength.round(3).tolist(),
        "sigma_px": r.sigma.round(4).tolist(),
        "scale_px": r.scale.tolist(),
        "polylines": [ln.tolist() for ln in r.polylines],
        "noise": r.noise,
        "bias_corrected": True,
    }


def draw_overlay(path, lum, ellipse, r):
    """Write a PNG of the photo (display gamma) with the outline (cyan), the wall band
    (blue) and the ridge polylines (red, green dots at the points)."""
    from caustic_fit import io

    top = max(float(np.percentile(lum, 99.7)), 1e-6)
    g = (np.clip(lum / top, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
    im = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    S = 4  # fixed-point shift: subpixel drawing
    box = ((ellipse.center[0], ellipse.center[1]), (2 * ellipse.axes[0], 2 * ellipse.axes[1]),
           ellipse.angle_deg)
    cv2.ellipse(im, box, (255, 255, 0), 1, cv2.LINE_AA)
    band = wall_band_px(ellipse)
    cv2.ellipse(im, (box[0], (box[1][0] - 2 * band, box[1][1] - 2 * band), box[2]),
                (255, 80, 0), 1, cv2.LINE_AA)
    for ln in r.polylines:
        pts = np.round(r.points[ln] * (1 << S)).astype(np.int32)
        cv2.polylines(im, [pts], False, (0, 0, 255), 1, cv2.LINE_AA, S)
    ok, buf = cv2.imencode(".png", im)
    io.write_atomic(path, lambda f: f.write(buf.tobytes()))


def add_command(sub):
    """Add ``caustic-fit ridges PHOTO --cavity SPEC [--camera C] [--outline ...]``."""
    p = sub.add_parser(
        "ridges", help="extract subpixel caustic ridges from a photo",
        description="Find the outline of the caustic plane and the caustic ridges inside it, "
        "to subpixel accuracy, in pixels and in the cavity frame (bias-corrected).")
    p.add_argument("photo", metavar="PHOTO")
    p.add_argument("--cavity", required=True, metavar="SPEC", help="e.g. circle:radius=40")
    p.add_argument("--camera", metavar="CAMERA", help="camera.toml (or OpenCV YAML): undistort")
    p.add_argument("--outline", metavar="CX,CY,A,B,ANGLE",
                   help="the plane's outline by hand: centre, semi-axes (px), angle (deg)")
    p.add_argument("--gamma", default="srgb", metavar="G",
                   help="transfer curve of the file: srgb (default), linear, or an exponent")
    p.add_argument("--no-bias-correction", action="store_true",
                   help="report the profile maxima instead of the fitted caustic positions")
    p.add_argument("--min-length", type=float, default=MIN_LENGTH, metavar="PX",
                   help=f"shortest ridge polyline kept, px (default {MIN_LENGTH:g})")
    p.add_argument("--no-relative-floor", action="store_true",
                   help="thresholds from the measured noise alone: no relative floors and no "
                   "noise adaptation (for clean, uncompressed images)")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-': stdout)")
    p.add_argument("--overlay", metavar="PNG", help="draw the outline and the ridges")
    p.set_defaults(func=run_ridges)


def run_ridges(args):
    """Run ``caustic-fit ridges``; returns the exit code."""
    from caustic_fit import camera as cam
    from caustic_fit import imageio, io
    from caustic_fit import outline as ol

    wall = io.wall_from_spec(args.cavity)
    ellipse = ol.parse_outline(args.outline) if args.outline else None
    camera = cam.load_camera(args.camera) if args.camera else None
    lum = imageio.read_photo(args.photo, gamma=args.gamma, camera=camera)
    if ellipse is not None:
        H, W = lum.shape
        if not (0 <= ellipse.center[0] < W and 0 <= ellipse.center[1] < H):
            raise io.InputError(f"--outline: the centre lies outside the {W} x {H} px photo")
    if float(lum.max()) - float(lum.min()) <= 0:
        raise io.RunError(f"{args.photo}: the photo is uniform: no cup, no caustic")
    if args.min_length < 0:
        raise io.InputError(f"--min-length: must be >= 0, got {args.min_length:g}")
    options = {"min_length": args.min_length}
    if args.no_relative_floor:
        options.update(rel_low=0.0, rel_high=0.0, adapt_noise=False)
    ellipse, pmap, r = photo_ridges(lum, wall, ellipse, not args.no_bias_correction, **options)
    if args.overlay:
        draw_overlay(args.overlay, lum, ellipse, r)
    if len(r) == 0:
        raise io.RunError(f"{args.photo}: no caustic ridge found inside the outline")
    doc = ridges_json(ellipse, pmap, r)
    doc["bias_corrected"] = not args.no_bias_correction
    if args.json:
        io.write_json(doc, args.json)
    else:
        print(f"{args.photo}: outline centre ({ellipse.center[0]:.2f}, {ellipse.center[1]:.2f}) "
              f"px, axes {ellipse.axes[0]:.2f} x {ellipse.axes[1]:.2f} px; {len(r)} ridge points "
              f"in {len(r.polylines)} polylines, median sigma {np.median(r.sigma):.2f} px")
    return 0
