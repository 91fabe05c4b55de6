"""Render -> ridges -> compare with the true caustics of the sidecar (test helper).

The reference is the renderer's ground truth (``caustic_fit.truth``: the model's caustic
curves in pixels, flagged lit and visible), never the extractor itself.
"""

import cv2
import numpy as np
from scipy.spatial import cKDTree

from caustic_fit.photo.profile import position_bound

EXCLUDE_PX = 5.0  # cusps and crossings: the 1D fold profile does not hold there
HALF_WIDTH = 9  # px: the extractor's widest profile window (photo.ridges._fit_profiles)


def _densify(p, step=0.05):
    """Points along a polyline (m, 2), spaced <= step px (linear between samples)."""
    if len(p) < 2:
        return p, np.zeros(len(p))
    seg = np.diff(p, axis=0)
    L = np.linalg.norm(seg, axis=1)
    k = np.maximum(np.ceil(L / step).astype(int), 1)
    idx = np.repeat(np.arange(len(seg)), k)
    frac = np.concatenate([np.arange(n) / n for n in k])
    q = p[idx] + frac[:, None] * seg[idx]
    arc = np.concatenate([[0], np.cumsum(L)])
    s = arc[idx] + frac * L[idx]
    return np.vstack([q, p[-1:]]), np.concatenate([s, arc[-1:]])


def truth_curves(sidecar, bounces=None):
    """Lit and visible runs of the true caustics, densified.

    Returns:
        list of (bounce n, points (m, 2) px, arc length (m,) px) per lit-visible run.
    """
    runs = []
    for b in sidecar["caustics"]:
        if bounces is not None and b["n"] not in bounces:
            continue
        for seg in b["segments"]:
            p = np.asarray(seg["points_px"], float)
            ok = np.asarray(seg["lit"], bool) & np.asarray(seg["visible"], bool)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
            for i0, i1 in zip(edges[::2], edges[1::2]):
                if i1 - i0 >= 2:
                    q, s = _densify(p[i0:i1])
                    runs.append((b["n"], q, s))
    return runs


def special_points(runs, radius=EXCLUDE_PX):
    """Cusps (the curve turns back) and crossings (another branch within 1 px), px (k, 2)."""
    out = []
    for _, q, _s in runs:
        d = np.diff(q[::20], axis=0)
        if len(d) >= 2:
            cos = np.einsum("ij,ij->i", d[1:], d[:-1]) / np.maximum(
                np.linalg.norm(d[1:], axis=1) * np.linalg.norm(d[:-1], axis=1), 1e-12)
            out.append(q[::20][1:-1][cos < 0])
    allq = np.concatenate([q for _, q, _ in runs]) if runs else np.zeros((0, 2))
    owner = np.concatenate([np.full(len(q), i) for i, (_, q, _) in enumerate(runs)]) if runs else []
    arcs = np.concatenate([s for _, _, s in runs]) if runs else []
    if len(allq):
        tree = cKDTree(allq)
        sub = np.arange(0, len(allq), 10)
        for j, nb in zip(sub, tree.query_ball_point(allq[sub], 1.0)):
            nb = np.asarray(nb)
            other = (owner[nb] != owner[j]) | (np.abs(arcs[nb] - arcs[j]) > 3 * radius)
            if other.any():
                out.append(allq[j:j + 1])
    return np.concatenate(out) if out else np.zeros((0, 2))


