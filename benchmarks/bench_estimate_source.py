"""Benchmark: estimate-source on an 800 x 800 px photo, cold and warm, by stage.

Renders model/scenes/demo.toml once, then runs the estimate-source stages in a fresh
process twice: first with an empty JAX compilation cache (cold: tracing and compiling
included), then with the cache the first run filled (warm: a new process, as a user's
second call). Prints each stage's wall time and the total (targets: <= 20 s cold,
<= 3 s warm), and then, in another fresh process, how long loading each of the kept
traces' executables from the compilation cache takes (XLA deserializing it: a warm run
pays this once per function). Usage: python benchmarks/bench_estimate_source.py
[--loose-points N] (the fit's [solver] loose_points; 0, the default, is all points).
"""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import dataclasses, json, sys, time
t0 = time.perf_counter()
import caustic_fit
from caustic_fit import pipeline, specs
from caustic_fit.fit import fit_source
from caustic_fit.photo import read_photo
from caustic_fit.pipeline.estimate import fit_options, reflectivity_doc
caustic_fit.configure()
t1 = time.perf_counter()
settings = pipeline.load_settings("estimate-source")
settings = dataclasses.replace(settings, solver=dataclasses.replace(
    settings.solver, loose_points=int(sys.argv[2])))
wall = specs.wall_from_spec("circle:radius=40")
lum = read_photo(sys.argv[1], gamma=2.2)
t2 = time.perf_counter()
m = pipeline.measure(lum, wall, settings)
t3 = time.perf_counter()
res = fit_source(m.points, wall, 2, fit_options(settings, wall, pipeline.px_per_unit(m.plane_map)))
t4 = time.perf_counter()
refl = reflectivity_doc(lum, m, wall, res, 2)
t5 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "read": t2 - t1, "outline+ridges": t3 - t2,
                  "fit": t4 - t3, "reflectivity": t5 - t4, "total": t5 - t0,
                  "converged": res.converged, "points": len(m.points)}))
"""

LOAD = r"""
import json, sys, time
from pathlib import Path
import jax
import caustic_fit
caustic_fit.configure()
out = []
for path in Path(sys.argv[1]).glob("*.bin"):
    exported = jax.export.deserialize(bytearray(path.read_bytes()))
    lowered = jax.jit(exported.call).lower(*exported.in_avals)
    t = time.perf_counter()
    lowered.compile()
    out.append(time.perf_counter() - t)
print(json.dumps(sorted(out, reverse=True)))
"""


def main():
    import argparse

    import caustic_fit
    from caustic_fit import render

    ap = argparse.ArgumentParser()
    ap.add_argument("--loose-points", type=int, default=0,
                    help="[solver] loose_points of the fit (0, the default: all points)")
    args = ap.parse_args()
    caustic_fit.configure()  # the render of the photo is float64 as everywhere else

    scene = render.load_scene(render.scene_path("demo"))
    with tempfile.TemporaryDirectory() as tmp:
        photo = Path(tmp) / "demo.png"
        render.write_image(photo, render.render(scene).image, scene)
        env = dict(os.environ, CAUSTIC_FIT_CACHE=str(Path(tmp) / "cache"))
        for label in ("cold", "warm", "warm"):
            child = [sys.executable, "-c", CHILD, str(photo), str(args.loose_points)]
            out = subprocess.run(child, env=env, capture_output=True, text=True,
                                 check=True).stdout
            t = json.loads(out.strip().splitlines()[-1])
            stages = ", ".join(f"{k} {t[k]:.2f} s" for k in
                               ("import", "read", "outline+ridges", "fit", "reflectivity"))
            print(f"{label}: total {t['total']:.2f} s ({stages}); {t['points']} points, "
                  f"converged {t['converged']} (targets: cold <= 20 s, warm <= 3 s)")
        out = subprocess.run([sys.executable, "-c", LOAD, str(Path(tmp) / "cache" / "exports")],
                             env=env, capture_output=True, text=True, check=True).stdout
        loads = json.loads(out.strip().splitlines()[-1])
        print("loading the kept functions' executables from the cache (warm): "
              + ", ".join(f"{v:.2f} s" for v in loads))


if __name__ == "__main__":
    main()
