r"""The training loop of ``python -m tcref train`` (its command line: ``tcref.train_cli``): the paper's schedule.

Every optimizer step is one ``tcref.train_step.optimizer_step`` over the micro-batches of
the triplet stream; what it back-propagates is the ``--loss``'s (:data:`PHASES`): Eq.
(final-loss) of ``tcref.train_objective`` (``full``: Ours; ``vo``: Ours (VO)), or the warm
start's regression onto hand-made features (``warmstart``, ``tcref.warmstart``, phase 0).

**The schedule** (paper §4), kept in kind and shortened in length:

- Adam; an *initialisation* epoch with learning rate 1e-4 and :math:`\lambda = 10`, then
  learning rate 1e-5 and :math:`\lambda = 1` (:func:`schedule`); ``--lr`` and ``--lam`` give
  the two phases' values (``--lr 1e-4,1e-5 --lam 10,1``, the default), or one value for
  every step (``--lr 1e-4 --lam 10``); the warm start has one learning rate, 1e-3, and no λ;
- gradient accumulation to an effective mini-batch of 16 triplets
  (``micro_batch × accumulation × processes = 16``); the warm start steps once per micro-batch;
- an **epoch** is ``--epoch-triplets`` triplets (default: every training triplet once),
  i.e. ``ceil(epoch_triplets / 16)`` optimizer steps; the data stream is the
  concatenation of seeded shuffled passes over the triplets (a ``DistributedSampler``
  with ``set_epoch(pass)``), so the schedule's epoch need not be a data pass;
- ``--init CHECKPOINT`` starts from a trained network's weights with a fresh optimizer
  (fine-tuning, e.g. Ours from the warm start) instead of random ones (``args.init`` ``None``; the
  command line's default for the alignment losses is the bundled warm start, ``tcref.train_cli``), and
  ``--epoch-triplets 0`` leaves out the initialisation epoch;
- ``--coarse-saliency-lr K`` steps the saliency heads of the two coarsest levels at K times
  the learning rate (default 1, the paper's; :func:`parameter_groups`). A deviation: the
  paper reports that the coarse saliency learns to down-weight cars and people, and on our
  short schedule it did so only at K = 100 (``data_small/models/FINDINGS.md``).

**Recipes.** Each checkpoint records its run's settings and the chain of runs its weights
came from (``tcref.train_recipe``); ``--recipe CHECKPOINT`` reruns that chain.

**Checkpoints** are written atomically (``tcref.files.write_atomically``) before the first step,
every ``--checkpoint-every`` steps and at the end, so that a run stopped at any time can be
resumed; a run refuses an existing ``--out`` or log unless ``--force`` (start again) or
``--resume``, which continues from the last checkpoint and
gives the parameters an uninterrupted run would have had (same data order, same optimizer
state); ``--resume --steps N`` of a run stopped at step ``N`` finishes it there. A
finished checkpoint keeps only the network (no optimizer state), to stay small.

**Processes.** Under ``torchrun --nproc_per_node N -m tcref train`` the network is
wrapped in ``DistributedDataParallel`` (gloo on CPU, nccl on CUDA), and each process takes
its share of every mini-batch (``tcref.train_step``).
"""

import csv
import math
import sys
import time
from functools import partial
from pathlib import Path
from typing import Callable, NamedTuple

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DistributedSampler, default_collate
from tqdm import tqdm

from tcref import warmstart
from tcref.files import check_output, dataset_folder, read_checkpoint, write_atomically
from tcref.net import CHECKPOINT_KIND, LEVELS, SMALL_WIDTHS, FeatureSaliencyNet
from tcref.train_objective import ITERATIONS, backward_triplets
from tcref.train_recipe import chain, differences, read_training, run_chain
from tcref.train_step import optimizer_step

