"""estimate-source on one photo: measure, fit the source, measure the reflectivity, and
the JSON document.

Data flow: linear luminance (``photo.image``) -> outline, plane map and ridge points
(``pipeline.measure``) -> source fit (``fit.source``) -> reflectivity
(``fit.reflectivity``) -> ``PhotoFit`` with its JSON document.
"""

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from caustic_fit.errors import NoRidgesFound
from caustic_fit.fit.reflectivity import ReflectivityOptions, estimate_reflectivity
from caustic_fit.fit.residuals import (
    nearest_orders,
    point_distances,
    rim_shadow_seen,
)
from caustic_fit.fit.source import (
    SourceFit,
    SourceFitOptions,
    fit_source,
    shadow_grid,
)
from caustic_fit.optics.wall import AbstractWall
from caustic_fit.photo.calibration import Camera
from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.focal import Focal
from caustic_fit.photo.plane import plane_homography
from caustic_fit.photo.ridges import wall_band_px
from caustic_fit.pipeline.measure import (
    Measurement,
    measure,
    on_visible_floor,
    outline_turn_sigma,
    px_per_unit,
    visible_disc,
)
from caustic_fit.pipeline.settings import Settings
from caustic_fit.specs import wall_to_dict

__all__ = ["AMBIGUOUS", "COMPARABLE_CHI2", "PhotoFit", "ambiguity_checked", "data_frame_px",
           "estimate_photo", "finite_or_null", "fit_options", "light_3d_doc",
           "photo_doc", "reflectivity_doc", "ridge_width_px", "scattered_ridges", "source_doc",
           "source_position", "view_doc", "view_spread"]


@dataclasses.dataclass(frozen=True)
class PhotoFit:
    """Everything one photo's source fit produced.

    Attributes:
        photo: the photo's name as given. lum: (H, W) float32 linear luminance.
        measurement: the ``Measurement`` (outline, plane map, ridges, points).
        wall: the model's wall. bounces: bounces in the model.
        fit: the ``SourceFit`` (its sigmas inflated by the residuals' correlation).
        residual_px: (P,) signed distances of the points to the fitted caustics, px.
        reflectivity: the reflectivity table or None. doc: the JSON document.
        seconds: wall time by stage: "measure" (outline, map, ridges), the fit's
            (``SourceFit.seconds``), "checks" (the inliers, the alternatives) and
            "reflectivity" (with the document).
    """

    photo: str
    lum: np.ndarray
    measurement: Measurement
    wall: object
    bounces: int
    fit: SourceFit
    residual_px: np.ndarray
    reflectivity: dict | None
    doc: dict
    seconds: dict = dataclasses.field(default_factory=dict)

    @property
    def outline(self):
        return self.measurement.outline

    @property
    def plane_map(self):
        return self.measurement.plane_map

    @property
    def points(self):
        return self.measurement.points


def fit_options(settings, wall, scale_px=None, turn_sigma=0.0):
    """The ``SourceFitOptions`` of a pipeline's ``Settings`` for ``wall``; with the plane's
    scale ``scale_px`` (px per length unit), the ridges' systematic offset
    (``bias_sigma_px``) in its units (else none); ``turn_sigma`` (rad): the plane map's
    own turn uncertainty (``measure.outline_turn_sigma``), added in quadrature to the
    frame's rotation prior, so that the caustic may turn the model where the outline
    cannot tell its turn."""
    s, st, so, r, fr = (settings.model, settings.starts, settings.solver, settings.robust,
                        settings.frame)
    turn = math.hypot(math.radians(fr.rotation_sigma_deg), turn_sigma)
    return SourceFitOptions(
        samples=s.samples, robust_scale=r.scale * float(wall.mean_radius()),
        coverage_weight=r.coverage_weight, polish_scale=r.polish_scale,
        frame_sigma=(fr.shift_sigma, turn, fr.scale_sigma),
        azimuths=st.azimuths, inverse_distances=st.inverse_distances, keep=st.keep,
        score_scale=st.score_scale, score_coverage=st.score_coverage_weight,
        rtol=so.rtol, atol=so.atol, max_steps=so.max_steps, loose_points=so.loose_points,
        shadows=shadow_grid(*s.shadow_range) if s.shadow_range else (),
        ridge_bias=settings.extraction.bias_sigma_px / scale_px if scale_px else 0.0,
        max_frame_sigmas=fr.max_sigmas or math.inf)  # 0: unchecked


