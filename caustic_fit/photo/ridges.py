"""Subpixel caustic ridges: multi-scale Hessian, Steger points, hysteresis, links, bias fix.

Pipeline (``extract_ridges``, its settings in ``RidgeOptions``), on a linear-luminance
float32 image:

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
   lambda_max / lambda_min > ``blob_ratio``. Each candidate pixel takes the strongest
   scale at which it passes this test, not simply its strongest scale: where two folds
   lie a few px apart (a narrow wedge, the branches near a cusp) the coarse scale sees
   one merged ridge between them, a finer one resolves them.
3. Hysteresis (ridge pixels above the low SNR, in components that reach the high SNR) and
   linking into polylines (an 8-connected walk along each component's contour); short
   polylines (glints, noise) are dropped. On real photos the second-difference noise
   estimate is far too low (JPEG/WebP flattens it, texture is not white), so (a) the noise
   level is raised until the median SNR over the mask is that of white noise (about 1),
   (b) the thresholds have relative floors, fractions of the 99th percentile SNR of the
   ridge pixels, and (c) polylines shorter than ``min_length`` px are dropped. On clean
   renders (a) does nothing and (b), (c) remove short streaks only.
4. Bias correction. A fold caustic's profile is one-sided: I ~ 1/sqrt(d) on its lit side,
   dark on the other; blurred by a PSF of width sigma it peaks ``PEAK_OFFSET`` (0.765)
   sigma on the lit side of the true caustic (``caustic_fit.photo.profile``). For every
   point the profile along the normal is sampled from the image and fitted by
   B0 + B1 tau + A g((tau - x0) / sigma) with g = ``caustic_profile`` (the 1/sqrt profile
   blurred by a unit Gaussian), on both sides, keeping the better side: that is the lit
   side, where the blurred profile stays bright beyond the maximum. sigma is fitted per
   point and replaced by the median along each polyline (a stable width), then x0 is
   refitted per point with that sigma. The fits look for the maximum where a fold puts
   it: a fold's Steger point at scale s leads the image's maximum by
   0.765 (sqrt(s^2 + sigma^2) - sigma) toward the lit side. Rejected: points where a
   symmetric bump fits better (``symmetric_ratio``) and points whose position is
   uncertain by more than ``max_position_sigma`` (the faint streaks beyond cusps, a far
   bounce under a wide PSF), or by more than twice the median of the photo's points
   where that is larger (heavy noise makes every point less precise).
   Polylines are split where dropped points leave a jump and joined where their ends
   meet (``_join``) before the length test. With ``correct_bias=True`` (the default) the
   reported point is the fitted caustic position x0: the fit receives unbiased points and
   needs no offset model. With ``correct_bias=False`` it is the maximum of the fitted
   profile (x0 + 0.765 sigma toward the lit side), what an uncorrected extractor reports.

Outputs are in pixels (u right, v down, centres at integers). Normals point to the lit
side. Failure: bad arguments raise ``InputError``; finding nothing is not an error here
(an empty ``Ridges``), the command turns it into ``RunError``.
"""

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree

from caustic_fit.errors import InputError
from caustic_fit.photo.profile import PEAK_OFFSET, caustic_profile

__all__ = ["JOIN_GAP", "MAX_POSITION_SIGMA", "MIN_LENGTH", "REL_HIGH", "REL_LOW",
           "REL_PERCENTILE", "SCALES", "RidgeOptions", "Ridges", "estimate_noise",
           "extract_ridges", "wall_band_px"]

SCALES = (1.0, 1.6, 2.5)  # px; Hessian scales (PSF widths ~0.8-2 px and somewhat beyond)
_STRIP = 32  # image rows per block of the scale-space pass
_CHUNK = 64  # points per block of the profile fits (BLAS stays single-threaded)
REL_LOW, REL_HIGH, REL_PERCENTILE = 0.02, 0.1, 99.0  # relative threshold floors (RidgeOptions)
_WHITE_MEDIAN = 1.0  # median Hessian SNR (best scale) of pure white noise
MIN_LENGTH = 15.0  # px: shortest polyline kept
JOIN_GAP = 4.0  # px: polyline ends this close (and facing) are joined; longer jumps split
MAX_POSITION_SIGMA = 0.4  # px: the least precise point kept (RidgeOptions)
# the spread of ridge points about the true caustic over the standard error of the profile
# fit computed as in _position_error: 1.3-3, about 2, on the renders of tests/test_ridges.py
_POSITION_GAIN = 2.0
_NOISY_CAP = 2.0  # the least precise point kept: at least this times the photo's median,
_NOISY_CEILING = 1.0  # px, up to this
_NOISE_GAIN = 0.244  # std of s^1.5 * d2/dx2 (Gaussian s) of unit white noise, times s^1.5


