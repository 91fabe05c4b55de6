"""Benchmark: estimate-source in-process, photo after photo, by stage, side by side.

Renders the 18 scenes of model/scenes/roundtrip/ once each and runs estimate-source on
every render with two settings, alternating which goes first: the loose solves from the
starts on all ridge points (``[solver] loose_points = 0``, the packaged default) and on
256 of them (``loose_points = 256``). One photo is run through both
first and not counted (compiling). Prints each photo's seconds and error with both, then
per setting bench_roundtrip's accuracy summary and the median seconds of each stage
(``PhotoFit.seconds``), and the ratio of the two settings' median seconds a photo
(issue 15's target: <= 0.25 s a photo).
Usage: python benchmarks/bench_source_speed.py
"""

import dataclasses

import numpy as np
from bench_roundtrip import summary

import caustic_fit
from caustic_fit import pipeline, specs
from caustic_fit.pipeline import roundtrip
from caustic_fit.render import load_scene

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def error(row):
    """A row's error against the truth, in a few characters."""
    if "position_error_px" in row:
        return f"{row['position_error_px']:.3f} px"
    if "source" not in row:
        return "refused"
    da = roundtrip.angle_error(row["source"]["from_deg"], row["truth"]["from_deg"])
    dq = row["source"]["inverse_distance"] - row["truth"]["inverse_distance"]
    return f"{da:+.4f} deg {dq:+.4f}"


def main():
    base = pipeline.load_settings("roundtrip")
    variants = {"loose solves on all points": dataclasses.replace(
                    base, solver=dataclasses.replace(base.solver, loose_points=0)),
                "loose solves on 256 points": dataclasses.replace(
                    base, solver=dataclasses.replace(base.solver, loose_points=256))}
    paths = sorted((specs.data_dir("model") / "scenes" / "roundtrip").glob("*.toml"))
    print(f"{'scene':<12} " + "  ".join(f"{n[:31]:<31}" for n in variants))
    rows = {k: [] for k in variants}
    for i, path in enumerate([paths[0]] + paths):
        scene = load_scene(path)
        lum, seed = roundtrip.rendered_photo(scene)
        names = list(variants) if i % 2 else list(variants)[::-1]
        for name in names:
            row = {"scene": path.stem, "seed": seed, "truth": roundtrip.truth_of(scene)}
            row = roundtrip.estimated(row, lum, scene, variants[name], name=path.stem)
            if i:  # the first photo compiles
                rows[name].append(row)
        print(f"{path.stem:<12} " + ("warm-up" if not i else "  ".join(
            f"{rows[n][-1].get('fit_s', float('nan')):6.2f} s {error(rows[n][-1]):<22}"
            for n in variants)), flush=True)
    medians = {}
    for name, got in rows.items():
        print(f"\n{name}:")
        print(summary(got, first_compiles=False))
        stages = [r["stage_s"] for r in got if "stage_s" in r]
        print("median seconds by stage: " + ", ".join(
            f"{k} {np.median([s[k] for s in stages]):.3f}" for k in stages[0]))
        medians[name] = float(np.median([r["fit_s"] for r in got if "fit_s" in r]))
    (a, ta), (b, tb) = medians.items()
    print(f"\nmedian per photo: {ta:.2f} s ({a}), {tb:.2f} s ({b}): {ta / tb:.2f}x "
          "(issue 15's target: <= 0.25 s)")


if __name__ == "__main__":
    main()
