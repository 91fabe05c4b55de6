"""``python -m caustic_fit``: the ``caustic-fit`` command."""

import sys

from caustic_fit.cli import main

sys.exit(main())
