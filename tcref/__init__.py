"""tcref: a readable reference implementation of transform-consistency relocalization.

Kasper, Nobre, Heckman, Keivan, *Unsupervised Metric Relocalization Using Transform
Consistency Loss*, CoRL 2020. Each equation of the paper has one home here:

- ``tcref.se3``      SE(3)/SO(3) exp, log, hat, vee, inverse, action, adjoint
- ``tcref.camera``   pinhole projection, backprojection, intrinsics per pyramid level
- ``tcref.warp``     warping reference pixels into the query, bilinear sampling
- ``tcref.robust``   the Huber norm and its IRLS weight
- ``tcref.align``    inverse-compositional Gauss-Newton, one level and the pyramid
- ``tcref.guard``    the cost per valid pixel and the pyramid's guard (a deviation)
- ``tcref.starts``   the pyramid from several starts, the best end kept (a deviation)
- ``tcref.losses``   transform consistency and transform accuracy losses
- ``tcref.net``      the DispNet-like feature + saliency network
- ``tcref.data``     reading the bundled dataset ``data_small/``
- ``tcref.register`` a user's own RGB-D pair of any size -> ``T_q_r`` (``tcref.registration``)

Run ``python -m tcref --help`` for the command line.
"""

__version__ = "0.1.0"

# The paper's method as files that import only torch and each other (relative imports), to copy as they are
# into a folder of one's own: SE(3), the camera and the warp, the Huber weight, the Gauss-Newton step's solve,
# the reference registration (one level and the pyramid), the losses, and their argument checks.
COPY_SET = ("checks.py", "se3.py", "camera.py", "warp.py", "robust.py", "solver.py", "align.py", "losses.py")


def __getattr__(name):
    """``tcref.register`` and ``tcref.Registration``, imported at their first use (``import tcref`` stays light)."""
    if name in ("register", "Registration"):
        from tcref import registration

        return getattr(registration, name)
    raise AttributeError(f"module 'tcref' has no attribute {name!r}")
