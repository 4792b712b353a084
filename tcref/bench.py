r"""``python -m tcref bench``: how fast a registration runs, as JSON.

Each measurement is a function ``(args) -> dict`` here, listed in ``tcref.bench_cli.MEASUREMENTS``
(the command line, which imports this module only when it runs); its ``main`` runs them in order,
prints each result and writes all of them to ``--out`` (atomically). Adding a measurement is
writing one such function and listing it.

- ``registration``: median milliseconds per registration of :func:`tcref.align.align_pyramid`
  (160×96, 16/12/8/4 iterations) for B = 1 and 8, C = 1 and 16, 1 and 2 threads, with
  ``backend="compiled"`` next to ``backend="reference"`` (the plain iteration of
  ``tcref.align``), timed in the same run (interleaved), and their ratio.
- ``registration_backward``: median milliseconds of a forward + backward pass of one
  pyramid registration with respect to all features and saliency (the training cost).
- ``guard_and_starts``: ms per registration of ``align_pyramid`` plain, with its guard,
  :func:`tcref.starts.align_from_starts` from the 9 starts of ``tcref.starts.START_GRID`` with the
  guard, SIFT + PnP, and SIFT + Ours (SIFT + PnP, then ``tcref.baselines.keypoints_and_direct``)
  (B = 8, C = 16), interleaved, and their ratios to the plain pyramid.
- ``iterations``: ms per registration of the plain pyramid (B = 8, C = 16) at 160×96 and 320×192 with
  16/12/8/4 iterations and at 320×192 with 128/96/64/32 (the schedule chosen there), interleaved, and
  their ratios to the first.
- ``register``: ``tcref.register`` on one 640×480 pair (SIFT + Ours through the cascade over input sizes, also
  with its two smallest stages alone, and Ours alone), each of its parts, and one plain registration at that size, interleaved (:func:`measure_register`).
- ``training``: training triplets/s (:func:`training_throughput`), full and VO loss, next to
  the same step with the solver's ``backend="reference"``, and their ratio.

The inputs are :func:`analytic_scene`, a pair that is exactly consistent under the
warp, so the timed work is that of a converging registration.
"""

import statistics
import time

import torch
import torch.nn.functional as F
from torch.utils.data import default_collate

from tcref import align, se3, warp
from tcref.starts import START_GRID, align_from_starts
from tcref.guard import cost_guard

FAR = 1e6  # metres: the depth at which exact_reference draws pixels without depth


