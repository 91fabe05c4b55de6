"""Caustic throughput: the jitted JAX model against a plain numpy brute force, side by side.

The job, both ways: for M first-hit angles and bounces 1..N, the caustic point of every
bounce and whether light draws it (lit, 0 <= lambda <= chord). The numpy brute force
traces the rays at theta1 - eps, theta1 and theta1 + eps and intersects the two outer
lines of each bounce; single-threaded numpy, float64, vectorised over rays.

Prints points/s (float64, after warm-up, best of several runs) for circle, ellipse and
Fourier walls at 1, 3 and 6 bounces, and the ratio. "jax job" is that same job (the
caustic points and the drawn mask, what the numpy code computes); "jax all" is the whole
Caustic result (hits, directions, chords and lambdas as well). Run:

    python benchmarks/bench_caustic.py [--quick]
"""

import argparse
import os
import time

import equinox as eqx
import numpy as np

import caustic_fit as cf
from caustic_fit.optics.caustic import theta_grid

cf.configure()  # float64, one CPU device per core, the compile cache

import jax  # noqa: E402  (after caustic_fit, which sets x64)

FOURIER = dict(r0=10.0, c=[0.3, 0.15, -0.08], s=[0.1, -0.05, 0.04])


# --- the plain numpy brute force ---------------------------------------------------------

def np_support(kind, theta):
    """h and h' of the benchmark walls (centred, unrotated), by hand."""
    c, s = np.cos(theta), np.sin(theta)
    if kind == "circle":
        return 10.0 + 0 * theta, 0 * theta
    if kind == "ellipse":
        a, b = 10.0, 7.0
        h = np.sqrt((a * c) ** 2 + (b * s) ** 2)
        return h, (b * b - a * a) * c * s / h
    k = np.arange(2, 5)[:, None]
    cc, ss = np.array(FOURIER["c"])[:, None], np.array(FOURIER["s"])[:, None]
    kc, ks = np.cos(k * theta), np.sin(k * theta)
    return 10.0 + (cc * kc + ss * ks).sum(0), (k * (ss * kc - cc * ks)).sum(0)


def np_point(kind, theta):
    h, h1 = np_support(kind, theta)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([h * c - h1 * s, h * s + h1 * c], -1)


def np_exit(kind, p, u):
    """Exit point, outward normal and distance of rays p + s u (closed form or Newton)."""
    if kind in ("circle", "ellipse"):
        a, b = (10.0, 10.0) if kind == "circle" else (10.0, 7.0)
        inv = np.array([1 / a**2, 1 / b**2])
        A, B = (u * u * inv).sum(-1), (p * u * inv).sum(-1)
        C = (p * p * inv).sum(-1) - 1
        s = (-B + np.sqrt(np.maximum(B * B - A * C, 0))) / A
        x = p + s[:, None] * u
        grad = x * inv
        return x, grad / np.linalg.norm(grad, axis=-1, keepdims=True), s
    phi = np.arctan2(u[:, 1], u[:, 0])
    theta = phi.copy()
    for _ in range(30):  # Newton on det(x(theta) - p, u) over the half turn n . u > 0
        x = np_point(kind, theta)
        f = (x[:, 0] - p[:, 0]) * u[:, 1] - (x[:, 1] - p[:, 1]) * u[:, 0]
        x2 = np_point(kind, theta + 1e-7)
        f2 = (x2[:, 0] - p[:, 0]) * u[:, 1] - (x2[:, 1] - p[:, 1]) * u[:, 0]
        theta = np.clip(theta - f / ((f2 - f) / 1e-7), phi - np.pi / 2, phi + np.pi / 2)
    x = np_point(kind, theta)
    return x, np.stack([np.cos(theta), np.sin(theta)], -1), ((x - p) * u).sum(-1)