@dataclasses.dataclass(frozen=True)
class RidgeOptions:
    """The thresholds and switches of ``extract_ridges`` (the steps: module docstring).

    Attributes:
        scales: Hessian scales, px, increasing (all > 0, at least one).
        low, high: hysteresis thresholds on the Hessian signal-to-noise ratio.
        blob_ratio: reject points where lambda_max / lambda_min exceeds it (glints).
        min_points: shortest polyline kept, in points (about px).
        symmetric_ratio: reject a point whose one-sided fold fit leaves more than this
            times the residual of a symmetric Gaussian bump (not a fold caustic).
        rel_low, rel_high: relative floors on ``low`` and ``high``, as fractions of the
            ``rel_percentile`` percentile P of the signal-to-noise ratio over the ridge
            pixels (after the Steger test): the thresholds used are max(low, rel_low * P)
            and max(high, rel_high * P). The noise estimate comes from a second
            difference, which JPEG/WebP compression flattens, so on real photos the
            absolute thresholds alone come out far too low; the floors scale with the
            brightest ridges. 0 disables them.
        rel_percentile: the percentile P is taken at (0-100).
        min_length: shortest polyline kept, in px of arc length along its points (texture
            and compression noise leave many short ridges; caustics are long curves).
        adapt_noise: raise the noise level (never lower it) by the median SNR over the
            mask divided by that of white noise (about 1): JPEG texture and compression
            leave a second difference that underestimates the noise of the Hessian
            response.
        max_position_sigma: reject a point whose position along the normal is uncertain
            by more than this (px, one standard error from its profile fit): faint
            stretches (a far bounce under a wide PSF) give scattered points that add
            little to a fit but noise to the ridge. Where twice the median of the
            photo's points is larger, that is the cap (a noisy photo).

    Values are checked by ``extract_ridges`` (``InputError`` for bad scales).
    """

    scales: tuple = SCALES
    low: float = 4.0
    high: float = 8.0
    blob_ratio: float = 0.5
    min_points: int = 6
    symmetric_ratio: float = 1.2
    rel_low: float = REL_LOW
    rel_high: float = REL_HIGH
    rel_percentile: float = REL_PERCENTILE
    min_length: float = MIN_LENGTH
    adapt_noise: bool = True
    max_position_sigma: float = MAX_POSITION_SIGMA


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

    For white noise of std n, I[x-1] - 2 I[x] + I[x+1] has std n sqrt(6). Where more
    than 400 000 pixels count, every k-th of them (row-major order) is used: as good as
    all of them, and much faster on a large photo.

    Arguments:
        image: (H, W) array of linear luminance.
        mask: (H, W) bool, the pixels that count (through their horizontal second
            difference: never the first and last columns); None for all.

    Returns:
        float, the noise std in the image's units; 0.0 where no pixel counts (an empty
        mask, an image less than 3 px wide). Nothing is raised for arrays of these shapes.
    """
    image = np.asarray(image)
    inner = None if mask is None else np.asarray(mask, bool)[:, 1:-1]
    total = image[:, 1:-1].size if inner is None else int(np.count_nonzero(inner))
    step = total // 400_000 if total > 400_000 else 1
    parts, seen = [], 0
    for y0 in range(0, len(image), _STRIP):  # blocks of rows: no full-size temporaries
        b = image[y0:y0 + _STRIP]
        d = b[:, :-2] - 2 * b[:, 1:-1] + b[:, 2:]
        d = d.ravel() if inner is None else d[inner[y0:y0 + _STRIP]]
        parts.append(d[(-seen) % step::step])
        seen += d.size
    d = np.concatenate(parts) if parts else np.zeros(0)
    if d.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(6))


def _padded(img, r0, r1, c0, c1):
    """img[r0 - 1:r1 + 1, c0 - 1:c1 + 1], reflected (BORDER_REFLECT) beyond the image."""
    H, W = img.shape
    a, b, c, d = max(r0 - 1, 0), min(r1 + 1, H), max(c0 - 1, 0), min(c1 + 1, W)
    sub = img[a:b, c:d]
    pad = (a - r0 + 1, r1 + 1 - b, c - c0 + 1, c1 + 1 - d)
    return cv2.copyMakeBorder(sub, *pad, cv2.BORDER_REFLECT) if any(pad) else sub


def _ridge_strength(P, k):
    """k * -lambda_min of the Hessian (central differences) inside a 1-px padded block P."""
    sx = cv2.add(P[1:-1, 2:], P[1:-1, :-2])
    sy = cv2.add(P[2:, 1:-1], P[:-2, 1:-1])
    lap = cv2.scaleAdd(P[1:-1, 1:-1], -4.0, cv2.add(sx, sy))  # gxx + gyy
    gxy4 = cv2.add(cv2.subtract(P[2:, 2:], P[2:, :-2]), cv2.subtract(P[:-2, :-2], P[:-2, 2:]))
    root4 = cv2.magnitude(cv2.addWeighted(sx, 2.0, sy, -2.0, 0.0), gxy4)  # 2 (gxx - gyy), 4 gxy
    # -lambda_min = -(gxx + gyy)/2 + sqrt(((gxx - gyy)/2)^2 + gxy^2)
    return cv2.addWeighted(root4, 0.25 * k, lap, -0.5 * k, 0.0)


def _best_scale(roi, mask, scales, noise, limit=400_000):
    """Hessian signal-to-noise ratio at each pixel's best scale (module docstring, step 1).

    Works in blocks of rows, on the columns the mask reaches in each: the per-pixel
    arithmetic then stays in the cache, and no full-size temporaries are made.

    Arguments:
        roi: (H, W) float32 linear luminance.
        mask: (H, W) bool, the pixels that matter (the rest of the output is 0).
        scales: Hessian scales, px. noise: the image's noise std.
        limit: at most about this many masked pixels in ``sample``.

    Returns:
        (snr (H, W) float32; which (H, W) uint8, the index of each pixel's best scale;
        blurred, a list of (H, W) float32 images, ``roi`` blurred at each scale; sample,
        snr at every k-th masked pixel in row-major order, k = max(1, count // limit)
        where the count exceeds ``limit``).
    """
    H, W = roi.shape
    blurred = [cv2.GaussianBlur(roi, (0, 0), s, borderType=cv2.BORDER_REFLECT) for s in scales]
    snr = np.zeros((H, W), np.float32)
    which = np.zeros((H, W), np.uint8)
    any_ = mask.any(1)
    rows = np.flatnonzero(any_)
    first, last = mask.argmax(1), W - mask[:, ::-1].argmax(1)
    total = int(np.count_nonzero(mask))
    step = total // limit if total > limit else 1
    # strength s^1.5 * (-lambda) in noise units picks the scale; the SNR at scale s is
    # s^1.5 times that strength
    k_str = [s ** 1.5 / (_NOISE_GAIN * noise) for s in scales]
    to_snr = np.zeros(256, np.float32)
    to_snr[:len(scales)] = [s ** 1.5 for s in scales]
    seen, sample = 0, []
    for y0 in range(rows[0], rows[-1] + 1, _STRIP) if len(rows) else ():
        y1 = min(y0 + _STRIP, rows[-1] + 1)
        sel = any_[y0:y1]
        if not sel.any():
            continue
        x0, x1 = int(first[y0:y1][sel].min()), int(last[y0:y1][sel].max())
        for i, b in enumerate(blurred):
            st = _ridge_strength(_padded(b, y0, y1, x0, x1), k_str[i])
            if i == 0:
                best, wh = st, np.zeros(st.shape, np.uint8)
            else:
                up = st > best
                wh[up] = i
                np.maximum(best, st, out=best)
        out = snr[y0:y1, x0:x1]
        np.multiply(best, to_snr.take(wh), out=out)
        which[y0:y1, x0:x1] = wh
        vals = out[mask[y0:y1, x0:x1]]
        sample.append(vals[(-seen) % step::step])
        seen += len(vals)
    sample = np.concatenate(sample) if sample else np.zeros(0, np.float32)
    return snr, which, blurred, sample


def _sparse_hessian(blurred, r, c):
    """Gradient and Hessian of ``blurred`` at integer pixels (r, c) (interior points)."""
    W = blurred.shape[1]
    flat = blurred.ravel()
    i = r.astype(np.int64) * W + c
    f = lambda off: flat.take(i + off).astype(np.float64)  # noqa: E731
    f0, fe, fw, fs, fn = f(0), f(1), f(-1), f(W), f(-W)
    gx = (fe - fw) / 2
    gy = (fs - fn) / 2
    gxx = fe - 2 * f0 + fw
    gyy = fs - 2 * f0 + fn
    gxy = (f(W + 1) - f(W - 1) - f(1 - W) + f(-1 - W)) / 4
    return gx, gy, gxx, gxy, gyy


def _steger(blurred, r, c, blob_ratio):
    """Steger's test at integer pixels (r, c) of one blurred image (module docstring, step 2).

    Returns:
        (lam_min (M,), unit normal v (M, 2), offset t (M,) of the maximum along v, px;
        ok (M,) bool: a ridge pixel, the maximum inside it, no blob).
    """
    gx, gy, gxx, gxy, gyy = _sparse_hessian(blurred, r, c)
    root = np.hypot((gxx - gyy) / 2, gxy)
    lam_min = (gxx + gyy) / 2 - root
    lam_max = (gxx + gyy) / 2 + root
    # eigenvector of lam_min: (gxy, lam_min - gxx) or (lam_min - gyy, gxy), the better one
    v1 = np.stack([gxy, lam_min - gxx], 1)
    v2 = np.stack([lam_min - gyy, gxy], 1)
    v = np.where((np.abs(gxx - lam_min) > np.abs(gyy - lam_min))[:, None], v2, v1)
    nrm = np.linalg.norm(v, axis=1)
    v = np.where(nrm[:, None] > 0, v / np.maximum(nrm, 1e-30)[:, None], [1.0, 0.0])
    t = -(gx * v[:, 0] + gy * v[:, 1]) / np.where(lam_min < 0, lam_min, -1e-30)
    ok = (lam_min < 0) & (np.abs(t * v[:, 0]) <= 0.5) & (np.abs(t * v[:, 1]) <= 0.5)
    ok &= lam_max / np.where(lam_min < 0, lam_min, -1) < blob_ratio
    return lam_min, v, t, ok


def _link(mask):
    """Polylines of an 8-connected thin mask: walk each component's outer contour and keep
    each pixel at its first visit; a jump in the walk (the contour coming back along a
    branch) ends a polyline. Returns lists of flat pixel ids (r * W + c)."""
    H, W = mask.shape
    contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return []
    # all contours at once: walk order is (contour, position along it)
    xy = np.concatenate([cnt[:, 0, :] for cnt in contours]).astype(np.int64)
    ids = xy[:, 1] * W + xy[:, 0]
    lens = np.array([len(cnt) for cnt in contours])
    lab = np.repeat(np.arange(len(contours)), lens)
    pos = np.arange(len(ids)) - np.repeat(np.cumsum(lens) - lens, lens)
    _, first = np.unique(lab * (H * W) + ids, return_index=True)  # first visit per contour
    first.sort()
    _, once = np.unique(ids[first], return_index=True)  # ... and over all contours
    keep = np.sort(first[once])
    breaks = np.flatnonzero((np.diff(lab[keep]) != 0) | (np.diff(pos[keep]) != 1)) + 1
    return [ids[part] for part in np.split(keep, breaks)]


def _join(p, lab, gap=None):
    """Join polylines whose ends meet: within ``gap`` px, facing each other (directions
    within 60 degrees of opposite). Pairs are taken nearest first, at most one per end,
    never closing a loop.

    Arguments:
        p: (M, 2) points, px, each polyline a run of consecutive rows.
        lab: (M,) int, the polyline of each point: runs labelled 0, 1, ... in order.
        gap: px; JOIN_GAP when None.

    Returns:
        (order (M,) int, the rows in their new order; labels (M,) of the joined polylines,
        again runs labelled 0, 1, ... in order).
    """
    gap = JOIN_GAP if gap is None else gap
    M = len(p)
    start = np.r_[0, np.flatnonzero(lab[1:] != lab[:-1]) + 1]
    end = np.r_[start[1:], M]
    L, n = len(start), end - start
    back = np.minimum(2, n - 1)
    E = np.concatenate([p[start], p[end - 1]])  # head of line k: end k, its tail: end L + k
    D = np.concatenate([p[start] - p[start + back], p[end - 1] - p[end - 1 - back]])
    D /= np.maximum(np.linalg.norm(D, axis=1), 1e-12)[:, None]
    pairs = cKDTree(E).query_pairs(gap, output_type="ndarray")
    partner = np.full(2 * L, -1)
    if len(pairs):
        a, b = pairs.T
        dab = E[b] - E[a]
        good = ((a % L) != (b % L)) & (n[a % L] > 1) & (n[b % L] > 1)
        good &= np.einsum("ij,ij->i", D[a], D[b]) < -0.5
        good &= (np.einsum("ij,ij->i", D[a], dab) >= 0) & (np.einsum("ij,ij->i", D[b], dab) <= 0)
        a, b = a[good], b[good]
        root = np.arange(L)

        def find(k):
            while root[k] != k:
                root[k] = root[root[k]]
                k = root[k]
            return k

        for i in np.argsort(np.hypot(*(E[b] - E[a]).T)):
            x, y = a[i], b[i]
            rx, ry = find(x % L), find(y % L)
            if partner[x] < 0 and partner[y] < 0 and rx != ry:
                partner[x], partner[y] = y, x
                root[rx] = ry
    pieces = {}  # first line of a chain -> rows in chain order
    linked = (partner[:L] >= 0) | (partner[L:] >= 0)
    for k in np.flatnonzero(~linked):
        pieces[k] = np.arange(start[k], end[k])
    done = ~linked
    for k in np.flatnonzero(linked):
        if done[k] or (partner[k] >= 0 and partner[L + k] >= 0):
            continue  # walked already, or in the middle of a chain
        rows, first, m, enter_head = [], k, k, partner[k] < 0
        while True:
            done[m] = True
            seg = np.arange(start[m], end[m])
            rows.append(seg if enter_head else seg[::-1])
            out = partner[L + m] if enter_head else partner[m]  # the end we leave by
            if out < 0:
                break
            m, enter_head = out % L, out < L
        pieces[min(first, m)] = np.concatenate(rows)
    keys = sorted(pieces)
    order = np.concatenate([pieces[k] for k in keys])
    labels = np.repeat(np.arange(len(keys)), [len(pieces[k]) for k in keys])
    return order, labels


def _arc_length(pts):
    """Length of a polyline (M, 2), px."""
    return float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0


def _parabola_min(values, grid):
    """Per row, the grid position of the minimum refined by a parabola through 3 points."""
    k = np.clip(np.argmin(values, axis=1), 1, values.shape[1] - 2)
    rows = np.arange(len(values))
    a, b, c = values[rows, k - 1], values[rows, k], values[rows, k + 1]
    den = a - 2 * b + c
    frac = np.where(den > 0, 0.5 * (a - c) / np.where(den > 0, den, 1), 0.0)
    step = grid[1] - grid[0]
    return grid[k] + np.clip(frac, -1, 1) * step


def _steger_lead(scale, sigma):
    """How far a fold's Steger point (Hessian scale s) lies beyond the image's own maximum,
    toward the lit side, px: the maxima of the profile blurred to sqrt(s^2 + sigma^2) and
    to sigma are PEAK_OFFSET times those widths from the caustic."""
    return PEAK_OFFSET * (np.sqrt(scale * scale + sigma * sigma) - sigma)


def _background_basis(tau):
    """Orthonormal basis (2, T) of the linear background B0 + B1 tau on a grid tau (T,)."""
    t = tau - tau.mean()
    return np.stack([np.full_like(t, 1 / np.sqrt(len(t))), t / np.linalg.norm(t)])


def _fit_shapes(yp, yy, h, basis):
    """Least squares of profiles by B0 + B1 tau + A h, for K shapes per profile.

    Arguments:
        yp: (N, T) profiles less their linear background (orthogonal to ``basis``).
        yy: (N,) their squared norms.
        h: (K, T) shapes shared by all rows, or (N, K, T) shapes per row, on the rows'
            common grid.
        basis: (2, T) orthonormal background basis (``_background_basis``).

    Returns:
        (rss (N, K), A (N, K)).
    """
    h2 = h.reshape(-1, h.shape[-1])  # one product for all rows' shapes
    hp = (h2 - (h2 @ basis.T) @ basis).reshape(h.shape)
    hh = np.einsum("...kt,...kt->...k", hp, hp)
    hy = yp @ hp.T if hp.ndim == 2 else np.matmul(hp, yp[:, :, None])[..., 0]
    A = hy / np.maximum(hh, 1e-30)
    return yy[:, None] - A * hy, A


class _Profiles(NamedTuple):
    """Image profiles along the points' normals, less their linear background.

    grid: (T,) sample positions across the window, in units of its half-width.
    width: (N,) each point's window half-width, px.
    bases: {half-width: (2, T) orthonormal background basis (``_background_basis``)}.
    yp: (N, T) the profiles less their background. yy: (N,) their squared norms.
    """

    grid: np.ndarray
    width: np.ndarray
    bases: dict
    yp: np.ndarray
    yy: np.ndarray


def _fold_shapes(tw, scale, S, D):
    """The candidate fold profiles of a point found at Hessian scale ``scale``.

    Arguments:
        tw: (T,) sample positions along the normal, px. S, D: (K,) the candidates' sigma
            and the shift (px) of their maximum from its expected place.

    Returns:
        [(K, T) for the lit side along +normal, (K, T) for the lit side along -normal].
    """
    lead = _steger_lead(scale, S)
    # the maximum at D - side * lead from the Steger point, the caustic PEAK_OFFSET * S
    # beyond it toward the dark side
    return [caustic_profile(side * (tw[None, :] - (D - side * (lead + PEAK_OFFSET * S))
                                    [:, None]) / S[:, None]) for side in (1.0, -1.0)]


def _sample_profiles(image, p, n, tw, basis):
    """Profiles of ``image`` at p + tw n (p (M, 2), n (M, 2), tw (T,) px), bilinear, less
    their linear background: (yp (M, T) float64, yy (M,) their squared norms)."""
    q = (p[:, None, :] + tw[None, :, None] * n[:, None, :]).astype(np.float32)
    prof = cv2.remap(image, q[..., 0], q[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT).astype(np.float64)
    yp = prof - (prof @ basis.T) @ basis
    return yp, np.einsum("nt,nt->n", yp, yp)


def _best_fold_fit(yp, yy, h, basis, n_sigma):
    """Fits of profiles by shapes h (n_sigma * n_shift, T), sigma-major: per profile the
    least rss (M,), and the rss over sigma (M, n_sigma) at that fit's shift. A negative
    amplitude counts as rss inf (a caustic is bright)."""
    rss, A = _fit_shapes(yp, yy, h, basis)
    rss = np.where(A > 0, rss, np.inf).reshape(len(yp), n_sigma, -1)
    ks, kd = np.unravel_index(np.argmin(rss.reshape(len(yp), -1), axis=1), rss.shape[1:])
    rows = np.arange(len(yp))
    return rss[rows, ks, kd], rss[rows, :, kd]


def _free_fits(image, p, n, scale, width, sig_grid):
    """Sample each point's profile and fit it, sigma and shift free, with a fold lit on
    either side and with a symmetric Gaussian bump (module docstring, step 4).

    Arguments:
        image: (H, W) float32 luminance. p, n: (N, 2) Steger points and unit normals.
        scale: (N,) Hessian scale of each point, px. width: (N,) its window half-width, px.
        sig_grid: (S,) the sigmas tried, px.

    Returns:
        (profiles, a ``_Profiles``; col (2, N, S), per side (+1, -1) the rss over sigma at
        the best fit's shift; rss_min (2, N), per side the best rss; rss_g (N,), the best
        rss of a Gaussian bump). A fit with a negative amplitude counts as rss inf.
    """
    N = len(p)
    grid = np.linspace(-1.0, 1.0, 33)
    shifts = np.linspace(-0.8, 0.8, 9)  # px: where the maximum may sit around its expected place
    S, D = (z.ravel() for z in np.meshgrid(sig_grid, shifts, indexing="ij"))
    Wg, Dg = (z.ravel() for z in np.meshgrid(np.geomspace(0.5, 4.0, 7), shifts, indexing="ij"))
    col = np.empty((2, N, len(sig_grid)))  # per side: rss over sigma at the best shift
    rss_min = np.empty((2, N))
    rss_g = np.empty(N)
    prof = _Profiles(grid, width, {}, np.empty((N, len(grid))), np.empty(N))
    # the candidate shapes depend on a point only through its scale (window and lead),
    # one of a few: per scale all points share them and the fits are matrix products.
    # Blocks of points keep the (points, candidates) arrays small: large temporaries cost
    # more in fresh memory than in arithmetic on this machine
    order = np.argsort(scale, kind="stable")
    for sc in np.unique(scale):
        group = order[np.searchsorted(scale[order], sc, "left"):
                      np.searchsorted(scale[order], sc, "right")]
        w = width[group[0]]
        tw = grid * w
        prof.bases[w] = basis = _background_basis(tw)
        shapes = _fold_shapes(tw, sc, S, D)
        u = (tw[None, :] - Dg[:, None]) / Wg[:, None]
        gauss = np.exp(-0.5 * u * u)
        for i in range(0, len(group), _CHUNK):
            sel = group[i:i + _CHUNK]
            yp, yy = _sample_profiles(image, p[sel], n[sel], tw, basis)
            prof.yp[sel], prof.yy[sel] = yp, yy
            for k, h in enumerate(shapes):
                rss_min[k, sel], col[k, sel] = _best_fold_fit(yp, yy, h, basis, len(sig_grid))
            rss, A = _fit_shapes(yp, yy, gauss, basis)
            rss_g[sel] = np.where(A > 0, rss, np.inf).min(axis=1)
    return prof, col, rss_min, rss_g


def _lit_side(col, rss_min, sig_grid):
    """Per point the better side of the free fits (``_free_fits``), and its sigma refined by
    a parabola in log sigma through the best shift's column: [rss (N,), side (N,) +1 or -1,
    sigma (N,) px]."""
    N = col.shape[1]
    best = None
    for k, side in enumerate((1.0, -1.0)):
        c = col[k]
        c = np.where(np.isfinite(c), c, np.nanmax(np.where(np.isfinite(c), c, 0)) + 1)
        cand = [rss_min[k], np.full(N, side), np.exp(_parabola_min(c, np.log(sig_grid)))]
        if best is None:
            best = cand
        else:
            better = cand[0] < best[0]
            best = [np.where(better, a, b) for a, b in zip(cand, best)]
    return best


def _polyline_sigma(sigma, line, ok):
    """One width per polyline, the median of its points' sigma where ``ok`` (stable where
    single fits are noisy): (sigma (N,), the polyline's median where it has ok points, the
    point's own elsewhere; count (L,), the ok points of each polyline)."""
    N = len(sigma)
    sig_line = sigma.copy()
    L = int(line.max()) + 1 if N else 0
    ids = np.flatnonzero(ok)
    srt = np.lexsort((sigma[ids], line[ids]))
    vals = sigma[ids][srt]
    count = np.bincount(line[ids], minlength=L)
    start = np.cumsum(count) - count
    has = count > 0
    med = np.zeros(L)
    lo, hi = start + (count - 1) // 2, start + count // 2
    med[has] = (vals[lo[has]] + vals[hi[has]]) / 2
    sig_line[has[line]] = med[line[has[line]]]
    return sig_line, count


def _shift_fits(prof, idx, scale, line, side, sig_line, centre, fine):
    """Fits of the points ``idx`` by the fold profile of width ``sig_line`` on their lit
    side, its maximum at centre + fine (fine (F,) px): (rss (N, F), A (N, F)), 0 in the
    rows not in ``idx``."""
    N = len(scale)
    rss_p = np.zeros((N, len(fine)))
    A_p = np.zeros((N, len(fine)))
    # the shapes depend on (scale, side, sigma): one set per polyline, side and scale,
    # shared by many points, unless the lines are short (then per-point shapes are cheaper)
    scales, scode = np.unique(scale, return_inverse=True)
    key = (line[idx] * len(scales) + scode.ravel()[idx]) * 2 + (side[idx] > 0)
    groups, first, inv = np.unique(key, return_index=True, return_inverse=True)
    grid, width, yp_all, yy_all = prof.grid, prof.width, prof.yp, prof.yy
    if len(groups) <= len(idx) // 8:
        srt = np.argsort(inv.ravel(), kind="stable")
        bounds = np.searchsorted(inv.ravel()[srt], np.arange(len(groups) + 1))
        for j, a, b in zip(idx[first], bounds[:-1], bounds[1:]):
            sel = idx[srt[a:b]]
            w, sd, sg = width[j], side[j], sig_line[j]
            h = caustic_profile(sd * (grid[None, :] * w - (centre[j] + fine)[:, None]) / sg
                                + PEAK_OFFSET)
            rss_p[sel], A_p[sel] = _fit_shapes(yp_all[sel], yy_all[sel], h, prof.bases[w])
    else:
        for w, basis in prof.bases.items():
            sw = idx[width[idx] == w]
            for i in range(0, len(sw), _CHUNK):
                sel = sw[i:i + _CHUNK]
                u = grid[None, None, :] * w - (centre[sel, None, None] + fine[None, :, None])
                u *= side[sel, None, None]
                u /= sig_line[sel, None, None]
                u += PEAK_OFFSET
                rss_p[sel], A_p[sel] = _fit_shapes(yp_all[sel], yy_all[sel],
                                                   caustic_profile(u), basis)
    return rss_p, A_p


def _position_error(rss_p, fine, noise, width):
    """The standard error (N,) px of the fitted positions, from the rss curvature at the
    minimum over the shifts ``fine``: sigma_n^2 / a for rss = a (x - x0)^2 + ..., on the
    profile's ~16 / width samples per px (their noise is shared by neighbouring samples:
    roughly one independent sample per px), times _POSITION_GAIN."""
    N = len(rss_p)
    k = np.clip(np.argmin(rss_p, axis=1), 1, len(fine) - 2)
    rows = np.arange(N)
    curv = (rss_p[rows, k - 1] - 2 * rss_p[rows, k] + rss_p[rows, k + 1]) / (
        2 * (fine[1] - fine[0]) ** 2)
    return _POSITION_GAIN * noise / np.sqrt(np.maximum(curv * 16 / width, 1e-300))


def _fit_profiles(image, p, n, scale, line, noise, options, correct_bias):
    """Lit side, sigma and caustic position along the normal (module docstring, step 4).

    Arguments:
        image: (H, W) float32 luminance the points were found in.
        p: (N, 2) Steger points (u, v), px. n: (N, 2) their unit normals.
        scale: (N,) the Hessian scale that found each point, px (a few distinct values). It
            sets the profile window (half-width 1.5 + 2.5 scale, 3-9 px) and where the
            fits look for the maximum: a fold's Steger point leads the image's maximum by
            ``_steger_lead`` (up to 1.9 px at scale 2.5), so the shift grids are centred
            there, per side and sigma.
        line: (N,) int, the polyline of each point (0 ... L - 1).
        noise: the image's noise std.
        options: the ``RidgeOptions`` (symmetric_ratio, max_position_sigma, min_points:
            points of polylines left with fewer good fits are not refitted; they come
            back not ok, as the polyline is dropped in any case).
        correct_bias: as in ``extract_ridges``.

    Returns:
        (position (N, 2), normal to the lit side (N, 2), sigma (N,), ok (N,) bool).
    """
    N = len(p)
    width = np.clip(1.5 + 2.5 * scale, 3.0, 9.0)
    sig_grid = np.geomspace(0.35, 4.0, 12)  # px
    prof, col, rss_min, rss_g = _free_fits(image, p, n, scale, width, sig_grid)
    rss0, side, sigma = _lit_side(col, rss_min, sig_grid)
    ok = np.isfinite(rss0)
    # a fold is one-sided: where a symmetric bump fits clearly better (the streak beyond a
    # cusp, a glint's flank, a thin bright line that is no caustic) the point is rejected
    ok &= rss0 <= options.symmetric_ratio * rss_g
    sig_line, count = _polyline_sigma(sigma, line, ok)
    ok &= count[line] >= options.min_points
    # refit x0 with sigma fixed, on a fine grid around the maximum's expected place, then a
    # parabola; only where the point is still kept (the others are dropped whatever their fit)
    fine = np.linspace(-1.2, 1.2, 25)
    centre = -side * _steger_lead(scale, sig_line)
    rss_p, A_p = _shift_fits(prof, np.flatnonzero(ok), scale, line, side, sig_line, centre,
                             fine)
    rss_p = np.where(A_p > 0, rss_p, np.inf)
    k = np.argmin(rss_p, axis=1)
    # a minimum at the end of the grid (or none) is not a caustic profile
    fin = np.isfinite(rss_p)
    ok &= fin[np.arange(N), k] & (k > 0) & (k < len(fine) - 1)
    # shifts where the fit needs a negative amplitude count as the row's worst, not as 0
    # (the parabola must not run to them)
    rss_p = np.where(fin, rss_p, np.max(np.where(fin, rss_p, 0.0), axis=1, keepdims=True))
    x_best = -side * PEAK_OFFSET * sig_line + centre + _parabola_min(rss_p, fine)
    err = _position_error(rss_p, fine, noise, width)
    # Under heavy noise every point is less precise: the cap follows the photo's own
    # points (a dim caustic under 4% noise, population scene 2026-28: 82 points kept at
    # 0.4 px, 489 with this cap, benchmarks/bench_noisy_ridges.py; on the clean
    # round-trip renders the median is about 0.1 px or less and the cap stays).
    e = err[ok & np.isfinite(err)]
    cap = max(options.max_position_sigma,
              min(_NOISY_CAP * float(np.median(e)) if len(e) else 0.0, _NOISY_CEILING))
    ok &= err <= cap
    if not correct_bias:
        x_best = x_best + side * PEAK_OFFSET * sig_line  # the fitted profile's maximum
    pos = p + x_best[:, None] * n
    return pos, n * side[:, None], sig_line, ok


class _Pixels(NamedTuple):
    """Ridge pixels of the region worked on, (M,) each: row r and column c (intp), unit
    normal v (M, 2), offset t of the maximum along v (px), index sc of the Hessian scale
    taken, and the signal-to-noise ratio snr at that scale."""

    r: np.ndarray
    c: np.ndarray
    v: np.ndarray
    t: np.ndarray
    sc: np.ndarray
    snr: np.ndarray

    def take(self, idx):
        """The pixels ``idx`` (a bool mask or indices), in its order."""
        return _Pixels(*(a[idx] for a in self))


def _checked_input(image, mask, scales):
    """The image as contiguous float32, the mask as bool (or None), the scales as a tuple
    of floats; ``InputError`` for an image that is not 2-D, a mask of another shape, or
    scales that are not all positive (or none)."""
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
    return img, mask, scales


def _empty_ridges():
    """No ridge points."""
    return Ridges(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0),
                  [], 0.0)


