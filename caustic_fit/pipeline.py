"""The pipelines from photos to numbers: estimate-source, fit-cavity, roundtrip, demo.

Data flow per photo: file -> linear luminance (``imageio``) -> outline and plane map
(``outline``) -> bias-corrected ridge points (``ridges``) -> cavity frame -> source fit
(``fit``) -> reflectivity (``reflectivity``) -> JSON document and overlay. The settings
of every stage come from ``pipelines/<name>.toml`` (shipped in the wheel); a user copies
one, edits it and passes ``--pipeline FILE``, whose keys override the defaults.

With several photos each gets its own result; a photo that fails is recorded with its
reason and skipped, and the exit code is the worst of the photos' (0, 1 or 2).
"""

import copy
import dataclasses
import math
import sys
import tomllib
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit import fit, io
from caustic_fit.io import InputError, RunError

PIPELINES = ("estimate-source", "fit-cavity", "roundtrip")
BOUNCE_COLORS = ((0, 165, 255), (255, 0, 255), (255, 255, 0), (0, 255, 255), (255, 128, 0))


# ---------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------


def load_settings(name, path=None):
    """The settings of pipeline ``name``: the packaged defaults, overridden by ``path``.

    Raises:
        InputError: an unreadable file, an unknown table or key, or a value of the wrong
            type, named in the message.
    """
    with open(io.data_dir("pipelines") / f"{name}.toml", "rb") as f:
        settings = tomllib.load(f)
    if path is None:
        return settings
    try:
        with open(path, "rb") as f:
            user = tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"--pipeline {path}: not valid TOML ({err})")
    out = copy.deepcopy(settings)
    for table, values in user.items():
        if table not in settings or not isinstance(values, dict):
            raise InputError(f"--pipeline {path}: unknown table [{table}] "
                             f"(known: {', '.join(settings)})")
        for key, value in values.items():
            if key not in settings[table]:
                raise InputError(f"--pipeline {path}: unknown key {table}.{key}")
            default = settings[table][key]
            if isinstance(default, bool) != isinstance(value, bool) or not isinstance(
                    value, (type(default), int) if isinstance(default, float) else type(default)):
                raise InputError(f"--pipeline {path}: {table}.{key} must be "
                                 f"{type(default).__name__}, got {value!r}")
            out[table][key] = value
    return out


def _fit_options(settings):
    s, st, so, r, fr = (settings[k] for k in ("model", "starts", "solver", "robust", "frame"))
    return dict(samples=s["samples"], coverage_weight=r["coverage_weight"],
                frame_sigma=(fr["shift_sigma"], math.radians(fr["rotation_sigma_deg"]),
                             fr["scale_sigma"]),
                starts=fit.start_grid(st["azimuths"], st["inverse_distances"]), keep=st["keep"],
                score_scale=st["score_scale"], score_coverage=st["score_coverage_weight"],
                rtol=so["rtol"], atol=so["atol"], max_steps=so["max_steps"])


# ---------------------------------------------------------------------------------------
# One photo
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class PhotoFit:
    """Everything one photo's source fit produced (the JSON document in ``doc``)."""

    photo: str
    lum: np.ndarray
    outline: object
    plane_map: object
    ridges: object
    points: np.ndarray
    wall: object
    bounces: int
    fit: dict
    residual_px: np.ndarray
    reflectivity: dict | None
    doc: dict


def px_per_unit(pmap):
    """The plane map's mean scale at the cavity frame's origin, px per length unit (for a
    homography the scale changes across the plane: this is the one at the wall's centre)."""
    H = pmap.H
    w = H[2, 2]  # the origin (0, 0, 1) maps to H[:, 2]
    J = (H[:2, :2] - np.outer(H[:2, 2] / w, H[2, :2])) / w
    return math.sqrt(abs(np.linalg.det(J)))


