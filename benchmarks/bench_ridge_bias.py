"""Benchmark: what the ridge extraction's bias correction leaves, per bounce order.

Renders the 18 round-trip scenes of model/scenes/roundtrip/, runs estimate-source on
each, and measures the ridge points' signed distances to the model caustic of the *true*
light in the outline's frame (no frame correction: the fitted one is fitted to the
fitted light; the outline's own error, 0.03 px in its centre and 0.04% in its axes by
bench_outline.py, is small beside what is measured here):
the median over each order's points (those within 0.1 mm, not outliers) is that order's
systematic offset, in px. Its rms over the (scene, order) pairs is the sigma the
pipelines give ``[extraction] bias_sigma_px`` (``SourceFitOptions.ridge_bias``).
Usage: python benchmarks/bench_ridge_bias.py
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import caustic_fit
from caustic_fit import pipeline, specs
from caustic_fit.fit.residuals import distances, nearest_orders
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
    a = np.abs(offsets)
    print(f"{len(a)} orders: rms offset {math.sqrt(np.mean(a**2)):.3f} px, median |offset| "
          f"{np.median(a):.3f} px, max {np.max(a):.3f} px")


if __name__ == "__main__":
    main()
