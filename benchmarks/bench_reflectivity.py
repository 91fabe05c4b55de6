"""Reflectivity from the bounce orders' brightness: estimated against true r on renders.

Renders (800 x 800 px, top-down orthographic, circle R = 40 mm = 320 px, PSF 1.5 px,
16-bit, Poisson full well 20000 and 0.2% read noise, 2e7 rays, two bounces) for r in
{0.5, 0.7, 0.9} and three sources: a lamp inside below the rim, a lamp beside the cup
above the rim, the sun at 40 degrees. The geometry given to the estimator is the scene's
truth. The outside lamp is also run with the rim height known (``wall_height``), which
fixes the lamp height from the lit range. Prints one line per case:

    source  r_true  r_est +- sigma  (r_est - r_true) / sigma  H_fit  bounces  points  (seconds)

the seconds being the estimate's alone (the render not included), and at the end the rms pull
and the median seconds after the first case.

Run: .venv/bin/python benchmarks/bench_reflectivity.py [--rays N] [--seed S]
"""

import argparse
import time

import jax.numpy as jnp
import numpy as np

import caustic_fit
from caustic_fit import render
from caustic_fit.fit.reflectivity import ReflectivityOptions, estimate_reflectivity
from caustic_fit.photo.image import to_luminance

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

SOURCES = {
    "inside": ({"kind": "point", "x": 12.0, "y": 6.0, "height": 30.0}, 70.0, 0.15),
    "outside": ({"kind": "point", "x": -110.0, "y": 40.0, "height": 160.0}, 70.0, 0.05),
    "sun": ({"kind": "parallel", "from_deg": 200.0, "elevation_deg": 40.0}, 60.0, 0.04),
}


def make_scene(source, r, rays, seed, psf=1.5, bounces=2):
    """The benchmark scene (exposures chosen so the caustics do not clip)."""
    spec, wall_height, exposure = SOURCES[source]
    return render.parse_scene({
        "cavity": {"kind": "circle", "radius": 40.0}, "source": dict(spec),
        "optics": {"reflectivity": r, "bounces": bounces}, "scene": {"wall_height": wall_height},
        "camera": {"kind": "orthographic", "width": 800, "height": 800, "px_per_mm": 8.0},
        "sensor": {"psf_sigma_px": psf, "bit_depth": 16, "exposure": exposure,
                   "full_well": 20000.0, "read_noise": 0.002},
        "render": {"rays": rays, "seed": seed}})


def run_case(scene, **options):
    """(the estimate, the seconds it took: the render not included)."""
    res = render.render(scene)
    lum = to_luminance(res.image, gamma=2.2)
    cam = scene.camera
    t = time.perf_counter()
    e = estimate_reflectivity(lum, lambda xy: np.asarray(cam.project(jnp.asarray(xy))),
                              scene.wall, scene.source, scene.bounces,
                              ReflectivityOptions(**options))
    return e, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=float, default=2e7)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    print(f"{'source':<22} {'r':>4} {'estimate':>16} {'pull':>6} {'H_fit':>7}  bounces points")
    pulls, times = [], []
    cases = [(s, {}) for s in SOURCES] + [("outside", {"wall_height": 70.0})]
    for source, options in cases:
        for r in (0.5, 0.7, 0.9):
            scene = make_scene(source, r, int(args.rays), args.seed)
            e, seconds = run_case(scene, **options)
            label = source + (" (rim known)" if options else "")
            if e.value is None:
                print(f"{label:<22} {r:4.2f} {'None':>16}  {e.reason}")
                continue
            pull = (e.value - r) / e.sigma if e.sigma else float("nan")
            pulls.append(pull)
            times.append(seconds)
            h = "-" if e.height is None else f"{e.height:.0f}"
            print(f"{label:<22} {r:4.2f} {e.value:7.3f} +- {e.sigma:5.3f} {pull:6.2f} "
                  f"{h:>7}  {e.bounces_used} {e.points_used}  "
                  f"({seconds:.2f} s)",
                  flush=True)
    if pulls:
        print(f"rms pull over {len(pulls)} cases: {np.sqrt(np.mean(np.square(pulls))):.2f}; "
              f"the estimate (render not included) median {np.median(times[1:]):.2f} s after "
              "the first")


if __name__ == "__main__":
    main()
