"""Is the source fit's reported sigma honest? Spread over noise realisations against it.

A prototype check for issue 5 at the model level (no photo): ridge points are sampled
from the model's own first-bounce caustic of a known source in a circle of radius 300
(px-like units) with Gaussian noise of 0.3, the fit (caustic_fit.fit.fit_source) runs on
each of N noise realisations, and the script prints, per parameter, the spread of the
estimates, the mean reported sigma and their ratio (the target is within a factor 1.5).

    python benchmarks/bench_fit_uncertainty.py [--repeats 30]
"""

import argparse
import time

import numpy as np

import caustic_fit as cf
from caustic_fit import fit
from caustic_fit.optics.caustic import theta_grid

cf.configure()  # float64, one CPU device per core, the compile cache


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--from-angle", type=float, default=-1.0)
    parser.add_argument("--inverse-distance", type=float, default=0.5)
    args = parser.parse_args()
    wall = cf.Circle(300.0)
    truth = cf.Source.polar(args.from_angle, args.inverse_distance, wall)
    curve = cf.caustics(wall, truth, theta_grid(3000), 1)
    clean = np.asarray(curve.points[0])[np.asarray(curve.drawn[0])]
    est, sig, took = [], [], []
    for seed in range(args.repeats):
        rng = np.random.default_rng(seed)
        pts = clean[rng.choice(len(clean), 600, replace=False)] + rng.normal(0, 0.3, (600, 2))
        t = time.perf_counter()
        res = fit.fit_source(pts, wall, bounces=1)
        took.append(time.perf_counter() - t)
        p, s = res.params, res.sigma
        est.append([float(p.from_angle), float(p.inverse_distance)])
        sig.append([float(s.from_angle), float(s.inverse_distance)])
    est, sig = np.array(est), np.array(sig)
    print(f"truth: from_angle {args.from_angle}, inverse_distance {args.inverse_distance}; "
          f"{args.repeats} realisations; fit time median {np.median(took):.1f} s "
          f"(first, with compilation, {took[0]:.1f} s)")
    print(f"{'parameter':18} {'mean error':>11} {'spread':>10} {'mean sigma':>11} {'ratio':>6}")
    for i, name in enumerate(["from_angle", "inverse_distance"]):
        truth_i = [args.from_angle, args.inverse_distance][i]
        spread = est[:, i].std(ddof=1)
        print(f"{name:18} {est[:, i].mean() - truth_i:>11.2e} {spread:>10.2e} "
              f"{sig[:, i].mean():>11.2e} {spread / sig[:, i].mean():>6.2f}")


if __name__ == "__main__":
    main()
