"""Reflectivity from the bounce orders' brightness, on renders with known r.

The geometry handed to the estimator is the scene's truth (wall, source, camera), as the
fit would hand over its fitted one. Renders: 800 x 800 px, top-down, R = 320 px, PSF
1.5 px, 16-bit with Poisson and read noise (well under 2%), 2e7 rays, lamp inside below
the rim (the acceptance's main case). About 3 s per render on 2 cores.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from caustic_fit import render
from caustic_fit.fit import reflectivity
from caustic_fit.fit.reflectivity import (
    ReflectivityOptions,
    estimate_reflectivity,
    focusing,
    geometry,
    lamp_weight,
)
from caustic_fit.photo.image import to_luminance


def make_scene(r, bounces=2, rays=20_000_000, seed=3):
    return render.parse_scene({
        "cavity": {"kind": "circle", "radius": 40.0},
        "source": {"kind": "point", "x": 12.0, "y": 6.0, "height": 30.0},
        "optics": {"reflectivity": r, "bounces": bounces}, "scene": {"wall_height": 70.0},
        "camera": {"kind": "orthographic", "width": 800, "height": 800, "px_per_mm": 8.0},
        "sensor": {"psf_sigma_px": 1.5, "bit_depth": 16, "exposure": 0.15,
                   "full_well": 20000.0, "read_noise": 0.002},
        "render": {"rays": rays, "seed": seed}})


def estimate(scene, bounces=None, **options):
    res = render.render(scene)
    lum = to_luminance(res.image, gamma=2.2)
    cam = scene.camera
    return estimate_reflectivity(lum, lambda xy: np.asarray(cam.project(jnp.asarray(xy))),
                                 scene.wall, scene.source,
                                 scene.bounces if bounces is None else bounces,
                                 ReflectivityOptions(**options))


def no_nan(out):
    for key, value in vars(out).items():
        if isinstance(value, float):
            assert math.isfinite(value), key


@pytest.mark.parametrize("r", [0.5, 0.7, 0.9])
def test_reflectivity_of_an_interior_lamp(r):
    """|r_est - r| <= 0.05 (the acceptance). Measured on these renders: errors +0.017,
    +0.001, 0.000 with sigma 0.035-0.060 (the jackknife, the lamp height's share and a 3%
    systematic floor). sigma must be finite and plausible: between 0.005 and 0.1, and
    the error within 3 sigma."""
    out = estimate(make_scene(r))
    no_nan(out)
    assert out.reason is None
    assert out.bounces_used == [1, 2]
    assert abs(out.value - r) <= 0.05
    assert 0.005 < out.sigma < 0.1
    assert abs(out.value - r) <= 3 * out.sigma
    # the lamp height is fitted on the way (30 mm); loose, it is a by-product
    assert 15 < out.height < 60


@pytest.mark.slow  # a 2e7-ray render; bench_roundtrip checks the same scene end to end
def test_a_faint_second_order_is_not_biased_high():
    """roundtrip/interior-07 (r = 0.5, exposure 0.08, 1% read noise, PSF 1.6 px): the second
    order's points have z ~1-4 each. Keeping only the points that stood out of the noise
    (and a profile shift chosen per point) gave 0.553 here; chosen by the model, with one
    shift per block, 0.477 +- 0.025 (over 10 other noise seeds:
    mean 0.481, spread 0.014, mean sigma 0.027, max |error| 0.038).
    Tolerance: the acceptance's 0.05, and the error within 3 sigma."""
    scene = render.load_scene(render.scene_path("roundtrip/interior-07"))
    out = estimate(scene, psf_sigma_px=float(scene.sensor["psf_sigma_px"]))
    no_nan(out)
    assert out.bounces_used == [1, 2]
    assert abs(out.value - 0.5) <= 0.05
    assert abs(out.value - 0.5) <= 3 * out.sigma


def test_one_bounce_is_none_with_a_reason():
    scene = make_scene(0.8, bounces=1, rays=8_000_000)
    res = render.render(scene)
    lum = to_luminance(res.image, gamma=2.2)
    cam = scene.camera
    to_image = lambda xy: np.asarray(cam.project(jnp.asarray(xy)))  # noqa: E731
    one = estimate_reflectivity(lum, to_image, scene.wall, scene.source, 1)
    assert one.value is None and one.sigma is None
    assert "only one bounce" in one.reason
    # a model with two orders on a photo that shows one: the second is not visible
    two = estimate_reflectivity(lum, to_image, scene.wall, scene.source, 2)
    no_nan(two)
    assert two.value is None and two.sigma is None
    assert "one bounce order" in two.reason or "no bounce order" in two.reason


