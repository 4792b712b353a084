"""The recipe of a training run, kept in its checkpoint, and the chain of runs that made a network.

A checkpoint of ``python -m tcref train`` holds, under ``train``:

- ``recipe``: the settings of its run (``loss``, ``seed``, ``epoch_triplets``, ``steps``,
  ``steps_per_epoch``, ``iterations``, ``effective_batch``, ``micro_batch``, ``processes``,
  ``triplet_weight``, ``lr`` and ``lam``: the values of the schedule's two phases, the
  initialisation epoch's and the later one's, or one value for every step, defaults filled in
  (with ``steps_per_epoch`` they give the value of every step; ``lam`` is ``None`` for the
  warm start, which has none), ``coarse_saliency_lr`` (the multiplier of the coarse saliency
  heads' learning rate), and
  ``init``: the file its weights started from, as given, or ``None`` for random weights);
- ``parts``: the recipes of the runs before it, oldest first: the first from random weights,
  each next one, and this run, from the weights of the one before (``--init``).

So a checkpoint says how to make it from nothing: ``python -m tcref train --recipe
CHECKPOINT --out OUT`` reruns the parts and the run (:func:`run_chain`), writing the parts
to ``OUT_part1.pt``, ``OUT_part2.pt``, ... beside ``OUT``; with ``--resume`` it keeps the
finished parts, resumes the unfinished one and goes on. The network's widths are the
checkpoint's ``config``.

Checkpoints written before the chain, the explicit ``lr``/``lam`` and ``coarse_saliency_lr``
were recorded still read (:func:`upgrade`): their runs used the fixed schedule of their loss
and no multiplier, and their ``parts`` are unknown (a chain whose first run has an ``init`` is
incomplete). An unfinished one from before ``coarse_saliency_lr`` does not resume: its
optimizer has one group of parameters, where ``tcref.train.parameter_groups`` makes two.
"""

import copy
import time
from pathlib import Path

from tcref.files import read_checkpoint
from tcref.net import CHECKPOINT_KIND

OLD_SCHEDULES = {"warmstart": ((1e-3,), None), "full": ((1e-4, 1e-5), (10.0, 1.0)),
                 "vo": ((1e-4, 1e-5), (10.0, 1.0))}  # loss -> (lr, lam) of runs that did not record them
SETTINGS = {"loss": "loss", "seed": "seed", "epoch_triplets": "epoch_triplets", "steps": "steps",
            "micro_batch": "micro_batch", "triplet_weight": "triplet_weight",
            "coarse_saliency_lr": "coarse_saliency_lr"}  # recipe key -> argument (as is)
LISTS = {"iterations": "iterations", "lr": "lr", "lam": "lam"}  # recipe key -> argument (comma-separated)
RECIPE_OPTIONS = ["--loss", "--seed", "--epoch-triplets", "--steps", "--micro-batch", "--triplet-weight",
                  "--coarse-saliency-lr", "--iterations", "--lr", "--lam", "--init", "--widths"]  # what --recipe sets


def upgrade(recipe):
    """A recipe as this version writes it: ``triplet_weight`` (``"loss"``), ``lr``/``lam`` (the fixed
    schedule of their loss) and ``coarse_saliency_lr`` (1) filled in for runs from before those were recorded."""
    lr, lam = OLD_SCHEDULES.get(recipe.get("loss"), (None, None))
    recipe = dict(recipe)
    for key, value in (("triplet_weight", "loss"), ("lr", lr), ("lam", lam), ("coarse_saliency_lr", 1.0)):
        recipe.setdefault(key, value)
    return recipe


def differences(saved, recipe, ignore=("steps",)):
    """The keys of ``recipe`` whose value differs in ``saved`` (:func:`upgrade`\\ d), but ``ignore``."""
    saved = upgrade(saved)
    return [k for k in recipe if k not in ignore and saved.get(k) != recipe[k]]


