"""Benchmark: the outline of the caustic plane on top-down renders against the truth.

Renders every round-trip scene (model/scenes/roundtrip/), the demo, outside-lamp and sun
scenes (with the rays each scene asks for, as the round trips render them; ``--rays N``
renders all with N), finds the outline as ``caustic-fit
ridges`` does (``outline.find_outline``) and prints the centre's and the axes' errors
against the sidecar's plane ellipse, and the worst of each (issue 4's targets: centre
within 0.3 px, axes within 0.2%).

Usage: python benchmarks/bench_outline.py [--rays N]
"""

import argparse

import numpy as np

import caustic_fit
from caustic_fit import render, specs, truth
from caustic_fit.photo import outline
from caustic_fit.photo.image import to_luminance

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rays", type=int, default=None)
    args = ap.parse_args()
    names = ["roundtrip/" + p.stem for p in
             sorted((specs.data_dir("model") / "scenes" / "roundtrip").glob("*.toml"))]
    worst_c = worst_a = 0.0
    for name in names + ["demo", "outside-lamp", "sun"]:
        scene = render.load_scene(render.scene_path(name))
        res = render.render(scene, rays=args.rays)
        lum = to_luminance(res.image, gamma=scene.sensor["gamma"])
        t = truth.sidecar(scene, res)["outline"]["plane"]["ellipse"]
        a, b = t["semi_axes_px"]
        e = outline.find_outline(lum)
        dc = np.hypot(*(np.array(e.center) - t["center_px"]))
        da = np.abs(np.array(e.axes) / [max(a, b), min(a, b)] - 1).max()
        worst_c, worst_a = max(worst_c, dc), max(worst_a, da)
        print(f"{name:24s} centre {dc:.3f} px, axes {100 * da:.3f}%", flush=True)
    print(f"worst: centre {worst_c:.3f} px (target <= 0.3), axes {100 * worst_a:.3f}% "
          f"(target <= 0.2%)")


if __name__ == "__main__":
    main()
