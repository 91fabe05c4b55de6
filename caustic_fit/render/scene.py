"""The scene: its TOML file (``model/scenes/README.md``), validated into a ``Scene``.

The scene is a vertical wall (any wall of ``caustic_fit.optics.wall``: its cross-section
is the footprint curve) standing on the caustic plane z = 0 (a floor or a liquid surface)
up to the rim at z = D, a lamp at (x, y, H) inside or outside the footprint or the sun at
an azimuth and an elevation, and a camera (``camera``). Lengths are mm (the unit of the
cavity spec), angles radians in the API and degrees in the TOML.
"""

import dataclasses
import math
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from caustic_fit import errors, specs
from caustic_fit.config import over_limit
from caustic_fit.render.camera import camera_from_table
from caustic_fit.render.tables import REQUIRED, check, check_table, check_value

__all__ = ["MAX_RAYS", "MAX_SEED", "Scene", "load_scene", "parse_scene", "scene_path"]

MAX_RAYS = 10**10  # a size limit, 15 min to 1 h on 2 cores ($CAUSTIC_FIT_NO_LIMITS lifts it)
MAX_SEED = 2**63 - 1  # the largest seed JAX's random keys take

# table -> key -> (kind, default). Kinds: "num", "int", "str", "bool", "vec2", "vec3".
_SCHEMA = {
    "scene": {"wall_height": ("num", REQUIRED)},
    "optics": {"reflectivity": ("num", REQUIRED), "bounces": ("int", REQUIRED)},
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
_SOURCE_EXTRA = {"point": "height", "polar": "height", "parallel": "elevation_deg"}
_TABLES = ("cavity", "source", "optics", "scene", "camera", "sensor", "extras", "render", "meta")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene (see ``model/scenes/README.md`` for the TOML schema).

    Attributes:
        wall: the wall (``caustic_fit.optics.wall``), lengths in mm.
        source: the ``caustic_fit.optics.source.Source`` (its horizontal part).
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
        raise errors.InputError(f"cannot read scene {path}: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise errors.InputError(f"scene {path} is not valid TOML: {err}") from err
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
    tables = {name: check_table(data, name, schema) for name, schema in _SCHEMA.items()}

    wall = specs.wall_from_spec(dict(data["cavity"]))
    h_min = float(np.min(np.asarray(wall.local_support(jnp.linspace(-np.pi, np.pi, 720)))))
    check(h_min > 0, "cavity: the wall's own centre must lie inside it (min h must be > 0)")

    spec = dict(data["source"])
    kind = str(spec.get("kind", "")).lower()
    check(kind in _SOURCE_EXTRA, f"scene: unknown source kind {kind!r}: expected point, polar "
          "or parallel")
    extra = _SOURCE_EXTRA[kind]
    check(extra in spec, f"scene: missing key source.{extra}")
    extra_value = check_value("num", spec.pop(extra), f"source.{extra}")
    source = specs.source_from_spec(spec, wall)
    D = tables["scene"]["wall_height"]
    check(D > 0, f"scene.wall_height must be > 0, got {D:g}")
    height = elevation = None
    if kind == "parallel":
        check(0 < extra_value <= 90,
              f"source.elevation_deg must be in (0, 90], got {extra_value:g}")
        elevation = math.radians(extra_value)
    else:
        height = extra_value
        check(height > 0, f"source.height must be > 0, got {height:g}")
        gap = float(wall.signed_distance(source.position))
        if gap < -1e-9 * float(wall.mean_radius()):
            check(height > D, f"source.height {height:g} must be above the rim "
                  f"(scene.wall_height {D:g}) for a lamp outside the wall, or no light enters")

    optics = tables["optics"]
    check(0 <= optics["reflectivity"] <= 1,
          f"optics.reflectivity must be in [0, 1], got {optics['reflectivity']:g}")
    check(0 <= optics["bounces"] <= 50, f"optics.bounces must be in 0..50, got {optics['bounces']}")
    sensor, extras, render = tables["sensor"], tables["extras"], tables["render"]
    check(sensor["bit_depth"] in (8, 16),
          f"sensor.bit_depth must be 8 or 16, got {sensor['bit_depth']}")
    check(0 <= sensor["jpeg_quality"] <= 100,
          f"sensor.jpeg_quality must be in 1..100 (0: none), got {sensor['jpeg_quality']}")
    check(not (sensor["jpeg_quality"] and sensor["bit_depth"] == 16),
          "sensor.jpeg_quality needs bit_depth = 8 (JPEG is 8-bit)")
    for key in ("psf_sigma_px", "exposure", "full_well", "read_noise"):
        check(sensor[key] >= 0, f"sensor.{key} must be >= 0, got {sensor[key]:g}")
    check(sensor["gamma"] > 0, f"sensor.gamma must be > 0, got {sensor['gamma']:g}")
    for key, value in extras.items():
        check(value >= 0, f"extras.{key} must be >= 0, got {value:g}")
    check(extras["texture_period_mm"] > 0, "extras.texture_period_mm must be > 0")
    check(extras["vignetting"] < 1, "extras.vignetting must be < 1")
    check(render["rays"] >= 1, f"render.rays must be >= 1, got {render['rays']}")
    too_many = over_limit(render["rays"], MAX_RAYS)
    check(too_many is None, f"render.rays {too_many}")
    check(0 <= render["seed"] <= MAX_SEED,
          f"render.seed must be in 0..{MAX_SEED}, got {render['seed']}")

    camera, tables["camera"] = camera_from_table(data["camera"], wall, D)
    tables["cavity"] = specs.wall_to_dict(wall)
    tables["source"] = dict(specs.source_to_dict(source, wall), **{extra: extra_value})
    if "meta" in data:
        tables["meta"] = data["meta"]
    return Scene(wall, source, height, elevation, D, optics["reflectivity"], optics["bounces"],
                 camera, sensor, extras, render["rays"], render["seed"], tables)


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
