"""tcref.align: pose recovery, the basin of the pyramid, degenerate systems, gradients, batching.

The exactly rendered scene is ``tcref.bench.analytic_scene``: the reference is *defined*
as the warp of the query texture, so the true pose is an exact, zero-cost minimum.
Tolerances: recovery to 1 mm and 0.05° (the issue's bar) in float64 and float32;
float64 identities (batching, the Jacobian against autograd) to 1e-9 or tighter. The
checks of behaviour run both backends; the compiled one against the reference is
``tests/test_unrolled.py``.
"""

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from tcref import align, camera, data, se3, solver, warp
from tcref.baselines import grayscale
from tcref.bench import analytic_scene, exact_reference

DATA = Path(__file__).resolve().parent.parent / "data_small"
needs_data = pytest.mark.skipif(not (DATA / "manifest.json").is_file(), reason="data_small/ is not built")
BACKENDS = ("compiled", "reference")


def offsets(n, metres, degrees, seed=0):
    """``n`` poses with translation ``metres`` and rotation ``degrees`` about random axes."""
    g = torch.Generator().manual_seed(seed)
    v, w = torch.randn(2, n, 3, generator=g, dtype=torch.float64)
    v = metres * v / v.norm(dim=1, keepdim=True)
    w = math.radians(degrees) * w / w.norm(dim=1, keepdim=True)
    return se3.exp(torch.cat([v, w], 1))


def errors(T_estimate, T_true):
    """Translation (m) and rotation (deg) of ``T_true^-1 T_estimate``, each ``(B,)``."""
    xi = se3.log(se3.inv(T_true) @ T_estimate)
    return xi[:, :3].norm(dim=1), torch.rad2deg(xi[:, 3:].norm(dim=1))


def pyramid_args(scene, levels=4):
    return (align.image_pyramid(scene["F_r"], levels), None, scene["D_r"], scene["K"],
            align.image_pyramid(scene["F_q"], levels), None, scene["K"])


def level_args(scene):
    return scene["F_r"], None, scene["D_r"], scene["K"], scene["F_q"], None, scene["K"]


# ---------------------------------------------------------------- recovering known poses

@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_pyramid_recovers_known_poses_from_identity(dtype, backend):
    T_true = torch.cat([offsets(4, 0.3, 3.0, seed=1), offsets(2, 0.15, 1.0, seed=2)])
    scene = analytic_scene(batch=6, T_q_r=T_true, dtype=dtype, seed=4)
    iterates = align.align_pyramid(*pyramid_args(scene), backend=backend)
    assert len(iterates) == 16 + 12 + 8 + 4
    assert all(T.dtype == dtype and T.shape == (6, 4, 4) for T in iterates)
    translation, rotation = errors(iterates[-1].double(), T_true)
    assert translation.max() < 1e-3 and rotation.max() < 0.05


@needs_data
def test_pyramid_recovers_known_poses_on_a_bundled_frame():
    """Real texture and true depth of a bundled frame; the reference is its exact warp."""
    frame = data.load_frame(DATA, "test_01_overcast", 4)
    T_true = torch.cat([offsets(3, 0.3, 3.0, seed=34), offsets(1, 0.1, 1.0, seed=35)])
    F_q = grayscale(frame.rgb[None]).double().expand(4, 1, 96, 160)
    K = frame.K[None].double().expand(4, 3, 3)
    D = frame.depth_true[None].double().expand(4, 1, 96, 160)
    F_r, D_r = exact_reference(F.pad(F_q, (48, 48, 48, 48), mode="replicate"), D, K, K, T_true, margin=48)
    T = align.align_pyramid(align.image_pyramid(F_r), None, D_r, K, align.image_pyramid(F_q), None, K)[-1]
    translation, rotation = errors(T, T_true)
    assert translation.max() < 1e-3 and rotation.max() < 0.05


