"""Round trips: render a scene with known parameters, run estimate-source on the render,
compare the estimates with the truth in units of the reported sigma.

The render goes through a PNG file and ``photo.image.read_photo`` like a user's photo; the
pipeline is given what a user would know (the cavity spec, the number of bounces and the
camera's transfer curve), never the source or the reflectivity.
"""

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from caustic_fit.errors import InputError, RunError
from caustic_fit.optics.lit import shadow_of
from caustic_fit.photo.image import read_photo
from caustic_fit.pipeline.estimate import estimate_photo
from caustic_fit.pipeline.measure import px_per_unit
from caustic_fit.render import load_scene, render, scene_path, write_image

__all__ = ["angle_error", "one", "run", "scene_file", "table", "trip", "truth_of"]


def scene_file(name):
    """A scene TOML path, or a name in model/scenes (``demo``, ``roundtrip/interior-01``)."""
    return scene_path(str(name))


def truth_of(scene):
    """The true values a round trip compares with."""
    wall, src = scene.wall, scene.source
    q = 0.0 if scene.is_parallel else float(src.inverse_distance(wall))
    xy = None if scene.is_parallel else [float(v) for v in np.asarray(src.position)]
    radius = float(wall.mean_radius())
    shadow = shadow_of(q, radius, scene.wall_height, scene.height, scene.elevation)
    return {"from_deg": math.degrees(float(src.from_angle(wall))), "inverse_distance": q,
            "xy": xy, "reflectivity": scene.reflectivity,
            # a lamp at or below the rim has no finite shadow: nothing clips its light
            "shadow": shadow if math.isfinite(shadow) else None,
            "elevation_deg": None if scene.elevation is None else math.degrees(scene.elevation),
            "height": scene.height, "rim_height": scene.wall_height}


def one(path, settings, seed=None, rays=None, photo=None, keep=False):
    """Render ``path``'s scene, estimate its source, compare (``trip``).

    Arguments:
        path: the scene TOML. settings: ``pipeline.load_settings("roundtrip")``.
        seed, rays: override the scene's render settings. photo: where to write the
            render (default: a temporary file, removed). keep: return the PhotoFit too.

    Returns:
        the row (a dict; see ``table``), and the ``PhotoFit`` when ``keep``.
    """
    return trip(load_scene(path), Path(path).stem, settings, seed, rays, photo, keep,
                name=str(path))


def trip(scene, label, settings, seed=None, rays=None, photo=None, keep=False, *, name=None,
         camera=None):
    """Render a parsed ``Scene``, estimate its source from the file, compare.

    Arguments:
        scene: a ``render.Scene``. label: the row's "scene". settings, seed, rays, photo,
            keep: as ``one``. name: the photo's name in the document (default ``label``).
        camera: the ``Camera`` the photo is read and mapped with (a calibrated oblique
            view), or None.

    Returns:
        as ``one``.
    """
    started = time.perf_counter()
    lum, seed = rendered_photo(scene, seed, rays, photo, camera)
    row = {"scene": label, "seed": seed, "truth": truth_of(scene),
           "render_s": time.perf_counter() - started}
    return estimated(row, lum, scene, settings, keep, name=name or label, camera=camera)


