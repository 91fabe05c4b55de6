"""One photo's measurement: its outline, the plane map, the ridges and the ridge points in
the cavity frame."""

import dataclasses
import math

import cv2
import numpy as np
from jaxtyping import Float

from caustic_fit.errors import NoRidgesFound, OutlineNotFound, RunError
from caustic_fit.optics.wall import AbstractWall, Circle, Ellipse
from caustic_fit.photo.calibration import Camera
from caustic_fit.photo.ellipse import ImageEllipse, check_inside
from caustic_fit.photo.focal import (
    Focal,
    Perspective,
    coaxial_focal,
    combined,
    focal_prior,
    intrinsics,
)
from caustic_fit.photo.outline import (
    NO_OUTLINE,
    find_outlines,
    floor_below_rim,
    inner_band_edge,
    refine,
    seen_all_round,
    wall_top_above,
)
from caustic_fit.photo.plane import PlaneMap, footprint_ellipse, plane_homography, plane_map
from caustic_fit.photo.register import register_wall
from caustic_fit.photo.ridges import RidgeOptions, Ridges, extract_ridges, wall_band_px
from caustic_fit.photo.uncalibrated import coaxial_floor
from caustic_fit.pipeline.settings import Settings

__all__ = ["OUTLINE_HARMONIC_PX", "Measurement", "measure", "outline_turn_sigma", "photo_ridges",
           "px_per_unit", "similarity_map"]


def px_per_unit(pmap: PlaneMap) -> float:
    """The plane map's mean scale at the cavity frame's origin, px per length unit (for a
    homography the scale changes across the plane: this is the one at the wall's centre)."""
    H = pmap.H
    w = H[2, 2]  # the origin (0, 0, 1) maps to H[:, 2]
    J = (H[:2, :2] - np.outer(H[:2, 2] / w, H[2, :2])) / w
    return math.sqrt(abs(np.linalg.det(J)))


def similarity_map(ellipse: ImageEllipse, wall: AbstractWall) -> PlaneMap:
    """The top-down map with no stretch: the wall's centre onto the outline's, x along +u,
    y along -v, one scale (the outline's mean radius over the wall's).

    The affine map of ``plane.plane_map`` would absorb a wall's own ellipticity into
    the map; fitting the wall's shape needs the undistorted one.
    """
    a, b = ellipse.axes
    h = ((a - b) / (a + b)) ** 2
    mean_px = (a + b) / 2 * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))  # Ramanujan
    s = mean_px / float(wall.mean_radius())
    c = np.asarray(wall.pose.center, float)
    H = np.array([[s, 0.0, ellipse.center[0] - s * c[0]],
                  [0.0, -s, ellipse.center[1] + s * c[1]], [0.0, 0.0, 1.0]])
    return PlaneMap(H, "affine")


