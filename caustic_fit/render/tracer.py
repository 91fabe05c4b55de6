"""Tracing photons: chunks of rays through the kernel, splatted into the camera's image.

Each chunk of ``CHUNK`` rays is one jit-compiled JAX kernel in float32 (``kernel``);
its photons are splatted bilinearly (a tent kernel of 1 px) into the image. A landing the
camera does not see (behind the near wall of an oblique view) keeps its flux but goes to
no pixel. Chunks run on ``THREADS`` threads with fixed chunk-to-thread assignment, so a
render is a pure function of (scene, rays, seed). Memory is bounded by the chunk size,
whatever the number of rays.
"""

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from caustic_fit.render.camera import Orthographic, Pinhole
from caustic_fit.render.kernel import F32, WallKernel, make_light, trace_chunk

__all__ = ["CHUNK", "THREADS", "trace_floor", "trace_photons"]

CHUNK = 1 << 18  # rays per kernel call: fits the caches, bounds the memory (~40 MB)
THREADS = 2  # fixed, so that the chunk-to-thread assignment (and the sums) never vary


@eqx.filter_jit
def _photons_kernel(kernel, light, key, n, valid, bounces):
    lx, ly, order, weight = trace_chunk(kernel, light, key, n, valid, bounces)
    wx, wy = kernel.to_world(lx, ly)
    return wx, wy, order, weight


@eqx.filter_jit
def _pixel_photons(kernel, light, camera, key, n, valid, bounces, refl):
    """Trace a chunk; returns the photons' pixels (u, v), order and weight (r^order in)."""
    lx, ly, order, weight = trace_chunk(kernel, light, key, n, valid, bounces)
    weight = weight * refl ** jnp.maximum(order, 0).astype(F32)
    u, v = _project_plane_f32(camera, *kernel.to_world(lx, ly))
    if isinstance(camera, Pinhole):
        # a landing the camera does not see (behind the near wall: its line of sight is
        # outside the footprint at the rim's height) goes to no pixel; it keeps its flux
        C = camera.center.astype(F32)
        t = light.D / C[2]
        cx, cy = kernel.to_local(C[0] + 0 * lx, C[1] + 0 * ly)
        mx, my = lx + t * (cx - lx), ly + t * (cy - ly)
        seen = kernel.inside(mx, my) if kernel.kind != "fourier" else kernel.gauge(mx, my) < 1
        u = jnp.where(seen, u, -10.0)
    return u, v, order, weight


@eqx.filter_jit
def _splat(camera, bounces, acc, flux, u, v, order, weight):
    """Add photons bilinearly to ``acc`` ((H+2) (W+2),) and their flux to ``flux`` (N+1,).

    A separate compilation from the tracer on purpose: fused into one, XLA re-runs the
    whole trace for every operand of the scatter (about ten times slower).
    """
    W, H = camera.width, camera.height
    ok = (order >= 0) & (u > -1) & (u < W) & (v > -1) & (v < H)
    i0, j0 = jnp.floor(u), jnp.floor(v)
    fu, fv = u - i0, v - j0
    # the accumulator has a margin of one pixel: pixel (i, j) is at [j + 1, i + 1]
    i = jnp.where(ok, i0.astype(jnp.int32) + 1, 0)
    j = jnp.where(ok, j0.astype(jnp.int32) + 1, 0)
    w = jnp.where(ok, weight, 0.0)
    base = j * (W + 2) + i
    idx = jnp.concatenate([base, base + 1, base + W + 2, base + W + 3])
    ws = jnp.concatenate([w * (1 - fu) * (1 - fv), w * fu * (1 - fv),
                          w * (1 - fu) * fv, w * fu * fv])
    acc = acc.at[idx].add(ws)
    # float64 totals: a float32 sum over a chunk would drift by ~1e-3
    flux = flux + jnp.zeros(bounces + 1).at[jnp.maximum(order, 0)].add(weight.astype(float))
    return acc, flux


def _project_plane_f32(camera, x, y):
    """Pixels (u, v) of floor points (x, y, 0) in float32 (the camera's ``project``, fused)."""
    if isinstance(camera, Orthographic):
        s = camera.scale.astype(F32)
        c, sn = jnp.cos(camera.rotation).astype(F32), jnp.sin(camera.rotation).astype(F32)
        u0, v0 = camera.center.astype(F32)
        return u0 + s * (c * x - sn * y), v0 - s * (sn * x + c * y)
    R = camera.rotation.astype(F32)
    C = camera.center.astype(F32)
    dx, dy, dz = x - C[0], y - C[1], -C[2]
    xc = [dx * R[0, i] + dy * R[1, i] + dz * R[2, i] for i in range(3)]
    a, b = xc[0] / xc[2], xc[1] / xc[2]
    r2 = a * a + b * b
    k = camera.k.astype(F32)
    f = camera.focal.astype(F32) * (1 + r2 * (k[0] + k[1] * r2))
    p = camera.principal.astype(F32)
    return p[0] + f * a, p[1] + f * b


