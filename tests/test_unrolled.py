"""tcref.unrolled, the compiled backend: the same iterates and gradients as the reference.

``backend="compiled"`` (the numba loops of ``tcref.compiled`` and their analytic backward)
against ``backend="reference"`` (autograd through ``tcref.align.reference_iterations``), on
the analytic scene and on bundled pairs, degenerate inputs and a step the trust region
shortens; where the compiled loops do not run (gradients of the depth or the intrinsics,
second derivatives), and the constants they receive. Tolerances: float64 iterates 1e-12,
gradients 1e-9 relative to the largest entry; float32 as measured, stated per test.
"""

import pytest
import torch

from tcref import align, data, se3, solver, unrolled, warp
from tcref.baselines import grayscale
from tcref.bench import analytic_scene
from tcref.compiled.level import level_forward
from test_align import DATA, degenerate_cases, needs_data, offsets


def with_saliency(*pyramids, seed):
    """Random saliency in [0.5, 1) at every level of the given feature pyramids."""
    g = torch.Generator().manual_seed(seed)
    return [[0.5 + 0.5 * torch.rand(f[:, :1].shape, generator=g, dtype=f.dtype) for f in F] for F in pyramids]


def iterates_and_gradients(backend, F_r, S_r, D_r, K, F_q, S_q, iterations=(16, 12, 8, 4)):
    """Every iterate ``(K, B, 4, 4)`` of ``align_pyramid`` with ``backend``, and the gradients of a fixed
    random weighting of all of them with respect to every feature and saliency map."""
    leaves = [x.detach().clone().requires_grad_(True) for x in F_r + S_r + F_q + S_q]
    L = len(F_r)
    T = torch.stack(align.align_pyramid(leaves[:L], leaves[L:2 * L], D_r, K, leaves[2 * L:3 * L], leaves[3 * L:], K,
                                        iterations=iterations, backend=backend))
    weights = torch.randn(T.shape, generator=torch.Generator().manual_seed(41), dtype=torch.float64)
    gradients = torch.autograd.grad((T * weights.to(T.dtype)).sum(), leaves)
    return T.detach(), gradients


def assert_gradients_equal(compiled, reference, rtol):
    for a, b in zip(compiled, reference):
        assert torch.isfinite(a).all() and (a - b).abs().max() <= rtol * b.abs().max().clamp(min=1e-30)


def level_gradients(backend, F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init, iterations=3, gamma=align.GAMMA):
    """The iterates of one level ``(K, B, 4, 4)`` and the gradients of their sum (features, saliency, ``T_init``)."""
    leaves = [x.detach().clone().requires_grad_(True) for x in (F_r, S_r, F_q, S_q, T_init)]
    T = torch.stack(align.align(leaves[0], leaves[1], D_r, K_r, leaves[2], leaves[3], K_q, T_init=leaves[4],
                                iterations=iterations, gamma=gamma, backend=backend))
    return T.detach(), torch.autograd.grad(T.sum(), leaves)


# ---------------------------------------------------------------- the same numbers

def test_compiled_follows_the_reference_at_one_level_and_over_the_pyramid():
    """float64: every iterate of one level (and the gradients with respect to T_init), and of the pyramid
    with the gradients of every feature and saliency map."""
    scene = analytic_scene(batch=2, channels=3, T_q_r=offsets(2, 0.2, 2.0, seed=19), seed=20)
    S_r, S_q = torch.rand_like(scene["D_r"]), torch.rand_like(scene["D_r"])
    args = (scene["F_r"], S_r, scene["D_r"], scene["K"], scene["F_q"], S_q, scene["K"], offsets(2, 0.05, 0.5, seed=21))
    (T_compiled, grad_compiled), (T_reference, grad_reference) = (level_gradients(backend, *args, iterations=5)
                                                                  for backend in ("compiled", "reference"))
    assert torch.allclose(T_compiled, T_reference, atol=1e-12, rtol=0)
    assert_gradients_equal(grad_compiled, grad_reference, rtol=1e-9)
    F_r, F_q = align.image_pyramid(scene["F_r"]), align.image_pyramid(scene["F_q"])
    S_r, S_q = with_saliency(F_r, F_q, seed=42)
    pyramid = (F_r, S_r, scene["D_r"], scene["K"], F_q, S_q)
    T_compiled, grad_compiled = iterates_and_gradients("compiled", *pyramid, iterations=(3, 3, 2, 2))
    T_reference, grad_reference = iterates_and_gradients("reference", *pyramid, iterations=(3, 3, 2, 2))
    assert torch.allclose(T_compiled, T_reference, atol=1e-12, rtol=0)
    assert_gradients_equal(grad_compiled, grad_reference, rtol=1e-9)


