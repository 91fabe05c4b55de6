"""Validation of a scene file's TOML tables: the kind of each value, required keys, defaults.

The scene's tables (``scene``) and the camera's (``camera``) are checked against their
schemas here; every error is an ``InputError`` of one line that names the key.
"""

import math

from caustic_fit import errors

__all__ = ["REQUIRED", "check", "check_table", "check_value"]

REQUIRED = object()
"""Marks a required key in a schema (table -> key -> (kind, default))."""


def check_value(kind, value, where):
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


def check_table(data, name, schema, required=True):
    """Validate table ``name`` of ``data`` against ``schema``; defaults filled in."""
    table = data.get(name)
    if table is None:
        if required and any(d is REQUIRED for _, d in schema.values()):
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
            out[key] = check_value(kind, table[key], f"{name}.{key}")
        elif default is REQUIRED:
            raise errors.InputError(f"scene: missing key {name}.{key}")
        elif default is not None:
            out[key] = default
    return out


def check(ok, message):
    """Raise an ``InputError`` with ``message`` unless ``ok``."""
    if not ok:
        raise errors.InputError(message)
