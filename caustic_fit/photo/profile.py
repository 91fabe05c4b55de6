"""The brightness profile of a fold caustic across its curve, blurred by a Gaussian PSF.

Near a fold the reflected light has I ~ 1/sqrt(d) at distance d on the lit side and is
dark on the other. Blurred by a Gaussian of width sigma it becomes g((tau - x0) / sigma)
with g(t) = exp(-t^2 / 4) D_{-1/2}(-t) (D the parabolic cylinder function), tau the
position across the curve and x0 the caustic itself. Its maximum lies ``PEAK_OFFSET``
sigma toward the lit side: an extractor that reports the brightest point is biased by
that much. Both the ridge extractor (``caustic_fit.photo.ridges``, which fits g to find
x0) and the reflectivity fit (``caustic_fit.fit.reflectivity``) use this model.

g is tabulated once on a fine uniform grid (scipy's ``pbdv`` is slow on large arrays)
and interpolated linearly.

``position_bound`` is the Cramer-Rao bound of a profile's position across its curve, the
least standard error any unbiased estimator from those samples can have: what the ridge
extractor's points are measured against (``benchmarks/bench_ridge_crb.py``).
"""

import numpy as np
from scipy.special import pbdv

__all__ = ["PEAK_OFFSET", "caustic_profile", "position_bound"]

PEAK_OFFSET = 0.765  # argmax of g, in units of sigma: the bias of an uncorrected ridge point


def _profile_table():
    """The table of g: (t (T,), g(t) / max g (T,)), both float64, t in [-8, 40]."""
    t = np.linspace(-8.0, 40.0, 9601)
    g = np.exp(-t * t / 4) * pbdv(-0.5, -t)[0]
    return t, (g / g.max()).astype(np.float64)


_T, _G = _profile_table()
_DG = _G[1:] - _G[:-1]


def caustic_profile(t):
    """The unit-sigma blurred fold profile g(t), peak 1 at t = ``PEAK_OFFSET``.

    Arguments:
        t: array (any shape) or scalar, position across the caustic in units of the PSF's
            sigma, positive toward the lit side, relative to the caustic. Beyond the
            table's range [-8, 40] g takes its value at the nearer end.

    Returns:
        float64 array of t's shape (a float64 scalar for a scalar t).

    Raises:
        IndexError: NaN in t (infinities are clipped like any value beyond the table).
    """
    # a uniform table: index arithmetic is several times faster than np.interp; in place,
    # as the fits call it on large arrays
    x = np.array(t, np.float64)
    np.clip(x, _T[0], _T[-1], out=x)
    x -= _T[0]
    x *= (len(_T) - 1) / (_T[-1] - _T[0])
    i = x.astype(np.int32)
    np.minimum(i, len(_T) - 2, out=i)
    x -= i
    x *= _DG.take(i)
    x += _G.take(i)
    return x[()]


def position_bound(profile, slope, noise):
    """The Cramer-Rao bound of the position of line profiles, with a linear background and
    the amplitude unknown too.

    The samples are y_k = B0 + B1 tau_k + A f(tau_k - x0) + noise, independent with a
    standard deviation ``noise``; at the truth the Fisher information of (B0, B1, A, x0)
    has the columns 1, tau, f and -f'. The bound on x0 is noise / |r|, r the part of f'
    orthogonal to the other three (the nuisances take the rest of its information).

    Arguments:
        profile: (N, T) the noise-free profiles f at T positions tau across each curve
            (any shape of profile: a fold's, a Gaussian line's), brightness units.
        slope: (N, T) their derivatives df/dtau there, brightness per px.
        noise: () or (N,) standard deviation of one sample, brightness units.

    Returns:
        (N,) float64 bound on the standard error of x0, px; inf where the profile gives no
        information on its position (a flat one).
    """
    f = np.atleast_2d(np.asarray(profile, np.float64))
    d = np.atleast_2d(np.asarray(slope, np.float64))
    tau = np.arange(f.shape[1], dtype=np.float64) - (f.shape[1] - 1) / 2
    nuisance = np.stack([np.ones_like(f), np.broadcast_to(tau, f.shape), f], axis=-1)
    q, _ = np.linalg.qr(nuisance)  # (N, T, 3), orthonormal columns per profile
    r = d - np.einsum("ntk,nk->nt", q, np.einsum("ntk,nt->nk", q, d))
    norm = np.sqrt(np.einsum("nt,nt->n", r, r))
    with np.errstate(divide="ignore"):
        return np.where(norm > 0, np.asarray(noise, np.float64) / norm, np.inf)