@pytest.mark.parametrize("dtype, atol, rtol", [(torch.float64, 1e-12, 1e-9), (torch.float32, 5e-6, 2e-3)])
def test_compiled_follows_the_reference_in_both_dtypes(dtype, atol, rtol):
    """Over the pyramid, every iterate and the gradients of every feature and saliency map. float32: the
    loops compute the geometry in float64 and sum in another order, the reference all in float32 (measured
    9.2e-7 on the iterates, 9.3e-4 relative on the gradients; 2.7e-15 and 2.9e-12 in float64)."""
    scene = analytic_scene(batch=2, channels=3, T_q_r=offsets(2, 0.2, 2.0, seed=45), dtype=dtype, seed=46)
    F_r, F_q = align.image_pyramid(scene["F_r"]), align.image_pyramid(scene["F_q"])
    S_r, S_q = with_saliency(F_r, F_q, seed=47)
    pyramid = (F_r, S_r, scene["D_r"], scene["K"], F_q, S_q)
    T_compiled, grad_compiled = iterates_and_gradients("compiled", *pyramid, iterations=(3, 3, 2, 2))
    T_reference, grad_reference = iterates_and_gradients("reference", *pyramid, iterations=(3, 3, 2, 2))
    assert torch.allclose(T_compiled, T_reference, atol=atol, rtol=0)
    assert_gradients_equal(grad_compiled, grad_reference, rtol=rtol)


@needs_data
@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-12), (torch.float32, 5e-6)])
def test_compiled_follows_the_reference_on_bundled_pairs(dtype, atol):
    """Two overcast pairs of the test town (raw intensity, true depth, random saliency), 16/12/8/4
    iterations: every iterate, and in float64 the gradients. float32: measured 3.6e-6 on translations of
    1.4 m, where float32 and float64 differ by mm; float64 4.9e-15."""
    frames = [(data.load_frame(DATA, "test_01_overcast", i), data.load_frame(DATA, "test_07_overcast", i))
              for i in (2, 9)]
    F_r, F_q = (align.image_pyramid(grayscale(torch.stack([pair[k].rgb for pair in frames])).to(dtype))
                for k in (0, 1))
    S_r, S_q = with_saliency(F_r, F_q, seed=44)
    D_r = torch.stack([r.depth_true for r, _ in frames]).to(dtype)
    K = torch.stack([r.K for r, _ in frames]).to(dtype)
    T_compiled, grad_compiled = iterates_and_gradients("compiled", F_r, S_r, D_r, K, F_q, S_q)
    T_reference, grad_reference = iterates_and_gradients("reference", F_r, S_r, D_r, K, F_q, S_q)
    assert torch.allclose(T_compiled, T_reference, atol=atol, rtol=0)
    if dtype == torch.float64:
        assert_gradients_equal(grad_compiled, grad_reference, rtol=1e-9)


@pytest.mark.parametrize("case", list(degenerate_cases()))
def test_compiled_follows_the_reference_on_degenerate_inputs(case):
    T_init = offsets(2, 0.05, 0.5, seed=12)
    (T_compiled, grad_compiled), (T_reference, grad_reference) = (
        level_gradients(backend, *degenerate_cases()[case], T_init) for backend in ("compiled", "reference"))
    assert torch.equal(T_compiled, T_reference)
    assert_gradients_equal(grad_compiled, grad_reference, rtol=1e-9)


