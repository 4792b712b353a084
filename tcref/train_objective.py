r"""The training objective of a triplet: the network, the three alignments, Eq. (final-loss).

Each training triplet :math:`\{r_0, r_1, q\}` is aligned three times with
``tcref.align.align_pyramid`` (q→r0, q→r1, r1→r0; identity initialisation; 16, 12, 8, 4
iterations coarse to fine), and the loss of Eq. (final-loss) (``tcref.losses.total_loss``)
is what ``tcref.train_step`` back-propagates through the unrolled solver into the network.
Only the references' relative pose ``T_r0_r1`` is read (visual odometry); the ground-truth
query poses of a triplet are never touched.

- ``loss="full"`` ("Ours") reads ``r0, r1, q``; ``loss="vo"`` ("Ours (VO)") reads the
  references alone, drops the two consistency terms and keeps :math:`\lambda \sum_k L_a`
  (Adam is invariant to the constant factor).
- ``backend`` is that of ``tcref.align.align`` (``"auto"``; ``"reference"``: autograd
  through the plain iteration, the solver a reader copies).

**Per-triplet unit gradients** (:func:`backward_unit_triplets`, ``--triplet-weight unit``).
Under the gradient clip of ``tcref.train_step`` the direction of a step is, in effect, the
gradient of its one worst triplet: the norms of single steps' gradients span orders of
magnitude (``data_small/models/README.md``, "Deviations from the paper"), because a triplet whose alignment is close to diverging has an ill-conditioned solver
Jacobian. ``unit`` computes each triplet's gradient at the network's outputs (every level's
features and saliency of its images), divides it by its norm and only then back-propagates
through the network, so that every triplet of a step has one vote. The default, ``loss``, is
the paper's gradient of the mean loss. On the validation town (all 240 pairs;
``data_small/models/FINDINGS.md``), 100 steps from Ours' part 1 (22.9% within 0.25 m) gave
27.1% with ``unit`` against 22.9% with ``loss`` at lr 1e-4 and :math:`\lambda = 10`, and
25.4% against 25.0% after the paper's drop: the bundled Ours and Ours (VO) use ``unit`` in
part 2.
"""

import torch

from tcref.align import align_pyramid
from tcref.losses import total_loss

ITERATIONS = (16, 12, 8, 4)  # Gauss-Newton iterations per level, coarsest (3) first
FRAMES = {"full": ["r0", "r1", "q"], "vo": ["r0", "r1"]}  # loss -> the frames of a triplet it reads


def triplet_frames(loss="full"):
    """The frames of a triplet that ``loss`` reads: ``r0, r1, q`` (``"full"``), the references alone (``"vo"``)."""
    if loss not in FRAMES:
        raise ValueError(f"loss: expected one of {', '.join(FRAMES)} (the triplet losses), got {loss!r}")
    return FRAMES[loss]


def triplet_images(batch, loss="full"):
    """The images the network sees for ``loss``: ``(F B, 3, H, W)``, frame by frame (:func:`triplet_frames`)."""
    return torch.cat([batch[f]["rgb"] for f in triplet_frames(loss)])


def align_triplet(net, batch, loss="full", iterations=ITERATIONS, outputs=None, backend="auto"):
    """The network on the triplet's images, then the three alignments of Eq. (final-loss).

    Args:
        net: ``FeatureSaliencyNet`` (or a DDP wrapper of one).
        batch: collated ``tcref.data.TripletDataset`` items; reads ``r0``, ``r1``
            (``rgb``, ``depth``, ``K``) and ``q`` (``rgb``, ``K``) only.
        loss: ``"full"`` (Ours) or ``"vo"`` (Ours (VO): the references alone, no query).
        outputs: the network's ``(features, saliency)`` on :func:`triplet_images`, if already
            computed (then ``net`` is not called).
        backend: the solver's, as ``tcref.align.align``.

    Returns:
        iterates of ``T_q_r0``, of ``T_q_r1`` (both ``None`` for ``"vo"``) and of
        ``T_r1_r0``: lists of ``(B, 4, 4)``, coarsest level first.
    """
    frames = triplet_frames(loss)
    B = batch["r0"]["rgb"].shape[0]
    features, saliency = net(triplet_images(batch, loss)) if outputs is None else outputs  # one BatchNorm batch
    # One split per level, not a slice per frame: the backward of a split writes the frames' gradients into
    # one tensor, where each slice's would fill a whole zero tensor of its own.
    features, saliency = ([x.split(B) for x in xs] for xs in (features, saliency))
    F = {f: [x[i] for x in features] for i, f in enumerate(frames)}
    S = {f: [x[i] for x in saliency] for i, f in enumerate(frames)}

    def align(refs, queries):  # -> iterates of T_query_ref for each (ref, query), one batched call
        def stack(frames, x):  # the frames' levels side by side in the batch
            return [torch.cat(levels) for levels in zip(*(x[f] for f in frames))]

        def data(frames, key):
            return torch.cat([batch[f][key] for f in frames])

        iterates = align_pyramid(stack(refs, F), stack(refs, S), data(refs, "depth"), data(refs, "K"),
                                 stack(queries, F), stack(queries, S), data(queries, "K"), iterations=iterations,
                                 backend=backend)
        return [[T[i * B:(i + 1) * B] for T in iterates] for i in range(len(refs))]

    if loss == "vo":
        return None, None, align(["r0"], ["r1"])[0]
    # q -> r0, q -> r1 and r1 -> r0 as one registration of batch 3B: the same numbers, a third of the calls
    return tuple(align(["r0", "r1", "r0"], ["q", "q", "r1"]))