def analytic_scene(batch=1, channels=1, height=96, width=160, T_q_r=None, dtype=torch.float64, seed=0):
    r"""A query texture, a box-shaped room, and the reference that the warp makes of them.

    The query features are multi-scale noise in [0, 1] (bicubic value noise, five
    octaves from 2 to 32 pixels, as much fine detail as coarse). The reference camera
    looks along a corridor 6 m wide with a floor 1.5 m below it and an end wall at 14 m;
    :math:`D_r` is that depth. The reference features are **defined** by the warp
    (:func:`exact_reference`, with the texture extending past the query), so ``T_q_r`` is
    an exact, zero-cost minimum of Eq. (photometric-error).

    Args:
        batch, channels, height, width: sizes.
        T_q_r: ``(batch, 4, 4)`` true pose; ``None`` for random ones (0.2 m, 2° scale).
        dtype: float32 or float64.
        seed: for the textures and the random poses.

    Returns:
        dict with ``F_r``, ``D_r``, ``K`` (``(batch, 3, 3)``, both cameras), ``F_q``,
        ``T_q_r``.
    """
    generator = torch.Generator().manual_seed(seed)
    margin = width // 2  # the texture extends past the query, so F_r is smooth everywhere
    size = (height + 2 * margin, width + 2 * margin)
    texture = torch.zeros(batch, channels, *size, dtype=torch.float64)
    for octave in range(1, 6):  # cells of 2, 4, 8, 16, 32 pixels, equally strong
        cells = 2 ** octave
        noise = torch.rand(batch, channels, size[0] // cells + 2, size[1] // cells + 2,
                           generator=generator, dtype=torch.float64)
        smooth = F.interpolate(noise, scale_factor=cells, mode="bicubic", align_corners=False)
        texture += smooth[..., :size[0], :size[1]]
    low, high = texture.amin((2, 3), keepdim=True), texture.amax((2, 3), keepdim=True)
    texture = (texture - low) / (high - low)  # (B, C, H + 2m, W + 2m) in [0, 1]

    f = 0.75 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]],
                     dtype=torch.float64).expand(batch, 3, 3).contiguous()
    ray_x = ((torch.arange(width, dtype=torch.float64) - K[0, 0, 2]) / f).expand(height, width)  # x/z of the ray
    ray_y = ((torch.arange(height, dtype=torch.float64) - K[0, 1, 2]) / f)[:, None].expand(height, width)
    depth = torch.full((height, width), 14.0, dtype=torch.float64)  # the end wall, z = 14 m
    for slope, distance in ((-ray_x, 3.0), (ray_x, 3.0), (ray_y, 1.5)):  # walls at x = -3, +3 m; floor y = 1.5 m
        depth = torch.where(slope > 0, torch.minimum(depth, distance / slope), depth)
    depth = depth.expand(batch, 1, height, width)  # (B, 1, H, W)

    if T_q_r is None:
        xi = torch.randn(batch, 6, generator=generator, dtype=torch.float64)
        T_q_r = se3.exp(xi * torch.tensor([0.2, 0.2, 0.2, 0.035, 0.035, 0.035], dtype=torch.float64))
    T_q_r = T_q_r.to(torch.float64)
    F_r, D_r = exact_reference(texture, depth, K, K, T_q_r, margin)
    F_q = texture[..., margin:margin + height, margin:margin + width]  # (B, C, H, W)
    scene = dict(F_r=F_r, D_r=D_r, K=K, F_q=F_q, T_q_r=T_q_r)
    return {name: x.to(dtype) for name, x in scene.items()}


def exact_reference(query, D_r, K_r, K_q, T_q_r, margin=0):
    r"""The reference that a query and a depth map imply: :math:`F_r(u) = F_q(u')`, exactly (bilinear).

    Pixels whose :math:`u'` leaves the query get depth 0 (invalid). So that their
    features are still a plausible image (a step to 0 there would put false edges in
    :math:`\nabla F_r` next to valid pixels, and in every coarser level), ``query`` may
    extend ``margin`` pixels past the query image on every side: a wider texture, or the
    query padded with ``torch.nn.functional.pad(..., mode="replicate")``; and pixels
    without depth (the sky) are drawn as if infinitely far (``FAR`` metres: they move with
    the rotation only), and stay invalid.

    Args:
        query: ``(B, C, H + 2 margin, W + 2 margin)``.
        D_r: ``(B, 1, H, W)`` reference depth (metres, 0 = invalid).
        K_r, K_q: ``(B, 3, 3)`` intrinsics of the ``H × W`` images.
        T_q_r: ``(B, 4, 4)`` the pose the pair is made with.
        margin: pixels of ``query`` beyond the query image on each side.

    Returns:
        F_r ``(B, C, H, W)`` and the depth ``(B, 1, H, W)``, 0 where it was 0 or ``u'`` leaves the query.
    """
    uv, inside = warp.warp_coords(torch.where(D_r > 0, D_r, FAR), K_r, K_q, T_q_r)  # (B, H, W, 2), (B, 1, H, W)
    return warp.sample(query, uv + margin), D_r * inside


# ---------------------------------------------------------------- measurements

BATCHES = (1, 8)
CHANNELS = (1, 16)