def _work_box(shape, mask, scales):
    """The region worked on, (r0, r1, c0, c1): the bounding box of the mask plus a margin
    for the filters, the whole image without a mask; None for an empty mask."""
    H, W = shape
    if mask is None:
        return 0, H, 0, W
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return None
    m = int(4 * max(scales)) + 10
    return (max(rows[0] - m, 0), min(rows[-1] + m + 1, H),
            max(cols[0] - m, 0), min(cols[-1] + m + 1, W))


def _scale_space(roi, roi_mask, scales, noise, adapt_noise):
    """The noise level and the best-scale Hessian SNR (module docstring, steps 1 and 3a).

    Returns:
        (snr (H, W) float32, the list of ``roi`` blurred at each scale, noise: the given
        or measured noise std, kept above 1e-6 of the maximum, raised by the median SNR
        when ``adapt_noise``).
    """
    if noise is None:
        noise = estimate_noise(roi, roi_mask)
    noise = max(float(noise), 1e-6 * max(float(roi.max()), 1e-12))
    best_snr, _, blurred, sample = _best_scale(roi, roi_mask, scales, noise)
    if adapt_noise:
        # the median SNR over the mask is about 1 for white noise (measured on renders:
        # 0.9-1.0); compression and texture make it several times larger: raise the noise
        # level by that factor (never lower it)
        factor = max(1.0, float(np.median(sample)) / _WHITE_MEDIAN) if sample.size else 1.0
        if factor > 1.0:
            best_snr /= np.float32(factor)
            noise *= factor
    return best_snr, blurred, noise


