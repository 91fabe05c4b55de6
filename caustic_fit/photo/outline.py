"""The outline of the caustic plane in a photo: an ellipse found among the image's edges.

The caustic plane (the cup floor or the liquid surface) meets the wall along a closed
curve; its image is (close to) an ellipse. ``find_outline`` finds it robustly:

1. Canny edges of the (square-root compressed, lightly blurred) luminance on a copy
   reduced to at most ``WORK_PX`` px, with their gradient directions and the connected
   edge chains they belong to. Canny's high threshold is the larger of the gradient's
   92nd percentile and 6 times its median (the noise's scale where most of the image is
   flat: on a noisy render the percentile alone lets through so many noise edges that
   the outline is lost among them).
2. Sequential RANSAC of ellipses: exact conics through 5 edge points, scored by angular
   coverage (the share of 72 sectors of the ellipse that hold an inlier edge: an outline
   is long, a glint or a shadow arc is short); inliers are edge points within ``tol`` px
   (Sampson distance) whose gradient is within 30 degrees of the ellipse's normal. Two
   thirds of the 5-point samples come from one or two connected edge chains (an outline
   is a few long chains; 5 points from all edges rarely all land on it, caustic curves
   and shadows being edges too), the rest from all edges, and each long chain adds its
   least-squares ellipse. The best ellipse is refitted to its inliers, removed, and the
   search repeated.
3. Choice among the candidates, without mistaking the rim for the plane: the rim is the
   largest well-covered ellipse that has the band's other edge, a candidate of the same
   centre and shape 85-99% of its size (``_band_edges``; without one, the largest
   well-covered ellipse). The band matters: the cup's shadow on the table is a larger
   well-covered ellipse than the rim and would otherwise be taken for it. The plane's
   outline is the smallest candidate of the same shape (axis ratio within 0.08) whose
   centre is displaced from the rim's only along the rim's minor axis and by at most
   0.03 a + 2.5 a sin(tilt) (the image of the same wall curve lower down;
   sin(tilt) = sqrt(1 - (b/a)^2) for a circular cavity, so a top-down view allows none).
   In a top-down orthographic view the plane's outline is the inner edge of the rim band.
4. Subpixel refinement on the full image: along 720 normals the strongest gradient within
   a few px, a parabola through it, and a least-squares ellipse with outlier rejection.

Where the pick is a caustic's bright arc (``bright_arc``: the profile peaks above both
sides) the outline may be a seam the candidates never hold: a mirror ring's floor meets
its wall along a 1-2 px dark line, lost in the reduced copy. ``seam_below_rim`` then
searches the rim's shape scaled and moved along its minor axis on the full image, and
``refine(..., seam=True)`` follows the line's darkest point instead of a gradient.

The map from pixels to the cavity frame is in ``caustic_fit.photo.plane``.

Accuracy: ``refine`` finds an exactly antialiased edge without bias (a blurred step's
steepest point is the edge itself in linear light). A render's floor edge is not
antialiased like a camera's (floor pixels by the wall miss the rim's share of their
light, rim pixels are shaded at their centre), which moves the edge by F / (6 (F - rim))
px toward the darker side (F the floor's radiance there). The accuracy on renders is
measured by benchmarks/bench_outline.py (docs/benchmarks.md).

Angles of image ellipses follow OpenCV: ``angle_deg`` is the direction of the major axis
``a``, measured from +u toward +v. Failure: ``find_outlines`` raises ``RunError`` when no
outline is found (the command's exit 1); the other searches return None (or no
candidates) where they find nothing. A malformed ``--outline`` is ``InputError`` from
``caustic_fit.photo.ellipse.parse_outline``.
"""

import math

import cv2
import numpy as np

from caustic_fit.errors import OutlineNotFound
from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.plane import circle_poses

__all__ = ["NO_OUTLINE", "SECTORS", "WORK_PX", "across_edges", "batch_coverage",
           "blurred_profiles", "bright_arc", "choose_plane", "edge_points", "ellipse_params",
           "find_outline", "find_outlines", "inner_band_edge", "normal_edges",
           "ransac_candidates", "refine", "seam_below_rim", "seen_all_round", "seen_apart",
           "two_edges"]

WORK_PX = 800  # the longest side of the copy the RANSAC search runs on
SECTORS = 72
NO_OUTLINE = "no outline of a cup floor or liquid surface found ({}); give it by hand"


def edge_points(lum, sigma=1.5, noise_k=6.0):
    """Canny edges of a luminance image: (k, 2) pixel coords, (k, 2) unit gradients and
    (k,) labels of the connected edge chains (8-connected) they belong to.

    Canny's high threshold is the larger of the 92nd percentile of the gradient magnitude
    and ``noise_k`` times its median: where most of the image is flat (a render, a dark
    background) the median is the noise's (Rayleigh median 1.18 sigma per component), and
    the percentile alone would let thousands of noise edges through.
    """
    g = np.sqrt(np.clip(lum / max(float(np.percentile(lum, 99.5)), 1e-12), 0, 1))
    g = cv2.GaussianBlur((g * 255).astype(np.float32), (0, 0), sigma)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = cv2.magnitude(gx, gy)
    p92, med = np.percentile(mag, [92, 50])
    hi = max(float(p92), noise_k * float(med), 1e-3)
    edges = cv2.Canny(gx.astype(np.int16), gy.astype(np.int16), 0.4 * hi, hi, L2gradient=True)
    _, labels = cv2.connectedComponents(edges, connectivity=8)
    r, c = np.nonzero(edges)
    m = mag[r, c][:, None]
    return (np.stack([c, r], 1).astype(np.float64), np.stack([gx[r, c], gy[r, c]], 1) / m,
            labels[r, c])


