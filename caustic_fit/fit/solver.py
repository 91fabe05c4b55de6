"""The solver pieces that the source fit and the wall fit share.

One Levenberg-Marquardt solve (optimistix, ``throw=False``; the result is checked by
``verdict``), the cost, the covariance s^2 (J^T J)^-1 of a set of data rows, and taking
one member of a batched pytree.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

__all__ = ["covariance_sigma", "lm_solve", "take", "total_cost", "verdict"]


@eqx.filter_jit
def total_cost(y, problem, fn):
    return jnp.sum(fn(y, problem) ** 2)


@eqx.filter_jit
def lm_solve(y0, problem, fn, rtol, atol, max_steps):
    """One Levenberg-Marquardt solve; compiled once per problem shape and reused."""
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(fn, solver, y0, problem, max_steps=max_steps, throw=False)
    cost = jnp.sum(fn(sol.value, problem) ** 2)
    return sol.value, sol.result, cost, sol.stats["num_steps"]


@eqx.filter_jit
def covariance_sigma(params, problem, rows, points, jacobian=False):
    """Standard deviations (a pytree like ``params``; 0 where held) from the covariance
    s^2 (J^T J)^-1 of the data rows, s^2 the robust residual variance over ``points``
    data points less the free parameters; and the covariance itself, in the order of
    ``jax.flatten_util.ravel_pytree(params)`` (and, with ``jacobian``, J itself)."""
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    jac = jax.jacfwd(lambda v: rows(unravel(v), problem))(flat)
    r = rows(params, problem)
    free = jnp.sum(jnp.any(jac != 0, axis=0))
    s2 = jnp.sum(r**2) / jnp.maximum(points - free, 1.0)
    cov = s2 * jnp.linalg.pinv(jac.T @ jac)
    sigma = unravel(jnp.sqrt(jnp.clip(jnp.diag(cov), 0.0)))
    return (sigma, cov, jac) if jacobian else (sigma, cov)


def verdict(result, final, start_cost, tree):
    """(converged, message) of a solve: the solver's result, a finite end (cost and every
    leaf of ``tree``), and a cost that ended at or below the start's."""
    if result == optx.RESULTS.nonlinear_max_steps_reached:
        return False, (f"{optx.RESULTS[result]} (the fit's limit is [solver] max_steps: "
                       "raise it in the pipeline settings)")
    if result != optx.RESULTS.successful:
        return False, optx.RESULTS[result]
    if not (np.isfinite(final) and all(np.all(np.isfinite(np.asarray(v)))
                                       for v in jax.tree_util.tree_leaves(tree))):
        return False, "the fit ended with a non-finite value"
    if final > start_cost:
        return False, "the fit ended above its starting cost"
    return True, ""


def take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)
