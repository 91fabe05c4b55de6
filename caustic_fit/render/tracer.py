"""Synthetic caustic photographs: a Monte Carlo ray tracer of the 3D scene.

The scene is a vertical wall (any wall of ``caustic_fit.cavity``: its cross-section is the
footprint curve) standing on the caustic plane z = 0 (a floor or a liquid surface) up to
the rim at z = D, a lamp at (x, y, H) inside or outside the footprint or the sun at an
azimuth and an elevation, and a camera. This module is the *independent* forward model of
the project: it traces rays in 3D and never calls the envelope formulas of
``caustic_fit.caustic`` (a test checks it), so a round trip render -> fit is a real test.

How a ray is traced. A vertical wall keeps a ray's vertical component, so a 3D ray is its
horizontal projection (a 2D ray, unit direction u) plus the height, which falls linearly
with the horizontal path length. A ray therefore carries ``ell``, the horizontal distance
it still has to go before it reaches z = 0. Each leg runs to the next crossing of the
footprint curve, at distance s: if ell <= s the ray lands on the plane at p + ell u,
otherwise it meets the wall there, at height ell * slope in (0, D), reflects (the 2D
mirror law about the wall's normal), and goes on with ell - s. A ray that meets the
footprint curve above the rim (height >= D) passes over it: from inside, it leaves the
cup; from outside, it enters. A ray from outside that meets the curve below the rim hits
the outer face and is dropped (the wall is opaque).

Sampling (as the physics says). A point source emits uniformly in solid angle: directions
are drawn uniformly inside a cone that contains every ray able to reach the floor inside
the cup (the lower hemisphere for a lamp inside the footprint, otherwise the cone tangent
to a sphere around the opening); every ray carries the same weight I0 * Omega / N.
Parallel light crosses the rim plane uniformly over the opening (rejection sampling in
the footprint's bounding box), weight E * A / N. Rays that do not land on the floor
inside the cup (the table outside, the sky) are dropped from the Monte Carlo: the table
and the walls are shaded in closed form per pixel (direct light with the cup's shadow),
which costs no rays and no noise. A landing the camera does not see (behind the near wall
of an oblique view) keeps its flux but goes to no pixel.

Antialiasing. Each photon is splatted bilinearly (a tent kernel of 1 px), so a pixel on
the floor's edge gets the floor's light of the part of its footprint that is floor; the
other surfaces add their radiance weighted by the rest of the same footprint (the tent's
share, in closed form from the pixel's signed distance to the floor's outline curve), so
the edge is antialiased like the splat (``shade``, ``floor_share``). The other edges (the
rim's outer edge, the table) are shaded at pixel centres: hard, but with no dark line.

Units. Irradiance is measured in units of E_ref, the direct irradiance the source would
give an unshadowed horizontal surface at the footprint's centre (point source) or any
horizontal surface (sun); ``sensor.exposure`` is the pixel value of a white surface at
E_ref. Lengths are mm (the unit of the cavity spec), angles radians in the API and
degrees in the TOML.

Speed. The tracer is one fused, jit-compiled JAX kernel per chunk of 2^18 rays, float32,
with closed-form exits for circles and ellipses and a safeguarded Newton iteration for
Fourier walls; photons are splatted bilinearly into the image inside the same kernel.
Chunks run on two threads with fixed chunk-to-thread assignment, so a render is a pure
function of (scene, rays, seed). Memory is bounded by the chunk size, whatever the
number of rays.
"""

import dataclasses
import math
import threading
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit import errors, files, specs
from caustic_fit.optics.wall import Circle, Ellipse, Fourier

F32 = jnp.float32
CHUNK = 1 << 18  # rays per kernel call: fits the caches, bounds the memory (~40 MB)
THREADS = 2  # fixed, so that the chunk-to-thread assignment (and the sums) never vary
_FOURIER_STEPS = 12  # Newton steps of the Fourier exit (converged in float64 from any start)
_TINY = 1e-30

# ---------------------------------------------------------------------------------------
# Scene file
# ---------------------------------------------------------------------------------------

_REQ = object()  # marks a required key in the schema below

# table -> key -> (kind, default). Kinds: "num", "int", "str", "bool", "vec2", "vec3".
_SCHEMA = {
    "scene": {"wall_height": ("num", _REQ)},
    "optics": {"reflectivity": ("num", _REQ), "bounces": ("int", _REQ)},
    "sensor": {
        "psf_sigma_px": ("num", 1.0),
        "exposure": ("num", 0.3),
        "gamma": ("num", 2.2),
        "full_well": ("num", 20000.0),
        "read_noise": ("num", 0.002),
        "bit_depth": ("int", 8),
        "jpeg_quality": ("int", 0),
    },
    "extras": {
        "ambient": ("num", 0.03),
        "floor_albedo": ("num", 0.85),
        "wall_albedo": ("num", 0.7),
        "table_albedo": ("num", 0.45),
        "table_texture": ("num", 0.35),
        "texture_period_mm": ("num", 9.0),
        "vignetting": ("num", 0.15),
        "glint": ("num", 1.5),
        "glint_sigma_px": ("num", 1.5),
        "rim_width_mm": ("num", 2.5),
    },
    "render": {"rays": ("int", 20_000_000), "seed": ("int", 0)},
}
_CAMERA_SCHEMA = {
    "common": {"kind": ("str", _REQ), "width": ("int", _REQ), "height": ("int", _REQ)},
    "orthographic": {
        "px_per_mm": ("num", _REQ),
        "center_px": ("vec2", None),
        "rotation_deg": ("num", 0.0),
    },
    "pinhole": {
        "focal_px": ("num", _REQ),
        "distance": ("num", _REQ),
        "tilt_deg": ("num", 0.0),
        "azimuth_deg": ("num", -90.0),
        "roll_deg": ("num", 0.0),
        "target": ("vec3", None),
        "principal_px": ("vec2", None),
        "k1": ("num", 0.0),
        "k2": ("num", 0.0),
    },
}
_SOURCE_EXTRA = {"point": "height", "polar": "height", "parallel": "elevation_deg"}
_TABLES = ("cavity", "source", "optics", "scene", "camera", "sensor", "extras", "render", "meta")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene (see ``model/scenes/README.md`` for the TOML schema).

    Attributes:
        wall: the wall (``caustic_fit.cavity``), lengths in mm.
        source: the ``caustic_fit.source.Source`` (its horizontal part).
        height: H, the lamp's height above the caustic plane, mm (None for the sun).
        elevation: the sun's elevation, radians (None for a lamp).
        wall_height: D, the rim's height above the caustic plane, mm.
        reflectivity: r, the fraction of power kept at each wall hit.
        bounces: N, the most wall hits a ray may make before it lands.
        camera: an ``Orthographic`` or ``Pinhole`` camera.
        sensor, extras: dicts of the sensor and extras tables, defaults filled in.
        rays, seed: Monte Carlo settings.
        tables: the validated tables, defaults filled in (written to the sidecar).
    """

    wall: object
    source: object
    height: float | None
    elevation: float | None
    wall_height: float
    reflectivity: float
    bounces: int
    camera: object
    sensor: dict
    extras: dict
    rays: int
    seed: int
    tables: dict

    @property
    def is_parallel(self):
        return self.elevation is not None

    @property
    def source_xy(self):
        """(x, y) of a lamp, mm (None for the sun)."""
        return None if self.is_parallel else tuple(float(v) for v in self.source.position)

    def replace(self, **changes):
        """A copy with some fields changed (e.g. ``reflectivity``, ``rays``, ``seed``)."""
        return dataclasses.replace(self, **changes)


def _value(kind, value, where):
    """Check one TOML value against its kind; returns it as a Python value."""
    def number(v):
        return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)

    if kind == "num":
        if not number(value):
            raise errors.InputError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise errors.InputError(f"{where} must be an integer, got {value!r}")
        return int(value)
    if kind == "str":
        if not isinstance(value, str):
            raise errors.InputError(f"{where} must be a string, got {value!r}")
        return value
    size = 2 if kind == "vec2" else 3
    if not isinstance(value, list) or len(value) != size or not all(map(number, value)):
        raise errors.InputError(f"{where} must be a list of {size} finite numbers, got {value!r}")
    return [float(v) for v in value]


def _table(data, name, schema, required=True):
    """Validate table ``name`` of ``data`` against ``schema``; defaults filled in."""
    table = data.get(name)
    if table is None:
        if required and any(d is _REQ for _, d in schema.values()):
            raise errors.InputError(f"scene: missing table [{name}]")
        table = {}
    if not isinstance(table, dict):
        raise errors.InputError(f"scene: [{name}] must be a table")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise errors.InputError(f"scene: unknown key {name}.{unknown[0]}")
    out = {}
    for key, (kind, default) in schema.items():
        if key in table:
            out[key] = _value(kind, table[key], f"{name}.{key}")
        elif default is _REQ:
            raise errors.InputError(f"scene: missing key {name}.{key}")
        elif default is not None:
            out[key] = default
    return out


def _check(ok, message):
    if not ok:
        raise errors.InputError(message)


def load_scene(path):
    """Read and validate a scene TOML file.

    Raises:
        InputError: the file cannot be read or parsed, or a table or key is unknown,
            missing or out of range (one line naming the key).
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise errors.InputError(f"cannot read scene {path}: {err}")
    except tomllib.TOMLDecodeError as err:
        raise errors.InputError(f"scene {path} is not valid TOML: {err}")
    return parse_scene(data)


