"""The known wall curve laid onto a top-down photo's edges: the map of a wall that is no
ellipse; and the outline traced with a free shape, for a wall to be fitted.

An ellipse fitted to the outline of a lobed (Fourier) wall cannot follow the lobes: one
of its axes comes out a few percent off, which ``plane.plane_map`` turns into a stretch
of the plane, and it cannot see how the lobes are turned (benchmarks/
bench_fourier_outline.py). ``register_wall`` finds instead the similarity (one scale, a
turn, a shift: a top-down view with square pixels) that lays the wall's own curve onto
the outline's edges:

1. Coarse to fine: the wall's curve, from the found ellipse's centre and mean size,
   every 2 degrees of turn and over a grid of shifts and sizes (the luminance blurred by
   3%, then 1%, of the size, so that the grid cannot fall between edges), scored by the
   median over the curve of the gradient across it. A median asks for an edge along at
   least half the curve: a caustic's arc, however bright, is not as long. The
   ellipse's centre may be several px off a lobed wall's (scene 2026-17: 7 px of 142).
2. At the best shift, the sizes 0.90-1.08: every maximum of the score (at least a
   quarter of the best) is an edge of the wall's shape, the floor's edge or the rim
   band's outer edge (the same curve a rim's width larger). Each is refined from its
   six best turns: along 720 normals of the mapped curve the edge of the score's
   polarity (``outline.normal_edges``, as ``outline.refine`` does for an ellipse), and
   Gauss-Newton on the four parameters of the edges' distances along the normals, the
   edges beyond 3 robust sigmas left out, four times with the search's half-length 1.2%
   of the size, then 3 px. A curve is held where at least half of its normals have an
   edge within 1.5 px.
3. The best-held curve fixes the turn and the centre; at them the sizes are scanned and
   refined again, and the innermost held curve is the floor's edge.

Where the wall's shape is what is to be found (fit-cavity of a lobed wall) there is no
curve to lay: ``trace_outline`` fits the outline's radius about the ellipse's centre as a
Fourier series to the edges along its normals instead, and ``pipeline.cavity.traced_wall``
turns the curve into a Fourier wall (its support function's orders) for the joint fit's
start.

Failure: ``register_wall`` returns None when no placement of the curve has an edge along
it above 3 times the gradient's noise (its robust sigma over the image), or when no
curve is held (the caller refuses the photo); ``trace_outline`` returns None when fewer
than half its normals hold an edge.
"""

import dataclasses
import math

import cv2
import jax.numpy as jnp
import numpy as np

from caustic_fit.photo.outline import across_edges, normal_edges
from caustic_fit.photo.plane import PlaneMap, footprint_ellipse

__all__ = ["Registration", "register_wall", "trace_outline"]

_F = np.diag([1.0, -1.0])  # cavity (x, y up) -> pixels (u, v down)
_TURNS = np.radians(np.arange(0.0, 360.0, 2.0))
_SIZES = np.arange(0.9, 1.0801, 0.005)  # of the mean circle's: the rim band's edges
# The coarse to fine search of the shift and size: the blur, the shifts (each way) and
# the sizes, all relative to the size
_LEVELS = ((0.03, np.arange(-0.09, 0.0901, 0.03), (0.95, 1.0, 1.05)),
           (0.01, np.arange(-0.03, 0.0301, 0.01), (0.98, 1.0, 1.02)))
_SAMPLES = 360  # curve samples of the coarse search
_NORMALS = 720  # normals of the refinement
_SIZES_APART = 3  # steps of _SIZES between two edges at least
_HELD = 0.5  # a curve's share of normals with an edge within _CAP_PX, at least
_WEAKEST = 0.25  # a size's score against the best's, to count as an edge
_STARTS = 6  # the best turns of the grid refined
_APART = math.radians(10.0)  # how far apart they are at least
_CONTRAST = 3.0  # the best curve's edge over the gradient's noise, at least
_CAP_PX = 1.5  # px: an edge this near the curve holds it; farther ones cost this much
_PLACEMENTS = 3  # distinct placements of the curve refined


