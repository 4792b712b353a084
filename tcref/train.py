r"""Training the feature + saliency network with the paper's schedule (``python -m tcref train``).

Each training triplet :math:`\{r_0, r_1, q\}` is aligned three times with
``tcref.align.align_pyramid`` (q→r0, q→r1, r1→r0; identity initialisation; 16, 12,
8, 4 iterations coarse to fine), and the loss of Eq. (final-loss)
(``tcref.losses.total_loss``) is back-propagated through the unrolled solver into
the network. Only the references' relative pose ``T_r0_r1`` is read (visual
odometry); the ground-truth query poses of a triplet are never touched.

**The schedule** (paper §4), kept in kind and shortened in length:

- Adam; an *initialisation* epoch with learning rate 1e-4 and :math:`\lambda = 10`,
  then learning rate 1e-5 and :math:`\lambda = 1`;
- gradient accumulation to an effective mini-batch of 16 triplets
  (``micro_batch × accumulation × processes = 16``);
- an **epoch** is ``--epoch-triplets`` triplets (default: every training triplet once),
  i.e. ``ceil(epoch_triplets / 16)`` optimizer steps; the data stream is the
  concatenation of seeded shuffled passes over the triplets (a ``DistributedSampler``
  with ``set_epoch(pass)``), so the schedule's epoch need not be a data pass;
- ``--loss vo`` ("Ours (VO)") drops the two consistency terms and keeps
  :math:`\lambda \sum_k L_a` (Adam is invariant to the constant factor).
- ``--init CHECKPOINT`` starts from a trained network's weights with a fresh optimizer
  (fine-tuning, e.g. Ours from Ours (VO)) instead of random ones, and
  ``--epoch-triplets 0`` leaves out the initialisation epoch.

**Gradient clipping (a deviation).** The gradient of a step is rescaled to norm at most
``MAX_GRAD_NORM``. The paper does not mention it, but through 40 unrolled Gauss-Newton
iterations one triplet whose alignment diverges gives a gradient 100× the others (measured
on data_small: norms from 5e4 to 1.2e7 in the first steps); unclipped, it inflates Adam's
second-moment estimate, whose memory is ~1000 steps, and training stalls (no progress over
the first 80 steps of Ours (VO)). Adam is invariant to the scale of the gradient, so the
value of the bound only matters relative to the norms of typical steps.

**Per-triplet unit gradients (``--triplet-weight unit``, an option).** Under that clip the
direction of a step is, in effect, the gradient of its one worst triplet: the norms of single
steps' gradients span five orders of magnitude (part 2 of the previous bundle's Ours, with
the mean loss: median 1.8e3, largest 1.1e8), because a triplet whose alignment is close to
diverging has an ill-conditioned solver Jacobian. ``unit`` computes each triplet's gradient
at the network's outputs (every level's features and saliency of its images), divides it by
its norm and only then back-propagates through the network (:func:`backward_unit_triplets`),
so that every triplet of a step has one vote. The default, ``loss``, is the paper's gradient
of the mean loss. On the validation town (all 240 pairs; ``data_small/models/README.md``),
100 steps from Ours' part 1 (22.9% within 0.25 m) gave 27.1% with ``unit`` against 22.9%
with ``loss`` at lr 1e-4 and :math:`\lambda = 10`, and 25.4% against 25.0% after the paper's
drop: the bundled Ours and Ours (VO) use ``unit`` in part 2.

**Robustness.** A step whose loss or gradient is non-finite on any process is skipped
and counted: no optimizer update, and the BatchNorm running statistics of the step
are restored, so a bad batch never changes the model. Checkpoints are written
atomically (``tcref.files.write_atomically``) every ``--checkpoint-every`` steps and at
the end; ``--resume`` continues from the last one and gives the parameters an
uninterrupted run would have had (same data order, same optimizer state); ``--resume
--steps N`` of a run stopped at step ``N`` finishes it there. A finished
checkpoint keeps only the network (no optimizer state), to stay small.

**Processes.** Under ``torchrun --nproc_per_node N -m tcref train`` the network is
wrapped in ``DistributedDataParallel`` (gloo on CPU, nccl on CUDA), each process takes
its share of every mini-batch, and gradients are averaged once per optimizer step.
"""

import contextlib
import csv
import math
import os
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DistributedSampler, default_collate
from tqdm import tqdm

