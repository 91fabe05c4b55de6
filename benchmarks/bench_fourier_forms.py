"""Benchmark: a Fourier wall's caustic with its closed-form support, point and normal form
(h, h', rho, rho' from the normal vector, which the exit solve evaluates at every step)
against the generic forms (forward-mode derivatives of ``support`` at the normal's angle),
side by side (issue 15).

Each form runs in a process of its own (a jitted function's cache does not see a method
swapped under it), alternately, twice: the caustic points and drawn mask (the job of
benchmarks/bench_caustic.py) of the same Fourier wall and lamp, 2^18 first-hit angles,
at 1 and 3 bounces; the best of three runs each, points per second.

Usage: python benchmarks/bench_fourier_forms.py
"""

import subprocess
import sys
from pathlib import Path

RUN = """
import jax, jax.numpy as jnp
import caustic_fit as cf
from caustic_fit.optics.wall import AbstractWall
from caustic_fit.optics.caustic import theta_grid
sys.path.insert(0, {here!r})
from bench_caustic import FOURIER, best_rate, job
cf.configure()
if {generic}:
    cf.Fourier.point = AbstractWall.point
    cf.Fourier._support_and_slope = AbstractWall._support_and_slope
    cf.Fourier.normal_form = AbstractWall.normal_form
wall, src = cf.Fourier(**FOURIER), cf.Source.point(3.0, 1.5)
m = 1 << 18
th = jnp.asarray(theta_grid(m))
print(" ".join("%.3g" % best_rate(lambda: jax.block_until_ready(job(wall, src, th, n)), m * n, 3)
               for n in (1, 3)))
"""


def rates(generic):
    here = str(Path(__file__).resolve().parent)
    out = subprocess.run([sys.executable, "-c", "import sys\n" + RUN.format(here=here,
                                                                        generic=generic)],
                         capture_output=True, text=True, check=True).stdout.split()
    return [float(v) for v in out]


def main():
    print("Fourier wall caustic, points/s     1 bounce   3 bounces")
    got = {True: [], False: []}
    for _ in range(2):
        for generic in (True, False):
            r = rates(generic)
            got[generic].append(r)
            print(f"{'generic forms' if generic else 'closed forms':<30} {r[0]:>10.3g} "
                  f"{r[1]:>11.3g}")
    best = {k: [max(r[i] for r in v) for i in range(2)] for k, v in got.items()}
    print(f"closed / generic (best of each): {best[False][0] / best[True][0]:.2f}x at 1 "
          f"bounce, {best[False][1] / best[True][1]:.2f}x at 3")


if __name__ == "__main__":
    main()