def test_compiled_follows_the_reference_through_a_shortened_step():
    """A nearly textureless system: the trust region binds (the step is a quarter of the image, RMS), and
    the gradients go through its scale, float64. The steps are long (translations of 1.7 m): iterates
    within 1e-11 (measured 1.5e-12), gradients within 1e-9 relative (measured 2e-12)."""
    scene = analytic_scene(batch=2, T_q_r=offsets(2, 0.1, 1.0, seed=36), seed=37)
    F_r, F_q = 0.5 + 1e-6 * scene["F_r"], 0.6 + 1e-6 * scene["F_q"]
    S = torch.rand(2, 1, 96, 160, dtype=torch.float64, generator=torch.Generator().manual_seed(48)) + 0.5
    args = (F_r, S, scene["D_r"], scene["K"], F_q, S.flip(-1), scene["K"], offsets(2, 0.01, 0.1, seed=49))
    (T_compiled, grad_compiled), (T_reference, grad_reference) = (level_gradients(backend, *args, iterations=2)
                                                                  for backend in ("compiled", "reference"))
    delta = -se3.log(se3.inv(args[-1]) @ T_reference[0])  # the first step
    metric = solver.step_metric(warp.J_warp(align.camera.backproject(scene["D_r"], scene["K"]), scene["K"]),
                                scene["D_r"])
    rms = (delta[:, None] @ metric @ delta[..., None]).sqrt().flatten()
    assert torch.allclose(rms, torch.full_like(rms, solver.MAX_STEP * 160), rtol=1e-6)  # it binds
    assert torch.allclose(T_compiled, T_reference, atol=1e-11, rtol=0)
    assert_gradients_equal(grad_compiled, grad_reference, rtol=1e-9)


# ---------------------------------------------------------------- where the compiled loops do not run

def test_gradients_of_the_depth_and_intrinsics_fall_back_to_the_reference():
    """auto: with a gradient asked of D_r or K, the reference runs (the same numbers as backend="reference",
    and within rounding of the compiled iterates); compiled: a clear error."""
    scene = analytic_scene(batch=2, channels=2, T_q_r=offsets(2, 0.1, 1.0, seed=50), seed=51)
    args = (scene["F_r"], None, scene["D_r"], scene["K"], scene["F_q"], None, scene["K"])
    compiled = torch.stack(align.align(*args, iterations=3, backend="compiled"))
    for index in (2, 3):  # D_r, K_r
        results = []
        for backend in ("auto", "reference"):
            leaf = args[index].clone().requires_grad_(True)
            with_leaf = args[:index] + (leaf,) + args[index + 1:]
            T = torch.stack(align.align(*with_leaf, iterations=3, backend=backend))
            results.append((T.detach(), torch.autograd.grad(T.sum(), leaf)[0]))
        (T_auto, grad_auto), (T_reference, grad_reference) = results
        assert torch.equal(T_auto, T_reference) and torch.equal(grad_auto, grad_reference)
        assert torch.isfinite(grad_auto).all() and grad_auto.abs().max() > 0
        assert torch.allclose(T_auto, compiled, atol=1e-12, rtol=0)
        with pytest.raises(ValueError, match="backend='compiled'"):
            align.align(*with_leaf, iterations=3, backend="compiled")


def test_a_second_derivative_through_the_compiled_loops_names_the_reference():
    """create_graph=True through the compiled backward raises, naming backend='reference'; the reference
    gives a finite second derivative."""
    scene = analytic_scene(batch=1, channels=2, T_q_r=offsets(1, 0.05, 0.5, seed=52), seed=53)
    for backend in ("compiled", "reference"):
        F_q = scene["F_q"].clone().requires_grad_(True)
        T = align.align(scene["F_r"], None, scene["D_r"], scene["K"], F_q, None, scene["K"], iterations=2,
                        backend=backend)[-1]
        if backend == "compiled":
            with pytest.raises(RuntimeError, match="backend='reference'"):
                torch.autograd.grad(T[:, :3, 3].sum(), F_q, create_graph=True)
        else:
            (gradient,) = torch.autograd.grad(T[:, :3, 3].sum(), F_q, create_graph=True)
            (second,) = torch.autograd.grad((gradient ** 2).sum(), F_q)
            assert torch.isfinite(second).all() and second.abs().max() > 0


