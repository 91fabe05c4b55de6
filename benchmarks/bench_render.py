"""Benchmark: rays per second of the renderer's tracer against a plain numpy tracer.

Both trace the same scene (a lamp inside a circular cup, lower-hemisphere sampling, up to
N reflections, a bilinear splat into the image) in the same run, one after the other:

- numpy: the plain way, float64, one thread, in chunks of 2^18 rays (np.bincount splat);
- caustic-fit, 1 thread and 2 threads: render.trace_floor (jit-compiled JAX, float32).

It checks that both give the same flux per bounce order (within Monte Carlo noise), then
prints the rates of every wall and source kind, and the peak memory of a 10^8-ray render.

    .venv/bin/python benchmarks/bench_render.py [--rays 2e7] [--big 1e8]
"""

import argparse
import math
import resource
import time

import numpy as np

import caustic_fit
from caustic_fit import render

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

R, D, H, S, N = 40.0, 70.0, 30.0, (12.0, 6.0), 3
W = Hpx = 360
SCALE = 4.0


def scene(cavity=None, source=None, **kw):
    return render.parse_scene({
        "cavity": cavity or {"kind": "circle", "radius": R},
        "source": source or {"kind": "point", "x": S[0], "y": S[1], "height": H},
        "optics": {"reflectivity": 0.9, "bounces": N},
        "scene": {"wall_height": kw.get("D", D)},
        "camera": {"kind": "orthographic", "width": W, "height": Hpx, "px_per_mm": SCALE},
    })


def numpy_trace(rays, seed=0, chunk=1 << 18):
    """The plain tracer: returns (image (H, W), flux per order (N+1,))."""
    rng = np.random.default_rng(seed)
    image = np.zeros((Hpx + 2) * (W + 2))
    flux = np.zeros(N + 1)
    intensity = (S[0] ** 2 + S[1] ** 2 + H * H) ** 1.5 / H
    weight = intensity * 2 * np.pi / rays
    for start in range(0, rays, chunk):
        n = min(chunk, rays - start)
        cz = 1 - rng.random(n)  # cos of the angle from straight down, uniform: solid angle
        phi = 2 * np.pi * rng.random(n)
        sz = np.sqrt(1 - cz * cz)
        ux, uy = np.cos(phi), np.sin(phi)
        ell = H * sz / cz  # horizontal distance left to the floor
        px, py = np.full(n, S[0]), np.full(n, S[1])
        w = np.full(n, weight)
        for k in range(N + 1):
            b = px * ux + py * uy
            s = -b + np.sqrt(np.maximum(b * b - (px * px + py * py - R * R), 0))
            land = ell <= s
            x, y = px[land] + ell[land] * ux[land], py[land] + ell[land] * uy[land]
            wl = w[land]
            flux[k] += wl.sum()
            u = (W - 1) / 2 + SCALE * x
            v = (Hpx - 1) / 2 - SCALE * y
            i, j = np.floor(u), np.floor(v)
            fu, fv = u - i, v - j
            base = (j.astype(np.int64) + 1) * (W + 2) + i.astype(np.int64) + 1
            image += np.bincount(
                np.concatenate([base, base + 1, base + W + 2, base + W + 3]),
                np.concatenate([wl * (1 - fu) * (1 - fv), wl * fu * (1 - fv),
                                wl * (1 - fu) * fv, wl * fu * fv]),
                minlength=image.size)
            keep = ~land
            px, py = px[keep] + s[keep] * ux[keep], py[keep] + s[keep] * uy[keep]
            ux, uy, ell, w = ux[keep], uy[keep], ell[keep] - s[keep], w[keep] * 0.9
            nx, ny = px / R, py / R
            dn = 2 * (ux * nx + uy * ny)
            ux, uy = ux - dn * nx, uy - dn * ny
    return image.reshape(Hpx + 2, W + 2)[1:-1, 1:-1], flux


def ours(sc, rays, threads, seed=0):
    render.THREADS = threads
    try:
        render.trace_floor(sc, rays=render.CHUNK * threads, seed=seed + 1)  # compile
        image, flux, seconds = render.trace_floor(sc, rays=rays, seed=seed)
    finally:
        render.THREADS = 2
    return image, flux, seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=float, default=2e7)
    ap.add_argument("--big", type=float, default=1e8, help="rays of the memory check (0: skip)")
    args = ap.parse_args()
    rays = int(args.rays)

    sc = scene()
    t = time.perf_counter()
    img_np, flux_np = numpy_trace(rays)
    t_np = time.perf_counter() - t
    _, flux_1, t_1 = ours(sc, rays, 1)
    img_2, flux_2, t_2 = ours(sc, rays, 2)
    print(f"circle, lamp inside, {N} bounces, {rays:.3g} rays, {W} x {Hpx} px")
    print(f"{'tracer':<28}{'seconds':>9}{'Mrays/s':>10}{'vs numpy':>10}")
    for name, sec in (("numpy, plain, 1 thread", t_np), ("caustic-fit, 1 thread", t_1),
                      ("caustic-fit, 2 threads", t_2)):
        print(f"{name:<28}{sec:>9.2f}{rays / sec / 1e6:>10.2f}{t_np / sec:>9.1f}x")
    # the same physics: flux per order within Monte Carlo noise (binomial, 5 sigma)
    total = flux_np.sum() / 0.9 ** np.arange(N + 1)
    p = np.maximum(total / total.sum(), 1e-12)
    sigma = np.sqrt(p * (1 - p) * rays) / rays * total.sum() * 0.9 ** np.arange(N + 1)
    agree = np.all(np.abs(flux_2 - flux_np) < 5 * sigma * math.sqrt(2) + 1e-9)
    print("flux per order, numpy:      ", np.round(flux_np, 2))
    print("flux per order, caustic-fit:", np.round(flux_2, 2), "agree" if agree else "DISAGREE")
    inside = img_np > 0
    l1 = np.abs(img_2 - img_np)[inside].sum() / img_np.sum()
    print(f"image: relative L1 difference {l1:.3f} "
          f"(Monte Carlo noise of two independent renders)")

    print("\nother scenes, caustic-fit, 2 threads:")
    others = {
        "ellipse, lamp inside": scene({"kind": "ellipse", "a": 44.0, "b": 32.0, "angle_deg": 20.0}),
        "fourier, lamp inside": scene({"kind": "fourier", "r0": 40.0, "c2": 2.0, "s3": -1.0}),
        "circle, lamp outside": scene(source={"kind": "point", "x": -110.0, "y": 40.0,
                                              "height": 160.0}),
        "circle, sun": scene(source={"kind": "parallel", "from_deg": 200.0, "elevation_deg": 40.0},
                             D=45.0),
    }
    for name, s in others.items():
        _, _, sec = ours(s, rays, 2)
        print(f"  {name:<26}{rays / sec / 1e6:>8.2f} Mrays/s")

    if args.big:
        big = int(args.big)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        _, _, sec = render.trace_floor(sc, rays=big)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"\n{big:.3g} rays in {sec:.1f} s ({big / sec / 1e6:.2f} Mrays/s); peak memory "
              f"{after:.0f} MiB (it was {before:.0f} MiB before this render)")


if __name__ == "__main__":
    main()