def test_bad_input_is_none_not_nan():
    scene = make_scene(0.8, rays=1000)
    cam = scene.camera
    to_image = lambda xy: np.asarray(cam.project(jnp.asarray(xy)))  # noqa: E731
    lum = np.zeros((800, 800), np.float32)
    lum[0, 0] = np.nan
    out = estimate_reflectivity(lum, to_image, scene.wall, scene.source, 2)
    assert out.value is None and out.reason
    flat = np.full((800, 800), 0.1, np.float32)
    out = estimate_reflectivity(flat, to_image, scene.wall, scene.source, 2)
    no_nan(out)
    assert out.value is None and out.reason


def test_focusing_factor_is_parametrisation_free_and_matches_a_circle():
    """The factor sqrt(2) |dphi/dtheta| / sqrt(|beta'| |s'|) on a circle with a lamp at the
    centre: every ray returns through the centre, the caustic degenerates; off-centre it
    must be finite and positive on the drawn points, with |dl/ds| = 1 along the caustic
    (the string property the lit margins use)."""
    scene = make_scene(0.8, rays=1000)
    theta, g = geometry(scene.wall, scene.source, 2, samples=1024)
    F = focusing(g, scene.source, scene.wall, inside=True)  # the lamp at (12, 6), R = 40
    drawn = g["drawn"]
    assert np.all(np.isfinite(F["f2d"][drawn])) and np.all(F["f2d"][drawn] > 0)
    for k in range(2):
        idx = np.flatnonzero(drawn[k][:-1] & drawn[k][1:] & (F["rho"][k][:-1] > 2)
                             & (F["rho"][k][1:] > 2))
        ds = np.hypot(*(g["points"][k, idx + 1] - g["points"][k, idx]).T)
        dl = np.abs(F["ell"][k, idx + 1] - F["ell"][k, idx])
        ok = ds > 1e-3
        assert np.median(np.abs(dl[ok] / ds[ok] - 1)) < 0.02
    assert lamp_weight(np.array([30.0]), 30.0)[0] == pytest.approx(30 * 30 / (1800 ** 1.5))


@pytest.mark.parametrize("gain, reason", [(2.0, "> 1, which no wall reflects"),
                                          (1e-4, "r ran to the search's floor")])
def test_a_second_order_no_wall_makes_gives_no_number(gain, reason):
    """The second order's light times ``gain`` (the two-order render less the one-order
    render of the same rays is the second order's light alone). Doubled, the ratio says r
    near 1.7, and no wall reflects more than all the light; times 1e-4 it says r near
    1e-4, below the search's floor (1e-3), where the estimate sat as r = 0.001 +- 3e-5
    (population 24680-0002). Either way the estimate is None with the reason, never a
    number."""
    two = render.render(make_scene(0.9, bounces=2, rays=10_000_000))
    one = render.render(make_scene(0.9, bounces=1, rays=10_000_000))
    lum = (one.radiance + gain * (two.radiance - one.radiance)).astype(np.float32)
    scene = make_scene(0.9)
    cam = scene.camera
    out = estimate_reflectivity(lum, lambda xy: np.asarray(cam.project(jnp.asarray(xy))),
                                scene.wall, scene.source, 2)
    no_nan(out)
    assert out.value is None and out.sigma is None
    assert reason in out.reason


@pytest.mark.parametrize("r", [0.4, 0.8])
def test_a_lamp_height_the_orders_do_not_tell_stays_finite(r):
    # Orders 2 and 3 of a lamp far outside (paths of 3.4 m, as on population scene
    # 2026-14), 10^7 mm high: there w(ell; H) = ell / H^2 (1 + O(ell^2 / H^2)), so H only
    # scales what c already scales and the rss is flat in it. Started, as the jackknife
    # starts, at the height range's end, the search must stay there instead of stepping
    # exp(log H) out of range (it raised OverflowError), and r still comes out. The
    # amplitudes carry 5% noise, as the scene's did (z ~ 25 a point), at unit error: over
    # 186 points r is known to ~2%, so within 5%.
    rng = np.random.default_rng(5)
    k = np.repeat([2, 3], [108, 78])
    f = rng.uniform(0.5, 2.0, k.size)
    ell = rng.uniform(3415.0, 3465.0, k.size)
    B = r ** k * f * lamp_weight(ell, 1e7)
    B = 30 * B / B.mean() * (1 + rng.normal(0, 0.05, k.size))
    start = (math.log(r) - 0.5, math.log(100 * np.median(ell)))
    got, height, _, rss, _ = reflectivity._fit(B, np.ones(k.size), k, f, ell, parallel=False,
                                               start=start)
    assert got == pytest.approx(r, rel=0.05) and np.isfinite(height) and np.isfinite(rss)
