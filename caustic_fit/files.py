"""Writing result files: atomically, so that no partial file ever looks complete."""

import json
import os
import sys
import tempfile
from pathlib import Path

import cv2

from caustic_fit.errors import RunError

__all__ = ["write_atomic", "write_json", "write_png"]


def write_atomic(path, write):
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it there.

    Arguments:
        path: the file to write.
        write: a function of one binary file object.

    A crash or an error leaves no partial file that looks complete: the temporary file is
    removed and the error raised.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(obj, path):
    """Write ``obj`` as JSON to ``path`` ("-" for stdout), atomically, refusing NaN.

    Raises:
        ValueError: ``obj`` holds a NaN or an infinity.
    """
    text = json.dumps(obj, indent=1, allow_nan=False) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    write_atomic(path, lambda f: f.write(text.encode()))


def write_png(path, image):
    """Write an 8- or 16-bit image (H, W) or (H, W, 3) BGR as PNG, atomically.

    Raises:
        RunError: OpenCV cannot encode the image.
    """
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RunError(f"could not encode {path}")
    write_atomic(path, lambda f: f.write(buf.tobytes()))