def estimate_photo(lum: Float[np.ndarray, "H W"], wall: AbstractWall, settings: Settings,
                   bounces: int | None = None, outline: ImageEllipse | None = None,
                   photo: str = "photo", similarity: bool = False, reflectivity: bool = True,
                   camera: Camera | Focal | None = None,
                   rim_height: float | None = None) -> PhotoFit:
    """Run estimate-source on one luminance image.

    Arguments:
        lum: (H, W) float32 linear luminance (undistorted).
        wall: the cavity. settings: ``load_settings("estimate-source")``.
        bounces: bounces in the model (default settings.model.bounces).
        outline: an ``ImageEllipse`` by hand, or None to find it.
        similarity: map a top-down view without stretch (``measure``).
        reflectivity: measure the reflectivity (where the settings enable it).
        camera: a ``Camera`` (the photo already undistorted with it), a ``Focal`` (the
            prior of the focal length of a view without a camera file: from EXIF,
            ``photo.focal.focal_prior``) or None (a phone's typical prior); an oblique
            view is mapped by the plane's homography (``measure``).
        rim_height: the rim's height above the caustic plane, the cavity's length unit,
            or None: with it the light's shadow is reported as the sun's elevation or the
            lamp's height (``light_3d_doc``).

    Returns:
        A ``PhotoFit``; its ``doc`` is the JSON document. A fit that does not converge
        is returned with ``doc["fit"]["converged"]`` False (the caller decides the exit).

    Raises:
        RunError, InputError: see ``measure``; ``NoRidgesFound`` (a RunError) too when
            too few ridge points lie on the best-fitting caustic.
    """
    bounces = settings.model.bounces if bounces is None else int(bounces)
    started = time.perf_counter()
    m = measure(lum, wall, settings, outline, similarity, camera)
    measured = time.perf_counter()
    scale = px_per_unit(m.plane_map)
    options = dataclasses.replace(fit_options(settings, wall, scale, outline_turn_sigma(m, wall)),
                                  visible=visible_disc(m.plane_map))
    if options.shadows and options.visible is not None:
        # Seen at a tilt, ridges outside the floor the wall's top shows lie on the near
        # wall and its rim. Left in, they let a light that draws caustics there fit
        # better than the true one; cut out, a fit that draws every order whole trusts
        # the few arcs left (population 2026-0011: a lamp 189 sigmas off, session 12).
        # The window's fit draws only what the light lands, edges included: it is cut.
        m = on_visible_floor(m, options.visible)
    res = fit_source(m.points, wall, bounces, options)
    d = res.distances * scale
    inlier = np.abs(d) <= settings.robust.scale * float(wall.mean_radius()) * scale
    few = inlier.sum() < max(10, settings.extraction.min_inlier_fraction * len(d))
    if res.converged and few:
        # Ridge points that no caustic of the model passes through: edges, glints, noise.
        raise NoRidgesFound(f"no caustic ridges found: only {int(inlier.sum())} of {len(d)} "
                            "ridge points lie on the best-fitting model caustic")
    scattered = scattered_ridges(res.noise * scale, m.ridges.sigma,
                                 settings.extraction.max_scatter_widths)
    if res.converged and scattered:
        raise NoRidgesFound(scattered)
    tau = res.correlation
    res = view_spread(ambiguity_checked(res, tau), m, wall, bounces, options)
    refl = None
    fitted = time.perf_counter()
    if reflectivity and settings.reflectivity.enabled:
        refl = reflectivity_doc(lum, m, wall, res, bounces)
    doc = photo_doc(photo, m, wall, res, bounces, d, inlier, tau, refl)
    doc["outline"]["by_hand"] = outline is not None
    doc["light_3d"] = finite_or_null(light_3d_doc(res, wall, rim_height, inlier))
    seconds = {"measure": measured - started, **res.seconds,
               "checks": fitted - measured - sum(res.seconds.values()),
               "reflectivity": time.perf_counter() - fitted}
    return PhotoFit(str(photo), lum, m, wall, bounces, res, d, refl, doc, seconds)


