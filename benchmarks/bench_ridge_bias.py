"""Benchmark: what the ridge extraction's bias correction leaves, per bounce order.

Renders the 18 round-trip scenes of model/scenes/roundtrip/, runs estimate-source on
each, and measures the ridge points' signed distances to the model caustic of the *true*
light in the outline's frame (no frame correction: the fitted one is fitted to the
fitted light; the outline's own error, 0.03 px in its centre and 0.04% in its axes by
bench_outline.py, is small beside what is measured here):
the median over each order's points (those within 0.1 mm, not outliers) is that order's
systematic offset, in px. Its rms over the (scene, order) pairs is the sigma the
pipelines give ``[extraction] bias_sigma_px`` (``SourceFitOptions.ridge_bias``).

Per scene it also prints the fit's cost at the fitted and at the true light (the fitted
frame kept: which one the data prefer), and the largest difference between the fit's
point distances and a brute force's (the model curve at the fit sampled at 400,000
first-hit angles, nearest sample; exact to its spacing), over the points within 0.1 mm
of it.
Usage: python benchmarks/bench_ridge_bias.py
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

import caustic_fit
from caustic_fit import pipeline, specs
from caustic_fit.fit.residuals import distances, nearest_orders, residuals
from caustic_fit.optics.caustic import caustics
from caustic_fit.pipeline import roundtrip

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def order_offsets(row, pf):
    """{order: (points, median signed distance px)} at the true light."""
    prob, par, t = pf.fit.problem, pf.fit.params, row["truth"]
    zero = jnp.zeros(())
    true = eqx.tree_at(lambda p: (p.from_angle, p.inverse_distance, p.shift, p.rotation,
                                  p.log_scale), par,
                       (jnp.asarray(math.radians(t["from_deg"])),
                        jnp.asarray(t["inverse_distance"]), jnp.zeros(2), zero, zero))
    d = np.asarray(distances(true, prob)[0])
    k = np.asarray(nearest_orders(true, prob))
    real = np.asarray(prob.weight) > 0
    out = {}
    for order in range(1, prob.bounces + 1):
        sel = real & (k == order) & (np.abs(d) < 0.1)
        if sel.sum() >= 30:
            out[order] = (int(sel.sum()), float(np.median(d[sel])) * row["px_per_mm"])
    return out


def _true_light(pf, t):
    return eqx.tree_at(lambda p: (p.from_angle, p.inverse_distance), pf.fit.params,
                       (jnp.asarray(math.radians(t["from_deg"])),
                        jnp.asarray(t["inverse_distance"])))


def costs_and_distance_check(row, pf):
    """(cost at the fit, cost at the true light with the fitted frame, and over the real
    points within 0.1 mm of the brute force's curve: max |the fit's distance - the brute
    force's| (mm), how many differ by more than 0.01 mm, how many there are)."""
    prob, par = pf.fit.problem, pf.fit.params
    cost = [float(jnp.sum(residuals(p, prob) ** 2)) for p in (par, _true_light(pf, row["truth"]))]
    host = lambda tree: jax.tree.map(  # noqa: E731
        lambda a: np.asarray(a) if eqx.is_array(a) else a, tree)
    theta = np.linspace(-np.pi, np.pi, 400_001)[:-1]
    dense = caustics(host(prob.wall), host(par.source(prob.wall)), theta, prob.bounces)
    pts = np.asarray(par.to_data_frame(jnp.asarray(np.asarray(dense.points)), prob.frame_free))
    drawn = np.asarray(dense.drawn)
    tree = cKDTree(np.concatenate([pts[k][drawn[k]] for k in range(prob.bounces)]))
    real = np.asarray(prob.weight) > 0
    brute, _ = tree.query(np.asarray(prob.points)[real])
    d = np.abs(np.asarray(distances(par, prob)[0])[real])
    near = brute < 0.1  # the points on a caustic (an outlier's nearest run may be one
    # the model's 360 samples do not draw)
    miss = np.abs(d - brute)[near]
    return cost[0], cost[1], float(np.max(miss)), int(np.sum(miss > 0.01)), int(near.sum())


def main():
    settings = pipeline.load_settings("roundtrip")
    scenes = sorted((specs.data_dir("model") / "scenes" / "roundtrip").glob("*.toml"))
    offsets = []
    print(f"{'scene':<14} order  points  median offset px")
    for path in scenes:
        row, pf = roundtrip.one(path, settings, keep=True)
        if pf is None:
            print(f"{path.stem:<14} refused: {row.get('error')}")
            continue
        for order, (n, off) in order_offsets(row, pf).items():
            offsets.append(off)
            print(f"{path.stem:<14} {order:>5}  {n:>6}  {off:+.3f}", flush=True)
        fit_cost, true_cost, worst, off, near = costs_and_distance_check(row, pf)
        print(f"{path.stem:<14} cost at the fit {fit_cost:.2f}, at the true light "
              f"{true_cost:.2f}; of {near} points within 0.1 mm of the brute force's curve, "
              f"{off} measured more than 0.01 mm off it (worst {worst:.4f} mm)", flush=True)
    a = np.abs(offsets)
    print(f"{len(a)} orders: rms offset {math.sqrt(np.mean(a**2)):.3f} px, median |offset| "
          f"{np.median(a):.3f} px, max {np.max(a):.3f} px")


if __name__ == "__main__":
    main()