def _key(seed, chunk):
    return jax.random.fold_in(jax.random.key(seed), chunk)


def trace_photons(scene, rays=None, seed=None):
    """Trace rays and return every landing on the floor inside the cup (for tests).

    Arguments:
        scene: a ``Scene``. rays, seed: override the scene's.

    Returns:
        dict of numpy arrays over the sampled rays: ``x``, ``y`` (mm, cavity frame),
        ``order`` (wall hits before landing, -1: did not land inside) and ``weight``
        (flux in E_ref * mm^2, the reflectivity included).
    """
    rays = scene.rays if rays is None else int(rays)
    seed = scene.seed if seed is None else int(seed)
    kernel = WallKernel.from_wall(scene.wall)
    light = make_light(scene, kernel, rays)
    out = {k: [] for k in ("x", "y", "order", "weight")}
    for c in range(-(-rays // CHUNK)):
        valid = min(CHUNK, rays - c * CHUNK)
        x, y, o, w = (np.asarray(a) for a in _photons_kernel(
            kernel, light, _key(seed, c), CHUNK, jnp.asarray(valid), scene.bounces))
        for k, a in zip(out, (x[:valid], y[:valid], o[:valid], w[:valid])):
            out[k].append(a)
    out = {k: np.concatenate(v) for k, v in out.items()}
    out["weight"] = out["weight"] * np.where(out["order"] >= 0,
                                             scene.reflectivity ** np.maximum(out["order"], 0), 0)
    return out


def trace_floor(scene, rays=None, seed=None, progress=False):
    """Trace the Monte Carlo part: the floor irradiance splatted into the image.

    Returns:
        (flux (H, W) float64, flux per bounce order (N+1,) float64, seconds): ``flux`` is
        the flux landing in each pixel (bilinear splat; landings the camera does not see
        left out) in E_ref * mm^2; ``flux / pixel area on the floor`` is the irradiance in
        units of E_ref. The flux per order counts every landing, seen or not.
    """
    rays = scene.rays if rays is None else int(rays)
    seed = scene.seed if seed is None else int(seed)
    cam = scene.camera
    kernel = WallKernel.from_wall(scene.wall)
    light = make_light(scene, kernel, rays)
    refl = jnp.asarray(scene.reflectivity, F32)
    chunks = -(-rays // CHUNK)
    lock = threading.Lock()
    done = [0]
    bar = _progress(chunks, progress)

    def work(worker):
        acc = jnp.zeros(((cam.height + 2) * (cam.width + 2),), F32)
        flux = jnp.zeros(scene.bounces + 1)
        totals = np.zeros(scene.bounces + 1)
        image = np.zeros((cam.height + 2) * (cam.width + 2))
        # float32 sums stay exact enough over a block of chunks; blocks add in float64
        for i, c in enumerate(range(worker, chunks, THREADS)):
            valid = jnp.asarray(min(CHUNK, rays - c * CHUNK))
            photons = _pixel_photons(kernel, light, cam, _key(seed, c), CHUNK, valid,
                                     scene.bounces, refl)
            acc, flux = _splat(cam, scene.bounces, acc, flux, *photons)
            if i % 16 == 15:
                image += np.asarray(acc)
                totals += np.asarray(flux)
                acc, flux = jnp.zeros_like(acc), jnp.zeros_like(flux)
            with lock:
                done[0] += 1
                bar(done[0])
        return image + np.asarray(acc), totals + np.asarray(flux)

    start = time.perf_counter()
    with ThreadPoolExecutor(THREADS) as pool:
        parts = list(pool.map(work, range(min(THREADS, chunks))))
    seconds = time.perf_counter() - start
    bar(None)
    image = sum(p[0] for p in parts).reshape(cam.height + 2, cam.width + 2)[1:-1, 1:-1]
    return image, sum(p[1] for p in parts), seconds


def _progress(total, enabled):
    """A callback drawing a rich progress bar (``None`` closes it); a no-op if disabled."""
    if not enabled:
        return lambda done: None
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    prog = Progress(TextColumn("rendering"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeRemainingColumn(), transient=True)
    task = prog.add_task("render", total=total)
    prog.start()

    def update(done):
        if done is None:
            prog.stop()
        else:
            prog.update(task, completed=done)

    return update
