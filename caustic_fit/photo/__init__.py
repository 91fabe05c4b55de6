"""From a photograph to ridge points: reading it, the camera, the outline, the plane's
map, and the subpixel caustic ridges.

``image`` (any file to linear luminance), ``calibration`` (a ChArUco camera),
``ellipse`` (the outline's shape), ``outline`` (finding the caustic plane's outline),
``plane`` (pixels <-> cavity frame), ``ridges`` (bias-corrected ridge points).
"""

from caustic_fit.photo.calibration import Camera, calibrate, load_camera, save_camera
from caustic_fit.photo.ellipse import ImageEllipse, parse_outline
from caustic_fit.photo.image import read_photo, to_luminance
from caustic_fit.photo.outline import find_outline, find_outlines
from caustic_fit.photo.plane import PlaneMap, plane_homography, plane_map
from caustic_fit.photo.ridges import RidgeOptions, Ridges, extract_ridges

__all__ = ["Camera", "ImageEllipse", "PlaneMap", "RidgeOptions", "Ridges", "calibrate",
           "extract_ridges", "find_outline", "find_outlines", "load_camera", "parse_outline",
           "plane_homography", "plane_map", "read_photo", "save_camera", "to_luminance"]
