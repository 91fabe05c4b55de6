"""The wall's curve laid onto top-down renders of lobed (Fourier) walls (register_wall),
against the render's camera: the true map from the cavity frame to pixels."""

import numpy as np
import pytest

from caustic_fit import render, specs
from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.image import to_luminance
from caustic_fit.photo.outline import find_outlines
from caustic_fit.photo.plane import footprint_ellipse, plane_map
from caustic_fit.photo.register import register_wall, trace_outline
from caustic_fit.pipeline import load_settings, measure, population
from caustic_fit.pipeline.cavity import TRACE_ORDER, outline_wall, traced_wall
from caustic_fit.pipeline.measure import photo_ridges, similarity_map
from caustic_fit.truth import map_error


def lobed_scene(rim_mm, turn_deg, albedo):
    """A Fourier wall of lobes 2.5% and 2% of R (orders 3 and 4), turned in the picture."""
    return render.parse_scene({
        "cavity": {"kind": "fourier", "r0": 40.0, "c3": 0.6, "s3": 0.8, "c4": -0.3, "s4": 0.72},
        "source": {"kind": "point", "x": 9.0, "y": -6.0, "height": 70.0},
        "optics": {"reflectivity": 0.8, "bounces": 2}, "scene": {"wall_height": 30.0},
        "camera": {"kind": "orthographic", "width": 600, "height": 600, "px_per_mm": 6.0,
                   "center_px": [290.0, 312.0], "rotation_deg": turn_deg},
        "sensor": {"psf_sigma_px": 1.2, "read_noise": 0.01},
        "extras": {"rim_width_mm": rim_mm, "floor_albedo": albedo},
        "render": {"rays": 1_500_000, "seed": 3}})


# A rim band 2.4 mm (14 px) wide, or none; the floor darker or brighter than the rim.
# The wide band and the thin one in the default suite (the thin one is the hardest: its
# two edges 7 px apart); no band at all with -m slow.
CASES = [pytest.param((2.4, 37.0, 0.15), id="band"),
         pytest.param((0.0, -118.0, 0.4), id="no-band", marks=pytest.mark.slow),
         pytest.param((1.2, 200.0, 0.25), id="thin-band")]


@pytest.fixture(scope="module", params=CASES)
def lobed(request):
    scene = lobed_scene(*request.param)
    return scene, to_luminance(render.render(scene).image, gamma=scene.sensor["gamma"])


def test_register_finds_the_lobed_walls_map(lobed):
    """The centre within 0.3 px and the scale within 0.1% (the outline's refinement is
    good to 0.3 px and 0.2% on renders, bench_outline), and the turn, which only the lobes
    show, within 0.2 deg: the map within 1 px everywhere on the floor (the bound a lamp
    inside is judged by). The found ellipse's affine map is several px off (its axes
    follow no lobe): the registration is needed."""
    scene, lum = lobed
    ell, _ = find_outlines(lum)
    reg = register_wall(lum, scene.wall, ell)
    assert reg is not None and reg.support > 0.7
    H, cam = reg.plane_map.H, scene.camera
    turn = np.degrees(np.arctan2(-H[1, 0], H[0, 0]) - float(cam.rotation))
    assert np.hypot(*(H[:2, 2] - np.asarray(cam.center))) <= 0.3
    assert abs(np.hypot(*H[:2, 0]) / float(cam.scale) - 1) <= 1e-3
    assert abs((turn + 180) % 360 - 180) <= 0.2
    assert map_error(reg.plane_map, scene) <= 1.0
    assert map_error(plane_map(ell, scene.wall), scene) > 3.0


def test_photo_ridges_maps_a_lobed_wall_by_its_curve(lobed):
    scene, lum = lobed
    _, pmap, ridges = photo_ridges(lum, scene.wall)
    assert map_error(pmap, scene) <= 1.0
    assert len(ridges) > 100


def test_register_refuses_a_photo_without_the_wall():
    """A flat image with noise holds no edge along half the curve: None, not a guess."""
    scene = lobed_scene(0.0, 0.0, 0.2)
    lum = np.random.default_rng(0).normal(0.2, 0.01, (600, 600)).astype(np.float32)
    assert register_wall(lum, scene.wall, ImageEllipse.make((300, 300), (240, 240), 0)) is None


