r"""Phase 0, the warm start: regress the network onto the hand-made features (a deviation).

The paper starts from VGG-16 features pretrained on ImageNet, which cannot be downloaded
here. Started from random weights instead, the full loss diverges (the consistency of the
final estimates grew from 9 to 37 m + rad in 184 steps, ``data_small/models/full_from_scratch.csv``)
and no run of the paper's losses from random weights relocalized better than the identity.
A start that already aligns across conditions fixes that: the network is first regressed
onto the hand-made invariant features of ``tcref.handcrafted``, then trained by the paper's
losses from there (``python -m tcref train --loss warmstart``, then ``--init`` it).

Per image and level :math:`l`, with :math:`H^l` the 3 hand-made channels:

.. math::
    L_0 = \sum_{l=0}^{3} \operatorname{mean}\big( (F^l_{0..2} - H^l)^2 \big)
        + \operatorname{mean}\big( (F^l_{3..15} - \tfrac12)^2 \big)
        + \operatorname{mean}\big( (S^l - s_0)^2 \big),

so the other 13 channels start constant (they cancel in every residual, and the paper's
losses are free to use them) and the saliency starts uniform at :math:`s_0` =
``SALIENCY`` (a constant factor on saliency cancels in :math:`\delta = H^{-1} g`).

Its training (:func:`warmstart_step`) reads only images: the ``r0``, ``r1`` and ``q`` images
of the training triplets, in the order of the triplet stream of ``tcref.train`` (no pose, no
depth, no alignment), one Adam step of learning rate ``LR`` per micro-batch, through the
same :func:`tcref.train_step.optimizer_step` (clipped, a non-finite step skipped) as the
paper's losses.
"""

import torch

from tcref import baselines, handcrafted
from tcref.train_step import optimizer_step

SALIENCY = 0.9  # the uniform saliency the warm start regresses to
OTHER_CHANNELS = 0.5  # the value of the feature channels beyond the hand-made ones
LR = 1e-3  # Adam's learning rate of the warm start
FRAMES = ("r0", "r1", "q")  # the images of a triplet it regresses
# The warm start steps once per micro-batch (no accumulation to 16 triplets): a regression
# wants many small steps (data_small/models/README.md, "Deviations from the paper").


def warmstart_targets(rgb, levels=4):
    """The regression targets of images ``(B, 3, H, W)``: the hand-made pyramid ``[(B, 3, H_l, W_l)]``."""
    with torch.no_grad():
        return handcrafted.feature_pyramid(baselines.grayscale(rgb), levels)


def warmstart_loss(features, saliency, targets):
    r"""Eq. :math:`L_0` of the module docstring, per image.

    Args:
        features, saliency: the network's output, lists of ``(B, C, H_l, W_l)`` and ``(B, 1, H_l, W_l)``.
        targets: :func:`warmstart_targets` of the same images.

    Returns:
        ``(B,)`` the loss of each image, summed over levels.
    """
    total = 0.0
    for F, S, target in zip(features, saliency, targets):
        k = target.shape[1]
        total = total + ((F[:, :k] - target) ** 2).mean((1, 2, 3)) \
            + ((F[:, k:] - OTHER_CHANNELS) ** 2).mean((1, 2, 3)) + ((S - SALIENCY) ** 2).mean((1, 2, 3))
    return total  # (B,)


def backward_images(model, batch, triplets):
    """Back-propagate the regression of a batch of triplets' images, summed and divided by ``triplets``.

    A triplet's loss is the mean of :func:`warmstart_loss` over its images ``r0, r1, q``.
    The ``backward`` of :func:`tcref.train_step.optimizer_step`; returns ``{"total": (B,)}``.
    """
    rgb = torch.cat([batch[f]["rgb"] for f in FRAMES])  # (3B, 3, H, W), frame by frame
    B = batch["r0"]["rgb"].shape[0]
    targets = warmstart_targets(rgb)
    out = {"total": warmstart_loss(*model(rgb), targets).view(len(FRAMES), B).mean(0)}  # (B,)
    (out["total"].sum() / triplets).backward()
    return out


def warmstart_step(model, optimizer, micro_batches):
    """One optimizer step of the warm start over the micro-batches' images (:func:`backward_images`).

    Returns:
        dict: ``skipped``, ``grad_norm`` and ``total``, the mean loss (``tcref.train_step.optimizer_step``).
    """
    return optimizer_step(model, optimizer, micro_batches, backward_images)
