"""The source-fit prototype (issue 5) on ridge points with known truth.

The points are sampled from the model's own caustic of a known source and jittered with
Gaussian noise of 0.3 (R = 300, so about 0.3 px at a radius of 300 px); the fit must
find the source again within 4 of its own reported sigmas (a false failure rate of
~1e-4 per parameter if the sigmas are honest, and
benchmarks/bench_fit_uncertainty.py shows they are, within 15%).
"""

import dataclasses
import types

import numpy as np
import pytest

import caustic_fit as cf
from caustic_fit import fit
from caustic_fit.fit.residuals import distances
from caustic_fit.optics.caustic import theta_grid
from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.plane import plane_map
from caustic_fit.pipeline import load_settings
from caustic_fit.pipeline.estimate import fit_options, scattered_ridges, source_position
from caustic_fit.pipeline.measure import Measurement, outline_turn_sigma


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



def test_no_coverage_is_charged_where_the_photo_does_not_show_the_plane():
    """An oblique view shows the floor only through the wall's top (``FitProblem.visible``):
    the ridge points lie on the part of the caustic inside that disc. The coverage gaps
    of model samples outside it are 0, those inside as without the disc; and the fit
    finds the light from the part seen (within 4 sigmas)."""
    wall = cf.Circle(300.0)
    truth = cf.Source.polar(0.8, 1.6, wall)
    curve = cf.caustics(wall, truth, theta_grid(3000), 1)
    clean = np.asarray(curve.points[0])[np.asarray(curve.drawn[0])]
    disc = (0.0, 0.0, 150.0)  # about half of the caustic
    seen = np.hypot(clean[:, 0] - disc[0], clean[:, 1] - disc[1]) <= disc[2]
    assert 0.2 < seen.mean() < 0.8  # the disc hides part of the caustic
    rng = np.random.default_rng(7)
    part = clean[seen]
    # 600 points, as above: the same padded size shares the compiled solver
    points = part[rng.choice(len(part), 600, replace=False)] + rng.normal(0, 0.3, (600, 2))
    zero = np.zeros(())
    params = fit.SourceParams(np.asarray(0.8), np.asarray(1.6), np.zeros(2), zero, zero, zero)
    gaps = {}
    for key, visible in (("all", None), ("disc", disc)):
        problem = fit.make_problem(points, wall, 1, visible=visible)
        model = cf.caustics(wall, truth, problem.theta1, 1)
        xy = np.asarray(model.points).reshape(-1, 2)
        gaps[key] = np.asarray(distances(params, problem)[1])
    inside = np.hypot(xy[:, 0] - disc[0], xy[:, 1] - disc[1]) <= disc[2]
    assert np.any(gaps["all"][~inside] > 10.0)  # the hidden caustic has no points near it
    assert np.all(gaps["disc"][~inside] == 0.0)
    np.testing.assert_array_equal(gaps["disc"][inside], gaps["all"][inside])
    res = fit.fit_source(points, wall, 1, fit.SourceFitOptions(visible=disc))
    p, s = res.params, res.sigma
    assert res.converged
    assert abs(float(p.from_angle) - 0.8) < 4 * float(s.from_angle)
    assert abs(float(p.inverse_distance) - 1.6) < 4 * float(s.inverse_distance)


@pytest.mark.parametrize("q, sigma_q, sigma_angle", [(0.0, 0.01, 0.02), (0.5, 0.02, 0.01),
                                                     (2.5, 0.05, 0.03), (12.0, 0.5, 0.5)])
def test_light_spread_is_the_spread_of_the_lights_direction(q, sigma_q, sigma_angle):
    # Monte Carlo reference: draw (from_angle, inverse_distance) from the Gaussian of the
    # sigmas and take the rms angle of the unit vectors (cos a, sin a, q) / |.| from the
    # mean light's. 20000 draws: the rms is known to ~1%, and the first-order formula
    # holds to a few % while the sigmas stay small against 1 + q^2 (5% stated).
    rng = np.random.default_rng(11)
    a = rng.normal(0.3, sigma_angle, 20000)
    qq = rng.normal(q, sigma_q, 20000)
    u = np.stack([np.cos(a), np.sin(a), qq]) / np.sqrt(1 + qq * qq)
    mid = np.array([np.cos(0.3), np.sin(0.3), q]) / np.sqrt(1 + q * q)
    rms = np.sqrt(np.mean(np.arccos(np.clip(mid @ u, -1, 1)) ** 2))
    assert fit.source.light_spread(q, sigma_q, sigma_angle) == pytest.approx(rms, rel=0.05)


