"""Jitted functions whose traces outlive the process (``jax.export``).

JAX's persistent compilation cache keeps the compiled executables, but a new process must
still trace and lower the Python function before it can look the executable up: for the
Levenberg-Marquardt solve of the source fit that is seconds, more than the solve itself.
``persistent(fn)`` keeps the lowered function (StableHLO, serialized by ``jax.export``)
in ``exports/`` beside the compilation cache, keyed by everything the trace depends on:
the package's source, the versions of jax and the libraries, the static arguments and the
shapes and dtypes of the arrays. A later process deserializes it and goes straight to the
compile, which the compilation cache then answers.

The function's outputs must be dicts, lists and tuples of arrays (they are serialized with
the trace); its arguments may be any pytree (equinox modules included), their non-array
leaves static.
"""

import functools
import hashlib
import importlib.metadata
import os
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

__all__ = ["persistent"]

_LIBRARIES = ("jax", "jaxlib", "equinox", "lineax", "optimistix")


@functools.cache
def _environment_digest():
    """A digest of the package's source and the libraries' versions (the trace's inputs
    that are not arguments)."""
    h = hashlib.sha256()
    root = Path(__file__).parent
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + path.read_bytes())
    for name in _LIBRARIES:
        h.update(f"{name}={importlib.metadata.version(name)}".encode())
    h.update(jax.default_backend().encode())
    h.update(str(jax.config.jax_enable_x64).encode())
    return h.hexdigest()


def _describe(leaf):
    """A static leaf as text that is the same in every process (no object addresses)."""
    if callable(leaf):
        return f"{getattr(leaf, '__module__', '')}.{getattr(leaf, '__qualname__', repr(leaf))}"
    return repr(leaf)


def _folder():
    base = jax.config.jax_compilation_cache_dir
    return Path(base) / "exports" if base else None


def persistent(fn):
    """``jax.jit(fn)``, with its trace kept on disk across processes (see the module).

    A cache entry that cannot be read or written is ignored: the function is then traced
    as ``jax.jit`` would, never wrong, only slower.
    """
    memo = {}

    @functools.wraps(fn)
    def call(*args):
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        # As numpy arrays: never weakly typed, so one trace of the wrapper serves all calls.
        leaves = [np.asarray(x) for x in leaves]
        avals = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
        static_leaves, static_def = jax.tree_util.tree_flatten(static)
        key = hashlib.sha256("\n".join(
            [_environment_digest(), fn.__module__, fn.__qualname__, str(treedef),
             str(static_def), *map(_describe, static_leaves),
             *(f"{a.shape}{a.dtype}" for a in avals)]).encode()).hexdigest()[:32]
        run = memo.get(key)
        if run is None:
            def flat(*xs):
                tree = jax.tree_util.tree_unflatten(treedef, xs)
                return fn(*eqx.combine(tree, static))

            exported = _load(key) or _save(key, jax.export.export(
                jax.jit(flat), disabled_checks=[
                    # the entry is keyed by the exact library versions, so the stability
                    # promises for custom calls (LAPACK here) are not needed
                    jax.export.DisabledSafetyCheck.custom_call("ALL")])(*avals))
            run = memo[key] = jax.jit(exported.call)
        return run(*leaves)

    return call


def _load(key):
    folder = _folder()
    path = folder / f"{key}.bin" if folder else None
    if path is None or not path.is_file():
        return None
    try:
        return jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # a truncated or foreign entry: trace anew
        return None


def _save(key, exported):
    folder = _folder()
    if folder is None:
        return exported
    try:
        data = exported.serialize()
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f"{key}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        tmp.replace(folder / f"{key}.bin")
    except (OSError, ImportError):  # a read-only cache, or no flatbuffers: this process only
        pass
    return exported
