"""tcref.train: steps that reduce the loss, skipped bad steps, resume, no ground truth, DDP.

Most tests train a narrow network on synthetic triplets (a textured plane seen from
cameras moved sideways, 32×48 pixels, few iterations), so that they take seconds; the
loss-reduction test uses two triplets of data_small; the bundled checkpoints are trained
by the documented command on data_small.
"""

import argparse
import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils.data import default_collate

from tcref import se3, train, warp
from tcref.net import FeatureSaliencyNet

DATA = Path(__file__).resolve().parents[1] / "data_small"
WIDTHS = (4, 4, 8, 8, 8)
ITERATIONS = (3, 3, 2, 2)
H, W = 32, 48


def plane_frame(texture, T_r0_c, K, depth=4.0):
    """The view of a fronto-parallel textured plane (depth ``depth`` in frame r0) from ``T_r0_c``."""
    D = torch.full((1, 1, H, W), depth)
    uv, _ = warp.warp_coords(D, K[None], K[None], T_r0_c[None].float())
    return {"rgb": warp.sample(texture, uv)[0], "depth": D[0], "depth_true": D[0],
            "labels": torch.zeros(H, W, dtype=torch.int64), "K": K, "T_w_c": T_r0_c}


class PlaneTriplets(torch.utils.data.Dataset):
    """Triplets in the format of ``tcref.data.TripletDataset``; the query is darker."""

    def __init__(self, n=16, seed=0):
        g = torch.Generator().manual_seed(seed)
        K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])
        self.items = []
        for _ in range(n):
            texture = torch.nn.functional.interpolate(torch.rand(1, 3, H // 4, W // 4, generator=g),
                                                      size=(H, W), mode="bilinear", align_corners=False)
            shift = [se3.exp(torch.cat([0.2 * torch.randn(2, generator=g, dtype=torch.float64),
                                        torch.zeros(4, dtype=torch.float64)])) for _ in range(2)]
            r0, r1, q = (plane_frame(texture, T, K) for T in (torch.eye(4, dtype=torch.float64), *shift))
            q["rgb"] = 0.5 * q["rgb"] + 0.2
            self.items.append({"r0": r0, "r1": r1, "q": q, "T_r0_r1": shift[0],
                               "T_q_r0": se3.inv(shift[1]), "T_q_r1": se3.inv(shift[1]) @ shift[0],
                               "condition_r": "sunny", "condition_q": "night"})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, index):
        return self.items[index]


def small_net():
    torch.manual_seed(0)
    return FeatureSaliencyNet(WIDTHS).train()


def test_a_few_steps_reduce_the_loss_on_a_fixed_batch():
    """Two data_small triplets, the paper's initialisation phase (lr 1e-4, lambda 10), the
    accuracy term (the consistency terms, across conditions, are noisy for an untrained
    network): 8 steps take the loss below half (observed: 1316 -> ~300)."""
    from tcref.data import TripletDataset

    triplets = TripletDataset(DATA, "train")
    batch = [default_collate([triplets[0], triplets[1]])]
    torch.manual_seed(0)
    net = FeatureSaliencyNet().train()
    optimizer = torch.optim.Adam(net.parameters(), lr=train.LR_INIT)
    total = [train.train_step(net, optimizer, batch, "vo", train.LAMBDA_INIT)["total"] for _ in range(8)]
    assert min(total[-3:]) < 0.5 * total[0], total


def state(net):
    return {k: v.clone() for k, v in net.state_dict().items()}


def test_a_non_finite_batch_is_skipped_and_changes_nothing():
    net = small_net()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    batches = [default_collate(PlaneTriplets(2).items)]
    batches[0]["q"]["rgb"][0, :, 5, 7] = float("nan")
    before = state(net)
    stats = train.train_step(net, optimizer, batches, "full", 1.0, ITERATIONS)
    assert stats["skipped"]
    after = state(net)
    assert all(torch.equal(before[k], after[k]) for k in before)  # weights and BatchNorm statistics
    assert not optimizer.state  # Adam never stepped
    assert all(p.grad is None for p in net.parameters())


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
    expected = train.triplet_losses(net, clean, "full", 1.0, ITERATIONS)["total"]
    assert torch.equal(train.triplet_losses(net, poisoned, "full", 1.0, ITERATIONS)["total"], expected)