def similarity_map(ellipse, wall):
    """The top-down map with no stretch: the wall's centre onto the outline's, x along +u,
    y along -v, one scale (the outline's mean radius over the wall's).

    The affine map of ``outline.plane_map`` would absorb a wall's own ellipticity into
    the map; fitting the wall's shape needs the undistorted one.
    """
    from caustic_fit.outline import PlaneMap

    a, b = ellipse.axes
    h = ((a - b) / (a + b)) ** 2
    mean_px = (a + b) / 2 * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))  # Ramanujan
    s = mean_px / float(wall.mean_radius())
    c = np.asarray(wall.pose.center, float)
    H = np.array([[s, 0.0, ellipse.center[0] - s * c[0]],
                  [0.0, -s, ellipse.center[1] + s * c[1]], [0.0, 0.0, 1.0]])
    return PlaneMap(H, "affine")


def measure(lum, wall, settings, outline=None, similarity=False, camera=None):
    """Outline, plane map, ridges and the ridge points in the cavity frame.

    Raises:
        RunError: no outline, or "no caustic ridges found". InputError: the cavity spec
            does not fit the outline.
    """
    from caustic_fit import ridges

    ex = settings["extraction"]
    ellipse, pmap, r = ridges.photo_ridges(lum, wall, outline, ex["correct_bias"], camera,
                                           min_length=ex["min_length_px"])
    if similarity and pmap.kind == "affine":
        pmap = similarity_map(ellipse, wall)
    if len(r) < 10:
        raise RunError("no caustic ridges found inside the outline")
    points = pmap.to_plane(r.points)
    keep = np.arange(len(points))
    if len(points) > ex["max_points"]:  # evenly thinned, so the fit's cost stays bounded
        keep = np.linspace(0, len(points) - 1, ex["max_points"]).round().astype(int)
    return ellipse, pmap, r, points[keep]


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


def _data_frame_px(params, problem, pmap, xy):
    """Model-frame points (..., 2) -> pixels, through the fitted frame correction."""
    data = np.asarray(_to_data_frame(params, jnp.asarray(xy), problem.frame_free))
    return pmap.to_image(data)


def source_doc(result, wall, pmap):
    """The "source" table and the source's pixel (or None)."""
    p, s, cov = result["params"], result["sigma"], result["covariance"]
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
                     "y": None if parallel else float(math.sqrt(max(cxy[1, 1], 0.0)))}}
    px = None if parallel else _data_frame_px(p, result["problem"], pmap, xy[None])[0].tolist()
    return doc, px


