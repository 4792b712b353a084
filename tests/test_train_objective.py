"""tcref.train_objective: the three alignments of a triplet, Eq. (final-loss) through them, the
per-triplet unit gradients; the same numbers with either solver backend; no ground truth read."""

import pytest
import torch
from torch.utils.data import default_collate

from tcref import train_objective
from tcref.losses import total_loss
from tcref.net import FeatureSaliencyNet
from tcref.train_objective import align_triplet, backward_unit_triplets, triplet_frames, triplet_images, triplet_losses
from test_train import DATA, ITERATIONS, W, PlaneTriplets, as_float64, small_net


def test_triplet_frames_are_those_each_loss_reads_and_no_other_loss_has_any():
    assert triplet_frames("full") == ["r0", "r1", "q"] and triplet_frames("vo") == ["r0", "r1"]
    with pytest.raises(ValueError, match="loss: expected one of full, vo .*'warmstart'"):
        triplet_frames("warmstart")  # the warm start is no triplet loss (tcref.warmstart)


def test_training_reads_only_the_reference_relative_pose():
    net = small_net()
    clean = default_collate(PlaneTriplets(2).items)
    poisoned = default_collate(PlaneTriplets(2).items)
    for key in ("T_q_r0", "T_q_r1"):
        poisoned[key][:] = float("nan")
    for frame in ("r0", "r1", "q"):
        poisoned[frame]["T_w_c"][:] = float("nan")
        poisoned[frame]["depth_true"][:] = float("nan")
    poisoned["q"]["depth"][:] = float("nan")  # the query's depth is not used either
    net.eval()
    expected = triplet_losses(net, clean, "full", 1.0, ITERATIONS)["total"]
    assert torch.equal(triplet_losses(net, poisoned, "full", 1.0, ITERATIONS)["total"], expected)


def step_with_solver(backend, net, batch, loss):
    """Loss ``(B,)`` and the gradient of every parameter (one vector) of :func:`triplet_losses`
    with the solver's ``backend``."""
    total = triplet_losses(net, batch, loss, 1.0, ITERATIONS if batch["r0"]["rgb"].shape[-1] == W
                           else train_objective.ITERATIONS, backend=backend)["total"]
    total.sum().backward()
    return total.detach(), torch.cat([p.grad.flatten() for p in net.parameters()])


@pytest.mark.parametrize("loss", ["full", "vo"])
def test_a_step_gives_the_loss_and_gradients_of_the_reference_solver(loss):
    """The training objective with the solver's default backend (per-level factors, the analytic
    backward of tcref.unrolled) and with backend="reference" (autograd through the plain
    iteration) on a fixed batch, in float64: the same loss and gradients (measured: 2e-11 and
    4e-10 relative against the straightforward solver this replaced)."""
    batch = as_float64(default_collate(PlaneTriplets(2, seed=3).items))
    (loss_fast, grad_fast), (loss_plain, grad_plain) = (
        step_with_solver(backend, small_net().double(), batch, loss) for backend in ("auto", "reference"))
    assert torch.allclose(loss_fast, loss_plain, rtol=1e-9, atol=0)
    assert (grad_fast - grad_plain).abs().max() <= 1e-8 * grad_plain.abs().max()


@pytest.mark.skipif(not (DATA / "manifest.json").is_file(), reason="data_small/ is not built")
def test_a_float32_step_on_a_bundled_triplet_follows_the_reference_solver():
    """The same comparison in float32 on a data_small triplet (default network, full loss, 16/12/8/4
    iterations). Measured: loss 6e-7, gradients 1.2e-3 relative, while either solver's float32
    gradient is 9.5% from the float64 one: through the 120 unrolled iterations float32 is this coarse."""
    from tcref.data import TripletDataset

    batch = default_collate([TripletDataset(DATA, "train")[0]])
    results = []
    for backend in ("auto", "reference"):
        torch.manual_seed(0)
        results.append(step_with_solver(backend, FeatureSaliencyNet().train(), batch, "full"))
    (loss_fast, grad_fast), (loss_plain, grad_plain) = results
    assert torch.allclose(loss_fast, loss_plain, rtol=1e-5, atol=0)
    assert (grad_fast - grad_plain).abs().max() <= 1e-2 * grad_plain.abs().max()


