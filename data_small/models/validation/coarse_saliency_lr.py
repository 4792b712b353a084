"""A lever of issue 19, measured once and not kept in tcref: part 4's recipe with the learning rate
of the level-2 and level-3 saliency heads multiplied by K (an Adam with two parameter groups).

From the repository root, with the weights of Ours at the end of part 3 (not bundled; ``python -m
tcref train --recipe data_small/models/ours.pt`` makes them as its fifth part, ``OUT_part5.pt``):

    python data_small/models/validation/coarse_saliency_lr.py 100 sal100.pt -- --loss full \\
        --init ours_part3.pt --epoch-triplets 0 --lr 1e-5 --lam 1 --steps 150 --micro-batch 8 \\
        --threads 1 --triplet-weight unit --seed 3
    python -m tcref evaluate --data val_town --checkpoint sal100.pt --methods ours --max-triplets 0

The control is the bundled part 4 at the same step (the same recipe without the multiplier).
"""

import sys

import torch

from tcref import __main__ as cli
from tcref.net import FeatureSaliencyNet

K, OUT = float(sys.argv[1]), sys.argv[2]
COARSE = {i for i, (name, _) in enumerate(FeatureSaliencyNet().named_parameters())
          if name.startswith(("saliency_heads.2.", "saliency_heads.3."))}  # indices in net.parameters()


class CoarseSaliencyAdam(torch.optim.Adam):
    """Adam whose second group, the coarse saliency heads, steps at K times the trainer's learning rate."""

    def __init__(self, params, lr):
        params = list(params)
        super().__init__([{"params": [p for i, p in enumerate(params) if i not in COARSE]},
                          {"params": [p for i, p in enumerate(params) if i in COARSE]}], lr=lr)

    def step(self, closure=None):
        base = self.param_groups[1]["lr"]  # the trainer sets every group's lr before each step
        self.param_groups[1]["lr"] = base * K
        try:
            return super().step(closure)
        finally:
            self.param_groups[1]["lr"] = base


torch.optim.Adam = CoarseSaliencyAdam  # what tcref.train builds its optimizer with
sys.exit(cli.main(["train", *sys.argv[sys.argv.index("--") + 1:], "--out", OUT]))
