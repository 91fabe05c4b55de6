"""Outline of the caustic plane on top-down renders, against the render's sidecar truth."""

import numpy as np
import pytest

from caustic_fit import render, truth
from caustic_fit.errors import InputError
from caustic_fit.photo import outline
from caustic_fit.photo.ellipse import ImageEllipse, parse_outline
from caustic_fit.photo.image import to_luminance
from caustic_fit.photo.plane import plane_map


@pytest.fixture(scope="module")
def sun_render():
    scene = render.load_scene(render.scene_path("sun"))
    res = render.render(scene, rays=4_000_000)
    return to_luminance(res.image, gamma=scene.sensor["gamma"]), truth.sidecar(scene, res)


def test_top_down_outline_matches_truth(sun_render):
    """Centre within 0.3 px and axes within 0.2% (acceptance): the rim band's outer edge
    and the disc of direct light are both candidates and must not be taken."""
    lum, doc = sun_render
    e = outline.find_outline(lum)
    t = doc["outline"]["plane"]["ellipse"]
    print(e, t)
    assert np.hypot(*(np.array(e.center) - t["center_px"])) <= 0.3
    assert np.all(np.abs(np.array(e.axes) / np.array(t["semi_axes_px"]) - 1) <= 0.002)


ROUNDTRIP = ["demo", "outside-lamp", "roundtrip/interior-04", "roundtrip/outside-01",
             "roundtrip/sun-01"]


@pytest.mark.parametrize("name", ROUNDTRIP)
def test_outline_on_roundtrip_renders(name):
    """8-bit renders with shot and read noise (interior lamp, the rim's shadow across the
    floor, an elliptical cavity at an angle, an outside lamp, the sun): centre within 0.5 px
    and axes within 0.3% of the sidecar's plane outline. Canny at the gradient's 92nd
    percentile alone left 20-35k mostly noise edges and the outline was missed (errors of
    10-130 px); measured now at 8e6 rays: <= 0.34 px, <= 0.11%."""
    scene = render.load_scene(render.scene_path(name))
    res = render.render(scene, rays=6_000_000)
    lum = to_luminance(res.image, gamma=2.2)
    t = truth.sidecar(scene, res)["outline"]["plane"]["ellipse"]
    e = outline.find_outline(lum)
    a, b = t["semi_axes_px"]
    print(name, e, t)
    assert np.hypot(*(np.array(e.center) - t["center_px"])) <= 0.5
    assert np.all(np.abs(np.array(e.axes) / [max(a, b), min(a, b)] - 1) <= 0.003)
    if max(a, b) > 1.01 * min(a, b):  # the major axis' direction (the sidecar's angle is a's)
        d = (e.angle_deg - t["angle_deg"] - (0 if a >= b else 90)) % 180
        assert min(d, 180 - d) <= 0.5


@pytest.mark.parametrize("text,message", [("1,2,3", "five numbers"), ("1,2,-3,4,0", "must be > 0"),
                                          ("a,b,c,d,e", "five numbers")])
def test_parse_outline_errors(text, message):
    with pytest.raises(InputError, match=message):
        parse_outline(text)


def test_plane_map_sends_the_footprint_onto_the_outline():
    from caustic_fit.specs import wall_from_spec

    e = outline.ImageEllipse.make((300, 200), (160, 120), 30)
    m = plane_map(e, wall_from_spec("ellipse:a=40,b=30,angle_deg=-30"))
    th = np.linspace(0, 2 * np.pi, 50)
    R = np.radians(-30)
    xy = np.stack([40 * np.cos(th) * np.cos(R) - 30 * np.sin(th) * np.sin(R),
                   40 * np.cos(th) * np.sin(R) + 30 * np.sin(th) * np.cos(R)], 1)
    np.testing.assert_allclose(e.gauge(m.to_image(xy)), 1, atol=2e-3)
    np.testing.assert_allclose(m.to_plane(m.to_image(xy)), xy, atol=1e-9)


def test_refine_profiles_match_the_whole_image_blur():
    """The cropped blurs of ``refine`` give the samples of a blur of the whole image, also
    where the normals leave the image (reflected there)."""
    import cv2

    rng = np.random.default_rng(0)
    img = rng.random((300, 400), dtype=np.float32)
    for e in [outline.ImageEllipse.make((200, 150), (190, 140), 10),
              outline.ImageEllipse.make((205, 150), (210, 160), 30),
              outline.ImageEllipse.make((30, 40), (20, 15), 0)]:
        p, n = e.points(720)
        t = np.arange(-12, 12.1, 0.25)
        q = p[:, None, :] + t[None, :, None] * n[:, None, :]
        ref = cv2.remap(cv2.GaussianBlur(img, (0, 0), 0.7), q[..., 0].astype(np.float32),
                        q[..., 1].astype(np.float32), cv2.INTER_CUBIC,
                        borderMode=cv2.BORDER_REFLECT)
        np.testing.assert_allclose(outline.blurred_profiles(img, q, 0.7), ref, atol=1e-6)


