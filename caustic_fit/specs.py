"""Spec strings and TOML model files to walls and sources, and walls and sources to JSON.

Spec strings (DESIGN.md):

- walls: ``circle:radius=40``, ``ellipse:a=40,b=30,angle_deg=20``,
  ``fourier:r0=40,c2=0.4,s3=-0.1``; every wall also takes ``cx``, ``cy`` (its centre)
  and ``rotation_deg`` (``angle_deg`` for an ellipse, the direction of axis ``a``);
- sources: ``point:x=20,y=5``, ``parallel:from_deg=200`` and
  ``polar:from_deg=30,inverse_distance=0.5``;
- or the path of a TOML file holding a ``[cavity]`` (or ``[source]``) table with a
  ``kind`` key and the same keys, or the name of a file in the packaged
  ``model/cavities/`` (``cup-4cm`` or ``cup-4cm.toml``).

Every problem with user input raises ``InputError`` with one line that says what is
wrong; the command turns it into exit code 2.
"""

import math
import tomllib
from pathlib import Path

import numpy as np

from caustic_fit.errors import InputError
from caustic_fit.optics.source import Source
from caustic_fit.optics.wall import AbstractWall, Circle, Ellipse, Fourier, Pose

__all__ = ["check_source", "data_dir", "parse_spec", "source_from_spec", "source_to_dict",
           "wall_from_spec", "wall_to_dict"]


def data_dir(name):
    """The packaged folder ``name`` ("model" or "pipelines").

    Installed, it lies inside the package; in a source checkout, beside it.
    """
    here = Path(__file__).resolve().parent
    inside = here / name
    return inside if inside.is_dir() else here.parent / name


_WALL_KEYS = {
    "circle": {"radius"},
    "ellipse": {"a", "b", "angle_deg"},
    "fourier": {"r0"},
}
_POSE_KEYS = {"cx", "cy", "rotation_deg"}
_SOURCE_KEYS = {
    "point": {"x", "y"},
    "parallel": {"from_deg"},
    "polar": {"from_deg", "inverse_distance"},
}
_REQUIRED = {
    "circle": {"radius"},
    "ellipse": {"a", "b"},
    "fourier": {"r0"},
    "point": {"x", "y"},
    "parallel": {"from_deg"},
    "polar": {"from_deg", "inverse_distance"},
}


def parse_spec(text: str) -> dict:
    """``"kind:key=value,key=value"`` -> ``{"kind": kind, key: float, ...}``.

    Raises:
        InputError: no kind, an item that is not KEY=VALUE, a value that is not a number,
            or a key given twice.
    """
    kind, sep, rest = text.partition(":")
    kind = kind.strip().lower()
    if not sep or not kind:
        raise InputError(f"malformed spec {text!r}: expected KIND:KEY=VALUE,...")
    spec = {"kind": kind}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise InputError(f"malformed spec {text!r}: {item!r} is not KEY=VALUE")
        if key in spec:
            raise InputError(f"malformed spec {text!r}: {key} is given twice")
        try:
            spec[key] = float(value)
        except ValueError:
            raise InputError(
                f"malformed spec {text!r}: {value.strip()!r} is not a number") from None
    return spec


def _load_table(text, table, folder):
    """A spec given as a file: the path, or a name in the packaged ``model/<folder>``."""
    path = Path(text)
    if not path.is_file():
        packaged = data_dir("model") / folder / (text if text.endswith(".toml") else text + ".toml")
        if not packaged.is_file():
            raise InputError(
                f"{text!r} is not a spec (KIND:KEY=VALUE,...), a file, nor a packaged "
                f"{table} name (no such file)"
            )
        path = packaged
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise InputError(f"cannot read {path}: {err}") from None
    return dict(data.get(table, data))


def _as_dict(spec, table, folder):
    if isinstance(spec, dict):
        return dict(spec)
    if not isinstance(spec, str):
        raise InputError(f"a {table} spec must be a string or a table, got {type(spec).__name__}")
    if ":" in spec and not Path(spec).is_file():
        return parse_spec(spec)
    return _load_table(spec, table, folder)


def _check_keys(spec, allowed, what):
    kind = str(spec.get("kind", "")).lower()
    if kind not in allowed:
        raise InputError(f"unknown {what} kind {kind!r}: expected one of {', '.join(allowed)}")
    values = {k: v for k, v in spec.items() if k != "kind"}
    for key, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{what} {kind}: {key} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise InputError(f"{what} {kind}: {key} must be finite, got {value}")
    missing = _REQUIRED[kind] - values.keys()
    if missing:
        raise InputError(f"{what} {kind}: missing {', '.join(sorted(missing))}")
    return kind, {k: float(v) for k, v in values.items()}


