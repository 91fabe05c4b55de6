"""A randomized population of scenes, drawn from wide documented ranges, each rendered,
estimated and judged right, imprecise, refused or wrong.

``draw_scene(seed, i)`` is a function of the two numbers alone (numpy's PCG64 seeded with
[seed, i]), so the same N and S give the same scenes on any machine, and scene i does not
depend on N. ``RANGES`` is the documentation of what is drawn.

The verdict of a scene (``judge``): a lamp inside is right within 1 px of the truth (at
the photo's scale); a lamp outside or the sun within 0.5 deg in azimuth and 0.03 in
inverse_distance. Outside those bounds it is imprecise when every error is within 3 of
its reported sigmas, wrong otherwise; a fit that did not converge, or a photo the
pipeline refused, is refused (with its reason).
"""

import math

import numpy as np

from caustic_fit.config import release_compiled
from caustic_fit.photo.calibration import Camera
from caustic_fit.pipeline.roundtrip import angle_error, trip
from caustic_fit.render import camera_matrix, parse_scene

__all__ = ["BOUNDS", "CATEGORIES", "RANGES", "camera_of", "draw_scene", "judge", "light_error",
           "run_population", "summarize", "table"]

R = 40.0  # mm: the walls' mean size (the caustic is scale-free; the camera sets the px)

# What is drawn, and from where (uniform unless said).
RANGES = {
    "wall": "circle 40%, ellipse 35% (b/a 0.7-1, its axis at any angle), "
            "Fourier 25% (orders 3-4, each 1-3% of R, at any phase)",
    "wall_height": "0.3-2 R",
    "rim_width": "0 (a thin ring) in a quarter of the scenes, else up to 8% of R",
    "light": "lamp inside 40% (up to 0.95 R from the centre, 0.5-3 R high), "
             "lamp outside 30% (1.2-4 R away, 0.2-2 R above the rim), "
             "sun 30% (elevation 10-80 deg)",
    "reflectivity": "0.4-0.95",
    "bounces rendered": "1-4",
    "camera": "top-down 75% (the cup 30-95% of the 800 px frame, off centre); "
              "oblique 25% for circles (tilt 10-35 deg, estimated with its camera)",
    "sensor": "PSF 0.7-2.5 px, read noise 0.5-5%, exposure 0.2-0.6 (brighter saturates "
              "the caustic), JPEG quality 60-95 in 30%",
    "extras": "floor albedo 0.05-0.5, table albedo 0.2-0.6, plain or wood-grain table, "
              "vignetting 0-0.3, glints 0-2, ambient light 0-0.1",
}
CATEGORIES = ("lamp inside", "lamp outside", "sun", "low sun", "deep cup", "no rim band",
              "noise", "oblique", "JPEG", "ellipse", "fourier")
BOUNDS = {"position_px": 1.0, "from_deg": 0.5, "inverse_distance": 0.03}


def _wall(rng):
    kind = rng.choice(["circle", "ellipse", "fourier"], p=[0.4, 0.35, 0.25])
    if kind == "circle":
        return {"kind": "circle", "radius": R}
    if kind == "ellipse":
        q = rng.uniform(0.7, 1.0)
        a = 2 * R / (1 + q)
        return {"kind": "ellipse", "a": a, "b": q * a, "angle_deg": rng.uniform(-90, 90)}
    out = {"kind": "fourier", "r0": R}
    for k in (3, 4):
        amp, phase = rng.uniform(0.01, 0.03) * R, rng.uniform(0, 2 * np.pi)
        out[f"c{k}"], out[f"s{k}"] = amp * math.cos(phase), amp * math.sin(phase)
    return out


def _wall_radius(wall, azimuth_deg):
    """The wall's distance from its centre toward ``azimuth_deg`` (a lower bound for a
    Fourier wall: r0 less its deformations)."""
    if wall["kind"] == "circle":
        return wall["radius"]
    if wall["kind"] == "ellipse":
        t = math.radians(azimuth_deg - wall["angle_deg"])
        a, b = wall["a"], wall["b"]
        return a * b / math.hypot(b * math.cos(t), a * math.sin(t))
    return wall["r0"] - sum(math.hypot(wall[f"c{k}"], wall[f"s{k}"]) for k in (3, 4))


def _light(rng, wall, depth):
    kind = rng.choice(["inside", "outside", "sun"], p=[0.4, 0.3, 0.3])
    azimuth = rng.uniform(-180, 180)
    if kind == "sun":
        return {"kind": "parallel", "from_deg": azimuth,
                "elevation_deg": rng.uniform(10, 80)}, "sun"
    if kind == "inside":
        d = rng.uniform(0.0, 0.95) * _wall_radius(wall, azimuth)
        h = rng.uniform(0.5, 3.0) * R
    else:
        d = rng.uniform(1.2, 4.0) * R + max(0.0, _wall_radius(wall, azimuth) - R)
        h = depth + rng.uniform(0.2, 2.0) * R
    t = math.radians(azimuth)
    return {"kind": "point", "x": d * math.cos(t), "y": d * math.sin(t),
            "height": h}, f"lamp {kind}"


