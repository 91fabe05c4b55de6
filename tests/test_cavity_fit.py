"""The joint wall fit (caustic_fit.cavity_fit) on ridge points with known truth.

The points are sampled from the model's caustics of a known wall and two known lamps and
jittered with Gaussian noise (0.03 at R = 40, i.e. 0.25 px at 8 px/mm). As in the
pipeline, each photo's source is first fitted with the starting wall held (the outline's
wall), and one photo's points are given in a frame whose scale is off (the outline's
scale error, which the joint fit must absorb in that photo's frame, not in the wall:
the wall's size is the start's, the spec's).

The fits compile the joint solver (minutes on 2 cores), so they are behind the ``slow``
marker (``pytest -m slow tests/test_cavity_fit.py``); the default suite has the cheap
parts.
"""

import numpy as np
import pytest

import caustic_fit as cf
from caustic_fit import fit
from caustic_fit.fit.cavity import fit_cavity, shape_of, stack_problems, wall_of
from caustic_fit.optics.caustic import theta_grid


def _photos(truth, start, lamps, frame_scales, points=1000, seed=0):
    """Per photo: model points of ``truth``'s two-bounce caustics from a lamp, in a frame
    scaled by ``frame_scales[i]``, and the source fitted with ``start`` held."""
    problems, sources = [], []
    for i, ((x, y), scale) in enumerate(zip(lamps, frame_scales)):
        c = cf.caustics(truth, cf.Source.point(x, y), theta_grid(4000), 2)
        pts = np.asarray(c.points).reshape(-1, 2)[np.asarray(c.drawn).ravel()]
        rng = np.random.default_rng(seed + i)
        pts = pts[rng.choice(len(pts), points, replace=False)]
        pts = (pts + rng.normal(0, 0.03, pts.shape)) * scale
        r = fit.fit_source(pts, start, 2, fit.SourceFitOptions(samples=360))
        assert r.converged, r.message
        problems.append(r.problem)
        sources.append(r.params)
    return problems, sources


def support_error(wall, truth, samples=720):
    """RMS of h - h_true, each about its own centre, as a fraction of the mean radius."""
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    n = np.stack([np.cos(theta), np.sin(theta)], -1)
    own = lambda w: np.asarray(w.support(theta)) - n @ np.asarray(w.pose.center)  # noqa: E731
    return float(np.sqrt(np.mean((own(wall) - own(truth)) ** 2)) / float(truth.mean_radius()))


def test_shape_vector_round_trip():
    ellipse = cf.Ellipse(42.0, 38.0, pose=cf.Pose((1.0, -2.0), 0.3))
    back = wall_of(shape_of(ellipse), ellipse)
    assert np.allclose([back.a, back.b, back.pose.rotation], [42.0, 38.0, 0.3])
    assert np.allclose(back.pose.center, (1.0, -2.0))
    fourier = cf.Fourier(40.0, [0.3, 0.25, -0.2], [-0.2, 0.2, 0.3], pose=cf.Pose((0.5, 0.0)))
    shape = shape_of(fourier)
    assert np.allclose(shape, [40.0, 0.3, 0.25, -0.2, -0.2, 0.2, 0.3])
    theta = np.linspace(-3, 3, 50)
    assert np.allclose(wall_of(shape, fourier).support(theta), fourier.support(theta))


def test_stacked_photos_are_padded_with_weight_zero():
    wall = cf.Circle(40.0)
    a = fit.make_problem(np.zeros((300, 2)), wall, 2)  # 512 rows
    b = fit.make_problem(np.zeros((600, 2)), wall, 2)  # 1024 rows
    stacked = stack_problems([a, b])
    assert stacked.points.shape == (2, 1024, 2)
    assert np.asarray(stacked.weight).sum(axis=1).tolist() == [300.0, 600.0]


def test_fit_cavity_refuses_a_family_it_cannot_fit():
    with pytest.raises(ValueError, match="Ellipse or a Fourier"):
        fit_cavity([], cf.Circle(40.0), [])