def test_refine_is_unbiased_on_an_antialiased_disc():
    """On a closed-form image (a disc's exact pixel coverage, 8 x 8 subsamples, blurred by
    a 1.5 px PSF) the refined outline is within 0.05 px of the circle from a start 1 px off
    (measured: axes 0.023 and 0.034 px, centre < 0.03 px): ``refine`` is unbiased. The
    round-trip renders' larger errors (up to 0.34 px, 0.18%) come from the renderer's
    floor edge: floor pixels by the wall get the floor's light from the bilinear splat but
    not the rim's share, rim pixels are shaded at their centre only; that dark line of
    weight F/6 px moves the edge by F / (6 (F - rim)) px toward the darker side."""
    import cv2

    n, s, (cx, cy, R) = 400, 8, (200.3, 199.6, 170.0)
    g = (np.arange(n * s) + 0.5) / s - 0.5
    inside = ((g[None, :] - cx) ** 2 + (g[:, None] - cy) ** 2 < R * R).astype(np.float32)
    cover = inside.reshape(n, s, n, s).mean((1, 3))
    img = cv2.GaussianBlur(0.05 + 0.95 * cover, (0, 0), 1.5)
    start = outline.ImageEllipse.make((cx + 0.8, cy - 0.6), (R + 1.0, R - 0.5), 0)
    e = outline.refine(img, outline.refine(img, start, half_px=3.0))
    assert np.hypot(e.center[0] - cx, e.center[1] - cy) < 0.05
    assert np.all(np.abs(np.array(e.axes) - R) < 0.05)


@pytest.mark.parametrize("step", [0.15, -0.15])
def test_inner_band_edge_finds_a_weak_floor_edge(step):
    """A floor (radius 150 px) inside a rim band (to 160 px) only 15% brighter or darker,
    with caustic-like bright arcs crossing the band's scan and 2% noise: the inner edge is
    found at 150 px to within the half-pixel scan step and a flat band gives None."""
    rng = np.random.default_rng(4)
    v, u = np.mgrid[0:400, 0:400].astype(np.float32)
    r = np.hypot(u - 200.3, v - 199.6)
    img = np.where(r < 150, 1.0, np.where(r < 160, 1.0 - step, 0.1)).astype(np.float32)
    for k in range(3):  # arcs across the scan, in a few directions only
        img += 2.0 * np.exp(-((u - 200 - 140 * np.cos(k)) ** 2 + (v - 200) ** 2) / 50.0)
    img += rng.normal(0, 0.02, img.shape).astype(np.float32)
    rim = outline.ImageEllipse.make((200.3, 199.6), (160.0, 160.0), 0.0)
    inner = outline.inner_band_edge(img, rim)
    assert inner is not None and abs(inner.axes[0] - 150.0) <= 0.5
    flat = np.where(r < 160, 1.0, 0.1).astype(np.float32) + rng.normal(0, 0.02, img.shape).astype(np.float32)
    assert outline.inner_band_edge(flat, rim) is None


def _ellipse_distance(u, v, center, axes, angle_deg, n=4096):
    """Distance (px) from pixel centres to an ellipse, by brute force over n of its points
    (spacing about 2 pi a / n, well under a pixel for the sizes here; the error of the
    nearest sample is below spacing^2 / 8 a)."""
    t = np.radians(angle_deg)
    s = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = axes[0] * np.cos(s), axes[1] * np.sin(s)
    pu = center[0] + x * np.cos(t) - y * np.sin(t)
    pv = center[1] + x * np.sin(t) + y * np.cos(t)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.stack([pu, pv], 1)).query(np.stack([u.ravel(), v.ravel()], 1))
    return d.reshape(u.shape)


RIM = dict(center=(250.0, 260.0), axes=(200.0, 180.0))