def estimate_photo(lum, wall, settings, bounces=None, outline=None, photo="photo",
                   similarity=False, reflectivity=True, camera=None):
    """Run estimate-source on one luminance image.

    Arguments:
        lum: (H, W) float32 linear luminance (undistorted).
        wall: the cavity. settings: ``load_settings("estimate-source")``.
        bounces: bounces in the model (default settings.model.bounces).
        outline: an ``outline.ImageEllipse`` by hand, or None to find it.
        camera: a ``camera.Camera`` (the photo already undistorted with it) or None; with
            it an oblique view is mapped by the plane's homography (``measure``).

    Returns:
        A ``PhotoFit``; its ``doc`` is the JSON document. A fit that does not converge
        is returned with ``doc["fit"]["converged"]`` False (the caller decides the exit).

    Raises:
        RunError, InputError: see ``measure``.
    """
    bounces = settings["model"]["bounces"] if bounces is None else int(bounces)
    ellipse, pmap, r, points = measure(lum, wall, settings, outline, similarity, camera)
    R = float(wall.mean_radius())
    res = fit.fit_source(points, wall, bounces, robust_scale=settings["robust"]["scale"] * R,
                         **_fit_options(settings))
    problem = res["problem"]
    scale = px_per_unit(pmap)
    d = res["distances"] * scale
    inlier = np.abs(d) <= settings["robust"]["scale"] * R * scale
    few = inlier.sum() < max(10, settings["extraction"]["min_inlier_fraction"] * len(d))
    if res["converged"] and few:
        # Ridge points that no caustic of the model passes through: edges, glints, noise.
        raise RunError(f"no caustic ridges found: only {int(inlier.sum())} of {len(d)} ridge "
                       "points lie on the best-fitting model caustic")
    # Neighbouring ridge points share their noise: the sigmas of independent rows are
    # inflated by the residuals' correlation along the ridges (only the inliers: an
    # outlier's offset is no noise).
    tau = fit.correlation_factor(d[inlier])
    res["sigma"] = jax.tree_util.tree_map(lambda v: v * math.sqrt(tau), res["sigma"])
    res["covariance"] = res["covariance"] * tau
    src, src_px = source_doc(res, wall, pmap)
    refl = None
    if reflectivity and settings["reflectivity"]["enabled"]:
        refl = _reflectivity(lum, pmap, wall, res, bounces, r, ellipse, problem)
    doc = {
        "photo": str(photo),
        "source": src,
        "source_px": src_px,
        "cavity": io.wall_to_dict(wall),
        "outline": ellipse.to_dict(),
        "reflectivity": refl,
        "fit": {"converged": res["converged"],
                "rms_px": float(np.sqrt(np.mean(d[inlier] ** 2))) if inlier.any() else None,
                "points": int(len(points)), "inliers": int(inlier.sum()), "bounces": bounces,
                "noise_px": res["noise"] * scale, "correlation_factor": tau,
                "cost": res["cost"],
                "start_cost": res["start_cost"], "steps": res["steps"],
                "frame": _frame_doc(res["params"], problem),
                "alternatives": [{"from_deg": math.degrees(float(a.from_angle)),
                                  "inverse_distance": float(a.inverse_distance)}
                                 for a in res["alternatives"]],
                "message": res["message"] or "converged"},
    }
    return PhotoFit(str(photo), lum, ellipse, pmap, r, points, wall, bounces, res, d, refl,
                    finite_or_null(doc))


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


def _reflectivity(lum, pmap, wall, res, bounces, r, ellipse, problem):
    """The reflectivity table: value and sigma, or null values with the reason."""
    from caustic_fit.reflectivity import estimate_reflectivity
    from caustic_fit.ridges import wall_band_px

    params = res["params"]
    to_image = lambda xy: _data_frame_px(params, problem, pmap, xy)  # noqa: E731
    out = estimate_reflectivity(lum, to_image, wall, _source_of(params, wall), bounces,
                                psf_sigma_px=float(np.median(r.sigma)),
                                wall_band_px=wall_band_px(ellipse))
    return {"value": out["value"], "sigma": out["sigma"], "bounces_used": out["bounces_used"],
            "reason": out["reason"]}


# ---------------------------------------------------------------------------------------
# The overlay
# ---------------------------------------------------------------------------------------


