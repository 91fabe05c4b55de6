"""The argument parser: one subcommand group per module of ``caustic_fit.cli``."""

from caustic_fit import __version__
from caustic_fit.cli import model, photo, pipelines, render
from caustic_fit.cli.args import PROG, Parser

__all__ = ["build_parser"]


def build_parser():
    """The ``caustic-fit`` parser; each subcommand's ``func(args)`` returns the exit code."""
    parser = Parser(prog=PROG, description="Turn photographs of reflection caustics into "
                    "physical numbers.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for group in (model, render, photo, pipelines):
        group.add_commands(sub)
    return parser
