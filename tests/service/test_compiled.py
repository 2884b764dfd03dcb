"""The compiled loops' decorator: cached where numba can write a cache, and still
compiled where it cannot."""

from __future__ import annotations

import numpy as np
import pytest
from numba.core import caching

from service.compiled import compiled


def _total(values: np.ndarray) -> float:
    out = 0.0
    for v in values:
        out += v
    return out


def test_a_compiled_loop_is_cached_and_releases_the_lock() -> None:
    loop = compiled(_total)
    assert loop(np.arange(5.0)) == 10.0
    assert loop.targetoptions["nogil"] is True
    assert loop._cache is not None and type(loop._cache).__name__ == "FunctionCache"


def test_with_no_writable_cache_location_the_loop_compiles_uncached(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # No locator at all: numba's cached njit raises at decoration time.
    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])
    with pytest.raises(RuntimeError, match="no locator"):
        from numba import njit

        njit(cache=True)(_total)
    loop = compiled(_total)
    assert loop(np.arange(4.0)) == 6.0
    assert type(loop._cache).__name__ == "NullCache"
