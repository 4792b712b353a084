"""Keypoints and learned features together: which way to combine SIFT + PnP with Ours' pyramid, chosen on a
validation town. Per pair, SIFT + PnP's answer (the identity where it gave up) is a second start of the pyramid
beside the identity; the variants differ in the guard (tcref.guard) of each run and in how one end is kept:

- pnp start:            the pyramid from PnP's answer alone (guarded or plain)
- pnp where it answered: PnP's start (guarded) where PnP answered, the plain pyramid from the identity elsewhere
- lower cost of both:   both runs, the end of lower level-0 cost per valid pixel kept (tcref.starts.align_from_starts)
- oracle:               of both runs, the end nearer the truth (a bound, not a method)
- from level 2 / 1:     PnP's start (and, for the lower cost, both starts) with no iterations on the coarsest
                        level, or on the two coarsest (iterations 0,12,8,4 or 0,0,8,4)

Within 0.25 m, all pairs / night pairs. Run from the repository root:
python data_small/models/validation/keypoints_and_ours.py TOWN CHECKPOINT"""
import sys

import numpy as np
import torch

from tcref import align, baselines
from tcref.data import PairDataset
from tcref.evaluate import pair_batches
from tcref.guard import cost_guard
from tcref.metrics import pose_errors
from tcref.net import FeatureSaliencyNet
from tcref.starts import align_from_starts

torch.set_num_threads(1)
pairs = PairDataset(sys.argv[1], "test")
net = FeatureSaliencyNet.load(sys.argv[2]).eval()
night = np.array(["night" in (pairs[i]["condition_r"] + pairs[i]["condition_q"]) for i in range(len(pairs))])
t_m = {}
with torch.no_grad():
    for _, _, r, q, T_true in pair_batches(pairs):
        T_pnp, failed, _ = baselines.sift_pnp(r["rgb"], r["depth"], r["K"], q["rgb"], q["K"])
        F_r, S_r, F_q, S_q = baselines.network_outputs(net, r["rgb"], q["rgb"])
        args = (F_r, S_r, r["depth"].float(), r["K"].float(), F_q, S_q, q["K"].float())
        identity = torch.eye(4, dtype=torch.float64).expand_as(T_pnp)
        ends = {"sift + pnp": T_pnp, "ours (plain, identity)": align.align_pyramid(*args)[-1]}
        for name, rule in (("guarded", cost_guard), ("plain", None)):
            ends[f"pnp start, {name}"] = align.align_pyramid(*args, T_init=T_pnp.float(), guard=rule)[-1]
            for first in ("plain", "guarded"):
                key = f"lower cost: identity {first}, pnp {name}"
                ends[key] = align_from_starts(*args, torch.stack([identity, T_pnp]),
                                              guard=[None if first == "plain" else cost_guard, rule])[0][-1]
        for first_level, its in (("level 2", (0, 12, 8, 4)), ("level 1", (0, 0, 8, 4))):
            ends[f"pnp start, guarded, from {first_level}"] = align.align_pyramid(
                *args, T_init=T_pnp.float(), guard=cost_guard, iterations=its)[-1]
            ends[f"lower cost: identity plain, pnp guarded, from {first_level}"] = align_from_starts(
                *args, torch.stack([identity, T_pnp]), iterations=its, guard=[None, cost_guard])[0][-1]
        ends["pnp where it answered (guarded), else ours"] = torch.where(
            failed[:, None, None], ends["ours (plain, identity)"], ends["pnp start, guarded"])
        for name, T in ends.items():
            t_m.setdefault(name, []).append(pose_errors(T.double(), T_true)[0])
        both = torch.stack([t_m["ours (plain, identity)"][-1], t_m["pnp start, guarded"][-1]])
        t_m.setdefault("oracle: nearer of ours and pnp start, guarded", []).append(both.min(0).values)
print(f"# {sys.argv[1]}, {sys.argv[2]}: {len(pairs)} pairs ({night.sum()} with a night frame); within 0.25 m, "
      "all / night")
for name, values in t_m.items():
    within = torch.cat(values).numpy() <= 0.25
    print(f"{name:<52}{within.mean():>8.1%} /{within[night].mean():>6.1%}")
