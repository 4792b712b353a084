"""tcref.train, the loop and its command line: the schedule and --lr/--lam, resume, --init,
the recipe in the checkpoint, periodic validation, DDP, one-line errors.

Most tests train a narrow network on synthetic triplets (a textured plane seen from
cameras moved sideways, 32×48 pixels, few iterations), so that they take seconds; the
helpers here (``PlaneTriplets``, ``small_net``, ``run_main``) serve the tests of
tcref.train_objective, tcref.train_step, tcref.train_recipe and tcref.warmstart too.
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

from tcref import se3, train, train_cli, warp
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


def as_float64(batch):
    if isinstance(batch, dict):
        return {k: as_float64(v) for k, v in batch.items()}
    return batch.double() if isinstance(batch, torch.Tensor) and batch.is_floating_point() else batch


def test_schedule_is_the_papers():
    assert train.schedule(0, 5) == (1e-4, 10.0) and train.schedule(4, 5) == (1e-4, 10.0)
    assert train.schedule(5, 5) == (1e-5, 1.0)
    assert train.schedule(9, 5, (1e-4,), (10.0,)) == (1e-4, 10.0)  # one value: every step
    assert train.schedule(9, 5, (1e-3,), None) == (1e-3, None)  # no lambda (the warm start)
    with pytest.raises(ValueError, match="lr: expected the phases' values"):
        train.schedule(0, 0, "warmstart")  # the warm start's rate is tcref.warmstart.LR, not a schedule's


def parse_options(tmp_path, *options):
    """The trainer's arguments for a small run writing ``tmp_path / "net.pt"``; later options win."""
    parser = argparse.ArgumentParser()
    train_cli.configure_parser(parser)
    return parser.parse_args(["--out", str(tmp_path / "net.pt"), "--widths", ",".join(map(str, WIDTHS)),
                              "--iterations", ",".join(map(str, ITERATIONS)), "--micro-batch", "8",
                              "--epoch-triplets", "16", "--steps", "3", "--quiet", *options])


def run_main(tmp_path, dataset, *options, finishes=None):
    """Train with ``parse_options``; the checkpoint and the rows of the log. ``finishes``: the run's expected
    return (True: finished, False: stopped by --max-minutes), unchecked if ``None``."""
    finished = train.train_run(parse_options(tmp_path, *options), torch.device("cpu"), 0, 1, dataset)
    assert finishes is None or finished == finishes
    return torch.load(tmp_path / "net.pt", weights_only=True), list(csv.DictReader(open(tmp_path / "net.csv")))


def test_resume_after_an_interruption_gives_the_uninterrupted_parameters(tmp_path):
    dataset = PlaneTriplets(24)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    uninterrupted, log = run_main(tmp_path / "a", dataset)
    interrupted, _ = run_main(tmp_path / "b", dataset, "--max-minutes", "0", finishes=False)  # stops after one step
    assert interrupted["train"]["progress"]["step"] == 1 and interrupted["train"]["optimizer"] is not None
    resumed, resumed_log = run_main(tmp_path / "b", dataset, "--resume", finishes=True)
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
    assert second["train"]["parts"] == [first["train"]["recipe"]]  # the chain: the --init run's recipe
    weights = [k for k, v in first["model"].items() if v.is_floating_point() and "running" not in k]
    change = [(first["model"][k] - second["model"][k]).abs().max().item() for k in weights]
    assert 0 < max(change) <= 2e-5  # one Adam step of lr 1e-5 away from the --init weights
    with pytest.raises(ValueError, match="--init"):
        run_main(tmp_path / "b", dataset, "--widths", "4,4,4,4,4", "--init", init, "--force")
    args = parse_options(tmp_path / "b", "--epoch-triplets", "0", "--init", init)
    args.steps = None
    with pytest.raises(ValueError, match="--epoch-triplets"):
        train.train_run(args, torch.device("cpu"), 0, 1, dataset)


def test_coarse_saliency_lr_steps_the_two_coarsest_saliency_heads_k_times_as_far(tmp_path):
    """Adam's first step moves every weight by lr * g / (|g| + eps), at most lr: 1e-4 for every
    parameter, 100 * 1e-4 for the saliency heads of levels 2 and 3 with --coarse-saliency-lr 100."""
    dataset = PlaneTriplets(24)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first, _ = run_main(tmp_path / "a", dataset, "--iterations", "1,1,1,1")
    second, log = run_main(tmp_path / "b", dataset, "--iterations", "1,1,1,1", "--init", str(tmp_path / "a" / "net.pt"),
                           "--epoch-triplets", "0", "--steps", "1", "--lr", "1e-4", "--coarse-saliency-lr", "100")
    assert float(log[0]["lr"]) == 1e-4 and second["train"]["recipe"]["coarse_saliency_lr"] == 100
    change = {k: (first["model"][k] - second["model"][k]).abs().max().item() for k in first["model"]
              if first["model"][k].is_floating_point() and "running" not in k}
    coarse = [k for k in change if k.startswith(("saliency_heads.2.", "saliency_heads.3."))]
    assert len(coarse) == 4 and all(0.5e-2 < change[k] <= 1.0002e-2 for k in coarse), change
    assert all(change[k] <= 1.02e-4 for k in change if k not in coarse)  # the float32 rounding of weights near 1
    run_main(tmp_path / "b", dataset, "--iterations", "1,1,1,1", "--max-minutes", "0", "--force")
    with pytest.raises(ValueError, match=r"other settings \(coarse_saliency_lr\)"):
        run_main(tmp_path / "b", dataset, "--iterations", "1,1,1,1", "--coarse-saliency-lr", "10", "--resume")


