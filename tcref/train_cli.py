"""The command line of ``python -m tcref train`` (the training loop is ``tcref.train``'s).

This module imports neither torch nor the solver, so ``--help`` answers at once; :func:`main`
checks the options that concern the whole command (``--threads``, ``--max-minutes``, ``--force`` with
``--resume``, the datasets), fills in the start (:func:`start_weights`), sets up the device and the processes,
then runs ``tcref.train.train_run`` (or the chain of ``--recipe``), which checks every other option and
``--out`` before the first step.
"""

import math
import os
from pathlib import Path

from tcref.files import bundled_root, dataset_folder
from tcref.options import check_counts

LOSSES = ("full", "vo", "warmstart")  # --loss: the keys of tcref.train.PHASES
THREADS = 1  # torch threads per process: the tensors are small
WARM_START = "models/warmstart.pt"  # in the bundled dataset: where --loss full and vo start by default
RANDOM = "random"  # --init random: random weights (the full loss diverges from them)
BUNDLED_STEPS = 240  # the default --steps on the bundled data: 2 epochs of its 1920 training triplets, 16 a step


def configure_parser(parser):
    parser.add_argument("--data", help="dataset root, or several joined by commas, whose training triplets are "
                        "pooled (default: the bundled data_small/, found from any folder)")
    parser.add_argument("--out", required=True, help="checkpoint to write, e.g. data_small/models/ours.pt; "
                        "an existing one (or its log) is replaced only with --force, continued with --resume")
    parser.add_argument("--log", help="CSV log of every term per step (default: --out with .csv)")
    parser.add_argument("--recipe", metavar="CHECKPOINT", help="rerun the recipe of this checkpoint, every run of its "
                        "chain from random weights (the earlier ones to --out's name with _part1, _part2, ...)")
    parser.add_argument("--loss", choices=LOSSES, help="full: Ours (default); vo: Ours (VO); "
                        "warmstart: phase 0, regression onto hand-made features")
    parser.add_argument("--steps", type=int, help="optimizer steps in all (default: 2 epochs, 2 × ceil(epoch "
                        f"triplets / 16); {BUNDLED_STEPS} on the bundled data)")
    parser.add_argument("--epoch-triplets", type=int, help="triplets of the initialisation epoch (default: all; "
                        "0: none, every step at the later learning rate and lambda)")
    parser.add_argument("--lr", metavar="LR[,LR_LATER]", help="Adam's learning rate: the initialisation epoch's "
                        "and the later one, or one for every step (default: 1e-4,1e-5; warmstart: 1e-3)")
    parser.add_argument("--lam", metavar="LAM[,LAM_LATER]", help="lambda of the accuracy term, likewise "
                        "(default: 10,1; warmstart: none)")
    parser.add_argument("--init", metavar="CHECKPOINT", help="start from this checkpoint's weights with a fresh "
                        f"optimizer (default: the bundled warm start, data_small/{WARM_START}, for --loss full and vo, "
                        f"as the bundled networks were; random weights for --loss warmstart); '{RANDOM}': random "
                        "weights, from which the full loss diverges")
    parser.add_argument("--coarse-saliency-lr", type=float, metavar="K", help="multiply the learning rate of the "
                        "saliency heads of the two coarsest levels by K (default: 1, the paper's)")
    parser.add_argument("--triplet-weight", choices=["loss", "unit"],
                        help="loss: the gradient of the mean loss (the paper, default); unit: the mean of each "
                        "triplet's gradient scaled to unit norm at the network's outputs")
    parser.add_argument("--micro-batch", type=int, help="triplets per forward pass (default: 1)")
    parser.add_argument("--iterations", help="iterations per level, coarsest first (default: 16,12,8,4)")
    parser.add_argument("--widths", help="encoder channels (default: tcref.net.SMALL_WIDTHS, the bundled networks')")
    parser.add_argument("--seed", type=int, help="of the weights and the triplet order (default: 0)")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    parser.add_argument("--threads", type=int, default=THREADS, help="torch CPU threads per process (default: "
                        "%(default)s; the tensors are small, and more threads ran slower on a busy 2-core machine)")
    parser.add_argument("--checkpoint-every", type=int, default=10, help="steps between checkpoints, besides one "
                        "before the first step and one at the end (default: %(default)s)")
    parser.add_argument("--max-minutes", type=float, help="stop (and checkpoint) after this wall time (0: after "
                        "the first step)")
    parser.add_argument("--resume", action="store_true", help="continue from --out")
    parser.add_argument("--force", action="store_true", help="replace an existing --out and its log")
    parser.add_argument("--val-data", metavar="DIR", help="a validation town (python -m tcref make-data --seed N "
                        "--out DIR): its test pairs are relocalized every --val-every steps and logged (val_*)")
    parser.add_argument("--val-every", type=int, default=25, help="steps between validations (default: %(default)s)")
    parser.add_argument("--val-pairs", type=int, default=48, help="validation pairs, evenly spread (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args):
    import torch  # here, not above: --help needs neither torch nor the solver
    import torch.distributed as dist

    from tcref.train import train_run, training_triplets
    from tcref.train_recipe import run_chain

    check_counts(("--threads", args.threads, 1))
    if args.max_minutes is not None and not (math.isfinite(args.max_minutes) and args.max_minutes >= 0):
        raise ValueError(f"--max-minutes: expected minutes >= 0 (0: stop after the first step), got {args.max_minutes}")
    if args.force and args.resume:
        raise ValueError("--force and --resume: expected one of them (--force starts the run again, --resume "
                         "continues it)")
    if not args.recipe:  # (a recipe names every run's start itself)
        args.init = start_weights(args.loss, args.init)
    if args.val_data is not None:
        dataset_folder(args.val_data, "--val-data")
    torch.set_num_threads(args.threads)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    try:
        device = torch.device(args.device)
    except RuntimeError:
        raise ValueError(f"--device: expected cpu or cuda, got {args.device!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here; use --device cpu")
    if distributed:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    rank, world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)
    try:
        dataset = training_triplets(args.data)
        if args.recipe:
            return run_chain(args, lambda part: train_run(part, device, rank, world, dataset))
        train_run(args, device, rank, world, dataset)
        return 0
    finally:
        if distributed:
            dist.destroy_process_group()


def start_weights(loss, init):
    """``--init`` as ``tcref.train.train_run`` takes it: a checkpoint, or ``None`` for random weights. Left out
    (``None``), the bundled warm start for the alignment losses (full, vo), random weights for the warm start's
    own regression; ``"random"``: random weights.

    Raises:
        FileNotFoundError: the default warm start is missing (the message says how to choose).
    """
    if init == RANDOM:
        return None
    if init is not None or loss == "warmstart":
        return init
    path = bundled_root() / WARM_START
    if not path.is_file():
        raise FileNotFoundError(f"--init: the default start of --loss {loss or 'full'}, the bundled warm start "
                                f"{path}, is missing; give --init CHECKPOINT, or --init {RANDOM} for random weights")
    return str(path)


def interrupted(args):
    """What Ctrl-C leaves of a run (``python -m tcref``'s one line)."""
    out = Path(args.out)
    if args.recipe:
        return (f"the finished runs of the chain and the last checkpoint of the running one are kept beside {out}; "
                f"continue with the same command and --resume")
    if out.is_file():
        return (f"{out} holds the last checkpoint (written every {args.checkpoint_every} steps) and "
                f"{args.log or out.with_suffix('.csv')} its log; continue with the same command and --resume")
    return "nothing was written yet; run it again"
