"""Writing result files: atomically, so that no partial file ever looks complete."""

import errno
import json
import os
import stat
import sys
import tempfile
from pathlib import Path

import cv2

from caustic_fit.errors import RunError

__all__ = ["write_atomic", "write_json", "write_png"]


def _umask_mode():
    """0666 less the process's umask: the mode ``open()`` would give a new file."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _named(err, path):
    """``err`` (an OSError) naming the user's ``path``, not a hidden temporary file."""
    if err.errno is None:
        return err
    return OSError(err.errno, err.strerror, str(path))


def _in_place(path, st, target):
    """Whether the existing ``path`` (``os.stat`` ``st``, link target ``target``) is to be
    written into rather than replaced: a FIFO, a terminal, a device, or a file reached
    through a descriptor's link (/dev/stdout redirected to a file: the shell holds that
    file open, and may write to it after us; the link may also name a deleted file)."""
    if not stat.S_ISREG(st.st_mode) or not target.exists():
        return True
    link = os.readlink(path) if path.is_symlink() else ""
    fds = ("/dev/stdout", "/dev/stderr", "/dev/fd/", "/proc/")
    return any(str(p).startswith(fds) for p in (path.absolute(), link))


def _write_in_place(path, write, st):
    """Write into an existing file that is not to be replaced (see ``_in_place``): through
    this process's own stdout or stderr where it is that file (/dev/stdout, whether a
    pipe, a terminal or a file the shell appends to), else opened anew."""
    try:
        for stream in (sys.stdout, sys.stderr):
            try:
                own = os.fstat(stream.fileno())
            except (AttributeError, OSError, ValueError):  # no descriptor behind it
                continue
            if (own.st_dev, own.st_ino) == (st.st_dev, st.st_ino) and hasattr(stream, "buffer"):
                stream.flush()
                write(stream.buffer)
                stream.buffer.flush()
                return
        with open(path, "wb") as f:
            write(f)
    except OSError as err:
        raise _named(err, path) from None


def write_atomic(path, write):
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it there.

    Arguments:
        path: the file to write. A symbolic link is followed (its target is replaced, the
            link kept); an existing file that is not a regular one (a FIFO, a terminal,
            /dev/stdout) is written into directly. A new file gets the mode ``open()``
            would give it (0666 less the umask); a replaced file keeps its mode.
        write: a function of one binary file object.

    A crash or an error leaves no partial file that looks complete: the temporary file is
    removed and the error raised.

    Raises:
        OSError: the file cannot be written, naming ``path`` (never the temporary file);
            ``IsADirectoryError`` where ``path`` is a folder.
    """
    path = Path(path)
    try:
        st = os.stat(path)  # follows links
    except FileNotFoundError:
        st = None
    except OSError as err:
        raise _named(err, path) from None
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    if st is not None and _in_place(path, st, target):
        _write_in_place(path, write, st)
        return
    mode = stat.S_IMODE(st.st_mode) if st is not None else _umask_mode()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as err:
        raise _named(err, path) from None
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)
            write(f)
            f.flush()
            os.fsync(f.fileno())  # else a power loss can leave a complete-looking empty file
        os.replace(tmp, target)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise _named(err, path) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(obj, path):
    """Write ``obj`` as JSON to ``path`` ("-" for stdout), atomically, refusing NaN.

    Raises:
        ValueError: ``obj`` holds a NaN or an infinity. OSError: see ``write_atomic``.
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
        RunError: OpenCV cannot encode the image. OSError: see ``write_atomic``.
    """
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RunError(f"could not encode {path}")
    write_atomic(path, lambda f: f.write(buf.tobytes()))
