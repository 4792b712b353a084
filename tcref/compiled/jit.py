r"""numba's ``njit`` for the compiled backend, with an on-disk cache that cannot serve an edited callee stale.

numba's cache (``cache=True``) keys a compiled function by the stamp of the one file that defines
it, but the machine code of a function also holds the functions it calls, compiled in: edit
``pixels.py`` and numba would keep serving ``pixels_backward.py``'s cached loops with the old
``huber_weight`` inside. So, once per process, before any compiled function can be loaded (this
module is imported by every module of the package before it defines one), the SHA-256 of all of the
package's ``.py`` files is compared with the stamp ``__pycache__/sources.sha256``; where they differ,
numba's cache files of the package (``__pycache__/*.nbi``, ``*.nbc``) are removed, then the new stamp
is written, and everything recompiles from the sources as they are. (The constants the loops use are
not in these files: they arrive as arguments, ``level.Settings``.)

This relies only on numba's documented behaviour: with ``NUMBA_CACHE_DIR`` unset, a function's cache
lives in the ``__pycache__`` folder beside its file when that folder can be written. Elsewhere (numba's
per-user or ``NUMBA_CACHE_DIR`` folders) this package could not clear its files surely, so where
``NUMBA_CACHE_DIR`` is set or ``__pycache__`` cannot be written (a read-only install), the loops compile
in every process and nothing is cached (``CACHE_OFF`` says why). A process that was already running
when a file changed still runs (and may cache) the code it imported.

The first compilation prints one line to stderr (:data:`ANNOUNCEMENT`), through numba's event API
(``numba:compile`` starts only where no cached code was found): in a process that found the cache
empty (a fresh copy, an edited source) or off. A process that finds cached code and compiles one
more specialisation (another dtype, another CPU name) stays silent, so that a notebook's stored
outputs do not depend on which process compiled first.
"""

import hashlib
import sys
from pathlib import Path

import numba
from numba import njit
from numba.core import event

PACKAGE = Path(__file__).resolve().parent
# The floating-point liberties of the pixel loops: sums may be reordered (so that the channel loops
# vectorise), multiplications fused; NaN and infinity keep their meaning (no "nnan", "ninf").
FAST = {"contract", "reassoc", "nsz", "arcp"}


def source_stamp():
    """The SHA-256 of every ``.py`` file of this package, in name order (hex)."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def prepare_cache():
    """Make numba's cache in the package's ``__pycache__`` hold only code of the current sources: where the
    stamp there is not :func:`source_stamp`, remove numba's files, then write the stamp.

    Returns:
        ``None`` when the cache may be used, else why not (``NUMBA_CACHE_DIR`` set, the folder not writable).
    """
    if numba.config.CACHE_DIR:
        return "NUMBA_CACHE_DIR is set"
    folder = PACKAGE / "__pycache__"
    stamp, stamp_file = source_stamp(), folder / "sources.sha256"
    try:
        folder.mkdir(exist_ok=True)
        if stamp_file.is_file() and stamp_file.read_text() == stamp:
            return None
        for path in [*folder.glob("*.nbi"), *folder.glob("*.nbc")]:
            path.unlink(missing_ok=True)
        stamp_file.write_text(stamp)  # last: a stamp cut short by a crash differs, and clears again
    except OSError as error:
        return f"{folder} cannot be written ({type(error).__name__})"
    return None


CACHE_OFF = prepare_cache()


def cache_is_empty():
    """Whether the cache is on and holds no compiled function yet (a fresh copy, or just after an edit)."""
    return CACHE_OFF is None and not any((PACKAGE / "__pycache__").glob("*.nbi"))


ANNOUNCE = CACHE_OFF is not None or cache_is_empty()  # decided at import, before this process compiles anything
# Measured (tcref/compiled/README.md): each kind of loop compiles at its first use, a float32 forward pass in
# about 20 s of one core, its backward pass and each pass in float64 in about 15 s more each.
COST = "about 20 s for a first registration, about 15 s more for a backward pass or float64"
ANNOUNCEMENT = "tcref: compiling the solver's loops (numba, " + (
    f"once: {COST})" if CACHE_OFF is None else f"{COST}; not cached: {CACHE_OFF})")


class Announcer(event.Listener):
    """Prints :data:`ANNOUNCEMENT` to stderr when the first function of this package starts compiling."""

    announced = False

    def on_start(self, notice):
        function = getattr(notice.data["dispatcher"], "py_func", None)  # a dispatcher of another kind may have none
        if ANNOUNCE and not self.announced and getattr(function, "__module__", "").startswith(__package__ + "."):
            self.announced = True
            print(ANNOUNCEMENT, file=sys.stderr, flush=True)

    def on_end(self, notice):
        pass


event.register("numba:compile", Announcer())


def jit(function=None, fast=False):
    """``njit(cache=CACHE_OFF is None, error_model="numpy")``, with ``fastmath=FAST`` if ``fast`` (the pixel loops)."""
    options = dict(cache=CACHE_OFF is None, error_model="numpy")
    if fast:
        options["fastmath"] = FAST
    return njit(**options) if function is None else njit(**options)(function)