def ridge_width_px(widths_px) -> float:
    """A photo's ridge width, px: the median of its ridges' fitted PSF sigmas
    ``widths_px``, at least 1 px (1 where there are none)."""
    return max(1.0, float(np.median(widths_px))) if len(widths_px) else 1.0


def scattered_ridges(noise_px: float, widths_px, limit: float = 2.0) -> str | None:
    """Why the ridge points are no caustic of the model, or None: their robust scatter
    about the best-fitting caustic (``noise_px``) is more than ``limit`` times a ridge's
    own width (the median of ``widths_px``, the fitted PSF sigmas; at least 1 px); a
    ``limit`` of 0 checks nothing.

    A ridge point's position is known to a fraction of its width (its noise over its
    contrast); points that scatter more about the caustic are mostly not on it. On the
    18 fitted scenes among 28 of populations 2026, 13579 and 24680
    (benchmarks/bench_fit_noise.py) the right answers scatter 0.10-0.98 widths, the
    imprecise one 1.20; a lamp inside fitted as the sun from 13 of 25 points (13579-0011)
    scattered 3.47. The packaged limit is 2 (``[extraction] max_scatter_widths``).
    """
    width = ridge_width_px(widths_px)
    if limit <= 0 or noise_px <= limit * width:
        return None
    return (f"no caustic ridges found: the ridge points scatter {noise_px:.1f} px about the "
            f"best-fitting model caustic, more than {limit:g} ridge widths ({width:.1f} px "
            "each)")


def photo_doc(photo, m, wall, res, bounces, d, inlier, tau, refl):
    """The JSON document of one photo's estimate (see the README), NaN-free."""
    src, src_px = source_doc(res, wall, m.plane_map)
    scale = px_per_unit(m.plane_map)
    return finite_or_null({
        "photo": str(photo),
        "source": src,
        "source_px": src_px,
        "cavity": wall_to_dict(wall),
        "outline": m.outline.to_dict(),
        "view": view_doc(m.plane_map),
        "reflectivity": refl,
        "fit": {"converged": res.converged,
                "rms_px": float(np.sqrt(np.mean(d[inlier] ** 2))) if inlier.any() else None,
                "points": int(len(m.points)), "inliers": int(inlier.sum()), "bounces": bounces,
                "noise_px": res.noise * scale, "correlation_factor": tau,
                "cost": res.cost, "start_cost": res.start_cost, "steps": res.steps,
                "frame": _frame_doc(res.params, res.problem),
                "alternatives": [{"from_deg": math.degrees(float(a.from_angle)),
                                  "inverse_distance": float(a.inverse_distance),
                                  "cost_ratio": c,
                                  "delta_chi2": _delta_chi2(c, res, tau)}
                                 for a, c in res.alternatives],
                "ambiguous": res.message.startswith(AMBIGUOUS),
                "message": res.message or "converged"},
    })


def view_doc(pmap) -> dict:
    """How the photo was mapped onto the caustic plane: the map's kind and matrix (cavity
    frame to pixels), and for an oblique view its tilt, focal length (with its sigma and
    origin: camera file, EXIF, two circles, phone prior) and principal point (with its
    sigma: 0 from a camera file)."""
    view = pmap.perspective
    return {"map": pmap.kind, "plane_map": np.asarray(pmap.H, float).tolist(),
            "tilt_deg": None if view is None else view.tilt_deg(pmap.H),
            "focal": None if view is None else view.focal.to_dict(),
            "principal_px": None if view is None else view.K[:2, 2].tolist(),
            "principal_sigma_px": None if view is None else view.principal_sigma_px}


def view_spread(res: SourceFit, m: Measurement, wall, bounces, options) -> SourceFit:
    """``res`` with what the view's own unknowns move added to its covariance.

    An oblique view without a camera file is mapped with a focal length known to its
    sigma and a principal point assumed at the image centre to its sigma
    (``photo.focal.Perspective``): for each, the ridge points are mapped again with it
    one sigma off, the source fitted to them afresh, and the step to that answer added
    to the covariance (``_merged``), as for two lights the photo cannot tell apart.
    Where such a fit does not converge the answer is withdrawn: converged False, with
    the reason. A camera file's view (sigmas 0) and a top-down view are left alone.
    """
    view = m.plane_map.perspective
    if not res.converged or view is None:
        return res
    moves = [(view.moved(df=view.focal.sigma_px), "the focal length")]
    moves += [(view.moved(**{k: view.principal_sigma_px}), "the principal point")
              for k in ("du", "dv")]
    for K, what in moves:
        if np.array_equal(K, view.K):
            continue
        other = plane_homography(m.outline, wall, K, view.top)
        alt = fit_source(other.to_plane(m.plane_map.to_image(m.points)), wall, bounces,
                         options)
        if not alt.converged:
            return dataclasses.replace(res, converged=False, message=(
                f"the fit does not converge with {what} one sigma off ({view.focal.origin}"
                "): how far the view's unknowns move the light cannot be told; a camera "
                "file fixes them"))
        res = _merged(res, alt.params)
    return res


