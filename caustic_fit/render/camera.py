"""The cameras: a top-down orthographic one and a pinhole with radial distortion.

Each projects points of the cavity frame (mm) to pixels and gives the ray of a pixel;
``camera_from_table`` builds one from the scene's [camera] table and ``camera_matrix``
states a pinhole in OpenCV's convention.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit.render.tables import REQUIRED, check, check_table

__all__ = ["Orthographic", "Pinhole", "camera_from_table", "camera_matrix"]

_CAMERA_SCHEMA = {
    "common": {"kind": ("str", REQUIRED), "width": ("int", REQUIRED), "height": ("int", REQUIRED)},
    "orthographic": {
        "px_per_mm": ("num", REQUIRED),
        "center_px": ("vec2", None),
        "rotation_deg": ("num", 0.0),
    },
    "pinhole": {
        "focal_px": ("num", REQUIRED),
        "distance": ("num", REQUIRED),
        "tilt_deg": ("num", 0.0),
        "azimuth_deg": ("num", -90.0),
        "roll_deg": ("num", 0.0),
        "target": ("vec3", None),
        "principal_px": ("vec2", None),
        "k1": ("num", 0.0),
        "k2": ("num", 0.0),
    },
}


class Orthographic(eqx.Module):
    """Top-down orthographic camera: u = u0 + s x', v = v0 - s y', (x', y') = R(rot) (x, y).

    Attributes:
        width, height: image size in px.
        scale: s, px per mm. center: (u0, v0), the pixel of the cavity-frame origin.
        rotation: rot, radians: the cavity turns counter-clockwise in the picture.
    """

    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    scale: jax.Array
    center: jax.Array
    rotation: jax.Array

    def project(self, X):
        """Pixels (..., 2) of points X (..., 3) (or (..., 2): the height does not matter)."""
        c, s = jnp.cos(self.rotation), jnp.sin(self.rotation)
        x, y = X[..., 0], X[..., 1]
        return jnp.stack([self.center[0] + self.scale * (c * x - s * y),
                          self.center[1] - self.scale * (s * x + c * y)], -1)

    def pixel_rays(self, uv, top):
        """Rays (origin (..., 3) at height ``top``, unit direction (..., 3)) of pixels uv."""
        c, s = jnp.cos(self.rotation), jnp.sin(self.rotation)
        a = (uv[..., 0] - self.center[0]) / self.scale
        b = -(uv[..., 1] - self.center[1]) / self.scale
        origin = jnp.stack([c * a + s * b, -s * a + c * b, jnp.full_like(a, top)], -1)
        return origin, jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0]), origin.shape)

    def position(self):
        return None


class Pinhole(eqx.Module):
    """Pinhole camera with radial distortion (OpenCV's model with k1, k2, p1 = p2 = k3 = 0).

    Attributes:
        width, height: image size in px. focal: f, px. principal: (cx, cy), px.
        k: (k1, k2) radial distortion of the normalised image radius.
        rotation: (3, 3) world-from-camera rotation (camera x right, y down, z forward).
        center: (3,) camera centre in the cavity frame, mm.
    """

    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    focal: jax.Array
    principal: jax.Array
    k: jax.Array
    rotation: jax.Array
    center: jax.Array

    def project(self, X):
        """Pixels (..., 2) of 3D points X (..., 3) in front of the camera."""
        Xc = (X - self.center) @ self.rotation
        x, y = Xc[..., 0] / Xc[..., 2], Xc[..., 1] / Xc[..., 2]
        r2 = x * x + y * y
        f = 1 + r2 * (self.k[0] + self.k[1] * r2)
        return jnp.stack([self.principal[0] + self.focal * f * x,
                          self.principal[1] + self.focal * f * y], -1)

    def pixel_rays(self, uv, top=None):
        """Rays (origin (..., 3), unit direction (..., 3)) through pixels uv (..., 2).

        Undistortion is a fixed-point iteration, which converges because the distortion
        was checked to be monotone over the image when the camera was built.
        """
        xd = (uv[..., 0] - self.principal[0]) / self.focal
        yd = (uv[..., 1] - self.principal[1]) / self.focal
        x, y = xd, yd
        for _ in range(40):
            r2 = x * x + y * y
            f = 1 + r2 * (self.k[0] + self.k[1] * r2)
            x, y = xd / f, yd / f
        d = jnp.stack([x, y, jnp.ones_like(x)], -1) @ self.rotation.T
        d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        return jnp.broadcast_to(self.center, d.shape), d

    def position(self):
        return self.center


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def camera_from_table(table, wall, D):
    """Build the camera from the [camera] table; returns (camera, validated table)."""
    kind = str(table.get("kind", "")).lower()
    check("kind" in table, "scene: missing key camera.kind")
    check(kind in ("orthographic", "pinhole"),
          f"scene: unknown camera.kind {kind!r}: expected orthographic or pinhole")
    schema = dict(_CAMERA_SCHEMA["common"], **_CAMERA_SCHEMA[kind])
    t = check_table({"camera": table}, "camera", schema)
    t["kind"] = kind
    W, H = t["width"], t["height"]
    check(16 <= W <= 20000 and 16 <= H <= 20000,
          f"camera.width and camera.height must be in 16..20000, got {W} x {H}")
    center = [(W - 1) / 2, (H - 1) / 2]
    if kind == "orthographic":
        check(t["px_per_mm"] > 0, f"camera.px_per_mm must be > 0, got {t['px_per_mm']:g}")
        t.setdefault("center_px", center)
        cam = Orthographic(W, H, jnp.asarray(t["px_per_mm"]), jnp.asarray(t["center_px"]),
                           jnp.asarray(math.radians(t["rotation_deg"])))
        return cam, t
    check(t["focal_px"] > 0, f"camera.focal_px must be > 0, got {t['focal_px']:g}")
    check(0 <= t["tilt_deg"] <= 45, f"camera.tilt_deg must be in [0, 45], got {t['tilt_deg']:g}")
    check(t["distance"] > 0, f"camera.distance must be > 0, got {t['distance']:g}")
    cx, cy = (float(v) for v in np.asarray(wall.pose.center))
    t.setdefault("target", [cx, cy, 0.0])
    t.setdefault("principal_px", center)
    R0 = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # looking down, u = +x, v = -y
    R = (_rot_z(math.radians(t["azimuth_deg"] + 90)) @ _rot_x(math.radians(t["tilt_deg"]))
         @ R0 @ _rot_z(math.radians(t["roll_deg"])))
    C = np.asarray(t["target"]) - t["distance"] * R[:, 2]
    check(C[2] > D, f"camera centre height {C[2]:.4g} mm must be above the rim ({D:g} mm)")
    # Monotone distortion over the image: d(r f(r)) / dr > 0 out to the farthest corner.
    k1, k2 = t["k1"], t["k2"]
    pp = np.asarray(t["principal_px"])
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]]) - pp
    rd = np.max(np.hypot(corners[:, 0], corners[:, 1])) / t["focal_px"]
    r = np.linspace(0, 1.5 * rd, 400)
    ok = (np.all(1 + 3 * k1 * r**2 + 5 * k2 * r**4 > 0)
          and np.max(r * (1 + k1 * r**2 + k2 * r**4)) >= rd)
    check(ok, f"camera.k1 = {k1:g}, k2 = {k2:g}: the distortion folds over inside the image")
    cam = Pinhole(W, H, jnp.asarray(t["focal_px"]), jnp.asarray(pp), jnp.asarray([k1, k2]),
                  jnp.asarray(R), jnp.asarray(C))
    return cam, t


def camera_matrix(camera):
    """(K (3, 3), dist (5,), R_wc (3, 3) camera-from-world, t (3,)) in OpenCV's convention,
    for a pinhole camera (None for an orthographic one)."""
    if not isinstance(camera, Pinhole):
        return None
    f, (cx, cy) = float(camera.focal), np.asarray(camera.principal)
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    R = np.asarray(camera.rotation).T
    t = -R @ np.asarray(camera.center)
    k1, k2 = np.asarray(camera.k)
    return K, np.array([k1, k2, 0.0, 0.0, 0.0]), R, t