def _pyramid_inputs(batch, channels, requires_grad=False, height=96, width=160):
    """float32 pyramids of :func:`analytic_scene` (160×96 by default), unit saliency, as ``align_pyramid`` args."""
    scene = analytic_scene(batch=batch, channels=channels, height=height, width=width, dtype=torch.float32, seed=1)
    F_r, F_q = align.image_pyramid(scene["F_r"]), align.image_pyramid(scene["F_q"])
    S_r = [torch.ones_like(f[:, :1]) for f in F_r]
    S_q = [torch.ones_like(f[:, :1]) for f in F_q]
    leaves = F_r + S_r + F_q + S_q
    if requires_grad:
        for x in leaves:
            x.requires_grad_(True)
    return (F_r, S_r, scene["D_r"], scene["K"], F_q, S_q, scene["K"]), leaves


def _milliseconds(function):
    start = time.perf_counter()
    function()
    return 1e3 * (time.perf_counter() - start)


def _interleaved(runs, repeats, batch):
    """``{name: median ms per registration}`` of ``runs`` (``{name: function of a batch}``), each warmed up once,
    then timed ``repeats`` times in turn, so that a slow spell of the machine falls on all of them."""
    times = {name: [] for name in runs}
    with torch.no_grad():
        for run in runs.values():  # warm-up
            run()
        for _ in range(repeats):
            for name, run in runs.items():
                times[name].append(_milliseconds(run) / batch)
    return {name: statistics.median(t) for name, t in times.items()}


def measure_guard_and_starts(args):
    """ms per registration (B = 8, C = 16) of the plain pyramid, the guarded one, 9 guarded starts, SIFT + PnP and
    SIFT + Ours, interleaved, at each thread count."""
    return [_guard_and_starts(args, threads) for threads in args.threads]


def _guard_and_starts(args, threads):
    from tcref import baselines  # here: it loads OpenCV

    torch.set_num_threads(threads)
    inputs, _ = _pyramid_inputs(8, 16)
    rgb_r, rgb_q = inputs[0][0][:, :3], inputs[4][0][:, :3]  # three of the feature channels, as an RGB pair
    keypoints = (rgb_r.double(), inputs[2].double(), inputs[3].double(), rgb_q.double(), inputs[6].double())

    def sift_and_ours():
        return baselines.keypoints_and_direct(baselines.sift_pnp(*keypoints)[0], *inputs)

    runs = {"plain": lambda: align.align_pyramid(*inputs),
            "guarded": lambda: align.align_pyramid(*inputs, guard=cost_guard),
            "9_starts_guarded": lambda: align_from_starts(*inputs, START_GRID, guard=cost_guard),
            "sift_pnp": lambda: baselines.sift_pnp(*keypoints), "sift_and_ours": sift_and_ours}
    ms = _interleaved(runs, args.baseline_repeats, 8)
    print(f"guard, starts threads={threads} B=8 C=16: plain {ms['plain']:.2f} ms, guarded {ms['guarded']:.2f} ms "
          f"({ms['guarded'] / ms['plain']:.2f}x), 9 starts guarded {ms['9_starts_guarded']:.2f} ms "
          f"({ms['9_starts_guarded'] / ms['plain']:.1f}x), SIFT + PnP {ms['sift_pnp']:.2f} ms, SIFT + Ours "
          f"{ms['sift_and_ours']:.2f} ms ({ms['sift_and_ours'] / ms['plain']:.1f}x)", flush=True)
    return dict(threads=threads, batch=8, channels=16, **{f"{k}_ms_per_registration": round(v, 3) for k, v in ms.items()},
                guarded_over_plain=round(ms["guarded"] / ms["plain"], 2),
                starts_over_plain=round(ms["9_starts_guarded"] / ms["plain"], 2),
                sift_and_ours_over_plain=round(ms["sift_and_ours"] / ms["plain"], 2))


SCHEDULES = (((160, 96), (16, 12, 8, 4)), ((320, 192), (16, 12, 8, 4)), ((320, 192), (128, 96, 64, 32)),
             ((320, 192), (256, 192, 128, 64)))


