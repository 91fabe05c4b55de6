"""Benchmark: the ridge points' errors against noise beside their Cramer-Rao bound (issue 13).

The 400 x 400 px scene of tests/test_ridges.py (circle, lamp inside, two bounces) at PSF
sigma 0.8, 1.2 and 2 px, rendered once per PSF and exposed twice from the same rays: with
the sensor's noise (shot noise of a 20000 e- well and read noise of 1%, 2% or 4% of full
scale, 16-bit) and without any. The ridges are extracted from the noisy image; each point's
error is its distance to the true lit caustic (the render's sidecar), at points more
than 5 px from cusps and crossings.

The bound at each true caustic point is that of its own noise-free profile
(``tests/synthetic/ridges_roundtrip.errors_in_bounds``, ``photo.profile.position_bound``):
the clean image sampled along the true normal, 1 px apart over +-9 px (the extractor's
widest window), its slope by central differences (bicubic), the linear background and
the amplitude unknown too; the noise is the local standard deviation of the noisy image
less the clean one (its shot, read and quantisation noise together). An unbiased
estimator from one profile can do no better. The extractor keeps only the points its own
error estimate passes (``RidgeOptions.max_position_sigma``), so the errors are those of
the points it gives the fit.

Printed per PSF and noise: the points, the median and 90th percentile of the errors, the
median bound, and the errors in bounds z = error / bound at their nearest true point,
whose median and 90th percentile a Gaussian error at the bound puts at 0.674 and 1.645:
their ratios to those are what issue 13 asks to be within 1.5x and 2x at 4% noise.

Usage: python benchmarks/bench_ridge_crb.py [--psf 0.8 1.2 2.0] [--noise 0.01 0.02 0.04]
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests' helpers

import caustic_fit  # noqa: E402
from caustic_fit.photo.ellipse import ImageEllipse  # noqa: E402
from caustic_fit.photo.ridges import extract_ridges, wall_band_px  # noqa: E402
from tests.synthetic.ridges_roundtrip import errors_in_bounds  # noqa: E402
from tests.test_ridges import scene_render  # noqa: E402

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

GAUSS_MEDIAN, GAUSS_P90 = 0.6745, 1.6449  # of |z| for a standard normal z


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--psf", type=float, nargs="+", default=[0.8, 1.2, 2.0])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.01, 0.02, 0.04])
    args = ap.parse_args()
    print(f"{'PSF px':>6} {'noise':>6} {'points':>6} {'median px':>9} {'p90 px':>7} "
          f"{'bound px':>8} {'median z':>8} {'/0.674':>6} {'p90 z':>6} {'/1.645':>6}")
    for psf in args.psf:
        clean, sidecar = scene_render(psf, read_noise=0.0, full_well=0.0)
        t = sidecar["outline"]["plane"]["ellipse"]
        e = ImageEllipse.make(t["center_px"], t["semi_axes_px"], t["angle_deg"])
        band = wall_band_px(e)
        mask = e.mask(clean.shape, band)
        for read in args.noise:
            noisy, _ = scene_render(psf, read_noise=read)  # the same rays, with noise
            points = extract_ridges(noisy, mask).points
            err, z, bound = errors_in_bounds(points, sidecar, band, clean, noisy)
            print(f"{psf:>6.1f} {read:>6.2f} {len(err):>6d} {np.median(err):>9.3f} "
                  f"{np.percentile(err, 90):>7.3f} {np.median(bound):>8.3f} "
                  f"{np.median(z):>8.2f} {np.median(z) / GAUSS_MEDIAN:>6.2f} "
                  f"{np.percentile(z, 90):>6.2f} {np.percentile(z, 90) / GAUSS_P90:>6.2f}")
    print("targets at 4% noise (issue 13): median z within 1.5x of 0.674, p90 z within 2x "
          "of 1.645")


if __name__ == "__main__":
    main()
