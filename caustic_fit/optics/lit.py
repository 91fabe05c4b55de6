"""Which part of each bounce's caustic the light really draws on the plane: the 3D window.

The wall is vertical, so a 3D ray projects onto one 2D ray of ``caustic_fit.optics.caustic``
and keeps its slope through every reflection; only where along that 2D path it meets the
plane is 3D. Measure the 2D path length ``t`` from where the light enters the cavity
(over the rim, for a lamp outside or the sun; from the lamp itself, inside). With a rim
at height W above the plane:

- the sun at elevation e: the rays that just clear the rim land at t = W / tan e, those
  that hit the first wall point x1 at the rim land at W / tan e + c, c the 2D chord from
  the entry to x1. The lit window is t in [W / tan e, W / tan e + c].
- a lamp at height H, 2D distances d_e to the entry (0 inside) and c0 to x1: the ray
  landing at 2D distance tau from the lamp has slope H / tau; it must clear the rim at
  the entry, H (1 - d_e / tau) >= W, and meet the wall at x1 below it,
  H (1 - c0 / tau) <= W, so tau in [kappa d_e, kappa c0] with kappa = H / (H - W).

One number covers every light, continuously through parallel light: the *shadow* p with
kappa = 1 + p q (q the inverse distance R / |S - c|), so that the window is

    t in [p q d_e, c + p q c0],

p R = W / tan e for the sun, p = W / (q (H - W)) for a lamp (p = inf for a lamp inside
at or below the rim: nothing clips). q d_e and q c0 are computed from the homogeneous
source without ever forming a distance to a point at infinity.
"""

__all__ = ["Window", "height_of", "lit_weight", "shadow_of", "window", "window_edges"]

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from caustic_fit.optics.numerics import dot, safe_div, safe_norm, unit


class Window(eqx.Module):
    """The 2D path lengths of the caustic points and the two ends of the lit window.

    Attributes:
        path: (N, M) t of bounce k's caustic point along ray j, from the entry (or the
            lamp inside), length units.
        start: (M,) q d_e: the window opens at p * start.
        chord: (M,) c: the 2D path from the entry (or the lamp) to the first wall hit.
        reach: (M,) q c0: the window closes at chord + p * reach.
    """

    path: Float[Array, "N M"]
    start: Float[Array, " M"]
    chord: Float[Array, " M"]
    reach: Float[Array, " M"]

    def bounds(self, shadow):
        """(lo, hi) (M,) of the window for the shadow p (a scalar, inf allowed)."""
        p = jnp.asarray(shadow, float)
        # p * 0 is 0 for p = inf: a lamp inside has no entry (start 0) at any p.
        lo = jnp.where(self.start > 0, p * self.start, 0.0)
        hi = self.chord + p * self.reach
        return lo, hi


def window(wall, source, caustic) -> Window:
    """The lit window of a ``Caustic`` of ``wall`` lit by ``source`` (see the module).

    Arguments:
        wall, source: as given to ``caustic_fit.optics.caustic.caustics``.
        caustic: its ``Caustic`` (any number of bounces).

    Returns:
        A ``Window``; finite everywhere (rays the source does not light get finite
        stand-ins, as in the caustic itself).
    """
    x1, r1 = caustic.hits[0], caustic.directions[0]
    # The incident direction at x1 is the first outgoing one reflected back.
    n1 = unit(caustic.theta1)
    d = r1 - 2 * dot(r1, n1)[..., None] * n1
    a = safe_norm(source.incident(x1))
    w = jnp.abs(source.xyw[2])
    # |S - c| in homogeneous form, |(X, Y) - W c|: finite for parallel light too.
    offset = safe_norm(source.xyw[:2] - source.xyw[2] * wall.pose.center)
    # Back along the ray from x1 to the wall's other crossing: the entry for a light
    # outside; past the lamp for a lamp inside (then the lamp lies within the chord).
    _, _, back = wall.exit_hit(x1, -d)
    inside = w * back > a
    radius = wall.mean_radius()
    c0 = safe_div(a, w, jnp.inf)  # the lamp's 2D distance to x1 (inf for the sun)
    chord = jnp.where(inside, c0, back)
    reach = safe_div(radius * a, offset)
    start = jnp.where(inside, 0.0, safe_div(radius * jnp.maximum(a - w * back, 0.0), offset))
    before = jnp.cumsum(caustic.chord, axis=0) - caustic.chord
    path = chord[None] + before + caustic.lam
    return Window(path, start, chord, reach)


