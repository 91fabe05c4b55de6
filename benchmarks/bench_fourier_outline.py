"""Benchmark: the map of the population's Fourier walls, by the outline's ellipse and by
the wall's own curve laid onto the edges (``photo.register.register_wall``).

For the Fourier-wall scenes among the first N of a population (``pipeline.population``,
rendered at 4e6 rays: the outline needs no more), prints the ellipse ``find_outlines``
fits against the wall's true mean radius in px (its footprint is round to 0.1%: its
deformations are of orders 3 and 4), then the largest error in px over the floor (the
wall's curve and the curve at half size) of the map ``plane_map`` makes of that ellipse
and of the registration's, with the registration's turn error and support. An ellipse
cannot follow a wall of lobes; one axis off by a few percent is a stretch of the plane
map. Last, for fit-cavity's start, the outline traced with a free shape
(``register.trace_outline``, ``pipeline.cavity.traced_wall``): the largest error of its
Fourier coefficients (orders 2..K, mm, in the picture's frame) against the wall's, beside
the largest coefficient itself (what the outline's ellipse as a wall misses of orders 3+).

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
from caustic_fit.photo.register import register_wall, trace_outline
from caustic_fit.pipeline.cavity import TRACE_ORDER, traced_wall
from caustic_fit.pipeline.population import draw_scene
from caustic_fit.render import parse_scene, render
from caustic_fit.truth import map_error

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    print(f"{'scene':<18} {'found semi-axes px':>20} {'true radius px':>14} {'off %':>12} "
          f"{'ellipse map px':>14} {'registered px':>13} {'turn deg':>8} {'support':>7} "
          f"{'traced mm':>9} {'lobes mm':>8}")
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
        reg = register_wall(lum, scene.wall, found)
        row = (f"random-{args.seed}-{i:04d}  {found.axes[0]:>9.1f} x {found.axes[1]:<8.1f} "
               f"{true:>14.1f} {off[0]:>+5.1f} {off[1]:>+5.1f} "
               f"{map_error(plane_map(found, scene.wall), scene):>14.2f} ")
        if reg is None:
            row += f"{'none':>13} {'':>8} {'':>7} "
        else:
            H = reg.plane_map.H
            turn = math.degrees(math.atan2(-H[1, 0], H[0, 0]) - float(scene.camera.rotation))
            row += (f"{map_error(reg.plane_map, scene):>13.2f} {(turn + 180) % 360 - 180:>+8.3f} "
                    f"{reg.support:>7.2f} ")
        print(row + _traced(lum, found, scene), flush=True)


def _traced(lum, found, scene):
    """The traced outline's largest coefficient error and the wall's largest coefficient
    (mm), as text; "none" where the trace holds no curve or its wall is not convex."""
    order = scene.wall.c.shape[0] + 1
    k = np.arange(2, order + 1)
    # the wall in the picture's frame: order k's phase turned by k times the camera's turn
    z = ((np.asarray(scene.wall.c) + 1j * np.asarray(scene.wall.s))
         * np.exp(1j * k * float(scene.camera.rotation)))
    lobes = f"{np.abs(np.r_[z.real, z.imag]).max():>8.3f}"
    curve = trace_outline(lum, found, TRACE_ORDER * order)
    traced = None if curve is None else traced_wall(curve, float(scene.wall.mean_radius()),
                                                      order)
    if traced is None:
        return f"{'none':>9} {lobes}"
    wall = traced[1]
    err = np.abs(np.r_[np.asarray(wall.c) - z.real, np.asarray(wall.s) - z.imag]).max()
    return f"{err:>9.3f} {lobes}"


if __name__ == "__main__":
    main()
