"""How many starts (tcref.starts.align_from_starts), with and without the guard: within 0.25 m on a town's test
pairs from the identity, from 5 starts (the identity, 1.5 m forward and back, 0.8 m left and right) and from the
9 of tcref.starts.START_GRID, keeping per pair the end of lowest level-0 cost per valid pixel, and (an oracle)
the end nearest the truth. Run from the repository root:
python data_small/models/validation/several_starts.py TOWN CHECKPOINT"""
import sys

import numpy as np
import torch

from tcref import align
from tcref.baselines import network_outputs
from tcref.starts import START_GRID
from tcref.data import PairDataset
from tcref.evaluate import pair_batches
from tcref.guard import cost_guard, mean_cost
from tcref.metrics import pose_errors
from tcref.net import FeatureSaliencyNet

torch.set_num_threads(1)
pairs, net = PairDataset(sys.argv[1], "test"), FeatureSaliencyNet.load(sys.argv[2]).eval()
offsets = [tuple(T[[0, 2], 3].tolist()) for T in START_GRID]  # (across, along) of each start
SUBSETS = {"the identity": [0], "5 starts": [offsets.index(o) for o in ((0, 0), (0, -1.5), (0, 1.5), (-0.8, 0), (0.8, 0))],
           "9 starts": list(range(len(offsets)))}
night = np.array(["night" in (pairs[i]["condition_r"] + pairs[i]["condition_q"]) for i in range(len(pairs))])
t_m, cost = {False: [], True: []}, {False: [], True: []}  # per guard: (pairs, starts)
with torch.no_grad():
    for _, items, r, q, T_true in pair_batches(pairs):
        F_r, S_r, F_q, S_q = network_outputs(net, r["rgb"], q["rgb"])
        args = (F_r, S_r, r["depth"].float(), r["K"].float(), F_q, S_q, q["K"].float())
        for guard in (False, True):
            ends = [align.align_pyramid(*args, T_init=T.float().expand(len(items), 4, 4), guard=cost_guard if guard else None)[-1]
                    for T in START_GRID]
            t_m[guard].append(torch.stack([pose_errors(T.double(), T_true)[0] for T in ends], 1))
            cost[guard].append(torch.stack([mean_cost(F_r[0], S_r[0], args[2], args[3], F_q[0], S_q[0], args[6], T)[0]
                                            for T in ends], 1))
print(f"# {sys.argv[1]}, {sys.argv[2]}: {len(pairs)} pairs ({night.sum()} with a night frame); within 0.25 m, "
      "the end kept by its cost (night) / by the truth")
for guard in (False, True):
    E, C = torch.cat(t_m[guard]).numpy(), torch.cat(cost[guard]).numpy()
    for name, subset in SUBSETS.items():
        kept = E[np.arange(len(E)), np.array(subset)[C[:, subset].argmin(1)]] <= 0.25
        oracle = E[:, subset].min(1) <= 0.25
        print(f"{'guarded' if guard else 'plain':8s} {name:13s} {kept.mean():6.1%} ({kept[night].mean():5.1%}) / {oracle.mean():6.1%}")