from tcref import warmstart
from tcref.align import align_pyramid
from tcref.files import check_output, read_checkpoint, write_atomically
from tcref.losses import total_loss
from tcref.net import CHECKPOINT_KIND, SMALL_WIDTHS, FeatureSaliencyNet

ITERATIONS = (16, 12, 8, 4)  # Gauss-Newton iterations per level, coarsest (3) first
EFFECTIVE_BATCH = 16  # triplets per optimizer step (paper: gradient accumulation)
LR_INIT, LAMBDA_INIT = 1e-4, 10.0  # the first ("initialisation") epoch
LR, LAMBDA = 1e-5, 1.0  # afterwards
MAX_GRAD_NORM = 1.0  # gradients are rescaled to at most this norm (not in the paper; module docstring)
LOG_FIELDS = ["step", "epoch", "lr", "lam", "total", "consistency_r0", "consistency_r1", "accuracy",
              "final_consistency", "final_accuracy", "grad_norm", "skipped_steps", "elapsed_s",
              "val_success@0.25", "val_median_t_m", "val_auc@1m"]  # val_*: on --val-data, every --val-every steps


def schedule(step, steps_per_epoch, loss="full"):
    """``(lr, lam)`` of optimizer step ``step`` (0-based): the initialisation epoch, then the rest.

    The warm start (``loss="warmstart"``, phase 0) has one learning rate, ``tcref.warmstart.LR``.
    """
    if loss == "warmstart":
        return warmstart.LR, 0.0
    return (LR_INIT, LAMBDA_INIT) if step < steps_per_epoch else (LR, LAMBDA)


def triplet_frames(loss="full"):
    """The frames of a triplet that ``loss`` reads: ``r0, r1, q``, or the references alone for ``"vo"``."""
    return ["r0", "r1", "q"] if loss == "full" else ["r0", "r1"]


def triplet_images(batch, loss="full"):
    """The images the network sees for ``loss``: ``(F B, 3, H, W)``, frame by frame (:func:`triplet_frames`)."""
    return torch.cat([batch[f]["rgb"] for f in triplet_frames(loss)])


def align_triplet(net, batch, loss="full", iterations=ITERATIONS, outputs=None):
    """The network on the triplet's images, then the three alignments of Eq. (final-loss).

    Args:
        net: ``FeatureSaliencyNet`` (or a DDP wrapper of one).
        batch: collated ``tcref.data.TripletDataset`` items; reads ``r0``, ``r1``
            (``rgb``, ``depth``, ``K``) and ``q`` (``rgb``, ``K``) only.
        loss: ``"full"`` (Ours) or ``"vo"`` (Ours (VO): the references alone, no query).
        outputs: the network's ``(features, saliency)`` on :func:`triplet_images`, if already
            computed (then ``net`` is not called).

    Returns:
        iterates of ``T_q_r0``, of ``T_q_r1`` (both ``None`` for ``"vo"``) and of
        ``T_r1_r0``: lists of ``(B, 4, 4)``, coarsest level first.
    """
    frames = triplet_frames(loss)
    B = batch["r0"]["rgb"].shape[0]
    features, saliency = net(triplet_images(batch, loss)) if outputs is None else outputs  # one BatchNorm batch
    # One split per level, not a slice per frame: the backward of a split writes the frames' gradients into
    # one tensor, where each slice's would fill a whole zero tensor of its own (measured: 66 -> 40 ms for the
    # gather's forward and backward at level 0, 12 images).
    features, saliency = ([x.split(B) for x in xs] for xs in (features, saliency))
    F = {f: [x[i] for x in features] for i, f in enumerate(frames)}
    S = {f: [x[i] for x in saliency] for i, f in enumerate(frames)}

    def align(refs, queries):  # -> iterates of T_query_ref for each (ref, query), one batched call
        def stack(frames, x):  # the frames' levels side by side in the batch
            return [torch.cat(levels) for levels in zip(*(x[f] for f in frames))]

        def data(frames, key):
            return torch.cat([batch[f][key] for f in frames])

        iterates = align_pyramid(stack(refs, F), stack(refs, S), data(refs, "depth"), data(refs, "K"),
                                 stack(queries, F), stack(queries, S), data(queries, "K"), iterations=iterations)
        return [[T[i * B:(i + 1) * B] for T in iterates] for i in range(len(refs))]

    if loss == "vo":
        return None, None, align(["r0"], ["r1"])[0]
    # q -> r0, q -> r1 and r1 -> r0 as one registration of batch 3B: the same numbers, a third of the calls
    return tuple(align(["r0", "r1", "r0"], ["q", "q", "r1"]))