def measure_iterations(args):
    """ms per registration (B = 8, C = 16) of the plain pyramid at 160×96 and 320×192 with the paper's 16/12/8/4
    iterations, and at 320×192 with 8× them (128/96/64/32, chosen there on a validation town: ``evaluate
    --iterations``) and 16× (measured there, not adopted), interleaved, at each thread count, and their ratios to
    the first."""
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        runs = {}
        for (width, height), iterations in SCHEDULES:
            inputs, _ = _pyramid_inputs(8, 16, height=height, width=width)
            runs[f"{width}x{height} {','.join(map(str, iterations))}"] = (
                lambda inputs=inputs, iterations=iterations: align.align_pyramid(*inputs, iterations=iterations))
        ms = _interleaved(runs, args.baseline_repeats, 8)
        first = next(iter(ms.values()))
        print(f"iterations    threads={threads} B=8 C=16: " + ", ".join(
            f"{name} {v:.2f} ms ({v / first:.1f}x)" for name, v in ms.items()), flush=True)
        rows.append(dict(threads=threads, batch=8, channels=16,
                         ms_per_registration={k: round(v, 3) for k, v in ms.items()},
                         over_first={k: round(v / first, 2) for k, v in ms.items()}))
    return rows


def measure_register(args):
    """ms of ``tcref.register`` (SIFT + Ours through the cascade, and Ours alone) on one 640×480 pair, one thread,
    beside one plain registration at that size (the network and the pyramid at 640×480) and each part: the
    network at each stage's size, SIFT + PnP, each stage's pyramid; interleaved, with the ratios to the plain one.
    The pair is :func:`analytic_scene`'s texture as RGB (its three first channels), with register's bundled networks."""
    from tcref import baselines, cascade
    from tcref.registration import load_networks, register_tensors

    torch.set_num_threads(1)
    scene = analytic_scene(batch=1, channels=3, height=480, width=640, dtype=torch.float32, seed=1)
    pair = (scene["F_r"], scene["D_r"], scene["K"], scene["F_q"], scene["K"])
    networks = load_networks()
    sizes = cascade.stage_sizes((480, 640), networks[0].image_size)
    runs = {"sift_ours": lambda: register_tensors(*pair, networks, "sift_ours"),
            "ours": lambda: register_tensors(*pair, networks, "ours"),
            "sift_ours_2_stages": lambda: register_tensors(*pair, networks, "sift_ours", max_stages=2),
            "one_registration_640x480": lambda: baselines.cascade_pose("ours", {"ours": networks}, *pair, sizes=sizes[-1:]),
            "sift_pnp": lambda: baselines.sift_pnp(*pair)}
    for height, width in sizes:
        net = baselines.network_at(networks, (height, width))
        r, q = cascade.resize_image(pair[0], (height, width)), cascade.resize_image(pair[3], (height, width))
        F_r, S_r, F_q, S_q = baselines.network_outputs(net, r, q)
        D, K = cascade.resize_depth(pair[1], (height, width)), cascade.resize_intrinsics(pair[2], width / 640, height / 480)
        runs[f"network_{width}x{height}"] = lambda r=r, q=q, net=net: baselines.network_outputs(net, r, q)
        runs[f"pyramid_{width}x{height}"] = lambda inputs=(F_r, S_r, D, K, F_q, S_q, K): align.align_pyramid(*inputs)
    ms = _interleaved(runs, args.baseline_repeats, 1)
    plain = ms["one_registration_640x480"]
    print("register 640x480 threads=1: " + ", ".join(f"{name} {v:.0f} ms ({v / plain:.2f}x)" for name, v in ms.items()),
          flush=True)
    return dict(threads=1, stages=[f"{w}x{h}" for h, w in sizes], ms={k: round(v, 1) for k, v in ms.items()},
                over_one_registration={k: round(v / plain, 2) for k, v in ms.items()})


