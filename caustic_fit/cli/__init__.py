"""The ``caustic-fit`` command: the only code that knows about flags and exit codes.

Exit codes: 0 success; 1 the work ran but failed (``RunError``); 2 bad input
(``InputError`` or a malformed command line). Errors are one line on stderr, never a
traceback (``CAUSTIC_FIT_DEBUG=1`` shows it for an internal error).
"""

import os
import sys

from caustic_fit.cli.args import PROG, message
from caustic_fit.cli.parser import build_parser
from caustic_fit.config import configure
from caustic_fit.errors import InputError, RunError

__all__ = ["build_parser", "main"]


def main(argv=None):
    """Run the command; returns the exit code (0, 1 or 2)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help, --version, or a usage error (already printed)
        return done.code
    try:
        configure()
        return args.func(args)
    except InputError as err:
        print(f"{PROG}: error: {message(err)}", file=sys.stderr)
        return 2
    except RunError as err:
        print(f"{PROG}: failed: {message(err)}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"{PROG}: error: {err.strerror or err}: {err.filename or ''}".rstrip(": "),
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug: still one line, the traceback on request
        if os.environ.get("CAUSTIC_FIT_DEBUG"):
            raise
        print(f"{PROG}: internal error: {type(err).__name__}: {err} "
              "(set CAUSTIC_FIT_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
