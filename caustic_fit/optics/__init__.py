"""The model: walls as support-function curves, light sources, and their caustics.

``wall`` (Circle, Ellipse, Fourier, each with a Pose), ``source`` (a point or parallel
light in homogeneous form), ``caustic`` (bounce tracing and the envelopes, two
independent ways), ``numerics`` (plane vectors and the double-where safe operations).
Everything here jits, vmaps and differentiates.
"""

from caustic_fit.optics.caustic import Caustic, caustics, drawn_segments, theta_grid
from caustic_fit.optics.source import Source
from caustic_fit.optics.wall import Circle, Ellipse, Fourier, Pose, check_convex

__all__ = ["Caustic", "Circle", "Ellipse", "Fourier", "Pose", "Source", "caustics",
           "check_convex", "drawn_segments", "theta_grid"]
