"""The ``caustic-fit`` command.

Exit codes: 0 success; 1 the work ran but failed (``RunError``); 2 bad input
(``InputError`` or a malformed command line). Errors are one line on stderr, never a
traceback.
"""

import argparse
import math
import os
import sys

from caustic_fit.io import int_at_least

_PROG = "caustic-fit"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


_positive_int = int_at_least(1)
_samples = int_at_least(8)


def _finite_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}")
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _reflectivity(text):
    value = _finite_float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def build_parser():
    parser = _Parser(prog=_PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser(
        "caustic",
        help="compute the caustics of a wall and a source",
        description="Caustic curves of bounces 1..N, from the model, in the cavity frame.",
    )
    p.add_argument("--cavity", required=True, metavar="SPEC", help="e.g. circle:radius=40")
    p.add_argument("--source", required=True, metavar="SPEC", help="e.g. point:x=20,y=5")
    p.add_argument("--bounces", type=_positive_int, default=1, metavar="N")
    p.add_argument("--reflectivity", type=_reflectivity, default=1.0, metavar="R")
    p.add_argument("--samples", type=_samples, default=2000, metavar="M",
                   help="first-hit angles -pi + 2 pi j / M, j = 0..M-1 (default 2000)")
    p.add_argument("--method", choices=("autodiff", "coddington"), default="autodiff")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-': stdout)")
    p.add_argument("--plot", metavar="PNG", help="draw the wall, the source and the caustics")
    p.set_defaults(func=_run_caustic)

    p = sub.add_parser(
        "figures",
        help="draw the seed paper's figures with the corrected model",
        description="Draw the configurations of the seed paper's Figures 3-10.",
    )
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--samples", type=_samples, default=4000, metavar="M")
    p.set_defaults(func=_run_figures)

    try:
        from caustic_fit import render
    except ImportError:
        render = None
    if render is not None and hasattr(render, "add_command"):
        render.add_command(sub)
    from caustic_fit import camera, pipeline, ridges

    for module in (camera, ridges):
        module.add_command(sub)
    pipeline.add_commands(sub)
    return parser


def _version():
    from caustic_fit import __version__

    return f"{_PROG} {__version__}"


def _run_caustic(args):
    from caustic_fit import caustic as model
    from caustic_fit import io

    wall = io.wall_from_spec(args.cavity)
    source = io.source_from_spec(args.source, wall)
    check_source(source, wall)
    result = model.caustics(
        wall, source, model.theta_grid(args.samples), args.bounces, args.reflectivity,
        method=args.method,
    )
    if args.json:
        io.write_json(caustic_json(result, wall, source, args.reflectivity), args.json)
    if args.plot:
        from caustic_fit import plot

        plot.save_caustic_plot(args.plot, wall, source, result)
    if not args.json and not args.plot:
        for k, segments in enumerate(model.drawn_segments(result), start=1):
            points = sum(len(t) for t, _ in segments)
            print(f"bounce {k}: {len(segments)} segments, {points} drawn points")
    return 0


def check_source(source, wall):
    """Refuse a point source on the wall (within 1e-9 of the mean radius).

    There the ray family is singular: the model masks the one ray that starts at the
    source, but a lamp on the wall is not a scene the fit can use. Move it by a hair
    (e.g. 1e-6 of the radius) to draw a limiting curve such as the cardioid.
    """
    from caustic_fit import io

    if bool(source.is_parallel):
        return
    gap = float(wall.signed_distance(source.position))
    if abs(gap) <= 1e-9 * float(wall.mean_radius()):
        x, y = (float(v) for v in source.position)
        raise io.InputError(
            f"source ({x:g}, {y:g}) lies on the wall; move it inside or outside"
        )


def caustic_json(result, wall, source, reflectivity):
    """The JSON document of ``caustic-fit caustic`` (see the README)."""
    from caustic_fit import caustic as model
    from caustic_fit import io

    bounces = []
    intensity = result.intensity.tolist()
    for k, segments in enumerate(model.drawn_segments(result), start=1):
        bounces.append({
            "n": k,
            "intensity": intensity[k - 1],
            "segments": [
                {"theta": theta.tolist(), "points": points.tolist()} for theta, points in segments
            ],
        })
    return {
        "cavity": io.wall_to_dict(wall),
        "source": io.source_to_dict(source, wall),
        "reflectivity": float(reflectivity),
        "bounces": bounces,
    }


def _run_figures(args):
    from caustic_fit import plot

    for path in plot.save_paper_figures(args.out, samples=args.samples):
        print(path)
    return 0


def main(argv=None):
    """Run the command; returns the exit code (0, 1 or 2)."""
    from caustic_fit.io import InputError, RunError

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help, --version, or a usage error (already printed)
        return done.code
    try:
        return args.func(args)
    except InputError as err:
        print(f"{_PROG}: error: {err}", file=sys.stderr)
        return 2
    except RunError as err:
        print(f"{_PROG}: failed: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"{_PROG}: error: {err.strerror or err}: {err.filename or ''}".rstrip(": "),
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{_PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug: still one line, the traceback on request
        if os.environ.get("CAUSTIC_FIT_DEBUG"):
            raise
        print(f"{_PROG}: internal error: {type(err).__name__}: {err} "
              "(set CAUSTIC_FIT_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
