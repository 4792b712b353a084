"""tcref.guard: the cost per valid pixel, and the pyramid's guard that keeps a level only where it lowers it.

Scenes from ``tcref.bench.analytic_scene`` (the true pose an exact, zero-cost minimum), as in
``tests/test_align.py``, whose helpers these tests share.
"""

import math

import pytest
import torch

from tcref import align, camera
from tcref.bench import analytic_scene
from tcref.guard import cost_guard, mean_cost
from test_align import BACKENDS, errors, level_args, offsets, pyramid_args


def misleading_coarsest_level(scene):
    """``pyramid_args`` with the query's coarsest level (20×12) shifted by 2 pixels (16 px at 160×96): a level
    whose minimum is away from the truth, as the coarse levels of a network can be."""
    args = list(pyramid_args(scene))
    args[4] = args[4][:3] + [torch.roll(args[4][3], 2, dims=-1)]
    return args


def test_guard_changes_nothing_where_every_level_helps():
    T_true = offsets(3, 0.2, 2.0, seed=40)
    scene = analytic_scene(batch=3, T_q_r=T_true, seed=41)
    plain = align.align_pyramid(*pyramid_args(scene))
    guarded = align.align_pyramid(*pyramid_args(scene), guard=cost_guard)
    assert all(torch.equal(a, b) for a, b in zip(plain, guarded))


@pytest.mark.parametrize("backend", BACKENDS)
def test_guard_keeps_the_truth_when_the_coarsest_level_misleads(backend):
    T_true = offsets(3, 0.2, 2.0, seed=40)
    scene = analytic_scene(batch=3, T_q_r=T_true, seed=41)
    args = misleading_coarsest_level(scene)
    plain = align.align_pyramid(*args, T_init=T_true, backend=backend)
    guarded = align.align_pyramid(*args, T_init=T_true, backend=backend, guard=cost_guard)
    assert errors(plain[15], T_true)[0].min() > 0.1  # unguarded, level 3 walks away from the truth
    finer = [x[2] if isinstance(x, list) else x for x in args]  # level 2's inputs
    finer[2], finer[3], finer[6] = align.depth_pyramid(scene["D_r"], 3)[2], *[camera.scale_intrinsics(scene["K"], 2)] * 2
    assert (mean_cost(*finer, plain[15])[0] > mean_cost(*finer, T_true)[0]).all()  # what the guard sees
    assert all(torch.equal(T, T_true) for T in guarded[:16])  # so the guard keeps level 3 where it started
    assert errors(guarded[-1], T_true)[0].max() < 1e-3


@pytest.mark.parametrize("seed, refused", [(0, False), (1, True)])
def test_gradcheck_through_the_guard(seed, refused):
    """float64 gradcheck of the final pose in ``T_init`` and the coarse features, two levels of random features
    (8×10, two channels): a seed where the guard keeps level 1 and one where it refuses it (the gradient then goes
    through the start, and none through level 1's features)."""
    torch.manual_seed(seed)
    B, C, H, W = 1, 2, 8, 10
    F_r, F_q = (torch.rand(B, C, H, W, dtype=torch.float64) for _ in range(2))
    D_r = torch.rand(B, 1, H, W, dtype=torch.float64) + 3
    K = torch.tensor([[8.0, 0, 4.5], [0, 8.0, 3.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    T_init = offsets(B, 0.02, 0.3, seed=27).requires_grad_(True)
    coarse_r, coarse_q = (align.image_pyramid(x, 2)[1].requires_grad_(True) for x in (F_r, F_q))

    def iterates(T_init, coarse_r, coarse_q):
        return align.align_pyramid([F_r, coarse_r], None, D_r, K, [F_q, coarse_q], None, K, T_init=T_init,
                                   iterations=(2, 2), gamma=0.3, backend="reference", guard=cost_guard)

    assert torch.equal(iterates(T_init, coarse_r, coarse_q)[1], T_init) == refused
    assert torch.autograd.gradcheck(lambda *x: iterates(*x)[-1], (T_init, coarse_r, coarse_q))


def test_mean_cost_is_per_valid_pixel_and_inf_where_none_is_valid():
    scene = analytic_scene(batch=1, T_q_r=offsets(1, 0.2, 2.0, seed=42), seed=43)
    identity = torch.eye(4, dtype=torch.float64)[None]
    mean, count = mean_cost(*level_args(scene), identity)
    cost, _, _ = align.photometric_error(*level_args(scene), T_q_r=identity)
    assert count.item() == (scene["D_r"] > 0).sum() and torch.allclose(mean, cost / count)
    away = identity.clone()
    away[0, 0, 3] = 1000.0  # 1 km to the side: nothing in view
    mean, count = mean_cost(*level_args(scene), away)
    assert count.item() == 0 and mean.item() == math.inf