def test_register_holds_a_wall_whose_floor_is_half_lit():
    """Population scene 7777-6: a lamp outside lights the far part of the floor above the
    near rim's shadow, so the floor's edge turns polarity along a third of the wall; the
    median score of the coarse search ranked a placement 10 px off first (the true one
    fifth), and the photo was refused (as this render, with 2 M rays, was: three other
    seeds the old search held). The fine level's distinct placements, each refined, find
    it: the centre within 0.5 px and the scale within 0.3%; the turn,
    which only lobes of 2-3% of R show along the two thirds of the curve that hold an
    edge, to about 0.3 deg (0.9-1.1 px at the rim over three renders), which the source
    fit's frame correction takes up (its prior sigma is 0.3 deg): the map within 1.5 px."""
    tables, _ = population.draw_scene(7777, 6)
    scene = render.parse_scene({**tables, "render": {"rays": 2_000_000, "seed": 2}})
    lum = to_luminance(render.render(scene).image, gamma=scene.sensor["gamma"])
    _, _, a, b, _ = footprint_ellipse(scene.wall)
    ell, _ = find_outlines(lum, cavity_aspect=b / a)
    reg = register_wall(lum, scene.wall, ell)
    assert reg is not None
    H, cam = reg.plane_map.H, scene.camera
    assert np.hypot(*(H[:2, 2] - np.asarray(cam.center))) <= 0.5
    assert abs(np.hypot(*H[:2, 0]) / float(cam.scale) - 1) <= 3e-3
    assert map_error(reg.plane_map, scene) <= 1.5


def test_a_wall_to_be_fitted_is_mapped_by_its_outline_not_laid_onto_the_edges():
    """fit-cavity's photos: the lobed wall is what is fitted, and the start it is given
    (the outline's own ellipse as a Fourier wall) is no curve to lay onto the edges.
    ``measure(..., similarity=True)`` maps the photo by the outline's ellipse (the
    similarity map) and reads its ridges; laid onto the edges, the start found none along
    half its length, and fit-cavity refused both of bench_fit_cavity's Fourier photos."""
    scene = render.load_scene(render.scene_path("cavity/fourier-1"))
    lum = to_luminance(render.render(scene, rays=4_000_000).image, gamma=scene.sensor["gamma"])
    spec = specs.wall_from_spec(f"circle:radius={float(scene.wall.mean_radius())!r}")
    outline, _ = find_outlines(lum)
    start = outline_wall(outline, similarity_map(outline, spec), "fourier", 4)
    m = measure(lum, start, load_settings("fit-cavity"), outline, similarity=True)
    np.testing.assert_allclose(m.plane_map.H, similarity_map(outline, start).H)
    assert len(m.points) > 200


def _turned(wall, turn):
    """A Fourier wall's (c, s) (orders 2..K) in a frame turned by ``turn`` (rad): order k's
    phase by k turn (h(theta - turn))."""
    k = np.arange(2, 2 + wall.c.shape[0])
    z = (np.asarray(wall.c) + 1j * np.asarray(wall.s)) * np.exp(1j * k * turn)
    return z.real, z.imag


@pytest.mark.parametrize("c, s", [([0.3, 0.6, -0.3], [-0.2, 0.8, 0.72]),
                                  ([8.0, 0.3, -0.2], [0.0, 0.4, 0.2])])
def test_traced_wall_of_an_exact_curve(c, s):
    """A lobed wall's curve under a known similarity (7 px/mm, v down): the wall and the
    map back within 1e-4 mm and 1e-3 px (the support taken as the largest projection of
    4096 curve points, short of the true by R (pi / 4096)^2 / 2 = 1e-5 mm), a wall 20%
    out of round too (the anchor's perimeter then matters: a first-order inversion of
    Ramanujan's formula was 2e-4 off in scale)."""
    from caustic_fit.optics.wall import Fourier

    wall = Fourier(40.0, np.array(c), np.array(s))
    theta = np.linspace(-np.pi, np.pi, 4096, endpoint=False)
    xy = np.asarray(wall.point(theta))
    curve = np.array([310.0, 295.0]) + 7.0 * xy * np.array([1.0, -1.0])
    ell, got = traced_wall(curve, 40.0, 4)
    np.testing.assert_allclose(np.r_[got.c, got.s], np.r_[wall.c, wall.s], atol=1e-4)
    H = similarity_map(ell, got).H
    np.testing.assert_allclose(H[:2, 2], [310.0, 295.0], atol=1e-3)
    np.testing.assert_allclose(np.diag(H)[:2], [7.0, -7.0], rtol=1e-5)


