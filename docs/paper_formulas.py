"""Where the seed paper's own formulas put the caustic, against the corrected model.

For a few of the paper's figure configurations this evaluates the paper's formulas as
printed, next to the corrected model (caustic_fit), and prints how far apart they are;
it also draws docs/figures/paper-vs-corrected.png. The formulas as printed:

- (4.5) circle, one bounce: lambda = a (d cos t - a) / (a d cos t - d^2) with the
  unnormalised r = H(x - S) (ERRATA E3: the denominator should be 3 a d cos t - a^2 - 2 d^2);
- (3.4) with (4.8), n bounces: lambda_n = rho(theta_n) R_n / det(r_n', r_n),
  R_n = n(theta_n) . S - h(theta_n) (S instead of X_{n-1}, and no d theta_n / d theta1:
  ERRATA E5), r_n the unnormalised H(X_n - X_{n-1}) and r_n' its true derivative;
- (5.1) the ellipse's polar radius used as its support function (ERRATA E4).

Run: python docs/paper_formulas.py [--out docs/figures]
"""

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import caustic_fit as cf
from caustic_fit.optics.caustic import theta_grid
from caustic_fit.optics.numerics import cross, dot, unit

cf.configure()  # float64, one CPU device per core, the compile cache


class PaperEllipse(cf.cavity.AbstractWall):
    """The ellipse as the paper's (5.1) has it: its polar radius taken as h."""

    a: jax.Array
    b: jax.Array
    pose: cf.Pose

    def __init__(self, a, b):
        self.a, self.b, self.pose = jnp.asarray(a, float), jnp.asarray(b, float), cf.Pose()

    def local_support(self, phi):
        return self.a * self.b / jnp.sqrt((self.a * jnp.sin(phi)) ** 2
                                          + (self.b * jnp.cos(phi)) ** 2)


def paper_caustic(wall, s, theta1, bounces):
    """Bounce-n points by (3.4)/(4.8) (and (4.5) for n = 1 on a circle), as printed."""

    def trace(t):
        x, r, xs, rs, thetas = wall.point(t), None, [], [], []
        prev, theta = s, t
        for _ in range(bounces):
            n = unit(theta)
            d = x - prev
            r = d - 2 * dot(d, n)[..., None] * n  # unnormalised, as in (3.1)
            xs.append(x), rs.append(r), thetas.append(theta)
            theta_next, _ = wall.exit(x, r / jnp.linalg.norm(r, axis=-1, keepdims=True))
            prev, x, theta = x, wall.point(theta_next), theta_next
        return jnp.stack(xs), jnp.stack(rs), jnp.stack(thetas)

    (x, r, theta), (_, dr, _) = jax.jvp(trace, (theta1,), (jnp.ones_like(theta1),))
    h, _, h2 = wall.support_derivatives(theta)
    r_n = dot(unit(theta), s) - h  # (4.8): the source S at every bounce
    lam = (h + h2) * r_n / cross(dr, r)
    if isinstance(wall, cf.Circle) and bounces == 1 and float(s[1]) == 0:
        a, d, c = float(wall.radius), s[0], jnp.cos(theta1)
        lam = (a * (d * c - a) / (a * d * c - d**2))[None]  # (4.5) as printed
    return x + lam[..., None] * r


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).parent / "figures"))
    args = parser.parse_args()
    theta1 = jnp.asarray(theta_grid(2000))
    cases = [
        ("circle R=10, S=(10,0), bounce 1 [Fig 4a]", cf.Circle(10.0), None, (10.0, 0.0), 1),
        ("circle R=10, S=(6,0), bounce 1 [Fig 4c]", cf.Circle(10.0), None, (6.0, 0.0), 1),
        ("circle R=10, S=(10,0), bounce 2 [Fig 5b]", cf.Circle(10.0), None, (10.0, 0.0), 2),
        ("circle R=10, S=(10,0), bounce 3 [Fig 5c]", cf.Circle(10.0), None, (10.0, 0.0), 3),
        ("ellipse 10x8, S=(2,0), bounce 1 [Fig 6e]", cf.Ellipse(10.0, 8.0),
         PaperEllipse(10.0, 8.0), (2.0, 0.0), 1),
        ("ellipse 10x8, S=(6,0), bounce 2 [Fig 7b]", cf.Ellipse(10.0, 8.0),
         PaperEllipse(10.0, 8.0), (6.0, 0.0), 2),
    ]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(11, 7.4), dpi=110)
    print(f"{'configuration':44} {'median |dE|/R':>14} {'max |dE|/R':>11}")
    for ax, (label, wall, paper_wall, s, n) in zip(axes.ravel(), cases):
        good = cf.caustics(wall, cf.Source.point(*s), theta1, n)
        pts, drawn = np.asarray(good.points[n - 1]), np.asarray(good.drawn[n - 1])
        paper = np.asarray(paper_caustic(paper_wall or wall, jnp.asarray(s), theta1, n)[n - 1])
        ok = drawn & np.all(np.isfinite(paper), axis=1)
        err = np.linalg.norm(paper[ok] - pts[ok], axis=1) / 10.0
        print(f"{label:44} {np.median(err):>14.3g} {err.max():>11.3g}")
        outline = np.asarray(wall.point(jnp.linspace(-np.pi, np.pi, 400)))
        ax.plot(*outline.T, color="0.2", lw=1)
        inside = ok & (np.hypot(*paper.T) < 15)
        ax.plot(*paper[inside].T, ".", ms=1.2, color="#999999", label="paper's formulas")
        ax.plot(*pts[drawn].T, ".", ms=1.2, color="#d62728", label="corrected model")
        ax.plot(*s, "x", color="#0050d0", ms=7, mew=2)
        ax.set_aspect("equal"), ax.set_xlim(-15, 15), ax.set_ylim(-15, 15)
        ax.set_xticks([]), ax.set_yticks([]), ax.set_title(label, fontsize=8)
    axes[0, 0].legend(loc="lower left", fontsize=7, markerscale=6, frameon=False)
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "paper-vs-corrected.png")
    print(f"wrote {out / 'paper-vs-corrected.png'}")


if __name__ == "__main__":
    main()
