"""The Cramer-Rao bound of a line profile's position (``photo.profile.position_bound``)
against the closed form of a Gaussian line and against the spread of an efficient
estimator's answers."""

import math

import numpy as np
import pytest

from caustic_fit.photo.profile import position_bound


@pytest.mark.parametrize("s, amplitude, noise", [(1.5, 1.0, 0.04), (2.0, 0.3, 0.01),
                                                 (3.5, 2.0, 0.1)])
def test_bound_of_a_gaussian_line_matches_its_closed_form(s, amplitude, noise):
    """f = A exp(-tau^2 / 2 s^2) on 61 samples 1 px apart. 1 and f are even, f' and tau
    odd: the bound is noise / sqrt(|f'|^2 - <f', tau>^2 / |tau|^2), with |f'|^2 =
    A^2 sqrt(pi) / (2 s) and <f', tau> = -A sqrt(2 pi) s (Gaussian integrals; the sums
    over integers differ from them by about pi^2 s^2 e^(-pi^2 s^2) (Poisson summation):
    1e-8 at s = 1.5, 1e-3 at s = 1, so the narrowest line here is 1.5 px)."""
    tau = np.arange(-30.0, 31.0)
    f = amplitude * np.exp(-tau**2 / (2 * s * s))
    slope = -tau / (s * s) * f
    ff = amplitude**2 * math.sqrt(math.pi) / (2 * s)
    ft = -amplitude * math.sqrt(2 * math.pi) * s
    want = noise / math.sqrt(ff - ft**2 / np.sum(tau**2))
    got = position_bound(f[None], slope[None], noise)
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_least_squares_positions_spread_as_the_bound_says():
    """An efficient estimator meets the bound: least squares of B0 + B1 tau + A f(tau - x0)
    (Gauss-Newton from the truth) on 4000 noisy copies of a Gaussian line at SNR 25. The
    spread of x0 is the bound within 5% (the sampling error of a standard deviation from
    4000 draws is 1.1%; at this SNR the estimator's bias and excess variance are
    O(1 / SNR^2))."""
    rng = np.random.default_rng(0)
    tau = np.arange(-12.0, 13.0)
    s, amplitude, noise = 1.5, 1.0, 0.04
    f = amplitude * np.exp(-tau**2 / (2 * s * s))
    slope = -tau / (s * s) * f
    bound = float(position_bound(f[None], slope[None], noise)[0])
    y = f + rng.normal(0, noise, (4000, tau.size))
    p = np.tile([0.0, 0.0, amplitude, 0.0], (len(y), 1))
    for _ in range(6):
        g = np.exp(-(tau[None] - p[:, 3:4]) ** 2 / (2 * s * s))
        model = p[:, :1] + p[:, 1:2] * tau + p[:, 2:3] * g
        jac = np.stack([np.ones_like(g), np.broadcast_to(tau, g.shape), g,
                        p[:, 2:3] * g * (tau - p[:, 3:4]) / (s * s)], axis=-1)
        p = p + np.linalg.solve(np.einsum("ntk,ntj->nkj", jac, jac),
                                np.einsum("ntk,nt->nk", jac, y - model)[..., None])[..., 0]
    assert np.std(p[:, 3]) == pytest.approx(bound, rel=0.05)


def test_a_flat_profile_has_no_bound():
    assert position_bound(np.ones((1, 9)), np.zeros((1, 9)), 0.01)[0] == np.inf
