"""Pipeline settings: the packaged ``pipelines/<name>.toml``, overridden by a user's file.

Each table is a frozen dataclass, so a stage reads ``settings.robust.scale`` and nobody
can change a setting under another stage's feet (``dataclasses.replace`` makes a copy).
"""

import dataclasses
import math
import os
import tomllib
import typing

from caustic_fit.errors import InputError
from caustic_fit.specs import data_dir

__all__ = ["PIPELINES", "Settings", "load_settings"]

PIPELINES = ("estimate-source", "fit-cavity", "roundtrip")


@dataclasses.dataclass(frozen=True)
class Extraction:
    """From the photo to ridge points."""

    correct_bias: bool
    min_length_px: float
    max_points: int
    min_inlier_fraction: float


@dataclasses.dataclass(frozen=True)
class Model:
    """The model fitted: bounces (when not given) and first-hit samples of its curves."""

    bounces: int
    samples: int


@dataclasses.dataclass(frozen=True)
class Starts:
    """The start grid over (from_deg, inverse_distance) and how its starts are scored."""

    azimuths: int
    inverse_distances: tuple[float, ...]
    score_scale: float
    score_coverage_weight: float
    keep: int


@dataclasses.dataclass(frozen=True)
class Solver:
    """Levenberg-Marquardt's tolerances and step limit."""

    rtol: float
    atol: float
    max_steps: int


@dataclasses.dataclass(frozen=True)
class Robust:
    """The Cauchy scale (fraction of R) and the coverage rows' weight."""

    scale: float
    coverage_weight: float


@dataclasses.dataclass(frozen=True)
class Frame:
    """Prior sigmas of the outline's frame correction (shift / R, degrees, log scale)."""

    shift_sigma: float
    rotation_sigma_deg: float
    scale_sigma: float


@dataclasses.dataclass(frozen=True)
class Reflectivity:
    """Whether the reflectivity is measured from the bounce orders."""

    enabled: bool


@dataclasses.dataclass(frozen=True)
class Settings:
    """One pipeline's settings, a table each."""

    extraction: Extraction
    model: Model
    starts: Starts
    solver: Solver
    robust: Robust
    frame: Frame
    reflectivity: Reflectivity


def _read(path, where):
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{where}: not valid TOML ({err})") from None
    except UnicodeDecodeError:
        raise InputError(f"{where}: not valid TOML (not UTF-8 text)") from None


def _value(kind, value, where):
    """``value`` as the field's type ``kind``, or InputError naming ``where``."""
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    else:  # tuple[float, ...]
        ok = isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        value = tuple(float(v) for v in value) if ok else value
    if not ok:
        name = "list of numbers" if kind not in (bool, int, float) else kind.__name__
        raise InputError(f"{where} must be {name}, got {value!r}")
    if kind is not bool and not all(map(math.isfinite, value if isinstance(value, tuple)
                                        else (value,))):
        raise InputError(f"{where} must be finite, got {value!r}")
    return value


def _build(tables, where):
    """``Settings`` from the merged tables (every key present)."""
    out = {}
    for field in dataclasses.fields(Settings):
        cls = field.type
        hints = typing.get_type_hints(cls)
        out[field.name] = cls(**{k: _value(hints[k], tables[field.name][k],
                                           f"{where}: {field.name}.{k}") for k in hints})
    return Settings(**out)


def load_settings(name: str, path: str | os.PathLike | None = None) -> Settings:
    """The settings of pipeline ``name``: the packaged defaults, overridden by ``path``.

    Arguments:
        name: one of ``PIPELINES``.
        path: a TOML file whose tables and keys override the defaults, or None.

    Returns:
        ``Settings``.

    Raises:
        InputError: an unreadable file, an unknown table or key, or a value of the wrong
            type, named in the message.
    """
    tables = _read(data_dir("pipelines") / f"{name}.toml", f"pipelines/{name}.toml")
    if path is not None:
        user, where = _read(path, f"pipeline file {path}"), f"pipeline file {path}"
        for table, values in user.items():
            if table not in tables or not isinstance(values, dict):
                raise InputError(f"{where}: unknown table [{table}] "
                                 f"(known: {', '.join(tables)})")
            for key, value in values.items():
                if key not in tables[table]:
                    raise InputError(f"{where}: unknown key {table}.{key}")
                tables[table][key] = value
        return _build(tables, where)
    return _build(tables, f"pipelines/{name}.toml")
