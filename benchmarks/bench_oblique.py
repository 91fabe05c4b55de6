"""Benchmark: oblique views estimated with and without their camera file.

Round cups (R = 40 mm, a wall 0.6-1.5 R deep, a 2 mm rim band) seen by a pinhole camera
(800 x 800 px, f = 900 px) at a tilt of 10, 20, 30 and 40 deg, its principal point at the
image centre or 5% of the width off it (a cropped photo), lit by a lamp inside, a lamp
outside or the sun (azimuth, distance and height drawn from a seeded generator). Each
render is estimated twice: with its camera (``Camera`` from the render's intrinsics) and
without, when the focal length is read off the floor and the wall's top
(``photo.focal``, ``photo.uncalibrated``) with a phone's prior.

For each: the plane map's largest error over the floor (``truth.map_error``, px), the
focal length found (px, sigma, origin), the status (``population.judge``) and the
errors: a lamp inside in px; otherwise the azimuth (deg) and inverse_distance, each also
in its sigmas. The summary gives, by tilt and principal point, the share within the
bounds of issue 16 (lamp inside 2 px, azimuth 1 deg; at 10 deg 3 px and 2 deg) and the
share of errors within 2 sigmas.

Usage: python benchmarks/bench_oblique.py [--per-cell 3] [--seed 16] [--rays 8000000]
       [--pipeline light-3d] [--lights "lamp inside"] [--tilts 20 30]
(--lights and --tilts pick cells; the scenes drawn are the same, as every cell is drawn.)
"""

import argparse
import collections
import math

import numpy as np

import caustic_fit
from caustic_fit.pipeline.population import R, camera_of, judge, light_error
from caustic_fit.pipeline.roundtrip import estimated, rendered_photo, truth_of
from caustic_fit.pipeline.settings import load_settings
from caustic_fit.render import parse_scene
from caustic_fit.truth import map_error

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

TILTS = (10.0, 20.0, 30.0, 40.0)
OFFSETS = (0.0, 0.05)  # principal point off the centre, share of the width
LIGHTS = ("lamp inside", "lamp outside", "sun")


def bounds(tilt):
    """(lamp px, azimuth deg) of issue 16's acceptance at this tilt."""
    return (3.0, 2.0) if tilt < 15 else (2.0, 1.0)


def scene_tables(rng, tilt, offset, light):
    depth = rng.uniform(0.6, 1.5) * R
    az = rng.uniform(-180, 180)
    t = math.radians(az)
    if light == "sun":
        source = {"kind": "parallel", "from_deg": az, "elevation_deg": rng.uniform(45, 75)}
    elif light == "lamp inside":
        d, h = rng.uniform(0.2, 0.7) * R, rng.uniform(1.5, 3.0) * R
        source = {"kind": "point", "x": d * math.cos(t), "y": d * math.sin(t), "height": h}
    else:
        d, h = rng.uniform(1.5, 3.0) * R, depth + rng.uniform(1.0, 2.0) * R
        source = {"kind": "point", "x": d * math.cos(t), "y": d * math.sin(t), "height": h}
    return {
        "cavity": {"kind": "circle", "radius": R}, "source": source,
        "optics": {"reflectivity": 0.85, "bounces": 2}, "scene": {"wall_height": depth},
        "camera": {"kind": "pinhole", "width": 800, "height": 800, "focal_px": 900.0,
                   # the default azimuth: a circle's map has cavity x along the image
                   # rows, as the scene's x is in this view (the light's azimuth varies)
                   "distance": 4.5 * R + depth, "tilt_deg": tilt,
                   "principal_px": [399.5 + offset * 800, 399.5]},
        "sensor": {"psf_sigma_px": 1.2, "read_noise": 0.01, "exposure": 0.4},
        "extras": {"floor_albedo": 0.3, "table_albedo": 0.4, "rim_width_mm": 2.0},
    }


def errors_text(status, err, z, inside):
    if status == "refused" or not err:
        return f"{status:<9} {'':>16}"
    if inside:
        return f"{status:<9} {err['position_px']:>6.2f} px {max(abs(z['x']), abs(z['y'])):>4.1f}s"
    return (f"{status:<9} {err['from_deg']:>+6.2f} dg {abs(z['from_deg']):>4.1f}s "
            f"q{err['inverse_distance']:+.3f}")


