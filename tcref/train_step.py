r"""One optimizer step: gradient accumulation over micro-batches, clipping, a skipped bad step, DDP.

:func:`optimizer_step` is the step of every training phase; what is back-propagated per
micro-batch is its ``backward`` argument. :func:`train_step` is the step of the triplet
losses (``tcref.train_objective``); the warm start's is ``tcref.warmstart.warmstart_step``.

**Gradient clipping (a deviation).** The gradient of a step is rescaled to norm at most
``MAX_GRAD_NORM``. The paper does not mention it, but through 40 unrolled Gauss-Newton
iterations one triplet whose alignment diverges gives a gradient orders of magnitude above the
others (``data_small/models/README.md``, "Deviations from the paper"); unclipped, it inflates
Adam's second-moment estimate, whose memory is ~1000 steps, and training stalls. Adam is invariant to the scale of the gradient, so the
value of the bound only matters relative to the norms of typical steps.

**Robustness.** A step whose loss or gradient is non-finite on any process is skipped:
no optimizer update, and the BatchNorm running statistics of the step are restored, so a
bad batch never changes the model.

**Processes.** Under ``DistributedDataParallel`` each process takes its share of every
mini-batch; gradients are all-reduced once per step (on the last micro-batch), and the
BatchNorm running statistics of the replicas are averaged after it, so replicas stay equal.
"""

import contextlib
from functools import partial

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from tcref.train_objective import ITERATIONS, backward_triplets

MAX_GRAD_NORM = 1.0  # gradients are rescaled to at most this norm (not in the paper; module docstring)


def optimizer_step(model, optimizer, micro_batches, backward):
    """One optimizer step over the micro-batches (gradient accumulation), or a skipped one.

    Args:
        model: the network (or a DDP wrapper of one).
        optimizer: over its trainable parameters.
        micro_batches: collated ``tcref.data.TripletDataset`` batches of equal size.
        backward: ``backward(model, batch, triplets) -> dict of (B,) loss terms``; back-propagates
            the batch's part of the step's loss, its sum over the batch divided by ``triplets``
            (all triplets of the step, on this process).

    Returns:
        dict: ``skipped`` (bool), ``grad_norm`` (before clipping to ``MAX_GRAD_NORM``),
        and the mean of each loss term (across processes under DDP).
    """
    distributed = isinstance(model, DistributedDataParallel)
    net = model.module if distributed else model
    buffers = {name: b.clone() for name, b in net.named_buffers()}
    sums = {}
    for i, batch in enumerate(micro_batches):
        sync = not distributed or i == len(micro_batches) - 1  # DDP all-reduces on the last one
        with contextlib.nullcontext() if sync else model.no_sync():
            out = backward(model, batch, len(micro_batches) * len(batch["T_r0_r1"]))
        for key, value in out.items():
            sums[key] = sums.get(key, 0.0) + value.detach().mean().item() / len(micro_batches)
    params = [p for p in net.parameters() if p.requires_grad]
    grad_norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None]))
    stats = torch.tensor([grad_norm.item()] + list(sums.values()), dtype=torch.float64)
    if distributed:  # average the logged terms; a non-finite value anywhere gives NaN everywhere
        dist.all_reduce(stats)
        stats /= dist.get_world_size()
    skipped = not bool(torch.isfinite(stats).all())
    if not skipped:
        torch.nn.utils.clip_grad_norm_(params, MAX_GRAD_NORM)
    with torch.no_grad():
        for name, b in net.named_buffers():
            if skipped:
                b.copy_(buffers[name])
            elif distributed and b.is_floating_point():  # BatchNorm statistics: the mean of the replicas'
                dist.all_reduce(b)
                b /= dist.get_world_size()
    if not skipped:
        optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return {"skipped": skipped, "grad_norm": stats[0].item(), **dict(zip(sums, stats[1:].tolist()))}


def train_step(model, optimizer, micro_batches, loss="full", lam=1.0, iterations=ITERATIONS,
               triplet_weight="loss", backend="auto"):
    """One optimizer step of Eq. (final-loss) over the micro-batches (:func:`optimizer_step`).

    The loss is the mean over every triplet of the step (across processes under DDP);
    with ``triplet_weight="unit"`` the step's gradient is instead the mean of the triplets'
    unit gradients at the network's outputs (``tcref.train_objective.backward_unit_triplets``).
    ``backend`` is the solver's (``tcref.align.align``).

    Returns:
        dict: ``skipped``, ``grad_norm`` and the mean of each term of ``tcref.losses.total_loss``.
    """
    backward = partial(backward_triplets, loss=loss, lam=lam, iterations=iterations,
                       triplet_weight=triplet_weight, backend=backend)
    return optimizer_step(model, optimizer, micro_batches, backward)
