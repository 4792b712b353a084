"""The cache of ``tcref.compiled`` (``tcref.compiled.jit``) follows an edit of a callee in another file.

Each case copies ``tcref/`` into a temporary folder and runs, in fresh processes, the backward pass of
the Huber weighting (``pixels_backward.weigh_backward``) whose value holds ``pixels.huber_weight``, a
function of another file, compiled in: ``d_S_q`` is the Huber weight of :math:`\\lVert r \\rVert^2 = 4`,
:math:`\\gamma = 1`, i.e. 0.5, and 1.0 once the copy's ``huber_weight`` is doubled. numba's own stamps
(of ``pixels_backward.py`` alone) would serve the cached 0.5.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import tcref

PROBE = """
import numpy as np
from tcref.compiled import jit, pixels_backward

assert jit.PACKAGE.is_relative_to({copy!r}), jit.PACKAGE  # the copy, not the tree under test
one, zero = np.ones(1, {dtype!r}), np.zeros(1, {dtype!r})
d_S_q = np.empty(1)
pixels_backward.weigh_backward(one, one, 4 * one, np.zeros((2, 1)), one, 1.0, one, np.zeros((2, 1)), np.zeros(1),
                               d_S_q, np.empty((2, 1)), np.empty(1))
print(d_S_q[0])
"""
HUBER = "    return gamma / math.sqrt(max(squared, gamma * gamma))\n"


@pytest.fixture
def copy(tmp_path):
    shutil.copytree(Path(tcref.__file__).parent, tmp_path / "tcref", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def run(copy, dtype="float64", **environment):
    """The probe's ``d_S_q`` in a fresh process on the copy, and whether it announced a compilation."""
    env = {**os.environ, "PYTHONPATH": str(copy), "NUMBA_CACHE_DIR": "", **environment}
    done = subprocess.run([sys.executable, "-c", PROBE.format(copy=str(copy), dtype=dtype)], cwd=copy, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return float(done.stdout), "tcref: compiling the solver's loops" in done.stderr


def edit_huber_weight(copy):
    pixels = copy / "tcref" / "compiled" / "pixels.py"
    source = pixels.read_text()
    assert source.count(HUBER) == 1
    pixels.write_text(source.replace(HUBER, HUBER.replace("return gamma", "return 2 * gamma")))


def test_an_edit_of_a_callee_in_another_file_recompiles(copy):
    assert run(copy) == (0.5, True)
    assert run(copy) == (0.5, False)  # cached: loaded, not compiled, and silent
    edit_huber_weight(copy)
    assert run(copy) == (1.0, True)
    assert run(copy) == (1.0, False)


def test_a_process_that_finds_cached_code_compiles_another_specialisation_silently(copy):
    """Only the first process after a fresh copy or an edit announces (a notebook kernel that compiles the float32
    loops after a test compiled the float64 ones must not print to its stored stderr)."""
    assert run(copy) == (0.5, True)
    assert run(copy, dtype="float32") == (0.5, False)


def test_where_the_cache_folder_cannot_be_written_nothing_is_cached(copy):
    """A ``__pycache__`` that is a file stands for a read-only install (numba would use its per-user folder)."""
    (copy / "tcref" / "compiled" / "__pycache__").write_text("")
    user_cache = copy / "user_cache"  # numba's per-user folder, on Linux
    assert run(copy, XDG_CACHE_HOME=str(user_cache)) == (0.5, True)
    edit_huber_weight(copy)
    assert run(copy, XDG_CACHE_HOME=str(user_cache)) == (1.0, True)
    assert not list(user_cache.rglob("*.nbi"))


def test_with_numba_cache_dir_set_nothing_is_cached(copy):
    numba_cache = copy / "numba_cache"
    assert run(copy, NUMBA_CACHE_DIR=str(numba_cache)) == (0.5, True)
    edit_huber_weight(copy)
    assert run(copy, NUMBA_CACHE_DIR=str(numba_cache)) == (1.0, True)
    assert not list(numba_cache.rglob("*.nbi")) and not list((copy / "tcref" / "compiled").rglob("*.nbi"))