def within(err, z, inside, tilt):
    """(inside the bounds, within 2 sigmas) of one estimate, None where refused."""
    if not err or "kind" in err:
        return None
    px, deg = bounds(tilt)
    if inside:
        return err["position_px"] <= px, max(abs(z["x"]), abs(z["y"])) <= 2
    return abs(err["from_deg"]) <= deg, abs(z["from_deg"]) <= 2


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-cell", type=int, default=1, help="scenes per tilt, offset, light")
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--rays", type=int, default=8_000_000)
    ap.add_argument("--pipeline", default=None, help="pipeline settings override (light-3d)")
    ap.add_argument("--lights", nargs="*", default=LIGHTS, choices=LIGHTS)
    ap.add_argument("--tilts", nargs="*", type=float, default=TILTS)
    args = ap.parse_args()
    settings = load_settings("estimate-source", args.pipeline)
    rng = np.random.default_rng(args.seed)
    tally = collections.defaultdict(lambda: collections.defaultdict(list))
    heights = []  # the light's height or elevation where the light's 3D window told it
    print(f"{'scene':<30} {'with camera':<26} {'map':>5} | {'without':<26} {'map':>5} "
          f"{'focal px':>14}  origin")
    for tilt in TILTS:
        for offset in OFFSETS:
            for light in LIGHTS:
                for k in range(args.per_cell):
                    tables = scene_tables(rng, tilt, offset, light)
                    tables["render"] = {"rays": args.rays, "seed": int(rng.integers(2**31))}
                    scene = parse_scene(tables)
                    camera = camera_of(scene)
                    name = f"t{tilt:.0f}-pp{offset * 100:.0f}-{light.replace(' ', '_')}-{k}"
                    if light not in args.lights or tilt not in args.tilts:
                        continue
                    inside = light == "lamp inside"
                    out = [f"{name:<30}"]
                    # one render for both: the camera has no distortion to undo
                    lum, seed = rendered_photo(scene)
                    for cam, key in ((camera, "camera"), (None, "none")):
                        row, pf = estimated({"scene": name, "seed": seed,
                                             "truth": truth_of(scene)}, lum, scene,
                                            settings, keep=True, name=name, camera=cam)
                        status, err, z = judge(row, inside)
                        mp = f"{map_error(pf.plane_map, scene):>5.2f}" if pf else f"{'':>5}"
                        out.append(f"{errors_text(status, err, z, inside):<26} {mp}")
                        le = light_error(row) if status != "refused" else None
                        if le and "height_error" in le:
                            heights.append(f"{name} {key}: lamp height {le['height_error']:+.1%}"
                                           f" +- {le['height_sigma']:.1%}")
                        elif le and "elevation_error_deg" in le:
                            heights.append(f"{name} {key}: sun elevation "
                                           f"{le['elevation_error_deg']:+.2f} +- "
                                           f"{le['elevation_sigma_deg']:.2f} deg")
                        if key == "none":
                            view = pf.doc["view"] if pf else None
                            fo = view and view["focal"]
                            out.append(f"{fo['focal_px']:>7.0f} +-{fo['sigma_px']:>4.0f}  "
                                       f"{fo['origin']}" if fo else
                                       "affine (no focal length found)" if pf else
                                       (row.get("error") or "")[:60])
                        tally[(tilt, offset, key)][status].append(within(err, z, inside, tilt))
                    print(out[0], out[1], "|", *out[2:], flush=True)
    print("\nBy tilt and principal point: right / imprecise / refused / wrong; within issue "
          "16's bounds; errors within 2 sigma (of those not refused)")
    for (tilt, offset, key), by in sorted(tally.items()):
        marks = [m for v in by.values() for m in v if m is not None]
        n = sum(len(v) for v in by.values())
        inb = sum(m[0] for m in marks)
        two = sum(m[1] for m in marks)
        print(f"tilt {tilt:>4.0f}  pp +{offset * 100:.0f}%  {key:<6}  "
              f"{len(by['right'])}/{len(by['imprecise'])}/{len(by['refused'])}/"
              f"{len(by['wrong'])} of {n};  in bounds {inb}/{n};  2 sigma {two}/{len(marks)}")
    if heights:
        print("\nThe light's 3D report against the truth (issue 13: lamp height within 5%, "
              "elevation within 2 deg):")
        print("\n".join(heights))


if __name__ == "__main__":
    main()