def test_schedule_is_the_papers():
    assert train.schedule(0, 5) == (1e-4, 10.0) and train.schedule(4, 5) == (1e-4, 10.0)
    assert train.schedule(5, 5) == (1e-5, 1.0)


def parse_options(tmp_path, *options):
    """The trainer's arguments for a small run writing ``tmp_path / "net.pt"``; later options win."""
    parser = argparse.ArgumentParser()
    train.configure_parser(parser)
    return parser.parse_args(["--out", str(tmp_path / "net.pt"), "--widths", ",".join(map(str, WIDTHS)),
                              "--iterations", ",".join(map(str, ITERATIONS)), "--micro-batch", "8",
                              "--epoch-triplets", "16", "--steps", "3", "--quiet", *options])


def run_main(tmp_path, dataset, *options):
    assert train._train(parse_options(tmp_path, *options), torch.device("cpu"), 0, 1, dataset) == 0
    return torch.load(tmp_path / "net.pt", weights_only=True), list(csv.DictReader(open(tmp_path / "net.csv")))


def test_resume_after_an_interruption_gives_the_uninterrupted_parameters(tmp_path):
    dataset = PlaneTriplets(24)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    uninterrupted, log = run_main(tmp_path / "a", dataset)
    interrupted, _ = run_main(tmp_path / "b", dataset, "--max-minutes", "0")  # stops after one step
    assert interrupted["train"]["progress"]["step"] == 1 and interrupted["train"]["optimizer"] is not None
    resumed, resumed_log = run_main(tmp_path / "b", dataset, "--resume")
    assert resumed["train"]["progress"]["step"] == 3 and resumed["train"]["optimizer"] is None
    for key, value in uninterrupted["model"].items():
        assert torch.equal(value, resumed["model"][key]), key
    assert [row["total"] for row in log] == [row["total"] for row in resumed_log]
    assert [float(row["lr"]) for row in log] == [1e-4, 1e-5, 1e-5]  # the epoch boundary, crossed
    loaded = FeatureSaliencyNet.load(tmp_path / "a" / "net.pt")
    assert not loaded.training and torch.equal(loaded.state_dict()["saliency_heads.0.bias"],
                                               uninterrupted["model"]["saliency_heads.0.bias"])



def test_init_starts_from_a_checkpoint_and_epoch_zero_skips_the_initialisation_epoch(tmp_path):
    dataset = PlaneTriplets(24)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first, _ = run_main(tmp_path / "a", dataset, "--loss", "vo")
    init = str(tmp_path / "a" / "net.pt")
    second, log = run_main(tmp_path / "b", dataset, "--epoch-triplets", "0", "--steps", "1", "--init", init)
    assert [(float(row["lr"]), float(row["lam"])) for row in log] == [(1e-5, 1.0)]
    assert second["train"]["recipe"]["init"] == init
    weights = [k for k, v in first["model"].items() if v.is_floating_point() and "running" not in k]
    change = [(first["model"][k] - second["model"][k]).abs().max().item() for k in weights]
    assert 0 < max(change) <= 2e-5  # one Adam step of lr 1e-5 away from the --init weights
    with pytest.raises(ValueError, match="--init"):
        run_main(tmp_path / "b", dataset, "--widths", "4,4,4,4,4", "--init", init)
    args = parse_options(tmp_path / "b", "--epoch-triplets", "0", "--init", init)
    args.steps = None
    with pytest.raises(ValueError, match="--epoch-triplets"):
        train._train(args, torch.device("cpu"), 0, 1, dataset)


def test_triplet_weight_is_part_of_the_recipe_and_resume_checks_it(tmp_path):
    dataset = PlaneTriplets(24)
    interrupted, _ = run_main(tmp_path, dataset, "--triplet-weight", "unit", "--max-minutes", "0")
    assert interrupted["train"]["recipe"]["triplet_weight"] == "unit"
    with pytest.raises(ValueError, match="triplet_weight"):
        run_main(tmp_path, dataset, "--resume")  # the default is "loss"
    resumed, log = run_main(tmp_path, dataset, "--triplet-weight", "unit", "--resume")
    assert resumed["train"]["progress"]["step"] == 3 and len(log) == 3
    # a checkpoint from before the option resumes as "loss", the weighting it was trained with
    (tmp_path / "old").mkdir()
    old, _ = run_main(tmp_path / "old", dataset, "--max-minutes", "0")
    del old["train"]["recipe"]["triplet_weight"]
    torch.save(old, tmp_path / "old" / "net.pt")
    assert run_main(tmp_path / "old", dataset, "--resume")[0]["train"]["progress"]["step"] == 3
    with pytest.raises(ValueError, match="warmstart"):
        run_main(tmp_path, dataset, "--loss", "warmstart", "--triplet-weight", "unit")


