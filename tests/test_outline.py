"""Outline of the caustic plane on top-down renders, against the render's sidecar truth."""

import numpy as np
import pytest

from caustic_fit import outline, render, truth
from caustic_fit.imageio import to_luminance
from caustic_fit.io import InputError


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
        outline.parse_outline(text)


def test_plane_map_sends_the_footprint_onto_the_outline():
    from caustic_fit.io import wall_from_spec

    e = outline.ImageEllipse.make((300, 200), (160, 120), 30)
    m = outline.plane_map(e, wall_from_spec("ellipse:a=40,b=30,angle_deg=-30"))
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
        np.testing.assert_allclose(outline._blurred_profiles(img, q, 0.7), ref, atol=1e-6)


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
