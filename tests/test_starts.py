"""tcref.starts: the grid of starting poses, and the pyramid from several starts keeping per pair the run of
lowest level-0 cost per valid pixel, checked against the runs made one by one."""

import pytest
import torch

from tcref import align, se3, starts
from tcref.guard import cost_guard, mean_cost
from tcref.bench import analytic_scene
from test_align import errors, pyramid_args


def test_start_grid_is_the_identity_then_the_other_translations():
    grid = starts.start_grid(across=(-1.0, 0.0, 1.0), along=(-2.0, 0.0, 2.0))
    assert grid.shape == (9, 4, 4) and torch.equal(grid[0], torch.eye(4, dtype=torch.float64))
    assert torch.equal(grid[:, :3, :3], torch.eye(3, dtype=torch.float64).expand(9, 3, 3))  # translations only
    assert {(x, z) for x, z in grid[:, [0, 2], 3].tolist()} == {(x, z) for x in (-1, 0, 1) for z in (-2, 0, 2)}
    assert (grid[:, 1, 3] == 0).all() and torch.equal(starts.START_GRID, starts.start_grid())


def test_align_from_starts_keeps_the_run_of_lowest_cost():
    """The first pose is 2.5 m forward, beyond the pyramid's basin from the identity on this scene, and only the
    start 0.3 m from it converges; the second, 2.5 m back, converges from every start (its kept run is the one of
    lowest cost among equals). Each pair keeps the run whose end has the lowest cost per valid pixel, compared here
    with the runs made one by one."""
    T_true = se3.exp(torch.tensor([[0.1, 0.0, 2.5, 0.0, 0.02, 0.0], [0.0, 0.05, -2.5, 0.01, 0.0, 0.0]],
                                  dtype=torch.float64))
    scene = analytic_scene(batch=2, T_q_r=T_true, seed=44)
    args = pyramid_args(scene)
    poses = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    poses[1, 2, 3], poses[2, 2, 3] = 2.2, -2.2  # near the first pair's truth, near the second's
    iterates, kept = starts.align_from_starts(*args, poses)
    assert kept[0] == 1 and errors(iterates[-1], T_true)[0].max() < 1e-3
    runs = [align.align_pyramid(*args, T_init=start.expand(2, 4, 4)) for start in poses]
    assert errors(runs[0][-1], T_true)[0][0] > 0.25 and errors(runs[2][-1], T_true)[0][0] > 0.25  # the others fail
    level_0 = (args[0][0], None, args[2], args[3], args[4][0], None, args[6])
    costs = torch.stack([mean_cost(*level_0, run[-1])[0] for run in runs], 1)
    assert torch.equal(kept, costs.argmin(1))
    assert all(torch.equal(T[b], runs[k][i][b]) for i, T in enumerate(iterates) for b, k in enumerate(kept.tolist()))
    with pytest.raises(ValueError, match="starts"):
        starts.align_from_starts(*args, poses[0])


def test_each_pair_may_have_starts_of_its_own_and_each_start_its_guard():
    """Per-pair starts ``(K, B, 4, 4)``: the identity for both pairs, then a start 0.3 m from each pair's own truth
    (2.5 m forward, 2.5 m back). Each pair keeps its own near start; the same as running the starts pair by pair."""
    T_true = se3.exp(torch.tensor([[0.1, 0.0, 2.5, 0.0, 0.02, 0.0], [0.0, 0.05, -2.5, 0.01, 0.0, 0.0]],
                                  dtype=torch.float64))
    scene = analytic_scene(batch=2, T_q_r=T_true, seed=44)
    args = pyramid_args(scene)
    own = torch.stack([torch.eye(4, dtype=torch.float64).expand(2, 4, 4), T_true.clone()])  # (2, B, 4, 4)
    own[1, :, 2, 3] -= 0.3 * torch.sign(T_true[:, 2, 3])
    iterates, kept = starts.align_from_starts(*args, own, guard=[None, cost_guard])
    assert errors(iterates[-1], T_true)[0].max() < 1e-3 and kept[0] == 1
    for b in range(2):
        one = [x[b:b + 1] if isinstance(x, torch.Tensor) else [level[b:b + 1] for level in x] if x is not None
               else None for x in args]
        alone, kept_alone = starts.align_from_starts(*one, own[:, b], guard=[None, cost_guard])
        assert kept_alone.item() == kept[b] and torch.allclose(alone[-1][0], iterates[-1][b], atol=1e-12)
    with pytest.raises(ValueError, match="guard"):
        starts.align_from_starts(*args, own, guard=[None])
    with pytest.raises(ValueError, match="starts"):
        starts.align_from_starts(*args, own[:, :1])