def lit_weight(win: Window, shadow, width, margin=0.0) -> Float[Array, "N M"]:
    """A smooth 0..1 weight of the caustic points that the light draws on the plane.

    Arguments:
        win: the ``Window``. shadow: p (scalar; inf: no clipping of a lamp inside).
        width: the soft edge, length units (> 0): a logistic step of this scale at
            each end of the window, so the weight is differentiable in p and in every
            parameter of the path.
        margin: how far (length units of path) each end is moved outwards.

    Returns:
        (N, M) weights in [0, 1].
    """
    lo, hi = win.bounds(shadow)
    hi = jnp.where(jnp.isfinite(hi), hi, jnp.finfo(float).max)
    rise = jax.nn.sigmoid((win.path - lo[None] + margin) / width)
    fall = jax.nn.sigmoid((hi[None] + margin - win.path) / width)
    return rise * fall


def window_edges(caustic, win: Window, shadow):
    """Where each bounce's light starts and stops landing on the plane: the window's ends.

    The rays of one 2D path land on bounce k's segment (from the wall hit X_k along r_k)
    over the part of the window that segment spans; where an end of the window falls
    inside the segment, the light of that order ends there in a sharp edge on the plane
    (the rim's shadow in that order's light). Near the order's caustic the rays crowd
    together and the edge is as bright as a caustic is: a photo shows it as a ridge.

    Arguments:
        caustic: the ``Caustic`` the ``Window`` ``win`` was made of. shadow: p (scalar).

    Returns:
        (points (2, N, M, 2), ok (2, N, M), along (2, N, M)): the edges where the window
        closes (index 0) and where it opens (index 1; a lamp inside has none), cavity
        frame; ``ok`` where the end lies strictly inside the segment of a ray the source
        lights; ``along`` the edge's distance from X_k along the segment (0 where not
        ``ok``), to set beside the caustic point's ``caustic.lam``.
    """
    lo, hi = win.bounds(shadow)
    before = jnp.cumsum(caustic.chord, axis=0) - caustic.chord
    entry = win.chord[None] + before  # the path at X_k, where segment k starts
    ends = jnp.stack([hi, lo])[:, None, :]  # (2, 1, M)
    s = ends - entry[None]
    ok = ((s > 0) & (s < caustic.chord[None]) & jnp.isfinite(s) & caustic.lit[None, None]
          & jnp.stack([jnp.ones_like(win.start, bool), win.start > 0])[:, None, :])
    s = jnp.where(ok, s, 0.0)
    return caustic.hits[None] + s[..., None] * caustic.directions[None], ok, s


def shadow_of(inverse_distance, radius, wall_height, height=None, elevation=None):
    """The shadow p of a light in 3D (numpy, for truth and reports).

    Arguments:
        inverse_distance: q of the light. radius: the wall's mean radius R.
        wall_height: W, the rim above the plane. height: a lamp's H (or None).
        elevation: the sun's elevation, radians (or None).

    Returns:
        p: W / (R tan e) for the sun, W / (q (H - W)) for a lamp, inf for a lamp at or
        below the rim.
    """
    if elevation is not None:
        return float(wall_height / (radius * np.tan(elevation)))
    if height <= wall_height:
        return float("inf")
    return float(wall_height / (inverse_distance * (height - wall_height)))


def height_of(shadow, inverse_distance, radius, wall_height):
    """Inverse of ``shadow_of``: (lamp height H or None, sun elevation radians or None)."""
    if inverse_distance <= 0:
        return None, float(np.arctan2(wall_height, radius * shadow))
    if not np.isfinite(shadow):
        return None, None
    return float(wall_height * (1 + 1 / (inverse_distance * shadow))), None
