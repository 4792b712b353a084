"""Unit tests run on small tensors, where one thread per pytest worker is fastest (with
`pytest -n 2` on two cores, two threads each would contend; measured 5-10x slower).

Under pytest-xdist, the controller compiles the solver's numba loops once, before the workers
start (:func:`pytest_configure`): workers that compiled them at the same time would write the
same cache files (``tcref/compiled/__pycache__``) concurrently. With a warm cache this loads in
about a second; without xdist nothing is done here (a single process cannot race).
"""

import torch

torch.set_num_threads(1)


def pytest_configure(config):
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", None):
        return  # an xdist worker, or no workers at all
    from tcref import align
    from tcref.bench import analytic_scene

    for dtype in (torch.float32, torch.float64):  # the forward and the backward loops, in both dtypes
        scene = analytic_scene(batch=1, height=8, width=10, dtype=dtype)
        F_q = scene["F_q"].requires_grad_(True)
        T = align.align(scene["F_r"], None, scene["D_r"], scene["K"], F_q, None, scene["K"], iterations=1,
                        backend="compiled")[-1]
        T.sum().backward()
