"""Benchmark: the outline found on the population's Fourier walls against the wall's image.

For the Fourier-wall scenes among the first N of a population (``pipeline.population``,
rendered at 4e6 rays: the outline needs no more), prints the ellipse ``find_outlines``
fits, the wall's true mean radius in px (its footprint is round to 0.1%: its
deformations are of orders 3 and 4), and the rotation ``plane_map`` gives. An ellipse
cannot follow a wall of lobes; one axis off by a few percent is a stretch of the plane
map.
Usage: python benchmarks/bench_fourier_outline.py [--scenes 30] [--seed 2026]
"""

import argparse
import math

import numpy as np

import caustic_fit
from caustic_fit.errors import RunError
from caustic_fit.photo.image import to_luminance
from caustic_fit.photo.outline import find_outlines
from caustic_fit.photo.plane import footprint_ellipse, plane_map
from caustic_fit.pipeline.population import draw_scene
from caustic_fit.render import parse_scene, render

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    print(f"{'scene':<18} {'found semi-axes px':>20} {'true radius px':>14} {'off %':>12}")
    for i in range(args.scenes):
        tables, _ = draw_scene(args.seed, i)
        if tables["cavity"]["kind"] != "fourier" or tables["camera"]["kind"] != "orthographic":
            continue
        scene = parse_scene({**tables, "render": {"rays": 4_000_000, "seed": 1}})
        _, _, A, B, _ = footprint_ellipse(scene.wall)
        lum = to_luminance(render(scene).image, gamma=scene.sensor["gamma"])
        try:
            found, _ = find_outlines(lum, cavity_aspect=B / A)
        except RunError as err:
            print(f"random-{args.seed}-{i:04d}   {err}")
            continue
        true = float(scene.wall.mean_radius()) * tables["camera"]["px_per_mm"]
        off = [100 * (a / true - 1) for a in found.axes]
        L = plane_map(found, scene.wall).H[:2, :2] @ np.diag([1.0, -1.0])
        turn = math.degrees(math.atan2(L[1, 0] - L[0, 1], L[0, 0] + L[1, 1]))
        print(f"random-{args.seed}-{i:04d}  {found.axes[0]:>9.1f} x {found.axes[1]:<8.1f} "
              f"{true:>14.1f} {off[0]:>+5.1f} {off[1]:>+5.1f}   map turned {turn:+.2f} deg",
              flush=True)


if __name__ == "__main__":
    main()
