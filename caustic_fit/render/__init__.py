"""Synthetic caustic photographs: an independent Monte Carlo ray tracer of the 3D cup.

It never uses the envelope formulas of ``caustic_fit.optics.caustic`` (a test checks
it), so a render -> fit round trip is a real test. The ground-truth sidecar, which does
use the model, is ``caustic_fit.truth``.

The modules, in the order a render happens: ``scene`` (the scene file, validated with
``tables``), ``camera``, ``kernel`` (the per-chunk ray kernel), ``tracer`` (the Monte
Carlo floor light), ``shading`` (every pixel in closed form), ``sensor`` (the photo's
pixel values and its file) and ``shot`` (the whole render).
"""

from caustic_fit.render.camera import Orthographic, Pinhole, camera_matrix
from caustic_fit.render.kernel import WallKernel
from caustic_fit.render.scene import Scene, load_scene, parse_scene, scene_path
from caustic_fit.render.sensor import expose, write_image
from caustic_fit.render.shading import (
    FLOOR,
    INNER,
    OUTER,
    RIM,
    SKY,
    TABLE,
    floor_share,
    rim_glints,
    shade,
)
from caustic_fit.render.shot import Render, render
from caustic_fit.render.tracer import CHUNK, THREADS, trace_floor, trace_photons

__all__ = ["CHUNK", "FLOOR", "INNER", "OUTER", "RIM", "SKY", "TABLE", "THREADS", "Orthographic",
           "Pinhole", "Render", "Scene", "WallKernel", "camera_matrix", "expose", "floor_share",
           "load_scene", "parse_scene", "render", "rim_glints", "scene_path", "shade",
           "trace_floor", "trace_photons", "write_image"]
