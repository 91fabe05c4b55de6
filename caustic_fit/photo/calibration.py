"""Camera intrinsics and distortion: ChArUco calibration, camera.toml, undistortion.

``calibrate(images, board)`` detects a ChArUco board in each photo with the OpenCV 5 API
(``cv2.aruco.CharucoDetector``, ``board.matchImagePoints``) and runs
``cv2.calibrateCamera``; it reports the RMS reprojection error and refuses (``RunError``,
exit 1) above ``max_rms`` px. A ``Camera`` is written as TOML (``camera.toml``)::

    [camera]
    width = 1280            # px, the image size it was calibrated for
    height = 960
    fx = 1000.0             # px
    fy = 1000.0
    cx = 639.5              # px, the principal point (pixel centres at integers)
    cy = 479.5
    dist = [k1, k2, p1, p2, k3]   # OpenCV's distortion coefficients
    rms_px = 0.12           # the calibration's RMS reprojection error

or, when the file name ends in .yml/.yaml/.xml, as OpenCV FileStorage (``camera_matrix``,
``distortion_coefficients``, ``image_width``, ``image_height``). Board specs are strings
``charuco:squares_x=7,squares_y=5,square=30,marker=22,dict=DICT_5X5_100`` (square and
marker lengths in mm).

Failure: a malformed spec, file or image size raises ``InputError`` (exit 2); too few
detected boards or an RMS above the threshold raise ``RunError`` (exit 1).
"""

import dataclasses
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np

from caustic_fit.errors import InputError, RunError
from caustic_fit.files import write_atomic
from caustic_fit.specs import parse_spec

__all__ = ["DIST_LENGTHS", "MAX_RMS_PX", "MAX_SIDE_PX", "Camera", "board_from_spec",
           "calibrate", "detect", "load_camera", "save_camera"]

MAX_RMS_PX = 1.0  # default refusal threshold of the calibration


@dataclasses.dataclass(frozen=True)
class Camera:
    """Intrinsics K (3 x 3), distortion (4, 5, 8, 12 or 14 coefficients) and the image size
    (width, height) in px."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple
    rms_px: float = float("nan")

    def undistort(self, image, name="image"):
        """The image as an ideal pinhole with the same K would see it (same size)."""
        h, w = image.shape[:2]
        if (w, h) != tuple(self.size):
            raise InputError(f"{name}: {w} x {h} px, but the camera was calibrated for "
                             f"{self.size[0]} x {self.size[1]} px")
        m1, m2 = cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, (w, h),
                                             cv2.CV_32FC1)
        return cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def to_toml(self):
        K, d = self.K, self.dist.ravel()
        lines = ["[camera]", f"width = {int(self.size[0])}", f"height = {int(self.size[1])}",
                 f"fx = {float(K[0, 0])!r}", f"fy = {float(K[1, 1])!r}",
                 f"cx = {float(K[0, 2])!r}", f"cy = {float(K[1, 2])!r}",
                 "dist = [" + ", ".join(repr(float(v)) for v in d) + "]"]
        if math.isfinite(self.rms_px):
            lines.append(f"rms_px = {float(self.rms_px)!r}")
        return "\n".join(lines) + "\n"


def save_camera(camera, path):
    """Write ``camera`` to ``path`` (atomically): TOML, or OpenCV FileStorage for
    .yml/.yaml/.xml."""
    path = Path(path)
    if path.suffix.lower() in (".yml", ".yaml", ".xml"):
        fs = cv2.FileStorage(path.name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
        fs.write("image_width", int(camera.size[0]))
        fs.write("image_height", int(camera.size[1]))
        fs.write("camera_matrix", np.asarray(camera.K, np.float64))
        fs.write("distortion_coefficients", np.asarray(camera.dist, np.float64).reshape(1, -1))
        if math.isfinite(camera.rms_px):
            fs.write("rms_px", float(camera.rms_px))
        text = fs.releaseAndGetString()
    else:
        text = camera.to_toml()
    write_atomic(path, lambda f: f.write(text.encode()))


DIST_LENGTHS = (4, 5, 8, 12, 14)  # the distortion models OpenCV knows
MAX_SIDE_PX = 100_000  # a camera's width and height


def _number(value, key):
    """``value`` as a float, or ValueError naming ``key`` (a bool is no number)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key} must be a number, got {value!r}")
    return float(value)


