r"""Inverse-compositional Gauss-Newton registration of feature maps: one level, the pyramid.

The registration of the paper (Eq. photometric-error) finds the pose of the query
camera relative to the reference,

.. math::
    T_{q,r} = \arg\min_{T} \sum_{u \in I_r} S_r(u)\, S_q(u')\,
              \big\lVert F_q(u') - F_r(u) \big\rVert_\gamma,
    \qquad u' = \pi_{K_q}\big(T\, \pi_{K_r}^{-1}(u, D_r(u))\big),

with features :math:`F` ``(B, C, H, W)``, saliency :math:`S` ``(B, 1, H, W)``, the
reference depth :math:`D_r` and the Huber norm of ``tcref.robust``. Conventions are
those of ``tcref.se3`` (``T_q_r`` maps reference-frame points to the query frame;
twists translation first), ``tcref.camera`` and ``tcref.warp``.

**Inverse compositional Gauss-Newton** (Baker & Matthews 2004; a simplified Lv et al.
2019). Write :math:`p_u = \pi_{K_r}^{-1}(u, D_r(u))` and :math:`r_u(T) = F_q(\pi_{K_q}(T p_u)) -
F_r(u)`. Instead of perturbing the query side, perturb the *reference* point,
:math:`p_u \to \exp(\delta)\, p_u`, and ask for the :math:`\delta` that makes the
reference look like the current warp of the query:

.. math::
    F_r\big(\pi_{K_r}(\exp(\delta)\, p_u)\big) \approx F_q\big(\pi_{K_q}(T p_u)\big).

Linearising the left side at :math:`\delta = 0`,
:math:`F_r(u) + J_u \delta` with
:math:`J_u = \nabla F_r(u)\, \partial\pi_{K_r}(\exp(\delta) p_u)/\partial\delta|_0`
(``(C, 6)``, ``tcref.warp.J_warp``), gives the weighted least-squares problem
:math:`\min_\delta \sum_u w_u \lVert J_u \delta - r_u \rVert^2`, whose solution is

.. math::
    \delta = H^{-1} g, \qquad H = \sum_u w_u J_u^\top J_u, \qquad g = \sum_u w_u J_u^\top r_u .

:math:`J_u` depends only on the reference, so everything but the weights is computed
once per level: the blocks :math:`A_u = J_u^\top J_u` (6×6, stored as their 21 distinct
entries) and the two factors of :math:`J_u = \nabla F_r(u)\, J_{\text{pixel}}(p_u)`. An
iteration is then one warp, one sample (features and saliency together),
:math:`H = \sum_u w_u A_u`, :math:`g = \sum_u J_{\text{pixel}}^\top (\nabla F_r^\top w_u r_u)`
and a 6×6 solve; only the sample and one product see the :math:`C` channels.

**The update.** The relation found says that the point :math:`x = \exp(\delta) p_u` of
the reference looks like :math:`T p_u = T \exp(\delta)^{-1} x` in the query, for every
point :math:`x`, so the new estimate is

.. math::
    T_{q,r} \leftarrow T_{q,r} \exp(\delta)^{-1} = T_{q,r} \exp(-\delta).

(Sign check: if the query shows the reference's content shifted by :math:`-\Delta`
pixels, :math:`F_q(u) = F_r(u + \Delta)`, then at :math:`T = I`,
:math:`r_u \approx \nabla F_r(u)\,\Delta`, so :math:`\delta` moves reference pixels by
:math:`+\Delta`, and :math:`T \exp(-\delta)` sends pixel :math:`u` to :math:`u - \Delta`,
where its content is in the query. ``tests/test_align.py`` checks the sign and the
recovery of known poses.)

**Weights** :math:`w_u = S_r(u)\, S_q(u')\, w_\gamma(\lVert r_u\rVert)\, [u \text{ valid}]`,
with the IRLS weight of ``tcref.robust.huber`` recomputed every iteration and validity as
in ``tcref.warp`` (positive depth, in front of the query camera, inside the query).

**Image gradients** of :math:`F_r` by central differences,
:math:`\partial_x F(x) = (F(x+1) - F(x-1))/2` (one-sided at the border,
``torch.gradient``): the residual samples :math:`F_q` bilinearly, whose derivative
jumps at pixel centres, and the central difference is the mean of the two one-sided
slopes there, with no half-pixel shift; a smoothing stencil (Sobel) would be the
gradient of a blurred image the residual never sees.

**Deviation from the paper's pure Gauss-Newton**, for degenerate systems only: the
solve uses :math:`H + \lambda I` with :math:`\lambda = 10^{-6}\,\mathrm{tr}(H)/6`, which
changes a well-conditioned step by about :math:`10^{-6}\,\mathrm{cond}(H)` of itself. An
empty system (all weights zero, textureless, no valid depth: :math:`H = 0`, hence
:math:`g = 0`) gives :math:`\delta = 0`; a rank-deficient one gives the minimum-norm
step, which moves only the observable directions; a non-finite one gives
:math:`\delta = 0`. The pose never becomes NaN or Inf (see :func:`solve`). And a step
that would move the reference pixels by more than a quarter of the image size (RMS) is
shortened to that (:func:`limit_step`): a linearisation is never valid that far, and a
nearly textureless system (early in training) would otherwise throw the pose
kilometres away in one step. For a step of a well-posed system it never binds.

**Pyramid** (paper §4): levels 3 → 0 with 16, 12, 8, 4 iterations, each level starting
from the last estimate of the coarser one; intrinsics from
``tcref.camera.scale_intrinsics``, depth from :func:`depth_pyramid`.
"""

