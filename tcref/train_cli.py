"""The command line of ``python -m tcref train`` (the training loop is ``tcref.train``'s).

This module imports neither torch nor the solver, so ``--help`` answers at once; :func:`main`
sets up the device and the processes, then runs ``tcref.train.train_run`` (or the chain of
``--recipe``), which checks every option and ``--out`` before the first step.
"""

import os

LOSSES = ("full", "vo", "warmstart")  # --loss: the keys of tcref.train.PHASES
THREADS = 1  # torch threads per process: the tensors are small


def configure_parser(parser):
    parser.add_argument("--data", default="data_small", help="dataset root, or several joined by commas, whose "
                        "training triplets are pooled (default: %(default)s)")
    parser.add_argument("--out", required=True, help="checkpoint to write, e.g. data_small/models/ours.pt; "
                        "an existing one (or its log) is replaced only with --force, continued with --resume")
    parser.add_argument("--log", help="CSV log of every term per step (default: --out with .csv)")
    parser.add_argument("--recipe", metavar="CHECKPOINT", help="rerun the recipe of this checkpoint, every run of its "
                        "chain from random weights (the earlier ones to --out's name with _part1, _part2, ...)")
    parser.add_argument("--loss", choices=LOSSES, help="full: Ours (default); vo: Ours (VO); "
                        "warmstart: phase 0, regression onto hand-made features")
    parser.add_argument("--steps", type=int, help="optimizer steps in all (default: 2 epochs)")
    parser.add_argument("--epoch-triplets", type=int, help="triplets of the initialisation epoch (default: all; "
                        "0: none, every step at the later learning rate and lambda)")
    parser.add_argument("--lr", metavar="LR[,LR_LATER]", help="Adam's learning rate: the initialisation epoch's "
                        "and the later one, or one for every step (default: 1e-4,1e-5; warmstart: 1e-3)")
    parser.add_argument("--lam", metavar="LAM[,LAM_LATER]", help="lambda of the accuracy term, likewise "
                        "(default: 10,1; warmstart: none)")
    parser.add_argument("--init", metavar="CHECKPOINT", help="start from this checkpoint's weights (e.g. Ours (VO)) "
                        "with a fresh optimizer, instead of random weights")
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
    parser.add_argument("--max-minutes", type=float, help="stop (and checkpoint) after this wall time")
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

    if args.threads < 1:
        raise ValueError(f"--threads: expected >= 1, got {args.threads}")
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
