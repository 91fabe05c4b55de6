"""The plane's homography in oblique views (plane_homography) against the
render's sidecar truth: its camera's ``plane_homography`` and intrinsics."""

import cv2
import numpy as np
import pytest

from caustic_fit import render, truth
from caustic_fit.overlay import RECTIFIED_COLOR, draw_fit
from caustic_fit.photo import outline
from caustic_fit.photo.image import to_luminance
from caustic_fit.photo.plane import PlaneMap, circle_poses, plane_homography, pose_homography


def oblique_scene(tilt_deg, focal_px=900.0, distance=300.0):
    return render.parse_scene({
        "cavity": {"kind": "circle", "radius": 40.0},
        "source": {"kind": "point", "x": -70.0, "y": -120.0, "height": 170.0},
        "optics": {"reflectivity": 0.85, "bounces": 2}, "scene": {"wall_height": 40.0},
        "camera": {"kind": "pinhole", "width": 800, "height": 600, "focal_px": focal_px,
                   "distance": distance, "tilt_deg": tilt_deg, "target": [0.0, 0.0, 20.0]},
        "render": {"rays": 4_000_000, "seed": 8}})


def disc_points(R, rings=9, n=120):
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.linspace(0, R, rings)
    return (r[:, None, None] * np.stack([np.cos(th), np.sin(th)], -1)[None]).reshape(-1, 2)


def ellipse(doc):
    return outline.ImageEllipse.make(doc["center_px"], doc["semi_axes_px"], doc["angle_deg"])


def errors(pmap, H_true, R):
    """Max pixel error of cavity points over the plane's disc, and max plane error / R."""
    xy = disc_points(R)
    px = PlaneMap(np.asarray(H_true), "truth").to_image(xy)
    return (np.abs(pmap.to_image(xy) - px).max(),
            np.abs(pmap.to_plane(px) - xy).max() / R)


@pytest.mark.parametrize("tilt", [20.0, 32.0, 40.0])
def test_homography_from_the_true_outline(tilt):
    """From the exact image ellipses (the sidecar's fits to the projected footprint) the
    closed form must reproduce the true homography; the tolerance (0.01 px, 1e-5 R) is the
    float32 precision of those fits, far below any outline's error. The other pose of the
    two-fold ambiguity is off by many pixels, so the choice is tested too: with the rim,
    and without it (an upright camera looking down)."""
    scene = oblique_scene(tilt)
    cam = truth.camera_dict(scene)
    K, H = np.array(cam["K"]), cam["plane_homography"]
    plane = ellipse(truth.outline(scene, 0.0)["ellipse"])
    rim = ellipse(truth.outline(scene, scene.wall_height)["ellipse"])
    for r in (rim, None):
        px, rel = errors(plane_homography(plane, scene.wall, K, r), H, 40.0)
        assert px < 0.01 and rel < 1e-5
    both = [pose_homography(K, u, c, np.zeros(2))
            for u, c in circle_poses(plane, K, 40.0)]
    assert max(errors(PlaneMap(h, "homography"), H, 40.0)[0] for h in both) > 5.0


def test_circle_poses_contain_the_true_pose():
    """One of the two closed-form poses is the camera's: the plane's up normal and the
    circle's centre in camera coordinates, against the sidecar's rvec and tvec."""
    import cv2

    scene = oblique_scene(32.0)
    cam = truth.camera_dict(scene)
    Rwc = cv2.Rodrigues(np.array(cam["rvec"]))[0]
    plane = ellipse(truth.outline(scene, 0.0)["ellipse"])
    poses = circle_poses(plane, np.array(cam["K"]), 40.0)
    best = min(np.abs(u - Rwc[:, 2]).max() + np.abs(c - cam["tvec"]).max() / 300
               for u, c in poses)
    assert best < 1e-5


@pytest.fixture(scope="module")
def oblique_render():
    scene = oblique_scene(32.0)
    res = render.render(scene)
    return scene, to_luminance(res.image, gamma=scene.sensor["gamma"]), truth.sidecar(scene, res)