import functools

import torch
import torch.nn.functional as F

from tcref import camera, se3, warp
from tcref.checks import check_batch, check_image, check_tensor
from tcref.robust import huber, huber_weight

_ROW, _COLUMN = torch.triu_indices(6, 6)  # (21,) each: the distinct entries of a symmetric 6x6 block
_UPPER = 6 * _ROW + _COLUMN  # (21,) their positions in the row-major 36
_SYMMETRIC = torch.zeros(6, 6, dtype=torch.long)  # (6, 6): each entry's position among the 21
_SYMMETRIC[_ROW, _COLUMN] = _SYMMETRIC[_COLUMN, _ROW] = torch.arange(21)

GAMMA = 0.1  # Huber threshold, in feature units (intensity in [0, 1] for raw images)
DAMPING = 1e-6  # relative damping of the 6x6 solve, lambda = DAMPING tr(H) / 6 (see solve)
MAX_STEP = 0.25  # a step may move the reference pixels by this fraction of the image size, RMS (see limit_step)


def image_pyramid(image, levels=4):
    r"""Halve an image ``levels - 1`` times by 2×2 block averages; ``[0]`` is the input.

    A 2×2 average puts each coarse pixel centre at the centre of its block, which is
    the geometry of ``tcref.camera.scale_intrinsics``. For raw-intensity features.

    Args:
        image: ``(B, C, H, W)``.
        levels: number of levels, >= 1.

    Returns:
        list of ``levels`` tensors ``(B, C, H // 2^l, W // 2^l)``, finest first.
    """
    check_image(image, "image")
    pyramid = [image]
    for _ in range(levels - 1):
        pyramid.append(F.avg_pool2d(pyramid[-1], 2))
    return pyramid


def depth_pyramid(depth, levels=4):
    r"""Halve a depth map ``levels - 1`` times without mixing valid and invalid pixels.

    Each coarse pixel is the mean of the *valid* (positive) depths of its 2×2 block,
    and 0 (invalid) where none is valid. (A block that straddles a depth edge gets a
    depth between the two surfaces; the paper does not say how it reduced depth.)

    Args:
        depth: ``(B, 1, H, W)`` metres, 0 = invalid.
        levels: number of levels, >= 1.

    Returns:
        list of ``levels`` tensors ``(B, 1, H // 2^l, W // 2^l)``, finest first.
    """
    check_image(depth, "depth", channels=1)
    pyramid = [depth]
    for _ in range(levels - 1):
        valid = (pyramid[-1] > 0).to(depth.dtype)
        total = F.avg_pool2d(pyramid[-1] * valid, 2)  # (B, 1, H/2, W/2) sum / 4
        count = F.avg_pool2d(valid, 2)  # (B, 1, H/2, W/2) valid fraction
        pyramid.append(torch.where(count > 0, total / count.clamp(min=0.25), 0.0))
    return pyramid


