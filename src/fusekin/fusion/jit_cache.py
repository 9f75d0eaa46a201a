"""Numba's on-disk cache of the filter's kernels, kept fresh across the files that compile into each other.

Numba (``cache=True``) keys a compiled function on the source of its own file only. The compiled event
loop (:mod:`.loop`) and the kernels of :mod:`.smoother` and :mod:`.noise` call the kernels of
:mod:`.kernels`, which numba compiles *into* them: after an edit of ``kernels.py`` alone, the cached
loop would still run the old kernels (seen while developing: the loop and ``step`` disagreed by
1e-15 m until the cache was cleared). Here the freshness stamp of every cached function of
``fusekin/fusion/`` is the hash of all of :data:`KERNEL_SOURCES` together, so any edit of any of
them recompiles them all. Other packages' numba functions keep numba's own locators.

This uses numba's cache-locator classes (``numba.core.caching``, numba >= 0.60), an internal but
stable interface; should it change, :func:`install` leaves numba's default in place (a stale cache is
then possible after editing the sources by hand, never after installing a release, whose files are
all new).
"""
from __future__ import annotations

import functools
import hashlib
import os

_HERE = os.path.dirname(os.path.abspath(__file__))

#: The modules of this folder with cached kernels (tests/test_loop.py checks the list is complete).
KERNEL_SOURCES = ("kernels.py", "loop.py", "smoother.py", "noise.py")


def sources_stamp(paths) -> bytes:
    """The SHA-256 of the files ``paths``, in order (their bytes, each preceded by its length)."""
    h = hashlib.sha256()
    for p in paths:
        data = open(p, "rb").read()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.digest()


@functools.lru_cache(maxsize=None)
def _stamp(stats: tuple) -> bytes:
    return sources_stamp([os.path.join(_HERE, name) for name in KERNEL_SOURCES])


def _current_stamp() -> bytes:
    # re-hashed when a file's mtime or size changes, as numba does for its own stamp
    paths = [os.path.join(_HERE, name) for name in KERNEL_SOURCES]
    return _stamp(tuple((os.stat(p).st_mtime_ns, os.stat(p).st_size) for p in paths))


class _AllKernelSources:
    """Locator mixin: only for this folder's functions, stamped by all the kernel sources."""

    def get_source_stamp(self):
        return ("fusekin-kernel-sources", _current_stamp())

    @classmethod
    def from_function(cls, py_func, py_file):
        if os.path.dirname(os.path.abspath(py_file)) != _HERE:
            return None
        return super().from_function(py_func, py_file)


def install() -> bool:
    """Put the locators first in numba's list (idempotent); False where numba's interface differs."""
    try:
        from numba.core import caching
        bases = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator, caching.UserWideCacheLocator)
        classes = caching.CacheImpl._locator_classes
    except (ImportError, AttributeError):
        return False
    ours = [c for c in classes if issubclass(c, _AllKernelSources)]
    if not ours:
        ours = [type(f"KernelSources{b.__name__}", (_AllKernelSources, b), {}) for b in bases]
        classes[0:0] = ours
    return True


INSTALLED = install()