DRIVER = """
import os, sys, types
import torch
sys.path.insert(0, {tests!r})
import test_train
data = types.ModuleType("tcref.data")  # the synthetic triplets stand in for data_small
data.TripletDataset = lambda root, split: test_train.PlaneTriplets(16)
sys.modules["tcref.data"] = data
import tcref.__main__
import tcref.train
nets = []
class Recorded(tcref.train.FeatureSaliencyNet):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        nets.append(self)
tcref.train.FeatureSaliencyNet = Recorded
status = tcref.__main__.main(sys.argv[1:])
torch.save(nets[0].state_dict(), os.path.join({out!r}, "rank%s.pt" % os.environ["RANK"]))
sys.exit(status)
"""


@pytest.mark.parametrize("triplet_weight", ["loss", "unit"])
def test_two_process_torchrun_keeps_replicas_identical(tmp_path, triplet_weight):
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER.format(tests=str(Path(__file__).parent), out=str(tmp_path)))
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               str(driver), "train", "--out", str(tmp_path / "net.pt"), "--widths", ",".join(map(str, WIDTHS)),
               "--iterations", "2,2,1,1", "--micro-batch", "4", "--steps", "2", "--epoch-triplets", "16",
               "--quiet", "--threads", "1", "--triplet-weight", triplet_weight]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parents[1])}
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    rank0, rank1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    initial = small_net().state_dict()
    for key in rank0:
        assert torch.equal(rank0[key], rank1[key]), key
    assert not torch.equal(rank0["feature_heads.0.weight"], initial["feature_heads.0.weight"])
    checkpoint = torch.load(tmp_path / "net.pt", weights_only=True)
    assert checkpoint["train"]["recipe"]["processes"] == 2
    assert checkpoint["train"]["recipe"]["triplet_weight"] == triplet_weight
    assert torch.equal(checkpoint["model"]["feature_heads.0.weight"], rank0["feature_heads.0.weight"])


def test_command_line_errors_are_one_line(tmp_path, capsys):
    from tcref.__main__ import main

    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "net.pt")]) == 2
    assert "manifest.json" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "net.pt"), "--device", "tpu"]) == 2
    assert "--device" in capsys.readouterr().err


def test_warm_start_regresses_onto_the_handmade_features(tmp_path):
    """Phase 0: the regression of tcref.warmstart falls, at its own learning rate, and a
    network that outputs exactly the targets has zero loss."""
    from tcref import warmstart

    _, log = run_main(tmp_path, PlaneTriplets(16), "--loss", "warmstart", "--micro-batch", "16",
                      "--epoch-triplets", "0", "--steps", "6")
    total = [float(row["total"]) for row in log]
    assert {float(row["lr"]) for row in log} == {warmstart.LR} and total[-1] < 0.9 * total[0], total
    rgb = PlaneTriplets(2)[0]["q"]["rgb"][None]
    targets = warmstart.warmstart_targets(rgb)
    perfect = [torch.cat([t, torch.full_like(t[:, :1], warmstart.OTHER_CHANNELS).expand(-1, 13, -1, -1)], 1)
               for t in targets]
    saliency = [torch.full_like(t[:, :1], warmstart.SALIENCY) for t in targets]
    assert warmstart.warmstart_loss(perfect, saliency, targets).abs().max() < 1e-12
    assert warmstart.warmstart_loss([p + 0.1 for p in perfect], saliency, targets).min() > 0.01