@pytest.mark.slow  # about two minutes on 2 cores, nearly all of it compiling the joint solver
def test_fit_cavity_recovers_an_ellipse_from_two_sources():
    """The start is an ellipse 0.4% and 0.5 deg off, of the true mean radius to 0.05%; the
    second photo's points are in a frame 0.4% too large (an outline's scale error, larger
    than the acceptance's 0.2%). The axes must land within 0.2% (the start's size error
    limits them to about 0.05%) and the second frame's scale must take up the 0.4%."""
    truth = cf.Ellipse(42.0, 38.0, pose=cf.Pose((0, 0), np.radians(30)))
    start = cf.Ellipse(42.15, 37.9, pose=cf.Pose((0, 0), np.radians(29.5)))
    problems, sources = _photos(truth, start, [(12.0, 6.0), (-8.0, -15.0)], (1.0, 1.004))
    res = fit_cavity(problems, start, sources)
    assert res.converged and res.cost <= res.start_cost
    a, b, angle = res.shape
    assert abs(a / 42.0 - 1) < 2e-3 and abs(b / 38.0 - 1) < 2e-3
    assert abs(np.degrees(angle) - 30.0) < 0.1
    assert abs(float(res.wall.mean_radius()) / float(start.mean_radius()) - 1) < 1e-4
    scale = [float(np.expm1(s.log_scale)) for s in res.sources]
    assert abs((1 + scale[1]) / (1 + scale[0]) - 1.004) < 5e-4
    assert np.all(res.shape_sigma > 0) and np.all(np.isfinite(res.shape_sigma))


@pytest.mark.slow  # about 4 minutes on 2 cores, most of it compiling the Fourier solvers
def test_fit_cavity_recovers_a_fourier_wall_from_two_sources():
    """An order-4 wall with deformations of about 1% of R at each order (the acceptance's
    wall), started from its order-2 part (what an ellipse outline gives): the start's
    curvature is off by up to 20%, so each photo's source fitted with it is far off
    (degrees, and 0.1-0.2 in inverse_distance), and the joint fit from there alone went
    wrong on most such walls. With its search (sources at a wide scale, a grid over orders
    3 and 4) it must bring the support function's RMS error under the acceptance's 0.1%
    of R, well below the start's, and the second photo's frame must
    take up its 0.5% scale error."""
    truth = cf.Fourier(40.0, [0.3, 0.25, -0.2], [-0.2, 0.2, 0.3])
    start = cf.Fourier(40.0, [0.3, 0.0, 0.0], [-0.2, 0.0, 0.0])
    problems, sources = _photos(truth, start, [(14.0, -6.0), (-10.0, 12.0)], (1.0, 0.995))
    res = fit_cavity(problems, start, sources)
    assert res.converged and res.cost <= res.start_cost, res.message
    before, after = support_error(start, truth), support_error(res.wall, truth)
    assert before > 5e-3
    assert after < 1e-3 and after < before / 10
    assert np.all(res.inliers > 0.95)  # the caustics pass through the points
    assert abs(float(np.expm1(res.sources[1].log_scale)) + 0.005) < 5e-4  # in the frame
    assert np.all(res.shape_sigma > 0) and np.all(np.isfinite(res.shape_sigma))


def test_a_start_whose_order_two_part_is_not_convex_is_not_searched_from():
    """A strongly elongated wall held convex by its order-4 term: without it, no convex
    wall; the fallback's test (needs_search of the order-2 part) says no search instead
    of raising."""
    from caustic_fit.fit import cavity

    wall = cf.Fourier(1.0, [0.4, 0.0, -0.03], [0.0, 0.0, 0.0])
    assert cavity._order_two(wall) is None
    assert not cavity.needs_search(cavity._order_two(wall))


def test_a_photo_fitted_wide_hands_its_own_cauchy_scale_to_the_joint_fit(monkeypatch):
    """estimate_cavity_photo fits a photo whose start lacks orders above 2 at the search's
    Cauchy scale, and must hand the joint fit the fit's own (settings' scale times R): a
    review found the search's handed on, ten times too wide."""
    import dataclasses as dc

    import equinox as eqx
    import jax.numpy as jnp

    from caustic_fit.pipeline import cavity as pc
    from caustic_fit.pipeline import load_settings

    class Problem(eqx.Module):
        robust_scale: jnp.ndarray

    @dc.dataclass
    class Fit:
        problem: Problem

    @dc.dataclass
    class Photo:
        fit: Fit
        wall: object

    settings = load_settings("fit-cavity")
    wall = cf.Fourier(40.0, [0.3, 0.0, 0.0], [-0.2, 0.0, 0.0])
    used = []

    def estimate(lum, start, st, *args, **kwargs):
        used.append(st.robust.scale)
        return Photo(Fit(Problem(jnp.asarray(st.robust.scale * 40.0))), start)

    monkeypatch.setattr(pc, "outline_start", lambda *a, **k: (None, wall))
    monkeypatch.setattr(pc, "estimate_photo", estimate)
    out = pc.estimate_cavity_photo(None, wall, settings, "fourier", 4)
    assert used == [pc.SEARCH_SCALE]
    assert float(out.fit.problem.robust_scale) == pytest.approx(settings.robust.scale * 40.0)