def test_a_light_the_ridges_do_not_pin_is_refused(monkeypatch):
    # A lamp inside fitted on its whole caustic is pinned to ~0.1 deg of direction; with
    # the limit set below that, the same fit is refused, and says why.
    wall = cf.Circle(300.0)
    truth = cf.Source.polar(0.8, 1.6, wall)
    curve = cf.caustics(wall, truth, theta_grid(3000), 1)
    clean = np.asarray(curve.points[0])[np.asarray(curve.drawn[0])]
    rng = np.random.default_rng(7)
    points = clean[rng.choice(len(clean), 600, replace=False)] + rng.normal(0, 0.3, (600, 2))
    res = fit.fit_source(points, wall, bounces=1)
    s = res.sigma
    spread = fit.source.light_spread(float(res.params.inverse_distance),
                                     float(s.inverse_distance), float(s.from_angle))
    assert res.converged and spread < fit.source.MAX_LIGHT_SPREAD / 10
    monkeypatch.setattr(fit.source, "MAX_LIGHT_SPREAD", spread / 2)
    res = fit.fit_source(points, wall, bounces=1)
    assert not res.converged and "do not pin the light" in res.message


def test_a_near_round_ellipse_walls_turned_map_is_taken_up_by_the_fit():
    """An ellipse wall's plane map is turned as its outline's angle, which a near-round
    outline does not pin (population scene 2026-26: b/a 0.966, 2.3 deg off, 6.6 px at the
    wall). Points of a lamp's caustic turned by that much, 0.3 px of noise (1 unit = 1
    px): with the frame's rotation prior alone (0.3 deg) the lamp comes out 6 sigmas off;
    with the outline's own turn uncertainty (``outline_turn_sigma``: 0.3 px over a - b)
    added, the fit turns the model by the caustic and the lamp is within 3 sigmas."""
    a, b = 163.4, 157.8
    wall = cf.Ellipse(a, b)
    truth = np.array([30.0, 20.0])
    clean = np.asarray(cf.caustics(wall, cf.Source.point(*truth), theta_grid(3000), 1)
                       .points[0])
    t = np.radians(2.3)
    turned = clean @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
    rng = np.random.default_rng(3)
    points = turned[rng.choice(len(clean), 600, replace=False)] + rng.normal(0, 0.3, (600, 2))
    ellipse = ImageEllipse.make((400.0, 400.0), (a, b), 0.0)
    m = Measurement(ellipse, plane_map(ellipse, wall), None, points)
    assert outline_turn_sigma(m, wall) == pytest.approx(0.3 / (a - b))
    assert outline_turn_sigma(dataclasses.replace(m, plane_map=plane_map(ellipse, cf.Circle(a))),
                              cf.Circle(a)) == 0.0
    settings = load_settings("estimate-source")
    z = {}
    for name, turn in (("prior alone", 0.0), ("with the outline's", outline_turn_sigma(m, wall))):
        res = fit.fit_source(points, wall, 1, fit_options(settings, wall, 1.0, turn))
        xy, cov = source_position(res.params, wall, res.covariance)
        z[name] = np.abs(xy - truth) / np.sqrt(np.diag(cov))
        assert res.converged
    assert z["prior alone"].max() > 4
    assert z["with the outline's"].max() < 3
    assert abs(np.degrees(float(res.params.rotation)) - 2.3) < 0.5


def test_a_converging_light_is_refused_with_what_to_try():
    """Converging light (inverse_distance below 0 by more than 3 sigmas) is no lamp and no
    sun: refused, naming the 3D window's packaged settings (a population lamp outside,
    2026-22, refused so without the window, is right with it: docs/benchmarks.md)."""
    light = lambda q, a: types.SimpleNamespace(inverse_distance=q, from_angle=a)  # noqa: E731
    ok, message = fit.source._light_verdict(light(-0.15, 0.7), light(0.008, 0.005))
    assert not ok and "converges" in message and "settings light-3d" in message
    assert fit.source._light_verdict(light(-0.01, 0.7), light(0.008, 0.005)) == (True, "")