def _seam(angle_deg):
    """The floor's seam of ``_seam_image``: 0.8813 of the rim's size (between the search's
    1 px steps) and 26.3 px lower along the rim's minor axis."""
    t = np.radians(angle_deg)
    return dict(center=(250.0 - 26.3 * np.sin(t), 260.0 + 26.3 * np.cos(t)),
                axes=(0.8813 * 200.0, 0.8813 * 180.0), angle_deg=angle_deg)


def _seam_image(angle_deg, seam=True):
    """A mirror ring's image: a rim (200 x 180 px about (250, 260), rotated by
    ``angle_deg``) around a floor whose outline is only a 1.2 px dark line (depth 40%),
    its nearest quarter hidden behind the rim's near side; a bright Gaussian arc (a
    caustic) of another ellipse and 1% noise."""
    rng = np.random.default_rng(7)
    v, u = np.mgrid[0:560, 0:520].astype(np.float64)
    uv = np.stack([u, v], -1)
    rim = outline.ImageEllipse.make(RIM["center"], RIM["axes"], angle_deg)
    inside = rim.gauge(uv) < 1
    img = np.where(inside, 0.5, 0.02)
    if seam:
        S = _seam(angle_deg)
        floor = outline.ImageEllipse.make(**S)
        _, y = floor.local(uv)
        dark = 0.4 * np.exp(-0.5 * (_ellipse_distance(u, v, **S) / 0.6) ** 2)
        img = img * np.where(y > 0.7 * S["axes"][1], 1.0, 1 - dark)
    arc = _ellipse_distance(u, v, (262.0, 270.0), (120.0, 95.0), angle_deg - 30.0)
    img = img + np.where(inside, 0.6 * np.exp(-0.5 * (arc / 1.5) ** 2), 0)
    img = img + rng.normal(0, 0.01, img.shape)
    return img.astype(np.float32), rim


def test_bright_arc_tells_a_caustic_from_an_outline():
    """The caustic-like arc counts as a bright arc; the seam, the rim's step and a flat
    noisy image do not."""
    img, rim = _seam_image(0.0)
    assert outline.bright_arc(img, outline.ImageEllipse.make((262.0, 270.0), (120.0, 95.0), -30.0))
    assert not outline.bright_arc(img, outline.ImageEllipse.make(**_seam(0.0)))
    assert not outline.bright_arc(img, rim)
    flat = 0.5 + np.random.default_rng(3).normal(0, 0.01, img.shape).astype(np.float32)
    assert not outline.bright_arc(flat, rim)


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, -60.0])
def test_seam_below_rim_finds_a_dark_seam(angle_deg):
    """The seam is found from the rim alone and refined onto the drawn ellipse: centre
    within 0.1 px and axes within 0.05% (measured 0.02 px and 0.014% unrotated; the
    search's start is up to 0.5 px and 0.3 px off, its 1 px steps); without the seam,
    None."""
    img, rim = _seam_image(angle_deg)
    S = _seam(angle_deg)
    start = outline.seam_below_rim(img, rim)
    assert start is not None
    e = outline.refine(img, outline.refine(img, start, half_px=4.0, seam=True), seam=True)
    assert np.hypot(e.center[0] - S["center"][0], e.center[1] - S["center"][1]) < 0.1
    assert np.all(np.abs(np.array(e.axes) / S["axes"] - 1) < 5e-4)
    plain, rim = _seam_image(angle_deg, seam=False)
    assert outline.seam_below_rim(plain, rim) is None


@pytest.mark.parametrize("size, radius, band", [(800, 300.0, 6.0), (1600, 600.0, 12.0)])
def test_a_narrow_bright_rim_band_is_no_caustic(size, radius, band):
    """Top-down: a floor (0.35) inside a bright rim band (0.9) 2% of the radius wide, on a
    dark table. The band's inner edge is the outline (within 0.3 px), not a caustic's
    bright arc (the band is narrower than ``bright_arc``'s reach), on an image the search
    reduces (1600 px) and one it does not."""
    import cv2

    c = (size / 2 + 0.3, size / 2 - 0.4)
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    r = np.hypot(u - c[0], v - c[1])
    img = np.where(r < radius - band, 0.35, np.where(r < radius, 0.9, 0.05))
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.2)
    img += np.random.default_rng(5).normal(0, 0.01, img.shape).astype(np.float32)
    plane, _ = outline.find_outlines(img)
    assert np.hypot(plane.center[0] - c[0], plane.center[1] - c[1]) < 0.3
    assert np.all(np.abs(np.array(plane.axes) - (radius - band)) < 0.3)


