r"""numba's ``njit`` for the compiled backend, with an on-disk cache that knows all of its sources.

numba's cache (``cache=True``) keys a compiled function by the source file that defines it,
but the machine code of a function also holds the functions it calls, compiled in: edit
``update.py`` and a cache keyed by ``level.py`` alone would keep running the old update.
:class:`PackageLocator` keys every function of this package by the hash of *all* its ``.py``
files, so that an edit anywhere here recompiles everything that may contain it. (The
constants the loops use are not in these files: they arrive as arguments, ``level.Settings``.)
The cache lives in ``tcref/compiled/__pycache__`` (``NUMBA_CACHE_DIR`` is not used for these
files); where that folder is not writable (an installed, unchanging copy), numba's own locators
take over. Registered by extending numba's list of locators (numba 0.68, pinned).
"""

import hashlib
from pathlib import Path

from numba import njit
from numba.core.caching import CacheImpl, InTreeCacheLocator

PACKAGE = Path(__file__).resolve().parent
# The floating-point liberties of the pixel loops: sums may be reordered (so that the channel loops
# vectorise), multiplications fused; NaN and infinity keep their meaning (no "nnan", "ninf").
FAST = {"contract", "reassoc", "nsz", "arcp"}


class PackageLocator(InTreeCacheLocator):
    """numba's in-tree cache locator for the files of this package, stamped with all of their sources."""

    @classmethod
    def from_function(cls, py_func, py_file):
        if Path(py_file).resolve().parent != PACKAGE:
            return None
        return super().from_function(py_func, py_file)

    def get_source_stamp(self):
        return source_stamp()


def source_stamp():
    """The SHA-256 of every ``.py`` file of this package, in name order (hex)."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


if PackageLocator not in CacheImpl._locator_classes:
    CacheImpl._locator_classes.insert(0, PackageLocator)  # numba 0.68: the locators tried in order


def jit(function=None, fast=False):
    """``njit(cache=True, error_model="numpy")``, with ``fastmath=FAST`` if ``fast`` (for the pixel loops)."""
    options = dict(cache=True, error_model="numpy", fastmath=FAST) if fast else dict(cache=True, error_model="numpy")
    return njit(**options) if function is None else njit(**options)(function)