def _camera(rng, round_wall, depth):
    if round_wall and rng.random() < 1 / 3:  # a quarter of all scenes: 40% circles x 1/3 ~ 13%
        return {"kind": "pinhole", "width": 800, "height": 800, "focal_px": 900.0,
                "distance": rng.uniform(3.5, 6.0) * R + depth,
                "tilt_deg": rng.uniform(10, 35)}, True
    fill = rng.uniform(0.3, 0.95)
    s = fill * 800 / (2.2 * R)
    room = (800 - fill * 800) / 2
    centre = [400 + rng.uniform(-room, room), 400 + rng.uniform(-room, room)]
    return {"kind": "orthographic", "width": 800, "height": 800, "px_per_mm": s,
            "center_px": centre}, False


def draw_scene(seed: int, i: int) -> tuple[dict, list[str]]:
    """Scene ``i`` of population ``seed``: its tables (``render.parse_scene``'s input) and
    its categories (``CATEGORIES``)."""
    rng = np.random.default_rng([int(seed), int(i)])
    wall = _wall(rng)
    depth = rng.uniform(0.3, 2.0) * R
    source, light = _light(rng, wall, depth)
    camera, oblique = _camera(rng, wall["kind"] == "circle", depth)
    rim = 0.0 if rng.random() < 0.25 else rng.uniform(0.0, 0.08) * R
    noise, jpeg = rng.uniform(0.005, 0.05), rng.random() < 0.3
    tables = {
        "cavity": wall, "source": source,
        "optics": {"reflectivity": rng.uniform(0.4, 0.95), "bounces": int(rng.integers(1, 5))},
        "scene": {"wall_height": depth}, "camera": camera,
        "sensor": {"psf_sigma_px": rng.uniform(0.7, 2.5), "read_noise": noise,
                   "exposure": rng.uniform(0.2, 0.6),
                   "jpeg_quality": int(rng.integers(60, 96)) if jpeg else 0},
        "extras": {"floor_albedo": rng.uniform(0.05, 0.5), "table_albedo": rng.uniform(0.2, 0.6),
                   "table_texture": 0.0 if rng.random() < 0.5 else rng.uniform(0.2, 0.5),
                   "vignetting": rng.uniform(0.0, 0.3), "glint": rng.uniform(0.0, 2.0),
                   "ambient": rng.uniform(0.0, 0.1), "rim_width_mm": rim},
        "render": {"rays": 20_000_000, "seed": int(rng.integers(0, 2**31))},
    }
    cats = [light]
    if light == "sun" and source["elevation_deg"] < 25:
        cats.append("low sun")
    cats += [name for name, yes in (("deep cup", depth > 1.2 * R),
                                    ("no rim band", rim < 0.01 * R), ("noise", noise > 0.03),
                                    ("oblique", oblique), ("JPEG", jpeg)) if yes]
    if wall["kind"] != "circle":
        cats.append(wall["kind"])
    return tables, cats


def judge(row: dict, inside: bool) -> tuple[str, dict, dict]:
    """(status, error, error in sigmas) of a round-trip row (see the module docstring);
    ``inside``: the lamp is inside the wall."""
    if not row.get("converged") or "source" not in row:
        return "refused", {}, {}
    t, s = row["truth"], row["source"]
    sig = s["sigma"]
    if inside:
        if row.get("position_error_px") is None:
            return "wrong", {"kind": "parallel light for a lamp inside"}, {}
        err = {"position_px": row["position_error_px"]}
        scale = row["px_per_mm"]
        z = {"x": (s["x"] - t["xy"][0]) / max(sig["x"] or 0.0, 1e-12),
             "y": (s["y"] - t["xy"][1]) / max(sig["y"] or 0.0, 1e-12)}
        err.update(x_mm=s["x"] - t["xy"][0], y_mm=s["y"] - t["xy"][1], px_per_mm=scale)
        right = err["position_px"] <= BOUNDS["position_px"]
    else:
        err = {"from_deg": angle_error(s["from_deg"], t["from_deg"]),
               "inverse_distance": s["inverse_distance"] - t["inverse_distance"]}
        z = {k: err[k] / max(sig[k] or 0.0, 1e-12) for k in err}
        right = all(abs(err[k]) <= BOUNDS[k] for k in err)
    if right:
        return "right", err, z
    return ("imprecise" if all(abs(v) <= 3 for v in z.values()) else "wrong"), err, z


