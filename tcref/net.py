r"""The DispNet-like feature + saliency network of the paper (§3.1, Fig. architecture).

One image in, a 4-level pyramid of 16-channel feature maps :math:`F^l` and 1-channel
saliency maps :math:`S^l` out, level 0 the finest (full resolution), level 3 at 1/8:

- **Encoder**: the convolutional blocks of VGG-16 (2, 2, 3, 3, 3 convolutions of
  3×3 + ReLU, 2×2 max-pooling between blocks), up to ``conv5_3`` at 1/16. Its
  ``features.N`` modules are numbered exactly as torchvision's ``vgg16().features``,
  so a torchvision-format state dict loads into it (:meth:`FeatureSaliencyNet.from_vgg16`).
  The paper uses pretrained VGG-16 weights and keeps them frozen.
- **Decoder**: at each level, bilinear upsampling of the coarser map, concatenation
  with the encoder's skip connection at that resolution, then 3×3 conv + BatchNorm +
  ReLU (3, 3, 2, 2 of them at levels 3, 2, 1, 0, mirroring the encoder).
- **Predictions**: at levels 3, 2, 1, 0 a 1×1 conv + sigmoid gives :math:`F^l \in [0,1]^{16}`
  and another gives :math:`S^l \in [0, 1]`.

**Deviation, documented.** Pretrained weights cannot be downloaded here, and a frozen
*random* VGG-16 would be pointless, so the default network (``FeatureSaliencyNet()``)
has the same layout with 8× fewer channels (8, 16, 32, 64, 64 instead of 64, 128, 256,
512, 512) and a *trainable* encoder. It is small enough to train on 2 CPU cores at
160×96. A user with ``vgg16-397923af.pth`` calls ``FeatureSaliencyNet.from_vgg16(path)``
for the paper's network (full width, frozen encoder).

**Padding.** Every 3×3 convolution pads by reflection, not with zeros (as torchvision's
VGG-16 does; the weights are the same either way). Zero padding draws a frame of strong
feature edges along the image border, fixed in image coordinates: the solver then finds its
best match at the identity and barely moves (the measurement is in ``data_small/models/README.md``,
"Deviations from the paper"), so training has no signal to start from. With pretrained VGG-16 features the frame matters less; a random or
small encoder needs the reflection (Monodepth2 pads by reflection for similar reasons).

**Input**: ``(B, 3, H, W)`` RGB in [0, 1], H and W multiples of 16 and at least 32 (four
poolings down to conv5, which must be at least 2 pixels for the reflection). It is normalised inside the network with the ImageNet mean and
standard deviation that torchvision's VGG-16 was trained with, for both encoders.

**BatchNorm.** Training forwards every image of a micro-batch (the ``r0, r1, q`` of each
triplet) in one call, so the statistics are over at least 3 images × H_l × W_l pixels
(at 160×96 that is ≥ 720 values per channel at 1/8), not over one image; gradient
accumulation then sums micro-batches. At inference call ``net.eval()``: the running
statistics are used and each image's features depend on that image alone.
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

from tcref.files import read_checkpoint

VGG16_WIDTHS = (64, 128, 256, 512, 512)  # channels of the 5 blocks of VGG-16
SMALL_WIDTHS = (8, 16, 32, 64, 64)  # the default, trainable encoder (same layout)
CONVS_PER_BLOCK = (2, 2, 3, 3, 3)  # VGG-16 configuration "D"
LEVELS = 4  # pyramid levels predicted: full, 1/2, 1/4, 1/8
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # torchvision's VGG-16 input normalisation
IMAGENET_STD = (0.229, 0.224, 0.225)
CHECKPOINT_KIND = "tcref.FeatureSaliencyNet"
PADDING = "reflect"  # of every 3×3 convolution; see the module docstring


def vgg_features(widths):
    """The VGG-16 ``features`` layout up to conv5_3 + ReLU (torchvision indices 0..29).

    Returns an ``nn.Sequential`` whose module ``i`` is torchvision's ``features[i]``
    (a pooling layer *before* each block after the first; the final pool, index 30,
    is not used). For ``widths = VGG16_WIDTHS`` its state dict has exactly the keys
    and shapes of torchvision's ``vgg16().features`` (``features.0.weight`` ...
    ``features.28.bias``).
    """
    layers, in_channels = [], 3
    for block, (width, convs) in enumerate(zip(widths, CONVS_PER_BLOCK)):
        if block > 0:
            layers.append(nn.MaxPool2d(2, 2))
        for _ in range(convs):
            layers += [nn.Conv2d(in_channels, width, 3, padding=1, padding_mode=PADDING), nn.ReLU(inplace=True)]
            in_channels = width
    return nn.Sequential(*layers)


class Encoder(nn.Module):
    """VGG-16 layout; returns the output of each block (full, 1/2, 1/4, 1/8, 1/16)."""

    def __init__(self, widths):
        super().__init__()
        self.features = vgg_features(widths)
        # indices of the last ReLU of each block: its output is a skip connection
        self.block_ends = [i for i, m in enumerate(self.features) if isinstance(m, nn.ReLU)
                           and (i + 1 == len(self.features) or isinstance(self.features[i + 1], nn.MaxPool2d))]

    def forward(self, x):
        skips = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.block_ends:
                skips.append(x)
        return skips  # 5 maps, (B, widths[b], H / 2^b, W / 2^b)


def conv_bn_relu(in_channels, out_channels):
    """3×3 conv (no bias: BatchNorm follows) + BatchNorm + ReLU."""
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1, padding_mode=PADDING, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


class FeatureSaliencyNet(nn.Module):
    r"""Image → (features :math:`[F^0..F^3]`, saliency :math:`[S^0..S^3]`), [0] finest.

    Args:
        widths: encoder channels of the 5 VGG blocks; ``VGG16_WIDTHS`` for VGG-16.
        feature_channels: channels of each :math:`F^l` (16 in the paper).
        freeze_encoder: keep the encoder's weights fixed (the paper, with pretrained
            VGG-16). The default small encoder is trained.
    """

    def __init__(self, widths=SMALL_WIDTHS, feature_channels=16, freeze_encoder=False):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) != 5 or min(widths) < 1:
            raise ValueError(f"widths: expected 5 positive channel counts, got {widths}")
        self.config = {"widths": widths, "feature_channels": int(feature_channels),
                       "freeze_encoder": bool(freeze_encoder)}
        self.image_size = None  # (H, W) of the images it was trained at, where its checkpoint says (load)
        self.encoder = Encoder(widths)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        # decoder level l (3 coarsest .. 0): upsampled coarser map + skip at 1/2^l
        self.decoder = nn.ModuleList()
        for level in range(LEVELS):
            in_channels = widths[level + 1] + widths[level]  # coarser map (encoder block 5 at l=3) + skip
            convs = [conv_bn_relu(in_channels, widths[level])]
            convs += [conv_bn_relu(widths[level], widths[level]) for _ in range(CONVS_PER_BLOCK[level] - 1)]
            self.decoder.append(nn.Sequential(*convs))
        self.feature_heads = nn.ModuleList(nn.Conv2d(w, feature_channels, 1) for w in widths[:LEVELS])
        self.saliency_heads = nn.ModuleList(nn.Conv2d(w, 1, 1) for w in widths[:LEVELS])
        if freeze_encoder:
            self.encoder.requires_grad_(False)

    def train(self, mode=True):
        """As ``nn.Module.train``; a frozen encoder stays in eval mode."""
        super().train(mode)
        if self.config["freeze_encoder"]:
            self.encoder.eval()
        return self

    def forward(self, image):
        """Features and saliency at 4 levels.

        Args:
            image: ``(B, 3, H, W)`` RGB in [0, 1], H and W multiples of 16, at least 32.

        Returns:
            features: list of 4 ``(B, 16, H/2^l, W/2^l)`` in [0, 1], [0] finest.
            saliency: list of 4 ``(B, 1, H/2^l, W/2^l)`` in [0, 1].
        """
        if not isinstance(image, torch.Tensor) or image.dim() != 4 or image.shape[1] != 3:
            shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
            raise ValueError(f"image: expected a (B, 3, H, W) RGB tensor, got {shape}")
        H, W = image.shape[-2:]
        if H % 16 or W % 16 or min(H, W) < 32:
            raise ValueError(f"image: height and width must be multiples of 16 and at least 32 (the "
                             f"encoder pools 4 times), got H × W = {H} × {W}; crop or resize it, e.g. to "
                             f"{max(32, H // 16 * 16)} × {max(32, W // 16 * 16)}")
        # Channels-last activations: faster CPU convolutions (oneDNN) and backward passes (other kernels, so the
        # last float32 digits differ from the contiguous layout's).
        normalised = ((image - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        skips = self.encoder(normalised)  # 5 maps, full .. 1/16
        x = skips[LEVELS]  # (B, widths[4], H/16, W/16)
        features, saliency = [None] * LEVELS, [None] * LEVELS
        for level in reversed(range(LEVELS)):
            x = F.interpolate(x, size=skips[level].shape[-2:], mode="bilinear", align_corners=False)
            x = self.decoder[level](torch.cat([x, skips[level]], 1))  # (B, widths[l], H/2^l, W/2^l)
            # Returned channels-last, as computed: the CPU solver (tcref.compiled) reads a pixel's channels together.
            features[level] = torch.sigmoid(self.feature_heads[level](x))  # (B, 16, H/2^l, W/2^l)
            saliency[level] = torch.sigmoid(self.saliency_heads[level](x)).contiguous()  # (B, 1, H/2^l, W/2^l)
        return features, saliency

    @classmethod
    def from_vgg16(cls, path, feature_channels=16):
        """The paper's network: VGG-16 encoder from a torchvision-format state dict, frozen.

        Args:
            path: a local file saved by ``torch.save(torchvision.models.vgg16(...).state_dict())``
                (e.g. ``vgg16-397923af.pth``); only its ``features.*`` entries are read.

        Raises:
            FileNotFoundError: no such file. ValueError: it lacks VGG-16's conv weights.
        """
        state = read_checkpoint(path, expected="a torchvision VGG-16 state dict")
        net = cls(VGG16_WIDTHS, feature_channels, freeze_encoder=True)
        wanted = net.encoder.state_dict()
        found = {k: v for k, v in state.items() if k in wanted}
        wrong = [k for k in wanted if k not in found or found[k].shape != wanted[k].shape]
        if wrong:
            raise ValueError(f"{path}: not a torchvision VGG-16 state dict ({len(wrong)} of "
                             f"{len(wanted)} conv parameters missing or misshapen, e.g. {wrong[0]})")
        net.encoder.load_state_dict(found)
        return net

    @classmethod
    def load(cls, path, map_location="cpu"):
        """A network saved by ``tcref.train`` (``python -m tcref train``), in eval mode.

        Its training settings are kept as ``net.recipe`` (``{}`` if the file has none), and the size of the
        images it was trained at as ``net.image_size`` ``(H, W)`` (``None`` if the file does not record it).

        Raises:
            FileNotFoundError: no such file. ValueError: naming the file, when it is not such a
            checkpoint (another file, a truncated one, another kind, other weights).
        """
        checkpoint = read_checkpoint(path, map_location)
        if checkpoint.get("kind") != CHECKPOINT_KIND or not {"config", "model"} <= checkpoint.keys():
            raise ValueError(f"{path}: not a tcref network checkpoint (expected kind "
                             f"'{CHECKPOINT_KIND}', written by python -m tcref train)")
        try:
            net = cls(**checkpoint["config"])
            net.load_state_dict(checkpoint["model"])
        except (TypeError, RuntimeError) as error:
            raise ValueError(f"{path}: its weights do not fit a FeatureSaliencyNet ({type(error).__name__})") from None
        net.recipe = dict(checkpoint.get("train", {}).get("recipe", {}))
        size = checkpoint.get("image_size")
        net.image_size = (int(size[1]), int(size[0])) if size is not None else None  # (H, W) it was trained at
        return net.eval()


def count_parameters(module, trainable_only=False):
    """Number of parameters of ``module`` (only those with ``requires_grad`` if asked)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
