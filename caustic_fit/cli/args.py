"""The command line's parser class and argument types: each type turns one word into a
value or a one-line message."""

import argparse
import math
import os
from pathlib import Path

from caustic_fit.config import over_limit
from caustic_fit.errors import InputError
from caustic_fit.render.scene import MAX_RAYS

__all__ = ["OUTLINE_HINT", "PROG", "Parser", "add_photo_options", "check_output", "finite_float",
           "float_at_least", "hint", "int_at_least", "message", "ray_count", "unit_interval"]

PROG = "caustic-fit"


# What the command line adds to a library error (by the error's class): the flag that
# mends it; and to a fit that did not converge on an outline the photo was searched for.
OUTLINE_HINT = " (if the outline found is wrong, give it with --outline cx,cy,a,b,angle_deg)"
_HINTS = {"OutlineNotFound": " with --outline cx,cy,a,b,angle_deg",
          "NoRidgesFound": " (if the outline found is wrong, give it with --outline "
                           "cx,cy,a,b,angle_deg; if the photo shows other orders, try "
                           "--bounces N or --pipeline light-3d)",
          "OutlineOffPhoto": " (see --outline cx,cy,a,b,angle_deg, in the photo's pixels)"}


def hint(error_type):
    """The flag hint for a library error of class name ``error_type`` ("" if none)."""
    return _HINTS.get(error_type or "", "")


def message(err):
    """A library error's one line, with the flag that mends it where there is one."""
    return str(err) + "".join(hint(k.__name__) for k in type(err).__mro__)


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def int_at_least(minimum, limit=None, maximum=None):
    """An argparse type: an integer >= ``minimum``, <= ``maximum`` and <= the size limit
    ``limit`` (which ``$CAUSTIC_FIT_NO_LIMITS`` lifts), with a one-line message otherwise."""

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be in {minimum}..{maximum}, got {value}")
        too_big = None if limit is None else over_limit(value, limit)
        if too_big:
            raise argparse.ArgumentTypeError(too_big)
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


def float_at_least(minimum, above=False):
    """An argparse type: a finite number >= ``minimum`` (> where ``above``)."""

    def parse(text):
        value = finite_float(text)
        if value < minimum or (above and value == minimum):
            raise argparse.ArgumentTypeError(
                f"must be {'>' if above else '>='} {minimum:g}, got {value:g}")
        return value

    return parse


def unit_interval(text):
    """An argparse type: a finite number in [0, 1] (a reflectivity)."""
    value = finite_float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def ray_count(text):
    """An argparse type: a whole number of rays in 1..``MAX_RAYS`` (a size limit that
    ``$CAUSTIC_FIT_NO_LIMITS`` lifts), written as an integer or as 1e7."""
    try:
        number = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of rays, got {text!r}") from None
    if not (math.isfinite(number) and number >= 1 and number == int(number)):
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    value = int(text) if text.strip().lstrip("+").isdigit() else int(number)
    too_many = over_limit(value, MAX_RAYS)
    if too_many:
        raise argparse.ArgumentTypeError(too_many)
    return value


def add_photo_options(p):
    """The options of every command that reads photos of a cup: the cavity, the camera,
    the outline by hand and the files' transfer curve."""
    p.add_argument("--cavity", required=True, metavar="SPEC", help="e.g. circle:radius=40")
    p.add_argument("--camera", metavar="CAMERA", help="camera.toml (or OpenCV YAML): undistort")
    p.add_argument("--outline", metavar="CX,CY,A,B,ANGLE",
                   help="the plane's outline by hand: centre, semi-axes (px), angle (deg)")
    p.add_argument("--gamma", default="srgb", metavar="G",
                   help="transfer curve of the files: srgb (default), linear, or an exponent")


def check_output(path):
    """Refuse, before any work, an output path that is a folder or whose folder does not
    exist or cannot be written to ("-" and None pass; a link is judged by its target's
    folder; an existing FIFO or device, /dev/stdout, passes where it can be written to).

    Raises:
        InputError: naming the path.
    """
    if path is None or str(path) == "-":
        return
    p = Path(path)
    if p.is_dir():
        raise InputError(f"output {p}: is a folder")
    if p.exists() and not p.is_file():  # a FIFO or a device: written into (write_atomic)
        if not os.access(p, os.W_OK):
            raise InputError(f"output {p}: cannot be written to")
        return
    folder = Path(os.path.realpath(p)).parent if p.is_symlink() else p.parent  # the target's
    if not folder.is_dir():
        raise InputError(f"output {p}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"output {p}: the folder {folder} cannot be written to")
