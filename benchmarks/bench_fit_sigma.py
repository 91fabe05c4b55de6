"""Benchmark: are the reported sigmas honest on renders? (issue 5, point 4)

Renders one round-trip scene N times (default 30) with different noise seeds (the same
light, so the spread is that of the photon and read noise), runs estimate-source on each
and prints, per parameter, the standard deviation of the estimates against the mean
reported sigma of the noise (``sigma_noise``: the sigma less the ridges' systematic
offset's share, which no spread over noise shows; target: within a factor 1.5), and the
mean error in the reported sigmas, systematic share included (the bias the noise cannot
show). Usage: python benchmarks/bench_fit_sigma.py [SCENE] [--n N]
"""

import argparse

import numpy as np

import caustic_fit
from caustic_fit import pipeline
from caustic_fit.pipeline import roundtrip

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene", nargs="?", default="roundtrip/interior-05")
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--rays", type=int, default=None)
    args = ap.parse_args()
    rows = roundtrip.run([args.scene], pipeline.load_settings("roundtrip"),
                         repeats=args.n, rays=args.rays)
    ok = [r for r in rows if r.get("converged")]
    print(f"{args.scene}: {len(ok)}/{len(rows)} converged")
    for key in ("from_deg", "inverse_distance", "x", "y"):
        est = np.array([r["source"][key] for r in ok if r["source"][key] is not None])
        sig = np.array([r["source"]["sigma"][key] for r in ok if r["source"][key] is not None])
        noise = np.array([r["source"]["sigma_noise"][key] for r in ok
                          if r["source"][key] is not None])
        if len(est) < 3:
            continue
        true = (ok[0]["truth"]["xy"][0 if key == "x" else 1] if key in ("x", "y")
                else ok[0]["truth"][key])
        spread = est.std(ddof=1)
        print(f"{key:>16}: spread {spread:.3g}, mean sigma of the noise {noise.mean():.3g}, "
              f"ratio {spread / noise.mean():.2f} (target 1/1.5..1.5); mean error "
              f"{(est.mean() - true) / sig.mean():+.2f} sigma (mean sigma {sig.mean():.3g})")
    refl = [(r["reflectivity"]["value"], r["reflectivity"]["sigma"]) for r in ok
            if r.get("reflectivity") and r["reflectivity"]["value"] is not None]
    if len(refl) >= 3:
        v, s = np.array(refl).T
        print(f"    reflectivity: spread {v.std(ddof=1):.3g}, mean sigma {s.mean():.3g}, ratio "
              f"{v.std(ddof=1) / s.mean():.2f}; mean {v.mean():.3f} (true "
              f"{ok[0]['truth']['reflectivity']})")


if __name__ == "__main__":
    main()