def test_multibounce_render_outline_is_the_floor_seam(photos_dir):
    """The photon-map ring render (../shared/photos): its floor meets the mirror wall along
    a 1-2 px dark seam and the edge candidates' pick is the first-bounce caustic's bright
    arc. The outline found is the seam: within 3 px of the seam's darkest pixels read by
    hand from 1 px-blurred profiles (left u = 154.5 and right u = 1893 on row 1097, top
    v = 314 on column 1023). 3 px: the seam is no exact ellipse (an ellipse through its
    top misses its sides by a few px), and its hidden near quarter leaves the fit free
    there."""
    from caustic_fit.photo.image import read_photo

    lum = read_photo(photos_dir / "render-photonmap-ring-multibounce.png")
    plane, rim = outline.find_outlines(lum)
    assert rim is not None and rim.axes[0] > 950  # the disc's edge, the rim
    cu, cv = plane.center
    a, b = plane.axes
    t = np.radians(plane.angle_deg)
    assert abs(t) < np.radians(2)  # the rim's axes are the image's
    half = a * np.sqrt(1 - ((1097.0 - cv) / b) ** 2)
    assert abs(cu - half - 154.5) < 3 and abs(cu + half - 1893.0) < 3
    assert abs(cv - b - 314.0) < 3


@pytest.mark.parametrize("name", ["real-coffee-surface.webp", "real-empty-mug-floor.jpg"])
def test_no_seam_in_photos_without_one(photos_dir, name):
    """The two photographs (../shared/photos) have no floor seam: below their rims the seam
    search finds nothing it accepts (rather than a wrong outline)."""
    from caustic_fit.photo.image import read_photo

    lum = read_photo(photos_dir / name)
    _, rim = outline.find_outlines(lum)
    assert rim is not None
    assert outline.seam_below_rim(lum, rim) is None


def test_normal_edges_of_no_points_is_empty():
    pts, found = outline.normal_edges(np.zeros((40, 40), np.float32), np.zeros((0, 2)),
                                      np.zeros((0, 2)), 3.0)
    assert pts.shape == (0, 2) and found.shape == (0,)


def _arc_edges(ell, start, stop, n=720):
    """Edge points of ``ell`` on the arc from ``start`` to ``stop`` (fractions of a turn of
    its parameter, v down: 0.75 is its top for angle 0), gradients along its normals."""
    p, nrm = ell.points(n)
    s = np.arange(n) / n
    on = (s >= start) & (s < stop)
    return p[on], nrm[on]


SEEN_RIM = ImageEllipse.make((400.0, 400.0), (300.0, 290.0), 0.0)


@pytest.mark.parametrize("ell, arc, seen", [
    # a rim band's inner edge: the same gap all round, edges all round
    (SEEN_RIM.scaled(0.95), (0.0, 1.0), True),
    # an oblique view's floor: the rim's curve 40 px nearer the viewer, seen on the far
    # side where it lies inside the rim, hidden where it crosses it
    (ImageEllipse.make((400.0, 440.0), (300.0, 290.0), 0.0), (0.6, 0.9), True),
    # an ellipse inside the rim, touching it at the top, 40 px inside at the bottom: with
    # its edges at the bottom it is a lower curve's far side...
    (ImageEllipse.make((400.0, 380.0), (296.0, 270.0), 0.0), (0.1, 0.4), True),
    # ...with them at the top, where it meets the rim, they are the rim's (the partial fit
    # of a lobed wall's outline that bench_fit_cavity's first Fourier photo gave)
    (ImageEllipse.make((400.0, 380.0), (296.0, 270.0), 0.0), (0.65, 0.85), False),
])
def test_a_plane_candidate_must_be_seen_apart_from_the_rim(ell, arc, seen):
    pts, grad = _arc_edges(ell, *arc)
    assert outline.seen_apart(ell, SEEN_RIM, pts, grad) is seen


