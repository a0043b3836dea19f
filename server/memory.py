"""Give the heap memory the server has freed back to the operating system.

glibc keeps what Python and numpy free (a REST completion's arrays, a dropped
client's queued replies, a closed session's buffers) for reuse, so each burst of
work would leave the process at its peak RSS for good (measured: three rounds of
cancelled 900-frame REST completions, +90 MB without, +30 MB with).
``malloc_trim`` returns the free pages (about 1 ms on a 500 MB heap; the engine
alone frees some 2-6 MB of activations per window of each batch); elsewhere than
glibc it is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util

try:
    _trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
except (OSError, AttributeError):  # not glibc
    _trim = None


def release() -> None:
    if _trim is not None:
        _trim(0)
