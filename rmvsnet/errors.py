"""User-facing errors.

Every problem caused by the user's input (a malformed file, a missing view, an impossible option)
is raised as :class:`InputError`. The CLI turns it into one line on stderr,
``rmvsnet: error: <file>: <what is wrong; what was expected>``, and exit code 2. Anything else is
an internal bug and keeps its traceback.
"""

from __future__ import annotations

import os

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad user input, optionally tied to a file.

    Example:
        >>> str(InputError("what is wrong; what was expected", path="scene/pair.txt"))
        'scene/pair.txt: what is wrong; what was expected'
    """

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.message = message
        super().__init__(message if self.path is None else f"{self.path}: {message}")
