"""Pipeline settings: the packaged ``pipelines/<name>.toml``, overridden by a user's file.

Each table is a frozen dataclass, so a stage reads ``settings.robust.scale`` and nobody
can change a setting under another stage's feet (``dataclasses.replace`` makes a copy).
"""

import dataclasses
import math
import os
import tomllib
import typing

from caustic_fit.config import over_limit
from caustic_fit.errors import InputError
from caustic_fit.optics.caustic import MAX_BOUNCES, MAX_SAMPLES
from caustic_fit.specs import data_dir

__all__ = ["PIPELINES", "RANGES", "Range", "Settings", "load_settings"]

PIPELINES = ("estimate-source", "fit-cavity", "roundtrip")


@dataclasses.dataclass(frozen=True)
class Range:
    """The valid values of one setting: >= ``low`` (> ``low`` where ``above``), <= ``high``
    (a bound of what makes sense), and <= ``limit`` (a size limit, which
    ``$CAUSTIC_FIT_NO_LIMITS`` lifts). For a list, the range of its length."""

    low: float
    above: bool = False
    high: float | None = None
    limit: int | None = None

    def complaint(self, value):
        """What is wrong with ``value`` (a number), or None."""
        low_ok = value > self.low if self.above else value >= self.low
        if not low_ok or (self.high is not None and value > self.high):
            if self.high is not None:
                return f"must be in [{self.low:g}, {self.high:g}], got {value!r}"
            return f"must be {'>' if self.above else '>='} {self.low:g}, got {value!r}"
        return None if self.limit is None else over_limit(value, self.limit)


# Every setting but the switches (bool), by table.key; a list's range is its length's.
RANGES = {
    "extraction.min_length_px": Range(0),
    "extraction.max_points": Range(10, limit=1_000_000),  # < 10: "no caustic ridges"
    "extraction.min_inlier_fraction": Range(0, high=1),
    "extraction.bias_sigma_px": Range(0, high=10),
    "extraction.max_scatter_widths": Range(0),  # 0: unchecked
    "model.bounces": Range(1, limit=MAX_BOUNCES),
    "model.samples": Range(8, limit=MAX_SAMPLES),
    "model.shadow_range": Range(0, high=2),
    "starts.azimuths": Range(1, limit=360),
    "starts.inverse_distances": Range(1, limit=64),
    "starts.score_scale": Range(0, above=True),
    "starts.score_coverage_weight": Range(0),
    "starts.keep": Range(1, limit=64),
    "solver.rtol": Range(0, above=True),
    "solver.atol": Range(0, above=True),
    "solver.max_steps": Range(1, limit=100_000),
    "solver.loose_points": Range(0, limit=1_000_000),
    "robust.scale": Range(0, above=True),
    "robust.coverage_weight": Range(0),
    "robust.polish_scale": Range(0),
    "frame.shift_sigma": Range(0, above=True),
    "frame.rotation_sigma_deg": Range(0, above=True),
    "frame.scale_sigma": Range(0, above=True),
    "frame.max_sigmas": Range(0),  # 0: unchecked
}


@dataclasses.dataclass(frozen=True)
class Extraction:
    """From the photo to ridge points."""

    correct_bias: bool
    min_length_px: float
    max_points: int
    min_inlier_fraction: float
    bias_sigma_px: float
    max_scatter_widths: float


@dataclasses.dataclass(frozen=True)
class Model:
    """The model fitted: bounces (when not given), first-hit samples of its curves, and
    the range (low, high) of the light's 3D shadow scanned (empty: every bounce drawn
    in full)."""

    bounces: int
    samples: int
    shadow_range: tuple[float, ...]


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
    """Levenberg-Marquardt's tolerances and step limit, and the points the loose solves
    from the starts use (0: all)."""

    rtol: float
    atol: float
    max_steps: int
    loose_points: int


@dataclasses.dataclass(frozen=True)
class Robust:
    """The Cauchy scale (fraction of R), the coverage rows' weight, the polish's scale."""

    scale: float
    coverage_weight: float
    polish_scale: float


@dataclasses.dataclass(frozen=True)
class Frame:
    """Prior sigmas of the outline's frame correction (shift / R, degrees, log scale),
    and the most the fitted correction may lie from the outline's frame, in them."""

    shift_sigma: float
    rotation_sigma_deg: float
    scale_sigma: float
    max_sigmas: float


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
    except OSError as err:
        raise InputError(f"{where}: cannot be read ({err.strerror or err})") from None


def _value(kind, value, where):
    """``value`` as the field's type ``kind``, or InputError naming ``where``."""
    try:
        return _typed(kind, value, where)
    except OverflowError:  # an integer of hundreds of digits for a float
        raise InputError(f"{where} must be finite, got a number too large") from None


def _typed(kind, value, where):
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
        name = "a list of numbers" if kind not in (bool, int, float) else kind.__name__
        raise InputError(f"{where} must be {name}, got {value!r}")
    if kind is not bool and not all(map(math.isfinite, value if isinstance(value, tuple)
                                        else (value,))):
        raise InputError(f"{where} must be finite, got {value!r}")
    return value


def _checked(kind, value, key, where):
    """``_value`` of setting ``key`` (table.key), in its ``RANGES`` entry."""
    value = _value(kind, value, f"{where}: {key}")
    if key == "model.shadow_range" and value and not (len(value) == 2
                                                      and 0 < value[0] < value[1]):
        raise InputError(f"{where}: {key} must be [] or [low, high] with 0 < low < high, "
                         f"got {list(value)}")
    if kind is not bool:
        complaint = RANGES[key].complaint(len(value) if isinstance(value, tuple) else value)
        if complaint:
            what = f"{key} (the number of values)" if isinstance(value, tuple) else key
            raise InputError(f"{where}: {what} {complaint}")
    return value


def _build(tables, where):
    """``Settings`` from the merged tables (every key present)."""
    out = {}
    for field in dataclasses.fields(Settings):
        cls = field.type
        hints = typing.get_type_hints(cls)
        out[field.name] = cls(**{k: _checked(hints[k], tables[field.name][k],
                                             f"{field.name}.{k}", where) for k in hints})
    return Settings(**out)


def load_settings(name: str, path: str | os.PathLike | None = None) -> Settings:
    """The settings of pipeline ``name``: the packaged defaults, overridden by ``path``.

    Arguments:
        name: one of ``PIPELINES``.
        path: a TOML file whose tables and keys override the defaults, or the name of
            one of the packaged override files (``light-3d``: pipelines/light-3d.toml),
            or None.

    Returns:
        ``Settings``.

    Raises:
        InputError: an unreadable file, an unknown table or key, or a value of the wrong
            type or out of its range (``RANGES``), named in the message.
    """
    tables = _read(data_dir("pipelines") / f"{name}.toml", f"pipelines/{name}.toml")
    if path is not None:
        packaged = data_dir("pipelines") / f"{path}.toml"
        if not os.path.exists(path) and str(path) not in PIPELINES and packaged.is_file():
            path = packaged  # a packaged override by its name: what the refusals suggest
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