def rendered_photo(scene, seed=None, rays=None, photo=None, camera=None):
    """Render ``scene`` and read it back as a user's photo: (linear luminance, the render's
    seed). ``photo``: where to write the file (default a temporary one, removed)."""
    shot = render(scene, rays=rays, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(photo) if photo is not None else Path(tmp) / "render.png"
        write_image(file, shot.image, scene)
        return read_photo(file, gamma=scene.sensor["gamma"], camera=camera), shot.seed


def estimated(row, lum, scene, settings, keep=False, *, name, camera=None):
    """``row`` (scene, seed, truth) completed with estimate-source's answer on ``lum`` and
    its error against the truth, timed in "fit_s" (as ``trip``)."""
    started = time.perf_counter()
    try:
        pf = estimate_photo(lum, scene.wall, settings, scene.bounces, photo=name,
                            camera=camera, rim_height=scene.wall_height)
    except (RunError, InputError) as err:
        row.update(converged=False, error=str(err))
        return (row, None) if keep else row
    row["fit_s"] = time.perf_counter() - started
    row["stage_s"] = pf.seconds
    doc = pf.doc
    row.update(converged=doc["fit"]["converged"], message=doc["fit"]["message"],
               source=doc["source"], reflectivity=doc["reflectivity"],
               rms_px=doc["fit"]["rms_px"], px_per_mm=px_per_unit(pf.plane_map),
               points=doc["fit"]["points"], inliers=doc["fit"]["inliers"],
               alternatives=doc["fit"]["alternatives"], ambiguous=doc["fit"]["ambiguous"],
               light_3d=doc["light_3d"])
    t, s = row["truth"], doc["source"]
    if t["xy"] is not None and s["x"] is not None:
        miss = math.hypot(s["x"] - t["xy"][0], s["y"] - t["xy"][1])
        row["position_error_px"] = miss * row["px_per_mm"]
    return (row, pf) if keep else row


def run(scenes, settings, repeats=1, rays=None, done=None):
    """Round trips of every scene, ``repeats`` times with seeds seed, seed + 1, ...

    Arguments:
        scenes: scene files or names. settings: ``load_settings("roundtrip")``.
        repeats: renders per scene. rays: override the scenes' ray counts.
        done: called as ``done(label)`` after each round trip (a progress bar), or None.

    Returns:
        list of rows (``one``), a failed render or fit recorded in its row.

    Raises:
        InputError: a scene that does not load (every scene is checked first).
    """
    paths = [scene_file(s) for s in scenes]
    base = [load_scene(p).seed for p in paths]  # validates every scene first
    rows = []
    for path, seed in zip(paths, base):
        for k in range(repeats):
            rows.append(one(path, settings, seed=seed + k, rays=rays))
            if done is not None:
                done(f"{Path(path).stem} #{k + 1}")
    return rows


def angle_error(a, b):
    """a - b in degrees, wrapped to [-180, 180)."""
    return (a - b + 180.0) % 360.0 - 180.0


def table(rows):
    """The rows as a text table: true, estimated +- sigma and (estimated - true) / sigma."""
    head = (f"{'scene':<22} {'seed':>4}  {'from_deg true':>13} {'estimate':>20} {'z':>6}  "
            f"{'q true':>7} {'estimate':>17} {'z':>6}  {'pos px':>7}  {'r true':>6} "
            f"{'estimate':>14}  {'rms px':>6}  status")
    lines = [head, "-" * len(head)]
    for r in rows:
        t = r["truth"]
        if "source" not in r:
            lines.append(f"{r['scene']:<22} {r['seed']:>4}  {r.get('error', 'failed')}")
            continue
        s, sg = r["source"], r["source"]["sigma"]
        zf = angle_error(s["from_deg"], t["from_deg"]) / max(sg["from_deg"], 1e-300)
        zq = (s["inverse_distance"] - t["inverse_distance"]) / max(sg["inverse_distance"], 1e-300)
        refl = r["reflectivity"]
        rtxt = (f"{refl['value']:.3f} +- {refl['sigma']:.3f}" if refl and refl["value"] is not None
                else "-")
        pos = f"{r['position_error_px']:7.3f}" if "position_error_px" in r else f"{'-':>7}"
        lines.append(
            f"{r['scene']:<22} {r['seed']:>4}  {t['from_deg']:13.4f} "
            f"{s['from_deg']:10.4f} +- {sg['from_deg']:6.4f} {zf:6.2f}  "
            f"{t['inverse_distance']:7.4f} {s['inverse_distance']:7.4f} +- "
            f"{sg['inverse_distance']:6.4f} {zq:6.2f}  {pos}  {t['reflectivity']:6.3f} "
            f"{rtxt:>14}  {'-' if r['rms_px'] is None else format(r['rms_px'], '6.3f'):>6}  "
            f"{'ok' if r['converged'] else r.get('message', 'failed')}")
    return "\n".join(lines)