def parse_scene(data):
    """Validate a scene given as a dict of tables (the parsed TOML); returns a ``Scene``.

    Raises:
        InputError: see ``load_scene``.
    """
    unknown = sorted(set(data) - set(_TABLES))
    if unknown:
        raise errors.InputError(f"scene: unknown table [{unknown[0]}]")
    for name in ("cavity", "source", "camera"):
        if not isinstance(data.get(name), dict):
            raise errors.InputError(f"scene: missing table [{name}]")
    tables = {name: _table(data, name, schema) for name, schema in _SCHEMA.items()}

    wall = specs.wall_from_spec(dict(data["cavity"]))
    h_min = float(np.min(np.asarray(wall.local_support(jnp.linspace(-np.pi, np.pi, 720)))))
    _check(h_min > 0, "cavity: the wall's own centre must lie inside it (min h must be > 0)")

    spec = dict(data["source"])
    kind = str(spec.get("kind", "")).lower()
    _check(kind in _SOURCE_EXTRA, f"scene: unknown source kind {kind!r}: expected point, polar "
           "or parallel")
    extra = _SOURCE_EXTRA[kind]
    _check(extra in spec, f"scene: missing key source.{extra}")
    extra_value = _value("num", spec.pop(extra), f"source.{extra}")
    source = specs.source_from_spec(spec, wall)
    D = tables["scene"]["wall_height"]
    _check(D > 0, f"scene.wall_height must be > 0, got {D:g}")
    height = elevation = None
    if kind == "parallel":
        _check(0 < extra_value <= 90, f"source.elevation_deg must be in (0, 90], got {extra_value:g}")
        elevation = math.radians(extra_value)
    else:
        height = extra_value
        _check(height > 0, f"source.height must be > 0, got {height:g}")
        gap = float(wall.signed_distance(source.position))
        if gap < -1e-9 * float(wall.mean_radius()):
            _check(height > D, f"source.height {height:g} must be above the rim "
                   f"(scene.wall_height {D:g}) for a lamp outside the wall, or no light enters")

    optics = tables["optics"]
    _check(0 <= optics["reflectivity"] <= 1,
           f"optics.reflectivity must be in [0, 1], got {optics['reflectivity']:g}")
    _check(0 <= optics["bounces"] <= 50, f"optics.bounces must be in 0..50, got {optics['bounces']}")
    sensor, extras, render = tables["sensor"], tables["extras"], tables["render"]
    _check(sensor["bit_depth"] in (8, 16), f"sensor.bit_depth must be 8 or 16, got {sensor['bit_depth']}")
    _check(0 <= sensor["jpeg_quality"] <= 100,
           f"sensor.jpeg_quality must be in 1..100 (0: none), got {sensor['jpeg_quality']}")
    _check(not (sensor["jpeg_quality"] and sensor["bit_depth"] == 16),
           "sensor.jpeg_quality needs bit_depth = 8 (JPEG is 8-bit)")
    for key in ("psf_sigma_px", "exposure", "full_well", "read_noise"):
        _check(sensor[key] >= 0, f"sensor.{key} must be >= 0, got {sensor[key]:g}")
    _check(sensor["gamma"] > 0, f"sensor.gamma must be > 0, got {sensor['gamma']:g}")
    for key, value in extras.items():
        _check(value >= 0, f"extras.{key} must be >= 0, got {value:g}")
    _check(extras["texture_period_mm"] > 0, "extras.texture_period_mm must be > 0")
    _check(extras["vignetting"] < 1, "extras.vignetting must be < 1")
    _check(render["rays"] >= 1, f"render.rays must be >= 1, got {render['rays']}")
    _check(render["seed"] >= 0, f"render.seed must be >= 0, got {render['seed']}")

    camera, tables["camera"] = _camera_from_table(data["camera"], wall, D)
    tables["cavity"] = specs.wall_to_dict(wall)
    tables["source"] = dict(specs.source_to_dict(source, wall), **{extra: extra_value})
    if "meta" in data:
        tables["meta"] = data["meta"]
    return Scene(wall, source, height, elevation, D, optics["reflectivity"], optics["bounces"],
                 camera, sensor, extras, render["rays"], render["seed"], tables)


# ---------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------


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


def _camera_from_table(table, wall, D):
    """Build the camera from the [camera] table; returns (camera, validated table)."""
    kind = str(table.get("kind", "")).lower()
    _check("kind" in table, "scene: missing key camera.kind")
    _check(kind in ("orthographic", "pinhole"),
           f"scene: unknown camera.kind {kind!r}: expected orthographic or pinhole")
    schema = dict(_CAMERA_SCHEMA["common"], **_CAMERA_SCHEMA[kind])
    t = _table({"camera": table}, "camera", schema)
    t["kind"] = kind
    W, H = t["width"], t["height"]
    _check(16 <= W <= 20000 and 16 <= H <= 20000,
           f"camera.width and camera.height must be in 16..20000, got {W} x {H}")
    center = [(W - 1) / 2, (H - 1) / 2]
    if kind == "orthographic":
        _check(t["px_per_mm"] > 0, f"camera.px_per_mm must be > 0, got {t['px_per_mm']:g}")
        t.setdefault("center_px", center)
        cam = Orthographic(W, H, jnp.asarray(t["px_per_mm"]), jnp.asarray(t["center_px"]),
                           jnp.asarray(math.radians(t["rotation_deg"])))
        return cam, t
    _check(t["focal_px"] > 0, f"camera.focal_px must be > 0, got {t['focal_px']:g}")
    _check(0 <= t["tilt_deg"] <= 45, f"camera.tilt_deg must be in [0, 45], got {t['tilt_deg']:g}")
    _check(t["distance"] > 0, f"camera.distance must be > 0, got {t['distance']:g}")
    cx, cy = (float(v) for v in np.asarray(wall.pose.center))
    t.setdefault("target", [cx, cy, 0.0])
    t.setdefault("principal_px", center)
    R0 = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # looking down, u = +x, v = -y
    R = (_rot_z(math.radians(t["azimuth_deg"] + 90)) @ _rot_x(math.radians(t["tilt_deg"]))
         @ R0 @ _rot_z(math.radians(t["roll_deg"])))
    C = np.asarray(t["target"]) - t["distance"] * R[:, 2]
    _check(C[2] > D, f"camera centre height {C[2]:.4g} mm must be above the rim ({D:g} mm)")
    # Monotone distortion over the image: d(r f(r)) / dr > 0 out to the farthest corner.
    k1, k2 = t["k1"], t["k2"]
    pp = np.asarray(t["principal_px"])
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]]) - pp
    rd = np.max(np.hypot(corners[:, 0], corners[:, 1])) / t["focal_px"]
    r = np.linspace(0, 1.5 * rd, 400)
    ok = np.all(1 + 3 * k1 * r**2 + 5 * k2 * r**4 > 0) and np.max(r * (1 + k1 * r**2 + k2 * r**4)) >= rd
    _check(ok, f"camera.k1 = {k1:g}, k2 = {k2:g}: the distortion folds over inside the image")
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


# ---------------------------------------------------------------------------------------
# Wall kernels: exits and chords in the wall's own frame, float32, no angles for conics
# ---------------------------------------------------------------------------------------