def triplet_losses(net, batch, loss="full", lam=1.0, iterations=ITERATIONS, backend="auto"):
    """Eq. (final-loss) of a batch of triplets (:func:`align_triplet`, then ``total_loss``).

    Only ``T_r0_r1`` is read of the triplet's poses. Returns the dict of
    ``tcref.losses.total_loss``, entries ``(B,)``.
    """
    q_r0, q_r1, r1_r0 = align_triplet(net, batch, loss, iterations, backend=backend)
    return total_loss(T_r0_r1=batch["T_r0_r1"], iterates_q_r0=q_r0, iterates_q_r1=q_r1, iterates_r1_r0=r1_r0, lam=lam)


def backward_unit_triplets(model, batch, loss, lam, iterations, scale, backend="auto"):
    r"""Back-propagate ``scale`` times the sum over the batch's triplets of each triplet's *unit* gradient.

    The gradient of Eq. (final-loss) at the network's outputs (every level's features and
    saliency of the triplet's images) is computed first; each triplet's part is divided by
    its norm, :math:`\bar o_i / \lVert \bar o_i \rVert`, and only then sent through the
    network. One triplet, one vote (``--triplet-weight unit``; module docstring).

    Returns:
        the dict of ``tcref.losses.total_loss``, entries ``(B,)``.
    """
    outputs = model(triplet_images(batch, loss))
    leaves = [[x.detach().requires_grad_(True) for x in xs] for xs in outputs]
    q_r0, q_r1, r1_r0 = align_triplet(None, batch, loss, iterations, leaves, backend)
    out = total_loss(T_r0_r1=batch["T_r0_r1"], iterates_q_r0=q_r0, iterates_q_r1=q_r1, iterates_r1_r0=r1_r0, lam=lam)
    out["total"].sum().backward()  # into the leaves only
    B = len(out["total"])
    # (F B, ., h, w) each, frame-major rows; a level run with 0 iterations gets no gradient
    grads = [torch.zeros_like(x) if x.grad is None else x.grad for xs in leaves for x in xs]
    norm = torch.stack([g.reshape(-1, B, g[0].numel()).square().sum((0, 2)) for g in grads]).sum(0).sqrt()  # (B,)
    weight = torch.where(norm > 0, scale / norm, 0.0).repeat(len(grads[0]) // B)  # (F B,); NaN stays NaN
    torch.autograd.backward([x for xs in outputs for x in xs],
                            [g * weight.reshape(-1, 1, 1, 1) for g in grads])
    return out


def backward_triplets(model, batch, triplets, loss="full", lam=1.0, iterations=ITERATIONS, triplet_weight="loss",
                      backend="auto"):
    """Back-propagate the batch's summed loss (``triplet_weight="loss"``) or unit gradients (``"unit"``,
    :func:`backward_unit_triplets`), divided by ``triplets``, the triplets of the whole optimizer step.

    Returns:
        the dict of ``tcref.losses.total_loss``, entries ``(B,)``.
    """
    if triplet_weight == "unit":
        return backward_unit_triplets(model, batch, loss, lam, iterations, 1.0 / triplets, backend)
    if triplet_weight != "loss":
        raise ValueError(f"triplet_weight: expected 'loss' or 'unit', got {triplet_weight!r}")
    out = triplet_losses(model, batch, loss, lam, iterations, backend)
    (out["total"].sum() / triplets).backward()
    return out