def np_trace(kind, source, theta1, bounces):
    x = np_point(kind, theta1)
    n = np.stack([np.cos(theta1), np.sin(theta1)], -1)
    d = x - source
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    lit = (d * n).sum(-1) > 0
    out = []
    for _ in range(bounces):
        r = d - 2 * (d * n).sum(-1, keepdims=True) * n
        x_next, n, chord = np_exit(kind, x, r)
        out.append((x, r, chord))
        x, d = x_next, r
    return lit, out


def np_caustic(kind, source, theta1, bounces, eps=1e-6):
    lit, mid = np_trace(kind, source, theta1, bounces)
    _, lo = np_trace(kind, source, theta1 - eps, bounces)
    _, hi = np_trace(kind, source, theta1 + eps, bounces)
    points, drawn = [], []
    for (x, r, chord), (x1, r1, _), (x2, r2, _) in zip(mid, lo, hi):
        # Intersect x1 + a r1 with x2 + b r2, measure along the middle ray.
        det = r1[:, 0] * r2[:, 1] - r1[:, 1] * r2[:, 0]
        dx = x2 - x1
        a = (dx[:, 0] * r2[:, 1] - dx[:, 1] * r2[:, 0]) / det
        e = x1 + a[:, None] * r1
        lam = ((e - x) * r).sum(-1)
        drawn.append(lit & np.isfinite(lam) & (lam >= 0) & (lam <= chord))
        points.append(x + lam[:, None] * r)
    return np.array(points), np.array(drawn)


# --- timing ------------------------------------------------------------------------------

@eqx.filter_jit
def job(wall, source, theta1, bounces):
    """The benchmark's job: the caustic points and the drawn mask (XLA drops the rest)."""
    result = cf.caustics(wall, source, theta1, bounces)
    return result.points, result.drawn


def best_rate(fn, points, repeats):
    fn()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return points / best


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller grids, fewer repeats")
    args = parser.parse_args()
    walls = {
        "circle": cf.Circle(10.0),
        "ellipse": cf.Ellipse(10.0, 7.0),
        "fourier": cf.Fourier(**FOURIER),
    }
    source = np.array([3.0, 1.5])
    src = cf.Source.point(*source)
    print(f"caustic throughput, float64, {os.cpu_count()} cores, jax {jax.__version__} "
          f"on {jax.devices()[0].platform}")
    print(f"{'wall':8} {'N':>2} {'jax job':>10} {'jax all':>10} {'numpy':>10} {'ratio':>7}"
          f" {'max |dE|/R':>11}   (points/s)")
    for name, wall in walls.items():
        for n in (1, 3, 6):
            m_jax = 2**16 if args.quick else (2**20 if name != "fourier" else 2**17)
            m_np = 2**14 if args.quick else 2**16
            th_jax = jax.numpy.asarray(theta_grid(m_jax))
            th_np = theta_grid(m_np)
            repeats = 3 if args.quick else 11
            jax_rate = best_rate(lambda: jax.block_until_ready(job(wall, src, th_jax, n)),  # noqa: B023
                                 m_jax * n, repeats)
            all_rate = best_rate(lambda: jax.block_until_ready(cf.caustics(wall, src, th_jax, n)),  # noqa: B023, E501
                                 m_jax * n, repeats)
            np_rate = best_rate(lambda: np_caustic(name, source, th_np, n), m_np * n,  # noqa: B023
                                1 if args.quick else 3)
            # (the lambdas above are called at once, inside this iteration: B023 does not apply)
            # The two must compute the same thing: compare on the numpy grid.
            got = cf.caustics(wall, src, th_np, n)
            want, drawn = np_caustic(name, source, th_np, n)
            both = np.asarray(got.drawn) & drawn
            err = np.abs(np.asarray(got.points)[both] - want[both]).max() / 10.0
            print(f"{name:8} {n:>2} {jax_rate:>10.3g} {all_rate:>10.3g} {np_rate:>10.3g} "
                  f"{jax_rate / np_rate:>6.1f}x {err:>11.1e}")


if __name__ == "__main__":
    main()