def photo_ridges(lum, wall, outline=None, correct_bias=True, camera=None,
                 options=RidgeOptions()):
    """Outline, plane map and ridges of one luminance image.

    Arguments:
        lum: (H, W) float32 linear luminance (undistorted if a camera is known).
        wall: the cavity (``caustic_fit.specs.wall_from_spec``).
        outline: an ``ImageEllipse`` given by hand, or None to find it.
        camera: a ``Camera``, a ``Focal`` (the focal length's prior of a view without a
            camera file, ``focal.focal_prior``: from EXIF where the caller has it) or
            None (a phone's typical prior). An oblique view (the rim found off the plane's
            outline's centre, or an outline of a circular wall that is not round) is
            mapped by the plane's homography (``plane.plane_homography``) with the
            camera's intrinsics, or without a camera with a focal length read from the
            floor and the wall's top (``photo.focal``; the map keeps it, as
            ``PlaneMap.focal``); a top-down view by an affine map.
        correct_bias: as in ``extract_ridges``.
        options: the ``RidgeOptions`` of ``extract_ridges`` (min_length, rel_low, ...).

    Returns:
        (ellipse, plane_map, Ridges).

    Raises:
        RunError: no outline found. InputError: an outline given whose centre lies off
            the image, the cavity does not fit the outline, or an oblique view with a
            camera of a wall that is not a circle.

    A top-down view of a wall that is no ellipse (a Fourier wall) is mapped by laying the
    wall's curve onto the photo's edges (``photo.register.register_wall``): the outline
    returned is then the ellipse of that curve, and the ridges are looked for inside the
    curve itself.
    """
    prior = camera if isinstance(camera, Focal) else None
    camera = None if isinstance(camera, Focal) else camera
    rim = reg = None
    given = outline is not None
    if given:
        check_inside(outline, lum.shape)
    else:
        cx, cy, A, B, _ = footprint_ellipse(wall)
        outline, rim = find_outlines(lum, cavity_aspect=B / A)
    a, b = outline.axes
    # Oblique: the rim's image displaced from the plane's (the same wall curve higher up;
    # in a top-down view the two are concentric to a pixel), or a round wall's outline
    # flattened by more than 1% (a top-down view is round to the outline's 0.2%; a 10 deg
    # tilt flattens it by 1.5%).
    shift = 0.0 if rim is None else math.hypot(rim.center[0] - outline.center[0],
                                               rim.center[1] - outline.center[1])
    round_wall = isinstance(wall, Circle)
    oblique = shift > max(1.0, 0.005 * a) or (round_wall and b < 0.99 * a)
    if oblique and round_wall and camera is None:
        # No camera file: the focal length from the floor and the wall's top (two coaxial
        # circles), with a prior where they leave it loose.
        prior = focal_prior(lum.shape) if prior is None else prior
        outline, rim, focal = _uncalibrated(lum, outline, rim, wall, prior, given)
        view = Perspective(intrinsics(focal.f_px, lum.shape), focal, rim)
        pmap = dataclasses.replace(plane_homography(outline, wall, view.K, rim),
                                   perspective=view)
    elif camera is not None and oblique:
        if round_wall:
            outline, rim, _ = _floor_under(lum, outline, rim, wall, camera.K)
        view = Perspective(np.asarray(camera.K, float),
                           Focal(float(camera.K[0, 0]), 0.0, "camera file"), rim)
        pmap = dataclasses.replace(plane_homography(outline, wall, camera.K, rim),
                                   perspective=view)
    elif not isinstance(wall, (Circle, Ellipse)):
        # An ellipse cannot follow a lobed wall, nor see how it is turned: the wall's own
        # curve laid onto the edges gives the map, and the outline is refitted to it.
        reg = register_wall(lum, wall, outline)
        if reg is None:
            raise OutlineNotFound(NO_OUTLINE.format(
                "the wall's curve has an edge along less than half of its length"))
        pmap = reg.plane_map
        outline = ImageEllipse.from_cv(cv2.fitEllipse(reg.curve.astype(np.float32)))
    else:
        pmap = plane_map(outline, wall)
    mask = (reg or outline).mask(lum.shape, wall_band_px(outline))
    if not mask.any():
        raise RunError("the outline leaves no floor inside its wall band")
    return outline, pmap, extract_ridges(lum, mask, options, correct_bias=correct_bias)


def _floor_under(lum, outline, rim, wall, K):
    """The floor's outline, the rim and the wall's top in an oblique view of a round wall
    seen with intrinsics K: (floor, rim, top), top None where the wall's top circle is not
    found.

    Raises:
        OutlineNotFound: no rim apart from the outline, the outline is seen all round (so
            it is the rim) and no floor's edge shows below it.
    """
    if rim is not None:
        # The floor predicted from the rim's pose: the candidates often miss it.
        floor, top = floor_below_rim(lum, rim, wall, K)
        return floor or outline, rim, top
    # No rim apart from the outline: a thin wall's rim is a ring with no band, and the
    # outline found may be that ring, the floor's edge below it (half hidden by the near
    # wall). Taken only where the edges show it.
    floor, _ = floor_below_rim(lum, outline, wall, K, band=False)
    if floor is not None:
        return floor, outline, outline
    if seen_all_round(lum, outline, K, float(wall.mean_radius())):
        raise OutlineNotFound(NO_OUTLINE.format(
            "the ellipse found is seen all round, as the rim is, and no floor's edge "
            "shows below it"))
    return outline, None, None


