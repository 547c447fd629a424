"""The exceptions the engine raises. Every one is a :class:`LegibleError`,
and also the built-in exception a Python user would catch for that kind of
problem, so ``except FileNotFoundError`` and ``except ValueError`` work."""


class LegibleError(Exception):
    """Base class of every error raised by legible."""


class LegibleFileNotFoundError(LegibleError, FileNotFoundError):
    """A model, set or data file does not exist."""


class LegibleOSError(LegibleError, OSError):
    """A file exists but could not be read."""


class LegibleValueError(LegibleError, ValueError):
    """A model file, set file, state or argument is invalid; the message
    names the file, policy, node or argument and what is wrong with it."""


class LegibleTypeError(LegibleError, TypeError):
    """An argument has the wrong type or dtype (no lossy cast is ever made
    silently)."""


__all__ = [
    "LegibleError",
    "LegibleFileNotFoundError",
    "LegibleOSError",
    "LegibleValueError",
    "LegibleTypeError",
]