def test_no_iterations_give_no_iterates():
    scene = analytic_scene(batch=1)
    for backend in ("compiled", "reference"):
        assert align.align(scene["F_r"], None, scene["D_r"], scene["K"], scene["F_q"], None, scene["K"],
                           iterations=0, backend=backend) == []


# ---------------------------------------------------------------- the constants the loops receive

def compiled_level(scene, iterations, settings):
    """The iterates ``(K, B, 4, 4)`` of ``tcref.compiled.level.level_forward`` with ``settings``, from identity."""
    B = scene["F_r"].shape[0]
    T = torch.eye(4, dtype=torch.float64).expand(B, 4, 4).contiguous()
    iterates, Hs, gs = (torch.empty((iterations, B) + shape, dtype=torch.float64) for shape in ((4, 4), (6, 6), (6,)))
    metrics, ones = torch.empty(B, 6, 6, dtype=torch.float64), torch.ones_like(scene["D_r"])
    arrays = (scene["F_r"].permute(0, 2, 3, 1).contiguous(), ones, scene["D_r"], scene["K"],
              scene["F_q"].permute(0, 2, 3, 1).contiguous(), ones, scene["K"], T)
    level_forward(*(x.contiguous().numpy() for x in arrays), settings, iterates.numpy(), Hs.numpy(), gs.numpy(),
                  metrics.numpy())
    return iterates


def test_the_loops_use_the_damping_step_limit_and_threshold_they_are_given():
    """The compiled entry point with another damping, step limit and Huber threshold than the defaults:
    different iterates, and those of the reference with the same values (float64)."""
    scene = analytic_scene(batch=2, channels=2, T_q_r=offsets(2, 0.2, 2.0, seed=54), seed=55)
    default = compiled_level(scene, 3, unrolled.loop_settings(align.GAMMA, 96, 160))
    for changed in (dict(damping=0.5), dict(max_step=0.001), dict(gamma=0.02)):
        values = dict(gamma=align.GAMMA, damping=solver.DAMPING, max_step=solver.MAX_STEP) | changed
        settings = unrolled.loop_settings(values["gamma"], 96, 160)._replace(
            damping=values["damping"], max_step=values["max_step"] * 160)
        compiled = compiled_level(scene, 3, settings)
        reference = torch.stack(align.reference_iterations(
            scene["F_r"], torch.ones_like(scene["D_r"]), scene["D_r"], scene["K"], scene["F_q"],
            torch.ones_like(scene["D_r"]), scene["K"], torch.eye(4, dtype=torch.float64).expand(2, 4, 4), 3,
            gamma=values["gamma"], damping=values["damping"], max_step=values["max_step"]))
        assert (compiled - default).abs().max() > 1e-6, changed
        assert torch.allclose(compiled, reference, atol=1e-12, rtol=0), changed


def test_the_loops_read_the_inside_tolerance_and_min_depth_at_each_call(monkeypatch):
    """The loops get tcref.warp.INSIDE_TOLERANCE and tcref.camera.MIN_DEPTH at each call (not frozen
    when compiled): changed in their home modules, both backends change alike."""
    scene = analytic_scene(batch=1, channels=2, T_q_r=offsets(1, 0.3, 3.0, seed=56), seed=57)
    D_r = torch.full_like(scene["D_r"], 10.0)  # every pixel with depth, shifted by (5.4, 3.6) pixels: the border
    T_init = se3.exp(torch.tensor([[0.45, 0.3, 0, 0, 0, 0]], dtype=torch.float64))  # pixels land partly outside
    args = (scene["F_r"], None, D_r, scene["K"], scene["F_q"], None, scene["K"], T_init)
    before = torch.stack(align.align(*args, iterations=2, backend="compiled"))
    for module, name, value in ((warp, "INSIDE_TOLERANCE", 3.0), (align.camera, "MIN_DEPTH", 20.0)):
        with monkeypatch.context() as patch:
            patch.setattr(module, name, value)
            compiled = torch.stack(align.align(*args, iterations=2, backend="compiled"))
            reference = torch.stack(align.align(*args, iterations=2, backend="reference"))
        assert (compiled - before).abs().max() > 1e-6, name
        assert torch.allclose(compiled, reference, atol=1e-12, rtol=0), name
