"""The source fit's sigmas with a systematic offset of the ridges (``ridge_bias``).

The points are the model caustic's (a lamp outside a circle, two orders, 4000 first-hit
samples), moved by 0.06 mm (0.5 px at 8 px/mm) along each order's normal on the side of
its curvature, the normal from a central difference of the dense samples (not the fit's
own normal), and jittered by Gaussian noise of 0.03 mm. Averaged over 1000 points the
noise leaves the light a sigma too small to cover the offset's effect; with the offset's
own sigma given, the error must lie within 2.5 sigmas (a false failure ~1%).
"""

import math

import numpy as np
import pytest

import caustic_fit as cf
from caustic_fit import fit
from caustic_fit.optics.caustic import theta_grid
from caustic_fit.render import parse_scene

R = 40.0
OFFSET = 0.06  # mm
TRUE = {"from_deg": -12.0, "inverse_distance": 0.563}


def _offset_points(seed=1, per_order=500):
    tables = {"cavity": {"kind": "circle", "radius": R},
              "source": {"kind": "polar", "height": 1e4, **TRUE},
              "optics": {"reflectivity": 0.9, "bounces": 2}, "scene": {"wall_height": 1.0},
              "camera": {"kind": "orthographic", "width": 800, "height": 800,
                         "px_per_mm": 8.0}}
    scene = parse_scene(tables)
    curve = cf.caustics(scene.wall, scene.source, theta_grid(4000), 2)
    rng = np.random.default_rng(seed)
    out = []
    for c, drawn in zip(np.asarray(curve.points), np.asarray(curve.drawn)):
        ahead, behind = np.roll(c, -1, 0), np.roll(c, 1, 0)
        ok = drawn & np.roll(drawn, -1) & np.roll(drawn, 1)
        tangent = ahead - behind
        bend = ahead + behind - 2 * c  # towards the centre of curvature
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
        length = np.linalg.norm(normal, axis=1)
        ok &= length > 1e-9
        normal = normal / np.where(length > 0, length, 1.0)[:, None]
        normal *= np.where(np.sum(normal * bend, axis=1) < 0, -1.0, 1.0)[:, None]
        pick = rng.choice(np.flatnonzero(ok), per_order, replace=False)
        out.append(c[pick] + OFFSET * normal[pick] + rng.normal(0, 0.03, (per_order, 2)))
    return scene, np.concatenate(out)


@pytest.fixture(scope="module")
def offset_fit():
    scene, points = _offset_points()
    return fit.fit_source(points, scene.wall, 2, fit.SourceFitOptions(ridge_bias=OFFSET))


def _errors(res):
    return {"from_deg": (math.degrees(float(res.params.from_angle)) - TRUE["from_deg"],
                         math.degrees(float(res.sigma.from_angle))),
            "inverse_distance": (float(res.params.inverse_distance) - TRUE["inverse_distance"],
                                 float(res.sigma.inverse_distance))}


def test_the_ridges_offset_enters_the_sigmas(offset_fit):
    assert offset_fit.converged, offset_fit.message
    for name, (err, sigma) in _errors(offset_fit).items():
        assert abs(err) <= 2.5 * sigma, (name, err, sigma)


def test_the_noise_alone_would_have_been_confidently_wrong(offset_fit):
    # The same fit's sigma of inverse_distance without the offset's share: what the fit
    # reported before ridge_bias. The case is only a test if that sigma is dishonest.
    res = offset_fit
    err, sigma = _errors(res)["inverse_distance"]
    noise_only = math.sqrt(sigma**2 - res.bias_covariance[1, 1])
    assert abs(err) > 4 * noise_only, (err, noise_only)