def _jacobian_factors(F_r, D_r, K_r):
    """The two factors of :math:`J_u`: image gradients ``(B, 2, C, N)`` (x, y) and the
    pixel Jacobian of the warp ``(B, 2, 6, N)`` (finite, but meaningless where the depth
    is invalid)."""
    B, C, H, W = F_r.shape
    gradient_y, gradient_x = torch.gradient(F_r, dim=(2, 3))  # each (B, C, H, W)
    gradient = torch.stack([gradient_x, gradient_y], 1).reshape(B, 2, C, H * W)  # (B, 2, C, N)
    J_pixel = warp.J_warp(camera.backproject(D_r, K_r), K_r)  # (B, N, 2, 6)
    return gradient, J_pixel.permute(0, 2, 3, 1).contiguous()  # (B, 2, C, N), (B, 2, 6, N)


def reference_jacobian(F_r, D_r, K_r):
    r"""The Jacobian of the warped reference features with respect to the twist, :math:`J_u`.

    .. math::
        J_u = \frac{\partial F_r(\pi_{K_r}(\exp(\delta) p_u))}{\partial \delta}\Big|_{\delta=0}
            = \nabla F_r(u)\; J_{\pi_{K_r}}(p_u) \begin{bmatrix} I & -[p_u]_\times \end{bmatrix},

    with :math:`\nabla F_r` ``(C, 2)`` by central differences (module docstring) and 0
    where the depth is invalid.

    Args:
        F_r: ``(B, C, H, W)`` reference features.
        D_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid).
        K_r: ``(B, 3, 3)`` reference intrinsics at this level.

    Returns:
        ``(B, H*W, C, 6)``, row-major pixel order.
    """
    gradient, J_pixel = _jacobian_factors(F_r, D_r, K_r)
    J = torch.einsum("bacn,bakn->bnck", gradient, J_pixel)  # (B, N, C, 6)
    return J * (D_r.reshape(D_r.shape[0], -1, 1, 1) > 0)


def solve(H, g):
    r"""The Gauss-Newton step :math:`\delta = H^{-1} g`, safe for degenerate systems.

    Solves :math:`(H + \lambda I)\,\delta = g` with :math:`\lambda = \epsilon\,\mathrm{tr}(H)/6`,
    :math:`\epsilon` = ``DAMPING`` = :math:`10^{-6}`: a documented deviation from pure
    Gauss-Newton, which changes a well-conditioned step by about :math:`\epsilon\,
    \mathrm{cond}(H)` of itself. A rank-deficient :math:`H` gets the minimum-norm step (it
    moves only the observable directions: :math:`g` lies in the range of :math:`H`). An
    empty system (:math:`\mathrm{tr}(H) = 0`: no weight, no texture, no valid depth, hence
    :math:`g = 0`) gives :math:`\delta = 0` with zero gradient (the derivative of an empty
    system's step is undefined), and a step that is not finite (from a non-finite
    :math:`H` or :math:`g`) is replaced by :math:`\delta = 0`. Differentiable; never raises.

    Args:
        H: ``(B, 6, 6)`` symmetric positive semi-definite.
        g: ``(B, 6)``.

    Returns:
        ``(B, 6)``.
    """
    eye = _constants(H.dtype, H.device)[0]
    trace = H.diagonal(dim1=1, dim2=2).sum(1, keepdim=True)  # (B, 1)
    filled = trace > 0  # (B, 1): False for empty systems, and for a NaN trace
    # The "double where": an empty system solves I delta = 0, with zero gradient.
    H = torch.where(filled[..., None], torch.addcmul(H, trace[..., None], eye, value=DAMPING / 6), eye)
    delta = torch.linalg.solve_ex(H, g * filled)[0]  # (B, 6); never raises
    return torch.where(torch.isfinite(delta.sum(1, keepdim=True)), delta, 0.0)