@dataclasses.dataclass(frozen=True)
class Registration:
    """The wall's curve laid onto a photo.

    Attributes:
        plane_map: the similarity ``PlaneMap`` (kind "affine") from the cavity frame to
            pixels.
        support: share of the normals that hold an edge within 3 robust sigmas.
        rms_px: rms distance of those edges from the mapped curve, px.
        curve: (n, 2) the mapped wall curve, px (closed, in order).
    """

    plane_map: PlaneMap
    support: float
    rms_px: float
    curve: np.ndarray

    def mask(self, shape, shrink_px=0.0):
        """(H, W) bool: inside the mapped curve, farther than ``shrink_px`` from it."""
        out = np.zeros(shape, np.uint8)
        cv2.fillPoly(out, [np.round(self.curve * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
        if shrink_px > 0:
            out = (cv2.distanceTransform(out, cv2.DIST_L2, 5) > shrink_px).astype(np.uint8)
        return out.view(bool)


def _similarity(scale, turn, shift):
    L = scale * _F @ np.array([[math.cos(turn), -math.sin(turn)],
                               [math.sin(turn), math.cos(turn)]])
    H = np.eye(3)
    H[:2, :2], H[:2, 2] = L, shift
    return H


def _placed(x, n, scale, turn, shift):
    """The curve x (N, 2) and its unit normals n (N, 2) under the similarity, px."""
    L = _similarity(scale, turn, shift)[:2, :2]
    return x @ L.T + shift, n @ (L / scale).T


def _across(lum, sigma):
    """Gradient images (gx, gy) of ``lum`` blurred by ``sigma`` px."""
    g = cv2.GaussianBlur(np.asarray(lum, np.float32), (0, 0), sigma)
    return cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)


def _scores(grad, x, n, scales, shifts, turns=_TURNS):
    """(C, T) median over the curve of the gradient across it (signed: + brighter
    outside) for each (scale, shift) of C and each of T ``turns`` (radians)."""
    c, s = np.cos(turns), np.sin(turns)
    FR = _F @ np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (T, 2, 2)
    xr = np.einsum("tij,nj->tni", FR, x)  # (T, N, 2) turned curve, unit scale
    nr = np.einsum("tij,nj->tni", FR, n)
    scales, shifts = np.asarray(scales, float), np.asarray(shifts, float)
    out = []
    # cv2.remap takes maps of fewer than 2^15 rows: the placements go in batches
    batch = max(1, 32000 // len(turns))
    for i in range(0, len(scales), batch):
        k = (scales[i:i + batch, None, None, None] * xr[None]
             + shifts[i:i + batch, None, None, :]).astype(np.float32)
        u, v = k[..., 0].reshape(-1, x.shape[0]), k[..., 1].reshape(-1, x.shape[0])
        mu, mv = (cv2.remap(g, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                  .reshape(k.shape[:3]) for g in grad)
        out.append(np.median(mu * nr[None, ..., 0] + mv * nr[None, ..., 1], axis=2))
    return np.concatenate(out)


def _size_peaks(score):
    """Indices, smallest first, of a (C,) score's maxima (each the highest within
    ``_SIZES_APART`` steps) that reach ``_WEAKEST`` of its largest."""
    pad = np.pad(score, _SIZES_APART, constant_values=-np.inf)
    near = np.stack([pad[k:k + len(score)] for k in range(2 * _SIZES_APART + 1)])
    return np.flatnonzero((score >= near.max(axis=0)) & (score >= _WEAKEST * score.max()))


def _best_turns(row):
    """The ``_STARTS`` highest maxima of a (T,) circular score over the turns, each the
    highest within ``_APART`` radians."""
    width = int(round(_APART / (_TURNS[1] - _TURNS[0])))
    near = np.stack([np.roll(row, k) for k in range(-width, width + 1)])
    peaks = np.flatnonzero(row >= near.max(axis=0))
    return [float(_TURNS[t]) for t in sorted(peaks, key=lambda t: -row[t])[:_STARTS]]


def _refine(lum, x, n, scale, turn, shift, halves, polarity):
    """Gauss-Newton from one start (module docstring, step 2), the edges searched within
    each of ``halves`` px in turn: (scale, turn, shift, keep, residuals px), or None when
    fewer than half of the normals hold an edge."""
    for half in halves:
        curve, nrm = _placed(x, n, scale, turn, shift)
        q, found = normal_edges(lum, curve, nrm, half, polarity=polarity)
        keep = found
        for _ in range(6):
            if keep.sum() < 0.5 * len(x):
                return None
            L = _similarity(scale, turn, shift)[:2, :2]
            FRx = x @ L.T  # s F R x
            FRJx = x @ (L @ np.array([[0.0, -1.0], [1.0, 0.0]])).T
            res = np.einsum("ni,ni->n", nrm, FRx + shift - q)
            J = np.stack([nrm[:, 0], nrm[:, 1], np.einsum("ni,ni->n", nrm, FRx),
                          np.einsum("ni,ni->n", nrm, FRJx)], 1)
            step = np.linalg.lstsq(J[keep], -res[keep], rcond=None)[0]
            shift = shift + step[:2]
            scale *= math.exp(step[2])
            turn += step[3]
            curve, nrm = _placed(x, n, scale, turn, shift)
            res = np.einsum("ni,ni->n", nrm, curve - q)
            mad = 1.4826 * np.median(np.abs(res[keep])) + 1e-3
            keep = found & (np.abs(res) < max(3 * mad, 0.3))
            if np.abs(step).max() < 1e-6:
                break
    if keep.sum() < 0.5 * len(x):
        return None
    return scale, turn, shift, keep, res


def _cost(f):
    """A refined fit's mean squared edge distance, a normal without an edge near the
    curve counted at the cap."""
    return np.mean(np.where(f[3], np.minimum(f[4] ** 2, _CAP_PX ** 2), _CAP_PX ** 2))


def _distinct_placements(combos, score, apart):
    """The ``_PLACEMENTS`` best (scale, centre) of ``combos`` by ``score`` (C,), best
    first, none of one scale within ``apart`` px of a better one's centre."""
    out = []
    for j in np.argsort(-score):
        s, c = combos[j]
        if all(s != t or np.hypot(*(c - d)) > apart for t, d in out):
            out.append(combos[j])
        if len(out) == _PLACEMENTS:
            break
    return out


def _edge_fits(lum, x, n, scale, centre, signed, size):
    """The refined fits (``_refine``) of each edge of the wall's shape about one
    placement: for each maximum of ``signed`` (the sizes' scores by turn, (len(_SIZES),
    T)), the best of its best turns."""
    fits = []
    for i in _size_peaks(np.abs(signed).max(axis=1)):
        polarity = int(np.sign(signed[i][np.argmax(np.abs(signed[i]))]))
        starts = [_refine(lum, x, n, scale * _SIZES[i], t, centre,
                          (max(3.0, 0.012 * size), 3.0, 3.0, 3.0), polarity)
                  for t in _best_turns(np.abs(signed[i]))]
        starts = [f for f in starts if f is not None]
        if starts:
            fits.append(min(starts, key=_cost))
    return fits


def register_wall(lum, wall, ellipse):
    """The similarity map that lays ``wall``'s curve onto the edges of a top-down photo.

    Arguments:
        lum: (H, W) float32 linear luminance.
        wall: the cavity (an ``AbstractWall``), its curve in the cavity frame (length
            units).
        ellipse: the outline's ``ImageEllipse`` (``outline.find_outlines`` or by hand):
            where to start, its centre and mean size.

    Returns:
        ``Registration``, or None (module docstring: no edge of the wall's shape).
    """
    cx, cy, *_ = footprint_ellipse(wall)
    radius = float(wall.mean_radius())

    def curve(samples):
        theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
        return (np.asarray(wall.point(jnp.asarray(theta)), float) - (cx, cy),
                np.stack([np.cos(theta), np.sin(theta)], 1))

    (x, n), (xf, nf) = curve(_SAMPLES), curve(_NORMALS)
    scale = math.sqrt(ellipse.axes[0] * ellipse.axes[1]) / radius
    centre = np.asarray(ellipse.center, float)
    size = scale * radius
    # The found ellipse's centre and size may be several percent off a lobed wall's
    # (scene 2026-17: 7 px of 142), enough to spoil the turn's grid: the turns are
    # searched over shifts and sizes too, coarse to fine. The median score can rank a
    # wrong placement first where part of the edge turns polarity (a lit floor under a
    # rim's shadow, scene 7777-6: 10 px off, the true one fifth), so the fine level keeps
    # ``_PLACEMENTS`` distinct placements, and the refinement's edges choose among them.
    placements = [(scale, centre)]
    for blur, shift_grid, sizes in _LEVELS:
        grad = _across(lum, max(1.0, blur * size))
        g = size * shift_grid
        shifts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        combos = [(s * k, c + d) for s, c in placements for k in sizes for d in shifts]
        score = np.abs(_scores(grad, x, n, [c[0] for c in combos], [c[1] for c in combos]))
        placements = _distinct_placements(combos, score.max(axis=1), 2.5 * (g[1] - g[0]))
    grad = _across(lum, max(1.0, 0.01 * size))
    noise = 1.4826 * np.median(np.abs(grad[0] - np.median(grad[0])))
    fits, contrast = [], 0.0
    for scale, centre in placements:
        signed = _scores(grad, x, n, scale * _SIZES, np.broadcast_to(centre, (len(_SIZES), 2)))
        contrast = max(contrast, float(np.abs(signed).max()))
        fits += _edge_fits(lum, xf, nf, scale, centre, signed, size)
    # An edge along the curve stands far above the gradient's noise (10-90 times on the
    # renders of tests/test_register.py and the population's lobed walls; a noise image
    # gives 0.3-0.6).
    if not contrast > _CONTRAST * noise:
        return None
    share = lambda f: float(np.mean(f[3] & (np.abs(f[4]) <= _CAP_PX)))  # noqa: E731
    if not fits or max(map(share, fits)) < _HELD:
        return None
    # The best-held curve fixes the turn and the centre; at them, each edge of the wall's
    # shape again, and the innermost that the edges hold along half its length.
    best = max(fits, key=share)
    scale, turn, centre = best[0], best[1], best[2]
    signed = _scores(grad, x, n, scale * _SIZES, np.broadcast_to(centre, (len(_SIZES), 2)),
                     turns=np.array([turn]))[:, 0]
    fits = [best]
    for i in _size_peaks(np.abs(signed)):
        f = _refine(lum, xf, nf, scale * _SIZES[i], turn, centre, (3.0, 3.0, 3.0),
                    int(np.sign(signed[i])))
        if f is not None:
            fits.append(f)
    scale, turn, shift, keep, res = min((f for f in fits if share(f) >= _HELD),
                                        key=lambda f: f[0])
    H = _similarity(scale, turn, shift - _similarity(scale, turn, 0.0)[:2, :2] @ (cx, cy))
    return Registration(PlaneMap(H, "affine"), float(keep.mean()),
                        float(np.sqrt(np.mean(res[keep] ** 2))),
                        _placed(xf, nf, scale, turn, shift)[0])


# The outline traced with a free shape (``trace_outline``): the search's half-lengths, as
# fractions of the mean radius (wide first: an ellipse fitted to part of a lobed wall's
# outline strays from the rest by several percent of the radius), and the edges beyond
# this many robust sigmas of a fit left out of the next.
_TRACE_HALVES = (0.05, 0.03, 0.015, 0.012, 0.012)
_TRACE_SIGMAS = 3.0
_PROBE_PX = 3.0  # the nearest search for the start's polarity (``_start_polarity``)


def _start_polarity(lum, p, nrm, probes):
    """The outline's polarity at the start curve (p, nrm): +1 brighter outside, -1 darker,
    0 none. Along the normals the strongest edge within each half-length of ``probes`` in
    turn, until two thirds of the normals that hold one agree on its sign: the nearest
    first, for a rim band's other edge, within a wide search, has the opposite sign; a
    wider one where the start is farther off than the nearest (noise then has no sign)."""
    for probe in probes:
        near, held = normal_edges(lum, p, nrm, probe)
        if held.mean() < _HELD:
            continue
        brighter = np.mean(across_edges(lum, near[held], nrm[held], 2.0) > 0)
        if max(brighter, 1 - brighter) >= 2 / 3:
            return 1 if brighter > 0.5 else -1
    return 0


def _radius_basis(phi, order):
    """(N, 2 order + 1) the Fourier basis 1, cos k phi, sin k phi (k = 1..order)."""
    k = np.arange(1, order + 1)
    return np.concatenate([np.ones((len(phi), 1)), np.cos(np.outer(phi, k)),
                           np.sin(np.outer(phi, k))], 1)


def trace_outline(lum, ellipse, order, n=_NORMALS, halves=_TRACE_HALVES):
    """The outline of a top-down photo as a closed curve of free shape: its radius about
    the ellipse's centre a Fourier series of ``order``, laid onto the image's edges.

    An ellipse cannot follow a lobed wall's outline, and where the wall's shape is what
    is wanted (fit-cavity) there is no known curve to register (``register_wall``). From
    ``ellipse``, along ``n`` normals of the current curve, the edge within a half-length
    of ``halves`` (fractions of the mean radius, wide to narrow; ``outline.normal_edges``),
    and the radius's series fitted to the edges by least squares, the edges beyond 3
    robust sigmas of the fit left out, three times per half-length. The edges keep the
    polarity the outline has at the start (``_start_polarity``).

    Arguments:
        lum: (H, W) float32 linear luminance. ellipse: the outline's ``ImageEllipse``
            (``outline.find_outlines`` or by hand). order: the series' order (twice the
            wall's Fourier order follows its support's lobes to second order).

    Returns:
        (n, 2) points of the closed curve, px, in order of angle about the ellipse's
        centre; None where fewer than half the normals hold an edge (nothing raised).
    """
    c = np.asarray(ellipse.center, float)
    phi = np.linspace(-np.pi, np.pi, n, endpoint=False)
    d = np.stack([np.cos(phi), np.sin(phi)], 1)
    x, y = ellipse.local(c + d)  # the ellipse's radius along each direction
    r = 1.0 / np.hypot(x / ellipse.axes[0], y / ellipse.axes[1])
    basis = _radius_basis(phi, order)
    coef = np.linalg.lstsq(basis, r, rcond=None)[0]
    size = float(np.sqrt(ellipse.axes[0] * ellipse.axes[1]))
    k = np.arange(1, order + 1)
    polarity = 0
    for half in halves:
        r = basis @ coef
        dr = (np.sin(np.outer(phi, k)) * -k) @ coef[1:order + 1] \
            + (np.cos(np.outer(phi, k)) * k) @ coef[order + 1:]
        p = c + r[:, None] * d
        tangent = dr[:, None] * d + r[:, None] * np.stack([-d[:, 1], d[:, 0]], 1)
        nrm = np.stack([tangent[:, 1], -tangent[:, 0]], 1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        if polarity == 0:
            polarity = _start_polarity(lum, p, nrm, (_PROBE_PX, half * size))
            if polarity == 0:
                return None
        pts, found = normal_edges(lum, p, nrm, half * size, polarity=polarity)
        if found.mean() < _HELD:
            return None
        q = pts - c
        rad, ang = np.hypot(q[:, 0], q[:, 1]), np.arctan2(q[:, 1], q[:, 0])
        B = _radius_basis(ang, order)
        keep = found
        for _ in range(3):
            coef = np.linalg.lstsq(B[keep], rad[keep], rcond=None)[0]
            res = rad - B @ coef
            mad = 1.4826 * np.median(np.abs(res[keep])) + 1e-3
            keep = found & (np.abs(res) < max(_TRACE_SIGMAS * mad, 0.3))
    return c + (basis @ coef)[:, None] * d
