"""tcref.warmstart, phase 0: the regression onto the hand-made features, zero at its targets; its
training reads only images, falls at its own learning rate, and takes no triplet-loss option."""

import pytest
import torch
from torch.utils.data import default_collate

from tcref import warmstart
from test_train import PlaneTriplets, run_main, small_net


def perfect_outputs(targets):
    """The network outputs that the regression asks for: the targets, the other channels, the saliency."""
    features = [torch.cat([t, torch.full_like(t[:, :1], warmstart.OTHER_CHANNELS).expand(-1, 13, -1, -1)], 1)
                for t in targets]
    return features, [torch.full_like(t[:, :1], warmstart.SALIENCY) for t in targets]


def test_the_regression_is_zero_at_its_targets_only():
    rgb = PlaneTriplets(2)[0]["q"]["rgb"][None]
    targets = warmstart.warmstart_targets(rgb)
    features, saliency = perfect_outputs(targets)
    assert warmstart.warmstart_loss(features, saliency, targets).abs().max() < 1e-12
    assert warmstart.warmstart_loss([f + 0.1 for f in features], saliency, targets).min() > 0.01
    assert warmstart.warmstart_loss(features, [s - 0.1 for s in saliency], targets).min() > 0.01


def test_a_triplets_loss_is_the_mean_over_its_three_images_and_reads_nothing_else():
    batch = default_collate(PlaneTriplets(2).items)
    for key in ("T_r0_r1", "T_q_r0", "T_q_r1"):
        batch[key][:] = float("nan")
    for frame in ("r0", "r1", "q"):
        for key in ("depth", "depth_true", "K", "T_w_c"):
            batch[frame][key][:] = float("nan")
    net = small_net().eval()
    out = warmstart.backward_images(net, batch, 2)
    images = torch.cat([batch[f]["rgb"] for f in ("r0", "r1", "q")])
    with torch.no_grad():
        per_image = warmstart.warmstart_loss(*net(images), warmstart.warmstart_targets(images))  # (6,)
    assert torch.allclose(out["total"], per_image.view(3, 2).mean(0), rtol=1e-6, atol=0)
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_warm_start_regresses_onto_the_handmade_features(tmp_path):
    """python -m tcref train --loss warmstart: the regression falls, at its own learning rate, one step per
    micro-batch; the recipe records that learning rate and no lambda."""
    checkpoint, log = run_main(tmp_path, PlaneTriplets(16), "--loss", "warmstart", "--micro-batch", "16",
                               "--epoch-triplets", "0", "--steps", "6")
    total = [float(row["total"]) for row in log]
    assert {float(row["lr"]) for row in log} == {warmstart.LR} and total[-1] < 0.9 * total[0], total
    assert {row["lam"] for row in log} == {""}
    recipe = checkpoint["train"]["recipe"]
    assert (recipe["lr"], recipe["lam"], recipe["effective_batch"]) == ((warmstart.LR,), None, 16)


def test_options_of_the_triplet_losses_are_refused(tmp_path):
    with pytest.raises(ValueError, match="--triplet-weight unit: only for the alignment losses .* not warmstart"):
        run_main(tmp_path, PlaneTriplets(16), "--loss", "warmstart", "--triplet-weight", "unit")
    with pytest.raises(ValueError, match="--lam: --loss warmstart has no lambda"):
        run_main(tmp_path, PlaneTriplets(16), "--loss", "warmstart", "--lam", "10")
