"""caustic-fit: turn photographs of reflection caustics into physical numbers.

The model (``caustic_fit.optics``) is a differentiable JAX model of the caustic
envelopes inside a planar convex wall; ``photo`` takes a photograph to ridge points,
``fit`` fits the model to them, ``pipeline`` chains the stages, ``render`` makes
synthetic photos with known truth, and ``cli`` is the ``caustic-fit`` command
(docs/architecture.md). Importing the package leaves JAX's configuration alone: call
``caustic_fit.configure()`` once first (float64, one CPU device per core, a compile
cache).
"""

from caustic_fit.config import configure
from caustic_fit.errors import InputError, RunError
from caustic_fit.optics.caustic import Caustic, caustics, drawn_segments, theta_grid
from caustic_fit.optics.source import Source
from caustic_fit.optics.wall import Circle, Ellipse, Fourier, Pose, check_convex

__all__ = [
    "Caustic",
    "Circle",
    "Ellipse",
    "Fourier",
    "InputError",
    "Pose",
    "RunError",
    "Source",
    "caustics",
    "check_convex",
    "configure",
    "drawn_segments",
    "theta_grid",
]
__version__ = "0.1.0"