def _candidate_pixels(best_snr, roi_mask, low):
    """Pixels of the mask, 2 px or more inside the region, whose best-scale SNR exceeds
    ``low``: (r, c) intp in row-major order, or None."""
    border = 2
    cand = cv2.compare(best_snr, low, cv2.CMP_GT)
    cv2.bitwise_and(cand, roi_mask.view(np.uint8), dst=cand)
    cand[:border], cand[-border:], cand[:, :border], cand[:, -border:] = 0, 0, 0, 0
    rc = cv2.findNonZero(cand)  # (u, v) in row-major order, as np.nonzero
    if rc is None or rc.size == 0:
        return None
    rc = rc.reshape(-1, 2)
    return rc[:, 1].astype(np.intp), rc[:, 0].astype(np.intp)


def _strongest_ridge_scale(blurred, r, c, scales, blob_ratio, noise):
    """Steger's test at each candidate pixel and scale (module docstring, step 2): the
    ``_Pixels`` with each one's strongest scale at which it passes (snr -inf where none)."""
    # each candidate takes the strongest scale at which it is a ridge pixel (Steger test),
    # not simply its strongest scale: where two folds lie a few px apart (a narrow wedge,
    # near a cusp) the coarse scale sees one merged ridge between them and its Steger test
    # fails on both folds, while a finer scale resolves them
    best = np.full(len(r), -np.inf)
    sc = np.zeros(len(r), np.intp)
    v, t = np.zeros((len(r), 2)), np.zeros(len(r))
    for i, s in enumerate(scales):
        lam_i, v_i, t_i, ok_i = _steger(blurred[i], r, c, blob_ratio)
        st = np.where(ok_i, -lam_i * s ** 1.5, -np.inf)  # the scale-normalised strength
        up = st > best
        best[up], sc[up], v[up], t[up] = st[up], i, v_i[up], t_i[up]
    # the SNR at the scale taken (as in _best_scale: s^1.5 times the strength in noise units)
    snr = best * np.asarray(scales)[sc] ** 1.5 / (_NOISE_GAIN * noise)
    return _Pixels(r, c, v, t, sc, snr)