def _uncalibrated(lum, outline, rim, wall, prior, given=False):
    """(floor, rim, Focal) of an oblique view of a round wall without a camera file.

    The wall's top (the rim band's inner edge; without a band, the outline found, which
    may be a thin rim's ring) and the floor below it are two coaxial circles: the floor
    and the focal length are fitted together to the edges
    (``uncalibrated.coaxial_floor``), and combined with ``prior``. An outline ``given``
    by hand is the floor: the top is looked for above it (``outline.wall_top_above``)
    and the two ellipses give the focal length (``focal.coaxial_focal``). Where no top
    or no floor below it is found, the prior stands alone and the floor is looked for
    as with a camera of the prior's focal length (``_floor_under``).
    """
    K = intrinsics(prior.f_px, lum.shape)
    if given:
        top = wall_top_above(lum, outline, wall, K)
        est = None if top is None else coaxial_focal(outline, top, lum.shape)
        return outline, top, combined(est, prior)
    band = rim is not None
    top = inner_band_edge(lum, rim) if band else outline
    found = None if top is None else coaxial_floor(lum, refine(lum, top) if band else top,
                                                   wall, prior)
    if found is not None:
        return found.floor, rim if band else outline, combined(found.focal, prior)
    floor, rim, _ = _floor_under(lum, outline, rim, wall, K)
    return floor, rim, prior


@dataclasses.dataclass(frozen=True)
class Measurement:
    """What one photo shows, before any fit.

    Attributes:
        outline: the caustic plane's outline, ``ImageEllipse`` (pixels).
        plane_map: ``PlaneMap`` between pixels and the cavity frame.
        ridges: the ``Ridges`` found inside the outline (pixels).
        points: (P, 2) ridge points in the cavity frame, length units (thinned to at
            most ``settings.extraction.max_points``).
    """

    outline: ImageEllipse
    plane_map: PlaneMap
    ridges: Ridges
    points: np.ndarray


def measure(lum: Float[np.ndarray, "H W"], wall: AbstractWall, settings: Settings,
            outline: ImageEllipse | None = None, similarity: bool = False,
            camera: Camera | Focal | None = None) -> Measurement:
    """Outline, plane map, ridges and the ridge points in the cavity frame of one photo.

    Arguments:
        lum: (H, W) float32 linear luminance (undistorted).
        wall: the cavity. settings: ``Settings`` (its ``extraction`` table).
        outline: an ``ImageEllipse`` by hand, or None to find it.
        similarity: map a top-down view by ``similarity_map`` (no stretch), as a wall
            whose shape is fitted needs.
        camera: a ``Camera``, a ``Focal`` prior or None (see ``photo_ridges``).

    Returns:
        ``Measurement``.

    Raises:
        RunError: no outline, or "no caustic ridges found". InputError: the cavity spec
            does not fit the outline.
    """
    ex = settings.extraction
    ellipse, pmap, r = photo_ridges(lum, wall, outline, ex.correct_bias, camera,
                                    RidgeOptions(min_length=ex.min_length_px))
    if similarity and pmap.kind == "affine":
        pmap = similarity_map(ellipse, wall)
    if len(r) < 10:
        raise NoRidgesFound("no caustic ridges found inside the outline")
    points = pmap.to_plane(r.points)
    keep = np.arange(len(points))
    if len(points) > ex.max_points:  # evenly thinned, so the fit's cost stays bounded
        keep = np.linspace(0, len(points) - 1, ex.max_points).round().astype(int)
    return Measurement(ellipse, pmap, r, points[keep])


# px: the second harmonic that the outline's edges may carry beyond their noise (the
# antialiasing's offset toward the darker side differs between a lit and a shadowed
# stretch of the floor's edge). It turns a near-round ellipse by h / (a - b): on the
# population's top-down ellipse walls (seeds 2026 and 4711, 20 scenes,
# benchmarks/bench_population_maps.py) the found angle's error times (a - b) is
# 0.002-0.29 px on 15 and 0.55 px on one; the other four outlines are wrong in other
# ways (a scene with b/a = 0.965 turned by 2.3 deg, 6.6 px at the wall).
OUTLINE_HARMONIC_PX = 0.3


def outline_turn_sigma(m: Measurement, wall: AbstractWall) -> float:
    """The uncertainty (rad) of the plane map's turn that the outline leaves.

    An ellipse wall mapped by its outline's ellipse (``plane.plane_map``) is turned as
    the ellipse's angle, which ``OUTLINE_HARMONIC_PX`` of second harmonic in the edges
    moves by that over (a - b) px. 0 where the turn comes from elsewhere: a circle (the
    fit holds its rotation), a lobed wall's registered curve, a camera's homography.
    """
    if not isinstance(wall, Ellipse) or m.plane_map.kind != "affine":
        return 0.0
    a, b = m.outline.axes
    return OUTLINE_HARMONIC_PX / max(float(a - b), 1e-9)