# An alternative within this many units of chi^2 of the best fit is as good an answer.
COMPARABLE_CHI2 = 9.0
AMBIGUOUS = "ambiguous"


def _delta_chi2(ratio, res, tau):
    """The cost above the best fit's of an alternative (its loose solve's cost ratio to
    the best's), in units of chi^2: cost over noise^2 times the correlation factor."""
    return (ratio - 1.0) * res.first_cost / (res.noise**2 * tau)


def _same_on_photo(res: SourceFit, alt) -> bool:
    """Whether an alternative light draws the best fit's caustics at the ridge points:
    its distances differ from the best's by at most the points' robust noise at 90% of
    the points within the Cauchy scale."""
    d = res.distances
    mine = np.abs(d) <= float(res.problem.robust_scale)
    if not mine.any():
        return False
    other = np.asarray(point_distances(alt, res.problem))[: len(d)]
    return float(np.percentile(np.abs(other - d)[mine], 90)) <= res.noise


def _merged(res: SourceFit, alt) -> SourceFit:
    """``res`` with the step to ``alt`` added to its covariance (and sigmas): the photo
    cannot tell the two lights apart, so the answer's uncertainty spans both."""
    step = jax.tree_util.tree_map(lambda a, b: np.asarray(a) - np.asarray(b), alt, res.params)
    turn = float(np.angle(np.exp(1j * float(step.from_angle))))
    step = eqx.tree_at(lambda t: t.from_angle, step, np.asarray(turn))
    held = jax.tree_util.tree_map(lambda v: np.asarray(v) == 0, res.sigma)
    step = jax.tree_util.tree_map(lambda v, h: np.where(h, 0.0, v), step, held)
    flat, unravel = jax.flatten_util.ravel_pytree(step)
    cov = res.covariance + np.outer(np.asarray(flat), np.asarray(flat))
    sigma = unravel(jnp.asarray(np.sqrt(np.clip(np.diag(cov), 0.0, None))))
    return dataclasses.replace(res, covariance=cov, sigma=sigma)


def ambiguity_checked(res: SourceFit, tau: float) -> SourceFit:
    """``res`` refused as ambiguous where another solved start fits comparably.

    An alternative is comparable when its cost is within ``COMPARABLE_CHI2`` of the
    best's (``_delta_chi2``) and its light is elsewhere: more than 3 of the best fit's
    sigmas away in from_angle or inverse_distance. Where it draws the same caustics at
    the ridge points as the best, within their noise (``_same_on_photo``: two basins of
    one answer, 0.4 px apart on round trip interior-03), the step to it is added to the
    covariance (``_merged``) and the answer stands; otherwise no answer is given:
    converged is False and the message, which starts with "ambiguous", names both
    lights.
    """
    if not res.converged:
        return res
    for alt, ratio in res.alternatives:
        p, s = res.params, res.sigma
        far = (abs(float(np.angle(np.exp(1j * float(alt.from_angle - p.from_angle)))))
               > 3 * float(s.from_angle)
               or abs(float(alt.inverse_distance - p.inverse_distance))
               > 3 * float(s.inverse_distance))
        if not (far and _delta_chi2(ratio, res, tau) < COMPARABLE_CHI2):
            continue
        if _same_on_photo(res, alt):
            res = _merged(res, alt)
            continue
        message = (f"{AMBIGUOUS}: two lights fit the ridges comparably (from_deg "
                   f"{math.degrees(float(p.from_angle)):.1f}, inverse_distance "
                   f"{float(p.inverse_distance):.3f}; from_deg "
                   f"{math.degrees(float(alt.from_angle)):.1f}, inverse_distance "
                   f"{float(alt.inverse_distance):.3f}): more bounce orders or a wider "
                   "view of the caustic would tell them apart")
        return dataclasses.replace(res, converged=False, message=message)
    return res


