"""numba's ``register_jitable`` without importing numba where nothing is compiled.

The model's formulas (vehicle, threats, constraints) run as plain numpy in the vehicle
processes, the clock and the report, and compiled by numba inside the DMPC kernel. A vehicle
process that imported numba (and scipy) measured 0.85 s of imports and 67 MB private memory,
against 0.26 s and 25 MB without (benchmarks/bench_memory.py --processes), so: this
decorator only notes the function, and `register_pending` (called by dmpc, which compiles
the kernel, before anything is compiled) hands every noted function to numba. Once numba
is loaded, later decorations register at once. The function itself is returned unchanged,
as numba's decorator does.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

_PENDING: list[tuple[Callable[..., Any], dict[str, Any]]] = []


def _numba_register(fn: Callable[..., Any], options: dict[str, Any]) -> None:
    from numba.extending import register_jitable as numba_register_jitable

    numba_register_jitable(**options)(fn) if options else numba_register_jitable(fn)


def register_jitable(fn: F | None = None, **options: Any) -> Any:
    """``@register_jitable`` or ``@register_jitable(inline=...)``, as numba's."""

    def mark(f: F) -> F:
        if "numba" in sys.modules:
            _numba_register(f, options)
        else:
            _PENDING.append((f, options))
        return f

    return mark(fn) if fn is not None else mark


def register_pending() -> None:
    """Register every noted function with numba (imports numba); idempotent."""
    while _PENDING:
        fn, options = _PENDING.pop(0)
        _numba_register(fn, dict(options))