def light_error(row: dict) -> dict | None:
    """The light's 3D report of a round-trip row against the truth: the sun's elevation
    error (deg) or the lamp's height error (fraction of the truth), with the sigma, where
    the fit reported one; None where it did not (the report's reason is kept)."""
    light = row.get("light_3d")
    if not light:
        return None
    t = row["truth"]
    out = {"reason": light["reason"], "orders_seen": light["orders_seen"]}
    if light["elevation_deg"] is not None and t["elevation_deg"] is not None:
        out.update(elevation_error_deg=light["elevation_deg"] - t["elevation_deg"],
                   elevation_sigma_deg=light["elevation_sigma_deg"])
    if light["height"] is not None and t["height"] is not None:
        out.update(height_error=light["height"] / t["height"] - 1,
                   height_sigma=light["height_sigma"] / t["height"])
    return out


def camera_of(scene):
    """The ``Camera`` of a pinhole scene (its calibration, as a user would have it)."""
    K, dist, _, _ = camera_matrix(scene.camera)
    return Camera(np.asarray(K, float), np.asarray(dist, float).ravel(),
                  (int(scene.tables["camera"]["width"]), int(scene.tables["camera"]["height"])))


def run_population(n, seed: int, settings, done=None) -> list[dict]:
    """Render, estimate and judge scenes 0..n-1 of population ``seed`` (or, with ``n`` a
    sequence of indices, those scenes).

    Returns:
        one row per scene: {"name", "categories", "status", "error", "error_sigma",
        "reason", "truth", "source", "light_3d", "inlier_fraction"} (the share of the
        ridge points on the fitted caustic); ``done(label)`` is called after each.
    """
    rows = []
    for i in (range(n) if isinstance(n, int) else n):
        tables, cats = draw_scene(seed, i)
        scene = parse_scene(tables)
        camera = camera_of(scene) if tables["camera"]["kind"] == "pinhole" else None
        name = f"random-{seed}-{i:04d}"
        row = trip(scene, name, settings, camera=camera)
        status, err, z = judge(row, "lamp inside" in cats)
        rows.append({"name": name, "categories": cats, "status": status, "error": err,
                     "error_sigma": z, "reason": row.get("error") or row.get("message"),
                     "truth": row["truth"], "source": row.get("source"),
                     "inlier_fraction": (row["inliers"] / row["points"]
                                         if row.get("points") else None),
                     "light_3d": light_error(row)})
        release_compiled()  # scenes of many kinds: their programs would pile up
        if done is not None:
            done(name)
    return rows


def summarize(rows: list[dict]) -> dict:
    """Counts of each status overall and per category, and the 1- and 2-sigma coverage
    of the right answers' errors."""
    def counts(sel):
        out = {k: sum(r["status"] == k for r in sel)
               for k in ("right", "imprecise", "refused", "wrong")}
        out["scenes"] = len(sel)
        return out

    z = [abs(v) for r in rows if r["status"] == "right" for v in r["error_sigma"].values()]
    return {"all": counts(rows),
            "by_category": {c: counts([r for r in rows if c in r["categories"]])
                            for c in CATEGORIES},
            "within_1_sigma": float(np.mean([v <= 1 for v in z])) if z else None,
            "within_2_sigma": float(np.mean([v <= 2 for v in z])) if z else None,
            "light_3d": _light_summary(rows),
            "worst_wrong_sigma": max((max(map(abs, r["error_sigma"].values()), default=0.0)
                                      for r in rows if r["status"] == "wrong"), default=None)}


def _light_summary(rows):
    """Of the right answers that reported the light's elevation or height: how many, and
    how many within 2 deg (the sun) or 5% (a lamp)."""
    light = [r["light_3d"] for r in rows if r["status"] == "right" and r.get("light_3d")]
    sun = [abs(v["elevation_error_deg"]) for v in light if "elevation_error_deg" in v]
    lamp = [abs(v["height_error"]) for v in light if "height_error" in v]
    return {"elevations": len(sun), "elevations_within_2_deg": sum(e <= 2 for e in sun),
            "heights": len(lamp), "heights_within_5_percent": sum(e <= 0.05 for e in lamp)}


def table(summary: dict) -> str:
    """The population's verdicts as a text table, overall and by category."""
    head = (f"{'category':<14} {'scenes':>6} {'right':>6} {'imprecise':>9} {'refused':>7} "
            f"{'wrong':>6}")
    lines = [head, "-" * len(head)]
    for name, c in [("all", summary["all"]), *summary["by_category"].items()]:
        if c["scenes"]:
            lines.append(f"{name:<14} {c['scenes']:>6} {c['right']:>6} {c['imprecise']:>9} "
                         f"{c['refused']:>7} {c['wrong']:>6}")
    light = summary.get("light_3d")
    if light and (light["elevations"] or light["heights"]):
        lines.append(f"the light in 3D, of the right answers: {light['elevations_within_2_deg']} "
                     f"of {light['elevations']} elevations within 2 deg, "
                     f"{light['heights_within_5_percent']} of {light['heights']} lamp heights "
                     "within 5%")
    z1, z2 = summary["within_1_sigma"], summary["within_2_sigma"]
    if z1 is not None:
        lines.append(f"right answers' errors within 1 sigma {100 * z1:.0f}%, "
                     f"within 2 sigma {100 * z2:.0f}%")
    return "\n".join(lines)