def _runs(px, ok):
    """The runs of consecutive True samples of one curve, as int32 point arrays (x16)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    return [np.round(px[i0:i1] * 16).astype(np.int32) for i0, i1 in zip(edges[::2], edges[1::2])
            if i1 - i0 >= 2]


def draw_fit(path, pf, samples=2000):
    """Write the overlay PNG: the photo, the outline (grey), the fitted caustics per bounce
    (orange, magenta, cyan, ...), the ridge points coloured by residual (green at 0, red
    at 3 noise widths and beyond) and the source (a cross, or an arrow toward it from the
    centre when it lies outside the picture or the light is parallel)."""
    from caustic_fit.caustic import caustics, theta_grid
    from caustic_fit.ridges import display_image

    im = display_image(pf.lum)
    e = pf.outline
    cv2.ellipse(im, ((e.center[0], e.center[1]), (2 * e.axes[0], 2 * e.axes[1]), e.angle_deg),
                (160, 160, 160), 1, cv2.LINE_AA)
    params, problem = pf.fit["params"], pf.fit["problem"]
    model = caustics(pf.wall, params.source(pf.wall), jnp.asarray(theta_grid(samples)), pf.bounces)
    px = _data_frame_px(params, problem, pf.plane_map, np.asarray(model.points))
    drawn = np.asarray(model.drawn)
    for k in range(px.shape[0]):
        color = BOUNCE_COLORS[k % len(BOUNCE_COLORS)]
        cv2.polylines(im, _runs(px[k], drawn[k]), False, color, 1, cv2.LINE_AA, 4)
    noise = max(pf.fit["noise"] * px_per_unit(pf.plane_map), 1e-6)
    pts = pf.plane_map.to_image(pf.points)
    t = np.clip(np.abs(pf.residual_px) / (3 * noise), 0, 1)
    for (u, v), w in zip(pts, t):
        cv2.circle(im, (int(round(u * 16)), int(round(v * 16))), 16, (0, int(255 * (1 - w)), int(255 * w)),
                   -1, cv2.LINE_AA, 4)
    h, w_ = im.shape[:2]
    centre = np.asarray(e.center)
    src_px = pf.doc["source_px"]
    if src_px is not None and 0 <= src_px[0] < w_ and 0 <= src_px[1] < h:
        u, v = (int(round(c)) for c in src_px)
        cv2.drawMarker(im, (u, v), (0, 0, 255), cv2.MARKER_CROSS, 21, 2)
    else:
        a = math.radians(pf.doc["source"]["from_deg"])
        d = np.array([math.cos(a), -math.sin(a)])  # the cavity's y is up in the picture
        tip = centre + d * 1.15 * e.axes[0]
        tail = centre + d * 0.75 * e.axes[0]
        cv2.arrowedLine(im, tuple(int(round(c)) for c in tip), tuple(int(round(c)) for c in tail),
                        (0, 0, 255), 2, cv2.LINE_AA, tipLength=0.25)
    ok, buf = cv2.imencode(".png", im)
    if not ok:
        raise RunError(f"could not encode the overlay {path}")
    io.write_atomic(path, lambda f: f.write(buf.tobytes()))


# ---------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------


def _progress(total, what):
    """A rich progress bar on stderr (silent when stderr is not a terminal)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn(f"{what} [progress.description]{{task.description}}"), BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True), transient=True,
                    disable=total < 2 or not sys.stderr.isatty())


def _photo_args(p, pipeline):
    p.add_argument("photos", nargs="+", metavar="PHOTO")
    p.add_argument("--cavity", required=True, metavar="SPEC", help="e.g. circle:radius=40")
    p.add_argument("--camera", metavar="CAMERA", help="camera.toml (or OpenCV YAML): undistort")
    p.add_argument("--outline", metavar="CX,CY,A,B,ANGLE",
                   help="the plane's outline by hand: centre, semi-axes (px), angle (deg)")
    p.add_argument("--bounces", type=io.int_at_least(1), metavar="N",
                   help="bounces in the model (default: the pipeline's model.bounces)")
    p.add_argument("--gamma", default="srgb", metavar="G",
                   help="transfer curve of the files: srgb (default), linear, or an exponent")
    p.add_argument("--pipeline", metavar="TOML",
                   help=f"settings overriding pipelines/{pipeline}.toml")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-': stdout)")
    p.add_argument("--overlay", metavar="PNG",
                   help="draw the fit on the photo (with several photos: PNG gets the "
                   "photo's name before its suffix)")