@pytest.mark.parametrize("q, sq, refused", [(1.0000068, 0.0007, True), (0.998, 0.001, True),
                                            (1.05, 0.01, False), (0.9, 0.02, False)])
def test_a_lamp_on_the_wall_is_refused(q, sq, refused):
    """A lamp within 3 of its sigmas of the wall (inverse_distance 1) is neither inside nor
    outside: refused, naming what to try (the first case is bench_oblique's
    t20-pp0-lamp_inside-0 with the window before it drew its edges: 225 px off)."""
    light = lambda q, a: types.SimpleNamespace(inverse_distance=q, from_angle=a)  # noqa: E731
    ok, message = fit.source._light_verdict(light(q, 0.7), light(sq, 0.002))
    assert ok is not refused
    if refused:
        assert "on the wall" in message and "settings light-3d" in message
        # a fit that had the window is not told to try it
        ok, message = fit.source._light_verdict(light(q, 0.7), light(sq, 0.002), True)
        assert "on the wall" in message and "light-3d" not in message


@pytest.mark.parametrize("shift_sigmas, refused", [(1.0, False), (12.0, True)])
def test_a_caustic_that_fits_only_with_the_outline_moved_far_is_refused(shift_sigmas, refused):
    """The ridge points of a lamp's caustic moved off the outline's frame by a known
    shift, in units of the frame's prior sigma (0.005 R): 1 sigma is the outline's own
    inaccuracy, and the fit takes it up; 12 sigmas is a caustic that is not this
    outline's (population 24680-0002: the frame turned 28 deg and shifted 11 sigmas),
    refused with the part that moved and how far (``MAX_FRAME_SIGMAS`` = 5)."""
    wall = cf.Circle(300.0)
    truth = cf.Source.polar(0.8, 1.6, wall)
    curve = cf.caustics(wall, truth, theta_grid(3000), 1)
    clean = np.asarray(curve.points[0])[np.asarray(curve.drawn[0])]
    rng = np.random.default_rng(7)
    shift = shift_sigmas * 0.005 * 300.0 * np.array([0.6, -0.8])
    points = (clean[rng.choice(len(clean), 600, replace=False)] + rng.normal(0, 0.3, (600, 2))
              + shift)
    res = fit.fit_source(points, wall, bounces=1)
    assert res.converged is not refused
    if refused:
        assert "frame shifted" in res.message and "of its sigmas" in res.message
        z = float(res.message.split("shifted ")[1].split(" of")[0])
        assert 0.8 * 0.8 * shift_sigmas < z <= shift_sigmas * 1.05  # the larger component
        # unchecked (fit-cavity's settings: a start wall's shape is not the truth)
        unchecked = fit.fit_source(points, wall, 1, fit.SourceFitOptions(max_frame_sigmas=np.inf))
        assert unchecked.converged and unchecked.message == ""
    else:
        assert res.message == ""
        assert np.allclose(np.asarray(res.params.shift), shift, atol=0.2 * np.abs(shift).max())


@pytest.mark.parametrize("noise_px, widths, limit, refused", [
    (0.4, [1.6, 1.5, 1.7], 2.0, False),   # a right fit (population 2026-0000: 0.25 widths)
    (1.8, [1.8, 1.7, 1.9], 2.0, False),   # the most a right fit scattered (24680-0003: 0.98)
    (5.2, [1.5, 1.4, 1.6], 2.0, True),    # 13579-0011: 13 of 25 points, a lamp fitted as the sun
    (3.2, [1.5, 1.6, 1.4], 2.0, True),    # just beyond two widths
    (1.9, [0.3, 0.4], 2.0, False),        # narrow ridges: the width counts as at least 1 px
    (5.2, [1.5], 0.0, False),             # 0: unchecked (fit-cavity's settings)
])
def test_ridge_points_that_scatter_more_than_a_ridge_is_wide_are_no_caustic(
        noise_px, widths, limit, refused):
    """A ridge point is placed to a fraction of its width; points that scatter about the
    best-fitting caustic by more than that width are mostly not on it."""
    why = scattered_ridges(noise_px, np.asarray(widths), limit)
    assert (why is not None) is refused
    if refused:
        assert why.startswith("no caustic ridges found: the ridge points scatter")
        assert f"{noise_px:.1f} px" in why