def triplet_losses(net, batch, loss="full", lam=1.0, iterations=ITERATIONS):
    """Eq. (final-loss) of a batch of triplets (:func:`align_triplet`, then ``total_loss``).

    Only ``T_r0_r1`` is read of the triplet's poses. Returns the dict of
    ``tcref.losses.total_loss``, entries ``(B,)``. With ``loss="warmstart"`` it is the
    regression of ``tcref.warmstart`` on the three images instead (no alignment, no pose):
    ``{"total": (B,)}``, the mean over each triplet's images.
    """
    if loss == "warmstart":
        rgb = triplet_images(batch)  # (3B, 3, H, W): r0, r1 and q
        B = batch["r0"]["rgb"].shape[0]
        targets = warmstart.warmstart_targets(rgb)
        return {"total": warmstart.warmstart_loss(*net(rgb), targets).view(3, B).mean(0)}
    return total_loss(batch["T_r0_r1"], *align_triplet(net, batch, loss, iterations), lam=lam)


def backward_unit_triplets(model, batch, loss, lam, iterations, scale):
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
    out = total_loss(batch["T_r0_r1"], *align_triplet(None, batch, loss, iterations, leaves), lam=lam)
    out["total"].sum().backward()  # into the leaves only
    B = len(out["total"])
    grads = [x.grad for xs in leaves for x in xs]  # (F B, ., h, w) each, frame-major rows
    norm = torch.stack([g.reshape(-1, B, g[0].numel()).square().sum((0, 2)) for g in grads]).sum(0).sqrt()  # (B,)
    weight = torch.where(norm > 0, scale / norm, 0.0).repeat(len(grads[0]) // B)  # (F B,); NaN stays NaN
    torch.autograd.backward([x for xs in outputs for x in xs],
                            [g * weight.reshape(-1, 1, 1, 1) for g in grads])
    return out


def train_step(model, optimizer, micro_batches, loss="full", lam=1.0, iterations=ITERATIONS,
               triplet_weight="loss"):
    """One optimizer step over the micro-batches (gradient accumulation), or a skipped one.

    The loss is the mean over every triplet of the step (across processes under DDP);
    with ``triplet_weight="unit"`` the step's gradient is instead the mean of the triplets'
    unit gradients at the network's outputs (:func:`backward_unit_triplets`).
    If any loss or gradient is non-finite on any process, the step is skipped: no
    update, and the BatchNorm running statistics are restored. Under DDP the running
    statistics of the processes are averaged after each step, so replicas stay equal.

    Returns:
        dict: ``skipped`` (bool), ``grad_norm`` (before clipping to ``MAX_GRAD_NORM``),
        and the mean of each loss term.
    """
    distributed = isinstance(model, DistributedDataParallel)
    net = model.module if distributed else model
    buffers = {name: b.clone() for name, b in net.named_buffers()}
    sums = {}
    for i, batch in enumerate(micro_batches):
        sync = not distributed or i == len(micro_batches) - 1  # DDP all-reduces on the last one
        with contextlib.nullcontext() if sync else model.no_sync():
            triplets = len(micro_batches) * len(batch["T_r0_r1"])
            if triplet_weight == "unit":
                out = backward_unit_triplets(model, batch, loss, lam, iterations, 1.0 / triplets)
            else:
                out = triplet_losses(model, batch, loss, lam, iterations)
                (out["total"].sum() / triplets).backward()
        for key, value in out.items():
            sums[key] = sums.get(key, 0.0) + value.detach().mean().item() / len(micro_batches)
    params = [p for p in net.parameters() if p.requires_grad]
    grad_norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None]))
    stats = torch.tensor([grad_norm.item()] + list(sums.values()), dtype=torch.float64)
    if distributed:  # average the logged terms; a non-finite value anywhere gives NaN everywhere
        dist.all_reduce(stats)
        stats /= dist.get_world_size()
    skipped = not bool(torch.isfinite(stats).all())
    if not skipped:
        torch.nn.utils.clip_grad_norm_(params, MAX_GRAD_NORM)
    with torch.no_grad():
        for name, b in net.named_buffers():
            if skipped:
                b.copy_(buffers[name])
            elif distributed and b.is_floating_point():  # BatchNorm statistics: the mean of the replicas'
                dist.all_reduce(b)
                b /= dist.get_world_size()
    if not skipped:
        optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return {"skipped": skipped, "grad_norm": stats[0].item(), **dict(zip(sums, stats[1:].tolist()))}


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


