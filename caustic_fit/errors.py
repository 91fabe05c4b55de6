"""The library's two errors; the command line turns them into exit codes 2 and 1."""

__all__ = ["InputError", "NoRidgesFound", "OutlineNotFound", "OutlineOffPhoto", "RunError"]


class InputError(ValueError):
    """Bad input: a malformed spec, an impossible wall or source, a bad file."""


class RunError(RuntimeError):
    """The work ran but failed: a fit that did not converge, a photo with no caustic."""


class OutlineNotFound(RunError):
    """No outline of the caustic plane was found in a photo (it can be given by hand)."""


class NoRidgesFound(RunError):
    """No caustic ridges in the outline, or too few on the best-fitting model caustic (a
    wrong outline, or orders the model does not draw as the photo shows them)."""


class OutlineOffPhoto(InputError):
    """An outline given by hand whose centre lies off the photo."""
