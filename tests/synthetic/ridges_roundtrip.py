"""Render -> ridges -> compare with the true caustics of the sidecar (test helper).

The reference is the renderer's ground truth (``caustic_fit.truth``: the model's caustic
curves in pixels, flagged lit and visible), never the extractor itself.
"""

import numpy as np
from scipy.spatial import cKDTree

EXCLUDE_PX = 5.0  # cusps and crossings: the 1D fold profile does not hold there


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
