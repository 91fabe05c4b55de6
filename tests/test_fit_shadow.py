"""The source fit with the light in 3D: ridge points only where the light reaches the plane.

The points are what a photo shows: the model caustic's, kept where
``caustic_fit.truth.lit_flags`` (the render kernel's chords and the scene's heights: not
``optics.lit``) says a 3D ray lands there, and the edges of each order's light near its
caustic, where 3D rays traced one by one (tests/reference_lit.py) stop landing. Near its
caustic point an edge runs along the caustic's tangent, where the order's rays crowd: it
is as bright as the caustic, and a render shows it as a ridge that goes on past the
caustic's lit end (bench_oblique's t20-pp0: 332 of 547 ridge points on it). Without it
the data end where the photo's would not, and the fit slid the window to end them there
(a low sun over a deep cup: inverse distance 0.058 +- 0.004, 15 of its sigmas off). All
are jittered with Gaussian noise of 0.03 mm (0.25 px at 8 px/mm). The fit must find the
azimuth, the inverse distance and the light's shadow again within 4 of its own sigmas (a
false failure rate of ~1e-4 each if the sigmas are honest).
"""

import dataclasses
import math

import equinox as eqx
import numpy as np
import pytest
import reference_lit as ref

import caustic_fit as cf
from caustic_fit import fit
from caustic_fit.optics.caustic import theta_grid
from caustic_fit.optics.lit import shadow_of
from caustic_fit.pipeline.estimate import COMPARABLE_CHI2, ambiguity_checked
from caustic_fit.pipeline.population import camera_of, judge
from caustic_fit.pipeline.roundtrip import trip
from caustic_fit.pipeline.settings import load_settings
from caustic_fit.render import parse_scene
from caustic_fit.truth import lit_flags

# Minutes of compiling from a cold cache (the shadowed solvers of three bounces): the
# default suite keeps the lit window's own tests (tests/test_lit.py).
pytestmark = pytest.mark.slow

R = 40.0
BASE = {"cavity": {"kind": "circle", "radius": R}, "optics": {"reflectivity": 0.9},
        "camera": {"kind": "orthographic", "width": 800, "height": 800, "px_per_mm": 8.0}}
# (source table, rim height W, bounces): a low sun over a deep cup (the first two orders
# in the rim's shadow), a sun over a shallow one, a lamp inside above the rim, a lamp
# outside.
SCENES = [
    ({"kind": "parallel", "from_deg": 17.2, "elevation_deg": 17.0}, 60.0, 3),
    pytest.param(({"kind": "parallel", "from_deg": -120.0, "elevation_deg": 40.0}, 25.0, 2),
                 marks=pytest.mark.slow),
    # a minute and more of compiling from a cold cache: the suite keeps the deep cup
    pytest.param(({"kind": "point", "x": 8.0, "y": -5.0, "height": 70.0}, 40.0, 2),
                 marks=pytest.mark.slow),
    pytest.param(({"kind": "point", "x": -90.0, "y": 40.0, "height": 80.0}, 30.0, 2),
                 marks=pytest.mark.slow),
]


# An edge is drawn as a photo shows it within this distance of its order's caustic point
# along the ray (the fit's own EDGE_BRIGHT), and not within the reference's step of
# the segment's ends, where it is not told from the next order's start.
EDGE_NEAR, END_TOL = 0.1 * R, 3e-3 * R


def _reference_light(source):
    if source["kind"] == "parallel":
        return {"kind": "sun", "from_angle": math.radians(source["from_deg"]),
                "elevation": math.radians(source["elevation_deg"])}
    return {"kind": "lamp", "x": source["x"], "y": source["y"], "H": source["height"]}


def _edge_points(source, height, bounces, curve, theta1):
    """(E, 2) the reference's farthest and nearest landings of each order on each ray,
    where they lie inside its segment and within ``EDGE_NEAR`` of its caustic point."""
    wall = {"kind": "circle", "radius": R, "cx": 0.0, "cy": 0.0, "rotation": 0.0}
    lam, drawn, chord = (np.asarray(v) for v in (curve.lam, curve.drawn, curve.chord))
    out = []
    for j in np.flatnonzero(np.asarray(curve.lit)):
        tr = ref.trace_heights(wall, _reference_light(source), height, float(theta1[j]),
                               bounces, heights=2001)
        for k in range(bounces):
            sel = np.flatnonzero(tr["order"] == k + 1)
            if not len(sel) or not drawn[k, j]:
                continue
            for i in (sel[np.argmax(tr["s"][sel])], sel[np.argmin(tr["s"][sel])]):
                s = tr["s"][i]
                if END_TOL < s < chord[k, j] - END_TOL and abs(s - lam[k, j]) <= EDGE_NEAR:
                    out.append(tr["land"][i])
    return np.reshape(out, (-1, 2))


def _points(tables, bounces, n=700, seed=3):
    scene = parse_scene(tables)
    theta1 = theta_grid(4000)
    curve = cf.caustics(scene.wall, scene.source, theta1, bounces)
    lit = lit_flags(scene, curve)
    edges = _edge_points(tables["source"], scene.wall_height, bounces, curve, theta1)
    clean = np.concatenate([np.asarray(curve.points)[lit], edges])
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(clean), min(n, len(clean)), replace=False)
    return scene, clean[pick] + rng.normal(0, 0.03, (len(pick), 2))