def step_metric(J_pixel, D_r):
    r"""The mean squared pixel motion of a step, as a quadratic form: :math:`\delta^\top M \delta`.

    :math:`M = \frac{1}{|V|} \sum_{u \in V} J_{\text{pixel}}(p_u)^\top J_{\text{pixel}}(p_u)`
    over the pixels :math:`V` with valid depth, so that :math:`\delta^\top M \delta` is the
    mean of :math:`\lVert J_{\text{pixel}}\, \delta \rVert^2`, the squared motion (pixels²)
    that the step would give them to first order.

    Args:
        J_pixel: ``(B, 2, 6, N)`` the pixel Jacobian of the warp of every reference pixel.
        D_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid), ``H W = N``.

    Returns:
        ``(B, 6, 6)``.
    """
    valid = (D_r > 0).reshape(D_r.shape[0], 1, 1, -1).to(J_pixel.dtype)  # (B, 1, 1, N)
    J_valid = J_pixel * valid  # (B, 2, 6, N)
    count = valid.sum((1, 2, 3)).clamp(min=1)[:, None, None]  # (B, 1, 1)
    return torch.einsum("bakn,baln->bkl", J_valid, J_valid) / count


def limit_step(delta, metric, max_pixels):
    r"""Shorten a step that would move the pixels by more than ``max_pixels`` (RMS): a trust region.

    :math:`\delta \leftarrow \delta \,/\, \max\big(1, \sqrt{\delta^\top M \delta}\,/\,d_{\max}\big)`,
    with :math:`M` from :func:`step_metric`. A deviation from pure Gauss-Newton that only
    binds for steps no linearisation can justify (a quarter of the image, ``MAX_STEP``),
    as a nearly textureless system gives. Differentiable, and finite at :math:`\delta = 0`.

    Args:
        delta: ``(B, 6)``.
        metric: ``(B, 6, 6)``.
        max_pixels: the largest RMS pixel motion of one step.

    Returns:
        ``(B, 6)``.
    """
    squared = (delta * (metric @ delta[..., None])[..., 0]).sum(-1, keepdim=True)  # (B, 1) pixels^2
    return delta * torch.rsqrt((squared / max_pixels ** 2).clamp(min=1))


@functools.cache
def _constants(dtype, device):
    r"""``I`` ``(6, 6)`` and the basis of :math:`\mathfrak{se}(3)` ``(6, 16)`` (``xi @ G`` is
    ``hat(xi)`` flattened), made once per dtype and device, never as inference tensors."""
    with torch.inference_mode(False):
        eye = torch.eye(6, dtype=dtype, device=device)
        return eye, se3.hat(eye).reshape(6, 16)


def _exp(xi):
    r"""``tcref.se3.exp`` in one call: :math:`\exp(\xi)` is the matrix exponential of
    :math:`\xi^\wedge` (``torch.linalg.matrix_exp``, about 3× faster here than the closed
    form's many small operations, which every iteration would pay)."""
    return torch.linalg.matrix_exp((xi @ _constants(xi.dtype, xi.device)[1]).reshape(-1, 4, 4))


