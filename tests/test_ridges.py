"""Ridge points against the true caustics of renders (tests/synthetic/ridges_roundtrip.py)."""

import numpy as np
import pytest

from caustic_fit import cli, render, truth
from caustic_fit.photo.image import to_luminance
from caustic_fit.photo.outline import ImageEllipse
from caustic_fit.photo.ridges import RidgeOptions, extract_ridges, wall_band_px
from tests.synthetic.ridges_roundtrip import errors_in_bounds, evaluate, summary


def scene_render(psf, read_noise=0.01, full_well=20000.0):
    """(linear luminance, sidecar) of the test scene at PSF sigma ``psf`` px; the same rays
    whatever the sensor's noise (the render's seed)."""
    data = {
        "cavity": {"kind": "circle", "radius": 40.0},
        "source": {"kind": "point", "x": 12.0, "y": 6.0, "height": 30.0},
        "optics": {"reflectivity": 0.9, "bounces": 2}, "scene": {"wall_height": 70.0},
        "camera": {"kind": "orthographic", "width": 400, "height": 400, "px_per_mm": 4.5},
        "sensor": {"psf_sigma_px": psf, "bit_depth": 16, "exposure": 0.15,
                   "full_well": full_well, "read_noise": read_noise},
        "render": {"rays": 16_000_000, "seed": 3}}
    scene = render.parse_scene(data)
    res = render.render(scene)
    return to_luminance(res.image, gamma=2.2), truth.sidecar(scene, res)


@pytest.fixture(scope="module", params=[0.8, 1.2, 2.0])
def measured(request):
    lum, doc = scene_render(request.param)
    t = doc["outline"]["plane"]["ellipse"]
    e = ImageEllipse.make(t["center_px"], t["semi_axes_px"], t["angle_deg"])
    band = wall_band_px(e)
    mask = e.mask(lum.shape, band)
    out = {}
    for cb in (True, False):
        r = extract_ridges(lum, mask, correct_bias=cb)
        out[cb] = summary(evaluate(r.points, doc, band))
        print(request.param, cb, out[cb])
    out["psf"] = request.param
    return out


def test_median_distance_and_share_within_3px(measured):
    """Median <= 0.2 px on clean points; >= 80% of all points within 3 px (acceptance)."""
    s = measured[True]
    assert s["median"] <= 0.2 and s["within3"] >= 0.8


def test_bias_correction_is_real(measured):
    """Without the correction the median is off by ~0.77 sigma: the same test fails."""
    assert measured[False]["median"] > 0.2


def test_p90_and_coverage(measured):
    """90th percentile <= 0.5 px on clean points; the first bounce covered along >= 70%."""
    s = measured[True]
    assert s["p90"] <= 0.5 and s["coverage"] >= 0.7


def test_no_ridges_is_exit_1(tmp_path, capsys):
    import cv2

    img = np.full((200, 200), 40, np.uint8)
    cv2.circle(img, (100, 100), 70, 200, -1)
    path = tmp_path / "cup.png"
    cv2.imwrite(str(path), img)
    assert cli.main(["ridges", str(path), "--cavity", "circle:radius=40"]) == 1
    err = capsys.readouterr().err
    assert "no caustic ridge" in err and err.count("\n") == 1


def test_bad_cavity_is_exit_2(tmp_path, capsys):
    import cv2

    path = tmp_path / "p.png"
    cv2.imwrite(str(path), np.zeros((50, 50), np.uint8))
    assert cli.main(["ridges", str(path), "--cavity", "circle:radius=-4"]) == 2


@pytest.fixture(scope="module")
def render12():
    lum, doc = scene_render(1.2)
    t = doc["outline"]["plane"]["ellipse"]
    e = ImageEllipse.make(t["center_px"], t["semi_axes_px"], t["angle_deg"])
    band = wall_band_px(e)
    return lum, doc, band, e.mask(lum.shape, band)


OFF = RidgeOptions(rel_low=0.0, rel_high=0.0, min_length=0.0, adapt_noise=False)


def test_floors_keep_the_render_caustic(render12):
    """The relative floors and noise adaptation lose none of the caustic on a clean render
    (coverage and share within 3 px as with them off); the minimum length loses little."""
    lum, doc, band, mask = render12
    on = summary(evaluate(extract_ridges(lum, mask).points, doc, band))
    off = summary(evaluate(extract_ridges(lum, mask, OFF).points, doc, band))
    floors = summary(evaluate(extract_ridges(lum, mask, RidgeOptions(min_length=0.0)).points,
                              doc, band))
    assert on["within3"] >= off["within3"] - 0.02
    assert floors["coverage"] >= off["coverage"] - 0.02
    # known loss (0.035 measured): short duplicate chains beside a strong ridge, where
    # neighbouring pixels take different Hessian scales, reach past the main chain's ends
    # near cusps and are dropped as too short
    assert on["coverage"] >= off["coverage"] - 0.05


def test_min_length(render12):
    lum, doc, band, mask = render12
    for L in (15.0, 40.0):
        r = extract_ridges(lum, mask, RidgeOptions(min_length=L))
        assert r.polylines
        for ln in r.polylines:
            assert np.hypot(*np.diff(r.points[ln], axis=0).T).sum() >= L