def _fourier_coefficients(values):
    orders = {}
    for key, value in values.items():
        if key[:1] in "cs" and key[1:].isdigit():
            k = int(key[1:])
            if k < 2:
                raise InputError(
                    f"cavity fourier: {key}: orders start at 2 (order 1 is the centre: use cx, cy)"
                )
            orders[(key[0], k)] = value
    order = max([k for _, k in orders] + [2])
    c = [orders.get(("c", k), 0.0) for k in range(2, order + 1)]
    s = [orders.get(("s", k), 0.0) for k in range(2, order + 1)]
    return c, s, {f"{t}{k}" for t, k in orders}


def wall_from_spec(spec: str | dict) -> Circle | Ellipse | Fourier:
    """Build a wall from a spec string, a TOML file or name, or a dict.

    Raises:
        InputError: malformed or unknown keys, non-finite or non-positive sizes, or a
            wall that is not strictly convex (the message names theta and rho).
    """
    spec = _as_dict(spec, "cavity", "cavities")
    kind, values = _check_keys(spec, _WALL_KEYS, "cavity")
    extra = set()
    if kind == "fourier":
        c, s, extra = _fourier_coefficients(values)
    unknown = values.keys() - _WALL_KEYS[kind] - _POSE_KEYS - extra
    if kind == "ellipse" and "rotation_deg" in values:
        unknown.add("rotation_deg (an ellipse takes angle_deg)")
    if unknown:
        raise InputError(f"cavity {kind}: unknown key {', '.join(sorted(unknown))}")
    rotation = math.radians(values.get("angle_deg", values.get("rotation_deg", 0.0)))
    pose = Pose((values.get("cx", 0.0), values.get("cy", 0.0)), rotation)
    try:
        if kind == "circle":
            return Circle(values["radius"], pose)
        if kind == "ellipse":
            return Ellipse(values["a"], values["b"], pose)
        return Fourier(values["r0"], c, s, pose)
    except ValueError as err:
        raise InputError(f"cavity {kind}: {err}") from None


def source_from_spec(spec: str | dict, wall: AbstractWall) -> Source:
    """Build a source from a spec string, a TOML file, or a dict (see the module doc).

    ``wall`` is needed for ``polar`` sources, whose distance is relative to its mean
    radius and centre. The caller decides whether a source on the wall is acceptable.
    """
    spec = _as_dict(spec, "source", "sources")
    kind, values = _check_keys(spec, _SOURCE_KEYS, "source")
    unknown = values.keys() - _SOURCE_KEYS[kind]
    if unknown:
        raise InputError(f"source {kind}: unknown key {', '.join(sorted(unknown))}")
    if kind == "point":
        return Source.point(values["x"], values["y"])
    from_angle = math.radians(values["from_deg"])
    if kind == "parallel":
        return Source.parallel(from_angle)
    if values["inverse_distance"] < 0:
        raise InputError("source polar: inverse_distance must be >= 0")
    return Source.polar(from_angle, values["inverse_distance"], wall)


def wall_to_dict(wall):
    """The wall as a JSON-ready dict in the spec's own keys (degrees, length units)."""
    cx, cy = (float(v) for v in np.asarray(wall.pose.center))
    rotation = math.degrees(float(wall.pose.rotation))
    out = {"kind": type(wall).__name__.lower()}
    if isinstance(wall, Circle):
        out["radius"] = float(wall.radius)
    elif isinstance(wall, Ellipse):
        out.update(a=float(wall.a), b=float(wall.b), angle_deg=rotation)
    else:
        out["r0"] = float(wall.r0)
        for k, (c, s) in enumerate(zip(np.asarray(wall.c), np.asarray(wall.s)), start=2):
            out[f"c{k}"], out[f"s{k}"] = float(c), float(s)
    out.update(cx=cx, cy=cy)
    if not isinstance(wall, Ellipse):
        out["rotation_deg"] = rotation
    out["mean_radius"] = float(wall.mean_radius())
    return out


def source_to_dict(source, wall):
    """The source as a JSON-ready dict: kind, position (points), from_deg, inverse_distance.

    ``inverse_distance`` is null for a source at the wall's centre (it is infinite there).
    """
    q = float(source.inverse_distance(wall))
    out = {"kind": "parallel" if bool(source.is_parallel) else "point"}
    if out["kind"] == "point":
        out["x"], out["y"] = (float(v) for v in np.asarray(source.position))
    out["from_deg"] = math.degrees(float(source.from_angle(wall)))
    out["inverse_distance"] = q if math.isfinite(q) else None
    return out


def check_source(source, wall):
    """Refuse a point source on the wall (within 1e-9 of the mean radius).

    There the ray family is singular: the model masks the one ray that starts at the
    source, but a lamp on the wall is not a scene the fit can use. Move it by a hair
    (e.g. 1e-6 of the radius) to draw a limiting curve such as the cardioid.

    Raises:
        InputError: the source lies on the wall.
    """
    if bool(source.is_parallel):
        return
    gap = float(wall.signed_distance(source.position))
    if abs(gap) <= 1e-9 * float(wall.mean_radius()):
        x, y = (float(v) for v in source.position)
        raise InputError(f"source ({x:g}, {y:g}) lies on the wall; move it inside or outside")
