"""The level-3 saliency logits z (S = sigmoid(z)) of networks on a town's test frames: is a change of the
relative saliency of cars and people (tcref.metrics.relative_saliency) a change of contrast (the mean z on
their pixels against the static rest) or of the operating point (the mean z: the same contrast weighs less
where the sigmoid saturates)? "centred" recomputes the ratio with z shifted to mean 0 (same contrast).
Run from the repository root: python data_small/models/validation/saliency_logits.py TOWN CHECKPOINT..."""
import sys

import torch
import torch.nn.functional as F

from tcref.data import PairDataset
from tcref.metrics import CLASSES, relative_saliency
from tcref.net import FeatureSaliencyNet

LEVEL = 3
torch.set_num_threads(1)
pairs = PairDataset(sys.argv[1], "test")
frames = {}
for sequence_r, r, sequence_q, q in pairs.pairs:  # every distinct frame once
    for key in ((sequence_r, r), (sequence_q, q)):
        if key not in frames:
            frames[key] = pairs.frame(*key).as_dict()
rgb = torch.stack([torch.as_tensor(f["rgb"]) for f in frames.values()])
labels = torch.stack([torch.as_tensor(f["labels"]) for f in frames.values()]).long()
ids = [CLASSES["car"], CLASSES["person"]]
share = {c: F.avg_pool2d((labels == c).double()[:, None], 2 ** LEVEL)[:, 0] for c in ids}  # (B, h, w)
static = 1 - sum(share.values())
print(f"# {sys.argv[1]}: {len(frames)} frames; level {LEVEL}; z = the logit of the saliency head")
for path in sys.argv[2:]:
    net = FeatureSaliencyNet.load(path)
    with torch.no_grad():
        S = [torch.cat(s) for s in zip(*[net(x)[1] for x in rgb.split(32)])]
    z = torch.logit(S[LEVEL].double())  # (B, 1, h, w): the head's output (on the validation town
    # |z| <= 6.1 for every network of saliency_logits.txt, where this matches the head's output to 3e-5)
    mean_z = lambda w: float((z[:, 0] * w).sum() / w.sum())
    ratio = relative_saliency(S, labels, ids)[:, :, LEVEL]
    centred = list(S)
    centred[LEVEL] = torch.sigmoid(z - z.mean())
    ratio_centred = relative_saliency(centred, labels, ids)[:, :, LEVEL]
    print(f"{path}: mean z {z.mean():+.2f} (static {mean_z(static):+.2f}, car {mean_z(share[ids[0]]):+.2f}, "
          f"person {mean_z(share[ids[1]]):+.2f}); relative saliency car {ratio[:, 0].nanmean():.2f}, person "
          f"{ratio[:, 1].nanmean():.2f}; centred car {ratio_centred[:, 0].nanmean():.2f}, person "
          f"{ratio_centred[:, 1].nanmean():.2f}")
