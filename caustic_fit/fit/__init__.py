"""Fitting the model to ridge points: the source, the wall's shape, the reflectivity.

``residuals`` (the unknowns, the data and the robust residuals), ``solver`` (the pieces
the fits share: one LM solve, the cost, the covariance, the verdict), ``source`` (the
source fit's multi-start search), ``cavity`` (the wall fit over several photos),
``reflectivity`` (from the bounce orders' brightness).
"""

from caustic_fit.fit.cavity import CavityFit, CavityFitOptions, fit_cavity
from caustic_fit.fit.reflectivity import (
                                          ReflectivityEstimate,
                                          ReflectivityOptions,
                                          estimate_reflectivity,
)
from caustic_fit.fit.residuals import FitProblem, SourceParams, make_problem
from caustic_fit.fit.source import (
                                          SourceFit,
                                          SourceFitOptions,
                                          correlation_factor,
                                          fit_source,
                                          shadow_grid,
                                          start_grid,
)

__all__ = ["CavityFit", "CavityFitOptions", "FitProblem", "ReflectivityEstimate",
           "ReflectivityOptions", "SourceFit", "SourceFitOptions", "SourceParams",
           "correlation_factor", "estimate_reflectivity", "fit_cavity", "fit_source",
           "make_problem", "shadow_grid", "start_grid"]
