"""numba's on-disk cache, keyed by every source a compiled function inlines.

numba stamps a cached function with its own file's modification time and size only. The
solver is compiled in dmpc.py from ``register_jitable`` functions of other modules
(optimizers.py, constraints.py, threats.py, vehicle.py), so after an edit to one of those
alone numba would load the stale machine code and the edit would silently not run.
:func:`stamp_with_sources` adds a digest of those files to the stamp: a changed source makes
the old cache entry stale, and numba recompiles and overwrites it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def sources_digest(paths: Iterable[str | Path]) -> str:
    """SHA-256 over the files' names and contents (order-independent)."""
    h = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def stamp_with_sources(dispatcher: Any, paths: Iterable[str | Path]) -> bool:
    """Make ``dispatcher``'s cache entry depend on ``paths`` too; True if it could.

    Uses numba's cache internals (``Dispatcher._cache._cache_file._source_stamp``, stable
    since numba 0.49). Where they are not found, the dispatcher's disk cache is turned off:
    slower start-up, never stale code.
    """
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is None or not hasattr(cache_file, "_source_stamp"):
        from numba.core.caching import NullCache

        dispatcher._cache = NullCache()
        return False
    cache_file._source_stamp = (cache_file._source_stamp, sources_digest(paths))
    return True
