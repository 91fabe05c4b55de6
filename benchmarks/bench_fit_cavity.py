"""Benchmark: fit-cavity on renders of an ellipse and a Fourier wall, two photos each.

Each wall (model/scenes/cavity/: an ellipse a = 44, b = 36 mm at 25 deg; a Fourier wall of
order 4 with deformations of about 1% of R = 40 mm) is rendered with the lamp in two
places (800 px, R = 320 px). The pipeline is given a circle of the wall's true mean
radius (the size must come from somewhere: the caustic is scale-free) and the family.
Each photo's source is fitted with the outline's own wall (``pipeline.estimate_cavity_photo``),
then the wall jointly over both (``pipeline.fit_photos``). Prints the ellipse's axes
errors, and for both walls the RMS error of the support function (about the wall's
centre, as a fraction of R) of the outline alone against that of the joint fit (targets:
axes within 0.2%; Fourier RMS <= 0.1% of R and better than the outline's), with each
photo's frame scale (how far the outline's scale was off) and the times.
"""

import math
import tempfile
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import caustic_fit
from caustic_fit import pipeline, render, specs
from caustic_fit.photo import image as imageio

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def support_error(wall, truth, samples=720):
    """RMS of h - h_true about each wall's own centre, as a fraction of the mean radius."""
    theta = jnp.linspace(-np.pi, np.pi, samples, endpoint=False)
    n = jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
    own = lambda w: np.asarray(w.support(theta) - n @ w.pose.center)  # noqa: E731
    return float(np.sqrt(np.mean((own(wall) - own(truth)) ** 2)) / truth.mean_radius())


def main():
    settings = pipeline.load_settings("fit-cavity")
    for family, order, names in (("ellipse", None, ("ellipse-1", "ellipse-2")),
                                 ("fourier", 4, ("fourier-1", "fourier-2"))):
        scenes = [render.load_scene(render.scene_path(f"cavity/{n}")) for n in names]
        truth = scenes[0].wall
        spec = specs.wall_from_spec(f"circle:radius={float(truth.mean_radius())!r}")
        fits = []
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            for scene, name in zip(scenes, names):
                path = Path(tmp) / f"{name}.png"
                render.write_image(path, render.render(scene).image, scene)
                lum = imageio.read_photo(path, gamma=scene.sensor["gamma"])
                fits.append(pipeline.estimate_cavity_photo(lum, spec, settings, family, order,
                                                      scene.bounces, photo=name))
        t1 = time.perf_counter()
        outline_only = [support_error(f.wall, truth) for f in fits]
        res = pipeline.fit_photos(fits, settings)
        t2 = time.perf_counter()
        fitted = support_error(res.wall, truth)
        print(f"{family}: converged {res.converged} ({res.message or 'ok'}), "
              f"{res.steps} steps over {res.tries} start(s), points on the caustics "
              + ", ".join(f"{100 * v:.0f}%" for v in res.inliers)
              + "; support RMS error: outline alone "
              + ", ".join(f"{e:.5f}" for e in outline_only)
              + f" R; joint fit {fitted:.5f} R (target <= 0.001 R"
              + (", and below the outline's)" if family == "fourier" else ")"))
        px = float(scenes[0].camera.scale)
        print("  frame scale per photo (+x%: the outline's radius was x% short): "
              + ", ".join(f"{100 * math.expm1(float(s.log_scale)):+.3f}%" for s in res.sources)
              + "; noise " + ", ".join(f"{v * px:.3f}" for v in res.noise)
              + f" px; render + source fits {t1 - t0:.0f} s, joint fit {t2 - t1:.0f} s ("
              + ", ".join(f"{k} {v:.0f} s" for k, v in res.seconds.items()) + ")")
        if family == "ellipse":
            w = res.wall
            da, db = float(w.a) / float(truth.a) - 1, float(w.b) / float(truth.b) - 1
            o = fits[0].wall
            print(f"  axes: fit a {float(w.a):.4f} ({100 * da:+.3f}%), b {float(w.b):.4f} "
                  f"({100 * db:+.3f}%), angle {math.degrees(float(w.pose.rotation)):.3f} deg; "
                  f"outline alone a {100 * (float(o.a) / float(truth.a) - 1):+.3f}%, b "
                  f"{100 * (float(o.b) / float(truth.b) - 1):+.3f}% (target within 0.2%)")
        else:
            print("  coefficients (c2..c4, s2..s4): fit "
                  + " ".join(f"{v:+.4f}" for v in np.concatenate([res.wall.c, res.wall.s]))
                  + "; truth " + " ".join(f"{v:+.4f}" for v in np.concatenate([truth.c, truth.s])))


if __name__ == "__main__":
    main()
