"""Benchmark: how far the ridge points scatter about the fitted caustic, in ridge widths,
by verdict, on scenes of the randomized population (issue 13).

For each scene (``pipeline.population``, rendered and estimated as ``bench_population``
does, but with the scatter check off so that every fit is seen): the verdict, the fit's
robust residual scale (px), the ridges' median fitted PSF sigma (px) and their ratio,
which ``pipeline.estimate.scattered_ridges`` refuses above
``[extraction] max_scatter_widths`` (1). Prints one line a scene and, by verdict, the
largest ratio.

Usage: python benchmarks/bench_fit_noise.py [SEED:FIRST:LAST ...]
       (default 2026:0:12 13579:0:12 24680:0:4)
"""

import argparse
import collections
import dataclasses

import caustic_fit
from caustic_fit.config import release_compiled
from caustic_fit.pipeline import load_settings, population
from caustic_fit.pipeline.estimate import ridge_width_px
from caustic_fit.pipeline.roundtrip import trip
from caustic_fit.render import parse_scene

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ranges", nargs="*", default=["2026:0:12", "13579:0:12", "24680:0:4"])
    args = ap.parse_args()
    settings = load_settings("roundtrip")
    settings = dataclasses.replace(settings, extraction=dataclasses.replace(
        settings.extraction, max_scatter_widths=0.0))
    worst = collections.defaultdict(float)
    print(f"{'scene':<12} {'verdict':<9} {'noise px':>8} {'width px':>8} {'ratio':>6}")
    for spec in args.ranges:
        seed, first, last = map(int, spec.split(":"))
        for i in range(first, last):
            tables, cats = population.draw_scene(seed, i)
            scene = parse_scene(tables)
            camera = (population.camera_of(scene) if tables["camera"]["kind"] == "pinhole"
                      else None)
            row, pf = trip(scene, f"{seed}-{i}", settings, camera=camera, keep=True)
            status = population.judge(row, "lamp inside" in cats)[0]
            release_compiled()
            if pf is None:
                print(f"{seed}-{i:04d}   {status:<9} {'':>8} {'':>8} {'':>6}  {row['error']}")
                continue
            noise = pf.doc["fit"]["noise_px"]
            width = ridge_width_px(pf.measurement.ridges.sigma)
            worst[status] = max(worst[status], noise / width)
            print(f"{seed}-{i:04d}   {status:<9} {noise:>8.3f} {width:>8.2f} "
                  f"{noise / width:>6.2f}", flush=True)
    for status, ratio in sorted(worst.items()):
        print(f"{status}: the largest scatter {ratio:.2f} ridge widths")


if __name__ == "__main__":
    main()
