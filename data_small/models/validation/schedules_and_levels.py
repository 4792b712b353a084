"""Gauss-Newton iterations per level, and a 5th level, for a network at a larger image size, chosen on a
validation town. Each SCHEDULE is a comma-separated list of iterations per level, coarsest first, as
``evaluate --iterations``; a schedule of more counts than the network has levels adds coarser levels without
training, each the next finer level's features and saliency halved by 2x2 block averages (the rule of
``tcref.align.image_pyramid``). Every schedule runs plain and, with ``--guard``, guarded (``tcref.guard``), from the
identity and from the truth (the ceiling). Prints the share within 0.25 m, all pairs / night pairs.
Run from the repository root:
python data_small/models/validation/schedules_and_levels.py TOWN CHECKPOINT [--guard] SCHEDULE [SCHEDULE ...]"""
import argparse

import numpy as np
import torch
import torch.nn.functional as F

from tcref import align, baselines
from tcref.data import PairDataset
from tcref.evaluate import pair_batches
from tcref.guard import cost_guard
from tcref.metrics import pose_errors
from tcref.net import FeatureSaliencyNet

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("town")
parser.add_argument("checkpoint")
parser.add_argument("--guard", action="store_true", help="run every schedule guarded too")
parser.add_argument("schedules", nargs="+", type=lambda s: tuple(int(n) for n in s.split(",")))
args = parser.parse_args()
torch.set_num_threads(1)
pairs = PairDataset(args.town, "test")
net = FeatureSaliencyNet.load(args.checkpoint).eval()
night = np.array(["night" in (pairs[i]["condition_r"] + pairs[i]["condition_q"]) for i in range(len(pairs))])
rules = {"plain": None, **({"guarded": cost_guard} if args.guard else {})}
t_m = {}
with torch.no_grad():
    for _, _, r, q, T_true in pair_batches(pairs):
        maps = baselines.network_outputs(net, r["rgb"], q["rgb"])  # F_r, S_r, F_q, S_q: lists, finest first
        for schedule in args.schedules:
            F_r, S_r, F_q, S_q = (x + [None] * (len(schedule) - len(x)) for x in maps)
            for x in (F_r, S_r, F_q, S_q):
                for level in range(len(maps[0]), len(schedule)):
                    x[level] = F.avg_pool2d(x[level - 1], 2)
            for guard, rule in rules.items():
                for origin, T_init in (("identity", None), ("truth", T_true.float())):
                    T = align.align_pyramid(F_r, S_r, r["depth"].float(), r["K"].float(), F_q, S_q, q["K"].float(),
                                            T_init=T_init, iterations=schedule, guard=rule)[-1]
                    name = f"{len(schedule)} levels ({','.join(map(str, schedule))}), {guard}, from the {origin}"
                    t_m.setdefault(name, []).append(pose_errors(T.double(), T_true)[0])
print(f"# {args.town}, {args.checkpoint}: {len(pairs)} pairs ({night.sum()} with a night frame); within 0.25 m, "
      "all / night")
for name, values in t_m.items():
    within = torch.cat(values).numpy() <= 0.25
    print(f"{name:<60}{within.mean():>8.1%} /{within[night].mean():>6.1%}")