def light_3d_doc(res: SourceFit, wall, rim_height, inlier) -> dict | None:
    """The light in 3D: its shadow p (``caustic_fit.optics.lit``) with the sigma of log p
    (``fit.source``: from the fit's cost profiled over it), the orders the ridge points
    lie on, and the sun's elevation or the lamp's height where the rim's
    height is given. None without a shadowed fit; null values with a reason where the
    photo does not bound the shadow."""
    grid = res.profile[0]
    if not len(grid):
        return None
    orders = np.asarray(nearest_orders(res.params, res.problem))[: len(inlier)][inlier]
    seen = [int(k) for k in range(1, res.problem.bounces + 1)
            if np.sum(orders == k) >= max(10, 0.05 * len(orders))]
    doc = {"shadow": None, "log_shadow_sigma": None, "orders_seen": seen,
           "elevation_deg": None, "elevation_sigma_deg": None, "height": None,
           "height_sigma": None, "reason": None}
    if not res.shadow_bounded:
        doc["reason"] = ("the photo does not bound the light's shadow: the orders it shows "
                         "fit as well with the window opened further")
        return doc
    logs = np.log(grid)
    p, sigma = float(np.exp(float(res.params.log_shadow))), float(res.sigma.log_shadow)
    if not logs[0] < math.log(p) < logs[-1]:
        doc["reason"] = "the light's shadow lies at the end of the range scanned"
        return doc
    doc.update(shadow=p, log_shadow_sigma=sigma)
    if not bool(rim_shadow_seen(res.params, res.problem)):
        # Where an order merely stops at the window's far end (rays that meet the wall at
        # the rim), it looks like an order fading out; the rim's shadow (the near end)
        # and ridges along a window's edge are evidence of the light's height that
        # nothing else in a photo mimics.
        doc["reason"] = ("the ridges do not reach the rim's shadow nor run along a "
                         "window's edge: the light's height is not told from a bounce "
                         "order fading out")
        return doc
    if rim_height is None:
        doc["reason"] = "the rim's height is not given: the shadow alone is reported"
        return doc
    q, radius = float(res.params.inverse_distance), float(wall.mean_radius())
    sq = float(res.sigma.inverse_distance)
    if q <= 2 * sq:  # parallel within its sigma: the sun, e = atan(W / (p R))
        t = rim_height / (radius * p)
        e = math.atan(t)
        doc.update(elevation_deg=math.degrees(e),
                   elevation_sigma_deg=math.degrees(t / (1 + t * t) * sigma))
        return doc
    # H = W (1 + 1 / (p q)): dH = -W / (p q) (dlog p + dq / q)
    c = res.covariance
    g = np.array([1.0, 1.0 / q])
    var = g @ np.array([[c[-1, -1], c[-1, 1]], [c[1, -1], c[1, 1]]]) @ g
    doc.update(height=rim_height * (1 + 1 / (p * q)),
               height_sigma=rim_height / (p * q) * math.sqrt(max(var, 0.0)))
    return doc


def source_position(params, wall, cov):
    """(x, y) of the source in the wall's frame and its 2 x 2 covariance; None for
    parallel light (inverse_distance 0)."""
    if float(params.inverse_distance) <= 0:
        return None, None
    xy, J = (np.asarray(v) for v in _position_jacobian(params, wall))
    return xy, J @ cov @ J.T


@eqx.filter_jit
def _position_jacobian(params, wall):
    # jitted: op by op, each array operation of the source and its Jacobian is a compile
    # (or a cache lookup) of its own in a new process, tens of milliseconds in all
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    where = lambda v: unravel(v).source(wall).position  # noqa: E731
    return where(flat), jax.jacfwd(where)(flat)


@eqx.filter_jit
def _source_of(params, wall):
    return params.source(wall)  # jitted, as _position_jacobian


@jax.jit
def _to_data_frame(params, xy, free):
    # jitted: op by op, each of the few array operations is a compile (or a cache lookup)
    # of its own in a new process, and the reflectivity calls this for several shapes
    return params.to_data_frame(xy, free)


