"""tcref.train_recipe: a checkpoint's recipe and its chain of --init runs; --recipe reruns the chain
(resumably) and gives the weights of the runs made by hand; old recipes still read; the bundled
networks carry the chains their README documents."""

from pathlib import Path

import pytest
import torch

from tcref.__main__ import main
from tcref.train_recipe import chain, part_paths, upgrade
from test_train import DATA

SMALL = ["--data", str(DATA), "--widths", "4,4,8,8,8", "--iterations", "2,2,1,1", "--micro-batch", "1", "--quiet"]


def load(path):
    return torch.load(path, weights_only=True)


def test_a_recipe_reruns_its_chain_with_the_weights_of_the_runs_by_hand(tmp_path, capsys):
    """Two runs by hand on data_small (a warm start of 2 steps, then Ours (VO) of 1 step from it at one
    lr and lambda, its coarse saliency heads at 10x), then --recipe of the second: stopped after its first step, resumed, the same weights."""
    hand, rerun = tmp_path / "hand", tmp_path / "rerun"
    assert main(["train", "--loss", "warmstart", "--epoch-triplets", "0", "--steps", "2",
                 "--out", str(hand / "ws.pt"), *SMALL]) == 0
    assert main(["train", "--loss", "vo", "--init", str(hand / "ws.pt"), "--steps", "1", "--seed", "1",
                 "--lr", "1e-4", "--lam", "10", "--coarse-saliency-lr", "10", "--out", str(hand / "vo.pt"), *SMALL]) == 0
    by_hand = [load(hand / "ws.pt"), load(hand / "vo.pt")]
    assert [r["loss"] for r in chain(by_hand[1])] == ["warmstart", "vo"]

    recipe = ["train", "--recipe", str(hand / "vo.pt"), "--out", str(rerun / "mine.pt"), "--data", str(DATA), "--quiet"]
    assert main(recipe + ["--max-minutes", "0"]) == 0  # stops after one step of the first run
    assert load(rerun / "mine_part1.pt")["train"]["progress"]["step"] == 1 and not (rerun / "mine.pt").exists()
    assert main(recipe + ["--resume"]) == 0
    rerun_checkpoints = [load(rerun / "mine_part1.pt"), load(rerun / "mine.pt")]
    for made, expected in zip(rerun_checkpoints, by_hand):
        assert made["train"]["optimizer"] is None and made["model"].keys() == expected["model"].keys()
        for key, value in expected["model"].items():
            assert torch.equal(made["model"][key], value), key
    for made, expected in zip(chain(rerun_checkpoints[1]), chain(by_hand[1])):
        assert {**made, "init": None} == {**expected, "init": None}
    assert chain(rerun_checkpoints[1])[1]["init"] == str(rerun / "mine_part1.pt")

    assert main(recipe + ["--resume"]) == 0  # finished: every run is kept as it is
    capsys.readouterr()
    other = ["train", "--recipe", str(hand / "ws.pt"), "--out", str(rerun / "mine.pt"), "--data", str(DATA), "--resume"]
    assert main(other) == 2  # mine.pt is not the warm start of that recipe
    error = capsys.readouterr().err
    assert "mine.pt: saved with other settings (loss," in error, error


def test_a_chain_recorded_before_chains_is_incomplete(tmp_path, capsys):
    old = load(DATA / "models" / "ours.pt")
    del old["train"]["parts"]
    old["train"]["recipe"] = {k: v for k, v in old["train"]["recipe"].items() if k not in ("lr", "lam")}
    torch.save(old, tmp_path / "old.pt")
    assert main(["train", "--recipe", str(tmp_path / "old.pt"), "--out", str(tmp_path / "new.pt")]) == 2
    error = capsys.readouterr().err
    assert f"its chain is incomplete: its first run started from {old['train']['recipe']['init']!r}" in error
    assert upgrade(old["train"]["recipe"])["lr"] == (1e-4, 1e-5) and not (tmp_path / "new.pt").exists()


def test_part_paths():
    assert part_paths("out/mine.pt", 3) == [Path("out/mine_part1.pt"), Path("out/mine_part2.pt"), Path("out/mine.pt")]


BUNDLED_CHAINS = {  # data_small/models/README.md, "How they were made":
    # (loss, steps, seed, micro_batch, epoch_triplets, triplet_weight, lr, lam, coarse_saliency_lr)
    "warmstart.pt": [("warmstart", 169, 0, 2, 0, "loss", (1e-3,), None, 1.0),
                     ("warmstart", 165, 0, 2, 0, "loss", (1e-3,), None, 1.0)],
    **{name: [(loss, 160, 0, 8, 3200, "loss", (1e-4, 1e-5), (10.0, 1.0), 1.0),
              (loss, 300, 1, 8, 6400, "unit", (1e-4, 1e-5), (10.0, 1.0), 1.0),
              (loss, 2000, 2, 8, 32000, "unit", (1e-4, 1e-5), (10.0, 1.0), 1.0),  # all inside the initialisation epoch
              (loss, 700, 3, 8, 0, "unit", (1e-5,), (1.0,), 1.0),  # the paper's drop
              (loss, 400, 4, 8, 0, "unit", (1e-4,), (1.0,), 100.0)]  # the coarse saliency heads at 100x
       for name, loss in (("ours.pt", "full"), ("ours_vo.pt", "vo"))},
}


@pytest.mark.parametrize("name", list(BUNDLED_CHAINS))
def test_the_bundled_networks_carry_their_documented_chains(name):
    runs = chain(load(DATA / "models" / name))
    expected = BUNDLED_CHAINS["warmstart.pt"] + (BUNDLED_CHAINS[name] if name != "warmstart.pt" else [])
    assert [(r["loss"], r["steps"], r["seed"], r["micro_batch"], r["epoch_triplets"], r["triplet_weight"], r["lr"],
             r["lam"], r["coarse_saliency_lr"]) for r in runs] == expected
    assert runs[0]["init"] is None and all(r["init"] for r in runs[1:])
    assert all(r["iterations"] == (16, 12, 8, 4) and r["processes"] == 1 for r in runs)