def add_commands(sub):
    """Add estimate-source, fit-cavity, roundtrip and demo."""
    p = sub.add_parser(
        "estimate-source", help="estimate the light source from photos of a cup's caustic",
        description="Extract the caustic ridges of each photo and fit the model's source "
        "(from_deg, inverse_distance) with a sigma, and the reflectivity where two bounce "
        "orders are visible.")
    _photo_args(p, "estimate-source")
    p.set_defaults(func=run_estimate_source)

    p = sub.add_parser(
        "fit-cavity", help="fit the wall's shape jointly over photos lit from different places",
        description="Estimate each photo's source, then fit the wall's shape (ellipse axes "
        "or Fourier coefficients) jointly over the photos.")
    _photo_args(p, "fit-cavity")
    p.add_argument("--family", required=True, metavar="FAMILY",
                   help="ellipse, or fourier:order=K (K >= 2)")
    p.set_defaults(func=run_fit_cavity)

    p = sub.add_parser(
        "roundtrip", help="render scenes with known parameters, estimate, compare",
        description="Render each scene, run estimate-source on the render and print true "
        "against estimated values, with the errors in units of the reported sigma.")
    p.add_argument("scenes", nargs="+", metavar="SCENE", help="scene TOML files or names")
    p.add_argument("--repeats", type=io.int_at_least(1), default=1, metavar="N",
                   help="renders per scene with different noise seeds (default 1)")
    from caustic_fit.render import _count

    p.add_argument("--rays", type=_count, metavar="N", help="rays per render (default: the scene's)")
    p.add_argument("--pipeline", metavar="TOML", help="settings overriding pipelines/roundtrip.toml")
    p.add_argument("--json", metavar="PATH", help="write the table as JSON ('-': stdout)")
    p.set_defaults(func=run_roundtrip)

    p = sub.add_parser(
        "demo", help="render a scene, estimate its source and draw the fit",
        description="Render the default scene (model/scenes/demo.toml), estimate its "
        "source, print true against estimated and write the overlay.")
    p.add_argument("--out", default=".", metavar="DIR",
                   help="folder for demo.png and demo-overlay.png (default: here)")
    p.set_defaults(func=run_demo)


def _overlay_path(template, photo, many):
    if not many:
        return template
    t = Path(template)
    return t.with_name(f"{t.stem}-{Path(photo).stem}{t.suffix}")


def _read(photo, args, camera):
    from caustic_fit import imageio

    lum = imageio.read_photo(photo, gamma=args.gamma, camera=camera)
    if float(lum.max()) - float(lum.min()) <= 0:
        raise RunError("the photo is uniform: no cup, no caustic")
    return lum


def _common(args):
    from caustic_fit import camera as cam
    from caustic_fit import outline as ol

    wall = io.wall_from_spec(args.cavity)
    outline = ol.parse_outline(args.outline) if args.outline else None
    camera = cam.load_camera(args.camera) if args.camera else None
    return wall, outline, camera


def _each_photo(args, work, what):
    """Run ``work(photo)`` -> doc for every photo with a progress bar; a failure is
    recorded (one line on stderr) and the batch goes on. Returns (docs, exit code)."""
    docs, code = [], 0
    with _progress(len(args.photos), what) as bar:
        task = bar.add_task("", total=len(args.photos))
        for photo in args.photos:
            bar.update(task, description=Path(photo).name)
            try:
                doc = work(photo)
                if not doc["fit"]["converged"]:
                    print(f"caustic-fit: failed: {photo}: the fit did not converge: "
                          f"{doc['fit']['message']}", file=sys.stderr)
                    code = max(code, 1)
            except (InputError, RunError, OSError) as err:
                kind = 1 if isinstance(err, RunError) else 2
                text = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
                named = text if str(photo) in text else f"{photo}: {text}"
                print(f"caustic-fit: {'failed' if kind == 1 else 'error'}: {named}",
                      file=sys.stderr)
                doc = {"photo": str(photo), "error": text, "exit_code": kind}
                code = max(code, kind)
            docs.append(doc)
            bar.advance(task)
    return docs, code


def _write(args, doc):
    if args.json:
        io.write_json(doc, args.json)