def _cos_sin(d):
    """cos and sin of |d| <= pi/2 by Taylor series to order 13 (error < 1e-9), renormalised."""
    d2 = d * d
    c = 1 + d2 * (-1 / 2 + d2 * (1 / 24 + d2 * (-1 / 720 + d2 * (1 / 40320 + d2 * (
        -1 / 3628800 + d2 * (1 / 479001600))))))
    s = d * (1 + d2 * (-1 / 6 + d2 * (1 / 120 + d2 * (-1 / 5040 + d2 * (1 / 362880 + d2 * (
        -1 / 39916800 + d2 * (1 / 6227020800)))))))
    norm = jax.lax.rsqrt(c * c + s * s)
    return c * norm, s * norm


class WallKernel(eqx.Module):
    """The footprint curve as fast ray kernels, in the wall's own frame.

    ``params``: circle [R]; ellipse [a, b]; fourier [r0, c2..cK, s2..sK]. Points go to the
    local frame with ``to_local`` (subtract the centre, undo the rotation).
    """

    kind: str = eqx.field(static=True)
    order: int = eqx.field(static=True)
    params: jax.Array
    center: jax.Array
    rot: jax.Array  # (cos, sin) of the wall's rotation

    @classmethod
    def from_wall(cls, wall, dtype=F32):
        a = float(wall.pose.rotation)
        rot = jnp.asarray([math.cos(a), math.sin(a)], dtype)
        center = jnp.asarray(np.asarray(wall.pose.center), dtype)
        if isinstance(wall, Circle):
            return cls("circle", 0, jnp.asarray([float(wall.radius)], dtype), center, rot)
        if isinstance(wall, Ellipse):
            return cls("ellipse", 0, jnp.asarray([float(wall.a), float(wall.b)], dtype), center, rot)
        if isinstance(wall, Fourier):
            c, s = np.asarray(wall.c), np.asarray(wall.s)
            p = np.concatenate([[float(wall.r0)], c, s])
            return cls("fourier", len(c), jnp.asarray(p, dtype), center, rot)
        raise TypeError(f"no ray kernel for {type(wall).__name__}")

    # frames -----------------------------------------------------------------------------
    def to_local(self, x, y):
        x, y = x - self.center[0], y - self.center[1]
        return self.rot[0] * x + self.rot[1] * y, -self.rot[1] * x + self.rot[0] * y

    def dir_to_local(self, x, y):
        return self.rot[0] * x + self.rot[1] * y, -self.rot[1] * x + self.rot[0] * y

    def to_world(self, x, y):
        return (self.rot[0] * x - self.rot[1] * y + self.center[0],
                self.rot[1] * x + self.rot[0] * y + self.center[1])

    def dir_to_world(self, x, y):
        return self.rot[0] * x - self.rot[1] * y, self.rot[1] * x + self.rot[0] * y

    # Fourier series ----------------------------------------------------------------------
    def _series(self, c1, s1):
        """h, h', h'' of the Fourier wall at the angle whose (cos, sin) is (c1, s1)."""
        K = self.order
        r0, cs, ss = self.params[0], self.params[1:1 + K], self.params[1 + K:]
        h, h1, h2 = r0 + 0 * c1, 0 * c1, 0 * c1
        ck, sk = c1, s1  # cos k theta, sin k theta by the angle-addition recurrence
        for k in range(2, K + 2):
            ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
            a, b = cs[k - 2], ss[k - 2]
            h = h + a * ck + b * sk
            h1 = h1 + k * (b * ck - a * sk)
            h2 = h2 - k * k * (a * ck + b * sk)
        return h, h1, h2

    # kernels (local frame) ---------------------------------------------------------------
    def exit(self, px, py, ux, uy):
        """Exit of the ray p + s u (u unit) from inside or from a wall point heading inwards.

        Returns (s, nx, ny): the distance and the outward unit normal at the exit.
        """
        if self.kind == "circle":
            R = self.params[0]
            b = px * ux + py * uy
            c = px * px + py * py - R * R
            disc = jnp.sqrt(jnp.maximum(b * b - c, 0))
            # larger root without cancellation (as in caustic_fit.cavity)
            s = jnp.where(b <= 0, disc - b, -c / jnp.maximum(b + disc, _TINY))
            return s, (px + s * ux) / R, (py + s * uy) / R
        if self.kind == "ellipse":
            ia, ib = 1 / self.params[0], 1 / self.params[1]
            wx, wy, qx, qy = ux * ia, uy * ib, px * ia, py * ib
            A = wx * wx + wy * wy
            B = qx * wx + qy * wy
            C = qx * qx + qy * qy - 1
            disc = jnp.sqrt(jnp.maximum(B * B - A * C, 0))
            s = jnp.where(B <= 0, (disc - B) / A, -C / jnp.maximum(B + disc, _TINY))
            nx, ny = (px + s * ux) * ia * ia, (py + s * uy) * ib * ib
            norm = jnp.sqrt(nx * nx + ny * ny)
            return s, nx / norm, ny / norm
        return self._fourier_exit(px, py, ux, uy)

    def _fourier_exit(self, px, py, ux, uy):
        # f(theta) = det(x(theta) - p, u) is decreasing on the half turn where n . u > 0
        # (f' = -rho n.u) and the exit is its only root there: Newton, kept inside a
        # shrinking bracket by bisection; the start is the exit from the circle r0. The
        # angle is theta = phi + d with phi the direction of u and |d| <= pi/2, and
        # (cos, sin) theta is u turned by d with polynomial cos and sin of d: XLA's own
        # trigonometric functions are slow on the CPU and its fusion repeats them.
        r0 = self.params[0]
        b = px * ux + py * uy
        c = px * px + py * py - r0 * r0
        s0 = jnp.sqrt(jnp.maximum(b * b - c, 0)) - b
        hx, hy = px + s0 * ux, py + s0 * uy
        half = np.float32(np.pi / 2)
        d = jnp.clip(jnp.arctan2(ux * hy - uy * hx, ux * hx + uy * hy), -half, half)

        def turn(d):
            cd, sd = _cos_sin(d)
            return ux * cd - uy * sd, uy * cd + ux * sd

        lo, hi = -half + 0 * d, half + 0 * d
        for _ in range(_FOURIER_STEPS):
            c1, s1 = turn(d)
            h, h1, h2 = self._series(c1, s1)
            f = (h * c1 - h1 * s1 - px) * uy - (h * s1 + h1 * c1 - py) * ux
            fp = -(h + h2) * (c1 * ux + s1 * uy)
            lo, hi = jnp.where(f > 0, d, lo), jnp.where(f > 0, hi, d)
            new = d - f / jnp.where(fp == 0, -_TINY, fp)
            # inclusive: once converged, the step lands on the bracket's end it just set
            d = jnp.where((new >= lo) & (new <= hi), new, 0.5 * (lo + hi))
        c1, s1 = turn(d)
        h, h1, _ = self._series(c1, s1)
        s = (h * c1 - h1 * s1 - px) * ux + (h * s1 + h1 * c1 - py) * uy
        return s, c1, s1

    def chord(self, px, py, ux, uy):
        """Both crossings of the whole line p + s u (u unit) with the footprint curve.

        Returns (s_in, s_out, hit, (nx_in, ny_in), (nx_out, ny_out)): the line enters at
        s_in and leaves at s_out (s_in < s_out) when ``hit``; outward normals there.
        Where the line misses, ``hit`` is False and the rest is finite but meaningless.
        """
        if self.kind in ("circle", "ellipse"):
            ia = 1 / self.params[0]
            ib = ia if self.kind == "circle" else 1 / self.params[1]
            wx, wy, qx, qy = ux * ia, uy * ib, px * ia, py * ib
            A = wx * wx + wy * wy
            B = qx * wx + qy * wy
            C = qx * qx + qy * qy - 1
            disc2 = B * B - A * C
            hit = disc2 > 0
            disc = jnp.sqrt(jnp.maximum(disc2, 0))
            s_in, s_out = (-B - disc) / A, (-B + disc) / A

            def normal(s):
                nx, ny = (px + s * ux) * ia * ia, (py + s * uy) * ib * ib
                norm = jnp.maximum(jnp.sqrt(nx * nx + ny * ny), _TINY)
                return nx / norm, ny / norm

            return s_in, s_out, hit, normal(s_in), normal(s_out)
        # Fourier: the support points x(theta_m), x(theta_m + pi) of the line's normal m
        # bound the width of the body across the line; the point of their segment on the
        # line is inside (convexity), and the exits from it both ways are the crossings.
        mx, my = -uy, ux
        cpos = mx * px + my * py
        hp, hp1, _ = self._series(mx, my)
        hm, hm1, _ = self._series(-mx, -my)
        xp, yp = hp * mx - hp1 * my, hp * my + hp1 * mx
        xm, ym = -hm * mx + hm1 * my, -hm * my - hm1 * mx
        width = hp + hm
        hit = (cpos > -hm) & (cpos < hp)
        t = jnp.clip((cpos + hm) / width, 0.0, 1.0)
        qx, qy = xm + t * (xp - xm), ym + t * (yp - ym)
        qx, qy = jnp.where(hit, qx, 0 * qx), jnp.where(hit, qy, 0 * qy)
        sq = (qx - px) * ux + (qy - py) * uy
        sf, nxo, nyo = self._fourier_exit(qx, qy, ux, uy)
        sb, nxi, nyi = self._fourier_exit(qx, qy, -ux, -uy)
        return sq - sb, sq + sf, hit, (nxi, nyi), (nxo, nyo)

    def inside(self, px, py):
        """Whether p (local frame) is strictly inside the footprint."""
        if self.kind == "circle":
            return px * px + py * py < self.params[0] ** 2
        if self.kind == "ellipse":
            return (px / self.params[0]) ** 2 + (py / self.params[1]) ** 2 < 1
        s_in, s_out, hit, _, _ = self.chord(px, py, 1.0 + 0 * px, 0 * px)
        return hit & (s_in < 0) & (s_out > 0)

    def gauge(self, px, py):
        """|p| / (distance from the centre to the wall toward p): < 1 inside, > 1 outside."""
        r = jnp.sqrt(px * px + py * py)
        safe = jnp.maximum(r, _TINY)
        ux, uy = jnp.where(r > 0, px / safe, 1.0), jnp.where(r > 0, py / safe, 0.0)
        s, _, _ = self.exit(0 * px, 0 * py, ux, uy)
        return r / s


