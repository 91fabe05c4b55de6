"""Synthetic caustic photographs: an independent Monte Carlo ray tracer of the 3D cup.

It never uses the envelope formulas of ``caustic_fit.optics.caustic`` (a test checks
it), so a render -> fit round trip is a real test. The ground-truth sidecar, which does
use the model, is ``caustic_fit.truth``.
"""

from caustic_fit.render.tracer import (
                                       CHUNK,
                                       FLOOR,
                                       INNER,
                                       OUTER,
                                       RIM,
                                       SKY,
                                       TABLE,
                                       THREADS,
                                       Orthographic,
                                       Pinhole,
                                       Render,
                                       Scene,
                                       WallKernel,
                                       camera_matrix,
                                       expose,
                                       floor_share,
                                       load_scene,
                                       parse_scene,
                                       render,
                                       rim_glints,
                                       scene_path,
                                       shade,
                                       trace_floor,
                                       trace_photons,
                                       write_image,
)

__all__ = ["CHUNK", "FLOOR", "INNER", "OUTER", "RIM", "SKY", "TABLE", "THREADS", "Orthographic",
           "Pinhole", "Render", "Scene", "WallKernel", "camera_matrix", "expose", "floor_share",
           "load_scene", "parse_scene", "render", "rim_glints", "scene_path", "shade",
           "trace_floor", "trace_photons", "write_image"]
