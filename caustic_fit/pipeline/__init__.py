"""The stages chained: settings, one photo's measurement, estimate-source, fit-cavity,
round trips.

``settings`` (the pipelines' TOML as frozen dataclasses), ``measure`` (outline, plane map
and ridge points of one photo), ``estimate`` (estimate-source on one photo and its JSON
document), ``cavity`` (fit-cavity), ``roundtrip`` (render, estimate, compare).
"""

from caustic_fit.pipeline.cavity import estimate_cavity_photo, fit_photos
from caustic_fit.pipeline.estimate import PhotoFit, estimate_photo, finite_or_null
from caustic_fit.pipeline.measure import Measurement, measure, px_per_unit
from caustic_fit.pipeline.settings import PIPELINES, Settings, load_settings

__all__ = ["PIPELINES", "Measurement", "PhotoFit", "Settings", "estimate_cavity_photo",
           "estimate_photo", "finite_or_null", "fit_photos", "load_settings", "measure",
           "px_per_unit"]