# ---------------------------------------------------------------------------------------
# The Monte Carlo tracer
# ---------------------------------------------------------------------------------------


class _Light(eqx.Module):
    """What the tracer kernel needs about the source, in the wall's local frame (float32).

    mode: "inside" (lamp inside the footprint or on it), "outside" (lamp outside, above
    the rim) or "parallel". For lamps: S, H and the sampling cone (axis, e1, e2, cos_a);
    for the sun: the travel direction u (unit, 2D), the slope tan(e) and the bounding box.
    """

    mode: str = eqx.field(static=True)
    S: jax.Array
    H: jax.Array
    D: jax.Array
    axis: jax.Array
    e1: jax.Array
    e2: jax.Array
    cos_a: jax.Array
    u: jax.Array
    slope: jax.Array
    box: jax.Array
    weight: jax.Array  # flux per sampled ray, in E_ref * mm^2


def _light(scene, kernel, rays):
    """Set up the sampling of the source for ``rays`` rays (float64 geometry here)."""
    wall, D = scene.wall, scene.wall_height
    c = np.asarray(wall.pose.center, float)
    a = float(wall.pose.rotation)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])  # to local
    theta = np.linspace(-np.pi, np.pi, 2048, endpoint=False)
    pts = (np.asarray(wall.point(jnp.asarray(theta))) - c) @ rot.T
    r_max = float(np.max(np.hypot(pts[:, 0], pts[:, 1]))) * 1.001
    box = np.array([pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max()])
    box = box + np.array([-1, 1, -1, 1]) * 1e-3 * r_max
    zeros3 = np.zeros(3)
    if scene.is_parallel:
        e = scene.elevation
        frm = float(scene.source.from_angle(wall))
        u = rot @ -np.array([math.cos(frm), math.sin(frm)])
        area = (box[1] - box[0]) * (box[3] - box[2])
        mode = "parallel"
        S, H, axis, e1, e2, cos_a = np.zeros(2), 0.0, zeros3, zeros3, zeros3, 0.0
        slope = min(math.tan(e), 1e12)
        weight = area / rays
    else:
        S = rot @ (np.asarray(scene.source.position, float) - c)
        H = scene.height
        gap = float(wall.signed_distance(scene.source.position))
        mode = "inside" if gap >= -1e-9 * float(wall.mean_radius()) else "outside"
        to_opening = np.array([-S[0], -S[1], D - H])
        dist = float(np.linalg.norm(to_opening))
        if mode == "inside" or dist <= r_max:
            axis, cos_a = np.array([0.0, 0.0, -1.0]), 0.0  # the lower hemisphere
        else:
            axis, cos_a = to_opening / dist, math.sqrt(1 - (r_max / dist) ** 2)
        e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        d_c = math.sqrt(float(S @ S) + H * H)  # distance to the footprint centre's foot
        intensity = d_c**3 / H  # radiant intensity giving E_ref = 1 at the centre
        weight = intensity * 2 * math.pi * (1 - cos_a) / rays
        u, slope = np.array([1.0, 0.0]), 1.0
    f = lambda v: jnp.asarray(v, F32)  # noqa: E731
    return _Light(mode, f(S), f(H), f(D), f(axis), f(e1), f(e2), f(cos_a), f(u), f(slope),
                  f(box), f(weight))


def _trace_chunk(kernel, light, key, n, valid, bounces):
    """Trace ``n`` rays; the first ``valid`` of them count (the rest weigh nothing).

    Returns (x, y, order, weight) of the landing points in the wall's local frame, mm:
    ``order`` is the number of wall hits before landing on the floor inside the cup, -1
    for rays that never land there (their weight is 0). ``weight`` is before the
    reflectivity (the caller multiplies by r^order).
    """
    xi = jax.random.uniform(key, (2, n), dtype=F32)
    live = jnp.arange(n) < valid
    if light.mode == "parallel":
        # uniform over the opening: the rim plane z = D crossed inside the footprint
        b = light.box
        px = b[0] + (b[1] - b[0]) * xi[0]
        py = b[2] + (b[3] - b[2]) * xi[1]
        ux, uy = light.u[0] + 0 * px, light.u[1] + 0 * px
        live = live & kernel.inside(px, py)
        ell = light.D / light.slope + 0 * px  # horizontal way left to the plane z = 0
        s, nx, ny = kernel.exit(px, py, ux, uy)
        escape = jnp.zeros(n, bool)
    else:
        # uniform in solid angle inside the cone (axis, cos_a)
        cz = 1 - xi[0] * (1 - light.cos_a)
        sz = jnp.sqrt(jnp.maximum(1 - cz * cz, 0))
        phi = np.float32(2 * np.pi) * xi[1]
        cp, sp = jnp.cos(phi), jnp.sin(phi)
        d = [cz * light.axis[i] + sz * (cp * light.e1[i] + sp * light.e2[i]) for i in range(3)]
        hn = jnp.sqrt(d[0] * d[0] + d[1] * d[1])
        down = -d[2]
        live = live & (down > 0)
        safe_hn = jnp.maximum(hn, _TINY)
        ux, uy = jnp.where(hn > 0, d[0] / safe_hn, 1.0), jnp.where(hn > 0, d[1] / safe_hn, 0.0)
        run = hn / jnp.maximum(down, _TINY)  # horizontal distance per unit of height
        ell = light.H * run
        ell_rim = (light.H - light.D) * run  # where the ray is at the rim's height
        px, py = light.S[0] + 0 * ux, light.S[1] + 0 * ux
        if light.mode == "inside":
            s, nx, ny = kernel.exit(px, py, ux, uy)
            escape = s <= ell_rim  # meets the curve above the rim: leaves the cup
        else:
            s_in, s, hit, _, (nx, ny) = kernel.chord(px, py, ux, uy)
            # enters over the near rim (height >= D there) and before it lands
            live = live & hit & (s_in > 0) & (s_in <= ell_rim) & (ell > s_in)
            escape = s <= ell_rim  # passes over the far rim too
    order = jnp.full(n, -1, jnp.int32)
    lx, ly = jnp.zeros(n, F32), jnp.zeros(n, F32)
    alive = live
    for k in range(bounces + 1):
        land = alive & (ell <= s)
        lx, ly = jnp.where(land, px + ell * ux, lx), jnp.where(land, py + ell * uy, ly)
        order = jnp.where(land, k, order)
        alive = alive & ~land
        if k == 0:
            alive = alive & ~escape
        if k == bounces:
            break
        px, py, ell = px + s * ux, py + s * uy, ell - s
        dn = 2 * (ux * nx + uy * ny)
        ux, uy = ux - dn * nx, uy - dn * ny
        s, nx, ny = kernel.exit(px, py, ux, uy)
    weight = jnp.where(order >= 0, light.weight, 0.0).astype(F32)
    return lx, ly, order, weight


