"""Statistics the measurement and the fits share."""

import numpy as np
from jaxtyping import ArrayLike, Float

__all__ = ["correlation_factor"]


def correlation_factor(residuals: Float[ArrayLike, " P"], max_lag: int = 30) -> float:
    """Variance inflation 1 + 2 sum_k rho_k of residuals in their order along the ridges.

    Ridge points are spaced about a pixel apart while the noise that moves them is blurred
    over the PSF and the extractor's scale, so neighbours move together and the
    covariance of independent rows is too small by about this factor (the sum stops at
    the first lag whose autocorrelation is not positive). Returns a float >= 1.
    """
    r = np.asarray(residuals, float)
    r = r[np.isfinite(r)] - np.median(r[np.isfinite(r)]) if r.size else r
    if r.size < 4 * max_lag:
        return 1.0
    var = float(np.mean(r * r))
    if var <= 0:
        return 1.0
    tau = 1.0
    for k in range(1, max_lag + 1):
        rho = float(np.mean(r[k:] * r[:-k])) / var
        if rho <= 0:
            break
        tau += 2 * rho
    return tau
