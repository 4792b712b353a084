"""Is car/person linearly readable from the input of each saliency head? A logistic probe on the
decoder output (the input of the 1×1 saliency head) at each level, 40 evenly spread training-town r0
images, fitted on 28 and scored (AUC) on the other 12; next to the AUC of the saliency itself.
Run from the repository root: python data_small/models/validation/saliency_probe.py CHECKPOINT"""
import sys

import numpy as np
import torch

from tcref.data import TripletDataset
from tcref.evaluate import evenly_spaced
from tcref.net import FeatureSaliencyNet
from tcref.metrics import CLASSES
torch.set_num_threads(1)
net = FeatureSaliencyNet.load(sys.argv[1])
ds = TripletDataset("data_small", "train")
ids = evenly_spaced(len(ds), 40)
imgs = torch.stack([ds[i]["r0"]["rgb"] for i in ids]); labels = torch.stack([torch.as_tensor(ds[i]["r0"]["labels"]) for i in ids])
acts = {}
for level, dec in enumerate(net.decoder):
    dec.register_forward_hook(lambda m, i, o, level=level: acts.__setitem__(level, o.detach()))
with torch.no_grad():
    _, S = net(imgs)
def auc(score, y):
    order = np.argsort(score); r = np.empty(len(score)); r[order] = np.arange(1, len(score) + 1)
    pos = y.sum(); return (r[y].sum() - pos * (pos + 1) / 2) / (pos * (len(y) - pos))
for level in range(4):
    x = acts[level]  # (B, C, h, w)
    h, w = x.shape[-2:]
    lab = labels[:, ::2 ** level, ::2 ** level][:, :h, :w]
    y = ((lab == CLASSES["car"]) | (lab == CLASSES["person"])).numpy()
    X = x.permute(0, 2, 3, 1).numpy()
    tr, te = slice(0, 28), slice(28, 40)
    Xtr, ytr = X[tr].reshape(-1, X.shape[-1]), y[tr].reshape(-1)
    Xte, yte = X[te].reshape(-1, X.shape[-1]), y[te].reshape(-1)
    mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-6
    Xtr_t = torch.tensor((Xtr - mu) / sd, dtype=torch.float64); ytr_t = torch.tensor(ytr, dtype=torch.float64)
    wgt = torch.zeros(X.shape[-1] + 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([wgt], max_iter=200)
    pw = (1 - ytr.mean()) / max(ytr.mean(), 1e-6)
    def closure():
        opt.zero_grad(); z = Xtr_t @ wgt[:-1] + wgt[-1]
        l = torch.nn.functional.binary_cross_entropy_with_logits(z, ytr_t, pos_weight=torch.tensor(pw)) + 1e-3 * (wgt[:-1] ** 2).sum()
        l.backward(); return l
    opt.step(closure)
    z = ((Xte - mu) / sd) @ wgt[:-1].detach().numpy() + wgt[-1].item()
    s = S[level][te, 0].numpy().reshape(-1)
    print(f"level {level}: car+person {ytr.mean():.1%} of train px; linear probe AUC (held out) {auc(z, yte.astype(bool)):.3f}; "
          f"AUC of -saliency {auc(-s, yte.astype(bool)):.3f}")