@pytest.mark.slow  # 531 s in the default suite beside the other worker (125 s warm alone)
def test_fit_cavity_searches_when_a_start_with_lobes_ends_short():
    """A start that has its higher orders (as a traced outline's has) but the wrong ones:
    the acceptance's wall with its order-3 and order-4 lobes turned over. From it the
    stages alone end in a wrong basin (scratch run: 35% of photo 2's points on the
    caustics, 2% of R off); by default the search then runs from its order-2 part and
    must reach the acceptance's 0.1% of R, in more than one try."""
    truth = cf.Fourier(40.0, [0.3, 0.25, -0.2], [-0.2, 0.2, 0.3])
    start = cf.Fourier(40.0, [0.3, -0.25, 0.2], [-0.2, -0.2, -0.3])
    problems, sources = _photos(truth, start, [(14.0, -6.0), (-10.0, 12.0)], (1.0, 0.995))
    res = fit_cavity(problems, start, sources)
    assert res.converged, res.message
    assert res.tries >= 2
    assert support_error(res.wall, truth) < 1e-3
    assert np.all(res.inliers > 0.95)


def _fit_cavity_command(tmp_path, capsys, scenes, family):
    """``caustic-fit fit-cavity`` on the renders of model/scenes/cavity/{scenes}-1 and -2,
    given a circle of the wall's mean radius: its JSON document (asserted converged over
    both photos) and the last scene."""
    import json

    from caustic_fit import render
    from caustic_fit.cli import main

    photos = []
    for name in (f"{scenes}-1", f"{scenes}-2"):
        scene = render.load_scene(render.scene_path(f"cavity/{name}"))
        photos.append(tmp_path / f"{name}.png")
        render.write_image(photos[-1], render.render(scene).image, scene)
    out = tmp_path / "wall.json"
    code = main(["fit-cavity", *map(str, photos),
                 "--cavity", f"circle:radius={float(scene.wall.mean_radius())}",
                 "--family", family, "--json", str(out)])
    capsys.readouterr()
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["fit"]["converged"] and doc["fit"]["photos"] == 2
    return doc, scene


@pytest.mark.slow  # about two minutes on 2 cores: two renders, two source fits, the joint fit
def test_fit_cavity_command_recovers_an_ellipse_from_two_renders(tmp_path, capsys):
    """``caustic-fit fit-cavity`` end to end on the two renders of model/scenes/cavity/
    (an ellipse a = 44, b = 36 mm at 25 deg, the lamp in two places), given a circle of the
    ellipse's mean radius (the size) and the family: the axes within the acceptance's
    0.2% of the scene files' values, the angle within 0.1 deg, and the JSON's support
    function in pixels agreeing with the true ellipse's (8 px/mm) within 0.2% of R."""
    doc, scene = _fit_cavity_command(tmp_path, capsys, "ellipse", "ellipse")
    truth = scene.wall
    wall = doc["cavity"]
    assert abs(wall["a"] / float(truth.a) - 1) < 2e-3
    assert abs(wall["b"] / float(truth.b) - 1) < 2e-3
    assert abs((wall["angle_deg"] - np.degrees(float(truth.pose.rotation)) + 90) % 180 - 90) < 0.1
    theta = np.radians(doc["support_px"]["theta_deg"])
    true_h = np.asarray(truth.support(theta)) * float(scene.camera.scale)
    R_px = float(truth.mean_radius()) * float(scene.camera.scale)
    assert np.max(np.abs(np.asarray(doc["support_px"]["h"]) - true_h)) < 2e-3 * R_px


@pytest.mark.slow  # about five minutes on 2 cores: two renders, two source fits, the joint fit
def test_fit_cavity_command_recovers_a_fourier_wall_from_two_renders(tmp_path, capsys):
    """``caustic-fit fit-cavity`` end to end on the two renders of an order-4 Fourier wall
    in model/scenes/cavity/ (deformations of about 1% of R; the lamp in two places), given
    a circle of the wall's mean radius and the family: the support function in pixels
    (about the fitted centre) within issue 15's RMS bound of 0.01% of R of the true wall's
    (8 px/mm), the traced outlines' start (bench_fit_cavity: 0.02% of R) taken further by
    the caustics. With the outlines' ellipses as the start this failed (session 16)."""
    doc, scene = _fit_cavity_command(tmp_path, capsys, "fourier", "fourier:order=4")
    truth = scene.wall
    theta = np.radians(doc["support_px"]["theta_deg"])
    n = np.stack([np.cos(theta), np.sin(theta)], -1)
    scale = float(scene.camera.scale)
    true_h = (np.asarray(truth.support(theta)) - n @ np.asarray(truth.pose.center)) * scale
    R_px = float(truth.mean_radius()) * scale
    rms = np.sqrt(np.mean((np.asarray(doc["support_px"]["h"]) - true_h) ** 2))
    assert rms < 1e-4 * R_px