EFFECTIVE_BATCH = 16  # triplets per optimizer step (paper: gradient accumulation)
COARSE_SALIENCY = tuple(f"saliency_heads.{level}." for level in (LEVELS - 2, LEVELS - 1))  # --coarse-saliency-lr
LR_INIT, LAMBDA_INIT = 1e-4, 10.0  # the first ("initialisation") epoch
LR, LAMBDA = 1e-5, 1.0  # afterwards
LOG_FIELDS = ["step", "epoch", "lr", "lam", "total", "consistency_q_r1", "consistency_q_r0", "accuracy",
              "final_consistency", "final_accuracy", "grad_norm", "skipped_steps", "elapsed_s",
              "val_success@0.25", "val_median_t_m", "val_auc@1m",
              "val_ceiling@0.25"]  # val_*: on --val-data, every --val-every steps (ceiling: started at the truth)


class Phase(NamedTuple):
    """What a ``--loss`` trains; the loop is the same for each."""
    lr: tuple  # default --lr: the initialisation epoch's, then the later one (one value: every step)
    lam: tuple  # default --lam, likewise; None: the loss has no lambda
    accumulate: bool  # True: EFFECTIVE_BATCH triplets per step; False: one step per micro-batch
    triplet_weights: tuple  # the --triplet-weight values it takes
    backward: Callable  # (lam, iterations, triplet_weight) -> the backward of tcref.train_step.optimizer_step


def _triplet_phase(loss):
    return Phase((LR_INIT, LR), (LAMBDA_INIT, LAMBDA), True, ("loss", "unit"),
                 lambda lam, iterations, weight: partial(backward_triplets, loss=loss, lam=lam,
                                                         iterations=iterations, triplet_weight=weight))


PHASES = {"full": _triplet_phase("full"), "vo": _triplet_phase("vo"),
          "warmstart": Phase((warmstart.LR,), None, False, ("loss",), lambda lam, iterations, weight:
                             warmstart.backward_images)}  # --loss -> Phase


def schedule(step, steps_per_epoch, lr=(LR_INIT, LR), lam=(LAMBDA_INIT, LAMBDA)):
    """``(lr, lam)`` of optimizer step ``step`` (0-based): the phases' first values during the
    initialisation epoch (its first ``steps_per_epoch`` steps), their last afterwards;
    a phase of one value holds for every step, and ``lam=None`` (no λ) gives ``None``."""
    for name, values in (("lr", lr), ("lam", lam or ())):
        if isinstance(values, str) or not all(isinstance(v, (int, float)) for v in values):
            raise ValueError(f"{name}: expected the phases' values, a tuple of numbers, got {values!r}")
    phase = 0 if step < steps_per_epoch else -1
    return lr[phase], None if lam is None else lam[phase]


def parameter_groups(net, coarse_saliency_lr):
    """Adam's parameter groups: every parameter of ``net`` at the schedule's learning rate times its
    group's ``lr_scale``, 1 but for the saliency heads of the two coarsest levels (``coarse_saliency_lr``)."""
    named = [(name, p) for name, p in net.named_parameters() if p.requires_grad]
    return [{"params": [p for name, p in named if not name.startswith(COARSE_SALIENCY)], "lr_scale": 1.0},
            {"params": [p for name, p in named if name.startswith(COARSE_SALIENCY)], "lr_scale": coarse_saliency_lr}]


def stream_indices(sampler, start, count):
    """Triplet indices ``start .. start + count`` of this process's stream of shuffled passes."""
    indices, per_pass = [], len(sampler)
    while len(indices) < count:
        data_pass, offset = divmod(start + len(indices), per_pass)
        sampler.set_epoch(data_pass)
        indices += list(sampler)[offset:offset + count - len(indices)]
    return indices


def to_device(batch, device):
    """Move a collated batch (nested dicts of tensors) to ``device``."""
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch.to(device) if isinstance(batch, torch.Tensor) else batch


def save_atomically(obj, path):
    """``torch.save`` to a temporary file beside ``path``, then rename it over ``path``."""
    write_atomically(path, lambda tmp: torch.save(obj, tmp))


