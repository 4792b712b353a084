"""What the pyramid's guard (tcref.guard, align_pyramid(..., guard=cost_guard)) does with a prior: within 0.25 m on a
town's test pairs when the pyramid starts a fraction a of the way from the truth to the identity (a = 0: at the
truth, the ceiling; a = 1: the identity, the paper's start), T_init = exp((1 - a) log T_q_r), unguarded and guarded.
Run from the repository root: python data_small/models/validation/guarded_pyramid.py TOWN CHECKPOINT..."""
import sys

import numpy as np
import torch

from tcref import align, se3
from tcref.baselines import network_outputs
from tcref.data import PairDataset
from tcref.evaluate import pair_batches
from tcref.guard import cost_guard
from tcref.metrics import pose_errors
from tcref.net import FeatureSaliencyNet

FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)
torch.set_num_threads(1)
pairs = PairDataset(sys.argv[1], "test")
night = np.array(["night" in (pairs[i]["condition_r"] + pairs[i]["condition_q"]) for i in range(len(pairs))])
print(f"# {sys.argv[1]}: {len(pairs)} pairs ({night.sum()} with a night frame); within 0.25 m, all / night")
print(f"{'checkpoint':<44}{'guard':>6}" + "".join(f"{'a = ' + str(a):>16}" for a in FRACTIONS))
for path in sys.argv[2:]:
    net = FeatureSaliencyNet.load(path).eval()
    t_m = {(guard, a): [] for guard in (False, True) for a in FRACTIONS}
    with torch.no_grad():
        for _, _, r, q, T_true in pair_batches(pairs):
            F_r, S_r, F_q, S_q = network_outputs(net, r["rgb"], q["rgb"])
            for (guard, a), out in t_m.items():
                T = align.align_pyramid(F_r, S_r, r["depth"].float(), r["K"].float(), F_q, S_q, q["K"].float(),
                                        T_init=se3.exp((1 - a) * se3.log(T_true)).float(),
                                        guard=cost_guard if guard else None)[-1]
                out += pose_errors(T.double(), T_true)[0].tolist()
    for guard in (False, True):
        cells = [np.array(t_m[guard, a]) <= 0.25 for a in FRACTIONS]
        print(f"{path:<44}{'yes' if guard else 'no':>6}"
              + "".join(f"{c.mean():>9.1%} /{c[night].mean():>6.1%}" for c in cells))
