"""The focal length from two coaxial circles (photo.focal) against pinhole projections of
known cameras, computed here from the pinhole equations."""

import math

import cv2
import numpy as np
import pytest
from PIL import Image

from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.focal import (
    PHONE_35MM,
    Focal,
    coaxial_focal,
    combined,
    exif_35mm,
    focal_prior,
)

SHAPE = (600, 800)  # (H, W)


def projected(f, tilt_deg, z, R=40.0, distance=300.0, pp=None, n=720):
    """The ellipse of the circle of radius R at height z above the floor of a cup whose
    axis the camera sees at ``tilt_deg`` from ``distance`` (aimed at the floor's centre):
    the circle's points through x = f X / Z + cx, fitted (a projected circle is a conic,
    so the fit is exact to rounding)."""
    t = math.radians(tilt_deg)
    # world: floor at z = 0, axis +z; the camera's z axis looks down along -axis tilted
    zc = np.array([0.0, math.sin(t), -math.cos(t)])
    xc = np.array([1.0, 0.0, 0.0])
    yc = np.cross(zc, xc)
    centre = -distance * zc
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    X = np.stack([R * np.cos(th), R * np.sin(th), np.full_like(th, z)], -1) - centre
    cam = X @ np.stack([xc, yc, zc], 1)
    cx, cy = ((SHAPE[1] - 1) / 2, (SHAPE[0] - 1) / 2) if pp is None else pp
    uv = np.stack([f * cam[:, 0] / cam[:, 2] + cx, f * cam[:, 1] / cam[:, 2] + cy], -1)
    return ImageEllipse.from_cv(cv2.fitEllipseDirect(uv.astype(np.float32)))


@pytest.mark.parametrize("tilt", [10.0, 20.0, 30.0, 40.0])
@pytest.mark.parametrize("f", [600.0, 900.0, 1500.0])
def test_the_focal_length_of_two_exact_outlines(tilt, f):
    floor, top = projected(f, tilt, 0.0), projected(f, tilt, 40.0)
    got = coaxial_focal(floor, top, SHAPE)
    assert got is not None and got.origin == "two circles"
    # float32 points in the ellipse fit: its parameters to ~1e-4 px, f to well under 0.5%
    assert got.f_px == pytest.approx(f, rel=5e-3)
    # the sigma the 0.2 px edge uncertainty gives shrinks as the tilt grows
    assert 0 < got.sigma_px < 0.25 * f


def test_the_sigma_grows_toward_a_top_down_view():
    s = [coaxial_focal(projected(900.0, t, 0.0), projected(900.0, t, 40.0), SHAPE).sigma_px
         for t in (10.0, 20.0, 40.0)]
    assert s[0] > s[1] > s[2]


def test_the_sigma_is_honest_for_noisy_outlines():
    """Outlines moved by 0.2 px (the sigma assumed per parameter): the focal length within
    2 of its sigmas in at least 80% of 20 draws (95% expected; 20 draws leave room)."""
    rng = np.random.default_rng(3)
    floor, top = projected(900.0, 25.0, 0.0), projected(900.0, 25.0, 40.0)

    def moved(e):
        (u, v), (a, b), ang = e.center, e.axes, e.angle_deg
        return ImageEllipse.make((u + rng.normal(0, 0.2), v + rng.normal(0, 0.2)),
                                 (a + rng.normal(0, 0.2), b + rng.normal(0, 0.2)),
                                 ang + math.degrees(rng.normal(0, 0.2) / (a - b)))

    z = [(g.f_px - 900.0) / g.sigma_px
         for g in (coaxial_focal(moved(floor), moved(top), SHAPE) for _ in range(20))]
    assert np.mean(np.abs(z) <= 2) >= 0.8


def test_one_circle_twice_gives_no_focal_length():
    e = projected(900.0, 20.0, 0.0)
    assert coaxial_focal(e, e, SHAPE) is None


def test_circles_that_are_not_coaxial_give_no_focal_length():
    floor = projected(900.0, 20.0, 0.0)
    top = projected(900.0, 20.0, 40.0)
    off = ImageEllipse.make((top.center[0] + 40.0, top.center[1]), top.axes, top.angle_deg + 25)
    assert coaxial_focal(floor, off, SHAPE) is None


def test_the_prior_from_the_35mm_equivalent():
    # a 4:3 phone frame at 26 mm: the field of view across the diagonal is 2 atan(21.6 / 26)
    diag = math.hypot(*SHAPE)
    f = focal_prior(SHAPE, 26.0).f_px
    assert 2 * math.atan(diag / 2 / f) == pytest.approx(2 * math.atan(math.hypot(36, 24) / 2 / 26))
    phone = focal_prior(SHAPE)
    assert phone.origin == "phone prior"
    assert phone.sigma_px / phone.f_px == pytest.approx(PHONE_35MM[1] / PHONE_35MM[0])


def test_combined_weights_by_inverse_variance():
    got = combined(Focal(1000.0, 10.0, "two circles"), Focal(1100.0, 100.0, "phone prior"))
    assert got.f_px == pytest.approx((1000 / 100 + 1100 / 1e4) / (1 / 100 + 1 / 1e4))
    assert got.origin == "two circles"  # the prior's weight is 1% of the circles'
    loose = combined(Focal(1000.0, 100.0, "two circles"), Focal(1100.0, 100.0, "EXIF"))
    assert loose.f_px == pytest.approx(1050.0) and loose.origin == "two circles and EXIF"
    assert combined(None, Focal(1.0, 2.0, "EXIF")) == Focal(1.0, 2.0, "EXIF")


def test_exif_focal_length(tmp_path):
    im = Image.fromarray(np.zeros((8, 8, 3), np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 28  # FocalLengthIn35mmFilm
    im.save(tmp_path / "phone.jpg", exif=exif)
    im.save(tmp_path / "plain.jpg")
    assert exif_35mm(tmp_path / "phone.jpg") == 28.0
    assert exif_35mm(tmp_path / "plain.jpg") is None
    (tmp_path / "text.jpg").write_text("not an image")
    assert exif_35mm(tmp_path / "text.jpg") is None
