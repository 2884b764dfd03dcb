"""The one decorator of the service's compiled loops (numba).

``compiled`` is ``numba.njit`` with the interpreter lock released (``nogil``, so a
loop runs beside onnxruntime and other requests as numpy does) and an on-disk cache of
the machine code, so a process after the first loads it instead of compiling. numba
keeps that cache beside the sources where they are writable, else under the user's
cache directory (``~/.cache/numba``, or ``NUMBA_CACHE_DIR``). Where neither can be
written (a read-only install and home), a loop is compiled without the cache: each
process then compiles it once, at the predictor's warm-up, instead of failing to
import.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, TypeVar, cast

from numba import njit

logger = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., Any])


def compiled(func: F) -> F:
    """``func`` as a compiled loop (see the module docstring)."""
    try:
        return cast(F, njit(cache=True, nogil=True)(func))
    except RuntimeError as exc:  # numba found no writable cache location
        logger.debug("%s compiled without a cache: %s", func.__qualname__, exc)
        return cast(F, njit(nogil=True)(func))
