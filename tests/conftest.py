"""Unit tests run on small tensors, where one thread per pytest worker is fastest (with
`pytest -n 2` on two cores, two threads each would contend; measured 5-10x slower).

Under pytest-xdist the controller compiles the solver's numba loops before the workers start
(:func:`pytest_configure`, where pytest does not capture output, so that the line ``tcref.compiled.jit``
prints on compiling shows), since workers that compiled them at the same time would write the same cache
files (``tcref/compiled/__pycache__``) concurrently; with a warm cache this loads in about a second. In a
single process nothing is compiled ahead: each kind of loop (float32 or float64, forward or backward)
compiles at the first test that needs it, inside the time pytest reports, and a line says so when the
cache holds no code yet (a fresh clone, an edited loop). Where numba's cache is off
(``tcref.compiled.jit.CACHE_OFF``) every process compiles its own, and nothing is done here.
"""

import torch

torch.set_num_threads(1)


def pytest_configure(config):
    if hasattr(config, "workerinput"):
        return  # an xdist worker: the controller has compiled the loops
    from tcref.compiled import jit

    if jit.CACHE_OFF is not None:
        return
    if not config.getoption("numprocesses", None):
        if jit.cache_is_empty():
            print(f"tcref: the first tests that need the solver's loops compile them (numba, once: {jit.COST}; "
                  f"counted in the time pytest reports)")
        return
    from tcref import align
    from tcref.bench import analytic_scene

    for dtype in (torch.float32, torch.float64):  # the forward and the backward loops, in both dtypes
        scene = analytic_scene(batch=1, height=8, width=10, dtype=dtype)
        F_q = scene["F_q"].requires_grad_(True)
        T = align.align(scene["F_r"], None, scene["D_r"], scene["K"], F_q, None, scene["K"], iterations=1,
                        backend="compiled")[-1]
        T.sum().backward()
