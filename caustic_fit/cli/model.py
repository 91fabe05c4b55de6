"""``caustic-fit caustic`` and ``caustic-fit figures``: the model's curves, no photo."""

from pathlib import Path

from caustic_fit import plot
from caustic_fit.cli.args import check_output, int_at_least, unit_interval
from caustic_fit.errors import InputError
from caustic_fit.files import write_json
from caustic_fit.optics.caustic import (
    MAX_BOUNCES,
    MAX_SAMPLES,
    caustics,
    drawn_segments,
    theta_grid,
)
from caustic_fit.specs import (
    check_source,
    source_from_spec,
    source_to_dict,
    wall_from_spec,
    wall_to_dict,
)

__all__ = ["add_commands", "caustic_json"]


def add_commands(sub):
    """Add ``caustic`` and ``figures``."""
    p = sub.add_parser(
        "caustic",
        help="compute the caustics of a wall and a source",
        description="Caustic curves of bounces 1..N, from the model, in the cavity frame.",
    )
    p.add_argument("--cavity", required=True, metavar="SPEC", help="e.g. circle:radius=40")
    p.add_argument("--source", required=True, metavar="SPEC", help="e.g. point:x=20,y=5")
    p.add_argument("--bounces", type=int_at_least(1, MAX_BOUNCES), default=1, metavar="N")
    p.add_argument("--reflectivity", type=unit_interval, default=1.0, metavar="R")
    p.add_argument("--samples", type=int_at_least(8, MAX_SAMPLES), default=2000, metavar="M",
                   help="first-hit angles -pi + 2 pi j / M, j = 0..M-1 (default 2000)")
    p.add_argument("--method", choices=("autodiff", "coddington"), default="autodiff")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-': stdout)")
    p.add_argument("--plot", metavar="PNG", help="draw the wall, the source and the caustics")
    p.set_defaults(func=run_caustic)

    p = sub.add_parser(
        "figures",
        help="draw the seed paper's figures with the corrected model",
        description="Draw the configurations of the seed paper's Figures 3-10.",
    )
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--samples", type=int_at_least(8, MAX_SAMPLES), default=4000, metavar="M")
    p.set_defaults(func=run_figures)


def run_caustic(args):
    """``caustic-fit caustic``; returns the exit code."""
    wall = wall_from_spec(args.cavity)
    source = source_from_spec(args.source, wall)
    check_source(source, wall)
    for path in (args.json, args.plot):
        check_output(path)
    result = caustics(wall, source, theta_grid(args.samples), args.bounces, args.reflectivity,
                      method=args.method)
    if args.json:
        write_json(caustic_json(result, wall, source, args.reflectivity), args.json)
    if args.plot:
        plot.save_caustic_plot(args.plot, wall, source, result)
    if not args.json and not args.plot:
        for k, segments in enumerate(drawn_segments(result), start=1):
            points = sum(len(t) for t, _ in segments)
            print(f"bounce {k}: {len(segments)} segments, {points} drawn points")
    return 0


def caustic_json(result, wall, source, reflectivity):
    """The JSON document of ``caustic-fit caustic`` (see the README)."""
    bounces = []
    intensity = result.intensity.tolist()
    for k, segments in enumerate(drawn_segments(result), start=1):
        bounces.append({
            "n": k,
            "intensity": intensity[k - 1],
            "segments": [
                {"theta": theta.tolist(), "points": points.tolist()} for theta, points in segments
            ],
        })
    return {
        "cavity": wall_to_dict(wall),
        "source": source_to_dict(source, wall),
        "reflectivity": float(reflectivity),
        "bounces": bounces,
    }


def run_figures(args):
    """``caustic-fit figures``; returns the exit code."""
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise InputError(f"--out {args.out}: is a file, not a folder")
    for path in plot.save_paper_figures(args.out, samples=args.samples):
        print(path)
    return 0
