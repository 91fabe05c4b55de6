"""ChArUco calibration on synthetic board photos made with a known camera, camera files.

Reference: each photo is made by tracing every sub-pixel of the output back through the
known distortion and intrinsics (cv2.undistortPoints, the inverse of the distortion model
that cv2.projectPoints applies) to the board plane at a known pose, sampling
``board.generateImage`` there, and averaging the SS x SS sub-pixels of each pixel (a pixel
integrates the light over its area); the calibration must recover that camera.

Why the photos are supersampled: sampling the board art once per pixel (the earlier
generator) aliases: with ~5 art pixels per photo pixel every edge snaps to the sampling
grid, the detected corners landed 0.3-0.6 px (RMS per view) from where K_TRUE and
DIST_TRUE project them, and fx came out 0.84% low (694.1 vs 700). The views also matter:
boards at 20-45 deg tilts placed towards all four quadrants of the image, not all near its
centre, so that focal length and radial distortion are not confounded.
"""

import cv2
import numpy as np
import pytest

from caustic_fit import cli
from caustic_fit.errors import InputError, RunError
from caustic_fit.photo import calibration as camera

W, H = 640, 480
K_TRUE = np.array([[700.0, 0, 322.0], [0, 700.0, 238.0], [0, 0, 1]])
DIST_TRUE = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
SPEC = "charuco:squares_x=7,squares_y=5,square=30,marker=22,dict=DICT_5X5_100"
PX_PER_MM = 8  # board art resolution: ~5 art px per photo px at 330 mm
SS = 4  # sub-pixels per pixel side; 8 moves the detected corners by < 0.01 px RMS
NOISE = 2.0  # grey levels (of 255), seeded
# (tilt deg, tilt axis deg in the board plane, board centre at pixel u, v, distance mm)
VIEWS = [(30, 0, 220, 170, 330), (30, 90, 420, 170, 330), (30, 180, 420, 310, 330),
         (30, 270, 220, 310, 330), (40, 45, 320, 240, 360), (40, 135, 320, 240, 360),
         (25, 225, 300, 250, 300), (25, 315, 340, 230, 300)]


def sub_pixel_rays():
    """Normalised rays (H*SS, W*SS, 2) float32 through the centres of the sub-pixels.

    The inverse distortion is iterated to 1e-12 at each pixel centre (the default 5
    iterations leave ~0.3 px at the corners) and interpolated linearly in between:
    cv2.resize's linear mode samples at (x + 0.5) / SS - 0.5, the sub-pixel centres
    (interpolation error < 1e-4 px).
    """
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K_TRUE, DIST_TRUE,
                               None, None, None,
                               (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    return cv2.resize(rays.reshape(H, W, 2), (W * SS, H * SS),
                      interpolation=cv2.INTER_LINEAR).astype(np.float32)


def pose(tilt_deg, axis_deg, u0, v0, dist):
    """(rvec, tvec) of the board (origin at its top-left corner, mm), centre seen at (u0, v0)."""
    a = np.radians(axis_deg)
    R, _ = cv2.Rodrigues(np.radians(tilt_deg) * np.array([np.cos(a), np.sin(a), 0.0]))
    ray = np.linalg.solve(K_TRUE, [u0, v0, 1.0])
    centre = np.array([7 * 30 / 2, 5 * 30 / 2, 0.0])  # SPEC: 7 x 5 squares of 30 mm
    return cv2.Rodrigues(R)[0].ravel(), dist * ray / np.linalg.norm(ray) - R @ centre


def board_photo(board, rays, rvec, tvec, rng):
    """A uint8 (H, W) photo of the board at pose (rvec, tvec) through the known camera."""
    nx, ny = board.getChessboardSize()
    sq = board.getSquareLength()
    art = board.generateImage((int(nx * sq * PX_PER_MM), int(ny * sq * PX_PER_MM)), marginSize=0)
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    # ray -> board plane z = 0 is the inverse of the homography [r1 r2 t]; art pixel
    # centres at (i + 0.5) / PX_PER_MM mm (generateImage fills the image, no margin)
    art_px = np.array([[PX_PER_MM, 0, -0.5], [0, PX_PER_MM, -0.5], [0, 0, 1]])
    hom = art_px @ np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], tvec]))
    big = cv2.remap(art, cv2.perspectiveTransform(rays, hom), None, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=255)
    img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA).astype(np.float64)  # box mean
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, NOISE, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def photos():
    board = camera.board_from_spec(SPEC)
    rays, rng = sub_pixel_rays(), np.random.default_rng(4)
    poses = [pose(*view) for view in VIEWS]
    return board, [board_photo(board, rays, r, t, rng) for r, t in poses], poses


@pytest.fixture(scope="module")
def calibrated(photos):
    board, images, _ = photos
    return camera.calibrate(images, board)


def test_synthetic_photos_match_the_camera(photos):
    """The renderer, checked on its own: corners found in the photos (cornerSubPix, 11 x 11
    window) lie where cv2.projectPoints puts the board's corners with K_TRUE and DIST_TRUE:
    RMS <= 0.1 px, each <= 0.2 px (measured 0.053 / 0.12; the aliased generator: 0.31 RMS)."""
    board, images, poses = photos
    errors = []
    for im, (r, t) in zip(images, poses):
        obj, img = camera.detect(board, im)
        img = cv2.cornerSubPix(im, img.reshape(-1, 1, 2), (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-4))
        truth, _ = cv2.projectPoints(obj.astype(np.float64), r, t, K_TRUE, DIST_TRUE)
        errors.append(img.reshape(-1, 2) - truth.reshape(-1, 2))
    err = np.hypot(*np.concatenate(errors).T)
    assert len(err) >= 6 * len(VIEWS)
    assert np.sqrt(np.mean(err ** 2)) <= 0.1 and err.max() <= 0.2