def test_oblique_render_outline_and_homography(oblique_render):
    """A small oblique render (tilt 32 deg, 4e6 rays): the floor's outline is found (not
    the rim, nor the cup's shadow on the table, a larger ellipse the rim rule once took),
    and the homography from it maps the plane within 1 px and 1% of R of the truth.
    Measured: 0.60 px, 0.62% of R, from an outline centre 0.44 px off (the renders'
    aliased floor edge, see test_outline); exact ellipses give 1e-5 px (test above)."""
    scene, lum, doc = oblique_render
    plane, rim = outline.find_outlines(lum)
    t = ellipse(doc["outline"]["plane"]["ellipse"])
    assert np.hypot(*np.subtract(plane.center, t.center)) < 1.0
    assert rim is not None
    pmap = plane_homography(plane, scene.wall, np.array(doc["camera"]["K"]), rim)
    px, rel = errors(pmap, doc["camera"]["plane_homography"], 40.0)
    print(plane, t, px, rel)
    assert px < 1.0 and rel < 0.01


def test_plane_homography_refuses_a_non_circular_wall():
    from caustic_fit.errors import InputError
    from caustic_fit.specs import wall_from_spec

    e = outline.ImageEllipse.make((400, 300), (120, 100), 0)
    with pytest.raises(InputError, match="circular"):
        plane_homography(e, wall_from_spec("ellipse:a=40,b=30"), np.eye(3))


def test_photo_ridges_maps_an_oblique_view_by_its_homography(oblique_render):
    """The photo commands' path (``pipeline.measure.photo_ridges``): with a camera the oblique view
    gets the plane's homography (within the 1 px of the test above); without one, the
    homography of a focal length read off the floor and the wall's top
    (``photo.uncalibrated.coaxial_floor``), within 1 px too, its focal length within 3
    of its sigmas of the render's 900 px, and the tilt within 1 deg of the render's 32."""
    from caustic_fit.photo.calibration import Camera
    from caustic_fit.pipeline.measure import photo_ridges

    scene, lum, doc = oblique_render
    cam = Camera(np.array(doc["camera"]["K"]), np.zeros(5), lum.shape[::-1])
    _, pmap, _ = photo_ridges(lum, scene.wall, camera=cam)
    assert pmap.kind == "homography"
    assert errors(pmap, doc["camera"]["plane_homography"], 40.0)[0] < 1.0
    assert pmap.perspective.focal.origin == "camera file"
    _, bare, _ = photo_ridges(lum, scene.wall)
    assert bare.kind == "homography"
    assert errors(bare, doc["camera"]["plane_homography"], 40.0)[0] < 1.0
    focal = bare.perspective.focal
    assert focal.origin == "two circles"
    assert abs(focal.f_px - 900.0) < 3 * focal.sigma_px
    for m in (pmap, bare):
        assert m.perspective.tilt_deg(m.H) == pytest.approx(32.0, abs=1.0)


def test_photo_ridges_predicts_a_floor_the_candidates_miss():
    """The same oblique cup rendered with 6e6 rays: the floor's edge (half hidden behind
    the near wall) is not among the RANSAC candidates, and the outline finder alone takes
    the rim band's inner edge (more than 10 px from the floor's centre). With the camera, ``photo_ridges`` predicts the floor from the rim's pose
    (``uncalibrated.coaxial_floor`` with the camera's focal length): its centre within 1 px of the sidecar's, and the
    homography within 1 px over the plane's disc, as from the found floor above."""
    from caustic_fit.photo.calibration import Camera
    from caustic_fit.pipeline.measure import photo_ridges

    scene = oblique_scene(32.0)
    res = render.render(scene, rays=6_000_000)
    lum, doc = to_luminance(res.image, gamma=scene.sensor["gamma"]), truth.sidecar(scene, res)
    t = ellipse(doc["outline"]["plane"]["ellipse"])
    alone, _ = outline.find_outlines(lum)
    assert np.hypot(*np.subtract(alone.center, t.center)) > 10  # what the finder gives
    cam = Camera(np.array(doc["camera"]["K"]), np.zeros(5), lum.shape[::-1])
    found, pmap, _ = photo_ridges(lum, scene.wall, camera=cam)
    assert np.hypot(*np.subtract(found.center, t.center)) < 1.0
    assert errors(pmap, doc["camera"]["plane_homography"], 40.0)[0] < 1.0


def thin_rim_scene():
    """Scene 5 of population 2026 (``pipeline.population.draw_scene``), at fewer rays: a
    circle 18.5 mm deep seen at 19 deg, its rim a 0.7 mm ring with no band."""
    from caustic_fit.pipeline.population import draw_scene

    tables, _ = draw_scene(2026, 5)
    return render.parse_scene({**tables, "render": {"rays": 4_000_000, "seed": 5}})


