"""The source-fit prototype (issue 5) on ridge points with known truth.

The points are sampled from the model's own caustic of a known source and jittered with
Gaussian noise of 0.3 (R = 300, so about 0.3 px at a radius of 300 px); the fit must
find the source again within 4 of its own reported sigmas (a false failure rate of
~1e-4 per parameter if the sigmas are honest, and
benchmarks/bench_fit_uncertainty.py shows they are, within 15%).
"""

import numpy as np
import pytest

import caustic_fit as cf
from caustic_fit import fit
from caustic_fit.optics.caustic import theta_grid


# The two suns: their fits land at q = -0.0008 and +0.0009 (sigma 0.013); the first is
# light just past parallel, which folding to (angle + pi, -q) once reported 180 deg off.
@pytest.mark.parametrize("from_angle, inverse_distance",
                         [(0.8, 1.6), (-1.0, 0.5), (2.0, 0.0), (0.3, 0.0)])
def test_fit_recovers_a_known_source(from_angle, inverse_distance):
    wall = cf.Circle(300.0)
    truth = cf.Source.polar(from_angle, inverse_distance, wall)
    curve = cf.caustics(wall, truth, theta_grid(3000), 1)
    clean = np.asarray(curve.points[0])[np.asarray(curve.drawn[0])]
    rng = np.random.default_rng(7)
    points = clean[rng.choice(len(clean), 600, replace=False)] + rng.normal(0, 0.3, (600, 2))
    res = fit.fit_source(points, wall, bounces=1)
    p, s = res.params, res.sigma
    assert res.converged and res.cost <= res.start_cost
    assert 0.25 < res.noise < 0.35  # the residual scale the data show: the noise
    assert abs(float(p.from_angle) - from_angle) < 4 * float(s.from_angle)
    assert abs(float(p.inverse_distance) - inverse_distance) < 4 * float(s.inverse_distance)
    assert float(s.from_angle) < 1e-3 and float(s.inverse_distance) < 2e-2  # not blown up