@needs_data
def test_raw_intensity_registers_most_same_condition_overcast_frames():
    """Real pairs: two overcast traversals, the same place, true depth, 0.5-1.5 m apart.
    Moving cars and changed light make them inexact: measured 14 of 20 within 10 cm."""
    frames = [(data.load_frame(DATA, "test_01_overcast", i), data.load_frame(DATA, "test_07_overcast", i))
              for i in range(20)]
    rgb_r, rgb_q = (torch.stack([pair[k].rgb for pair in frames]) for k in (0, 1))
    D_r = torch.stack([r.depth_true for r, _ in frames])
    K = torch.stack([r.K for r, _ in frames])
    T_true = torch.stack([se3.inv(q.T_w_c) @ r.T_w_c for r, q in frames])
    T = align.align_pyramid(align.image_pyramid(grayscale(rgb_r)), None, D_r, K,
                            align.image_pyramid(grayscale(rgb_q)), None, K)[-1]
    translation, _ = errors(T.double(), T_true)
    assert (translation < 0.1).double().mean() >= 0.6


def test_single_level_recovers_small_offsets():
    T_true = offsets(4, 0.1, 1.0, seed=3)
    scene = analytic_scene(batch=4, T_q_r=T_true, seed=5)
    translation, rotation = errors(align.align(*level_args(scene), iterations=16)[-1], T_true)
    assert translation.max() < 1e-3 and rotation.max() < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_sign_of_the_inverse_compositional_update(backend):
    """From identity, T exp(-delta) lands near a 1 cm / 0.1° pose; T exp(+delta) moves away."""
    T_true = offsets(4, 0.01, 0.1, seed=30)
    scene = analytic_scene(batch=4, T_q_r=T_true, seed=31)
    T_1 = align.align(*level_args(scene), iterations=1, backend=backend)[0]  # = exp(-delta)
    before, _ = errors(torch.eye(4, dtype=torch.float64).expand(4, 4, 4), T_true)
    after, _ = errors(T_1, T_true)
    wrong_sign, _ = errors(se3.inv(T_1), T_true)  # = exp(+delta)
    assert (after < 0.5 * before).all() and (wrong_sign > before).all()


def test_iterations_keep_going_from_T_init():
    T_true = offsets(2, 0.1, 1.0, seed=6)
    scene = analytic_scene(batch=2, T_q_r=T_true, seed=7)
    halfway = align.align(*level_args(scene), iterations=3)
    resumed = align.align(*level_args(scene), T_init=halfway[-1], iterations=3)
    whole = align.align(*level_args(scene), iterations=6)
    assert torch.allclose(resumed[-1], whole[-1], atol=1e-12)


def success_rate(T_estimate, T_true):
    translation, rotation = errors(T_estimate, T_true)
    return ((translation < 0.01) & (rotation < 0.1)).double().mean().item()


def test_pyramid_converges_from_larger_offsets_than_a_single_level():
    """Success rates (within 1 cm, 0.1°) from identity, with the same 40 iterations."""
    single, pyramid = [], []
    for metres, degrees in ((0.2, 2.0), (0.6, 6.0)):
        T_true = offsets(8, metres, degrees, seed=8)
        scene = analytic_scene(batch=8, T_q_r=T_true, seed=9)
        single.append(success_rate(align.align(*level_args(scene), iterations=40)[-1], T_true))
        pyramid.append(success_rate(align.align_pyramid(*pyramid_args(scene))[-1], T_true))
    assert single[0] == pyramid[0] == 1.0  # both converge from small offsets
    assert pyramid[1] >= 0.75 and single[1] <= 0.5  # measured: 0.875 and 0.375


# ---------------------------------------------------------------- degenerate systems

def degenerate_cases():
    scene = analytic_scene(batch=2, T_q_r=offsets(2, 0.1, 1.0, seed=10), seed=11)
    F_r, D_r, K, F_q = scene["F_r"], scene["D_r"], scene["K"], scene["F_q"]
    ones, zeros = torch.ones_like(D_r), torch.zeros_like(D_r)
    return {
        "zero reference saliency": (F_r, zeros, D_r, K, F_q, ones, K),
        "zero query saliency": (F_r, ones, D_r, K, F_q, zeros, K),
        "all depth invalid": (F_r, ones, zeros, K, F_q, ones, K),
        "constant images": (torch.full_like(F_r, 0.5), ones, D_r, K, torch.full_like(F_q, 0.3), ones, K),
    }


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", list(degenerate_cases()))
def test_degenerate_systems_leave_the_pose_unchanged_with_finite_gradients(case, backend):
    F_r, S_r, D_r, K_r, F_q, S_q, K_q = degenerate_cases()[case]
    leaves = [x.clone().requires_grad_(True) for x in (F_r, S_r, F_q, S_q)]
    T_init = offsets(2, 0.05, 0.5, seed=12)
    iterates = align.align(leaves[0], leaves[1], D_r, K_r, leaves[2], leaves[3], K_q, T_init=T_init, iterations=3,
                           backend=backend)
    for T in iterates:
        assert torch.equal(T, T_init)
    torch.stack(iterates).sum().backward()
    assert all(torch.isfinite(x.grad).all() for x in leaves)