def evaluate(points, sidecar, wall_band_px=0.0, bounces=None):
    """Distances of ridge points to the true caustics, and coverage of the first bounce.

    Arguments:
        points: (N, 2) ridge points, px.
        sidecar: the render's truth document.
        wall_band_px: the band along the outline the extractor leaves out; coverage counts
            only the first-bounce length outside it and away from cusps and crossings.

    Returns:
        dict: ``dist`` (N,) px to the nearest lit visible caustic, ``clean`` (N,) bool
        (farther than EXCLUDE_PX from cusps and crossings), ``coverage`` (fraction of the
        eligible first-bounce length with a ridge point within 1 px), ``eligible_px``.
    """
    runs = truth_curves(sidecar, bounces)
    allq = np.concatenate([q for _, q, _ in runs])
    dist = cKDTree(allq).query(points)[0] if len(points) else np.zeros(0)
    special = special_points(runs)
    if len(special) and len(points):
        clean = cKDTree(special).query(points)[0] > EXCLUDE_PX
    else:
        clean = np.ones(len(points), bool)
    # coverage of the first bounce
    e = sidecar["outline"]["plane"]["ellipse"]
    (cu, cv), (a, b), ang = e["center_px"], e["semi_axes_px"], np.radians(e["angle_deg"])
    total = hit = 0.0
    ptree = cKDTree(points) if len(points) else None
    for n, q, s in runs:
        if n != 1:
            continue
        du, dv = q[:, 0] - cu, q[:, 1] - cv
        x = du * np.cos(ang) + dv * np.sin(ang)
        y = -du * np.sin(ang) + dv * np.cos(ang)
        inside = np.hypot(x / max(a - wall_band_px, 1e-9), y / max(b - wall_band_px, 1e-9)) < 1
        far = cKDTree(special).query(q)[0] > EXCLUDE_PX if len(special) else np.ones(len(q), bool)
        elig = inside & far
        ds = np.gradient(s)
        total += ds[elig].sum()
        if ptree is not None:
            near = ptree.query(q)[0] <= 1.0
            hit += ds[elig & near].sum()
    return {"dist": dist, "clean": clean, "coverage": hit / total if total else 0.0,
            "eligible_px": total}


def summary(result):
    """Median and 90th percentile of the clean distances, share of points within 3 px."""
    d, c = result["dist"], result["clean"]
    return {
        "n": int(len(d)), "n_clean": int(c.sum()),
        "median": float(np.median(d[c])) if c.any() else np.inf,
        "p90": float(np.percentile(d[c], 90)) if c.any() else np.inf,
        "within3": float(np.mean(d <= 3.0)) if len(d) else 0.0,
        "coverage": float(result["coverage"]),
    }


def sample(img, p, n, tau):
    """img (H, W) at p + tau n (p, n (M, 2); tau (T,) px), bicubic: (M, T) float64."""
    q = (p[:, None, :] + tau[None, :, None] * n[:, None, :]).astype(np.float32)
    return cv2.remap(img, q[..., 0], q[..., 1], cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_REFLECT).astype(np.float64)


def true_bounds(clean, noisy, sidecar):
    """The true caustic points (M, 2) px (every 10th of ``truth_curves``, 0.5 px apart) and
    the Cramer-Rao bound (M,) px of each one's position (``position_bound``): its own
    noise-free profile, ``clean`` sampled along the true normal 1 px apart over
    +-HALF_WIDTH, the slope by central differences; the noise the local standard
    deviation of ``noisy`` less ``clean`` (both (H, W) linear luminance of the same rays)."""
    pts, nrm = [], []
    for _, q, _ in truth_curves(sidecar):
        t = np.gradient(q, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        pts.append(q[::10])
        nrm.append(np.stack([-t[::10, 1], t[::10, 0]], axis=1))
    p, n = np.concatenate(pts), np.concatenate(nrm)
    tau = np.arange(-HALF_WIDTH, HALF_WIDTH + 1, dtype=np.float64)
    h = 0.25
    f = sample(clean, p, n, tau)
    slope = (sample(clean, p, n, tau + h) - sample(clean, p, n, tau - h)) / (2 * h)
    var = cv2.GaussianBlur((noisy - clean) ** 2, (0, 0), 3.0)
    u = np.clip(np.round(p).astype(int), 0, np.array(clean.shape[::-1]) - 1)
    noise = np.sqrt(var[u[:, 1], u[:, 0]].astype(np.float64))
    return p, position_bound(f, slope, noise)


def errors_in_bounds(points, sidecar, band, clean, noisy):
    """The ridge points' errors (px) away from cusps and crossings (``evaluate``) and the
    same over the bound at their nearest true point (``true_bounds``): (error, z,
    bound) (K,) each."""
    ev = evaluate(points, sidecar, band)
    keep = ev["clean"]
    true_p, bound = true_bounds(clean, noisy, sidecar)
    at = bound[cKDTree(true_p).query(points[keep])[1]]
    return ev["dist"][keep], ev["dist"][keep] / at, at