def configure_parser(parser):
    parser.add_argument("--data", default="data_small", help="dataset root (default: %(default)s)")
    parser.add_argument("--out", required=True, help="checkpoint to write, e.g. data_small/models/ours.pt")
    parser.add_argument("--log", help="CSV log of every term per step (default: --out with .csv)")
    parser.add_argument("--loss", choices=["full", "vo", "warmstart"], default="full",
                        help="full: Ours; vo: Ours (VO); warmstart: phase 0, regression onto hand-made features")
    parser.add_argument("--steps", type=int, help="optimizer steps in all (default: 2 epochs)")
    parser.add_argument("--epoch-triplets", type=int, help="triplets of the initialisation epoch (default: all; "
                        "0: none, every step at the later learning rate and lambda)")
    parser.add_argument("--init", metavar="CHECKPOINT", help="start from this checkpoint's weights (e.g. Ours (VO)) "
                        "with a fresh optimizer, instead of random weights")
    parser.add_argument("--triplet-weight", choices=["loss", "unit"], default="loss",
                        help="loss: the gradient of the mean loss (the paper); unit: the mean of each triplet's "
                        "gradient scaled to unit norm at the network's outputs (default: %(default)s)")
    parser.add_argument("--micro-batch", type=int, default=1, help="triplets per forward pass (default: 1)")
    parser.add_argument("--iterations", default="16,12,8,4", help="iterations per level, coarsest first")
    parser.add_argument("--widths", default=",".join(map(str, SMALL_WIDTHS)), help="encoder channels")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    parser.add_argument("--threads", type=int, help="torch CPU threads per process")
    parser.add_argument("--checkpoint-every", type=int, default=10, help="steps between checkpoints")
    parser.add_argument("--max-minutes", type=float, help="stop (and checkpoint) after this wall time")
    parser.add_argument("--resume", action="store_true", help="continue from --out")
    parser.add_argument("--val-data", metavar="DIR", help="a validation town (python -m tcref make-data --seed N "
                        "--out DIR): its test pairs are relocalized every --val-every steps and logged (val_*)")
    parser.add_argument("--val-every", type=int, default=25, help="steps between validations (default: %(default)s)")
    parser.add_argument("--val-pairs", type=int, default=48, help="validation pairs, evenly spread (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_ints(text, name):
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated integers, got {text!r}") from None


def main(args):
    from tcref.data import TripletDataset

    if args.threads:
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
        return _train(args, device, rank, world, TripletDataset(args.data, "train"))
    finally:
        if distributed:
            dist.destroy_process_group()


def _train(args, device, rank, world, dataset):
    iterations, widths = parse_ints(args.iterations, "--iterations"), parse_ints(args.widths, "--widths")
    if len(iterations) != 4:
        raise ValueError(f"--iterations: expected 4 counts (levels 3, 2, 1, 0), got {args.iterations!r}")
    if (args.steps is not None and args.steps < 1) or args.checkpoint_every < 1:
        raise ValueError("--steps and --checkpoint-every: expected positive integers")
    if args.loss == "warmstart" and args.triplet_weight != "loss":
        raise ValueError("--triplet-weight unit: only for the alignment losses (full, vo), not warmstart")
    per_step = args.micro_batch * world
    effective_batch = per_step if args.loss == "warmstart" else EFFECTIVE_BATCH  # phase 0: no accumulation
    if args.micro_batch < 1 or effective_batch % per_step:
        raise ValueError(f"--micro-batch {args.micro_batch} × {world} processes must divide the "
                         f"effective mini-batch of {effective_batch}")
    accumulation = effective_batch // per_step
    epoch_triplets = len(dataset) if args.epoch_triplets is None else args.epoch_triplets
    if epoch_triplets < 0 or (epoch_triplets == 0 and args.steps is None):
        raise ValueError("--epoch-triplets: expected a positive count, or 0 together with --steps")
    steps_per_epoch = math.ceil(epoch_triplets / effective_batch)
    steps = args.steps or 2 * steps_per_epoch
    recipe = {"loss": args.loss, "seed": args.seed, "epoch_triplets": epoch_triplets, "steps": steps,
              "steps_per_epoch": steps_per_epoch, "iterations": iterations, "effective_batch": effective_batch,
              "micro_batch": args.micro_batch, "processes": world, "init": args.init,
              "triplet_weight": args.triplet_weight}
    log_path = Path(args.log or Path(args.out).with_suffix(".csv"))
    check_output(args.out, "--out")
    check_output(log_path, "--log")

    torch.manual_seed(args.seed)
    net = FeatureSaliencyNet(widths).to(device)
    optimizer = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=LR_INIT)
    progress = {"step": 0, "skipped_steps": 0, "elapsed_s": 0.0}
    if args.init and not args.resume:
        start_from = FeatureSaliencyNet.load(args.init)
        if start_from.config != net.config:
            raise ValueError(f"--init {args.init}: a network of other widths ({start_from.config}); "
                             f"expected {net.config}")
        net.load_state_dict(start_from.state_dict())
    if args.resume:
        if not Path(args.out).exists():
            raise FileNotFoundError(f"--resume: nothing to resume, {args.out} does not exist; start the run "
                                    f"without --resume (it checkpoints to --out {args.out} as it goes)")
        checkpoint = read_checkpoint(args.out, device)
        if checkpoint.get("kind") != CHECKPOINT_KIND or "train" not in checkpoint:
            raise ValueError(f"{args.out}: not a tcref training checkpoint")
        if checkpoint["train"]["optimizer"] is None:
            raise ValueError(f"{args.out}: that run is finished (no optimizer state kept)")
        saved = {"triplet_weight": "loss", **checkpoint["train"]["recipe"]}  # runs from before the option
        changed = [k for k in recipe if k != "steps" and saved.get(k) != recipe[k]]
        if changed or checkpoint["config"] != net.config:
            raise ValueError(f"{args.out}: saved with other settings ({', '.join(changed) or 'widths'})")
        net.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["train"]["optimizer"])
        progress = checkpoint["train"]["progress"]
        if progress["step"] > steps:
            raise ValueError(f"--steps {steps}: {args.out} is already at step {progress['step']}")
    model = net
    if world > 1:
        model = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None,
                                        broadcast_buffers=False)  # train_step averages them instead
    sampler = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=args.seed)

    def save(finished):
        if rank == 0:
            save_atomically({"kind": CHECKPOINT_KIND, "config": net.config, "model": net.state_dict(),
                             "train": {"recipe": recipe, "progress": dict(progress),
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
            scores = network_accuracy(net, val_pairs, val_ids)
            return {"val_success@0.25": scores["success@0.25"], "val_median_t_m": scores["median_t_m"],
                    "val_auc@1m": scores["auc@1m"]}

    log_rows = []
    if rank == 0:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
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
        lr, lam = schedule(step, steps_per_epoch, args.loss)
        for group in optimizer.param_groups:
            group["lr"] = lr
        indices = stream_indices(sampler, step * accumulation * args.micro_batch, accumulation * args.micro_batch)
        micro_batches = [to_device(default_collate([dataset[i] for i in indices[j:j + args.micro_batch]]), device)
                         for j in range(0, len(indices), args.micro_batch)]
        stats = train_step(model, optimizer, micro_batches, args.loss, lam, iterations, args.triplet_weight)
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
            return 0
    bar.close()
    if rank == 0:
        print(f"trained {steps} steps ({progress['skipped_steps']} skipped) in "
              f"{progress['elapsed_s'] / 60:.1f} min; wrote {args.out} and {log_path}")
    return 0


def training_throughput(root="data_small", loss="full", triplets=4, device="cpu", iterations=ITERATIONS):
    """Training speed in triplets per second: forward, three alignments, loss, backward.

    Times one accumulated optimizer step of ``triplets`` triplets (micro-batches of 1)
    of the default network on the first training triplets, after one warm-up triplet.
    For ``python -m tcref bench``.
    """
    from tcref.data import TripletDataset

    dataset = TripletDataset(root, "train")
    torch.manual_seed(0)
    net = FeatureSaliencyNet().to(device).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=LR)
    batches = [to_device(default_collate([dataset[i % len(dataset)]]), device) for i in range(triplets + 1)]
    synchronize = torch.cuda.synchronize if torch.device(device).type == "cuda" else lambda: None
    train_step(net, optimizer, batches[:1], loss, LAMBDA, iterations)
    synchronize()
    start = time.perf_counter()
    train_step(net, optimizer, batches[1:], loss, LAMBDA, iterations)
    synchronize()
    return triplets / (time.perf_counter() - start)