def _read_storage(path):
    """(K, dist, width, height, rms) of an OpenCV FileStorage file."""
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):
        raise ValueError("not an OpenCV FileStorage file (YAML or XML)") from None
    try:
        keys = ("camera_matrix", "distortion_coefficients", "image_width", "image_height")
        nodes = {k: fs.getNode(k) for k in keys + ("rms_px",)}
        missing = [k for k in keys if nodes[k].empty()]
        if missing:
            raise ValueError(f"missing {', '.join(missing)}")
        K, d = nodes["camera_matrix"].mat(), nodes["distortion_coefficients"].mat()
        if K is None or d is None:
            raise ValueError("camera_matrix and distortion_coefficients must be matrices")
        w, h, rms = (nodes[k].real() if nodes[k].isInt() or nodes[k].isReal() else None
                     for k in ("image_width", "image_height", "rms_px"))
        if w is None or h is None:
            raise ValueError("image_width and image_height must be numbers")
        return K, d, w, h, float("nan") if rms is None else rms
    finally:
        fs.release()


def _read_toml(path):
    """(K, dist, width, height, rms) of a camera.toml."""
    try:
        t = tomllib.loads(path.read_text()).get("camera")
    except UnicodeDecodeError:
        raise ValueError("not a text file (TOML is UTF-8)") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"not valid TOML ({err})") from None
    if not isinstance(t, dict):
        raise ValueError("no [camera] table")
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in t]
    if missing:
        raise ValueError(f"missing {', '.join(missing)}")
    fx, fy, cx, cy = (_number(t[k], k) for k in ("fx", "fy", "cx", "cy"))
    d = t.get("dist", [0.0] * 5)
    if not isinstance(d, list):
        raise ValueError(f"dist must be a list of numbers, got {d!r}")
    d = [_number(v, "dist") for v in d]
    w, h = (_number(t[k], k) for k in ("width", "height"))
    rms = _number(t["rms_px"], "rms_px") if "rms_px" in t else float("nan")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float), d, w, h, rms