def measure_registration(args):
    """ms per registration, ``align_pyramid`` with ``backend="compiled"`` vs ``"reference"``, interleaved."""
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch in BATCHES:
            for channels in CHANNELS:
                inputs, _ = _pyramid_inputs(batch, channels)
                compiled, reference = [], []
                with torch.no_grad():
                    for backend in ("compiled", "reference"):  # warm-up
                        align.align_pyramid(*inputs, backend=backend)
                    for repeat in range(args.repeats):
                        compiled.append(_milliseconds(lambda: align.align_pyramid(*inputs, backend="compiled")))
                        if repeat < args.baseline_repeats:
                            reference.append(_milliseconds(lambda: align.align_pyramid(*inputs, backend="reference")))
                ms, ms_reference = statistics.median(compiled) / batch, statistics.median(reference) / batch
                rows.append(dict(threads=threads, batch=batch, channels=channels,
                                 ms_per_registration=round(ms, 3),
                                 reference_ms_per_registration=round(ms_reference, 3),
                                 speedup=round(ms_reference / ms, 2)))
                print(f"registration  threads={threads} B={batch} C={channels:2d}: {ms:7.2f} ms compiled "
                      f"(reference {ms_reference:7.2f} ms, {ms_reference / ms:.1f}x)", flush=True)
    return rows


def measure_registration_backward(args):
    """ms per registration of a forward + backward pass (16 channels), the training cost."""
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch in BATCHES:
            inputs, leaves = _pyramid_inputs(batch, 16, requires_grad=True)

            def forward_backward():
                iterates = align.align_pyramid(*inputs)
                torch.stack(iterates).sum().backward()

            forward_backward()  # warm-up
            forward, total = [], []
            for _ in range(args.repeats):
                forward.append(_milliseconds(lambda: align.align_pyramid(*inputs)))
                total.append(_milliseconds(forward_backward))
            ms_forward, ms_total = statistics.median(forward) / batch, statistics.median(total) / batch
            rows.append(dict(threads=threads, batch=batch, channels=16,
                             forward_ms_per_registration=round(ms_forward, 3),
                             forward_backward_ms_per_registration=round(ms_total, 3)))
            print(f"forward+backward threads={threads} B={batch} C=16: {ms_total:7.2f} ms "
                  f"(forward with autograd {ms_forward:7.2f} ms)", flush=True)
    return rows


def training_throughput(root, loss="full", triplets=4, device="cpu", iterations=(16, 12, 8, 4),
                        backend="auto"):
    """Training speed in triplets per second: forward, three alignments, loss, backward.

    Times one accumulated optimizer step (``tcref.train_step.train_step``) of ``triplets``
    triplets (micro-batches of 1) of the default network on the first training triplets of the
    dataset at ``root``, after one warm-up triplet, with the solver ``backend`` (``tcref.align.align``).
    """
    from tcref.data import TripletDataset
    from tcref.net import FeatureSaliencyNet
    from tcref.train import LAMBDA, LR, to_device
    from tcref.train_step import train_step

    dataset = TripletDataset(root, "train")
    torch.manual_seed(0)
    net = FeatureSaliencyNet().to(device).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=LR)
    batches = [to_device(default_collate([dataset[i % len(dataset)]]), device) for i in range(triplets + 1)]
    synchronize = torch.cuda.synchronize if torch.device(device).type == "cuda" else lambda: None
    train_step(net, optimizer, batches[:1], loss, LAMBDA, iterations, backend=backend)
    synchronize()
    start = time.perf_counter()
    train_step(net, optimizer, batches[1:], loss, LAMBDA, iterations, backend=backend)
    synchronize()
    return triplets / (time.perf_counter() - start)


def measure_training(args):
    """Training triplets/s on the bundled data (network, three alignments, loss, backward) with the
    solver's default backend, next to the same step with ``backend="reference"`` (autograd through
    the plain iteration), measured in the same run, and their ratio (:func:`training_throughput`)."""
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for loss in ("full", "vo"):
            rate = training_throughput(args.data, loss=loss)
            rate_plain = training_throughput(args.data, loss=loss, backend="reference")
            rows.append(dict(threads=threads, loss=loss, triplets_per_second=round(rate, 3),
                             reference_triplets_per_second=round(rate_plain, 3),
                             speedup=round(rate / rate_plain, 2)))
            print(f"training      threads={threads} loss={loss:4s}: {rate:6.2f} triplets/s "
                  f"(reference {rate_plain:6.2f}, {rate / rate_plain:.1f}x)", flush=True)
    return rows
