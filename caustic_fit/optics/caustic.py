"""Caustics: bounce tracing, the envelope of each bounce, what light draws, intensities.

Rays are parametrised by theta1, the normal angle at the first wall hit. After k
reflections a ray is the line X_k + lambda r_k (r_k unit, lambda a length), and the
caustic of bounce k is the envelope of that family (ERRATA E1, E2, E5):

    lambda_k = -det(dX_k/dtheta1, r_k) / det(dr_k/dtheta1, r_k),

with both derivatives taken by forward-mode autodiff of the whole trace. Independently,
the same point is the tangential focus of the reflected pencil (Coddington's equation),

    1/s + 1/s' = 2 / (rho cos i),    s_{k+1} = L_k - s'_k,

which needs no derivative of the trace at all. ``method`` picks one; the tests hold them
to each other and to a brute-force envelope.

A caustic point is *drawn* (light really lies on it) when the first hit is lit (the ray
arrives at the wall from inside: n . d > 0, which for a lamp outside the wall selects the
far crossing, the light having passed over the rim), it is finite, and it lies on the
segment the ray actually travels: 0 <= lambda <= L_k, the chord to the next hit.
Points that are not drawn are masked and replaced by their (finite) wall hit, so that no
output is ever NaN and every gradient is finite.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from caustic_fit.optics.numerics import cross, dot, safe_div, safe_normalize, unit

__all__ = ["CHUNK", "MAX_BOUNCES", "MAX_SAMPLES", "METHODS", "Caustic", "caustics",
           "drawn_segments", "theta_grid"]

METHODS = ("autodiff", "coddington")
# Size limits of the command line and the pipeline settings (the Python API takes any
# size): 10^6 samples of 50 bounces already hold gigabytes of float64 rays.
MAX_SAMPLES = 1_000_000
MAX_BOUNCES = 50


class Caustic(eqx.Module):
    """The caustic points of bounces 1..N on a grid of first-hit angles.

    Attributes:
        theta1: (M,) first-hit normal angles, radians.
        points: (N, M, 2) caustic points in the cavity frame (the wall hit where not drawn).
        lam: (N, M) distance from the wall hit to the caustic point along the unit ray
            (0 where not finite).
        hits: (N, M, 2) wall hit X_k from which bounce k's ray leaves.
        directions: (N, M, 2) unit direction r_k of the ray leaving X_k.
        chord: (N, M) distance L_k from X_k to the next wall hit.
        drawn: (N, M) bool, whether light draws the point (see the module docstring).
        lit: (M,) bool, whether the source lights the first hit at all.
        intensity: (N,) weight r^k of bounce k, with r the reflectivity.
    """

    theta1: Float[Array, " M"]
    points: Float[Array, "N M 2"]
    lam: Float[Array, "N M"]
    hits: Float[Array, "N M 2"]
    directions: Float[Array, "N M 2"]
    chord: Float[Array, "N M"]
    drawn: Bool[Array, "N M"]
    lit: Bool[Array, " M"]
    intensity: Float[Array, " N"]

    @property
    def bounces(self) -> int:
        return self.points.shape[0]


def theta_grid(samples: int) -> Float[np.ndarray, " M"]:
    """The first-hit grid -pi + 2 pi j / M, j = 0..M-1 (M = ``samples``)."""
    return -np.pi + 2 * np.pi * np.arange(samples) / samples


def _trace(wall, source, theta1, bounces):
    """Trace the rays of first-hit angles ``theta1`` (M,) through ``bounces`` hits.

    Returns (X, n, r, chord), each stacked over bounces first: hits (N, M, 2), outward
    normals there (N, M, 2), unit outgoing directions (N, M, 2), chords (N, M); and
    ``lit`` (M,) and the unit incident direction (M, 2) at the first hit.
    """
    x1 = wall.point(theta1)
    n1 = unit(theta1)
    # A source exactly at x1 gives no direction; -n1 is a finite stand-in, masked below.
    d, has_direction = safe_normalize(source.incident(x1), -n1)
    arrives_from_inside = dot(n1, d) > 0
    lit = has_direction & arrives_from_inside
    # Unlit rays are traced backwards (a real interior trace) so they stay finite.
    d = jnp.where(arrives_from_inside[..., None], d, -d)

    def bounce(carry, _):
        x, n, u = carry
        r = u - 2 * dot(u, n)[..., None] * n
        x_next, n_next, chord = wall.exit_hit(x, r, n)
        return (x_next, n_next, r), (x, n, r, chord)

    _, (x, n, r, chord) = jax.lax.scan(
        bounce, (x1, n1, d), None, length=bounces, unroll=True
    )
    return (x, n, r, chord), (lit, d)


def _lambda_autodiff(wall, source, theta1, bounces):
    trace = functools.partial(_trace, wall, source, bounces=bounces)
    ((x, n, r, chord), (lit, _)), ((dx, _, dr, _), _) = jax.jvp(
        trace, (theta1,), (jnp.ones_like(theta1),)
    )
    denominator = cross(dr, r)
    lam = safe_div(-cross(dx, r), denominator)
    return lam, denominator != 0, (x, r, chord), lit


def _lambda_coddington(wall, source, theta1, bounces):
    (x, n, r, chord), (lit, _) = _trace(wall, source, theta1, bounces)
    # cos i > 0: the outgoing ray points inwards, against the outward normal.
    focal = safe_div(2.0, wall.curvature_radius_at(n) * -dot(n, r))

    def focus(vergence, per_bounce):
        focal, chord = per_bounce
        w = focal - vergence  # 1 / s'
        lam = safe_div(1.0, w)
        # The focus acts as the next bounce's source, at distance L - s' before it.
        next_vergence = safe_div(w, chord * w - 1.0)
        ok = (w != 0) & (chord * w != 1.0)
        return next_vergence, (lam, ok)

    vergence = source.inverse_vergence(x[0])
    _, (lam, ok) = jax.lax.scan(focus, vergence, (focal, chord))
    # Once a focus sits exactly on a wall hit, later bounces have no finite source.
    ok = jnp.cumprod(ok, axis=0).astype(bool)
    return lam, ok, (x, r, chord), lit


# Rays are traced in chunks of this many: every intermediate of a chunk stays in cache.
# XLA on the CPU writes each of its fused loops out to memory, so on large arrays the
# work is memory-bound (benchmarks/bench_caustic.py prints the throughput).
CHUNK = 1024


@eqx.filter_jit
def caustics(wall: eqx.Module, source: eqx.Module, theta1: Float[ArrayLike, " M"], bounces: int,
             reflectivity: float = 1.0, method: str = "autodiff") -> Caustic:
    """Caustic points of bounces 1..``bounces`` for the rays of first-hit angles ``theta1``.

    Arguments:
        wall: a wall of ``caustic_fit.optics.wall`` (Circle, Ellipse, Fourier).
        source: a ``caustic_fit.optics.source.Source``.
        theta1: (M,) first-hit normal angles, radians (``theta_grid(M)`` for the full turn).
        bounces: number of reflections N >= 1 (a Python int; one compilation per value).
        reflectivity: r, the fraction of power kept at each reflection.
        method: "autodiff" (the envelope condition with forward-mode derivatives) or
            "coddington" (the tangential focus recursion).

    Returns:
        A ``Caustic``. Nothing in it is NaN: points light does not draw are masked in
        ``drawn`` and hold their wall hit.

    Raises:
        ValueError: an unknown method, or bounces that is not an integer >= 1.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if isinstance(bounces, bool) or not isinstance(bounces, int) or bounces < 1:
        raise ValueError(f"bounces must be an integer >= 1, got {bounces!r}")
    theta1 = jnp.asarray(theta1, dtype=float)
    if theta1.ndim != 1:
        raise ValueError(f"theta1 must be one-dimensional, got shape {theta1.shape}")
    rays = functools.partial(_rays, wall, source, bounces=bounces, method=method)
    m = theta1.shape[0]
    devices = _ray_devices(m)
    if m <= CHUNK:
        parts = rays(theta1)
    else:
        per = CHUNK * len(devices)
        padded = jnp.concatenate([theta1, jnp.full((-m) % per, theta1[-1])])
        chunks = _map_chunks(rays, padded.reshape(-1, CHUNK), devices)
        # (chunks, N, CHUNK, ...) -> (N, M, ...); lit has no bounce axis.
        parts = [
            jnp.moveaxis(a, 0, 1).reshape(a.shape[1], -1, *a.shape[3:])[:, :m] for a in chunks[:-1]
        ] + [chunks[-1].reshape(-1)[:m]]
    points, lam, x, r, chord, drawn, lit = parts
    intensity = jnp.asarray(reflectivity, dtype=float) ** jnp.arange(1, bounces + 1)
    return Caustic(theta1, points, lam, x, r, chord, drawn, lit, intensity)