def _banded_disc(band_px, lit_arc, n=500, s=4, seed=5):
    """A top-down floor (a circle of radius 180 px about (250.4, 249.7)) inside a rim band
    ``band_px`` wide, by exact pixel coverage (s x s subsamples), blurred by a 1 px PSF,
    with 1% noise. On the image angles in ``lit_arc`` (deg, v down) the rim's top is lit as
    brightly as the floor (0.3) against the cup's shadow on the table (0.05): only the
    band's outer edge shows. Elsewhere the floor lies in the rim's shadow (0.08) below a
    bright rim (0.8) on a lit table (0.6): the inner edge is the strong one."""
    import cv2

    cx, cy, R = 250.4, 249.7, 180.0
    g = (np.arange(n * s) + 0.5) / s - 0.5
    du, dv = g[None, :] - cx, g[:, None] - cy
    r, ang = np.hypot(du, dv), np.degrees(np.arctan2(dv, du))
    lit = (ang >= lit_arc[0]) & (ang < lit_arc[1])
    floor, rim, table = (np.where(lit, a, b) for a, b in ((0.3, 0.08), (0.3, 0.8), (0.05, 0.6)))
    fine = np.where(r < R, floor, np.where(r < R + band_px, rim, table)).astype(np.float32)
    img = cv2.GaussianBlur(fine.reshape(n, s, n, s).mean((1, 3)), (0, 0), 1.0)
    rng = np.random.default_rng(seed)
    return (img + rng.normal(0, 0.01, img.shape)).astype(np.float32), (cx, cy, R)


@pytest.mark.parametrize("band_px, lit_arc", [(3.0, (-150, 20)), (4.0, (30, 170)),
                                              (2.0, (-180, -30))])
def test_two_edges_finds_the_floor_where_the_rim_is_lit_like_it(band_px, lit_arc):
    """Where the rim's top is lit like the floor, its edge there is the band's outer one
    (population 24680-0001). One ellipse through the edges (``refine``) is about half a
    band off in centre or size; ``two_edges`` fits the band's inner curve with each arc on
    its own edge: within 0.3 px of the circle in centre and radius (measured: centre 0.01-
    0.05 px, axes 0.02-0.24 px short, the most for the 2 px band, whose two blurred edges
    pull at each other's gradient)."""
    img, (cx, cy, R) = _banded_disc(band_px, lit_arc)
    start = outline.ImageEllipse.make((cx + 1.0, cy - 0.5), (R + 1.5, R + 0.5), 0.0)
    one = outline.refine(img, outline.refine(img, start, half_px=4.0))
    off = lambda e: max(np.hypot(e.center[0] - cx, e.center[1] - cy),  # noqa: E731
                        *np.abs(np.array(e.axes) - R))
    assert off(one) > 0.3 * band_px  # the mixture: what the change is for
    two = outline.two_edges(img, one)
    assert off(two) < 0.3


@pytest.mark.parametrize("lit_arc", [(-180, 180), (0, 0)])
def test_two_edges_leaves_one_edge_all_round_alone(lit_arc):
    """The same disc lit all round like its rim (one edge, the band's outer one) or
    shadowed all round (the inner edge strongest everywhere): one curve fits, and
    ``two_edges`` returns the outline it was given."""
    img, (cx, cy, R) = _banded_disc(3.0, lit_arc)
    start = outline.ImageEllipse.make((cx, cy), (R + 1.5, R + 1.5), 0.0)
    one = outline.refine(img, outline.refine(img, start, half_px=4.0))
    assert outline.two_edges(img, one) == one


@pytest.mark.parametrize("inside_px", [4.0, 5.0, 6.0])
def test_two_edges_takes_no_caustic_along_the_wall_for_a_band(inside_px):
    """A single floor edge (floor 0.3, table 0.05) with a caustic's bright line 4-6 px
    inside it along half the circumference (a reviewer's scene): the line's outer flank
    makes a step of constant width as a band's would, but its edge darkens outwards as
    the floor's does, where a band's two arcs turn opposite ways. ``two_edges`` leaves
    the outline alone (it moved it 1.6-4 px before the polarity was checked)."""
    import cv2

    n, s, (cx, cy, R) = 480, 4, (240.37, 239.79, 200.0)
    g = (np.arange(n * s) + 0.5) / s - 0.5
    du, dv = g[None, :] - cx, g[:, None] - cy
    r, ang = np.hypot(du, dv), np.degrees(np.arctan2(dv, du))
    line = np.exp(-0.5 * ((r - (R - inside_px)) / 0.8) ** 2) * ((ang >= -20) & (ang < 160))
    fine = (np.where(r < R, 0.3, 0.05) + 1.0 * line).astype(np.float32)
    img = cv2.GaussianBlur(fine.reshape(n, s, n, s).mean((1, 3)), (0, 0), 1.0)
    img = (img + np.random.default_rng(4).normal(0, 0.01, img.shape)).astype(np.float32)
    start = outline.ImageEllipse.make((cx + 1.2, cy - 0.9), (R + 0.8, R - 0.5), 0.0)
    one = outline.refine(img, outline.refine(img, start, half_px=3.0))
    assert outline.two_edges(img, one) == one
