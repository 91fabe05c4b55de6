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
    PRINCIPAL_SIGMA,
    Focal,
    Perspective,
    combined,
    focal_prior,
    intrinsics,
)
from caustic_fit.photo.outline import (
    NO_OUTLINE,
    find_outlines,
    inner_band_edge,
    refine,
    seen_all_round,
)
from caustic_fit.photo.plane import PlaneMap, footprint_ellipse, plane_homography, plane_map
from caustic_fit.photo.register import register_wall
from caustic_fit.photo.ridges import RidgeOptions, Ridges, extract_ridges, wall_band_px
from caustic_fit.photo.uncalibrated import coaxial_floor
from caustic_fit.pipeline.settings import Settings

__all__ = ["OUTLINE_HARMONIC_PX", "Measurement", "ellipse_mean_radius", "measure",
           "on_visible_floor", "outline_turn_sigma", "photo_ridges", "px_per_unit",
           "similarity_map", "visible_disc"]


def px_per_unit(pmap: PlaneMap) -> float:
    """The plane map's mean scale at the cavity frame's origin, px per length unit (for a
    homography the scale changes across the plane: this is the one at the wall's centre)."""
    H = pmap.H
    w = H[2, 2]  # the origin (0, 0, 1) maps to H[:, 2]
    J = (H[:2, :2] - np.outer(H[:2, 2] / w, H[2, :2])) / w
    return math.sqrt(abs(np.linalg.det(J)))


def ellipse_mean_radius(a, b):
    """An ellipse's perimeter over 2 pi (Ramanujan's second approximation), for semi-axes
    a, b."""
    h = ((a - b) / (a + b)) ** 2
    return (a + b) / 2 * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))


def similarity_map(ellipse: ImageEllipse, wall: AbstractWall) -> PlaneMap:
    """The top-down map with no stretch: the wall's centre onto the outline's, x along +u,
    y along -v, one scale (the outline's mean radius over the wall's).

    The affine map of ``plane.plane_map`` would absorb a wall's own ellipticity into
    the map; fitting the wall's shape needs the undistorted one.
    """
    s = ellipse_mean_radius(*ellipse.axes) / float(wall.mean_radius())
    c = np.asarray(wall.pose.center, float)
    H = np.array([[s, 0.0, ellipse.center[0] - s * c[0]],
                  [0.0, -s, ellipse.center[1] + s * c[1]], [0.0, 0.0, 1.0]])
    return PlaneMap(H, "affine")


def photo_ridges(lum, wall, outline=None, correct_bias=True, camera=None,
                 options=RidgeOptions(), register=True):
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
            floor and the wall's top (``photo.uncalibrated``; the map keeps it, in
            ``PlaneMap.perspective``), or affinely where nothing gives the focal length;
            a top-down view by an affine map.
        correct_bias: as in ``extract_ridges``.
        options: the ``RidgeOptions`` of ``extract_ridges`` (min_length, rel_low, ...).
        register: lay a lobed wall's own curve onto the edges for the map (below); False
            where the wall's shape is what is to be fitted (fit-cavity: its curve is only
            a start, and the outline's ellipse maps the photo).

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
    if oblique and (round_wall or camera is not None):
        # The floor and the wall's top: two coaxial circles, which with no camera file
        # give the focal length too (the prior where they leave it loose).
        known = camera.K if camera is not None else (prior or focal_prior(lum.shape))
        if round_wall:
            outline, top, focal = _floor_and_top(lum, outline, rim, wall, known, given)
        else:  # plane_homography refuses it, saying why
            top, focal = rim, Focal(float(camera.K[0, 0]), 0.0, "camera file")
        if focal.origin == "phone prior":
            # Nothing measured or recorded the focal length: a guessed perspective moved
            # the third-party renders' answers (benchmarks/bench_photos.py); the affine
            # map of a distant view stays, as before.
            pmap = plane_map(outline, wall)
        else:
            K = camera.K if camera is not None else intrinsics(focal.f_px, lum.shape)
            view = Perspective(np.asarray(K, float), focal, top or rim,
                               0.0 if camera is not None else PRINCIPAL_SIGMA * lum.shape[1])
            pmap = dataclasses.replace(plane_homography(outline, wall, K, view.top),
                                       perspective=view)
    elif register and not isinstance(wall, (Circle, Ellipse)):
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
    # Seen at a tilt the floor shows only through the wall's top, and the ridges outside
    # the top's image lie on the near rim: leaving them out is right, but on population
    # 2026-0011 it left two short arcs that a lamp inside fits, 189 sigmas off, where
    # with them the fit is refused (docs/benchmarks.md, session 12). They are kept here;
    # the fit with the light's 3D window, which weighs the rim's shadow, cuts them
    # (``on_visible_floor``); the coverage term keeps to what shows (``visible_disc``).
    mask = (reg or outline).mask(lum.shape, wall_band_px(outline))
    if not mask.any():
        raise RunError("the outline leaves no floor inside its wall band")
    return outline, pmap, extract_ridges(lum, mask, options, correct_bias=correct_bias)