def _thresholded(px, options):
    """The pixels above the low threshold and its relative floor: (pixels, the high
    threshold with its floor), or None where none passes ``options.low``."""
    keep = px.snr > options.low
    if not keep.any():
        return None
    px = px.take(keep)
    # relative floors on the thresholds (compression flattens the noise estimate)
    if options.rel_low > 0 or options.rel_high > 0:
        top = float(np.percentile(px.snr, options.rel_percentile))
        low_eff = max(options.low, options.rel_low * top)
        high_eff = max(options.high, options.rel_high * top)
        px = px.take(px.snr > low_eff)
    else:
        high_eff = options.high
    return px, high_eff


def _hysteresis(px, high, shape):
    """The pixels in 8-connected components (of the (H, W) region) that reach ``high``."""
    ridge = np.zeros(shape, np.uint8)
    ridge[px.r, px.c] = 1
    n_lab, labels = cv2.connectedComponents(ridge, connectivity=8)
    strong = np.zeros(n_lab, bool)
    strong[labels[px.r, px.c][px.snr > high]] = True
    strong[0] = False
    return px.take(strong[labels[px.r, px.c]])


def _polyline_order(px, shape, min_points):
    """Link the pixels (in row-major order) into polylines and drop those of fewer than
    ``min_points``: (order (M,), indices into the pixels along each polyline in turn;
    line (M,), the polyline of each, 0 ... L - 1), or None when none is left."""
    ridge = np.zeros(shape, np.uint8)
    ridge[px.r, px.c] = 1
    # (r, c) are in row-major order (np.nonzero, then subsets): their flat ids are sorted
    flat = px.r.astype(np.int64) * shape[1] + px.c
    link = _link(ridge)
    lens = np.array([len(ids) for ids in link], np.int64)
    long = lens >= min_points
    if not long.any():
        return None
    # points in polyline order: each polyline is then a run of consecutive indices
    order = np.searchsorted(flat, np.concatenate([ids for ids, k in zip(link, long) if k]))
    lens = lens[long]
    return order, np.repeat(np.arange(len(lens)), lens)