def read_training(path, device="cpu"):
    """The checkpoint at ``path`` (``tcref.files.read_checkpoint``), checked to be one of ``python -m tcref train``."""
    checkpoint = read_checkpoint(path, device)
    if checkpoint.get("kind") != CHECKPOINT_KIND or "train" not in checkpoint:
        raise ValueError(f"{path}: not a tcref training checkpoint")
    return checkpoint


def chain(checkpoint):
    """The recipes of the runs that made ``checkpoint``, oldest first, its own last (:func:`upgrade`\\ d)."""
    train = checkpoint["train"]
    return [upgrade(r) for r in train.get("parts", [])] + [upgrade(train["recipe"])]


def part_paths(out, count):
    """Where :func:`run_chain` writes ``count`` runs: ``OUT_part1.pt``, ..., and the last at ``out`` itself."""
    out = Path(out)
    return [out.with_name(f"{out.stem}_part{i + 1}{out.suffix}") for i in range(count - 1)] + [out]


def part_arguments(args, recipe, widths, init, out, log):
    """``args`` with the settings of ``recipe`` and ``widths``, starting from ``init``, writing ``out`` and ``log``."""
    part = copy.copy(args)
    for key, name in SETTINGS.items():
        setattr(part, name, recipe[key])
    for key, name in LISTS.items():
        setattr(part, name, None if recipe[key] is None else ",".join(map(repr, recipe[key])))
    part.widths, part.init, part.out, part.log, part.recipe = ",".join(map(str, widths)), init, str(out), log, None
    return part


def run_chain(args, train_run):
    """``--recipe``: train every run of the checkpoint's chain in order (module docstring).

    Args:
        args: the parsed ``python -m tcref train`` arguments (``recipe``, ``out``, ``resume``,
            ``max_minutes``, and those a recipe does not set: ``data``, ``device``, ``val_*`` ...).
        train_run: ``train_run(part_args) -> bool``, one run of ``tcref.train`` (True: finished).

    Raises:
        ValueError: naming the options given with ``--recipe``, an incomplete chain, or a part
        file of ``--out`` saved with other settings.
    """
    given = [option for option in RECIPE_OPTIONS if getattr(args, option[2:].replace("-", "_")) is not None]
    if given:
        raise ValueError(f"--recipe sets {', '.join(given)}: leave them out (or train without --recipe)")
    checkpoint = read_training(args.recipe)
    runs = chain(checkpoint)
    if runs[0]["init"] is not None:
        raise ValueError(f"--recipe {args.recipe}: its chain is incomplete: its first run started from "
                         f"{runs[0]['init']!r}, whose recipe it does not hold (written before tcref recorded "
                         f"chains); rerun that run by hand and --init the next from it")
    paths = part_paths(args.out, len(runs))
    start = time.perf_counter()
    for i, (recipe, path) in enumerate(zip(runs, paths)):
        init = str(paths[i - 1]) if i else None
        log = args.log if path == paths[-1] else None
        part = part_arguments(args, recipe, checkpoint["config"]["widths"], init, path, log)
        if args.resume and path.exists():
            saved = read_training(path)
            if saved["train"]["optimizer"] is None:  # finished: keep it if it is this run
                changed = differences(saved["train"]["recipe"], {**recipe, "init": init}, ignore=("processes",))
                changed += ["widths"] if saved["config"] != checkpoint["config"] else []
                if changed:
                    raise ValueError(f"{path}: saved with other settings ({', '.join(changed)}) than run {i + 1} "
                                     f"of --recipe {args.recipe}; remove it or choose another --out")
                continue
        part.resume = args.resume and path.exists()
        if args.max_minutes is not None:  # what is left of it; none left: stop after the first step
            part.max_minutes = max(0.0, args.max_minutes - (time.perf_counter() - start) / 60)
        if not train_run(part):  # out of time: --resume goes on from here
            break
    return 0
