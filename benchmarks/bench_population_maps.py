"""Benchmark: the plane map estimate-source makes of each top-down scene of a population,
against the render's camera.

For the top-down scenes among the first N of a population (``pipeline.population``,
rendered at 4e6 rays: the outline needs no more), the map ``pipeline.measure.photo_ridges``
makes (the outline's ellipse, or a lobed wall's registered curve) and its largest error in
px over the floor (``truth.map_error``: the wall's curve and the curve at half size), or
the reason the photo was refused. A lamp inside is judged right within 1 px: a map
off by more cannot give a right answer, whatever the fit does. For an ellipse wall, also
the outline's angle error and that times (a - b), px: the second harmonic of the edges
that would turn the outline so (``pipeline.measure.OUTLINE_HARMONIC_PX``). Prints one
line a scene, then the counts within 0.5, 1 and 2 px and refused, by wall kind and rim
band.

Usage: python benchmarks/bench_population_maps.py [--scenes 40] [--seed 2026]
"""

import argparse
import collections
import math

import caustic_fit
from caustic_fit.errors import InputError, RunError
from caustic_fit.photo.image import to_luminance
from caustic_fit.pipeline.measure import photo_ridges
from caustic_fit.pipeline.population import draw_scene
from caustic_fit.render import parse_scene, render
from caustic_fit.truth import map_error, outline

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

BINS = (0.5, 1.0, 2.0)


def _turn(found, scene, kind):
    """An ellipse wall's outline angle error (deg) and that times (a - b) (px), as text."""
    if kind != "ellipse":
        return f"{'':>8} {'':>10}"
    true = outline(scene, 0.0)["ellipse"]
    a_true, b_true = true["semi_axes_px"]
    major = true["angle_deg"] + (90.0 if b_true > a_true else 0.0)
    turn = (found.angle_deg - major + 90.0) % 180.0 - 90.0
    return f"{turn:>+8.3f} {math.radians(turn) * (found.axes[0] - found.axes[1]):>+10.3f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    counts = collections.defaultdict(collections.Counter)
    print(f"{'scene':<18} {'wall':<8} {'rim mm':>6} {'map px':>8} {'turn deg':>8} "
          f"{'x (a-b) px':>10}  categories / reason")
    for i in range(args.scenes):
        tables, cats = draw_scene(args.seed, i)
        if tables["camera"]["kind"] != "orthographic":
            continue
        scene = parse_scene({**tables, "render": {"rays": 4_000_000, "seed": 1}})
        lum = to_luminance(render(scene).image, gamma=scene.sensor["gamma"])
        kind, rim = tables["cavity"]["kind"], tables["extras"]["rim_width_mm"]
        groups = ("all", kind, "no rim band" if "no rim band" in cats else "rim band")
        name = f"random-{args.seed}-{i:04d}"
        try:
            found, pmap, _ = photo_ridges(lum, scene.wall)
        except (RunError, InputError) as err:
            print(f"{name:<18} {kind:<8} {rim:>6.2f} {'refused':>8} {'':>8} {'':>10}  {err}",
                  flush=True)
            for g in groups:
                counts[g]["refused"] += 1
                counts[g]["scenes"] += 1
            continue
        err = map_error(pmap, scene)
        print(f"{name:<18} {kind:<8} {rim:>6.2f} {err:>8.2f} {_turn(found, scene, kind)}  "
              f"{','.join(cats)}", flush=True)
        for g in groups:
            counts[g]["scenes"] += 1
            for b in BINS:
                counts[g][b] += err <= b
    head = f"{'group':<12} {'scenes':>6} " + " ".join(f"{'<= ' + str(b) + ' px':>9}" for b in BINS)
    print(f"\n{head} {'refused':>8}\n" + "-" * (len(head) + 9))
    for g, c in counts.items():
        print(f"{g:<12} {c['scenes']:>6} " + " ".join(f"{c[b]:>9}" for b in BINS)
              + f" {c['refused']:>8}")


if __name__ == "__main__":
    main()
