"""tcref.align on inputs that are not tcref's renders, in both backends, against the reference.

A query of another size than the reference, depth with NaN and inf holes, non-finite features,
camera matrices with skew, float32 and float64, a batch of one and of several. Scenes from
``tcref.bench.analytic_scene`` (160×96; the true pose an exact minimum). Backends agree to 1e-9
in float64 and 5e-6 in float32, as in ``tests/test_unrolled.py``.
"""

import math
from unittest import mock

import pytest
import torch

from tcref import align, warp
from tcref.bench import analytic_scene
from tcref.guard import mean_cost
from tcref.losses import transform_accuracy_loss, transform_consistency_loss
from test_align import BACKENDS, errors, offsets

TOLERANCE = {torch.float64: 1e-9, torch.float32: 5e-6}  # compiled vs reference, per pose entry


def cropped_scene(batch, dtype, seed=50):
    """An analytic scene whose query is cut to its top-left 120×72 pixels (the same K: the crop keeps the
    origin), so that a quarter of the reference lands outside the query."""
    scene = analytic_scene(batch=batch, T_q_r=offsets(batch, 0.1, 1.0, seed=seed), dtype=dtype, seed=seed + 1)
    scene["F_q"] = scene["F_q"][..., :72, :120].contiguous()
    return scene


def run(scene, backend, D_r=None, iterations=8):
    return align.align(scene["F_r"], None, scene["D_r"] if D_r is None else D_r, scene["K"], scene["F_q"], None,
                       scene["K"], iterations=iterations, backend=backend)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("batch", [1, 3])
def test_a_smaller_query_gives_the_same_poses_in_both_backends(batch, dtype):
    scene = cropped_scene(batch, dtype)
    compiled, reference = (torch.stack(run(scene, backend)) for backend in BACKENDS)
    # float32: pixels that land within rounding of the query's edge may count in one backend only
    assert (compiled - reference).abs().max() < (1e-9 if dtype == torch.float64 else 5e-5)


def test_validity_is_inside_the_query_not_the_reference():
    scene = cropped_scene(1, torch.float64)
    T = scene["T_q_r"]
    uv, valid = warp.warp_coords(scene["D_r"], scene["K"], scene["K"], T, query_size=(72, 120))
    x, y = uv[0, ..., 0], uv[0, ..., 1]
    brute = sum(1 for i in range(96) for j in range(160)  # a loop over the pixels, as a reader would check it
                if scene["D_r"][0, 0, i, j] > 0 and 0 <= x[i, j] <= 119 and 0 <= y[i, j] <= 71)
    _, count = mean_cost(scene["F_r"], None, scene["D_r"], scene["K"], scene["F_q"], None, scene["K"], T)
    assert int(valid.sum()) == brute == int(count) < 0.8 * 96 * 160
    mean, _ = mean_cost(scene["F_r"], None, scene["D_r"], scene["K"], scene["F_q"], None, scene["K"], T)
    assert mean.item() < 1e-12  # at the truth, every pixel counted reads the query itself


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_non_finite_depth_is_invalid_like_zero(backend, dtype):
    scene = analytic_scene(batch=2, T_q_r=offsets(2, 0.1, 1.0, seed=52), dtype=dtype, seed=53)
    holes = torch.zeros_like(scene["D_r"], dtype=torch.bool)
    holes[:, :, :4, :4] = True  # 16 pixels in a corner
    holes[1, :, 50:52, 70:90] = True
    with_nan = torch.where(holes, torch.nan, scene["D_r"])
    with_nan[1, 0, 50, 70:90] = torch.inf
    with_zero = torch.where(holes, 0.0, scene["D_r"])
    T_nan, T_zero = (torch.stack(run(scene, backend, D_r=D)) for D in (with_nan, with_zero))
    assert torch.isfinite(T_nan).all() and torch.equal(T_nan, T_zero)
    pyramid = align.depth_pyramid(with_nan)
    assert all(torch.equal(a, b) for a, b in zip(pyramid, align.depth_pyramid(with_zero)))
    assert errors(T_nan[-1].double(), scene["T_q_r"].double())[0].max() < 1e-3


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["F_r", "S_r", "F_q", "S_q", "T_init"])
def test_a_pair_with_non_finite_features_is_flagged_nan_and_the_others_are_unaffected(backend, name):
    scene = analytic_scene(batch=2, T_q_r=offsets(2, 0.1, 1.0, seed=54), seed=55)
    inputs = {"F_r": scene["F_r"], "S_r": torch.ones_like(scene["D_r"]), "F_q": scene["F_q"],
              "S_q": torch.ones_like(scene["D_r"]), "T_init": torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)}
    inputs = {key: x.clone().requires_grad_(True) for key, x in inputs.items()}

    def register(inputs):
        return torch.stack(align.align(inputs["F_r"], inputs["S_r"], scene["D_r"], scene["K"], inputs["F_q"],
                                       inputs["S_q"], scene["K"], T_init=inputs["T_init"], iterations=4,
                                       backend=backend))

    clean = register(inputs)
    broken = {key: x.detach().clone().requires_grad_(True) for key, x in inputs.items()}
    with torch.no_grad():
        broken[name][1].view(-1)[0] = torch.nan  # one value of the second pair (on old main: a silent freeze)
    T = register(broken)
    assert torch.isnan(T[:, 1]).all() and torch.equal(T[:, 0], clean[:, 0])
    T[:, 0].sum().backward()
    assert all(torch.isfinite(x.grad).all() for x in broken.values())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("entry, value", [((0, 1), 2.0), ((2, 0), 1e-3), ((2, 2), 2.0), ((0, 0), -90.0),
                                          ((1, 2), math.nan)])