def _support(ell, pts, grad, tol):
    """Inlier mask of edge points for an ellipse, and its angular coverage in [0, 1]."""
    x, y = ell.local(pts)
    a, b = ell.axes
    f = (x / a) ** 2 + (y / b) ** 2 - 1
    gxn, gyn = 2 * x / a ** 2, 2 * y / b ** 2
    gn = np.hypot(gxn, gyn)
    dist = np.abs(f) / np.maximum(gn, 1e-12)  # Sampson (first-order geometric) distance
    t = math.radians(ell.angle_deg)
    nu = (gxn * math.cos(t) - gyn * math.sin(t)) / np.maximum(gn, 1e-12)
    nv = (gxn * math.sin(t) + gyn * math.cos(t)) / np.maximum(gn, 1e-12)
    aligned = np.abs(nu * grad[:, 0] + nv * grad[:, 1]) > 0.866
    inl = (dist < tol) & aligned
    sec = ((np.arctan2(y[inl] / b, x[inl] / a) + np.pi) / (2 * np.pi) * SECTORS).astype(int)
    return inl, len(np.unique(np.clip(sec, 0, SECTORS - 1))) / SECTORS


def _batch_ellipses(q):
    """Exact conics through 5 points each, q (K, 5, 2) -> arrays (u0, v0, a, b, t) (K,),
    NaN where the conic is no real ellipse."""
    x, y = q[..., 0], q[..., 1]
    D = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], -1)
    C = np.linalg.svd(D)[2][:, -1]  # (K, 6)
    A, B, Cc, Dd, E, F = C.T
    den = B * B - 4 * A * Cc
    with np.errstate(all="ignore"):
        u0 = (2 * Cc * Dd - B * E) / den
        v0 = (2 * A * E - B * Dd) / den
        val = A * u0 * u0 + B * u0 * v0 + Cc * v0 * v0 + Dd * u0 + E * v0 + F
        tr, det = A + Cc, A * Cc - B * B / 4
        disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
        w1, w2 = tr / 2 - disc, tr / 2 + disc  # eigenvalues, w1 <= w2
        a = np.sqrt(-val / w1)  # the smaller |eigenvalue| gives the major axis when val < 0
        b = np.sqrt(-val / w2)
        swap = np.abs(w1) > np.abs(w2)
        a, b = np.where(swap, b, a), np.where(swap, a, b)
        wa = np.where(swap, w2, w1)  # eigenvalue of the major axis
        t = np.arctan2(wa - A, B / 2)  # eigenvector (B/2, wa - A)
        bad = (den >= 0) | ~np.isfinite(a) | ~np.isfinite(b)
    return [np.where(bad, np.nan, z) for z in (u0, v0, a, b, t)]


def batch_coverage(params, pts, grad, tol, density):
    """Saturated coverage of K ellipses by edge points: sum over 72 sectors of
    min(count, cap) / (72 cap), cap the count a fully supported sector would hold.

    Arguments:
        params: (u0, v0, a, b, t) arrays (K,) of the ellipses (``_batch_ellipses``).
        pts: (P, 2) edge points, px. grad: (P, 2) their unit gradients.
        tol: inlier distance, px (Sampson).
        density: edge points per edge pixel in ``pts`` (the share scored of a subsample,
            1 for all edges): it sets cap, the points a fully supported sector holds.

    Returns:
        (K,) coverage in [0, 1].
    """
    u0, v0, a, b, t = (z[:, None] for z in params)
    c, s = np.cos(t), np.sin(t)
    # a float32 pass without roots or divisions finds the few (ellipse, point) pairs that
    # can be inliers (a margin far above its rounding); the exact tests run on those only
    f32 = np.float32
    du = pts[None, :, 0].astype(f32) - u0.astype(f32)
    dv = pts[None, :, 1].astype(f32) - v0.astype(f32)
    c32, s32 = c.astype(f32), s.astype(f32)
    x, y = du * c32 + dv * s32, dv * c32 - du * s32
    xa, yb = x * (1 / a ** 2).astype(f32), y * (1 / b ** 2).astype(f32)
    f = x * xa + y * yb - 1
    near = f * f < (xa * xa + yb * yb) * f32(4 * (tol * 1.01 + 1e-3) ** 2)
    k, j = np.nonzero(near)
    a, b, c, s = a[k, 0], b[k, 0], c[k, 0], s[k, 0]
    du, dv = pts[j, 0] - u0[k, 0], pts[j, 1] - v0[k, 0]
    x, y = du * c + dv * s, -du * s + dv * c
    gx, gy = 2 * x / a ** 2, 2 * y / b ** 2
    gn = np.maximum(np.hypot(gx, gy), 1e-12)
    dist = np.abs((x / a) ** 2 + (y / b) ** 2 - 1) / gn  # Sampson distance
    nu, nv = (gx * c - gy * s) / gn, (gx * s + gy * c) / gn
    inl = (dist < tol) & (np.abs(nu * grad[j, 0] + nv * grad[j, 1]) > 0.866)
    sec = ((np.arctan2(y[inl] / b[inl], x[inl] / a[inl]) + np.pi)
           * (SECTORS / (2 * np.pi))).astype(np.int64)
    sec = np.clip(sec, 0, SECTORS - 1) + SECTORS * k[inl]
    counts = np.bincount(sec, minlength=SECTORS * len(u0)).reshape(len(u0), SECTORS)
    # edge density: points per px of perimeter in the subsample
    a, b = params[2], params[3]
    per = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
    cap = np.maximum(per / SECTORS * density, 1.0)
    return np.minimum(counts, cap[:, None]).sum(1) / (SECTORS * cap)


