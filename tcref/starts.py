r"""Several starts: the registration pyramid from several poses, keeping per pair the best end.

A deviation from the paper, which starts every registration at the identity. The plain
pyramid's coarse levels can pull even a start near the truth away; with the guard
(``tcref.guard.cost_guard``) such a start is kept, so starts spread over the likely poses
find more pairs (``data_small/models/FINDINGS.md``, "The guard and several starts"). :func:`align_from_starts`
runs the pyramid from each start and keeps, per pair, the end of lowest cost per valid pixel
at level 0,

.. math::
    k^* = \arg\min_k \bar E_0(T^{(k)}), \qquad \bar E_0(T) = E_0(T) / |V_0(T)|
    \quad (\texttt{tcref.guard.mean_cost}),

the ``cost`` confidence of ``tcref.confidence``, which separates successes from failures best.
:data:`START_GRID` holds the 9 starts that ``python -m tcref evaluate --multistart`` uses
(chosen on the validation town against 1 and 5 starts, with and without the guard:
``data_small/models/validation/several_starts.txt``).
"""

import torch

from tcref.align import GAMMA, align_pyramid
from tcref.checks import check_tensor
from tcref.guard import mean_cost


def start_grid(across=(-0.8, 0.0, 0.8), along=(-1.5, 0.0, 1.5)):
    """Starting poses ``T_q_r`` ``(K, 4, 4)`` float64 for :func:`align_from_starts`: the identity first, then every
    other translation of a grid ``across`` the road (camera x, metres) and ``along`` it (camera z).

    The default 3 × 3 grid spans about one standard deviation of the true poses of the validation town's pairs
    (``make-data --seed 3``: 0.82 m in x, 1.39 m in z, 0.02 m in y; their yaw 5.2°, not spread here).
    """
    offsets = [(0.0, 0.0)] + [(x, z) for x in across for z in along if (x, z) != (0.0, 0.0)]
    T = torch.eye(4, dtype=torch.float64).repeat(len(offsets), 1, 1)
    T[:, 0, 3], T[:, 2, 3] = (torch.tensor(c, dtype=torch.float64) for c in zip(*offsets))
    return T


START_GRID = start_grid()  # (9, 4, 4): the identity, then the other eight translations of the grid


def align_from_starts(F_r, S_r, D_r, K_r, F_q, S_q, K_q, starts, iterations=(16, 12, 8, 4), gamma=GAMMA,
                      backend="auto", guard=None):
    r"""``tcref.align.align_pyramid`` from each of ``K`` starting poses; per pair, the run whose last pose has the
    lowest ``tcref.guard.mean_cost`` at level 0 (module docstring).

    Args:
        as ``align_pyramid``, with ``starts`` ``(K, 4, 4)``, the starting poses ``T_q_r`` of every pair, or
            ``(K, B, 4, 4)``, each pair's own (a keypoint method's answer beside the identity, say); ties keep
            the earlier start. ``guard``: ``align_pyramid``'s, for every run, or a list of ``K``, one per start.

    Returns:
        iterates: the ``sum(iterations)`` poses ``(B, 4, 4)`` of the run kept for each pair, coarsest level first.
        kept: ``(B,)`` the index of the start kept.
    """
    check_tensor(starts, "starts", (4, 4))
    B = F_r[0].shape[0]
    if starts.dim() not in (3, 4) or len(starts) == 0 or (starts.dim() == 4 and starts.shape[1] != B):
        raise ValueError(f"starts: expected shape (K, 4, 4) or (K, {B}, 4, 4) with K >= 1, got {tuple(starts.shape)}")
    guards = list(guard) if isinstance(guard, (list, tuple)) else [guard] * len(starts)
    if len(guards) != len(starts):
        raise ValueError(f"guard: expected one rule per start ({len(starts)}), got {len(guards)}")
    runs = [align_pyramid(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init=start.to(F_r[0]).expand(B, 4, 4),
                          iterations=iterations, gamma=gamma, backend=backend, guard=rule)
            for start, rule in zip(starts, guards)]
    level_0 = (F_r[0], None if S_r is None else S_r[0], D_r, K_r, F_q[0], None if S_q is None else S_q[0], K_q)
    with torch.no_grad():
        costs = torch.stack([mean_cost(*level_0, run[-1], gamma)[0] for run in runs], 1)  # (B, K)
    kept = costs.argmin(1)  # (B,): the first of equal costs
    pairs = torch.arange(B, device=kept.device)
    return [torch.stack(poses, 1)[pairs, kept] for poses in zip(*runs)], kept