def test_triplet_weight_is_part_of_the_recipe_and_resume_checks_it(tmp_path):
    dataset = PlaneTriplets(24)
    interrupted, _ = run_main(tmp_path, dataset, "--triplet-weight", "unit", "--max-minutes", "0")
    assert interrupted["train"]["recipe"]["triplet_weight"] == "unit"
    with pytest.raises(ValueError, match="triplet_weight"):
        run_main(tmp_path, dataset, "--resume")  # the default is "loss"
    resumed, log = run_main(tmp_path, dataset, "--triplet-weight", "unit", "--resume")
    assert resumed["train"]["progress"]["step"] == 3 and len(log) == 3
    # a checkpoint from before the option (and before lr, lam and the chain were recorded) resumes as
    # "loss" with the paper's schedule, what it was trained with
    (tmp_path / "old").mkdir()
    old, _ = run_main(tmp_path / "old", dataset, "--max-minutes", "0")
    for key in ("triplet_weight", "lr", "lam"):
        del old["train"]["recipe"][key]
    del old["train"]["parts"]
    torch.save(old, tmp_path / "old" / "net.pt")
    resumed_old, log = run_main(tmp_path / "old", dataset, "--resume")
    assert resumed_old["train"]["progress"]["step"] == 3 and resumed_old["train"]["recipe"]["lr"] == (1e-4, 1e-5)
    assert [float(row["lr"]) for row in log] == [1e-4, 1e-5, 1e-5]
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
               "--quiet", "--threads", "1", "--triplet-weight", triplet_weight, "--init", "random"]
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


def test_lr_and_lam_give_the_phases_values_and_the_recipe_records_them(tmp_path):
    """--lr/--lam: two values, the initialisation epoch's and the later one (default: the paper's);
    one value, every step. The recipe holds the values used, and --resume checks them."""
    dataset = PlaneTriplets(24)
    for i, (options, expected) in enumerate([
            ((), [(1e-4, 10.0), (1e-5, 1.0), (1e-5, 1.0)]),
            (("--lr", "1e-4", "--lam", "10"), [(1e-4, 10.0)] * 3),
            (("--lr", "2e-4,3e-5", "--lam", "5,0"), [(2e-4, 5.0), (3e-5, 0.0), (3e-5, 0.0)])]):
        (tmp_path / str(i)).mkdir()
        checkpoint, log = run_main(tmp_path / str(i), dataset, "--iterations", "1,1,1,1", *options)
        assert [(float(row["lr"]), float(row["lam"])) for row in log] == expected
        recipe = checkpoint["train"]["recipe"]
        assert (recipe["lr"], recipe["lam"]) == tuple(tuple(dict.fromkeys(v)) for v in zip(*expected))
    run_main(tmp_path / "0", dataset, "--iterations", "1,1,1,1", "--max-minutes", "0", "--force")
    with pytest.raises(ValueError, match=r"other settings \(lr\)"):
        run_main(tmp_path / "0", dataset, "--iterations", "1,1,1,1", "--lr", "1e-4", "--resume")


def test_command_line_errors_are_one_line(tmp_path, capsys):
    from tcref.__main__ import main

    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "net.pt")]) == 2
    assert "manifest.json" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "net.pt"), "--device", "tpu"]) == 2
    assert "--device" in capsys.readouterr().err
    out = ["train", "--data", str(DATA), "--out", str(tmp_path / "net.pt")]
    for options, message in [
            (["--micro-batch", "0"], "--micro-batch: expected a positive number of triplets per forward pass, got 0"),
            (["--lr", "fast"], "--lr: expected comma-separated floats, got 'fast'"),
            (["--lr", "1e-4,1e-5,1e-6"], "--lr: expected 1 or 2 values, got '1e-4,1e-5,1e-6'"),
            (["--lr", "0"], "--lr: expected positive numbers, got '0'"),
            (["--lam", "-1"], "--lam: expected non-negative numbers, got '-1'"),
            (["--coarse-saliency-lr", "0"], "--coarse-saliency-lr: expected a positive multiplier, got 0.0"),
            (["--loss", "warmstart", "--lam", "10"], "--lam: --loss warmstart has no lambda"),
            (["--recipe", str(DATA / "models" / "ours.pt"), "--steps", "3"], "--recipe sets --steps"),
            (["--iterations", "4,4"], "--iterations: expected 4 values, got '4,4'"),
            (["--steps", "0"], "--steps: expected a positive integer, got 0"),
            (["--checkpoint-every", "0"], "--checkpoint-every: expected a positive integer, got 0")]:
        assert main(out + options) == 2, options
        error = capsys.readouterr().err
        assert error.count("\n") == 1 and message in error, (options, error)