def _summary_line(doc):
    s, f = doc["source"], doc["fit"]
    where = (f"({s['x']:.3f} +- {s['sigma']['x']:.3f}, {s['y']:.3f} +- {s['sigma']['y']:.3f})"
             if s["kind"] == "point" else "parallel light")
    refl = doc["reflectivity"]
    r = (f"r = {refl['value']:.3f} +- {refl['sigma']:.3f}" if refl and refl["value"] is not None
         else f"r: {refl['reason']}" if refl else "r: not measured")
    return (f"{doc['photo']}: source {where}, from {s['from_deg']:.3f} +- "
            f"{s['sigma']['from_deg']:.3f} deg, inverse_distance {s['inverse_distance']:.4f} +- "
            f"{s['sigma']['inverse_distance']:.4f}; {r}; rms "
            f"{'-' if f['rms_px'] is None else format(f['rms_px'], '.3f')} px "
            f"over {f['inliers']}/{f['points']} points, {f['message']}")


def run_estimate_source(args):
    """``caustic-fit estimate-source``; returns the exit code."""
    settings = load_settings("estimate-source", args.pipeline)
    wall, outline, camera = _common(args)
    many = len(args.photos) > 1

    def work(photo):
        pf = estimate_photo(_read(photo, args, camera), wall, settings, args.bounces, outline,
                            photo, camera=camera)
        if args.overlay:
            draw_fit(_overlay_path(args.overlay, photo, many), pf)
        return pf.doc

    docs, code = _each_photo(args, work, "estimate-source")
    _write(args, {"photos": docs} if many else docs[0])
    if args.json != "-":
        for doc in docs:
            if "error" not in doc:  # a failed photo has had its line on stderr
                print(_summary_line(doc))
    return code


def parse_family(text):
    """("ellipse", None) or ("fourier", K) from a --family spec."""
    spec = io.parse_spec(text) if ":" in text else {"kind": text.strip().lower()}
    kind = spec.pop("kind")
    if kind == "ellipse" and not spec:
        return "ellipse", None
    if kind == "fourier" and set(spec) == {"order"}:
        order = spec["order"]
        if order != int(order) or not 2 <= order <= 32:
            raise InputError(f"--family: order must be an integer in 2..32, got {order:g}")
        return "fourier", int(order)
    raise InputError(f"--family: expected 'ellipse' or 'fourier:order=K', got {text!r}")


def outline_wall(ellipse, pmap, family, order=None):
    """The wall the outline alone gives, in the cavity frame of the similarity ``pmap``:
    the outline's ellipse, or for a Fourier family its order-2 terms (the first-order
    expansion of an ellipse's support function: c2 + i s2 = (a - b)/2 e^(2 i psi))."""
    from caustic_fit.cavity import Ellipse, Fourier, Pose

    s = px_per_unit(pmap)
    a, b = (v / s for v in ellipse.axes)
    psi = -math.radians(ellipse.angle_deg)  # v down in the picture, y up in the cavity
    centre = pmap.to_plane(np.asarray(ellipse.center)[None])[0]
    if family == "ellipse":
        return Ellipse(a, b, pose=Pose(centre, psi))
    c, sn = np.zeros(order - 1), np.zeros(order - 1)
    c[0], sn[0] = (a - b) / 2 * math.cos(2 * psi), (a - b) / 2 * math.sin(2 * psi)
    r0 = float(Ellipse(a, b).mean_radius())
    return Fourier(r0, c, sn, pose=Pose(centre, 0.0))


def support_px(wall, pmap, samples=360):
    """The support function in pixels about the wall's centre: (theta (deg), h (px))."""
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    h = np.asarray(wall.support(jnp.asarray(theta))) - np.asarray(
        jnp.sum(jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1) * wall.pose.center, -1))
    return np.degrees(theta), h * px_per_unit(pmap)


