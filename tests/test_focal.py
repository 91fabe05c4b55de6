"""The floor and the focal length from two coaxial circles (photo.uncalibrated) on pictures
of known cameras drawn here from the pinhole equations, and the focal length's prior
(photo.focal)."""

import math

import cv2
import numpy as np
import pytest
from PIL import Image

from caustic_fit.optics.wall import Circle
from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.focal import PHONE_35MM, Focal, combined, exif_35mm, focal_prior, intrinsics
from caustic_fit.photo.uncalibrated import coaxial_floor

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


def cup_image(f, tilt_deg, depth=40.0, R=40.0, pp=None, k=4, noise=0.01):
    """A blurred picture of a cup seen as ``projected`` says: the table (0.3), the wall
    inside the top's image (0.8) and the floor where it shows through the top (0.5),
    antialiased on a k x k grid of subpixels, with Gaussian read noise (seeded);
    (image, floor, top)."""
    floor, top = projected(f, tilt_deg, 0.0, R, pp=pp), projected(f, tilt_deg, depth, R, pp=pp)
    H, W = SHAPE
    v, u = np.mgrid[0:H * k, 0:W * k]
    uv = np.stack([(u + 0.5) / k - 0.5, (v + 0.5) / k - 0.5], -1)
    in_top, in_floor = top.gauge(uv) < 1, floor.gauge(uv) < 1
    img = np.where(in_top, np.where(in_floor, 0.5, 0.8), 0.3).astype(np.float32)
    img = img.reshape(H, k, W, k).mean(axis=(1, 3))
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    img += np.random.default_rng(5).normal(0, noise, img.shape).astype(np.float32)
    return img, floor, top


@pytest.mark.parametrize("tilt", [15.0, 25.0, 40.0])
def test_the_floor_and_the_focal_length_from_a_picture(tilt):
    """From the top's ellipse alone and a prior 20% long, the floor and f are fitted to
    the picture's edges: f within 3 of its sigmas of the truth and within 5%, the floor's
    centre within 0.3 px (the picture's blur and antialiasing leave a few hundredths)."""
    img, floor, top = cup_image(900.0, tilt)
    got = coaxial_floor(img, top, Circle(40.0), Focal(1080.0, 250.0, "phone prior"))
    assert got is not None and got.focal.origin == "two circles"
    assert abs(got.focal.f_px - 900.0) < 3 * got.focal.sigma_px
    assert got.focal.f_px == pytest.approx(900.0, rel=0.05)
    assert math.dist(got.floor.center, floor.center) < 0.3
    assert got.depth == pytest.approx(40.0, rel=0.05)


def test_a_camera_file_holds_the_focal_length():
    img, floor, top = cup_image(900.0, 30.0)
    got = coaxial_floor(img, top, Circle(40.0), intrinsics(900.0, SHAPE))
    assert got.focal.origin == "camera file" and got.focal.sigma_px == 0
    assert got.focal.f_px == pytest.approx(900.0, rel=1e-12)
    assert got.depth == pytest.approx(40.0, rel=0.01)
    assert math.dist(got.floor.center, floor.center) < 0.2


def test_the_sigma_grows_toward_a_top_down_view():
    prior = Focal(900.0, 200.0, "phone prior")
    sigma = []
    for tilt in (6.0, 30.0):
        img, _, top = cup_image(900.0, tilt)
        sigma.append(coaxial_floor(img, top, Circle(40.0), prior).focal.sigma_px)
    assert sigma[0] > 1.5 * sigma[1]  # measured 17.5 and 8.5 px


def test_a_cropped_photo_moves_the_focal_length():
    """The principal point is taken at the image centre: a photo cropped off centre by 5%
    of its width (40 px) reads f off by more than at the centre (what bench_oblique
    measures on renders)."""
    prior = Focal(900.0, 200.0, "phone prior")
    off = []
    for pp in (None, ((SHAPE[1] - 1) / 2 + 40.0, (SHAPE[0] - 1) / 2)):
        img, _, top = cup_image(900.0, 25.0, pp=pp)
        off.append(abs(coaxial_floor(img, top, Circle(40.0), prior).focal.f_px - 900.0))
    assert off[1] > off[0]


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
