"""The compiled backend of ``tcref.align`` (``backend="compiled"``): numba loops for CPU tensors.

``level`` runs a level's iterations and their backward pass over the pixel passes of
``pixels`` and ``pixels_backward`` and the 6×6 step of ``update``; ``jit`` is their decorator
and cache. ``tcref.unrolled`` calls them.
"""