@eqx.filter_jit
def _photons_kernel(kernel, light, key, n, valid, bounces):
    lx, ly, order, weight = _trace_chunk(kernel, light, key, n, valid, bounces)
    wx, wy = kernel.to_world(lx, ly)
    return wx, wy, order, weight


@eqx.filter_jit
def _pixel_photons(kernel, light, camera, key, n, valid, bounces, refl):
    """Trace a chunk; returns the photons' pixels (u, v), order and weight (r^order in)."""
    lx, ly, order, weight = _trace_chunk(kernel, light, key, n, valid, bounces)
    weight = weight * refl ** jnp.maximum(order, 0).astype(F32)
    u, v = _project_plane_f32(camera, *kernel.to_world(lx, ly))
    if isinstance(camera, Pinhole):
        # a landing the camera does not see (behind the near wall: its line of sight is
        # outside the footprint at the rim's height) goes to no pixel; it keeps its flux
        C = camera.center.astype(F32)
        t = light.D / C[2]
        cx, cy = kernel.to_local(C[0] + 0 * lx, C[1] + 0 * ly)
        mx, my = lx + t * (cx - lx), ly + t * (cy - ly)
        seen = kernel.inside(mx, my) if kernel.kind != "fourier" else kernel.gauge(mx, my) < 1
        u = jnp.where(seen, u, -10.0)
    return u, v, order, weight


@eqx.filter_jit
def _splat(camera, bounces, acc, flux, u, v, order, weight):
    """Add photons bilinearly to ``acc`` ((H+2) (W+2),) and their flux to ``flux`` (N+1,).

    A separate compilation from the tracer on purpose: fused into one, XLA re-runs the
    whole trace for every operand of the scatter (about ten times slower).
    """
    W, H = camera.width, camera.height
    ok = (order >= 0) & (u > -1) & (u < W) & (v > -1) & (v < H)
    i0, j0 = jnp.floor(u), jnp.floor(v)
    fu, fv = u - i0, v - j0
    # the accumulator has a margin of one pixel: pixel (i, j) is at [j + 1, i + 1]
    i = jnp.where(ok, i0.astype(jnp.int32) + 1, 0)
    j = jnp.where(ok, j0.astype(jnp.int32) + 1, 0)
    w = jnp.where(ok, weight, 0.0)
    base = j * (W + 2) + i
    idx = jnp.concatenate([base, base + 1, base + W + 2, base + W + 3])
    ws = jnp.concatenate([w * (1 - fu) * (1 - fv), w * fu * (1 - fv),
                          w * (1 - fu) * fv, w * fu * fv])
    acc = acc.at[idx].add(ws)
    # float64 totals: a float32 sum over a chunk would drift by ~1e-3
    flux = flux + jnp.zeros(bounces + 1).at[jnp.maximum(order, 0)].add(weight.astype(float))
    return acc, flux


def _project_plane_f32(camera, x, y):
    """Pixels (u, v) of floor points (x, y, 0) in float32 (the camera's ``project``, fused)."""
    if isinstance(camera, Orthographic):
        s = camera.scale.astype(F32)
        c, sn = jnp.cos(camera.rotation).astype(F32), jnp.sin(camera.rotation).astype(F32)
        u0, v0 = camera.center.astype(F32)
        return u0 + s * (c * x - sn * y), v0 - s * (sn * x + c * y)
    R = camera.rotation.astype(F32)
    C = camera.center.astype(F32)
    dx, dy, dz = x - C[0], y - C[1], -C[2]
    xc = [dx * R[0, i] + dy * R[1, i] + dz * R[2, i] for i in range(3)]
    a, b = xc[0] / xc[2], xc[1] / xc[2]
    r2 = a * a + b * b
    k = camera.k.astype(F32)
    f = camera.focal.astype(F32) * (1 + r2 * (k[0] + k[1] * r2))
    p = camera.principal.astype(F32)
    return p[0] + f * a, p[1] + f * b


def _key(seed, chunk):
    return jax.random.fold_in(jax.random.key(seed), chunk)


