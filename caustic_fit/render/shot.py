"""The whole render of a scene's photo: trace the floor's light, shade, expose.

This is the *independent* forward model of the project: it traces rays in 3D and never
calls the envelope formulas of ``caustic_fit.optics.caustic`` (a test checks it), so a
round trip render -> fit is a real test.

The steps, in order: ``tracer.trace_floor`` (the Monte Carlo floor irradiance, splatted
into the image), ``shading.shade`` (every other surface in closed form, and the floor's
edge antialiased), ``shading.rim_glints`` and ``sensor.expose`` (the photo's pixel
values).

Units. Irradiance is measured in units of E_ref, the direct irradiance the source would
give an unshadowed horizontal surface at the footprint's centre (point source) or any
horizontal surface (sun); ``sensor.exposure`` is the pixel value of a white surface at
E_ref. Lengths are mm (the unit of the cavity spec), angles radians in the API and
degrees in the TOML.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np

from caustic_fit.config import require_x64
from caustic_fit.render.sensor import expose
from caustic_fit.render.shading import rim_glints, shade
from caustic_fit.render.tracer import trace_floor

__all__ = ["Render", "render"]


@dataclasses.dataclass
class Render:
    """The result of ``render``.

    Attributes:
        image: (H, W) uint8 or uint16, the photo.
        radiance: (H, W) float32, the noise-free linear image before the sensor (no PSF).
        surface: (H, W) int, what each pixel sees (FLOOR, TABLE, INNER, OUTER, RIM, SKY).
        floor_flux: (H, W) float64, Monte Carlo flux per pixel (E_ref * mm^2).
        flux_per_order: (N+1,) flux landing on the floor after 0..N wall hits.
        glints: (K, 3) glint points, mm. rays, seed, seconds: what was traced and how fast.
    """

    image: np.ndarray
    radiance: np.ndarray
    surface: np.ndarray
    floor_flux: np.ndarray
    flux_per_order: np.ndarray
    glints: np.ndarray
    rays: int
    seed: int
    seconds: float


def render(scene, rays=None, seed=None, progress=False):
    """Render the photo of ``scene`` (see the module docstring).

    Arguments:
        scene: a ``Scene`` (``load_scene`` / ``parse_scene``).
        rays, seed: override ``[render]``. progress: draw a progress bar on stderr.

    Returns:
        A ``Render``.

    Raises:
        RuntimeError: JAX runs in float32 (call ``caustic_fit.configure()`` first): the
            camera and wall geometry are float64, and a render is a function of (scene,
            rays, seed) only with them.
    """
    require_x64("render")
    rays = scene.rays if rays is None else int(rays)
    seed = scene.seed if seed is None else int(seed)
    scene = scene.replace(rays=rays, seed=seed)
    flux, per_order, seconds = trace_floor(scene, progress=progress)
    radiance, surface = shade(scene, flux)
    glints = rim_glints(scene) if scene.extras["glint"] > 0 else np.zeros((0, 3))
    glint_px = np.asarray(scene.camera.project(jnp.asarray(glints))) if len(glints) else None
    image = expose(scene, radiance, glint_px)
    return Render(image, radiance, surface, flux, per_order, glints, rays, seed, seconds)
