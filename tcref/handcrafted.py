r"""Hand-made invariant features: local contrast normalisation and its normalised gradient.

The features a user would try before learning any: they remove what changes between
conditions (gain, bias and contrast of the light, locally) and keep where the edges are.
At every pyramid level :math:`l` (the grayscale image halved :math:`l` times by 2×2
means, as ``tcref.align.image_pyramid``), with :math:`G_\sigma *` a Gaussian blur of
``SIGMA`` pixels *of that level*:

.. math::
    \mu = G_\sigma * I, \qquad
    c = \frac{I - \mu}{\sqrt{G_\sigma * (I - \mu)^2 + \epsilon^2}}, \qquad
    n = \frac{\nabla c}{\sqrt{\lVert \nabla c \rVert^2 + \eta^2}},

and the three channels are :math:`F^l = \tfrac12 + \tfrac12\,(\tanh(c / 2),\; n_x,\; n_y)`
in :math:`[0, 1]`, the range of the network's sigmoid features (so the solver's Huber
threshold ``tcref.align.GAMMA`` means the same for both). :math:`\nabla` is the central
difference of ``tcref.align`` (``torch.gradient``); the blur pads by reflection.

They are the ``handcrafted`` baseline of ``tcref.baselines`` and the regression target of
the warm start (``tcref.warmstart``). ``SIGMA``, ``EPSILON`` and ``ETA`` were chosen on
80 evenly spread (r0, q) pairs of the *training* town's triplets, never on test pairs: within
0.25 m, σ = 1, 2, 3 px gave at best 15.0%, 18.8% and 18.8% (σ = 3 only at the largest η);
at σ = 2, ε from 0.005 to 0.05 and η from 0.02 to 0.3 all gave 15.0–18.8% (one pair is
1.25%), and ε = 0.02, η = 0.1 sit in the middle of that plateau.
"""

import math

import torch
import torch.nn.functional as F

from tcref.align import image_pyramid

SIGMA = 2.0  # Gaussian of the local statistics, in pixels of each level
EPSILON = 0.02  # contrast floor, in intensity units (intensity in [0, 1]): flat regions stay near 0
ETA = 0.1  # gradient floor of the normalised gradient, in units of c per pixel
CHANNELS = 3  # c, n_x, n_y


def gaussian_blur(image, sigma=SIGMA):
    """Separable Gaussian blur of ``(B, C, H, W)``, reflection padding, radius ``ceil(3 sigma)``.

    (Cut to ``min(H, W) - 1`` on images too small for it: reflection cannot pad further.)
    """
    radius = max(1, min(math.ceil(3 * sigma), min(image.shape[-2:]) - 1))
    x = torch.arange(-radius, radius + 1, dtype=image.dtype, device=image.device)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()  # (2 radius + 1,)
    C = image.shape[1]
    out = F.pad(image, (radius, radius, 0, 0), mode="reflect")
    out = F.conv2d(out, kernel.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    out = F.pad(out, (0, 0, radius, radius), mode="reflect")
    return F.conv2d(out, kernel.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)  # (B, C, H, W)


def local_contrast(gray, sigma=SIGMA, epsilon=EPSILON):
    r""":math:`c = (I - G_\sigma * I) / \sqrt{G_\sigma * (I - G_\sigma * I)^2 + \epsilon^2}`, ``(B, 1, H, W)``."""
    centred = gray - gaussian_blur(gray, sigma)
    return centred / torch.sqrt(gaussian_blur(centred ** 2, sigma) + epsilon ** 2)


def level_features(gray, sigma=SIGMA, epsilon=EPSILON, eta=ETA):
    """The 3 channels of one level, ``(B, 1, H, W)`` grayscale → ``(B, 3, H, W)`` in [0, 1]."""
    c = local_contrast(gray, sigma, epsilon)  # (B, 1, H, W)
    gy, gx = torch.gradient(c, dim=(2, 3))  # (B, 1, H, W) each
    norm = torch.sqrt(gx ** 2 + gy ** 2 + eta ** 2)
    return 0.5 + 0.5 * torch.cat([torch.tanh(c / 2), gx / norm, gy / norm], 1)  # (B, 3, H, W)


def feature_pyramid(gray, levels=4, sigma=SIGMA, epsilon=EPSILON, eta=ETA):
    """Hand-made features of grayscale images at ``levels`` pyramid levels, ``[0]`` finest.

    Args:
        gray: ``(B, 1, H, W)`` intensity in [0, 1] (``tcref.baselines.grayscale`` of RGB).

    Returns:
        list of ``levels`` tensors ``(B, 3, H / 2^l, W / 2^l)`` in [0, 1].
    """
    return [level_features(level, sigma, epsilon, eta) for level in image_pyramid(gray, levels)]