def parse_list(text, name, kind=int, lengths=None):
    """``"a,b,..."`` as a tuple of ``kind``, of one of ``lengths`` entries if given."""
    try:
        values = tuple(kind(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated {kind.__name__}s, got {text!r}") from None
    if lengths and len(values) not in lengths:
        raise ValueError(f"{name}: expected {' or '.join(map(str, lengths))} values, got {text!r}")
    return values


def _phase_values(text, name, default, loss):
    """``--lr`` / ``--lam``: the given phase values, or ``default``; one or two numbers, ``--lr``'s positive."""
    if text is None:
        return default
    if default is None:
        raise ValueError(f"{name}: --loss {loss} has no lambda; leave {name} out")
    values = parse_list(text, name, float, (1, 2))
    if not all(math.isfinite(v) and (v > 0 or (v == 0 and name == "--lam")) for v in values):
        raise ValueError(f"{name}: expected {'non-negative' if name == '--lam' else 'positive'} numbers, got {text!r}")
    return values


def training_triplets(data=None):
    """The training triplets of ``data``: one dataset root, or several joined by commas
    (``"data_small,town11"``), pooled in that order; ``None``: the bundled dataset, from any folder."""
    from tcref.data import TripletDataset

    roots = [None] if data is None else [root for root in data.split(",") if root]
    if not roots:
        raise ValueError(f"--data: expected a dataset root or several joined by commas, got {data!r}")
    roots = [dataset_folder(root, "--data") for root in roots]
    towns = [TripletDataset(root, "train") for root in roots]
    for root, town in zip(roots, towns):
        if not len(town):
            raise ValueError(f"--data {root}: has no training triplets (made with make-data --only test?)")
    return towns[0] if len(towns) == 1 else torch.utils.data.ConcatDataset(towns)


def training_image_size(dataset):
    """``[W, H]`` of the images of a dataset of :func:`training_triplets` (its manifest's ``image_size``), recorded
    in every checkpoint so that evaluation and the cascade (``tcref.cascade``) know the size a network learned at."""
    towns = dataset.datasets if isinstance(dataset, torch.utils.data.ConcatDataset) else [dataset]
    sizes = {tuple(town.manifest["image_size"]) for town in towns if hasattr(town, "manifest")}
    if len(sizes) > 1:
        raise ValueError(f"--data: the towns have images of different sizes {sorted(sizes)}; expected one size")
    return list(sizes.pop()) if sizes else None


def train_run(args, device, rank, world, dataset):
    """One run: ``args`` (``configure_parser``'s) on ``dataset``; returns whether it finished (not out of time)."""
    loss = args.loss or "full"
    phase = PHASES[loss]
    iterations = parse_list(args.iterations or ",".join(map(str, ITERATIONS)), "--iterations", int, (4,))
    widths = parse_list(args.widths, "--widths") if args.widths else SMALL_WIDTHS
    lr_phases = _phase_values(args.lr, "--lr", phase.lr, loss)
    lam_phases = _phase_values(args.lam, "--lam", phase.lam, loss)
    seed = 0 if args.seed is None else args.seed
    micro_batch = 1 if args.micro_batch is None else args.micro_batch
    triplet_weight = args.triplet_weight or "loss"
    coarse_saliency_lr = 1.0 if args.coarse_saliency_lr is None else args.coarse_saliency_lr
    if not (math.isfinite(coarse_saliency_lr) and coarse_saliency_lr > 0):
        raise ValueError(f"--coarse-saliency-lr: expected a positive multiplier, got {coarse_saliency_lr}")
    for option, value in (("--steps", args.steps), ("--checkpoint-every", args.checkpoint_every)):
        if value is not None and value < 1:
            raise ValueError(f"{option}: expected a positive integer, got {value}")
    if triplet_weight not in phase.triplet_weights:
        raise ValueError(f"--triplet-weight {triplet_weight}: only for the alignment losses (full, vo), not {loss}")
    if micro_batch < 1:
        raise ValueError(f"--micro-batch: expected a positive number of triplets per forward pass, got {micro_batch}")
    per_step = micro_batch * world
    effective_batch = EFFECTIVE_BATCH if phase.accumulate else per_step
    if effective_batch % per_step:
        raise ValueError(f"--micro-batch {micro_batch} × {world} processes must divide the "
                         f"effective mini-batch of {effective_batch}")
    accumulation = effective_batch // per_step
    epoch_triplets = len(dataset) if args.epoch_triplets is None else args.epoch_triplets
    if epoch_triplets < 0 or (epoch_triplets == 0 and args.steps is None):
        raise ValueError("--epoch-triplets: expected a positive count, or 0 together with --steps")
    steps_per_epoch = math.ceil(epoch_triplets / effective_batch)
    steps = args.steps or 2 * steps_per_epoch
    recipe = {"loss": loss, "seed": seed, "epoch_triplets": epoch_triplets, "steps": steps,
              "steps_per_epoch": steps_per_epoch, "iterations": iterations, "effective_batch": effective_batch,
              "micro_batch": micro_batch, "processes": world, "init": args.init, "triplet_weight": triplet_weight,
              "lr": lr_phases, "lam": lam_phases, "coarse_saliency_lr": coarse_saliency_lr}
    log_path = Path(args.log or Path(args.out).with_suffix(".csv"))
    check_output(args.out, "--out")
    check_output(log_path, "--log")
    existing = [str(path) for path in (Path(args.out), log_path) if path.exists()]
    if existing and not (args.resume or args.force):
        raise FileExistsError(f"--out {args.out}: {' and '.join(existing)} already exist; --force replaces them, "
                              f"--resume continues the run")
    if loss == "full" and not (args.init or args.resume) and rank == 0:
        print("warning: the full loss from random weights diverged in every run of it (data_small/models/README.md, "
              "'How they were made'); leave out --init random to start from the warm start", file=sys.stderr)

    torch.manual_seed(seed)
    net = FeatureSaliencyNet(widths).to(device)
    optimizer = torch.optim.Adam(parameter_groups(net, coarse_saliency_lr), lr=lr_phases[0])
    progress = {"step": 0, "skipped_steps": 0, "elapsed_s": 0.0}
    if args.init and not args.resume:
        start_from = FeatureSaliencyNet.load(args.init)
        if start_from.config != net.config:
            raise ValueError(f"--init {args.init}: a network of other widths ({start_from.config}); "
                             f"expected {net.config}")
        net.load_state_dict(start_from.state_dict())
    parts = _init_chain(args.init) if args.init and not args.resume else []
    if args.resume:
        if not Path(args.out).exists():
            raise FileNotFoundError(f"--resume: nothing to resume, {args.out} does not exist; start the run "
                                    f"without --resume (it checkpoints to --out {args.out} as it goes)")
        checkpoint = read_training(args.out, device)
        if checkpoint["train"]["optimizer"] is None:
            raise ValueError(f"{args.out}: that run is finished (no optimizer state kept)")
        changed = differences(checkpoint["train"]["recipe"], recipe)
        if changed or checkpoint["config"] != net.config:
            raise ValueError(f"{args.out}: saved with other settings ({', '.join(changed) or 'widths'})")
        if len(checkpoint["train"]["optimizer"]["param_groups"]) != len(optimizer.param_groups):
            raise ValueError(f"{args.out}: saved by a tcref from before --coarse-saliency-lr (one group of "
                             f"parameters in its optimizer); finish it with that version, or start it again")
        net.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["train"]["optimizer"])
        progress = checkpoint["train"]["progress"]
        if progress["step"] > steps:
            raise ValueError(f"--steps {steps}: {args.out} is already at step {progress['step']}")
        parts = checkpoint["train"]["parts"] if "parts" in checkpoint["train"] else _init_chain(args.init)
    model = net
    if world > 1:
        model = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None,
                                        broadcast_buffers=False)  # optimizer_step averages them instead
    sampler = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=seed)

    image_size = training_image_size(dataset)

    def save(finished):
        if rank == 0:
            save_atomically({"kind": CHECKPOINT_KIND, "config": net.config, "model": net.state_dict(),
                             "image_size": image_size,
                             "train": {"recipe": recipe, "parts": parts, "progress": dict(progress),
                                       "optimizer": None if finished else optimizer.state_dict()}}, args.out)

    validation = None
    if args.val_data and rank == 0:
        from tcref.data import PairDataset
        from tcref.evaluate import evenly_spaced, network_accuracy

        if args.val_every < 1 or args.val_pairs < 1:
            raise ValueError("--val-every and --val-pairs: expected positive integers")
        val_pairs = PairDataset(args.val_data, "test")
        val_ids = evenly_spaced(len(val_pairs), args.val_pairs)

        def validation():
            scores = network_accuracy(net, val_pairs, val_ids, iterations=iterations)  # as trained
            return {"val_success@0.25": scores["success@0.25"], "val_median_t_m": scores["median_t_m"],
                    "val_auc@1m": scores["auc@1m"], "val_ceiling@0.25": scores["ceiling@0.25"]}

    log_rows = []
    if rank == 0:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        if not args.resume:  # before the log's first row: a run stopped at any step can --resume
            save(finished=False)
        if args.resume and log_path.exists():  # drop rows logged after the checkpoint
            with open(log_path) as f:
                log_rows = [row for row in csv.DictReader(f) if int(row["step"]) < progress["step"]]
        with open(log_path, "w", newline="") as f:
            writer = csv.DictWriter(f, LOG_FIELDS)
            writer.writeheader()
            writer.writerows(log_rows)
    start = time.perf_counter() - progress["elapsed_s"]  # elapsed_s adds up over resumed runs
    session_start = time.perf_counter()  # --max-minutes counts this run only
    bar = tqdm(total=steps, initial=progress["step"], disable=args.quiet or rank != 0, unit="step")
    net.train()
    if progress["step"] == steps:  # --resume --steps N of a run stopped at step N: finish it as it is
        save(finished=True)
    while progress["step"] < steps:
        step = progress["step"]
        lr, lam = schedule(step, steps_per_epoch, lr_phases, lam_phases)
        for group in optimizer.param_groups:
            group["lr"] = lr * group["lr_scale"]
        indices = stream_indices(sampler, step * accumulation * micro_batch, accumulation * micro_batch)
        micro_batches = [to_device(default_collate([dataset[i] for i in indices[j:j + micro_batch]]), device)
                         for j in range(0, len(indices), micro_batch)]
        stats = optimizer_step(model, optimizer, micro_batches, phase.backward(lam, iterations, triplet_weight))
        progress["step"] += 1
        progress["skipped_steps"] += stats["skipped"]
        progress["elapsed_s"] = time.perf_counter() - start
        row = {"step": step, "epoch": step // steps_per_epoch if steps_per_epoch else 1, "lr": lr, "lam": lam,
               "skipped_steps": progress["skipped_steps"], "elapsed_s": round(progress["elapsed_s"], 1),
               **{k: round(v, 6) for k, v in stats.items() if k in LOG_FIELDS}}
        out_of_time = torch.tensor(float(args.max_minutes is not None
                                         and time.perf_counter() - session_start > 60 * args.max_minutes))
        if world > 1:
            dist.broadcast(out_of_time, 0)  # every process stops at the same step
        finished = progress["step"] == steps
        if validation and (finished or progress["step"] % args.val_every == 0):
            row.update(validation())
            bar.set_postfix_str(f"val@0.25 {row['val_success@0.25']:.3f}")
        if rank == 0:
            with open(log_path, "a", newline="") as f:
                csv.DictWriter(f, LOG_FIELDS).writerow(row)
            bar.set_postfix(loss=f"{stats['total']:.3f}", skipped=progress["skipped_steps"])
            bar.update()
        if finished or out_of_time.item() or progress["step"] % args.checkpoint_every == 0:
            save(finished)
        if out_of_time.item() and not finished:
            bar.close()
            if rank == 0:
                print(f"stopped after {args.max_minutes} min at step {progress['step']} of {steps}; "
                      f"continue with --resume")
            return False
    bar.close()
    if rank == 0:
        print(f"trained {steps} steps ({progress['skipped_steps']} skipped) in "
              f"{progress['elapsed_s'] / 60:.1f} min; wrote {args.out} and {log_path}")
    return True


def _init_chain(init):
    """The chain of runs (``tcref.train_recipe.chain``) of the ``--init`` checkpoint; ``[]`` for none or for a
    network saved without a recipe."""
    if init is None or not Path(init).exists():
        return []
    checkpoint = read_checkpoint(init)
    return chain(checkpoint) if "train" in checkpoint else []
