"""caustic-fit: turn photographs of reflection caustics into physical numbers.

The model and the fit run in float64; x64 is switched on here, once, at import of the
package, before any array is made.
"""

import jax

jax.config.update("jax_enable_x64", True)

from caustic_fit.cavity import Circle, Ellipse, Fourier, Pose, check_convex  # noqa: E402
from caustic_fit.caustic import Caustic, caustic, drawn_segments  # noqa: E402
from caustic_fit.source import Source  # noqa: E402

__all__ = [
    "Caustic",
    "Circle",
    "Ellipse",
    "Fourier",
    "Pose",
    "Source",
    "caustic",
    "check_convex",
    "drawn_segments",
]
__version__ = "0.1.0"