def _ray_devices(m):
    """The CPU devices to share ``m`` rays over: all of them for a large batch, else one.

    caustic_fit asks JAX for one CPU device per core at import; a batch is split only if
    each device gets at least four chunks. Accelerators run the batch on one device.
    """
    devices = jax.devices()
    if devices[0].platform != "cpu" or m < 4 * CHUNK * len(devices):
        return devices[:1]
    return devices


def _map_chunks(fn, chunks, devices):
    """``lax.map(fn, chunks)``, with the chunks shared out over ``devices``."""
    if len(devices) == 1:
        return jax.lax.map(fn, chunks)
    mesh = jax.sharding.Mesh(np.array(devices), ("rays",))
    spec = jax.sharding.PartitionSpec("rays")
    return jax.shard_map(lambda c: jax.lax.map(fn, c), mesh=mesh, in_specs=spec,
                         out_specs=spec)(chunks)


def _rays(wall, source, theta1, bounces, method):
    """The per-ray work of ``caustics`` on one chunk of first-hit angles."""
    solve = _lambda_autodiff if method == "autodiff" else _lambda_coddington
    lam, ok, (x, r, chord), lit = solve(wall, source, theta1, bounces)
    finite = jnp.isfinite(lam) & jnp.all(jnp.isfinite(x), axis=-1) & jnp.isfinite(chord)
    drawn = lit & ok & finite & (lam >= 0) & (lam <= chord)
    lam = jnp.where(finite & ok, lam, 0.0)
    points = jnp.where(drawn[..., None], x + lam[..., None] * r, x)
    return points, lam, x, r, chord, drawn, lit


def drawn_segments(result: Caustic, periodic: bool = True) -> list[list[tuple]]:
    """Split each bounce's drawn points into runs of consecutive grid points.

    Arguments:
        result: a ``Caustic``.
        periodic: whether ``theta1`` covers the full turn, so that a run through the
            last grid point goes on at the first.

    Returns:
        For each bounce, a list of (theta1 (m,), points (m, 2)) numpy arrays.
    """
    theta1 = np.asarray(result.theta1)
    points = np.asarray(result.points)
    drawn = np.asarray(result.drawn)
    out = []
    for k in range(drawn.shape[0]):
        runs = _runs(drawn[k], periodic)
        out.append([(theta1[idx], points[k, idx]) for idx in runs])
    return out


def _runs(mask, periodic):
    """Index arrays of the runs of True in ``mask``, joined across the end if periodic."""
    m = mask.size
    if mask.all():
        return [np.arange(m)]
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    runs = [np.arange(a, b) for a, b in zip(starts, stops)]
    if periodic and len(runs) > 1 and mask[0] and mask[-1]:
        runs = [np.concatenate([runs[-1], runs[0]])] + runs[1:-1]
    return runs