def _split_and_join(pos, line, ok):
    """Drop the failed fits, split polylines where dropped points leave a jump, join pieces
    whose ends meet: (sel, indices into pos in the new order; lab, their polylines, runs
    labelled 0, 1, ...), or None where no fit is ok."""
    sel = np.flatnonzero(ok)
    if len(sel) == 0:
        return None
    lab = line[sel]
    jump = np.hypot(*np.diff(pos[sel], axis=0).T) > JOIN_GAP
    lab = np.r_[0, np.cumsum((lab[1:] != lab[:-1]) | jump)]
    order, lab = _join(pos[sel], lab)
    return sel[order], lab


def _long_polylines(pts, lab, min_points, min_length):
    """Which polylines (runs of ``lab`` over pts (M, 2), px) have at least ``min_points``
    points and ``min_length`` px of arc length: (keep (L,) bool, count (L,) points)."""
    n_lines = int(lab[-1]) + 1
    count = np.bincount(lab, minlength=n_lines)
    same = lab[1:] == lab[:-1]
    seg = np.hypot(*np.diff(pts, axis=0).T)
    length = np.bincount(lab[1:][same], weights=seg[same], minlength=n_lines)
    start = np.cumsum(count) - count
    near = (count >= min_points) & (np.abs(length - min_length) <= 1e-9 * max(min_length, 1.0))
    for k in np.flatnonzero(near):  # at the threshold: the sum as _arc_length does it
        length[k] = _arc_length(pts[start[k]:start[k] + count[k]])
    return (count >= min_points) & (length >= min_length), count


