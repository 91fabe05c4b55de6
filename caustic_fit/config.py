"""JAX's configuration for caustic-fit: float64, one CPU device per core, a compile cache.

Importing the package changes nothing in JAX. ``configure()`` is called by the command
line and by the tests; a program that uses the Python API calls it once, before it makes
any array. The fits refuse to run in float32 (``require_x64``): their tolerances and the
model's 1e-9 R agreement are float64 figures.
"""

import ctypes
import gc
import os
from pathlib import Path

import jax

from caustic_fit.errors import InputError

__all__ = ["MAX_CPU_DEVICES", "NO_LIMITS", "cache_dir", "configure", "over_limit",
           "release_compiled", "require_x64"]

MAX_CPU_DEVICES = 8
NO_LIMITS = "CAUSTIC_FIT_NO_LIMITS"  # set to 1: the size limits (samples, bounces, rays) lift


def over_limit(value, limit):
    """The one-line complaint about ``value`` above the size limit ``limit``, or None
    where it is within the limit or ``$CAUSTIC_FIT_NO_LIMITS`` is set (to anything but 0)."""
    if value <= limit or os.environ.get(NO_LIMITS, "").strip() not in ("", "0"):
        return None
    return f"must be at most {limit:,} (a size limit; {NO_LIMITS}=1 lifts it), got {value:,}"


def cache_dir():
    """The compilation cache folder: ``$CAUSTIC_FIT_CACHE``, else
    ``$XDG_CACHE_HOME/caustic-fit/jax``, else ``~/.cache/caustic-fit/jax``."""
    if os.environ.get("CAUSTIC_FIT_CACHE"):
        return Path(os.environ["CAUSTIC_FIT_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "caustic-fit" / "jax"


def _cache_folder():
    """The compile cache folder, made if missing; None where the default folder cannot be
    made (the run then goes on without a persistent cache). A folder that exists but is
    read-only is kept: its programs are read, and new ones stay in this process.

    Raises:
        InputError: ``$CAUSTIC_FIT_CACHE`` names a file, or a folder that cannot be made.
    """
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        problem = None
    except FileExistsError:
        problem = "is a file, not a folder"
    except OSError as err:
        problem = f"cannot be made ({err.strerror or err})"
    if problem is None:
        return path
    if os.environ.get("CAUSTIC_FIT_CACHE"):
        raise InputError(f"CAUSTIC_FIT_CACHE: the compile cache folder {path} {problem}")
    return None


def _cpu_devices():
    """``$CAUSTIC_FIT_CPU_DEVICES`` (1..8), else one per core (at most 8).

    Raises:
        InputError: the variable is set but is not a whole number in 1..8.
    """
    text = os.environ.get("CAUSTIC_FIT_CPU_DEVICES", "").strip()
    if not text:
        return min(os.cpu_count() or 1, MAX_CPU_DEVICES)
    if not text.isdigit() or not 1 <= int(text) <= MAX_CPU_DEVICES:
        raise InputError(f"CAUSTIC_FIT_CPU_DEVICES must be a whole number in "
                         f"1..{MAX_CPU_DEVICES}, got {text!r}")
    return int(text)


def configure():
    """Switch JAX to float64, one XLA CPU device per core and the persistent compile cache.

    Safe to call more than once. The device count can be set only before JAX has started
    its backends; if it already has, everything still works on one device (the caustic
    model shards large ray batches over the devices, nothing else needs them).

    The cache folder is made here; where ``$CAUSTIC_FIT_CACHE`` is not set and the
    default folder cannot be made, compiled programs are not kept.

    Raises:
        InputError: a bad ``$CAUSTIC_FIT_CPU_DEVICES``, or a ``$CAUSTIC_FIT_CACHE`` that
            is a file or cannot be made.
    """
    devices = _cpu_devices()
    jax.config.update("jax_enable_x64", True)
    if jax.config.jax_num_cpu_devices == -1:
        try:
            jax.config.update("jax_num_cpu_devices", devices)
        except RuntimeError:
            pass
    folder = None if jax.config.jax_compilation_cache_dir is not None else _cache_folder()
    if folder is not None:
        jax.config.update("jax_compilation_cache_dir", str(folder))
        # Without these two, JAX caches only programs that took over a second to compile.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def require_x64(what):
    """Raise unless JAX runs in float64.

    Raises:
        RuntimeError: x64 is off (call ``caustic_fit.configure()`` first).
    """
    if not jax.config.jax_enable_x64:
        raise RuntimeError(f"{what} needs float64: call caustic_fit.configure() before "
                           "making any JAX array")


def release_compiled():
    """Drop the compiled programs JAX holds in memory and give the freed memory back to the
    system (glibc's malloc_trim, where there is one); the next call of a function loads
    its executable from the compilation cache again (about a second).

    For a run over scenes of many kinds (``pipeline.population``): each wall kind, bounce
    count and point count compiles programs of its own, a lobed wall's take gigabytes, and
    held all at once they ran a 30-scene population out of this machine's 24 GiB
    (``benchmarks/bench_population_memory.py`` prints what stays between scenes).
    """
    jax.clear_caches()
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the memory stays with the process
        pass