def trace_photons(scene, rays=None, seed=None):
    """Trace rays and return every landing on the floor inside the cup (for tests).

    Arguments:
        scene: a ``Scene``. rays, seed: override the scene's.

    Returns:
        dict of numpy arrays over the sampled rays: ``x``, ``y`` (mm, cavity frame),
        ``order`` (wall hits before landing, -1: did not land inside) and ``weight``
        (flux in E_ref * mm^2, the reflectivity included).
    """
    rays = scene.rays if rays is None else int(rays)
    seed = scene.seed if seed is None else int(seed)
    kernel = WallKernel.from_wall(scene.wall)
    light = _light(scene, kernel, rays)
    out = {k: [] for k in ("x", "y", "order", "weight")}
    for c in range(-(-rays // CHUNK)):
        valid = min(CHUNK, rays - c * CHUNK)
        x, y, o, w = (np.asarray(a) for a in _photons_kernel(
            kernel, light, _key(seed, c), CHUNK, jnp.asarray(valid), scene.bounces))
        for k, a in zip(out, (x[:valid], y[:valid], o[:valid], w[:valid])):
            out[k].append(a)
    out = {k: np.concatenate(v) for k, v in out.items()}
    out["weight"] = out["weight"] * np.where(out["order"] >= 0,
                                             scene.reflectivity ** np.maximum(out["order"], 0), 0)
    return out


def trace_floor(scene, rays=None, seed=None, progress=False):
    """Trace the Monte Carlo part: the floor irradiance splatted into the image.

    Returns:
        (flux (H, W) float64, flux per bounce order (N+1,) float64, seconds): ``flux`` is
        the flux landing in each pixel (bilinear splat; landings the camera does not see
        left out) in E_ref * mm^2; ``flux / pixel area on the floor`` is the irradiance in
        units of E_ref. The flux per order counts every landing, seen or not.
    """
    rays = scene.rays if rays is None else int(rays)
    seed = scene.seed if seed is None else int(seed)
    cam = scene.camera
    kernel = WallKernel.from_wall(scene.wall)
    light = _light(scene, kernel, rays)
    refl = jnp.asarray(scene.reflectivity, F32)
    chunks = -(-rays // CHUNK)
    lock = threading.Lock()
    done = [0]
    bar = _progress(chunks, progress)

    def work(worker):
        acc = jnp.zeros(((cam.height + 2) * (cam.width + 2),), F32)
        flux = jnp.zeros(scene.bounces + 1)
        totals = np.zeros(scene.bounces + 1)
        image = np.zeros((cam.height + 2) * (cam.width + 2))
        # float32 sums stay exact enough over a block of chunks; blocks add in float64
        for i, c in enumerate(range(worker, chunks, THREADS)):
            valid = jnp.asarray(min(CHUNK, rays - c * CHUNK))
            photons = _pixel_photons(kernel, light, cam, _key(seed, c), CHUNK, valid,
                                     scene.bounces, refl)
            acc, flux = _splat(cam, scene.bounces, acc, flux, *photons)
            if i % 16 == 15:
                image += np.asarray(acc)
                totals += np.asarray(flux)
                acc, flux = jnp.zeros_like(acc), jnp.zeros_like(flux)
            with lock:
                done[0] += 1
                bar(done[0])
        return image + np.asarray(acc), totals + np.asarray(flux)

    start = time.perf_counter()
    with ThreadPoolExecutor(THREADS) as pool:
        parts = list(pool.map(work, range(min(THREADS, chunks))))
    seconds = time.perf_counter() - start
    bar(None)
    image = sum(p[0] for p in parts).reshape(cam.height + 2, cam.width + 2)[1:-1, 1:-1]
    return image, sum(p[1] for p in parts), seconds


def _progress(total, enabled):
    """A callback drawing a rich progress bar (``None`` closes it); a no-op if disabled."""
    if not enabled:
        return lambda done: None
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    prog = Progress(TextColumn("rendering"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeRemainingColumn(), transient=True)
    task = prog.add_task("render", total=total)
    prog.start()

    def update(done):
        if done is None:
            prog.stop()
        else:
            prog.update(task, completed=done)

    return update


# ---------------------------------------------------------------------------------------
# Shading of each pixel: what the camera sees there and how it is lit (closed form)
# ---------------------------------------------------------------------------------------

FLOOR, TABLE, INNER, OUTER, RIM, SKY = range(6)


@eqx.filter_jit
def _see(kernel, camera, D, rim_gauge, plane_density=False):
    """What each pixel sees: (surface (H, W) int, point (H, W, 3) mm, normal (H, W, 2)),
    and with ``plane_density`` the floor's pixels per mm^2 where each pixel's ray meets the
    plane z = 0, seen or not (meaningless for the sky's pixels).

    The camera's ray comes down to the rim plane z = D (nothing is higher); from there its
    horizontal line either lies inside the footprint (it goes on to the far inner wall or
    to the floor) or outside (to the outer face or to the table). The rim top is the band
    of the plane z = D just outside the footprint, ``rim_gauge`` = 1 + width / R wide.
    """
    H, W = camera.height, camera.width
    v, u = jnp.meshgrid(jnp.arange(H, dtype=float), jnp.arange(W, dtype=float), indexing="ij")
    origin, d = camera.pixel_rays(jnp.stack([u, v], -1), D + 1.0)
    down = -d[..., 2]
    t = (origin[..., 2] - D) / jnp.maximum(down, _TINY)
    P = origin + t[..., None] * d
    hn = jnp.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    vertical = hn < 1e-9
    safe = jnp.maximum(hn, _TINY)
    ux, uy = jnp.where(vertical, 1.0, d[..., 0] / safe), jnp.where(vertical, 0.0, d[..., 1] / safe)
    to_floor = jnp.where(vertical, 0.0, D * hn / jnp.maximum(down, _TINY))
    lx, ly = kernel.to_local(P[..., 0], P[..., 1])
    lux, luy = kernel.dir_to_local(ux, uy)
    s_in, s_out, hit, n_in, n_out = kernel.chord(lx, ly, lux, luy)
    inside = kernel.inside(lx, ly)
    rim = ~inside & (kernel.gauge(lx, ly) < rim_gauge)
    to_inner = inside & ~vertical & (s_out < to_floor)
    to_outer = ~inside & ~vertical & hit & (s_in > 0) & (s_in < to_floor)
    surface = jnp.where(inside, FLOOR, TABLE)
    surface = jnp.where(to_inner, INNER, surface)
    surface = jnp.where(to_outer, OUTER, surface)
    surface = jnp.where(rim, RIM, surface)
    surface = jnp.where(down <= 0, SKY, surface)
    run = jnp.where(to_inner, s_out, jnp.where(to_outer, s_in, to_floor))
    run = jnp.where(rim, 0.0, run)
    z = jnp.where(to_inner | to_outer, D - run * down / safe, jnp.where(rim, D, 0.0))
    point = jnp.stack([P[..., 0] + run * ux, P[..., 1] + run * uy, z], -1)
    nx = jnp.where(to_inner, -n_out[0], n_in[0])  # the inner face looks into the cup
    ny = jnp.where(to_inner, -n_out[1], n_in[1])
    normal = jnp.stack(kernel.dir_to_world(nx, ny), -1)
    if plane_density:  # pixels per mm^2 of z = 0 where each ray meets it, seen or not
        t0 = origin[..., 2] / jnp.maximum(down, _TINY)
        return surface, point, normal, _floor_density(camera, origin + t0[..., None] * d)
    return surface, point, normal


def _irradiance(scene, kernel, surface, point, normal):
    """Direct irradiance (units of E_ref) of the table, walls and rim at ``point`` (closed form).

    The floor is left at 0: its light comes from the Monte Carlo tracer.
    """
    D = scene.wall_height
    x, y, z = point[..., 0], point[..., 1], point[..., 2]
    if scene.is_parallel:
        e = scene.elevation
        frm = float(scene.source.from_angle(scene.wall))
        toward = np.array([math.cos(frm) * math.cos(e), math.sin(frm) * math.cos(e), math.sin(e)])
        wx = jnp.full_like(x, toward[0]); wy = jnp.full_like(x, toward[1])
        wz = jnp.full_like(x, toward[2])
        scale = 1 / math.sin(e)  # E_ref is the horizontal irradiance
        falloff = scale
        h_dist = None
    else:
        sx, sy = scene.source_xy
        Hs = scene.height
        d_c = math.sqrt((sx - float(scene.wall.pose.center[0])) ** 2
                        + (sy - float(scene.wall.pose.center[1])) ** 2 + Hs * Hs)
        I0 = d_c**3 / Hs
        vx, vy, vz = sx - x, sy - y, Hs - z
        dist = jnp.sqrt(vx * vx + vy * vy + vz * vz)
        wx, wy, wz = vx / dist, vy / dist, vz / dist
        falloff = I0 / dist**2
        h_dist = jnp.sqrt(vx * vx + vy * vy)
    hx = jnp.sqrt(wx * wx + wy * wy)
    safe = jnp.maximum(hx, _TINY)
    # the horizontal line from the point toward the light, and where it crosses the wall
    lx, ly = kernel.to_local(x, y)
    dx, dy = kernel.dir_to_local(wx / safe, wy / safe)
    s_in, s_out, hit, _, _ = kernel.chord(lx, ly, dx, dy)
    climb = wz / safe  # height gained per unit of horizontal distance toward the light
    nx, ny = normal[..., 0], normal[..., 1]
    cos_wall = nx * wx + ny * wy
    far = jnp.inf if h_dist is None else h_dist
    # table: shadowed where its line to the light meets the wall below the rim
    cross_in = hit & (s_in > 0) & (s_in < far)
    table_lit = ~(cross_in & (z + climb * s_in < D))
    # inner wall: its line leaves the footprint at s_out; lit if the light is nearer, or
    # if the line passes over the rim there
    inner_lit = (cos_wall > 0) & ((far <= s_out) | (z + climb * s_out >= D))
    outer_lit = cos_wall > 0
    E = jnp.zeros_like(x)
    E = jnp.where(surface == TABLE, jnp.where(table_lit, falloff * wz, 0.0), E)
    E = jnp.where(surface == INNER, jnp.where(inner_lit, falloff * cos_wall, 0.0), E)
    E = jnp.where(surface == OUTER, jnp.where(outer_lit, falloff * cos_wall, 0.0), E)
    E = jnp.where(surface == RIM, falloff * jnp.maximum(wz, 0.0), E)
    return E


def _floor_density(camera, point):
    """Pixels per mm^2 of the floor at ``point`` (the Jacobian of the projection)."""
    if isinstance(camera, Orthographic):
        return jnp.full(point.shape[:-1], camera.scale**2)
    h = 1e-3
    dx = jnp.array([h, 0.0, 0.0])
    dy = jnp.array([0.0, h, 0.0])
    ju = (camera.project(point + dx) - camera.project(point - dx)) / (2 * h)
    jv = (camera.project(point + dy) - camera.project(point - dy)) / (2 * h)
    return jnp.abs(ju[..., 0] * jv[..., 1] - ju[..., 1] * jv[..., 0])


def _table_texture(point, extras, seed):
    """Albedo of a wooden table at floor points (..., 3): straight grain, gently bent, with
    rings of varying width and a slow change of tone (texture 0 gives a plain table)."""
    rng = np.random.default_rng([seed, 7])
    x, y = np.asarray(point[..., 0]), np.asarray(point[..., 1])
    period = extras["texture_period_mm"]
    a = rng.uniform(0, np.pi)
    along = x * math.cos(a) + y * math.sin(a)
    across = -x * math.sin(a) + y * math.cos(a)

    def smooth(scale, terms=5):
        out = np.zeros_like(x)
        for _ in range(terms):
            k = rng.normal(size=2) / scale
            out += np.sin(2 * np.pi * (k[0] * along + k[1] * across) + rng.uniform(0, 2 * np.pi))
        return out / math.sqrt(terms)

    phase = (across + 0.35 * period * smooth(25 * period)) / period
    rings = np.sin(2 * np.pi * phase + 1.5 * smooth(8 * period)) ** 2
    pattern = 0.8 * (rings - 0.5) * 2 + 0.4 * smooth(40 * period)
    return extras["table_albedo"] * (1 + extras["table_texture"] * 0.5 * np.clip(pattern, -1.5, 1.5))


def rim_glints(scene, samples=4096):
    """Specular glints on the rim, a rounded lip at height D along the footprint curve.

    The lip's normals at a rim point sweep the vertical half-plane through the wall's
    outward normal n (from n through +z to -n); a glint is where the half vector of the
    directions to the light and to the camera lies in that half-plane.

    Returns:
        (K, 3) glint points in mm (the rim points where it happens).
    """
    wall, D = scene.wall, scene.wall_height
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    x = np.asarray(wall.point(jnp.asarray(theta)))
    n = np.stack([np.cos(theta), np.sin(theta)], -1)
    X = np.concatenate([x, np.full((samples, 1), D)], -1)
    if scene.is_parallel:
        frm, e = float(scene.source.from_angle(wall)), scene.elevation
        ws = np.broadcast_to([math.cos(frm) * math.cos(e), math.sin(frm) * math.cos(e),
                              math.sin(e)], X.shape)
    else:
        ws = np.array([*scene.source_xy, scene.height]) - X
        ws = ws / np.linalg.norm(ws, axis=-1, keepdims=True)
    C = scene.camera.position()
    if C is None:
        wc = np.broadcast_to([0.0, 0.0, 1.0], X.shape)
    else:
        wc = np.asarray(C) - X
        wc = wc / np.linalg.norm(wc, axis=-1, keepdims=True)
    h = ws + wc
    f = h[:, 0] * n[:, 1] - h[:, 1] * n[:, 0]  # det(h_xy, n): zero when h is in the plane
    idx = np.flatnonzero((np.sign(f) != np.sign(np.roll(f, -1))) & (h[:, 2] > 0))
    return X[idx]


_EDGE_STEP_PX = 0.25  # spacing of the floor's outline polyline, px


def tent_share(d, nx, ny):
    """Share of the splat's footprint on one side of a line: the integral of the tent
    kernel T(x) T(y), T(t) = max(0, 1 - |t|), over n . (x, y) < d (n unit).

    n . (X, Y) with X and Y tent-distributed is the sum of four uniform variables, of widths
    |nx|, |nx|, |ny|, |ny|; its distribution function is the second central differences
    (steps a = |nx| and b = |ny|) of z_+^4 / (24 a^2 b^2). Widths below 1e-3 are raised to
    1e-3 (a change of the distribution below 1e-6 px^2 in variance, no cancellation).
    """
    a = np.maximum(np.abs(nx), 1e-3)
    b = np.maximum(np.abs(ny), 1e-3)
    out = 0.0
    for sa, wa in ((-1, 1.0), (0, -2.0), (1, 1.0)):
        for sb, wb in ((-1, 1.0), (0, -2.0), (1, 1.0)):
            out = out + wa * wb * np.maximum(d + sa * a + sb * b, 0.0) ** 4
    return np.clip(out / (24 * a * a * b * b), 0.0, 1.0)


def _outline_px(scene, z):
    """The footprint curve at height z in pixels: a closed polyline, spacing <= 0.25 px."""
    wall, cam = scene.wall, scene.camera

    def project(n):
        theta = np.linspace(-np.pi, np.pi, n, endpoint=False)
        xy = np.asarray(wall.point(jnp.asarray(theta)), float)
        X = np.concatenate([xy, np.full((n, 1), float(z))], -1)
        return np.asarray(cam.project(jnp.asarray(X)), float)

    coarse = project(1024)
    step = np.max(np.hypot(*(np.roll(coarse, -1, 0) - coarse).T))
    # a power of two: few array sizes, so that JAX compiles its operations few times
    return project(1024 * 2 ** max(0, math.ceil(math.log2(step / _EDGE_STEP_PX))))


def _signed_distance_px(curve, q):
    """Signed distance (px, > 0 inside), outward normal and inward curvature (1/px) of the
    closed polyline ``curve`` (n, 2), dense and convex-like, at the points ``q`` (m, 2)."""
    from scipy.spatial import cKDTree

    nxt, prv = np.roll(curve, -1, 0), np.roll(curve, 1, 0)
    orient = np.sign(np.sum(curve[:, 0] * nxt[:, 1] - nxt[:, 0] * curve[:, 1]))
    seg = nxt - curve  # segment i runs from vertex i to i + 1
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    tangent = seg / seg_len[:, None]
    normal = orient * np.stack([tangent[:, 1], -tangent[:, 0]], -1)  # outward
    a, b = curve - prv, nxt - curve  # the circle through three vertices: curvature
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    kappa = orient * 2 * cross / (np.hypot(*a.T) * np.hypot(*b.T) * np.hypot(*(nxt - prv).T))
    _, i = cKDTree(curve).query(q)
    n = len(curve)
    best_d = np.full(len(q), np.inf)
    best_s = np.zeros(len(q), int)
    for s in (i, (i - 1) % n):  # the two segments at the nearest vertex
        t = np.clip(np.sum((q - curve[s]) * tangent[s], -1), 0, seg_len[s])
        foot = curve[s] + t[:, None] * tangent[s]
        dist = np.hypot(*(q - foot).T)
        better = dist < best_d
        best_d, best_s = np.where(better, dist, best_d), np.where(better, s, best_s)
    sd = np.sum((curve[best_s] - q) * normal[best_s], -1)  # the segment's line, > 0 inside
    return sd, normal[best_s], 0.5 * (kappa[best_s] + kappa[(best_s + 1) % n])


def floor_share(scene, surface):
    """Share of each pixel's footprint (the splat's tent kernel) that sees the floor.

    The floor the camera sees is the image of the footprint at z = 0 intersected with the
    image of the footprint at z = D (the opening it is seen through; the same curve for a
    top-down camera). Pixels within 2 px of either curve get the tent's share of the
    curve's inner side, from their signed distance to a dense polyline of the curve, its
    normal and, to first order, its curvature (the disc is smaller than its tangent
    half-plane: d - kappa Var(t) / 2 with Var(t) = 1/6 px^2 along the tangent). Where the
    two curves cross (both within 1.5 px: a few pixels of an oblique view) the share is that
    of the wedge between both lines. Elsewhere the share is 1 on the floor, 0 off.

    Returns:
        (H, W) float64.
    """
    H, W = surface.shape
    share = (surface == FLOOR).astype(float)
    heights = [0.0] if isinstance(scene.camera, Orthographic) else [0.0, scene.wall_height]
    curves = [_outline_px(scene, z) for z in heights]
    offsets = np.arange(-2, 3)
    cand = []
    for c in curves:  # pixels within 2 px of a vertex (every 4th: 1 px apart at most)
        base = np.rint(c[::4]).astype(np.int64)
        u, v = np.broadcast_arrays(base[:, 0, None, None] + offsets[None, :, None],
                                   base[:, 1, None, None] + offsets[None, None, :])
        u, v = u.ravel(), v.ravel()
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        cand.append(v[ok] * W + u[ok])
    idx = np.unique(np.concatenate(cand))
    if len(idx) == 0:
        return share
    q = np.stack([idx % W, idx // W], -1).astype(float)
    lines = []
    for c in curves:
        d, n, kappa = _signed_distance_px(c, q)
        lines.append((d - kappa / 12, n))
    f = np.prod([tent_share(d, n[:, 0], n[:, 1]) for d, n in lines], 0)
    if len(lines) == 2:
        # where the two curves cross, the footprint meets both lines: the tent's share of
        # the wedge, by a 64 x 64 tent-weighted midpoint rule (a few pixels)
        (d0, n0), (d1, n1) = lines
        both = np.flatnonzero((np.abs(d0) < 1.5) & (np.abs(d1) < 1.5))
        t = (np.arange(64) + 0.5) / 32 - 1
        w = 1 - np.abs(t)
        w2 = (w[:, None] * w[None, :] / np.sum(w) ** 2).ravel()
        x, y = np.meshgrid(t, t, indexing="ij")
        x, y = x.ravel(), y.ravel()
        for k in np.array_split(both, max(1, len(both) // 256)):
            inside = ((n0[k, 0, None] * x + n0[k, 1, None] * y < d0[k, None])
                      & (n1[k, 0, None] * x + n1[k, 1, None] * y < d1[k, None]))
            f[k] = inside @ w2
    share.ravel()[idx] = f
    return share


def shade(scene, floor_flux, antialias=True):
    """Compose the linear image: every surface's albedo times its irradiance.

    The floor's light comes from the splat (``trace_floor``: each photon spread over the
    pixels by a tent kernel), so a pixel on the floor's edge receives the floor's light of
    the part of its footprint that is floor. It receives the other surface's radiance
    (shaded at its centre, or for a floor pixel at the nearest pixel that is not floor)
    weighted by the rest of the same footprint (``floor_share``): the floor's edge is
    antialiased like the splat, with no dark line along it.

    Arguments:
        scene: the ``Scene``. floor_flux: (H, W) flux per pixel from ``trace_floor``.
        antialias: False shades every pixel at its centre only, the floor's light kept on
            floor pixels (the renderer before antialiasing, for comparisons).

    Returns:
        (radiance (H, W) float32 in units of a white surface at E_ref, surface (H, W)).
    """
    cam, ex = scene.camera, scene.extras
    kernel = WallKernel.from_wall(scene.wall, dtype=jnp.float64)
    rim_gauge = 1 + ex["rim_width_mm"] / float(scene.wall.mean_radius())
    if isinstance(cam, Orthographic) or not antialias:
        surface, point, normal = _see(kernel, cam, jnp.asarray(scene.wall_height), rim_gauge)
        density = _floor_density(cam, point)
    else:  # the floor's density where each pixel's ray meets z = 0, seen or not
        surface, point, normal, density = _see(kernel, cam, jnp.asarray(scene.wall_height),
                                               rim_gauge, True)
    E = _irradiance(scene, kernel, surface, point, normal)
    surface, point, E, density = (np.asarray(a) for a in (surface, point, E, density))
    floor = np.where(floor_flux > 0, floor_flux * density, 0.0)  # no 0 * inf (the sky)
    albedo = np.select(
        [surface == FLOOR, surface == TABLE, surface == RIM, surface == SKY],
        [ex["floor_albedo"], _table_texture(point, ex, scene.seed), 0.9 * ex["wall_albedo"] + 0.1, 0],
        ex["wall_albedo"])
    if not antialias:
        light = np.where(surface == FLOOR, floor, E) + ex["ambient"]
        return (albedo * light).astype(np.float32), surface
    from scipy import ndimage

    share = floor_share(scene, surface)
    other = albedo * (E + ex["ambient"])  # the surface that is not floor, where it is seen
    on_floor = surface == FLOOR
    edge = on_floor & (share < 1)
    if edge.any() and not on_floor.all():
        _, (jj, ii) = ndimage.distance_transform_edt(on_floor, return_indices=True)
        other[edge] = other[jj[edge], ii[edge]]
    radiance = ex["floor_albedo"] * (floor + ex["ambient"] * share) + (1 - share) * other
    return radiance.astype(np.float32), surface


# ---------------------------------------------------------------------------------------
# Sensor
# ---------------------------------------------------------------------------------------


def expose(scene, radiance, glints=None):
    """The sensor: exposure, PSF, glints, light falloff, noise, saturation, gamma, quantisation.

    Arguments:
        radiance: (H, W) float32 from ``shade``. glints: (K, 2) glint pixels or None.

    Returns:
        (H, W) uint8 or uint16 image (JPEG-compressed and decoded if jpeg_quality is set).
    """
    sen, ex = scene.sensor, scene.extras
    H, W = radiance.shape
    img = radiance * np.float32(sen["exposure"])
    if glints is not None and len(glints) and ex["glint"] > 0:
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        g = ex["glint_sigma_px"] or 1.0
        for gu, gv in glints:
            if -3 * g < gu < W + 3 * g and -3 * g < gv < H + 3 * g:
                img += np.float32(ex["glint"]) * np.exp(-((u - gu) ** 2 + (v - gv) ** 2) / (2 * g * g))
    if sen["psf_sigma_px"] > 0:
        img = cv2.GaussianBlur(img, (0, 0), sen["psf_sigma_px"], borderType=cv2.BORDER_REFLECT)
    if ex["vignetting"] > 0:
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((u - (W - 1) / 2) ** 2 + (v - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
        img = img * (1 - np.float32(ex["vignetting"]) * r2)
    rng = np.random.default_rng([scene.seed, 1])
    img = np.clip(img, 0, None)
    if sen["full_well"] > 0:
        img = rng.poisson(img * sen["full_well"]).astype(np.float32) / np.float32(sen["full_well"])
    if sen["read_noise"] > 0:
        img = img + rng.normal(0, sen["read_noise"], img.shape).astype(np.float32)
    img = np.clip(img, 0, 1) ** np.float32(1 / sen["gamma"])
    top = 2 ** sen["bit_depth"] - 1
    out = np.round(img * top).astype(np.uint8 if sen["bit_depth"] == 8 else np.uint16)
    if sen["jpeg_quality"]:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, sen["jpeg_quality"]])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


# ---------------------------------------------------------------------------------------
# The whole render
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class Render:
    """The result of ``render``.

    Attributes:
        image: (H, W) uint8 or uint16, the photo.
        radiance: (H, W) float32, the noise-free linear image before the sensor (no PSF).
        surface: (H, W) int, what each pixel sees (FLOOR, TABLE, INNER, OUTER, RIM, SKY).
        floor_flux: (H, W) float64, Monte Carlo flux per pixel (E_ref * mm^2).
        flux_per_order: (N+1,) flux landing on the floor after 0..N wall hits.
        glints: (K, 3) glint points, mm. rays, seed, seconds: what was traced and how fast.
    """

    image: np.ndarray
    radiance: np.ndarray
    surface: np.ndarray
    floor_flux: np.ndarray
    flux_per_order: np.ndarray
    glints: np.ndarray
    rays: int
    seed: int
    seconds: float


def render(scene, rays=None, seed=None, progress=False):
    """Render the photo of ``scene`` (see the module docstring).

    Arguments:
        scene: a ``Scene`` (``load_scene`` / ``parse_scene``).
        rays, seed: override ``[render]``. progress: draw a progress bar on stderr.

    Returns:
        A ``Render``.
    """
    rays = scene.rays if rays is None else int(rays)
    seed = scene.seed if seed is None else int(seed)
    scene = scene.replace(rays=rays, seed=seed)
    flux, per_order, seconds = trace_floor(scene, progress=progress)
    radiance, surface = shade(scene, flux)
    glints = rim_glints(scene) if scene.extras["glint"] > 0 else np.zeros((0, 3))
    glint_px = np.asarray(scene.camera.project(jnp.asarray(glints))) if len(glints) else None
    image = expose(scene, radiance, glint_px)
    return Render(image, radiance, surface, flux, per_order, glints, rays, seed, seconds)


def write_image(path, image, scene):
    """Write ``image`` to ``path`` (.png, or .jpg/.jpeg at sensor.jpeg_quality, default 95)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        ok, buf = cv2.imencode(".png", image)
    elif suffix in (".jpg", ".jpeg"):
        if image.dtype != np.uint8:
            raise errors.InputError("a JPEG is 8-bit: set sensor.bit_depth = 8 or write a .png")
        ok, buf = cv2.imencode(".jpg", image,
                               [cv2.IMWRITE_JPEG_QUALITY, scene.sensor["jpeg_quality"] or 95])
    else:
        raise errors.InputError(f"output {path}: expected a .png, .jpg or .jpeg file name")
    if not ok:
        raise errors.RunError(f"could not encode {path}")
    files.write_atomic(path, lambda f: f.write(buf.tobytes()))


def scene_path(text):
    """A scene file: the path, or the name of a file in the packaged model/scenes/."""
    path = Path(text)
    if path.is_file():
        return path
    name = text if text.endswith(".toml") else text + ".toml"
    packaged = specs.data_dir("model") / "scenes" / name
    if packaged.is_file():
        return packaged
    raise errors.InputError(f"no such scene file or scene name: {text!r}")
