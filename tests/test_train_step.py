"""tcref.train_step: a step that reduces the loss, a skipped bad step that changes nothing, and the
same arithmetic for every phase (the triplet losses and the warm start through one optimizer_step)."""

import torch
from torch.utils.data import default_collate

from tcref.net import FeatureSaliencyNet
from tcref.train import LAMBDA_INIT, LR_INIT
from tcref.train_step import MAX_GRAD_NORM, optimizer_step, train_step
from test_train import DATA, ITERATIONS, PlaneTriplets, as_float64, small_net


def test_a_few_steps_reduce_the_loss_on_a_fixed_batch():
    """Two data_small triplets, the paper's initialisation phase (lr 1e-4, lambda 10), the
    accuracy term (the consistency terms, across conditions, are noisy for an untrained
    network): 8 steps take the loss below half (observed: 1316 -> ~300)."""
    from tcref.data import TripletDataset

    triplets = TripletDataset(DATA, "train")
    batch = [default_collate([triplets[0], triplets[1]])]
    torch.manual_seed(0)
    net = FeatureSaliencyNet().train()
    optimizer = torch.optim.Adam(net.parameters(), lr=LR_INIT)
    total = [train_step(net, optimizer, batch, "vo", LAMBDA_INIT)["total"] for _ in range(8)]
    assert min(total[-3:]) < 0.5 * total[0], total


def state(net):
    return {k: v.clone() for k, v in net.state_dict().items()}


def test_a_non_finite_batch_is_skipped_and_changes_nothing():
    net = small_net()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    batches = [default_collate(PlaneTriplets(2).items)]
    batches[0]["q"]["rgb"][0, :, 5, 7] = float("nan")
    before = state(net)
    stats = train_step(net, optimizer, batches, "full", 1.0, ITERATIONS)
    assert stats["skipped"]
    after = state(net)
    assert all(torch.equal(before[k], after[k]) for k in before)  # weights and BatchNorm statistics
    assert not optimizer.state  # Adam never stepped
    assert all(p.grad is None for p in net.parameters())


def test_a_step_is_the_clipped_adam_step_of_the_mean_loss():
    """train_step, written out: the gradient of the mean loss over the micro-batches' triplets, clipped
    to MAX_GRAD_NORM, one Adam step (float64, the same weights to rounding)."""
    from tcref.train_objective import triplet_losses

    micro_batches = [default_collate(PlaneTriplets(4, seed=2).items[i:i + 2]) for i in (0, 2)]
    nets = [small_net().double() for _ in range(2)]
    optimizers = [torch.optim.Adam(net.parameters(), lr=1e-3) for net in nets]
    batches = [as_float64(b) for b in micro_batches]
    stats = train_step(nets[0], optimizers[0], batches, "full", 1.0, ITERATIONS)
    totals = [triplet_losses(nets[1], b, "full", 1.0, ITERATIONS)["total"] for b in batches]
    torch.cat(totals).mean().backward()
    norm = torch.nn.utils.clip_grad_norm_(list(nets[1].parameters()), MAX_GRAD_NORM)
    optimizers[1].step()
    assert abs(stats["grad_norm"] - norm.item()) <= 1e-9 * norm.item() and norm > MAX_GRAD_NORM
    assert abs(stats["total"] - torch.cat(totals).mean().item()) <= 1e-9 * stats["total"]
    for (name, a), b in zip(nets[0].state_dict().items(), nets[1].state_dict().values()):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12), name


def test_optimizer_step_divides_by_the_triplets_of_the_whole_step():
    """The ``backward`` of optimizer_step is told every triplet of the step (2 micro-batches of 3: 6)."""
    net = small_net()
    seen = []

    def backward(model, batch, triplets):
        seen.append(triplets)
        total = model(batch["r0"]["rgb"])[1][0].mean((1, 2, 3))  # (B,)
        (total.sum() / triplets).backward()
        return {"total": total}

    micro_batches = [default_collate(PlaneTriplets(6).items[i:i + 3]) for i in (0, 3)]
    stats = optimizer_step(net, torch.optim.Adam(net.parameters(), lr=1e-3), micro_batches, backward)
    assert seen == [6, 6] and not stats["skipped"] and stats["grad_norm"] > 0