def data_frame_px(params, problem, pmap, xy):
    """Model-frame points (..., 2) -> pixels, through the fitted frame correction."""
    data = np.asarray(_to_data_frame(params, jnp.asarray(xy), problem.frame_free))
    return pmap.to_image(data)


def source_doc(result, wall, pmap):
    """The "source" table of a ``SourceFit`` and the source's pixel (or None)."""
    p, s, cov = result.params, result.sigma, result.covariance
    q, sq = float(p.inverse_distance), float(s.inverse_distance)
    xy, cxy = source_position(p, wall, cov)
    # Parallel within its uncertainty: the position would be a number without meaning.
    parallel = xy is None or q <= 2 * sq
    q = max(q, 0.0)  # a fit just past parallel light (converging within its sigma)
    doc = {"kind": "parallel" if parallel else "point",
           "inside": bool(q > 1.0),
           "x": None if parallel else float(xy[0]), "y": None if parallel else float(xy[1]),
           "from_deg": math.degrees(float(p.from_angle)), "inverse_distance": q,
           "sigma": {"from_deg": math.degrees(float(s.from_angle)), "inverse_distance": sq,
                     "x": None if parallel else float(math.sqrt(max(cxy[0, 0], 0.0))),
                     "y": None if parallel else float(math.sqrt(max(cxy[1, 1], 0.0)))},
           "covariance": _covariance_doc(cov, None if parallel else cxy)}
    doc["sigma_noise"] = _noise_sigma(result, wall, doc["sigma"], parallel)
    px = None if parallel else data_frame_px(p, result.problem, pmap, xy[None])[0].tolist()
    return doc, px


def _noise_sigma(result, wall, sigma, parallel):
    """The sigmas of the "source" table less the ridges' systematic offset's share
    (``SourceFit.bias_covariance``): the noise's part, which a spread over noise
    realisations measures (``benchmarks/bench_fit_sigma.py``)."""
    bias = result.bias_covariance
    if bias is None or not np.any(bias):
        return dict(sigma)
    d = np.diag(bias)
    out = {"from_deg": math.degrees(math.sqrt(max(math.radians(sigma["from_deg"]) ** 2 - d[0],
                                                  0.0))),
           "inverse_distance": math.sqrt(max(sigma["inverse_distance"] ** 2 - d[1], 0.0)),
           "x": None, "y": None}
    if not parallel:
        _, cxy = source_position(result.params, wall, np.asarray(result.covariance) - bias)
        out.update(x=float(math.sqrt(max(cxy[0, 0], 0.0))),
                   y=float(math.sqrt(max(cxy[1, 1], 0.0))))
    return out


def _covariance_doc(cov, cxy):
    """The source's covariances: of (from_deg, inverse_distance), the first two of
    ``ravel_pytree(SourceParams)``, and of (x, y) where the light is a point."""
    d = np.array([math.degrees(1.0), 1.0])
    doc = {"from_deg, inverse_distance": (np.asarray(cov)[:2, :2] * np.outer(d, d)).tolist()}
    doc["x, y"] = None if cxy is None else np.asarray(cxy).tolist()
    return doc


def finite_or_null(obj):
    """``obj`` with every NaN or infinity replaced by None: a fit that failed half-way
    reports null where it has no number, never NaN."""
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _frame_doc(params, problem):
    shift, rotation, log_scale = (np.asarray(v) for v in params.frame(problem.frame_free))
    return {"shift": shift.tolist(), "rotation_deg": math.degrees(float(rotation)),
            "scale": math.exp(float(log_scale))}


def reflectivity_doc(lum, m, wall, res, bounces):
    """The reflectivity table of one photo's ``Measurement`` and ``SourceFit``: value and
    sigma, or null values with the reason."""
    params, problem, pmap = res.params, res.problem, m.plane_map
    to_image = lambda xy: data_frame_px(params, problem, pmap, xy)  # noqa: E731
    options = ReflectivityOptions(psf_sigma_px=float(np.median(m.ridges.sigma)),
                                  wall_band_px=wall_band_px(m.outline))
    out = estimate_reflectivity(lum, to_image, wall, _source_of(params, wall), bounces, options)
    return {"value": out.value, "sigma": out.sigma, "bounces_used": out.bounces_used,
            "reason": out.reason}