def run_fit_cavity(args):
    """``caustic-fit fit-cavity``; returns the exit code."""
    settings = load_settings("fit-cavity", args.pipeline)
    from caustic_fit import cavity_fit

    wall, outline, camera = _common(args)
    family, order = parse_family(args.family)
    fits = {}

    def work(photo):
        pf = cavity_fit.estimate_photo(_read(photo, args, camera), wall, settings, family,
                                       order, args.bounces, outline, photo)
        fits[photo] = pf
        return pf.doc

    docs, code = _each_photo(args, work, "fit-cavity")
    good = [fits[p] for p in args.photos if p in fits and fits[p].doc["fit"]["converged"]]
    if not good:
        if code == 2:  # every photo was bad input, each already reported on its own line
            return code
        raise RunError("no photo gave a converged source fit: nothing to fit the wall to")
    res = cavity_fit.fit_photos(good, settings)
    doc = finite_or_null(cavity_doc(res, good, docs))
    _write(args, doc)
    if args.json != "-":
        print(f"wall: {io.wall_to_dict(res['wall'])}; {doc['fit']['message']} "
              f"({len(good)} photos)")
    if not res["converged"]:
        print(f"caustic-fit: failed: the wall fit did not converge: {res['message']}",
              file=sys.stderr)
        code = max(code, 1)
    return code


def estimate_cavity_photo(lum, wall, settings, family, order, bounces=None, outline=None,
                          photo="photo"):
    """estimate-source on one photo of a wall to be fitted: the similarity map (the scale
    from ``wall``'s mean radius), the outline's own wall as the model's wall."""
    from caustic_fit import outline as ol

    if outline is None:
        cx, cy, A, B, _ = ol.footprint_ellipse(wall)
        outline = ol.find_outline(lum, cavity_aspect=B / A)
    start = outline_wall(outline, similarity_map(outline, wall), family, order)
    return estimate_photo(lum, start, settings, bounces, outline, photo, similarity=True,
                          reflectivity=False)


def cavity_doc(res, fits, docs):
    pmap = fits[0].plane_map
    theta, h = support_px(res["wall"], pmap)
    names = (["a", "b", "angle"] if res["wall"].__class__.__name__ == "Ellipse"
             else ["r0"] + [f"c{k}" for k in range(2, 2 + res["wall"].c.shape[0])]
             + [f"s{k}" for k in range(2, 2 + res["wall"].c.shape[0])])
    sig = dict(zip(names, (float(v) for v in res["shape_sigma"])))
    if "angle" in sig:
        sig["angle_deg"] = math.degrees(sig.pop("angle"))
    return {"cavity": io.wall_to_dict(res["wall"]), "sigma": sig,
            "support_px": {"theta_deg": theta.round(4).tolist(), "h": h.round(5).tolist()},
            "photos": docs,
            "fit": {"converged": res["converged"], "cost": res["cost"],
                    "start_cost": res["start_cost"], "steps": res["steps"],
                    "photos": len(fits), "starts": res["tries"],
                    "inliers": [round(float(v), 4) for v in res["inliers"]],
                    "message": res["message"] or "converged"}}


def run_roundtrip(args):
    """``caustic-fit roundtrip``; returns the exit code."""
    from caustic_fit import roundtrip

    settings = load_settings("roundtrip", args.pipeline)
    rows = roundtrip.run(args.scenes, settings, repeats=args.repeats, rays=args.rays)
    _write(args, {"rows": rows})
    if args.json != "-":
        print(roundtrip.table(rows))
    return 0 if all(r.get("converged") for r in rows) else 1


def run_demo(args):
    """``caustic-fit demo``; returns the exit code."""
    from caustic_fit import roundtrip

    out = Path(args.out)
    if not out.is_dir():
        raise InputError(f"--out {out}: no such folder")
    settings = load_settings("roundtrip")
    row, pf = roundtrip.one(roundtrip.scene_file("demo"), settings, photo=out / "demo.png",
                            keep=True)
    draw_fit(out / "demo-overlay.png", pf)
    print(roundtrip.table([row]))
    print(f"wrote {out / 'demo.png'} and {out / 'demo-overlay.png'}")
    return 0 if row.get("converged") else 1