def test_a_thin_rim_seen_all_round_is_not_taken_for_the_floor():
    """The outline finder takes the thin rim's ring for the floor (its centre within 3 px
    of the sidecar's rim, the scene's camera projected; mapped as the floor, it once gave
    a lamp 35 px off at 9 sigmas). The rim is seen all round, the floor's near half hides
    behind the wall: ``seen_all_round`` says so of the ring found and of the sidecar's
    floor, and, no floor's edge showing below the ring, ``photo_ridges`` refuses with
    that reason rather than map the rim."""
    from caustic_fit.errors import OutlineNotFound
    from caustic_fit.photo.calibration import Camera
    from caustic_fit.pipeline.measure import photo_ridges

    scene = thin_rim_scene()
    res = render.render(scene)
    lum, doc = to_luminance(res.image, gamma=scene.sensor["gamma"]), truth.sidecar(scene, res)
    K = np.array(doc["camera"]["K"])
    rim, floor = (ellipse(doc["outline"][k]["ellipse"]) for k in ("rim", "plane"))
    found, _ = outline.find_outlines(lum)
    assert np.hypot(*np.subtract(found.center, rim.center)) < 3.0
    assert np.hypot(*np.subtract(found.center, floor.center)) > 20.0
    assert outline.seen_all_round(lum, found, K, 40.0)
    assert not outline.seen_all_round(lum, floor, K, 40.0)
    cam = Camera(K, np.zeros(5), lum.shape[::-1])
    with pytest.raises(OutlineNotFound, match="seen all round, as the rim is"):
        photo_ridges(lum, scene.wall, camera=cam)


def test_estimate_source_without_a_camera_file_is_right_on_an_oblique_render(oblique_render,
                                                                             tmp_path):
    """estimate-source on the 32 deg render, with its camera file and without: the lamp
    outside (from -120.26 deg, inverse_distance 0.288) within 0.5 deg (the population's
    bound for a light outside) and 2 sigmas, its inverse distance within 2 sigmas (the
    near rim's ridges, left in the mask, loosen it: 0.227 +- 0.098 either way), the two
    alike. Without the file the JSON says the focal length came from the two circles,
    the tilt is within 1 deg, and the sigmas of the focal length and the principal point
    widen the azimuth's."""
    from caustic_fit.photo.calibration import Camera
    from caustic_fit.pipeline import load_settings
    from caustic_fit.pipeline.estimate import estimate_photo

    scene, lum, doc = oblique_render
    settings = load_settings("estimate-source")
    cam = Camera(np.array(doc["camera"]["K"]), np.zeros(5), lum.shape[::-1])
    fits = [estimate_photo(lum, scene.wall, settings, scene.bounces, camera=c)
            for c in (cam, None)]
    docs = [pf.doc for pf in fits]
    for d in docs:
        s = d["source"]
        assert d["fit"]["converged"]
        err = (s["from_deg"] - (-120.256) + 180) % 360 - 180
        assert abs(err) < 0.5 and abs(err) < 2 * s["sigma"]["from_deg"] + 1e-9
        assert abs(s["inverse_distance"] - 0.288) < 2 * s["sigma"]["inverse_distance"]
    assert docs[0]["view"]["focal"]["origin"] == "camera file"
    assert docs[1]["view"]["focal"]["origin"] == "two circles"
    assert docs[1]["view"]["tilt_deg"] == pytest.approx(32.0, abs=1.0)
    assert docs[1]["source"]["sigma"]["from_deg"] > docs[0]["source"]["sigma"]["from_deg"]
    # The overlay draws the wall's foot through the map along the true floor's edge (the
    # caustics and ridge points drawn after it cover some), and not elsewhere: at 0.7 R.
    draw_fit(tmp_path / "fit.png", fits[1])
    im = cv2.imread(str(tmp_path / "fit.png")).astype(int)
    th = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    truth_map = PlaneMap(np.asarray(doc["camera"]["plane_homography"]), "truth")

    def green_along(radius):
        uv = truth_map.to_image(radius * np.stack([np.cos(th), np.sin(th)], -1))
        return np.mean([np.abs(im[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2].reshape(-1, 3)
                               - RECTIFIED_COLOR).sum(axis=1).min() < 60 for u, v in uv])

    assert green_along(40.0) > 0.75 and green_along(28.0) < 0.2
