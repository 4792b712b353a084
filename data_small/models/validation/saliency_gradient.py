"""What reaches the saliency: dL/dS^l of the references on training triplets, by class.

Checks the scale invariance (sum_u S(u) dL/dS(u) = 0 per image and level: a constant factor
on saliency cancels in delta = H^-1 g), and measures the mean gradient on car/person pixels
against the rest (positive = gradient descent lowers the saliency there).
Run from the repository root: python data_small/models/validation/saliency_gradient.py CHECKPOINT [TRIPLETS [TOWN]]
(TOWN: a make-data folder whose training triplets are used; default data_small)"""
import sys, torch
from torch.utils.data import default_collate
from tcref import train_objective
from tcref.data import TripletDataset
from tcref.evaluate import evenly_spaced
from tcref.net import FeatureSaliencyNet
from tcref.metrics import CLASSES
torch.set_num_threads(1)
net = FeatureSaliencyNet.load(sys.argv[1]).train()
ds = TripletDataset(sys.argv[3] if len(sys.argv) > 3 else "data_small", "train")
ids = evenly_spaced(len(ds), int(sys.argv[2]) if len(sys.argv) > 2 else 8)
batch = default_collate([ds[i] for i in ids])
kept = {}
class Keep(torch.nn.Module):
    def __init__(s, net): super().__init__(); s.net = net
    def forward(s, x):
        F, S = s.net(x)
        for t in S: t.retain_grad()
        kept["S"] = S
        return F, S
out = train_objective.triplet_losses(Keep(net), batch, "full", 1.0)
out["total"].sum().backward()
B = len(ids)
labels = batch["r0"]["labels"]  # (B, H, W)
for level, S in enumerate(kept["S"]):
    g = S.grad[:B, 0]  # references r0 (B, H_l, W_l)
    s = S.detach()[:B, 0]
    lab = labels[:, ::2 ** level, ::2 ** level][:, :g.shape[1], :g.shape[2]]
    invariance = (s * g).sum((1, 2)).abs() / ((s * g).abs().sum((1, 2)) + 1e-30)
    dyn = (lab == CLASSES["car"]) | (lab == CLASSES["person"])
    rest = ~dyn
    print(f"level {level}: |sum S g| / sum |S g| max {invariance.max():.2e}; mean g on car+person "
          f"{g[dyn].mean():+.3e} ({int(dyn.sum())} px), on the rest {g[rest].mean():+.3e}; "
          f"mean |g| {g.abs().mean():.3e}; saliency mean {s.mean():.3f}, std {s.std():.4f}")