def test_periodic_validation_is_logged(tmp_path):
    """--val-data relocalizes that town's test pairs every --val-every steps and at the end."""
    _, log = run_main(tmp_path, PlaneTriplets(24), "--val-data", str(DATA), "--val-every", "2", "--val-pairs", "2")
    filled = [row["step"] for row in log if row["val_success@0.25"] != ""]
    assert filled == ["1", "2"]  # after steps 2 and 3 (0-based step 1; the last)
    assert all(0 <= float(row["val_success@0.25"]) <= 1 and float(row["val_median_t_m"]) > 0
               for row in log if row["step"] in filled)
    # the ceiling: the same pairs started at the truth keep at least as many within 0.25 m (bundled pairs)
    assert all(float(row["val_ceiling@0.25"]) >= float(row["val_success@0.25"]) for row in log if row["step"] in filled)


def test_resume_with_the_steps_done_finishes_the_run_there(tmp_path):
    dataset = PlaneTriplets(24)
    interrupted, _ = run_main(tmp_path, dataset, "--max-minutes", "0")  # stops after one step
    finished, log = run_main(tmp_path, dataset, "--resume", "--steps", "1")
    assert finished["train"]["optimizer"] is None and finished["train"]["progress"]["step"] == 1 and len(log) == 1
    for key, value in interrupted["model"].items():
        assert torch.equal(value, finished["model"][key]), key
    with pytest.raises(ValueError, match="finished"):
        run_main(tmp_path, dataset, "--resume", "--steps", "1")  # no optimizer state kept


def test_data_pools_the_training_triplets_of_several_towns():
    """--data A,B trains on A's triplets then B's, each read from its own root."""
    one = train.training_triplets(str(DATA))
    both = train.training_triplets(f"{DATA},{DATA}")
    assert len(both) == 2 * len(one)
    last, same = both[len(one) + 7], one[7]
    assert last["sequence_q"] == same["sequence_q"] and torch.equal(last["q"]["rgb"], same["q"]["rgb"])
    with pytest.raises(ValueError, match="--data: expected a dataset root"):
        train.training_triplets(",")


def test_an_existing_out_is_replaced_only_with_force_and_a_run_stopped_before_its_first_step_resumes(
        tmp_path, capsys, monkeypatch):
    """--out and its log are refused without --force or --resume; the checkpoint written before the first
    step lets a run killed during it resume to the uninterrupted parameters; random weights with the full
    loss warn (one line) that they diverge."""
    dataset = PlaneTriplets(24)
    (tmp_path / "a").mkdir()
    uninterrupted, _ = run_main(tmp_path / "a", dataset)
    assert "warning: the full loss from random weights diverged" in capsys.readouterr().err
    with pytest.raises(FileExistsError, match="--out .*net.pt .*net.csv already exist; --force"):
        run_main(tmp_path / "a", dataset)
    run_main(tmp_path / "a", dataset, "--force", "--steps", "1")

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "optimizer_step", killed)
    with pytest.raises(KeyboardInterrupt):
        run_main(tmp_path / "b", dataset)
    monkeypatch.undo()
    assert torch.load(tmp_path / "b" / "net.pt", weights_only=True)["train"]["progress"]["step"] == 0
    resumed, log = run_main(tmp_path / "b", dataset, "--resume", finishes=True)
    assert len(log) == 3
    for key, value in uninterrupted["model"].items():
        assert torch.equal(value, resumed["model"][key]), key


def test_train_defaults_to_one_thread_and_its_help_says_so():
    parser = argparse.ArgumentParser()
    train_cli.configure_parser(parser)
    assert parser.parse_args(["--out", "x.pt"]).threads == 1
    assert "(default: 1;" in " ".join(parser.format_help().split())
    assert list(train_cli.LOSSES) == list(train.PHASES)


def test_the_loop_does_not_import_its_command_line():
    """``tcref.train_cli`` imports ``tcref.train`` (in ``main``), never the other way: no circle."""
    code = "import sys, tcref.train; print('tcref.train_cli' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