@pytest.mark.parametrize("backend", BACKENDS)
def test_rank_deficient_system_moves_only_the_observable_direction(backend):
    """One valid pixel: H = w J^T J has rank 1, and the step is along J^T (finite)."""
    scene = analytic_scene(batch=1, T_q_r=offsets(1, 0.05, 0.5, seed=15), seed=16)
    D_r = torch.zeros_like(scene["D_r"])
    D_r[0, 0, 48, 80] = scene["D_r"][0, 0, 48, 80]
    T = align.align(scene["F_r"], None, D_r, scene["K"], scene["F_q"], None, scene["K"], iterations=1,
                    backend=backend)[0]
    step = se3.log(T)[0]  # -delta
    J = align.reference_jacobian(scene["F_r"], D_r, scene["K"])[0, 48 * 160 + 80, 0]  # (6,)
    assert torch.isfinite(step).all() and step.norm() > 0
    assert abs(torch.dot(step, J)) / (step.norm() * J.norm()) > 1 - 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_nearly_textureless_system_takes_a_bounded_step(backend):
    """Features with 1e-6 of texture and a brightness offset: the Gauss-Newton step is
    r / J, kilometres; the trust region shortens it to a quarter of the image (RMS)."""
    scene = analytic_scene(batch=2, T_q_r=offsets(2, 0.1, 1.0, seed=36), seed=37)
    F_r, F_q = 0.5 + 1e-6 * scene["F_r"], 0.6 + 1e-6 * scene["F_q"]
    T_1 = align.align(F_r, None, scene["D_r"], scene["K"], F_q, None, scene["K"], iterations=1, backend=backend)[0]
    delta = -se3.log(T_1)  # (B, 6)
    J_pixel = warp.J_warp(camera.backproject(scene["D_r"], scene["K"]), scene["K"])  # (B, N, 2, 6)
    metric = solver.step_metric(J_pixel, scene["D_r"])
    rms = (delta[:, None] @ metric @ delta[..., None]).sqrt().flatten()
    assert torch.allclose(rms, torch.full_like(rms, solver.MAX_STEP * 160), rtol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_system_summed_past_float32_gives_finite_poses_and_gradients(backend):
    """Features of 4e17 at the true pose (weights 1): every J_u^T J_u fits in float32, their sum H did not."""
    scene = analytic_scene(batch=1, T_q_r=offsets(1, 0.05, 0.5, seed=12), dtype=torch.float32, seed=11)
    F_r, F_q = ((4e17 * scene[k]).requires_grad_(True) for k in ("F_r", "F_q"))
    T = align.align(F_r, None, scene["D_r"], scene["K"], F_q, None, scene["K"], T_init=scene["T_q_r"].float(),
                    iterations=2, backend=backend)[-1]
    T.sum().backward()
    assert torch.isfinite(T).all() and torch.isfinite(F_r.grad).all() and torch.isfinite(F_q.grad).all()


# ---------------------------------------------------------------- precision

@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_features_are_registered_in_float32(dtype, backend):
    """float16 features gave NaN poses (1/MIN_DEPTH and H overflowed) and bfloat16 ones rounded every pose
    (millimetres): they are registered in float32, exactly as the same values given in float32."""
    T_true = offsets(2, 0.2, 2.0, seed=40)
    scene = analytic_scene(batch=2, T_q_r=T_true, dtype=torch.float32, seed=41)
    F_r, _, D_r, K, F_q, _, _ = pyramid_args(scene)
    S_r, S_q = ([torch.full_like(x[:, :1], 0.9) for x in F] for F in (F_r, F_q))
    half = [[x.to(dtype) for x in maps] for maps in (F_r, S_r, F_q, S_q)]
    rounded = [[x.float() for x in maps] for maps in half]
    T_half = align.align_pyramid(half[0], half[1], D_r, K, half[2], half[3], K, backend=backend)
    T_rounded = align.align_pyramid(rounded[0], rounded[1], D_r, K, rounded[2], rounded[3], K, backend=backend)
    assert T_half[-1].dtype == torch.float32 and torch.equal(torch.stack(T_half), torch.stack(T_rounded))
    t_m, r_deg = errors(T_half[-1].double(), T_true)
    assert (t_m < 1e-3).all() and (r_deg < 0.05).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_autocast_does_not_reach_the_registration(backend):
    """``torch.autocast`` would run the solver's matrix products in bfloat16 (4 mm on a bundled pair): the
    registration and its cost are computed with it off, the same as without it."""
    scene = analytic_scene(batch=2, T_q_r=offsets(2, 0.2, 2.0, seed=42), dtype=torch.float32, seed=43)
    plain = torch.stack(align.align_pyramid(*pyramid_args(scene), backend=backend))
    cost = align.photometric_error(*level_args(scene), T_q_r=plain[-1])[0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(torch.stack(align.align_pyramid(*pyramid_args(scene), backend=backend)), plain)
        assert torch.equal(align.photometric_error(*level_args(scene), T_q_r=plain[-1])[0], cost)


# ---------------------------------------------------------------- the Jacobian

def test_reference_jacobian_against_autograd():
    """On an affine image central differences are exact, so J_u must equal the autograd
    derivative of bilinearly sampling F_r at pi(K exp(delta) p_u), at delta = 0."""
    torch.manual_seed(17)
    B, C, H, W = 2, 3, 12, 16
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    F_r = torch.randn(B, C, 1, 1, dtype=torch.float64) * x + torch.randn(B, C, 1, 1, dtype=torch.float64) * y
    D_r = torch.rand(B, 1, H, W, dtype=torch.float64) * 3 + 2
    D_r[0, 0, 5, 7] = 0  # invalid depth: J = 0
    K = torch.tensor([[14.0, 0, 7.5], [0, 13.0, 5.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    J = align.reference_jacobian(F_r, D_r, K)  # (B, N, C, 6)
    p = camera.backproject(D_r, K)

    def warped_reference(delta):
        uv = camera.project(se3.act(se3.exp(delta), p), K).reshape(B, H, W, 2)
        return warp.sample(F_r, uv).reshape(B, C, H * W).transpose(1, 2)  # (B, N, C)

    J_autograd = torch.autograd.functional.jacobian(warped_reference, torch.zeros(B, 6, dtype=torch.float64))
    J_autograd = torch.stack([J_autograd[b, :, :, b] for b in range(B)])  # (B, N, C, 6)
    interior = torch.zeros(H, W, dtype=torch.bool)
    interior[1:-1, 1:-1] = True
    interior = interior.reshape(-1) & (D_r.reshape(B, -1) > 0)
    assert torch.allclose(J[interior], J_autograd[interior], atol=1e-9)
    assert torch.equal(J[0, 5 * W + 7], torch.zeros(C, 6, dtype=torch.float64))


# ---------------------------------------------------------------- batching, precision, gradients

def test_a_batch_equals_separate_calls():
    scene = analytic_scene(batch=3, channels=2, T_q_r=offsets(3, 0.3, 3.0, seed=22), seed=23)
    together = torch.stack(align.align_pyramid(*pyramid_args(scene), iterations=(6, 4, 3, 2)))  # (K, B, 4, 4)
    for b in range(3):
        one = {name: x[b:b + 1] for name, x in scene.items()}
        alone = torch.stack(align.align_pyramid(*pyramid_args(one), iterations=(6, 4, 3, 2)))
        assert torch.allclose(together[:, b:b + 1], alone, atol=1e-10)


def test_float32_follows_float64():
    scene = analytic_scene(batch=2, channels=2, T_q_r=offsets(2, 0.3, 3.0, seed=24), seed=25)
    single = {name: x.float() for name, x in scene.items()}
    T64 = align.align_pyramid(*pyramid_args(scene))
    T32 = align.align_pyramid(*pyramid_args(single))
    assert T32[-1].dtype == torch.float32
    assert torch.allclose(torch.stack(T32).double(), torch.stack(T64), atol=1e-4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_through_two_iterations(backend):
    """Features and saliency of both images, float64, a tiny image (8×10, two channels)."""
    torch.manual_seed(26)
    B, C, H, W = 1, 2, 8, 10
    F_r, F_q = (torch.rand(B, C, H, W, dtype=torch.float64, requires_grad=True) for _ in range(2))
    S_r, S_q = (torch.rand(B, 1, H, W, dtype=torch.float64).add(0.5).requires_grad_(True) for _ in range(2))
    D_r = torch.rand(B, 1, H, W, dtype=torch.float64) + 3
    K = torch.tensor([[8.0, 0, 4.5], [0, 8.0, 3.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    T_init = offsets(B, 0.02, 0.3, seed=27)

    def final_pose(F_r, S_r, F_q, S_q):
        return align.align(F_r, S_r, D_r, K, F_q, S_q, K, T_init=T_init, iterations=2, gamma=0.3,
                           backend=backend)[-1]

    assert torch.autograd.gradcheck(final_pose, (F_r, S_r, F_q, S_q))


# ---------------------------------------------------------------- pyramids and arguments

def test_depth_pyramid_averages_only_valid_depths():
    depth = torch.tensor([[[[1.0, 3.0, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 0.0],
                            [2.0, 2.0, 5.0, 0.0],
                            [2.0, 2.0, 0.0, 0.0]]]])
    half, quarter = align.depth_pyramid(depth, 3)[1:]
    assert torch.equal(half, torch.tensor([[[[2.0, 0.0], [2.0, 5.0]]]]))
    assert torch.allclose(quarter, torch.tensor([[[[3.0]]]]))


def test_image_pyramid_is_2x2_means():
    image = torch.arange(32, dtype=torch.float64).reshape(1, 2, 4, 4)
    pyramid = align.image_pyramid(image, 3)
    assert [tuple(x.shape) for x in pyramid] == [(1, 2, 4, 4), (1, 2, 2, 2), (1, 2, 1, 1)]
    assert pyramid[1][0, 0, 0, 0] == (0 + 1 + 4 + 5) / 4 and pyramid[2][0, 1, 0, 0] == image[0, 1].mean()


def test_photometric_error_is_zero_at_the_true_pose_and_falls_along_the_iterates():
    T_true = offsets(2, 0.2, 2.0, seed=28)
    scene = analytic_scene(batch=2, T_q_r=T_true, seed=29)
    cost, residual, weight = align.photometric_error(*level_args(scene), T_q_r=T_true)
    assert cost.shape == (2,) and residual.shape == (2, 1, 96, 160) and weight.shape == (2, 1, 96, 160)
    assert cost.max() < 1e-20
    identity = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    identity, _, _ = align.photometric_error(*level_args(scene), T_q_r=identity)
    last_level = align.align_pyramid(*pyramid_args(scene))[-4:]
    costs = [align.photometric_error(*level_args(scene), T_q_r=T)[0] for T in last_level]
    assert (identity > 1e6 * costs[-1]).all() and (costs[-1] <= costs[0]).all()


def test_argument_errors_name_the_argument():
    scene = analytic_scene(batch=1)
    with pytest.raises(ValueError, match="F_q"):
        align.align(scene["F_r"], None, scene["D_r"], scene["K"], scene["F_q"][:, :, :, :3].repeat(1, 2, 1, 1),
                    None, scene["K"])
    with pytest.raises(ValueError, match="T_init"):
        align.align(*level_args(scene), T_init=torch.eye(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="backend"):
        align.align(*level_args(scene), backend="numba")
    with pytest.raises(ValueError, match="iterations"):
        align.align_pyramid(*pyramid_args(scene), iterations=(16, 12, 8))
    with pytest.raises(ValueError, match=r"F_r\[1\]"):
        F_r, _, D_r, K, F_q, _, _ = pyramid_args(scene)
        F_r[1] = F_r[1][..., :-1]
        align.align_pyramid(F_r, None, D_r, K, F_q, None, K)


def test_counts_levels_and_sizes_that_cannot_serve_name_the_argument():
    scene = analytic_scene(batch=1)
    with pytest.raises(ValueError, match=r"iterations \(-3,\)"):
        align.align(*level_args(scene), iterations=-3)
    for pyramid in (align.image_pyramid, align.depth_pyramid):
        with pytest.raises(ValueError, match="levels: expected an int >= 1"):
            pyramid(scene["D_r"], levels=0)
    small = {name: x[..., :8, :12] if x.dim() == 4 else x for name, x in scene.items()}  # level 3: 1×1 pixels
    with pytest.raises(ValueError, match=r"F_r\[3\]: expected at least 2×2 pixels .* got \(1, 1\)"):
        align.align_pyramid(*pyramid_args(small))