def _check_inputs(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init):
    """Validate one level's inputs; fill in unit saliency and the identity ``T_init``; cast all to ``F_r``'s
    dtype and device (differentiably)."""
    check_image(F_r, "F_r")
    check_image(F_q, "F_q", channels=F_r.shape[1])
    B, _, H, W = F_r.shape
    S_r = torch.ones_like(F_r[:, :1]) if S_r is None else S_r
    S_q = torch.ones_like(F_q[:, :1]) if S_q is None else S_q
    check_image(S_r, "S_r", channels=1)
    check_image(S_q, "S_q", channels=1)
    check_image(D_r, "D_r", channels=1)
    for name, x, like in (("S_r", S_r, F_r), ("D_r", D_r, F_r), ("S_q", S_q, F_q)):
        if x.shape[-2:] != like.shape[-2:]:
            raise ValueError(f"{name}: expected size {tuple(like.shape[-2:])}, got {tuple(x.shape[-2:])}")
    if T_init is None:
        T_init = torch.eye(4, dtype=F_r.dtype, device=F_r.device).expand(B, 4, 4)
    for name, x, shape in (("K_r", K_r, (3, 3)), ("K_q", K_q, (3, 3)), ("T_init", T_init, (4, 4))):
        check_tensor(x, name, shape)
        if x.dim() != 3:
            raise ValueError(f"{name}: expected shape (B, {shape[0]}, {shape[1]}), got {tuple(x.shape)}")
    for name, x in (("S_r", S_r), ("D_r", D_r), ("K_r", K_r), ("F_q", F_q), ("S_q", S_q),
                    ("K_q", K_q), ("T_init", T_init)):
        check_batch("F_r", F_r, name, x)
    cast = dict(dtype=F_r.dtype, device=F_r.device)
    return (F_q.to(**cast), S_r.to(**cast), S_q.to(**cast), D_r.to(**cast), K_r.to(**cast), K_q.to(**cast),
            T_init.to(**cast))


def align(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init=None, iterations=16, gamma=GAMMA):
    r"""Register the query to the reference at one level: inverse-compositional Gauss-Newton.

    Minimises Eq. (photometric-error) by ``iterations`` steps
    :math:`T \leftarrow T \exp(-H^{-1} g)` (module docstring), differentiable with
    respect to every feature and saliency map (and ``T_init``) through the sampling,
    the weights, the solve and the unrolled iterations.

    Args:
        F_r: ``(B, C, H, W)`` reference features.
        S_r: ``(B, 1, H, W)`` reference saliency, or ``None`` for 1.
        D_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid).
        K_r: ``(B, 3, 3)`` reference intrinsics at this level.
        F_q: ``(B, C, H_q, W_q)`` query features.
        S_q: ``(B, 1, H_q, W_q)`` query saliency, or ``None`` for 1.
        K_q: ``(B, 3, 3)`` query intrinsics at this level.
        T_init: ``(B, 4, 4)`` initial ``T_q_r``; ``None`` for the identity.
        iterations: number of Gauss-Newton steps.
        gamma: Huber threshold, in feature units.

    Returns:
        list of ``iterations`` poses ``T_q_r``, each ``(B, 4, 4)``, the k-th after k steps.
    """
    F_q, S_r, S_q, D_r, K_r, K_q, T = _check_inputs(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init)
    system = _prepare_level(F_r, S_r, D_r, K_r, F_q, S_q, K_q)
    iterates = []
    for _ in range(iterations):
        T = T @ _exp(-_step(system, T, gamma))
        iterates.append(T)
    return iterates