def test_the_three_alignments_of_a_triplet_are_one_batched_registration():
    """align_triplet registers q -> r0, q -> r1 and r1 -> r0 as one call of batch 3B: every iterate
    equals that of three separate align_pyramid calls (float64)."""
    from tcref.align import align_pyramid

    batch = as_float64(default_collate(PlaneTriplets(2, seed=5).items))
    net = small_net().double().eval()
    with torch.no_grad():
        batched = align_triplet(net, batch, "full", ITERATIONS)
        B = batch["r0"]["rgb"].shape[0]
        features, saliency = net(torch.cat([batch[f]["rgb"] for f in ("r0", "r1", "q")]))
        F = {f: [x[i * B:(i + 1) * B] for x in features] for i, f in enumerate(("r0", "r1", "q"))}
        S = {f: [x[i * B:(i + 1) * B] for x in saliency] for i, f in enumerate(("r0", "r1", "q"))}
        for (ref, query), iterates in zip((("r0", "q"), ("r1", "q"), ("r0", "r1")), batched):
            separate = align_pyramid(F[ref], S[ref], batch[ref]["depth"], batch[ref]["K"], F[query], S[query],
                                     batch[query]["K"], iterations=ITERATIONS)
            assert len(iterates) == len(separate) == sum(ITERATIONS)
            for T_batched, T_separate in zip(iterates, separate):
                assert torch.allclose(T_batched, T_separate, rtol=0, atol=1e-12)
        assert not torch.allclose(batched[0][-1], torch.eye(4, dtype=torch.float64))  # it moved


@pytest.mark.parametrize("loss", ["full", "vo"])
def test_unit_triplet_weight_is_the_mean_of_normalised_per_triplet_gradients(loss):
    """--triplet-weight unit: the parameters' gradient equals, computed triplet by triplet with
    autograd (float64), sum_i g_i / (T ||o_i||), g_i the gradient of triplet i's loss and o_i
    that loss's gradient at the network's outputs (features and saliency of its images)."""
    batch = as_float64(default_collate(PlaneTriplets(3, seed=7).items))
    torch.manual_seed(0)
    net = small_net().double().train()
    params = list(net.parameters())
    state = {k: v.clone() for k, v in net.state_dict().items()}

    backward_unit_triplets(net, batch, loss, 1.0, ITERATIONS, scale=0.25)
    unit = torch.cat([p.grad.flatten() for p in params])

    net.load_state_dict(state)
    outputs = net(triplet_images(batch, loss))
    flat = [x for xs in outputs for x in xs]
    q_r0, q_r1, r1_r0 = align_triplet(None, batch, loss, ITERATIONS, outputs)
    total = total_loss(T_r0_r1=batch["T_r0_r1"], iterates_q_r0=q_r0, iterates_q_r1=q_r1, iterates_r1_r0=r1_r0)["total"]
    expected = 0
    for i in range(3):
        at_outputs = torch.autograd.grad(total[i], flat, retain_graph=True)
        norm = torch.sqrt(sum(g.square().sum() for g in at_outputs))
        g_i = torch.autograd.grad(total[i], params, retain_graph=True)
        expected = expected + 0.25 * torch.cat([g.flatten() for g in g_i]) / norm
    assert torch.allclose(unit, expected, rtol=1e-9, atol=1e-12 * expected.abs().max().item())
    # and it is not the plain mean-loss gradient (the weights differ between triplets)
    plain = torch.cat([g.flatten() for g in torch.autograd.grad(total.sum(), params, retain_graph=True)])
    assert not torch.allclose(unit / unit.norm(), plain / plain.norm(), atol=1e-3)


def test_unit_triplet_weight_with_a_level_left_out():
    """--iterations 0,... leaves a level's outputs without gradient: they count as zero, not as an error."""
    batch = as_float64(default_collate(PlaneTriplets(2, seed=7).items))
    torch.manual_seed(0)
    net = small_net().double().train()
    backward_unit_triplets(net, batch, "full", 1.0, (0, 2, 2, 2), scale=0.5)
    grad = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
    assert torch.isfinite(grad).all() and grad.abs().max() > 0