@pytest.fixture(scope="module", params=SCENES)
def shadowed_fit(request):
    source, height, bounces = request.param
    tables = {**BASE, "source": source, "scene": {"wall_height": height},
              "optics": {"reflectivity": 0.9, "bounces": bounces}}
    scene, points = _points(tables, bounces)
    options = fit.SourceFitOptions(samples=720, shadows=fit.shadow_grid(0.03, 13.0))
    return scene, fit.fit_source(points, scene.wall, bounces, options)


def test_shadowed_fit_recovers_the_light_in_3d(shadowed_fit):
    scene, res = shadowed_fit
    p, s = res.params, res.sigma
    q = 0.0 if scene.is_parallel else float(scene.source.inverse_distance(scene.wall))
    frm = float(scene.source.from_angle(scene.wall))
    shadow = shadow_of(q, R, scene.wall_height, scene.height, scene.elevation)
    assert res.converged, res.message
    turn = math.remainder(float(p.from_angle) - frm, 2 * math.pi)
    assert abs(turn) < 4 * float(s.from_angle)
    assert abs(float(p.inverse_distance) - q) < 4 * float(s.inverse_distance)
    if math.isfinite(shadow) and res.shadow_bounded:
        assert abs(float(p.log_shadow) - math.log(shadow)) < 4 * float(s.log_shadow)


def test_a_low_sun_over_a_deep_cup_bounds_its_shadow(shadowed_fit):
    """Only the third order is lit, and only in part: the window's two edges are seen, so
    the elevation is measured."""
    scene, res = shadowed_fit
    if not (scene.is_parallel and scene.wall_height > R):
        pytest.skip("the deep-cup scene only")
    assert res.shadow_bounded
    elevation = math.atan(scene.wall_height / (R * math.exp(float(res.params.log_shadow))))
    assert abs(math.degrees(elevation - scene.elevation)) < 2.0


def test_a_comparable_alternative_elsewhere_is_refused_as_ambiguous(shadowed_fit):
    _, res = shadowed_fit
    far = eqx.tree_at(lambda v: v.from_angle, res.params, res.params.from_angle + 0.5)
    unit = res.noise**2 / res.first_cost  # one chi^2 as a cost ratio (tau = 1)
    close = dataclasses.replace(res, alternatives=[(far, 1 + 0.5 * COMPARABLE_CHI2 * unit)])
    worse = dataclasses.replace(res, alternatives=[(far, 1 + 2 * COMPARABLE_CHI2 * unit)])
    same = dataclasses.replace(res, alternatives=[(res.params, 1 + 0.1 * unit)])
    checked = ambiguity_checked(close, 1.0)
    assert not checked.converged and checked.message.startswith("ambiguous")
    assert ambiguity_checked(worse, 1.0).converged
    assert ambiguity_checked(same, 1.0).converged  # the same light found twice


def test_an_alternative_drawing_the_same_caustics_widens_the_sigma(shadowed_fit):
    """A comparable alternative 4 sigmas away in azimuth moves the caustics at the points
    by about 4 / sqrt(P) of the noise: the photo cannot tell the two apart. The answer
    stands, and its sigma spans the alternative."""
    _, res = shadowed_fit
    step = 4 * float(res.sigma.from_angle)
    near = eqx.tree_at(lambda v: v.from_angle, res.params, res.params.from_angle + step)
    checked = ambiguity_checked(dataclasses.replace(res, alternatives=[(near, 1.0)]), 1.0)
    assert checked.converged
    assert float(checked.sigma.from_angle) >= step
    assert float(checked.sigma.inverse_distance) == pytest.approx(float(res.sigma.inverse_distance))


# A tilted view (bench_oblique's t20-pp0-lamp_inside-0): a lamp inside, 2.5 R above the
# floor of a cup 0.95 R deep, so that the first order's light stops landing well before
# its caustic: the photo's ridges run along that edge (the reflected light's inner
# boundary), and only the cusp is caustic.
TILTED = {
    "cavity": {"kind": "circle", "radius": R},
    "source": {"kind": "point", "x": -1.98, "y": 16.15, "height": 100.76},
    "optics": {"reflectivity": 0.85, "bounces": 2}, "scene": {"wall_height": 37.85},
    "camera": {"kind": "pinhole", "width": 800, "height": 800, "focal_px": 900.0,
               "distance": 217.85, "tilt_deg": 20.0, "principal_px": [399.5, 399.5]},
    "sensor": {"psf_sigma_px": 1.2, "read_noise": 0.01, "exposure": 0.4},
    "extras": {"floor_albedo": 0.3, "table_albedo": 0.4, "rim_width_mm": 2.0},
    "render": {"rays": 8_000_000, "seed": 1293274076},
}


def test_a_tilted_lamp_inside_seen_along_its_window_edge_is_right():
    """Rendered by the Monte Carlo renderer and estimated with the camera and the light's
    3D window: the lamp within issue 16's 2 px at a 20 deg tilt and within 3 of its
    sigmas, its height within issue 13's 5%. (Without the window's edges this photo's
    fit put the lamp on the wall, 225 px off, and without the window it is refused.)"""
    scene = parse_scene(TILTED)
    row = trip(scene, "tilted", load_settings("estimate-source", "light-3d"),
               camera=camera_of(scene))
    status, err, z = judge(row, inside=True)
    assert row["converged"], row.get("error") or row.get("message")
    assert err["position_px"] <= 2.0 and max(abs(z["x"]), abs(z["y"])) <= 3, (err, z)
    light = row["light_3d"]
    assert light["height"] == pytest.approx(TILTED["source"]["height"], rel=0.05), light