def test_intrinsics_other_than_a_pinhole_are_an_error(backend, entry, value):
    scene = analytic_scene(batch=1, seed=55)
    K_q = scene["K"].clone()
    K_q[0][entry] = value
    with pytest.raises(ValueError, match=r"^K_q: expected finite pinhole intrinsics"):
        align.align(scene["F_r"], None, scene["D_r"], scene["K"], scene["F_q"], None, K_q, backend=backend)


def test_the_reference_solves_in_float64_whatever_the_dtype():
    scene = analytic_scene(batch=1, T_q_r=offsets(1, 0.1, 1.0, seed=56), dtype=torch.float32, seed=57)
    dtypes, solve = [], align.solve

    def recording(H, g, damping):
        dtypes.append((H.dtype, g.dtype))
        return solve(H, g, damping)

    with mock.patch.object(align, "solve", recording):
        iterates = run(scene, "reference", iterations=3)
    assert dtypes == [(torch.float64, torch.float64)] * 3
    assert all(T.dtype == torch.float32 for T in iterates)
    compiled = torch.stack(run(scene, "compiled", iterations=3))
    assert (compiled - torch.stack(iterates)).abs().max() < TOLERANCE[torch.float32]


def test_the_losses_take_the_paper_s_symbols_by_name():
    T_q_r0, T_r0_r1 = offsets(2, 1.0, 5.0, seed=58), offsets(2, 2.0, 8.0, seed=59)
    T_q_r1 = T_q_r0 @ T_r0_r1  # consistent: T_q_r1 = T_q_r0 T_r0_r1
    loss = transform_consistency_loss(T_q_r0=T_q_r0, T_q_r1=T_q_r1, T_r0_r1=T_r0_r1)
    assert loss.abs().max() < 1e-12
    swapped = transform_consistency_loss(T_q_r0=T_q_r1, T_q_r1=T_q_r0, T_r0_r1=T_r0_r1)
    assert swapped.min() > 1.0  # the order matters, so it is never positional
    with pytest.raises(TypeError):
        transform_consistency_loss(T_q_r0, T_q_r1, T_r0_r1)
    T_r1_r0 = torch.linalg.inv(T_r0_r1)
    with pytest.raises(TypeError):
        transform_accuracy_loss(T_r1_r0, T_r0_r1)
    assert transform_accuracy_loss(T_r1_r0=T_r1_r0, T_r0_r1=T_r0_r1).abs().max() < 1e-12