def test_periodic_validation_is_logged(tmp_path):
    """--val-data relocalizes that town's test pairs every --val-every steps and at the end."""
    _, log = run_main(tmp_path, PlaneTriplets(24), "--val-data", str(DATA), "--val-every", "2", "--val-pairs", "2")
    filled = [row["step"] for row in log if row["val_success@0.25"] != ""]
    assert filled == ["1", "2"]  # after steps 2 and 3 (0-based step 1; the last)
    assert all(0 <= float(row["val_success@0.25"]) <= 1 and float(row["val_median_t_m"]) > 0
               for row in log if row["step"] in filled)


def test_resume_with_the_steps_done_finishes_the_run_there(tmp_path):
    dataset = PlaneTriplets(24)
    interrupted, _ = run_main(tmp_path, dataset, "--max-minutes", "0")  # stops after one step
    finished, log = run_main(tmp_path, dataset, "--resume", "--steps", "1")
    assert finished["train"]["optimizer"] is None and finished["train"]["progress"]["step"] == 1 and len(log) == 1
    for key, value in interrupted["model"].items():
        assert torch.equal(value, finished["model"][key]), key
    with pytest.raises(ValueError, match="finished"):
        run_main(tmp_path, dataset, "--resume", "--steps", "1")  # no optimizer state kept



def step_with_solver(monkeypatch, solver, net, batch, loss):
    """Loss ``(B,)`` and the gradient of every parameter (one vector) of :func:`train.triplet_losses`
    with ``solver`` in place of ``align_pyramid``."""
    monkeypatch.setattr(train, "align_pyramid", solver)
    total = train.triplet_losses(net, batch, loss, 1.0, ITERATIONS if batch["r0"]["rgb"].shape[-1] == W
                                 else train.ITERATIONS)["total"]
    total.sum().backward()
    return total.detach(), torch.cat([p.grad.flatten() for p in net.parameters()])


def as_float64(batch):
    if isinstance(batch, dict):
        return {k: as_float64(v) for k, v in batch.items()}
    return batch.double() if isinstance(batch, torch.Tensor) and batch.is_floating_point() else batch


@pytest.mark.parametrize("loss", ["full", "vo"])
def test_a_step_gives_the_loss_and_gradients_of_the_straightforward_solver(monkeypatch, loss):
    """The training step with tcref's fast solver (per-level factors, the analytic backward of
    tcref.unrolled) and with tcref.bench's straightforward one (autograd through the plain
    iteration) on a fixed batch, in float64: the same loss and gradients (measured: 2e-11 and
    4e-10 relative)."""
    from tcref.bench import straightforward_align_pyramid

    batch = as_float64(default_collate(PlaneTriplets(2, seed=3).items))
    (loss_fast, grad_fast), (loss_plain, grad_plain) = (
        step_with_solver(monkeypatch, solver, small_net().double(), batch, loss)
        for solver in (train.align_pyramid, straightforward_align_pyramid))
    assert torch.allclose(loss_fast, loss_plain, rtol=1e-9, atol=0)
    assert (grad_fast - grad_plain).abs().max() <= 1e-8 * grad_plain.abs().max()


@pytest.mark.skipif(not (DATA / "manifest.json").is_file(), reason="data_small/ is not built")
def test_a_float32_step_on_a_bundled_triplet_follows_the_straightforward_solver(monkeypatch):
    """The same comparison in float32 on a data_small triplet (default network, full loss, 16/12/8/4
    iterations). Measured: loss 6e-7, gradients 1.2e-3 relative, while either solver's float32
    gradient is 9.5% from the float64 one: through the 120 unrolled iterations float32 is this coarse."""
    from tcref.bench import straightforward_align_pyramid
    from tcref.data import TripletDataset

    batch = default_collate([TripletDataset(DATA, "train")[0]])
    results = []
    for solver in (train.align_pyramid, straightforward_align_pyramid):
        torch.manual_seed(0)
        results.append(step_with_solver(monkeypatch, solver, FeatureSaliencyNet().train(), batch, "full"))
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
        batched = train.align_triplet(net, batch, "full", ITERATIONS)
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

    train.backward_unit_triplets(net, batch, loss, 1.0, ITERATIONS, scale=0.25)
    unit = torch.cat([p.grad.flatten() for p in params])

    net.load_state_dict(state)
    outputs = net(train.triplet_images(batch, loss))
    flat = [x for xs in outputs for x in xs]
    total = train.total_loss(batch["T_r0_r1"], *train.align_triplet(None, batch, loss, ITERATIONS, outputs))["total"]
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