def _prepare_level(F_r, S_r, D_r, K_r, F_q, S_q, K_q):
    """Everything an iteration needs that does not change with the pose."""
    B, C, H, W = F_r.shape
    H_q, W_q = F_q.shape[-2:]
    N = H * W
    gradient, J_pixel = _jacobian_factors(F_r, D_r, K_r)  # (B, 2, C, N), (B, 2, 6, N)
    # J_u = gradient_u J_pixel_u is never formed. S_r(u), and the depth's validity, are
    # folded into J_pixel where it meets the weights: they do not change.
    saliency = (S_r * (D_r > 0)).reshape(B, 1, 1, N)  # (B, 1, 1, N)
    J_salient = J_pixel * saliency  # (B, 2, 6, N)
    (gradient_x, gradient_y), (J_x, J_y), (J_x_salient, J_y_salient) = (
        gradient.unbind(1), J_pixel.unbind(1), J_salient.unbind(1))  # (B, C, N), (B, 6, N) x 4
    # S_r A_u = J_pixel^T (S_r gradient^T gradient) J_pixel: a 2x2 middle, cost independent of C.
    G_xx, G_xy, G_yy = ((a * b).sum(1, keepdim=True)  # (B, 1, N) each
                        for a, b in ((gradient_x, gradient_x), (gradient_x, gradient_y), (gradient_y, gradient_y)))
    U = torch.addcmul(G_xx * J_x_salient, G_xy, J_y_salient)  # (B, 6, N)
    V = torch.addcmul(G_xy * J_x_salient, G_yy, J_y_salient)  # (B, 6, N)
    A = torch.addcmul(J_x[:, :, None] * U[:, None], J_y[:, :, None], V[:, None]).reshape(B, 36, N)  # (B, 36, N)
    A = torch.index_select(A, 1, _UPPER.to(A.device))  # (B, 21, N): the distinct entries of each block
    p_r = camera.backproject(D_r, K_r)  # (B, N, 3)
    max_step = MAX_STEP * max(H, W)  # pixels
    # K_q followed by pixel -> grid_sample coordinate (align_corners=True): x -> 2x/(W-1) - 1.
    to_grid = torch.tensor([[2 / max(W_q - 1, 1), 0, -1], [0, 2 / max(H_q - 1, 1), -1], [0, 0, 1]],
                           dtype=F_r.dtype, device=F_r.device)
    return dict(
        p_r=torch.cat([p_r, torch.ones_like(p_r[..., :1])], -1).transpose(1, 2).contiguous(),  # (B, 4, N)
        K_grid=to_grid @ K_q,  # (B, 3, 3)
        # |grid| <= bound is tcref.warp's "inside": 0 <= x <= W-1 within INSIDE_TOLERANCE pixels.
        bound=(1 + warp.INSIDE_TOLERANCE * to_grid.diagonal()[:2]).reshape(1, 2, 1),  # (1, 2, 1)
        # (B, C+1, H_q, W_q): one sampling call per iteration; channels-last samples faster on CPUs.
        query=torch.cat([F_q, S_q], 1).contiguous(memory_format=torch.channels_last),
        F_r=F_r.reshape(B, C, N),  # (B, C, N)
        gradient=gradient,  # (B, 2, C, N)
        J_pixel=J_salient.transpose(1, 2).reshape(B, 6, 2 * N),  # (B, 6, 2N) S_r J_pixel^T, x then y
        A=A,  # (B, 21, N) S_r A_u, upper triangles
        symmetric=_SYMMETRIC.to(F_r.device),  # (6, 6) positions among the 21
        metric=step_metric(J_pixel, D_r),  # (B, 6, 6)
        max_step=max_step,
    )


def _step(system, T, gamma):
    """One Gauss-Newton step delta (B, 6) at the pose T (B, 4, 4)."""
    B, C, N = system["F_r"].shape
    p_q = (system["K_grid"] @ T[:, :3]) @ system["p_r"]  # (B, 3, N): grid_sample coordinates times depth
    z = p_q[:, 2:]  # (B, 1, N)
    grid = p_q[:, :2] / z.clamp(min=camera.MIN_DEPTH)  # (B, 2, N), in [-1, 1] inside the query
    inside = grid.abs() <= system["bound"]  # (B, 2, N)
    valid = inside[:, :1] & inside[:, 1:] & (z > camera.MIN_DEPTH)  # (B, 1, N)
    sampled = F.grid_sample(system["query"], grid.transpose(1, 2)[:, None], mode="bilinear",
                            padding_mode="zeros", align_corners=True)[:, :, 0]  # (B, C+1, N)
    residual = sampled[:, :C] - system["F_r"]  # (B, C, N)
    w = sampled[:, C:] * huber_weight(residual, gamma) * valid  # (B, 1, N): w_u / S_r(u)
    H = (system["A"] @ w.transpose(1, 2))[:, system["symmetric"], 0]  # (B, 6, 6) sum of w_u A_u
    # g = sum_u w_u J_u^T r_u = sum_u (S_r J_pixel_u)^T gradient_u^T (w r_u), w = w_u / S_r(u): the
    # C channels meet the gradient once, and J_u is never formed.
    projected = (system["gradient"] * (residual * w)[:, None]).sum(2)  # (B, 2, N)
    g = system["J_pixel"] @ projected.reshape(B, 2 * N, 1)  # (B, 6, 1)
    return limit_step(solve(H, g[..., 0]), system["metric"], system["max_step"])


