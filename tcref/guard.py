r"""The cost per valid pixel, and the pyramid's guard built on it (deviations from the paper).

:func:`mean_cost` is the cost of Eq. (photometric-error) per valid pixel,

.. math::
    \bar E(T) = E(T) / |V(T)|, \qquad
    E(T) = \sum_{u \in V(T)} S_r(u)\, S_q(u')\, \rho_\gamma(\lVert F_q(u') - F_r(u) \rVert),

with :math:`V(T)` the valid reference pixels at the pose (``tcref.warp``). Per valid pixel,
because a pose that moves the reference out of view lowers the sum. It scores a result without
the ground truth: the guard below, several starts (``tcref.starts``) and the ``cost`` confidence
(``tcref.confidence``) use it.

**The guard** (:func:`cost_guard`, passed as ``tcref.align.align_pyramid(..., guard=cost_guard)``;
off by default). A coarse level's cost has its own minima, and from any start the pyramid's two
coarsest levels can walk to them, away from a good start. The guard keeps level :math:`l`'s
result :math:`T'` (for :math:`l \geq 1`) only where it does not raise the cost per valid pixel
at the next finer level,

.. math::
    \bar E_{l-1}(T') \leq \bar E_{l-1}(T),

with :math:`T` the pose the level started from; elsewhere the level stays at :math:`T`. It
matters where the start is good (a prior, several starts); from the identity it changes little.
Its measurements are in ``data_small/models/FINDINGS.md``.
"""

import torch

from tcref.align import GAMMA, photometric_terms


def mean_cost(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r, gamma=GAMMA):
    r"""The cost of Eq. (photometric-error) per valid pixel, :math:`E(T) / |V(T)|`, and :math:`|V(T)|`.

    Args:
        as ``tcref.align.photometric_error``: one level's inputs and the pose ``T_q_r`` ``(B, 4, 4)``.

    Returns:
        mean: ``(B,)``, ``inf`` where no pixel is valid. count: ``(B,)`` valid reference pixels
        (positive depth, in front of the query, inside it; ``tcref.warp.warp_coords``).
    """
    cost, _, _, valid = photometric_terms(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r, gamma)
    count = valid.flatten(1).sum(1)  # (B,)
    return torch.where(count > 0, cost / count.clamp(min=1), torch.inf), count


def cost_guard(finer, start, end, gamma=GAMMA):
    r"""The guard's rule (module docstring): keep a level's ``end`` where :math:`\bar E_{l-1}(\text{end}) \le
    \bar E_{l-1}(\text{start})`.

    Args:
        finer: the next finer level's ``(F_r, S_r, D_r, K_r, F_q, S_q, K_q)``, as ``tcref.align.align``'s.
        start, end: ``(B, 4, 4)`` the level's first and last pose ``T_q_r``.
        gamma: Huber threshold, in feature units.

    Returns:
        ``(B,)`` bool, True where the level's result is kept. Not differentiated.
    """
    with torch.no_grad():
        return mean_cost(*finer, end, gamma)[0] <= mean_cost(*finer, start, gamma)[0]
