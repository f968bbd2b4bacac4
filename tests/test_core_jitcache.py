"""numba's disk cache must not serve a kernel compiled from an older helper module.

Each case is a fresh package in a temporary directory: a ``register_jitable`` helper in
``dep.py``, a cached njit kernel in ``kern.py`` that inlines it. The kernel is run in one
process (compiled, cached), ``dep.py`` is edited, and run again in a new process.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import formation_core
from formation_core import dmpc
from formation_core.jitcache import sources_digest, stamp_with_sources

DEP = '''
from numba.extending import register_jitable

@register_jitable
def bump(x):
    return x + {inc}
'''

KERN = '''
import numba
from pkg import dep
from formation_core.jitcache import stamp_with_sources

@numba.njit(cache=True)
def kernel(x):
    return dep.bump(x)

if {stamp}:
    stamp_with_sources(kernel, [dep.__file__])
'''


def _run(root: Path) -> float:
    out = subprocess.run([sys.executable, "-c", "from pkg import kern; print(kern.kernel(1.0))"],
                         cwd=root, capture_output=True, text=True, timeout=120, check=True)
    return float(out.stdout.strip())


def _package(root: Path, stamp: bool) -> Path:
    pkg = root / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "dep.py").write_text(DEP.format(inc="1.0"))
    (pkg / "kern.py").write_text(KERN.format(stamp=stamp))
    return pkg


@pytest.mark.parametrize("stamp", [False, True])
def test_an_edit_to_an_inlined_helper_recompiles_only_when_stamped(tmp_path: Path,
                                                                    stamp: bool) -> None:
    pkg = _package(tmp_path, stamp)
    assert _run(tmp_path) == 2.0
    assert list((pkg / "__pycache__").glob("kern.kernel-*.nbi")), "the kernel was cached"
    (pkg / "dep.py").write_text(DEP.format(inc="2.0"))  # same size: a one-digit edit
    # numba alone serves the stale machine code (the reason jitcache exists); stamped, the
    # edit runs
    assert _run(tmp_path) == (3.0 if stamp else 2.0)
    assert _run(tmp_path) == (3.0 if stamp else 2.0)  # and the new code is cached in turn


def test_digest_changes_with_content_not_with_order(tmp_path: Path) -> None:
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 2\n")
    d = sources_digest([a, b])
    assert sources_digest([b, a]) == d
    b.write_text("y = 3\n")
    assert sources_digest([a, b]) != d


def test_without_numba_cache_internals_the_disk_cache_is_turned_off() -> None:
    class Plain:  # a dispatcher whose cache has no `_cache_file` (another numba)
        _cache = object()

    d = Plain()
    assert stamp_with_sources(d, []) is False
    from numba.core.caching import NullCache

    assert isinstance(d._cache, NullCache)


def test_every_module_inlined_into_the_solver_stamps_its_cache() -> None:
    # a new module with register_jitable / overload code must join dmpc.KERNEL_SOURCES
    root = Path(formation_core.__file__).parent
    jitted = {p.name for p in root.glob("*.py")
              if re.search(r"^@(register_jitable|overload)", p.read_text(), re.M)}
    assert jitted == {Path(f).name for f in dmpc.KERNEL_SOURCES}
    for d in dmpc.KERNEL_DISPATCHERS:
        stamp = d._cache._cache_file._source_stamp
        assert stamp[1] == sources_digest(dmpc.KERNEL_SOURCES), d