def extract_ridges(image, mask=None, options=RidgeOptions(), *, correct_bias=True,
                   noise=None):
    """Find the caustic ridges of a linear-luminance image (see the module docstring).

    Arguments:
        image: (H, W) float32 linear luminance (``caustic_fit.photo.image``).
        mask: (H, W) bool, where ridges may lie (inside the outline, less the wall band);
            None for the whole image.
        options: the ``RidgeOptions`` (thresholds, scales, minimum lengths, switches).
        correct_bias: report each point at the fitted caustic rather than at the
            profile's maximum.
        noise: the image's noise std (linear luminance); measured from the image when None.

    Returns:
        A ``Ridges`` (empty where nothing passes the tests: no error).

    Raises:
        InputError: an image that is not 2-D, a mask of another shape, bad scales.
    """
    img, mask, scales = _checked_input(image, mask, options.scales)
    box = _work_box(img.shape, mask, scales)
    if box is None:
        return _empty_ridges()
    r0, r1, c0, c1 = box
    roi = img[r0:r1, c0:c1]
    roi_mask = mask[r0:r1, c0:c1] if mask is not None else np.ones(roi.shape, bool)
    best_snr, blurred, noise = _scale_space(roi, roi_mask, scales, noise, options.adapt_noise)
    cand = _candidate_pixels(best_snr, roi_mask, options.low)
    if cand is None:
        return _empty_ridges()
    px = _strongest_ridge_scale(blurred, *cand, scales, options.blob_ratio, noise)
    kept = _thresholded(px, options)
    if kept is None:
        return _empty_ridges()
    px = _hysteresis(*kept, roi.shape)
    if len(px.r) == 0:
        return _empty_ridges()
    chains = _polyline_order(px, roi.shape, options.min_points)
    if chains is None:
        return _empty_ridges()
    order, line = chains
    px = px.take(order)
    p = np.stack([px.c + px.t * px.v[:, 0], px.r + px.t * px.v[:, 1]], 1).astype(np.float64)
    scale = np.asarray(scales)[px.sc]
    pos, normal, sigma, ok = _fit_profiles(roi, p, px.v, scale, line, noise, options,
                                           correct_bias)
    joined = _split_and_join(pos, line, ok)
    if joined is None:
        return _empty_ridges()
    sel, lab = joined
    keep, count = _long_polylines(pos[sel], lab, options.min_points, options.min_length)
    if not keep.any():
        return _empty_ridges()
    sel = sel[keep[lab]]
    pos = pos[sel] + [c0, r0]
    ends = np.cumsum(count[keep])
    out_lines = [np.arange(a, b) for a, b in zip(ends - count[keep], ends)]
    return Ridges(pos, normal[sel], px.snr[sel], sigma[sel], scale[sel], out_lines,
                  float(noise))


def wall_band_px(ellipse):
    """Width of the band along the outline left out of the ridge mask (the wall, its
    reflections): 3% of the minor semi-axis, at least 5 px.

    Arguments:
        ellipse: the plane's outline, an ``ImageEllipse`` in pixels.

    Returns:
        float, px. Nothing is raised.
    """
    return max(5.0, 0.03 * ellipse.axes[1])
