"""Benchmark: the ridges' cap on a point's position uncertainty on noisy population scenes.

For each scene (``pipeline.population.draw_scene``, rendered as the population renders it
and read back through a PNG like a user's photo), prints the ridge points kept with the
cap that follows the photo's own median (``photo.ridges``) and with the fixed 0.4 px
cap, how many of each lie within 1 px of the lit true caustic (``truth.caustic_truth``:
the render's 3D geometry says which caustic points any ray reaches), and their median
and 90th percentile distance to it. A scene with no lit caustic prints its count of lit
samples, 0: every point kept there is something else read as a caustic.
Usage: python benchmarks/bench_noisy_ridges.py [SEED:I ...] (default 2026:28 2026:2 7777:1)
"""

import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import caustic_fit
from caustic_fit import truth
from caustic_fit.photo import ridges
from caustic_fit.photo.image import read_photo
from caustic_fit.pipeline.measure import photo_ridges
from caustic_fit.pipeline.population import draw_scene
from caustic_fit.render import parse_scene, render, write_image

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def main():
    scenes = sys.argv[1:] or ["2026:28", "2026:2", "7777:1"]
    print(f"{'scene':<18} {'lit samples':>11}  {'cap':<8} {'kept':>5} {'within 1 px':>11} "
          f"{'median px':>9} {'p90 px':>7}")
    for spec in scenes:
        seed, i = (int(v) for v in spec.split(":"))
        tables, _ = draw_scene(seed, i)
        scene = parse_scene(tables)
        with tempfile.TemporaryDirectory() as tmp:
            file = Path(tmp) / "render.png"
            write_image(file, render(scene).image, scene)
            lum = read_photo(file, gamma=scene.sensor["gamma"])
        curve, lit, _ = truth.caustic_truth(scene)
        pts = np.asarray(curve.points)[lit]
        px = truth.project(scene, pts) if len(pts) else np.zeros((0, 2))
        tree = cKDTree(px) if len(px) else None
        for label, gain in (("photo's", ridges._NOISY_CAP), ("fixed", 0.0)):
            keep, ridges._NOISY_CAP = ridges._NOISY_CAP, gain
            try:
                _, _, r = photo_ridges(lum, scene.wall)
            finally:
                ridges._NOISY_CAP = keep
            d = tree.query(r.points)[0] if tree is not None and len(r) else np.full(len(r), np.inf)
            stats = (f"{np.median(d):>9.2f} {np.percentile(d, 90):>7.2f}" if len(r) and tree
                     else f"{'-':>9} {'-':>7}")
            print(f"random-{seed}-{i:04d}  {len(px):>11}  {label:<8} {len(r):>5} "
                  f"{int(np.sum(d < 1)):>11} {stats}", flush=True)


if __name__ == "__main__":
    main()
