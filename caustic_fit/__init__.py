"""caustic-fit: turn photographs of reflection caustics into physical numbers.

The model and the fit run in float64; x64 is switched on here, once, at import of the
package, before any array is made. Compiled programs go to JAX's persistent cache in a
user cache folder (``$CAUSTIC_FIT_CACHE``, else ``$XDG_CACHE_HOME/caustic-fit/jax``,
else ``~/.cache/caustic-fit/jax``), so a second run of the command skips compilation.
JAX gets one CPU device per core (``$CAUSTIC_FIT_CPU_DEVICES`` overrides, up to 8).
"""

import os
from pathlib import Path

import jax


def _cache_dir():
    if os.environ.get("CAUSTIC_FIT_CACHE"):
        return Path(os.environ["CAUSTIC_FIT_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "caustic-fit" / "jax"


def _cpu_devices():
    if os.environ.get("CAUSTIC_FIT_CPU_DEVICES"):
        return int(os.environ["CAUSTIC_FIT_CPU_DEVICES"])
    return min(os.cpu_count() or 1, 8)


jax.config.update("jax_enable_x64", True)
# One XLA CPU device per core: ``caustics`` shards large ray batches over them (XLA runs
# the chunked ray loop on one core otherwise). Possible only before JAX has started its
# backends; if it already has, everything still works on one device.
if jax.config.jax_num_cpu_devices == -1:
    try:
        jax.config.update("jax_num_cpu_devices", _cpu_devices())
    except RuntimeError:
        pass
if jax.config.jax_compilation_cache_dir is None:
    jax.config.update("jax_compilation_cache_dir", str(_cache_dir()))
    # Without these two, JAX caches only programs that took over a second to compile.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

from caustic_fit.cavity import Circle, Ellipse, Fourier, Pose, check_convex  # noqa: E402
from caustic_fit.caustic import Caustic, caustics, drawn_segments  # noqa: E402
from caustic_fit.source import Source  # noqa: E402

__all__ = [
    "Caustic",
    "Circle",
    "Ellipse",
    "Fourier",
    "Pose",
    "Source",
    "caustics",
    "check_convex",
    "drawn_segments",
]
__version__ = "0.1.0"
