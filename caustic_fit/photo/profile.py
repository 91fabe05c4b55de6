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
"""

import numpy as np
from scipy.special import pbdv

__all__ = ["PEAK_OFFSET", "caustic_profile"]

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
