"""The map between pixels and the cavity frame of the caustic plane.

``plane_map`` turns an outline and the cavity spec into an affine ``PlaneMap`` (a
top-down or distant view). With a calibrated camera, ``plane_homography`` gives the
plane's homography from the outline of a circular cavity (``circle_poses``: the
closed-form pose of a circle from its image conic, the two-fold ambiguity resolved with
the rim).
"""

import dataclasses
import math

import cv2
import jax.numpy as jnp
import numpy as np

from caustic_fit.errors import InputError
from caustic_fit.photo.ellipse import ImageEllipse

__all__ = ["PlaneMap", "circle_image", "circle_poses", "conic_matrix", "footprint_ellipse",
           "plane_homography", "plane_map", "pose_homography"]


@dataclasses.dataclass(frozen=True)
class PlaneMap:
    """Map between pixels (u, v) and the cavity frame (x, y) of the caustic plane.

    ``H`` (3 x 3) sends (x, y, 1) to (u, v, 1) up to scale; affine when its last row is
    (0, 0, 1). ``kind`` is "affine" or "homography". An oblique view's homography keeps
    what it was made from in ``perspective`` (``photo.focal.Perspective``: the
    intrinsics, the focal length's sigma and origin, the rim), None otherwise.
    """

    H: np.ndarray
    kind: str
    perspective: object = None

    def to_image(self, xy):
        """(..., 2) cavity-frame points -> (..., 2) pixels."""
        xy = np.asarray(xy, float)
        h = xy @ self.H[:, :2].T + self.H[:, 2]
        return h[..., :2] / h[..., 2:]

    def to_plane(self, uv):
        """(..., 2) pixels -> (..., 2) cavity-frame points."""
        Hi = np.linalg.inv(self.H)
        uv = np.asarray(uv, float)
        h = uv @ Hi[:, :2].T + Hi[:, 2]
        return h[..., :2] / h[..., 2:]


def footprint_ellipse(wall):
    """The wall's footprint as (cx, cy, A, B, psi): centre, semi-axes A >= B, angle (rad, CCW)."""
    theta = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    p = np.asarray(wall.point(jnp.asarray(theta)), float)
    (cx, cy), (w, h), ang = cv2.fitEllipse(p.astype(np.float32))
    A, B, psi = w / 2, h / 2, math.radians(ang)
    if B > A:
        A, B, psi = B, A, psi + math.pi / 2
    return cx, cy, A, B, psi


def plane_map(ellipse, wall):
    """Affine map from the cavity frame to pixels that sends the footprint onto ``ellipse``.

    The footprint's axes go to the image ellipse's axes (x toward +u, y toward -v, no
    mirror); for a circle, whose rotation the outline cannot tell, the map is the pure
    stretch along the image ellipse's axes (cavity x along +u for a top-down view).

    Raises:
        InputError: the cavity spec does not fit the outline (its axis ratio is off by more
            than 25%).
    """
    cx, cy, A, B, psi = footprint_ellipse(wall)
    a, b = ellipse.axes
    # image ellipse in the flipped frame (u, -v): angles counter-clockwise
    phi = -math.radians(ellipse.angle_deg)
    Rphi = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    if abs(A - B) <= 1e-3 * A:
        M = Rphi @ np.diag([a, b]) @ Rphi.T / A
    else:
        ratio_img, ratio_cav = b / a, B / A
        if abs(ratio_img - ratio_cav) > 0.25 * ratio_cav and ratio_img > 0.95:
            raise InputError(
                f"the cavity's axis ratio {ratio_cav:.3f} does not fit the outline's "
                f"{ratio_img:.3f} in a top-down view")
        Rpsi = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
        best = None
        for sgn in (1, -1):  # the 180-degree ambiguity of an ellipse's axis
            M = Rphi @ np.diag([sgn * a, sgn * b]) @ np.diag([1 / A, 1 / B]) @ Rpsi.T
            score = np.trace(M)
            if best is None or score > best[0]:
                best = (score, M)
        M = best[1]
    F = np.diag([1.0, -1.0])  # (u, -v) -> (u, v)
    L = F @ M
    t = np.array(ellipse.center) - L @ np.array([cx, cy])
    H = np.eye(3)
    H[:2, :2], H[:2, 2] = L, t
    return PlaneMap(H, "affine")


def conic_matrix(ellipse):
    """(3, 3) symmetric matrix C of an image ellipse: (u, v, 1) C (u, v, 1)^T = 0 on it."""
    t = math.radians(ellipse.angle_deg)
    c, s = math.cos(t), math.sin(t)
    u0, v0 = ellipse.center
    a, b = ellipse.axes
    # pixel -> coordinates along the ellipse's major and minor axes
    T = np.array([[c, s, -(u0 * c + v0 * s)], [-s, c, u0 * s - v0 * c], [0.0, 0.0, 1.0]])
    return T.T @ np.diag([1 / a ** 2, 1 / b ** 2, -1.0]) @ T


