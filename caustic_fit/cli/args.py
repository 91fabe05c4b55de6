"""The command line's parser class and argument types: each type turns one word into a
value or a one-line message."""

import argparse
import math

from caustic_fit.errors import OutlineNotFound

__all__ = ["PROG", "Parser", "finite_float", "int_at_least", "message", "ray_count",
           "unit_interval"]

PROG = "caustic-fit"


# What the command line adds to a library error: the flag that mends it.
_HINTS = {OutlineNotFound: " with --outline cx,cy,a,b,angle_deg"}


def message(err):
    """A library error's one line, with the flag that mends it where there is one."""
    text = str(err)
    for kind, hint in _HINTS.items():
        if isinstance(err, kind):
            text += hint
    return text


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def int_at_least(minimum):
    """An argparse type: an integer >= ``minimum``, with a one-line message otherwise."""

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def finite_float(text):
    """An argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def unit_interval(text):
    """An argparse type: a finite number in [0, 1] (a reflectivity)."""
    value = finite_float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def ray_count(text):
    """An argparse type: a whole number of rays >= 1, written as an integer or as 1e7."""
    try:
        value = int(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of rays, got {text!r}") from None
    if value < 1 or float(text) != value:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return value
