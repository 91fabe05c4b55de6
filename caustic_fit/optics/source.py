"""Light sources: a point inside or outside the wall, or parallel light, as one family.

A source is a homogeneous point (X, Y, W) of the cavity plane: W > 0 is the point
(X, Y) / W, W = 0 is light that comes from the direction (X, Y) (the sun). The ray that
meets the wall at x travels along W x - (X, Y), which is continuous through W = 0, so a
fit can move a lamp out to infinity and back without a change of formula.

Seen from a wall with centre c and mean radius R, a source is reported as
``from_angle`` (the azimuth the light comes from, radians) and ``inverse_distance``
q = R / |S - c|: 0 for parallel light, 1 on a circular wall, > 1 further in. The fit is
well conditioned in (from_angle, q), badly in the distance itself.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from caustic_fit.optics.numerics import safe_arctan2, safe_div, safe_norm, unit

__all__ = ["Source"]


class Source(eqx.Module):
    """A homogeneous source point ``xyw`` = (X, Y, W) (see the module docstring)."""

    xyw: jax.Array

    def __init__(self, xyw):
        self.xyw = jnp.asarray(xyw, dtype=float)

    @classmethod
    def point(cls, x, y):
        """A point source at (x, y), length units, anywhere but on the wall."""
        return cls(jnp.stack([jnp.asarray(x, float), jnp.asarray(y, float), jnp.ones(())]))

    @classmethod
    def parallel(cls, from_angle):
        """Parallel light coming from azimuth ``from_angle`` (radians)."""
        return cls(jnp.concatenate([unit(jnp.asarray(from_angle, float)), jnp.zeros(1)]))

    @classmethod
    def polar(cls, from_angle, inverse_distance, wall):
        """The source at azimuth ``from_angle`` and R / |S - c| = ``inverse_distance``.

        Continuous in both numbers, parallel light included (inverse_distance = 0):
        with W = q / R the homogeneous point is (W c + (cos, sin), W).
        """
        w = jnp.asarray(inverse_distance, float) / wall.mean_radius()
        xy = w * wall.pose.center + unit(jnp.asarray(from_angle, float))
        return cls(jnp.concatenate([xy, w[None]]))

    @property
    def is_parallel(self):
        return self.xyw[2] == 0

    @property
    def position(self):
        """(x, y) of a point source; meaningless (finite) for parallel light."""
        return safe_div(self.xyw[:2], self.xyw[2])

    def incident(self, x):
        """Direction (not unit) in which light arrives at the wall points ``x`` (..., 2)."""
        return self.xyw[2] * x - self.xyw[:2]

    def inverse_vergence(self, x):
        """1 / (distance from the source to ``x``): 0 for parallel light."""
        return safe_div(self.xyw[2], safe_norm(self.incident(x)))

    def _offset(self, wall):
        return self.xyw[:2] - self.xyw[2] * wall.pose.center

    def from_angle(self, wall):
        """Azimuth (radians) the light comes from, seen from the wall's centre."""
        v = self._offset(wall) * jnp.where(self.xyw[2] < 0, -1.0, 1.0)
        return safe_arctan2(v[1], v[0])

    def inverse_distance(self, wall):
        """R / |S - c|, with R the wall's mean radius: 0 for parallel light, inf at c."""
        return safe_div(
            wall.mean_radius() * jnp.abs(self.xyw[2]), safe_norm(self._offset(wall)), jnp.inf
        )