def test_jpeg_texture_is_not_ridges(render12):
    """A textured render saved as a quality-60 JPEG: without the floors the noise estimate
    is far too low and texture gives thousands of false points (as on the real photos);
    with them the caustic remains and most points are on it."""
    import cv2

    lum, doc, band, mask = render12
    rng = np.random.default_rng(1)
    g = np.clip(lum / np.percentile(lum, 99.7), 0, 1) ** (1 / 2.2)
    tex = cv2.GaussianBlur(rng.normal(0, 1, lum.shape).astype(np.float32), (0, 0), 1.5)
    im = np.clip((g + 0.03 * tex / tex.std()) * 255, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 60])
    jpg = to_luminance(cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), gamma=2.2)
    r_off = extract_ridges(jpg, mask, OFF)
    r_on = extract_ridges(jpg, mask)
    ev_off, ev_on = evaluate(r_off.points, doc, band), evaluate(r_on.points, doc, band)
    off, on = summary(ev_off), summary(ev_on)
    # the failure this guards against (the fold tests alone leave half the points off it)
    assert off["within3"] < 0.6
    assert np.sum(ev_on["dist"] > 3) < np.sum(ev_off["dist"] > 3) / 5
    assert on["within3"] >= 0.9
    assert on["coverage"] >= 0.7 * off["coverage"]


def test_best_scale_blocks_match_whole_image_filters():
    """The block-wise scale space gives the best-scale SNR and scale of whole-image filters
    (Gaussian, then central-difference Hessian), also at masked pixels on the border."""
    import cv2

    from caustic_fit.photo import ridges

    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur(rng.random((150, 230), dtype=np.float32), (0, 0), 1.0)
    mask = np.zeros(img.shape, bool)
    cv2.ellipse(mask.view(np.uint8), ((60, 70), (180, 120), 20), 1, -1)  # leaves the image
    scales, noise = ridges.SCALES, 0.01
    k2, k1, k0 = (np.array(k, np.float32) for k in ([1, -2, 1], [-0.5, 0, 0.5], [1]))
    best = best_snr = which = None
    for i, s in enumerate(scales):
        b = cv2.GaussianBlur(img, (0, 0), s, borderType=cv2.BORDER_REFLECT)
        gxx, gyy, gxy = (cv2.sepFilter2D(b, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT)
                         for kx, ky in ((k2, k0), (k0, k2), (k1, k1)))
        lam = -(gxx + gyy) / 2 + np.hypot((gxx - gyy) / 2, gxy)
        snr = lam * np.float32(s ** 3 / (ridges._NOISE_GAIN * noise))
        strength = snr * np.float32(s ** -1.5)
        if best is None:
            best, best_snr, which = strength, snr, np.zeros(img.shape, np.uint8)
        else:
            up = strength > best
            best, best_snr = np.where(up, strength, best), np.where(up, snr, best_snr)
            which[up] = i
    got, got_which, _, sample = ridges._best_scale(img, mask, scales, noise, limit=1000)
    np.testing.assert_allclose(got[mask], best_snr[mask], rtol=1e-4, atol=1e-3)
    assert np.mean(got_which[mask] == which[mask]) > 0.999
    sel = got[mask]
    np.testing.assert_array_equal(sample, sel[::len(sel) // 1000])


def test_noisy_photo_keeps_its_caustic(monkeypatch):
    """Under heavy noise (12% read noise) every point is less precise: the fixed 0.4 px
    cap on a point's position uncertainty kept 39 points covering 8% of the first bounce;
    the cap that follows the photo's own median keeps four times as much (measured: 160
    points, 41%), and the points kept stay good to the noise (median 0.33 px)."""
    lum, doc = scene_render(1.2, read_noise=0.12)
    t = doc["outline"]["plane"]["ellipse"]
    e = ImageEllipse.make(t["center_px"], t["semi_axes_px"], t["angle_deg"])
    band = wall_band_px(e)
    mask = e.mask(lum.shape, band)
    adaptive = summary(evaluate(extract_ridges(lum, mask).points, doc, band))
    monkeypatch.setattr("caustic_fit.photo.ridges._NOISY_CAP", 0.0)
    fixed = summary(evaluate(extract_ridges(lum, mask).points, doc, band))
    print(adaptive, fixed)
    assert fixed["coverage"] < 0.15
    assert adaptive["coverage"] >= 0.35 and adaptive["median"] <= 0.4


def test_ridge_errors_at_4_percent_noise_are_near_the_cramer_rao_bound():
    """Issue 13: at 4% read noise (PSF 1.2 px) the points' errors over the bound of their
    own profile (``true_bounds``) have a median within 1.5x and a 90th percentile within
    2x of a Gaussian's at the bound (0.674 and 1.645); benchmarks/bench_ridge_crb.py
    prints 1.24x and 1.36x, and the other PSFs and noise levels."""
    clean, doc = scene_render(1.2, read_noise=0.0, full_well=0.0)
    noisy, _ = scene_render(1.2, read_noise=0.04)
    t = doc["outline"]["plane"]["ellipse"]
    e = ImageEllipse.make(t["center_px"], t["semi_axes_px"], t["angle_deg"])
    band = wall_band_px(e)
    points = extract_ridges(noisy, e.mask(noisy.shape, band)).points
    _, z, _ = errors_in_bounds(points, doc, band, clean, noisy)
    assert len(z) > 200
    assert np.median(z) <= 1.5 * 0.674
    assert np.percentile(z, 90) <= 2 * 1.645
