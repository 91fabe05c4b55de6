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
from caustic_fit.caustic import theta_grid


@pytest.mark.parametrize("from_angle, inverse_distance", [(0.8, 1.6), (-1.0, 0.5)])
def test_fit_recovers_a_known_source(from_angle, inverse_distance):
    wall = cf.Circle(300.0)
    truth = cf.Source.polar(from_angle, inverse_distance, wall)
    curve = cf.caustics(wall, truth, theta_grid(3000), 1)
    clean = np.asarray(curve.points[0])[np.asarray(curve.drawn[0])]
    rng = np.random.default_rng(7)
    points = clean[rng.choice(len(clean), 600, replace=False)] + rng.normal(0, 0.3, (600, 2))
    res = fit.fit_source(points, wall, bounces=1)
    p, s = res["params"], res["sigma"]
    assert res["converged"] and res["cost"] <= res["start_cost"]
    assert 0.25 < res["noise"] < 0.35  # the residual scale the data show: the noise
    assert abs(float(p.from_angle) - from_angle) < 4 * float(s.from_angle)
    assert abs(float(p.inverse_distance) - inverse_distance) < 4 * float(s.inverse_distance)
    assert float(s.from_angle) < 1e-3 and float(s.inverse_distance) < 1e-2


@pytest.mark.slow  # 100 s on 2 cores, nearly all of it compiling the joint solver
def test_fit_cavity_recovers_an_ellipse_from_two_sources():
    """Two photos' ridge points sampled from a known ellipse's caustics (noise 0.03 at
    R = 40, i.e. 0.25 px at 8 px/mm); the fit starts from an ellipse 0.4% and 0.5 deg off
    and must land within the acceptance's 0.2% on the axes. The wall's size is tied to the
    start's by a prior of 3e-4 (the outline's own precision), so the start's mean radius
    (0.05% off here) limits how close the axes can come."""
    import equinox as eqx

    from caustic_fit.cavity_fit import fit_cavity

    truth = cf.Ellipse(42.0, 38.0, pose=cf.Pose((0, 0), np.radians(30)))
    start = cf.Ellipse(42.15, 37.9, pose=cf.Pose((0, 0), np.radians(29.5)))
    problems, sources = [], []
    for i, src in enumerate([cf.Source.point(12.0, 6.0), cf.Source.point(-8.0, -15.0)]):
        c = cf.caustics(truth, src, theta_grid(4000), 2)
        pts = np.asarray(c.points).reshape(-1, 2)[np.asarray(c.drawn).ravel()]
        rng = np.random.default_rng(i)
        pts = pts[rng.choice(len(pts), 1000, replace=False)] + rng.normal(0, 0.03, (1000, 2))
        r = fit.fit_source(pts, start, bounces=2, samples=360)
        assert r["converged"]
        problems.append(eqx.tree_at(lambda p: p.frame_free, r["problem"],
                                    r["problem"].frame_free.at[2:].set(0.0)))
        sources.append(r["params"])
    res = fit_cavity(problems, start, sources)
    assert res["converged"] and res["cost"] <= res["start_cost"]
    a, b, angle = res["shape"]
    assert abs(a / 42.0 - 1) < 2e-3 and abs(b / 38.0 - 1) < 2e-3
    assert abs(np.degrees(angle) - 30.0) < 0.1
    assert np.all(res["shape_sigma"] > 0) and np.all(np.isfinite(res["shape_sigma"]))
