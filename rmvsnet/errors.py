"""User-facing errors.

Every problem caused by the user's input (a malformed file, a missing view, an impossible option)
is raised as :class:`InputError`. The CLI turns it into one line on stderr,
``rmvsnet: error: <file>: <what is wrong; what was expected>``, and exit code 2. Anything else is
an internal bug and keeps its traceback.
"""

from __future__ import annotations

import os

__all__ = ["InputError", "MEMORY_HINT", "RunNotice", "is_out_of_memory", "memory_error_message"]

#: What to do when a run does not fit in memory: the options of ``rmvsnet depth`` / ``reconstruct``
#: that shrink the peak (memory does not grow with D: the regularization streams over depth).
MEMORY_HINT = ("sweep the image in tiles with --max-memory GB (e.g. --max-memory 4), or reduce the image size "
               "with --scale (e.g. --scale 0.5), the planes warped per step with --chunk (e.g. --chunk 1) or the "
               "source views with --views")

# phrases of the allocation failures of torch (CPU and CUDA) and numpy
_OOM_PHRASES = ("not enough memory", "defaultcpuallocator", "out of memory", "can't allocate memory",
                "unable to allocate", "cannot allocate memory")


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


class RunNotice(UserWarning):
    """Something a user should know about a run that still succeeds (a view recomputed because its maps
    were made otherwise, a depth range that misses the scene): the CLI prints it as one line,
    ``rmvsnet: warning: <message>``."""


def is_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is an allocation failure (``MemoryError``, ``torch.OutOfMemoryError``, or the
    ``RuntimeError`` torch's CPU allocator raises: "DefaultCPUAllocator: not enough memory").

    Example:
        >>> is_out_of_memory(RuntimeError("[enforce fail at alloc_cpu.cpp:118] DefaultCPUAllocator: not enough "
        ...                               "memory: you tried to allocate 4000000000000 bytes."))
        True
        >>> is_out_of_memory(RuntimeError("shape mismatch"))
        False
    """
    if isinstance(exc, MemoryError):
        return True
    if type(exc).__name__ == "OutOfMemoryError":  # torch.OutOfMemoryError, without importing torch here
        return True
    if isinstance(exc, RuntimeError):
        text = str(exc).lower()
        return any(p in text for p in _OOM_PHRASES)
    return False


def memory_error_message(exc: BaseException) -> str:
    """One line for an allocation failure: what was asked for (when torch says) and :data:`MEMORY_HINT`.

    Example:
        >>> memory_error_message(RuntimeError("DefaultCPUAllocator: not enough memory: you tried to allocate "
        ...                                   "4000000000 bytes."))[:60]
        'out of memory (tried to allocate 4.0 GB); sweep the image in'
    """
    import re

    m = re.search(r"allocate (\d+) bytes", str(exc))
    if m is None:
        m2 = re.search(r"allocate ([\d.]+ [KMGT]i?B)", str(exc))
        asked = f" (tried to allocate {m2.group(1)})" if m2 else ""
    else:
        asked = f" (tried to allocate {int(m.group(1)) / 1e9:.1f} GB)"
    return f"out of memory{asked}; {MEMORY_HINT}"