def test_trace_outline_follows_the_lobes(lobed):
    """The outline traced with a free shape (fit-cavity's start for a lobed wall): the
    wall's lobes in the picture's frame (the truth's turned by the camera) within 0.03 mm
    (0.18 px at 6 px/mm: the refinement's accuracy on renders, bench_outline; measured
    0.005-0.012 mm), where the outline's ellipse as a wall has none (0.8-1 mm off), and the
    traced wall's map puts its curve within 0.5 px of the true floor edge."""
    scene, lum = lobed
    ell, _ = find_outlines(lum)
    order = scene.wall.c.shape[0] + 1
    curve = trace_outline(lum, ell, TRACE_ORDER * order)
    assert curve is not None
    anchor, wall = traced_wall(curve, float(scene.wall.mean_radius()), order)
    c, s = _turned(scene.wall, float(scene.camera.rotation))
    np.testing.assert_allclose(np.r_[wall.c, wall.s], np.r_[c, s], atol=0.03)
    ellipse_wall = outline_wall(ell, similarity_map(ell, scene.wall), "fourier", order)
    assert np.abs(np.r_[ellipse_wall.c, ellipse_wall.s] - np.r_[c, s]).max() > 0.5
    theta = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    got = similarity_map(anchor, wall).to_image(np.asarray(wall.point(theta)))
    true = np.asarray(scene.camera.project(np.c_[np.asarray(scene.wall.point(theta)),
                                                 np.zeros(720)]))
    # the traced frame is turned with the picture: compare the curves, not the points
    gap = np.min(np.linalg.norm(got[:, None] - true[None], axis=2), axis=1)
    assert gap.max() < 0.5


@pytest.mark.parametrize("kind", ["flat", "noise"])
def test_trace_outline_holds_no_curve_without_an_edge(kind):
    """A flat image and pure noise have no outline: the trace returns None (fit-cavity then
    starts from the ellipse), with no warning on the way."""
    import warnings

    rng = np.random.default_rng(0)
    lum = (np.zeros((200, 200)) if kind == "flat" else rng.random((200, 200))).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert trace_outline(lum, ImageEllipse.make((100.0, 100.0), (60.0, 50.0), 0.0), 8) is None


def test_traced_wall_of_a_curve_its_series_cannot_keep_convex_is_none():
    """A rounded square (half-side 150 px, corners of 20 px): its support cut at order 4
    rings below rho = 0 at the corners; ``traced_wall`` returns None (fit-cavity then
    starts from the ellipse) instead of raising, and order 2 still gives a wall."""
    t = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 130.0
    # each corner's quarter arc of radius 20 px: their convex hull is the rounded square
    pts = np.concatenate([k + 20.0 * np.stack([np.cos(t), np.sin(t)], 1)[
        (t >= i * np.pi / 2) & (t < (i + 1) * np.pi / 2)] for i, k in enumerate(corners)])
    curve = pts + np.array([300.0, 300.0])
    assert traced_wall(curve, 40.0, 4) is None
    assert traced_wall(curve, 40.0, 2) is not None


@pytest.mark.parametrize("off_px", [4.0, 9.0])
def test_trace_outline_from_a_start_some_px_off(off_px):
    """A disc (radius 220 px, brighter inside, 1% noise) traced from a circle ``off_px``
    too large: within 0.1 px of the disc's edge (the edge of an antialiased disc found to
    0.03-0.05 px in the review's runs), whatever the offset inside the widest search."""
    size, r, c = 560, 220.0, np.array([281.3, 278.6])
    v, u = np.mgrid[0:size, 0:size].astype(float)
    img = 0.1 + 0.5 * np.clip(r - np.hypot(u - c[0], v - c[1]) + 0.5, 0, 1)
    img += np.random.default_rng(1).normal(0, 0.01, img.shape)
    start = ImageEllipse.make(tuple(c), (r + off_px, r + off_px), 0.0)
    curve = trace_outline(img.astype(np.float32), start, 8)
    assert curve is not None
    assert np.abs(np.hypot(*(curve - c).T) - r).max() < 0.1