def test_calibration_rms(calibrated):
    """RMS <= 0.3 px (acceptance)."""
    cam = calibrated
    print(f"RMS {cam.rms_px:.4f} px, fx {cam.K[0, 0]:.3f}, fy {cam.K[1, 1]:.3f}, "
          f"c ({cam.K[0, 2]:.2f}, {cam.K[1, 2]:.2f}), k1 {cam.dist[0]:.4f}")
    assert cam.rms_px <= 0.3


def test_calibration_recovers_the_camera(calibrated):
    """Focal lengths within 0.5% (acceptance), principal point within 2 px."""
    cam = calibrated
    assert abs(cam.K[0, 0] / K_TRUE[0, 0] - 1) <= 0.005
    assert abs(cam.K[1, 1] / K_TRUE[1, 1] - 1) <= 0.005
    assert np.hypot(*(cam.K[:2, 2] - K_TRUE[:2, 2])) <= 2.0


def test_calibration_refuses_above_threshold(photos):
    board, images, _ = photos
    with pytest.raises(RunError, match="RMS reprojection error .* exceeds"):
        camera.calibrate(images, board, max_rms=1e-4)


def test_too_few_views(photos):
    board, _, _ = photos
    with pytest.raises(RunError, match="at least 3 views"):
        camera.calibrate([np.full((H, W), 255, np.uint8)] * 3, board)


@pytest.mark.parametrize("suffix", [".toml", ".yml", ".xml"])
def test_camera_file_round_trip(tmp_path, suffix):
    cam = camera.Camera(K_TRUE.copy(), DIST_TRUE.copy(), (W, H), 0.123)
    path = tmp_path / f"camera{suffix}"
    camera.save_camera(cam, path)
    back = camera.load_camera(path)
    np.testing.assert_allclose(back.K, K_TRUE)
    np.testing.assert_allclose(back.dist, DIST_TRUE)
    assert back.size == (W, H) and back.rms_px == pytest.approx(0.123)


def test_undistort_checks_the_size():
    cam = camera.Camera(K_TRUE, DIST_TRUE, (W, H))
    with pytest.raises(InputError, match="calibrated for 640 x 480"):
        cam.undistort(np.zeros((10, 10), np.float32))


@pytest.mark.parametrize("spec,message", [("charuco:squares_x=7,squares_y=5,square=30", "missing marker"),
                                          ("charuco:squares_x=7,squares_y=5,square=30,marker=40", "marker < square"),
                                          ("chess:squares_x=7", "expected charuco"),
                                          ("charuco:squares_x=7,squares_y=5,square=30,marker=20,dict=NOPE", "unknown ArUco")])
def test_bad_board_specs(spec, message):
    with pytest.raises(InputError, match=message):
        camera.board_from_spec(spec)


def test_calibrate_command(tmp_path, photos, capsys):
    _, images, _ = photos
    paths = []
    for i, im in enumerate(images):
        paths.append(str(tmp_path / f"b{i}.png"))
        cv2.imwrite(paths[-1], im)
    out = tmp_path / "camera.toml"
    assert cli.main(["calibrate", *paths, "--board", SPEC, "-o", str(out)]) == 0
    assert abs(camera.load_camera(out).K[0, 0] / 700 - 1) < 0.01
    assert cli.main(["calibrate", *paths, "--board", SPEC, "-o", str(out), "--max-rms", "1e-5"]) == 1
    assert "exceeds" in capsys.readouterr().err


def test_undistorted_photo_is_a_pinhole_photo(tmp_path, photos):
    """``--camera``'s undistortion (imageio.read_photo with a Camera): the board's corners
    in the undistorted photo lie where an ideal pinhole with K_TRUE puts them (RMS <= 0.15
    px, measured 0.11); without it they are 1.85 px away (RMS; > 1 px asserted: the test
    sees the distortion)."""
    from caustic_fit.photo import image as imageio

    board, images, poses = photos
    cam = camera.Camera(K_TRUE, DIST_TRUE, (W, H))
    path = tmp_path / "board.png"
    cv2.imwrite(str(path), images[0])
    errors = {}
    for name, c in (("raw", None), ("undistorted", cam)):
        lum = imageio.read_photo(path, gamma="linear", camera=c)
        obj, img = camera.detect(board, np.clip(np.rint(lum * 255), 0, 255).astype(np.uint8))
        pinhole, _ = cv2.projectPoints(obj.astype(np.float64), *poses[0], K_TRUE, None)
        errors[name] = np.sqrt(np.mean(np.sum((img - pinhole.reshape(-1, 2)) ** 2, 1)))
    assert errors["undistorted"] <= 0.15 and errors["raw"] > 1.0


@pytest.mark.parametrize("command", [["ridges"], ["estimate-source"],
                                     ["fit-cavity", "--family", "ellipse"]])
def test_photo_commands_read_through_the_camera(tmp_path, photos, capsys, command):
    """Every command that reads photos passes ``--camera`` to the reading: a camera
    calibrated for another image size stops the photo with that reason, exit 2 (for
    fit-cavity too: every photo was bad input, so there is no wall fit to fail)."""
    _, images, _ = photos
    photo, cam_file = tmp_path / "photo.png", tmp_path / "camera.toml"
    cv2.imwrite(str(photo), images[0])
    camera.save_camera(camera.Camera(K_TRUE, DIST_TRUE, (W // 2, H // 2)), cam_file)
    code = cli.main([command[0], str(photo), *command[1:], "--cavity", "circle:radius=40",
                     "--camera", str(cam_file)])
    assert code == 2
    err = capsys.readouterr().err
    assert "calibrated for 320 x 240 px" in err and "no photo gave" not in err
