"""Benchmark: the round trips of model/scenes/roundtrip/ against issue 5's acceptance.

Renders every scene (12 interior lamps, 3 outside lamps, 3 suns; 800 px, R = 320-350 px,
PSF 0.8-2 px, read noise 1%), runs estimate-source on each render and prints the table of
``caustic-fit roundtrip`` and a summary: interior position error (median, max), outside and
sun azimuth and inverse_distance errors, reflectivity errors where two orders are seen.
Usage: python benchmarks/bench_roundtrip.py [--repeats N]
"""

import argparse
import math

import numpy as np

import caustic_fit
from caustic_fit import pipeline, specs
from caustic_fit.pipeline import roundtrip

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def summary(rows, first_compiles=True):
    """The summary lines of the round-trip rows; the per-photo time leaves out the first
    photo's unless ``first_compiles`` is False (the rows all came after a warm-up)."""
    lines = []
    inside = [r for r in rows if r["scene"].startswith("interior")]
    err = [r["position_error_px"] for r in inside if "position_error_px" in r]
    lines.append(f"interior lamps: {len(err)}/{len(inside)} fitted; position error median "
                 f"{np.median(err):.3f} px, max {np.max(err):.3f} px (target <= 0.5, none > 1.5)")
    for kind in ("outside", "sun"):
        group = [r for r in rows if r["scene"].startswith(kind) and "source" in r]
        da = [abs(roundtrip.angle_error(r["source"]["from_deg"], r["truth"]["from_deg"]))
              for r in group]
        dq = [abs(r["source"]["inverse_distance"] - r["truth"]["inverse_distance"]) for r in group]
        lines.append(f"{kind}: {len(group)} fitted; azimuth error max {max(da):.4f} deg (target "
                     f"<= 0.3), inverse_distance error max {max(dq):.4f} (target <= 0.02)")
    # "fitted" counts every photo with a light in its answer, a refused one too (its
    # errors are still worth printing): the refusals are listed apart
    refused = [r for r in rows if not r.get("converged")]
    lines.append(f"refused: {len(refused)}/{len(rows)}" + "".join(
        f"; {r['scene']}: {r.get('error') or r.get('message')}" for r in refused))
    refl = [(r["truth"]["reflectivity"], r["reflectivity"]["value"], r["reflectivity"]["sigma"])
            for r in rows if r.get("reflectivity") and r["reflectivity"]["value"] is not None]
    if refl:
        d = np.array([v - t for t, v, _ in refl])
        lines.append(f"reflectivity: measured in {len(refl)}/{len(rows)} photos; |error| max "
                     f"{np.max(np.abs(d)):.3f}, within 0.05 in {np.sum(np.abs(d) <= 0.05)}/"
                     f"{len(refl)}; rms (error / sigma) "
                     f"{math.sqrt(np.mean([(v - t) ** 2 / s ** 2 for t, v, s in refl])):.2f}")
    z = [abs(roundtrip.angle_error(r["source"]["from_deg"], r["truth"]["from_deg"]))
         / r["source"]["sigma"]["from_deg"] for r in rows if "source" in r]
    lines.append(f"|error| / sigma of from_deg: median {np.median(z):.2f} (bias included; "
                 "the spread over noise is benchmarks/bench_fit_sigma.py)")
    fit_s = [r["fit_s"] for r in rows if "fit_s" in r]
    counted = fit_s[1:] if first_compiles else fit_s
    lines.append(f"estimate-source per photo (in-process, after the first): median "
                 f"{np.median(counted):.2f} s")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--pipeline", help="settings overriding pipelines/roundtrip.toml "
                    "(pipelines/light-3d.toml: the light's 3D window)")
    args = ap.parse_args()
    scenes = sorted((specs.data_dir("model") / "scenes" / "roundtrip").glob("*.toml"))
    rows = roundtrip.run(scenes, pipeline.load_settings("roundtrip", args.pipeline),
                         repeats=args.repeats)
    print(roundtrip.table(rows))
    print(summary(rows))


if __name__ == "__main__":
    main()