def circle_poses(ellipse, K, radius):
    """The two poses of a circle of known radius whose image is ``ellipse`` (closed form).

    The rays through the image ellipse form a cone, ``X^T Kt C K X = 0`` in camera
    coordinates. In the eigenbasis of that matrix (eigenvalues l1 >= l2 > 0 > l3) the
    planes that cut the cone in circles have the normals (+-sin w, 0, cos w) with
    sin^2 w = (l1 - l2) / (l1 - l3): two solutions, the classic two-fold ambiguity of a
    circle's pose (mirror images about the cone's axis, the same image). The radius gives
    the distance.

    Arguments:
        ellipse: the circle's ``ImageEllipse`` in an undistorted image. K: (3, 3)
            intrinsics. radius: the circle's radius (length unit of the result).

    Returns:
        list of two (n, t): the unit normal of the plane pointing toward the camera and
        the circle's centre, both (3,) in camera coordinates (x right, y down, z forward).

    Raises:
        ValueError: no circle cuts the ellipse's cone (an ellipse and K that no view of a
            circle gives: a trial focal length far off).
    """
    Cn = K.T @ conic_matrix(ellipse) @ K
    lam, Q = np.linalg.eigh(Cn)
    if np.sum(lam > 0) == 1:  # the sign of a conic's matrix is arbitrary: two positive
        lam, Q = -lam[::-1], Q[:, ::-1]
    l3, l2, l1 = lam  # ascending from eigh: l3 < 0 < l2 <= l1
    e1, e3 = Q[:, 2], Q[:, 0]  # (Q[:, 1], the middle axis, lies in both planes)
    if e3[2] < 0:  # the cone's axis into the scene
        e3 = -e3
    sw, cw = math.sqrt((l1 - l2) / (l1 - l3)), math.sqrt((l2 - l3) / (l1 - l3))
    out = []
    for sgn in (1.0, -1.0):
        # rotated basis: z' the plane's normal (away from the camera), x' in the plane
        zp = sgn * sw * e1 + cw * e3
        xp = cw * e1 - sgn * sw * e3
        # the cone in (x', y, z'): l2 (x'^2 + y^2) + 2 B x' z' + G z'^2 = 0 on z' = d
        B = sgn * (l1 - l3) * sw * cw
        G = l1 * sw ** 2 + l3 * cw ** 2
        disc = B * B - G * l2
        if not disc > 0:  # l2 = l1 or rounding: no circle cuts this cone so
            raise ValueError("the ellipse's cone has no circular section")
        d = radius * l2 / math.sqrt(disc)
        centre = (-B * d / l2) * xp + d * zp
        out.append((-zp, centre))
    return out


def circle_image(K, centre, up, radius, n=360):
    """The ``ImageEllipse`` of a 3D circle (camera coordinates; ``up`` its plane's unit
    normal), through ``n`` of its points projected by K (a projected circle is a conic, so
    the direct fit is exact)."""
    a = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(up, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    X = centre[None] + radius * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)
    p = X @ np.asarray(K, float).T
    return ImageEllipse.from_cv(cv2.fitEllipseDirect((p[:, :2] / p[:, 2:]).astype(np.float32)))


def pose_homography(K, up, centre, origin):
    """H = K [r1 r2 t] of a plane pose: r1 the camera's x axis projected onto the plane
    (cavity x parallel to the image rows, +u), r2 = up x r1 (cavity y), t the cavity
    origin (``origin``, (2,) in the cavity frame, offset from the footprint's centre)."""
    r1 = np.array([1.0, 0.0, 0.0]) - up[0] * up
    r1 /= np.linalg.norm(r1)
    r2 = np.cross(up, r1)
    H = K @ np.column_stack([r1, r2, centre - origin[0] * r1 - origin[1] * r2])
    return H / H[2, 2]


def _vertical_px(K, up, centre, length):
    """Image direction (2,) of the plane's up normal at ``centre`` (a unit vector)."""
    p = K @ np.stack([centre, centre + length * up], 1)
    w = p[:2, 1] / p[2, 1] - p[:2, 0] / p[2, 0]
    return w / max(np.linalg.norm(w), 1e-300)


def plane_homography(ellipse, wall, K, rim=None):
    """The plane's homography from its outline, a calibrated camera and a circular wall.

    The plane's pose comes from ``circle_poses``; of its two solutions the one is taken
    whose up normal, seen in the image at the outline's centre, points from the plane's
    outline toward the rim's (the rim lies higher on the same wall, so its image is
    displaced that way), or, without a rim or with one displaced by less than 0.2 px,
    the one whose up normal points up in the image (-v: an upright camera looking down
    at the cup). The cavity frame has its x axis along the image rows (+u) and y up the
    picture, as for a top-down view; for a circle the outline cannot tell its rotation.

    Arguments:
        ellipse: the plane's outline (``ImageEllipse``) in the undistorted image.
        wall: the cavity (a ``Circle``: its radius sets the scale). K: (3, 3) intrinsics
            of the undistorted image. rim: the rim's ``ImageEllipse`` or None.

    Returns:
        ``PlaneMap`` of kind "homography".

    Raises:
        InputError: the wall is not a circle (an elliptical footprint's pose is not fixed
            by one outline: a one-parameter family of poses gives the same image).
    """
    if type(wall).__name__ != "Circle":
        raise InputError("an oblique view with a camera needs a circular cavity (one outline "
                         "does not fix the pose of an elliptical footprint)")
    R = float(wall.mean_radius())
    poses = circle_poses(ellipse, np.asarray(K, float), R)
    ws = [_vertical_px(K, up, c, 0.1 * R) for up, c in poses]
    d = None if rim is None else np.subtract(rim.center, ellipse.center)
    if d is not None and np.linalg.norm(d) > 0.2:
        k = int(np.argmax([w @ d for w in ws]))
    else:
        k = int(np.argmin([w[1] for w in ws]))
    up, c = poses[k]
    origin = -np.asarray(wall.pose.center, float)
    return PlaneMap(pose_homography(np.asarray(K, float), up, c, origin), "homography")