def _check_camera(K, d, w, h):
    """The camera's (K, dist, (width, height)), or ValueError saying what is wrong."""
    K, d = np.asarray(K, float), np.asarray(d, float).ravel()
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"the camera matrix must be 3 x 3 finite numbers, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"the focal lengths fx, fy must be > 0, got {K[0, 0]:g}, {K[1, 1]:g}")
    if K[1, 0] != 0 or list(K[2]) != [0, 0, 1]:
        raise ValueError("the camera matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if d.size not in DIST_LENGTHS or not np.all(np.isfinite(d)):
        raise ValueError(f"dist must hold {', '.join(map(str, DIST_LENGTHS[:-1]))} or "
                         f"{DIST_LENGTHS[-1]} finite coefficients, got {d.size}")
    for key, v in (("width", w), ("height", h)):
        if not (math.isfinite(v) and v == int(v) and 1 <= v <= MAX_SIDE_PX):
            raise ValueError(f"{key} must be a whole number of pixels in 1..{MAX_SIDE_PX}, "
                             f"got {v:g}")
    return K, d, (int(w), int(h))


def load_camera(path):
    """Read a camera.toml or an OpenCV FileStorage YAML/XML.

    Raises:
        InputError: no such file, a file that is not a camera, a missing key, or a value
            out of range: the focal lengths <= 0, a camera matrix that is not one, a
            distortion vector of a length OpenCV does not know (``DIST_LENGTHS``), a width
            or height that is not a whole number of pixels (one line naming the key).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"camera {path}: no such file")
    try:
        if path.suffix.lower() in (".yml", ".yaml", ".xml"):
            K, d, w, h, rms = _read_storage(path)
        else:
            K, d, w, h, rms = _read_toml(path)
        K, d, size = _check_camera(K, d, w, h)
    except OSError as err:
        raise InputError(f"camera {path}: cannot be read ({err.strerror or err})") from None
    except (ValueError, TypeError, cv2.error) as err:
        raise InputError(f"camera {path}: {err}") from None
    return Camera(K, d, size, rms)


_BOARD_KEYS = {"squares_x", "squares_y", "square", "marker", "dict"}


def board_from_spec(text):
    """``charuco:squares_x=7,squares_y=5,square=30,marker=22[,dict=DICT_5X5_100]`` -> board."""
    text = str(text)
    names, parts = [], []
    for item in text.split(":", 1)[-1].split(","):
        if item.strip().lower().startswith("dict="):
            names.append(item.split("=", 1)[1].strip().upper())
        else:
            parts.append(item)
    if len(names) > 1:
        raise InputError(f"board {text!r}: dict is given twice")
    dict_name = names[0] if names else "DICT_5X5_100"
    spec = parse_spec(text.split(":", 1)[0] + ":" + ",".join(parts))
    if spec.pop("kind") != "charuco":
        raise InputError(f"board {text!r}: expected "
                         "charuco:squares_x=..,squares_y=..,square=..,marker=..")
    unknown = set(spec) - _BOARD_KEYS
    missing = {"squares_x", "squares_y", "square", "marker"} - set(spec)
    if unknown or missing:
        what = (f"unknown key {', '.join(sorted(unknown))}" if unknown
                else f"missing {', '.join(sorted(missing))}")
        raise InputError(f"board {text!r}: {what}")
    if not all(map(math.isfinite, spec.values())):
        raise InputError(f"board {text!r}: every value must be finite")
    nx, ny = spec["squares_x"], spec["squares_y"]
    if not (3 <= nx <= 1000 and 3 <= ny <= 1000 and nx == int(nx) and ny == int(ny)):
        raise InputError(f"board {text!r}: squares_x and squares_y must be whole numbers in "
                         "3..1000")
    nx, ny = int(nx), int(ny)
    if not 0 < spec["marker"] < spec["square"]:
        raise InputError(f"board {text!r}: need 0 < marker < square")
    if not dict_name.startswith("DICT_") or not hasattr(cv2.aruco, dict_name):
        raise InputError(f"board {text!r}: unknown ArUco dictionary {dict_name}")
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dict_name))
    markers, known = nx * ny // 2, dictionary.bytesList.shape[0]
    if markers > known:
        raise InputError(f"board {text!r}: {markers} markers, but {dict_name} has only {known}")
    return cv2.aruco.CharucoBoard((nx, ny), spec["square"], spec["marker"], dictionary)


def detect(board, gray):
    """ChArUco corners of one 8-bit image: (object points (k, 3), image points (k, 2)) or None."""
    det = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = det.detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    if obj is None or len(obj) < 6:
        return None
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


def calibrate(images, board, max_rms=MAX_RMS_PX, names=None):
    """Calibrate intrinsics and distortion from ChArUco board photos.

    Arguments:
        images: list of (H, W) uint8 grey images, all the same size.
        board: a ``cv2.aruco.CharucoBoard``. max_rms: refusal threshold, px.

    Returns:
        ``Camera`` with ``rms_px``, the RMS reprojection error over all corners.

    Raises:
        InputError: images of different sizes. RunError: fewer than 3 usable views, or RMS
            above ``max_rms``.
    """
    names = names or [f"image {i}" for i in range(len(images))]
    sizes = {im.shape[:2] for im in images}
    if len(sizes) != 1:
        raise InputError(f"board photos of different sizes: {sorted(sizes)}")
    h, w = images[0].shape[:2]
    objs, imgs = [], []
    for im in images:
        found = detect(board, im)
        if found is not None:
            objs.append(found[0])
            imgs.append(found[1])
    if len(objs) < 3:
        raise RunError(f"the board was found in {len(objs)} of {len(images)} photos; at least "
                       "3 views are needed")
    rms, K, dist, _, _ = cv2.calibrateCamera(objs, imgs, (w, h), None, None)
    if not rms <= max_rms:
        raise RunError(f"calibration RMS reprojection error {rms:.3f} px exceeds {max_rms} px")
    return Camera(K, dist.ravel(), (w, h), float(rms))