def _chain_samples(lab, rng, n, min_size=30):
    """Indices (n, 5) of 5 edge points each from one connected edge chain (drawn with
    probability proportional to its size) or, for a third of them, 3 + 2 from two chains:
    an outline is one or a few long chains, which 5 points drawn from all edges would
    rarely all land on. None when no chain has ``min_size`` points."""
    order = np.argsort(lab, kind="stable")
    keys, start, size = np.unique(lab[order], return_index=True, return_counts=True)
    long = size >= min_size
    if not long.any():
        return None
    start, size = start[long], size[long]
    p = size / size.sum()
    c1 = rng.choice(len(size), n, p=p)
    c2 = np.where(np.arange(n) < n // 3, rng.choice(len(size), n, p=p), c1)
    comp = np.concatenate([np.repeat(c1[:, None], 3, 1), np.repeat(c2[:, None], 2, 1)], 1)
    k = start[comp] + (rng.random((n, 5)) * size[comp]).astype(np.int64)
    return order[k]


def _chain_fits(pts, lab, min_size=60):
    """Parameters (u0, v0, a, b, t) of least-squares ellipses of each long edge chain."""
    order = np.argsort(lab, kind="stable")
    _, start, size = np.unique(lab[order], return_index=True, return_counts=True)
    out = []
    for s, m in zip(start, size):
        if m < min_size:
            continue
        (cu, cv), (w, h), ang = cv2.fitEllipse(pts[order[s:s + m]].astype(np.float32))
        if not (np.isfinite(w) and np.isfinite(h)) or min(w, h) <= 0:
            continue
        out.append(ImageEllipse.from_cv(((cu, cv), (w, h), ang)))
    return ellipse_params(out) if out else None


def ellipse_params(ells):
    """The arrays (u0, v0, a, b, t) (K,) of K ``ImageEllipse``s (t in rad), as
    ``batch_coverage`` takes them."""
    return [np.array(z, float) for z in zip(*[
        (e.center[0], e.center[1], e.axes[0], e.axes[1], math.radians(e.angle_deg))
        for e in ells])]


def ransac_candidates(lum, rng=None, iterations=600, tol=1.0, rounds=5, min_coverage=0.25,
                      edges=None):
    """Sequential RANSAC ellipses of a (reduced) image's edges (module docstring, step 2).

    Arguments:
        lum: (H, W) float32 linear luminance (the reduced copy of ``find_outlines``).
        rng: a ``numpy.random.Generator``; None for one seeded with 0 (repeatable).
        iterations: ellipses tried per round (5-point samples and chain fits).
        tol: inlier distance, px (Sampson); the search scores at 2 tol.
        rounds: at most this many candidates.
        min_coverage: stop when the round's best ellipse covers less of its sectors.
        edges: ``edge_points(lum)`` where the caller has them already, else None.

    Returns:
        list of (``ImageEllipse`` in pixels of ``lum``, coverage in [0, 1]), one per round
        in the order found (each the best of its round, its inliers removed before the
        next). Fewer than ``rounds``, possibly none, where the edges run out or the
        coverage falls below ``min_coverage``: nothing is raised.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    pts, grad, lab = edge_points(lum) if edges is None else edges
    H, W = lum.shape
    out = []
    for _ in range(rounds):
        if len(pts) < 20:
            break
        # score on a subsample: the coverage needs a couple of thousand points, not all
        sub = rng.choice(len(pts), min(len(pts), 2000), replace=False)
        sp, sg = pts[sub], grad[sub]
        density = len(sub) / len(pts)  # subsampled edge points per edge pixel
        n_chain = (2 * iterations) // 3
        idx = _chain_samples(lab, rng, n_chain)
        n_free = iterations - (0 if idx is None else n_chain)
        free = rng.integers(0, len(pts), (n_free, 5))
        idx = free if idx is None else np.concatenate([idx, free])
        params = _batch_ellipses(pts[idx])
        fits = _chain_fits(pts, lab)
        if fits is not None:
            params = [np.concatenate([z, f]) for z, f in zip(params, fits)]
        u0, v0, a, b, t = params
        with np.errstate(invalid="ignore"):
            ok = ((b > 0.05 * min(H, W)) & (a < 0.9 * max(H, W)) & (b / a > 0.2)
                  & (u0 >= 0) & (u0 < W) & (v0 >= 0) & (v0 < H))
        if not ok.any():
            break
        params = [z[ok] for z in params]
        score = np.concatenate([batch_coverage([z[i:i + 100] for z in params], sp, sg, 2 * tol,
                                             density)
                                for i in range(0, len(params[0]), 100)])
        k = int(np.argmax(score))
        best = ImageEllipse.make((params[0][k], params[1][k]), (params[2][k], params[3][k]),
                                 math.degrees(params[4][k]))
        # refit to the inliers, tightening onto one edge (a rim has two, close together)
        for tl in (2 * tol, tol, tol):
            inl, _ = _support(best, pts, grad, tl)
            if inl.sum() < 6:
                break
            fit = ImageEllipse.from_cv(cv2.fitEllipse(pts[inl].astype(np.float32)))
            if not (np.all(np.isfinite(fit.axes)) and fit.axes[1] > 1.0):
                break  # collinear inliers: keep the last ellipse
            best = fit
        _, cov = _support(best, pts, grad, tol)
        if cov < min_coverage:
            break
        out.append((best, cov))
        x, y = best.local(pts)
        near = np.abs(np.hypot(x / best.axes[0], y / best.axes[1]) - 1) * best.axes[1] < 2 * tol
        pts, grad, lab = pts[~near], grad[~near], lab[~near]
    return out


def _band_edges(outer, inner):
    """Whether two ellipses are the outer and inner edges of a rim band: nearly the same
    centre (within 3% of the major axis), shape (axis ratios within 0.05) and angle, the
    inner 85-99% of the outer's size (a rim a few percent of the radius wide)."""
    if inner is outer:
        return False
    a, b = outer.axes
    size = math.sqrt(inner.axes[0] * inner.axes[1] / (a * b))
    off = math.hypot(inner.center[0] - outer.center[0], inner.center[1] - outer.center[1])
    turn = abs((inner.angle_deg - outer.angle_deg + 90) % 180 - 90)
    return (0.85 <= size < 0.99 and off <= 0.03 * a
            and abs(inner.axes[1] / inner.axes[0] - b / a) <= 0.05
            and (turn <= 10 or b / a > 0.95))


def _gap_inside(rim, pts):
    """(P,) how far each point lies inside the ``rim`` ellipse, px (Sampson; < 0 outside)."""
    x, y = rim.local(pts)
    a, b = rim.axes
    f = (x / a) ** 2 + (y / b) ** 2 - 1
    return -f / np.maximum(np.hypot(2 * x / a ** 2, 2 * y / b ** 2), 1e-12)


def seen_apart(ell, rim, pts, grad, tol=1.0, share=0.25):
    """Whether a candidate for the plane's outline inside ``rim`` is seen by edges of its
    own, not the rim's.

    The image of the wall's curve lower down is seen where it lies inside the rim, and
    farthest inside on its visible side (the far side in an oblique view; all round, the
    same gap, for a rim band's inner edge); where it meets the rim it is hidden behind the
    near wall. So the median gap to the rim at its inlier edges is a fair share of its
    largest gap. An ellipse whose edges lie where it touches the rim (a partial fit to
    the rim's own edge of a wall that is no ellipse, through a glint or two) is not.

    Arguments:
        ell, rim: ``ImageEllipse``s. pts, grad: (P, 2) edge points and unit gradients
            (``edge_points``) of the image the candidates came from. tol: inlier
            distance, px. share: the least median gap, as a fraction of the largest.

    Returns:
        bool.
    """
    inl, _ = _support(ell, pts, grad, tol)
    if inl.sum() < 6:
        return False
    largest = float(_gap_inside(rim, ell.points(360)[0]).max())
    return largest > 0 and float(np.median(_gap_inside(rim, pts[inl]))) >= share * largest


def choose_plane(cands, cavity_aspect=1.0, edges=None):
    """The plane's outline and the rim among RANSAC candidates (module docstring, step 3).

    Arguments:
        cands: list of (``ImageEllipse``, coverage) (``ransac_candidates``).
        cavity_aspect: minor / major axis of the cavity's footprint (1 for a circle): it
            sets the rim's tilt, and with it how far the plane's outline may lie off the
            rim's centre.
        edges: (pts, grad) of ``edge_points`` on the candidates' image, or None: with
            them a candidate must be seen apart from the rim (``seen_apart``).

    Returns:
        (plane, rim) ``ImageEllipse``s, the same one when no smaller candidate fits (a
        top-down view); (None, None) without candidates.
    """
    if not cands:
        return None, None
    good = [(e, c) for e, c in cands if c >= 0.5] or cands
    area = lambda e: e.axes[0] * e.axes[1]  # noqa: E731
    banded = [e for e, _ in good if any(_band_edges(e, f) for f, c in cands if c >= 0.3)]
    rim = max(banded or [e for e, _ in good], key=area)
    a, b = rim.axes
    sin_tilt = math.sqrt(max(0.0, 1 - min(1.0, (b / a) / cavity_aspect) ** 2))
    t = math.radians(rim.angle_deg + 90)  # the rim's minor-axis direction
    pick = rim
    for e, cov in cands:
        if e is rim or cov < 0.3:
            continue
        size = math.sqrt(e.axes[0] * e.axes[1] / (a * b))
        if not 0.45 <= size < 1.0 or abs(e.axes[1] / e.axes[0] - b / a) > 0.08:
            continue
        du, dv = e.center[0] - rim.center[0], e.center[1] - rim.center[1]
        off = math.hypot(du, dv)
        if off > 0.03 * a + 2.5 * a * sin_tilt:
            continue
        if off > 0.03 * a and abs(du * math.cos(t) + dv * math.sin(t)) < 0.9 * off:
            continue  # displaced, but not along the minor axis: no image of the same curve
        if edges is not None and not seen_apart(e, rim, *edges):
            continue
        if e.axes[0] * e.axes[1] < pick.axes[0] * pick.axes[1]:
            pick = e
    return pick, rim


def blurred_profiles(lum, q, sigma, block_px=48.0):
    """Cubic samples of ``lum`` blurred by a Gaussian of ``sigma`` px at points q.

    The same values as blurring the whole image (OpenCV's default border) and sampling it
    with ``cv2.remap`` (BORDER_REFLECT), but only crops around runs of consecutive rows of
    q are blurred: on a 12 MP photo the outline's samples touch a few percent of it.

    Arguments:
        lum: (H, W) float32 image. q: (n, T, 2) sample points (u, v), px, each row a short
            segment, consecutive rows close together (normals along a curve).
        block_px: about how far (px) the first points of a run of rows may spread.

    Returns:
        (n, T) float32 samples.
    """
    H, W = lum.shape
    q32 = q.astype(np.float32)
    n = len(q32)
    r = (int(round(sigma * 8 + 1)) | 1) // 2  # OpenCV's kernel radius for float images
    m = r + 4  # the blur's reach and the cubic kernel's 4 x 4 support
    spread = np.linalg.norm(np.diff(q32[:, 0], axis=0), axis=1).mean() if n > 1 else 1.0
    run = int(np.clip(block_px / max(spread, 1e-6), 1, n))
    out = np.empty(q32.shape[:2], np.float32)
    for i in range(0, n, run):
        g = q32[i:i + run]
        lo, hi = g.reshape(-1, 2).min(0), g.reshape(-1, 2).max(0)
        box = []
        for lo_, hi_, size in ((lo[0], hi[0], W), (lo[1], hi[1], H)):
            a, b = int(np.floor(lo_)) - m, int(np.ceil(hi_)) + m + 1
            # beyond the image the samples are reflected: the crop must reach the image's
            # edge there and cover the reflected positions
            if lo_ < m:
                a, b = 0, max(b, int(np.ceil(-lo_)) + m + 1)
            if hi_ > size - 1 - m:
                a, b = min(a, int(np.floor(2 * size - 1 - hi_)) - m), size
            box.append((max(a, 0), min(b, size)))
        (x0, x1), (y0, y1) = box
        crop = cv2.GaussianBlur(np.ascontiguousarray(lum[y0:y1, x0:x1]), (0, 0), sigma)
        out[i:i + run] = cv2.remap(crop, g[..., 0] - np.float32(x0), g[..., 1] - np.float32(y0),
                                   cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return out


def inner_band_edge(lum, rim, smallest=0.85, largest=0.985, n=360):
    """The rim band's inner edge as a scaled copy of ``rim`` (same centre, shape and angle),
    or None where no such edge shows.

    In a top-down view the floor's outline is the inner edge of the band the rim's top
    makes; where the floor is nearly as bright as the rim that edge is too weak for the
    RANSAC candidates and the rim's outer edge alone is found. This scans the scales
    ``smallest`` .. ``largest`` of the rim in half-pixel steps and takes the one where the
    median over ``n`` directions of the radial brightness change is largest: the median
    ignores caustics that cross the scan in a few directions, while an edge all round
    raises it everywhere. It counts as an edge when that median is at least 4 times the
    median over all scales (a flat band gives about 1).

    Arguments:
        lum: (H, W) float32 luminance. rim: the rim's ``ImageEllipse`` in its pixels.
        smallest, largest: the range of scales scanned, fractions of the rim's size.
        n: directions sampled.

    Returns:
        ``ImageEllipse`` (to pixel accuracy; ``refine`` it), or None where no scale has
        an edge (no error).
    """
    a = rim.axes[0]
    scales = np.arange(smallest, largest, 0.5 / a)
    ring = np.stack([rim.scaled(k).points(n)[0] for k in scales], 1)
    change = np.abs(np.diff(blurred_profiles(lum, ring, 1.0), axis=1))  # (n, T - 1)
    score = np.median(change, axis=0)
    best = int(np.argmax(score))
    if score[best] < 4 * np.median(score):
        return None
    k = (scales[best] + scales[best + 1]) / 2
    return rim.scaled(k)


def bright_arc(lum, ell, n=360, ratio=1.2):
    """Whether an ellipse runs along a bright curve (a caustic's arc) rather than an edge.

    An outline is a step (floor and wall differ in brightness) or a thin dark seam; a
    caustic is a bright ridge, darker on both sides. The median over ``n`` normals of the
    profile (blurred 1 px) is taken at the ellipse (its largest value within 1.5 px) and
    4% of the major axis (at least 4 px) either side (a caustic is no ellipse: its arc
    wanders from the candidate by several px); it is a bright arc when the middle exceeds
    ``ratio`` times both sides. A rim band narrower than that is one too: callers leave
    out the band's inner edge (``_band_edges``).

    Arguments:
        lum: (H, W) float32 luminance. ell: ``ImageEllipse`` in its pixels.
        n: normals sampled. ratio: how much brighter the middle must be than both sides.

    Returns:
        bool. Nothing is raised.
    """
    h = max(4.0, 0.04 * ell.axes[0])
    p, nrm = ell.points(n)
    t = np.concatenate([[-h], np.arange(-1.5, 1.51, 0.25), [h]])
    prof = np.median(blurred_profiles(np.asarray(lum, np.float32),
                                       p[:, None, :] + t[None, :, None] * nrm[:, None, :], 1.0), 0)
    return bool(prof[1:-1].max() > ratio * max(prof[0], prof[-1]))


def seam_below_rim(lum, rim, smallest=0.5, largest=0.99, max_shift=0.3, n=180):
    """The plane's outline as a thin dark seam: the rim's shape scaled and moved along its
    minor axis, or None where no seam shows.

    In a multi-bounce render of a mirror ring the floor meets the wall along a dark line
    1-2 px wide rather than a step; its image is the rim's shape lower down: scaled
    (farther) and displaced along the rim's minor axis (the tilt).
    The dark-line response is the black top-hat of the luminance (a 7 px closing minus the
    image, over the closing), sampled at ``n`` points of every ellipse of scale
    ``smallest`` .. ``largest`` and shift up to ``max_shift`` a along the minor axis, both in
    1 px steps; the score is the median over the points (a seam round most of the wall
    raises it, a caustic crossing in a few places does not). A seam counts where the best
    score is at least 0.01 and twice the top-hat's 75th percentile inside the rim (its
    level from noise and texture), and lies inside the scan, not on its border: on photos
    without a seam the best fails one or the other (tests/test_outline.py). The scan is
    hundreds of thousands of ellipses on a large image (it grows with the rim's size
    squared), paid only where ``find_outlines`` calls it.

    Arguments:
        lum: (H, W) float32 luminance. rim: the rim's ``ImageEllipse`` in its pixels.
        smallest, largest: the range of scales scanned, fractions of the rim's size.
        max_shift: the largest shift along the minor axis, a fraction of the major
            semi-axis a.
        n: points sampled on each ellipse.

    Returns:
        ``ImageEllipse`` to a pixel or two (``refine(..., seam=True)`` it), or None where
        no seam shows (no error).
    """
    g = cv2.GaussianBlur(np.asarray(lum, np.float32), (0, 0), 0.7)
    close = cv2.morphologyEx(g, cv2.MORPH_CLOSE,
                             cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    hat = (close - g) / np.maximum(close, max(1e-3 * float(close.max()), 1e-12))
    H, W = hat.shape
    a = rim.axes[0]
    t = math.radians(rim.angle_deg)
    minor = np.array([-math.sin(t), math.cos(t)])
    scales = np.arange(smallest, largest, 1.0 / a)
    shifts = np.arange(-max_shift * a, max_shift * a + 0.5, 1.0)
    score = np.empty((len(scales), len(shifts)), np.float32)
    for i, k in enumerate(scales):
        q = rim.scaled(k).points(n)[0][None] + shifts[:, None, None] * minor
        u, v = q[..., 0], q[..., 1]
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        vals = hat[np.clip(np.rint(v), 0, H - 1).astype(int),
                   np.clip(np.rint(u), 0, W - 1).astype(int)]
        score[i] = np.median(np.where(inside, vals, 0), axis=1)
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    level = float(np.percentile(hat[rim.mask(hat.shape)], 75))
    border = i in (0, len(scales) - 1) or j in (0, len(shifts) - 1)
    if border or not score[i, j] >= max(0.01, 2 * level):
        return None
    return rim.scaled(scales[i], shifts[j])


def normal_edges(lum, p, nrm, half, seam=False, polarity=0):
    """The edge along each normal of a curve: the strongest gradient (or darkest seam)
    within ``half`` px, to a quarter px and a parabola.

    Arguments:
        lum: (H, W) float32 linear luminance. p: (n, 2) curve points, px. nrm: (n, 2) unit
            normals there. half: half-length of the search (px).
        seam: find the deepest relative dip below both sides 2 px away instead.
        polarity: +1 (-1): only edges that brighten (darken) along the normals; 0: both.

    Returns:
        (n, 2) edge points, px, and (n,) bool: whether each normal holds a clear one (not
        at the search's end, and at least a quarter of the median strength). Nothing
        is raised.
    """
    n = len(p)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    # linear light: the blurred step's steepest point is the edge itself (a compressed
    # image would move it toward the dark side)
    step = 0.25
    t = np.arange(-half, half + step / 2, step)
    q = p[:, None, :] + t[None, :, None] * nrm[:, None, :]
    # A 1 px blur: on a dim floor edge (interior-04's far side, 0.02 of full scale) the
    # steepest point of a 0.7 px blur wandered with the noise (centre 0.30 px off against
    # 0.09 px; bench_outline); a blurred step's steepest point stays where it was.
    prof = blurred_profiles(np.asarray(lum, np.float32), q, 1.0)
    if seam:
        w = int(round(2.0 / step))
        pad = np.pad(prof, ((0, 0), (w, w)), mode="edge")
        # below both sides (beside a step the mean of the two would make a dip), relative
        # to them: a seam is as deep on the dim side of the floor as on the bright one
        side = np.maximum(np.minimum(pad[:, :-2 * w], pad[:, 2 * w:]),
                          max(1e-3 * float(np.abs(prof).max()), 1e-12))
        d = (side - prof) / side
    else:
        d = np.gradient(prof, step, axis=1)
        d = np.maximum(polarity * d, 0.0) if polarity else np.abs(d)
    k = np.clip(np.argmax(d, axis=1), 1, len(t) - 2)
    rows = np.arange(n)
    a_, b_, c_ = d[rows, k - 1], d[rows, k], d[rows, k + 1]
    den = a_ - 2 * b_ + c_
    frac = np.where(den < 0, 0.5 * (a_ - c_) / np.where(den < 0, den, -1), 0.0)
    off = t[k] + np.clip(frac, -1, 1) * step
    if seam:
        # where the seam is hidden (behind the near wall) the deepest dip is noise, a few
        # percent against 10-40% on the seam: keep the dips of the deepest quarter's scale
        strong = (b_ > 0) & (b_ > 0.5 * np.percentile(b_, 75))
    else:
        strong = b_ > 0.25 * np.median(b_[b_ > 0]) if np.any(b_ > 0) else np.zeros(n, bool)
    pts = p + off[:, None] * nrm
    keep = strong & (k > 1) & (k < len(t) - 2)
    return pts, keep


def across_edges(lum, pts, nrm, reach):
    """(P,) how much brighter the image is ``reach`` px outside each edge point ``pts``
    (P, 2) than as far inside, along its unit normal ``nrm`` (P, 2), blurred 1 px: the
    sign is the edge's polarity."""
    q = pts[:, None, :] + np.array([-reach, reach])[None, :, None] * nrm[:, None, :]
    return np.diff(blurred_profiles(np.asarray(lum, np.float32), q, 1.0), axis=1)[:, 0]


def refine(lum, ell, half_px=None, n=720, seam=False):
    """Subpixel outline: strongest gradient (or darkest seam) along ``n`` normals, then a
    robust ellipse fit.

    Arguments:
        lum: (H, W) float32 luminance. ell: the starting ``ImageEllipse``.
        half_px: half-length of the search along each normal (px); None for 1.2% of the
            major semi-axis, at least 3 px.
        n: normals sampled.
        seam: the outline is a thin dark line, not a step: the deepest relative dip below
            both sides of the profile 2 px away, instead of the strongest gradient.

    Returns:
        The refined ``ImageEllipse``; the last good fit (``ell`` itself at first) when
        too few normals give an edge, rather than an error.
    """
    half = half_px or max(3.0, 0.012 * ell.axes[0])
    pts, keep = normal_edges(lum, *ell.points(n), half, seam=seam)
    return _robust_fit(pts[keep], ell)[0]


def _signed_gap(ell, pts):
    """(P,) how far each point lies outside ``ell``, px (as ``refine`` measures it)."""
    return (ell.gauge(pts) - 1) * ell.axes[1]


def _robust_fit(pts, start, rounds=3):
    """An ellipse fitted to ``pts`` (P, 2), three times, leaving out those beyond 3
    robust sigmas (at least 0.3 px) of the last fit: (ellipse, the points' robust
    scatter about it, px); ``start`` where fewer than 20 points are left."""
    cur, keep = start, np.ones(len(pts), bool)
    for _ in range(rounds):
        if keep.sum() < 20:
            break
        cur = ImageEllipse.from_cv(cv2.fitEllipseDirect(pts[keep].astype(np.float32)))
        res = _signed_gap(cur, pts)
        mad = 1.4826 * np.median(np.abs(res[keep])) + 1e-3
        keep = np.abs(res) < max(3 * mad, 0.3)
    return cur, 1.4826 * float(np.median(np.abs(_signed_gap(cur, pts))))


def _low_harmonics(phi):
    """(len(phi), 5) the Fourier basis of orders 0-2 at angles ``phi``: what an ellipse's
    five parameters absorb of a near-round outline's radial offsets."""
    return np.stack([np.ones_like(phi), np.cos(phi), np.sin(phi), np.cos(2 * phi),
                     np.sin(2 * phi)], 1)


def _best_arc(phi, r, step):
    """The arc whose indicator, less its orders 0-2, best explains the offsets ``r`` at
    angles ``phi`` (B,), times a width: (lo, hi, width, explained share of r's variance)
    over arc ends every ``step`` rad, or None."""
    basis = _low_harmonics(phi)
    project = basis @ np.linalg.pinv(basis)
    r = r - project @ r
    total = float(r @ r)
    ends = np.arange(-np.pi, np.pi, step)
    lo, hi = np.meshgrid(ends, ends, indexing="ij")
    pick = hi > lo
    lo, hi = lo[pick], hi[pick]
    arc = ((phi[None] >= lo[:, None]) & (phi[None] < hi[:, None])).astype(float)
    share = arc.mean(1)
    arc = arc - arc @ project.T  # what the ellipse leaves of each arc's step
    norm = np.einsum("ij,ij->i", arc, arc)
    width = arc @ r / np.maximum(norm, 1e-12)
    gain = width * (arc @ r)
    gain[(share < TWO_EDGE_SHARE) | (share > 1 - TWO_EDGE_SHARE)] = -np.inf
    k = int(np.argmax(gain))
    if total <= 0 or not np.isfinite(gain[k]):
        return None
    return float(lo[k]), float(hi[k]), float(width[k]), float(gain[k] / total)


# A rim band's two edges are told apart from one curve where the step of one arc explains
# at least TWO_EDGE_EXPLAINED of the edges' radial offsets beyond the ellipse's own five
# parameters, each arc holds at least TWO_EDGE_SHARE of the circumference, and the step is
# 1.5 px to 10% of the axis, at least 6 of its own sigmas; arc ends every ARC_STEP_DEG.
TWO_EDGE_EXPLAINED, TWO_EDGE_SHARE, ARC_STEP_DEG = 0.6, 0.15, 2.5


def two_edges(lum, ell, n=720, bins=144):
    """The floor's outline where its edge runs along the rim band's inner edge on one arc
    and along its outer edge on the rest, or ``ell`` itself.

    A rim whose top is lit as brightly as the floor shows no inner edge there, only its
    outer one against the table; where the floor lies in the rim's shadow, the inner edge
    is the strong one. The light decides which: the rim's shadow meets the wall at two
    points, so the two kinds of edge hold two arcs. One ellipse through both is a band's
    width wrong in places (population 24680-0001: 1.2-2 px in the axes, 1.6 px in the
    centre, turned 3.6 deg; a lamp outside fitted 11 sigmas off). The edges along ``n``
    normals (``refine``'s: the strongest gradient within 1.2% of the major axis) are
    fitted with one ellipse, their radial offsets from it binned by angle (``bins``; a
    bin's median), and the arc whose step of constant width best explains the offsets
    beyond what the ellipse absorbs is found (``_best_arc``: linear in the width). Where
    it explains enough (``TWO_EDGE_EXPLAINED``) and the step is wide and sure enough, the
    edges of the arc whose offsets are the larger are moved in by the width and the
    ellipse is fitted again: the band's inner edge. The two arcs' edges must turn
    opposite ways (the inner one brightening into the lit rim, the outer one darkening
    into the cup's shadow, or the reverse); a caustic's line along the wall makes a step
    whose edges turn alike. Only ``refine``'s edges are used: a band much wider than its
    window (over about 4 px at a 3 px window) is corrected only part of the way, or left
    alone.

    Arguments:
        lum: (H, W) float32 linear luminance. ell: the refined outline, ``ImageEllipse``.
        n: normals sampled. bins: angular bins of the offsets.

    Returns:
        ``ImageEllipse``. Nothing is raised.
    """
    a = ell.axes[0]
    p, nrm = ell.points(n)
    pts, keep = normal_edges(lum, p, nrm, max(3.0, 0.012 * a))  # ``refine``'s edges
    pts, nrm = pts[keep], nrm[keep]
    if len(pts) < 40:
        return ell
    one, _ = _robust_fit(pts, ell)
    gap = _signed_gap(one, pts)
    phi = np.arctan2(*(pts - np.asarray(one.center)).T[::-1])
    which = np.clip(((phi + np.pi) / (2 * np.pi) * bins).astype(int), 0, bins - 1)
    held = np.bincount(which, minlength=bins)
    full = held >= 2
    if full.sum() < 0.8 * bins:
        return ell
    centres = -np.pi + (np.arange(bins) + 0.5) * 2 * np.pi / bins
    # a bin's median: a caustic or a glint takes a few normals, not the bin
    med = np.array([np.median(gap[which == k]) if full[k] else 0.0 for k in range(bins)])
    found = _best_arc(centres[full], med[full], math.radians(ARC_STEP_DEG))
    if found is None:
        return ell
    lo, hi, width, explained = found
    spread = 1.4826 * np.median(np.abs(gap - med[which]))  # the edges' own scatter
    sigma = spread / math.sqrt(len(pts) / 4)  # of a step over a quarter of the points
    if not (explained >= TWO_EDGE_EXPLAINED and 1.5 <= abs(width) <= 0.1 * a
            and abs(width) >= 6 * sigma):
        return ell
    arc = (phi >= lo) & (phi < hi)
    outer = arc if width > 0 else ~arc
    # Where the rim's shadow darkens the floor the inner edge brightens outwards; where
    # the rim's top is lit like the floor the outer edge meets the cup's shadow on the
    # table and darkens. A step whose two arcs' edges turn the same way is something
    # else: a caustic's bright line along the wall, its outer flank darkening like the
    # floor's edge beyond it (a reviewer's drawn scenes: 1-2.5 px off made 1.6-4 px).
    turn = np.sign(across_edges(lum, pts, nrm, 1.0))
    if np.median(turn[outer]) * np.median(turn[~outer]) >= 0:
        return ell
    return _robust_fit(pts - (outer * abs(width))[:, None] * nrm, one)[0]


def find_outline(lum, cavity_aspect=1.0, rng=None, rounds=8):
    """Find the caustic plane's outline in a luminance image (``find_outlines``' first).

    Arguments and failure as in ``find_outlines``.

    Returns:
        The plane's outline, an ``ImageEllipse`` in pixels of ``lum`` (subpixel).
    """
    return find_outlines(lum, cavity_aspect, rng, rounds)[0]


def find_outlines(lum, cavity_aspect=1.0, rng=None, rounds=8):
    """Find the caustic plane's outline, and the rim, in a luminance image (module docstring).

    Arguments:
        lum: (H, W) float32 linear luminance.
        cavity_aspect: minor / major axis of the cavity's footprint (1 for a circle).
        rng: a ``numpy.random.Generator`` for the RANSAC search; None for a seeded one.
        rounds: RANSAC rounds (candidate ellipses). On a real photo the rim, its outer
            edge, the table and shadows may all come before the plane's outline, so
            ``ransac_candidates``' 5 rounds are too few.

    Returns:
        (plane, rim): ``ImageEllipse``s in pixels of ``lum``; the plane's outline refined
        to subpixel accuracy, the rim as RANSAC found it on the reduced copy (good to a
        pixel or two: enough to choose between ``circle_poses``), None when the plane's
        outline is the rim band's inner edge itself (a top-down view).

    Raises:
        RunError: no ellipse with enough edge support (no cup in the photo).
    """
    H, W = lum.shape
    f = min(1.0, WORK_PX / max(H, W))
    small = cv2.resize(lum, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1 else lum
    edges = edge_points(small)
    cands = ransac_candidates(small, rng=rng, rounds=rounds, edges=edges)
    pick, rim = choose_plane(cands, cavity_aspect, edges[:2])
    # a caustic's bright arc may pass for the plane's outline in an oblique view; the
    # inner edge of a narrow bright rim band looks the same to ``bright_arc``
    suspect = pick is not None and pick is not rim and not _band_edges(rim, pick)
    if pick is not None and pick is rim:
        pick = inner_band_edge(small, rim) or rim
    if pick is None:
        raise OutlineNotFound(NO_OUTLINE.format("no ellipse has edges along 30% of its length"))
    if f < 1:
        full = lambda e: ImageEllipse.make(  # noqa: E731
            ((e.center[0] + 0.5) / f - 0.5, (e.center[1] + 0.5) / f - 0.5),
            (e.axes[0] / f, e.axes[1] / f), e.angle_deg)
        pick, rim = full(pick), full(rim)
    seam = suspect and bright_arc(lum, pick)
    if seam:
        # the outline may be a seam the edge candidates never hold (a 1-2 px dark line
        # vanishes in the reduced copy)
        pick = seam_below_rim(lum, rim)
        if pick is None:
            raise OutlineNotFound(NO_OUTLINE.format("the candidate inside the rim is a "
                                             "caustic's bright arc"))
    plane = refine(lum, refine(lum, pick, half_px=max(3.0, 2.5 / f), seam=seam), seam=seam)
    if not seam and rim == pick:
        # a top-down view whose floor's edge is the rim band's inner edge where it shows,
        # its outer one elsewhere (a view with a rim found apart from the floor's edge may
        # be oblique: the band there is the far wall, of no constant width)
        plane = two_edges(lum, plane)
    return plane, (None if rim == pick else rim)


def seen_all_round(lum, ellipse, K, radius, tol=1.5, min_support=0.5, n=360):
    """Whether the edges show ``ellipse`` along the part that, were it the floor's outline
    in an oblique view, the near wall would hide: then it is not the floor but the rim
    (or another circle seen whole).

    Seen from above at a tilt, a floor point at the foot of the wall is hidden where the
    camera lies beyond the wall from it (its sight line leaves the cavity through the
    wall right away): the near half of the floor's edge, whatever the wall's height. The
    rim is seen all round. For each of the circle's two poses (``circle_poses``) the
    near half is found; the ellipse is seen all round when, for both, at least
    ``min_support`` of that half has an edge pixel within ``tol`` px.

    Arguments:
        lum: (H, W) float32 luminance (undistorted). ellipse: ``ImageEllipse``, px.
        K: (3, 3) intrinsics. radius: the circle's radius (length units).

    Returns:
        bool.
    """
    K = np.asarray(K, float)
    pts, _, _ = edge_points(lum)
    H, W = lum.shape
    edge = np.full((H, W), 255, np.uint8)
    ij = np.round(pts).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    edge[ij[ok, 1], ij[ok, 0]] = 0
    far = cv2.distanceTransform(edge, cv2.DIST_L2, 3)
    uv = ellipse.points(n)[0]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    supported = inside & (far[v, u] <= tol)
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(len(uv))]).T).T
    support = []
    for up, centre in circle_poses(ellipse, K, radius):
        up = up if np.dot(-centre, up) > 0 else -up  # towards the camera
        P = rays * (np.dot(centre, up) / (rays @ up))[:, None]
        out = P - centre  # from the axis to the edge point, in the plane
        to_camera = -P - np.outer(-P @ up, up)  # its horizontal part
        near = np.sum(to_camera * out, axis=1) > 0
        support.append(supported[near].mean() if near.any() else 0.0)
    return bool(support) and min(support) >= min_support
