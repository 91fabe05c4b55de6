"""Small numerical pieces shared by the model: plane vectors and singularity-safe ops.

Each safe op uses the double-where trick: the unsafe argument is replaced *before* the
singular operation as well as after it, so that neither the value nor the gradient of
the branch that is thrown away can be NaN or infinite (a plain ``where`` still
back-propagates ``0 * inf = nan`` from the discarded branch).
"""

import jax
import jax.numpy as jnp

__all__ = ["cross", "dot", "perp", "safe_arctan2", "safe_div", "safe_norm", "safe_normalize",
           "safe_sqrt", "unit"]


def unit(angle):
    """Unit vector (cos, sin) of ``angle`` (radians); shape ``angle.shape + (2,)``.

    The barrier makes XLA compute the cos and sin once and keep them: left to itself,
    XLA's CPU backend recomputes them inside every fused loop that reads them.
    """
    return jax.lax.optimization_barrier(jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1))


def perp(v):
    """``v`` turned a quarter turn counter-clockwise: (x, y) -> (-y, x)."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def cross(a, b):
    """The 2D determinant det(a, b) = a_x b_y - a_y b_x, over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def dot(a, b):
    """Dot product over the last axis."""
    return jnp.sum(a * b, axis=-1)


def safe_sqrt(x):
    """sqrt(x) for x > 0, else 0, with a finite gradient everywhere."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_div(a, b, fill=0.0):
    """a / b where b != 0, else ``fill``, with a finite gradient everywhere."""
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), fill)


def safe_arctan2(y, x):
    """arctan2(y, x), 0 at the origin, with a finite gradient everywhere."""
    ok = (x != 0) | (y != 0)
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(v):
    """Euclidean norm over the last axis, with a finite gradient at zero."""
    return safe_sqrt(dot(v, v))


def safe_normalize(v, fallback):
    """``v / |v|`` where ``v`` is not zero, else ``fallback``; also returns ``|v| > 0``."""
    norm = safe_norm(v)
    ok = norm > 0
    return jnp.where(ok[..., None], v / jnp.where(ok, norm, 1.0)[..., None], fallback), ok
