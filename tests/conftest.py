"""Test configuration: the JAX config (float64, a private compilation cache) and paths."""

import os
import tempfile
from pathlib import Path

# Before caustic_fit is imported: keep the tests' compiled programs out of the user's cache.
os.environ.setdefault("CAUSTIC_FIT_CACHE", str(Path(tempfile.gettempdir()) / "caustic-fit-test-jax"))

import pytest  # noqa: E402

import caustic_fit  # noqa: E402

caustic_fit.configure()  # float64, one CPU device per core, the compile cache above

SHARED = Path(__file__).resolve().parents[2] / "shared"
PHOTOS = SHARED / "photos"


@pytest.fixture
def photos_dir():
    """The third-party photos beside the checkout; skips the test where they are missing."""
    if not PHOTOS.is_dir():
        pytest.skip("../shared/photos is not here")
    return PHOTOS