def align_pyramid(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_init=None, iterations=(16, 12, 8, 4),
                  gamma=GAMMA):
    r"""Coarse-to-fine registration over the feature pyramid (paper §4: 16, 12, 8, 4 iterations).

    Runs :func:`align` on levels ``L-1, ..., 0``, each starting from the last pose of the
    coarser level, with ``K`` from ``tcref.camera.scale_intrinsics`` and ``D_r`` from
    :func:`depth_pyramid`.

    Args:
        F_r, F_q: lists of ``L`` feature maps ``(B, C, H/2^l, W/2^l)``, ``[0]`` finest.
        S_r, S_q: lists of ``L`` saliency maps ``(B, 1, H/2^l, W/2^l)``, or ``None`` for 1.
        D_r: ``(B, 1, H, W)`` reference depth at level 0 (metres, 0 = invalid).
        K_r, K_q: ``(B, 3, 3)`` intrinsics at level 0.
        T_init: ``(B, 4, 4)`` initial ``T_q_r``; ``None`` for the identity.
        iterations: ``L`` iteration counts, **coarsest level first**.
        gamma: Huber threshold, in feature units.

    Returns:
        list of ``sum(iterations)`` poses ``T_q_r`` ``(B, 4, 4)``, coarsest level first.
    """
    levels = len(F_r)
    S_r = [None] * levels if S_r is None else S_r
    S_q = [None] * levels if S_q is None else S_q
    for name, x in (("F_q", F_q), ("S_r", S_r), ("S_q", S_q), ("iterations", iterations)):
        if len(x) != levels:
            raise ValueError(f"{name}: expected {levels} levels like F_r, got {len(x)}")
    depths = depth_pyramid(D_r, levels)
    iterates = []
    for level in reversed(range(levels)):
        if depths[level].shape[-2:] != F_r[level].shape[-2:]:
            raise ValueError(f"F_r[{level}]: expected size {tuple(depths[level].shape[-2:])} "
                             f"(D_r halved {level} times), got {tuple(F_r[level].shape[-2:])}")
        iterates += align(F_r[level], S_r[level], depths[level], camera.scale_intrinsics(K_r, level),
                          F_q[level], S_q[level], camera.scale_intrinsics(K_q, level),
                          T_init=iterates[-1] if iterates else T_init,
                          iterations=iterations[levels - 1 - level], gamma=gamma)
    return iterates


def photometric_error(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r, gamma=GAMMA):
    r"""The cost of Eq. (photometric-error) at a pose, with its residual and weight images.

    :math:`E(T) = \sum_u [u \text{ valid}]\, S_r(u) S_q(u')\, \rho_\gamma(\lVert F_q(u') - F_r(u)\rVert)`,
    computed plainly with ``tcref.warp`` (for plots, tests and the notebooks; the
    solver's iteration is the fused equivalent).

    Args:
        as :func:`align`, with ``T_q_r`` ``(B, 4, 4)`` the pose to evaluate.

    Returns:
        cost: ``(B,)``.
        residual: ``(B, C, H, W)`` :math:`F_q(u') - F_r(u)`, 0 where invalid.
        weight: ``(B, 1, H, W)`` the solver's :math:`w_u` (saliency × Huber weight, 0 where invalid).
    """
    F_q, S_r, S_q, D_r, K_r, K_q, T_q_r = _check_inputs(F_r, S_r, D_r, K_r, F_q, S_q, K_q, T_q_r)
    C = F_r.shape[1]
    uv, valid = warp.warp_coords(D_r, K_r, K_q, T_q_r)  # (B, H, W, 2), (B, 1, H, W)
    sampled = warp.sample(torch.cat([F_q, S_q], 1), uv)  # (B, C+1, H, W)
    residual = torch.where(valid, sampled[:, :C] - F_r, 0.0)  # (B, C, H, W)
    cost, weight = huber(residual, gamma)  # (B, 1, H, W) each
    saliency = torch.where(valid, S_r * sampled[:, C:], 0.0)  # (B, 1, H, W)
    return (saliency * cost).sum((1, 2, 3)), residual, saliency * weight