def _floor_and_top(lum, outline, rim, wall, known, given):
    """(floor, top, Focal) of an oblique view of a round wall.

    The wall's top (the rim band's inner edge; with no band, the outline found, which
    may be a thin rim's ring) and the floor below it are two coaxial circles: the floor
    is fitted to the edges below the top (``uncalibrated.coaxial_floor``), with the
    focal length too where no camera file holds it. An outline ``given`` by hand is the
    floor: the same fit finds the top above it, from half a radius up (nearer, the
    floor's own edge beside a hand-placed outline would pass for it). Where no floor is
    found the outline stands, and top is the rim or None.

    Arguments:
        known: a camera's K (3, 3), or the focal length's prior (``Focal``).

    Returns:
        (floor, top, focal): ``ImageEllipse``s, top None where none is found; focal the
        camera file's (sigma 0) or the fit's combined with the prior (the prior alone
        where nothing was fitted).

    Raises:
        OutlineNotFound: no rim apart from the outline, which is seen all round (so it is
            the rim) with no floor's edge below it.
    """
    R = float(wall.mean_radius())
    held = not isinstance(known, Focal)
    K = np.asarray(known, float) if held else intrinsics(known.f_px, lum.shape)

    def focal_of(found):
        if held:
            return Focal(float(K[0, 0]), 0.0, "camera file")
        return known if found is None else combined(found.focal, known)

    if given:
        found = coaxial_floor(lum, outline, wall, known, -np.linspace(0.5 * R, 3 * R, 88))
        return outline, found and found.floor, focal_of(found)
    band = rim is not None
    top = inner_band_edge(lum, rim) if band else outline
    top = refine(lum, top) if band and top is not None else top
    # a thin ring's own inner edge lies within its width of it: its floor is deeper
    depths = None if band else np.linspace(0.2 * R, 3 * R, 84)
    found = None if top is None else coaxial_floor(lum, top, wall, known, depths)
    if found is not None:
        return found.floor, top, focal_of(found)
    if not band and seen_all_round(lum, outline, K, R):
        raise OutlineNotFound(NO_OUTLINE.format(
            "the ellipse found is seen all round, as the rim is, and no floor's edge "
            "shows below it"))
    return outline, rim, focal_of(None)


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


def visible_disc(pmap: PlaneMap) -> tuple | None:
    """The disc of the caustic plane an oblique view shows: (x, y, radius), cavity frame.

    A floor point shows where its sight line leaves through the wall's top, so the part
    seen is the top circle's image carried onto the plane by the map: a circle again
    (a central projection between parallel planes is a similarity), fitted here (Kasa's
    algebraic fit, exact on a circle), the top shrunk first by the wall band the floor's
    outline loses (``ridges.wall_band_px``). None for a view with no wall's top (a
    top-down view shows the whole floor).
    """
    top = pmap.perspective.top if pmap.perspective is not None else None
    if top is None:
        return None
    inner = ImageEllipse.make(top.center, (top.axes[0] - wall_band_px(top),
                                           top.axes[1] - wall_band_px(top)), top.angle_deg)
    xy = pmap.to_plane(inner.points(360)[0])
    A = np.column_stack([xy, np.ones(len(xy))])
    (a, b, c), *_ = np.linalg.lstsq(A, np.sum(xy * xy, axis=1), rcond=None)
    x0, y0 = a / 2, b / 2
    return (float(x0), float(y0), float(math.sqrt(max(c + x0 * x0 + y0 * y0, 0.0))))


def on_visible_floor(m: Measurement, visible: tuple) -> Measurement:
    """``m`` with only the ridge points on the disc ``visible`` (x, y, radius; cavity
    frame, ``visible_disc``) of the floor a tilted view shows.

    Raises:
        NoRidgesFound: fewer than 10 points are left.
    """
    x, y, radius = visible
    keep = np.hypot(m.points[:, 0] - x, m.points[:, 1] - y) <= radius
    if keep.sum() < 10:
        raise NoRidgesFound("no caustic ridges found on the floor the wall's top shows")
    return dataclasses.replace(m, points=m.points[keep])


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
    # a wall whose shape is fitted is not known well enough to lay onto the edges
    ellipse, pmap, r = photo_ridges(lum, wall, outline, ex.correct_bias, camera,
                                    RidgeOptions(min_length=ex.min_length_px),
                                    register=not similarity)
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
