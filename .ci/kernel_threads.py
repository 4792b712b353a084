"""IPython startup file for CI's second notebook pass: every kernel computes with
``TCREF_THREADS`` torch threads, whatever its notebook asks for.

``.ci/run`` copies this file into ``$IPYTHONDIR/profile_default/startup/`` of a temporary
IPython folder, so only the kernels nbval starts in that pass run it; JupyterLab and the
first pass never see it. The notebooks call ``torch.set_num_threads(1)`` in their first
cell; here that call keeps the thread count of ``TCREF_THREADS``, so that the pass
really runs another summation order and shows which stored outputs depend on it.
"""

import os

if os.environ.get("TCREF_THREADS"):
    import torch

    _THREADS = int(os.environ["TCREF_THREADS"])
    _set_num_threads = torch.set_num_threads
    _set_num_threads(_THREADS)
    torch.set_num_threads = lambda threads: _set_num_threads(_THREADS)
