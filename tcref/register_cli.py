"""``python -m tcref register``: a user's own RGB-D pair from image files, from any folder.

Reads a reference RGB image, its depth (a 16-bit PNG in units of ``1 / --depth-scale`` metres, or a
``.npy`` array of metres; 0, NaN and inf invalid) and a query RGB image of any size, runs
``tcref.registration.register``, prints ``T_q_r`` (4×4, and as translation + axis-angle) with the confidence
and what it means, and writes a figure: the query warped into the reference before (the identity) and after
(the answer), and the residual of each. It imports torch only in :func:`main`, so ``--help`` answers at once.
"""

from pathlib import Path

from tcref.files import check_output, read_rgb
from tcref.options import check_counts

DEPTH_SCALE = 1000.0  # units per metre of a 16-bit depth PNG: millimetres (TUM RGB-D: 5000)
FIGURE = "register.png"  # the figure's default name, in the working directory


def configure_parser(parser):
    parser.add_argument("reference", help="the reference RGB image (any format OpenCV reads)")
    parser.add_argument("depth", help="the reference depth: a 16-bit PNG (see --depth-scale) or a .npy of metres")
    parser.add_argument("query", help="the query RGB image (any size)")
    parser.add_argument("--K", required=True, metavar="FX,FY,CX,CY",
                        help="the reference camera's intrinsics in pixels (pixel centres at integers)")
    parser.add_argument("--K-query", metavar="FX,FY,CX,CY", help="the query camera's, where it differs (default: --K)")
    parser.add_argument("--depth-scale", type=float, default=DEPTH_SCALE,
                        help="a depth PNG's units per metre (default: %(default)g, millimetres; TUM RGB-D: 5000)")
    parser.add_argument("--method", default="sift_ours", choices=("sift_ours", "ours", "sift_pnp"),
                        help="sift_ours: SIFT + PnP and the learned direct method with the cascade over input "
                             "sizes, the better end kept (default, the best measured); ours: the direct method "
                             "alone; sift_pnp: the keypoints alone")
    parser.add_argument("--checkpoint", nargs="+", metavar="PATH",
                        help="networks for the cascade, each used at the stages nearest the size it was trained "
                             "at (default: the bundled data_small/models/ours.pt and scale2/ours_320x192_long.pt)")
    parser.add_argument("--max-stages", type=int, metavar="N",
                        help="at most N stages of the cascade, the smallest: faster, the answer from a smaller image "
                             "(default: up to the input's size)")
    parser.add_argument("--out", default=FIGURE, help="the figure to write (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: %(default)s)")


def parse_intrinsics(text, option):
    """``"525,525,319.5,239.5"`` -> the ``(3, 3)`` numpy ``K`` (``--K``, ``--K-query``)."""
    import numpy as np

    try:
        fx, fy, cx, cy = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{option}: expected FX,FY,CX,CY in pixels, e.g. 525,525,319.5,239.5; got {text!r}") from None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise ValueError(f"{option}: expected finite intrinsics with FX, FY > 0, got {text!r}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_depth(path, scale):
    """A depth file as ``(H, W)`` float64 metres: a 16-bit PNG divided by ``scale``, or a ``.npy`` of metres."""
    import cv2
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth {path}: no such file")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--depth-scale: expected a positive number of units per metre, got {scale}")
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except ValueError as error:
            raise ValueError(f"depth {path}: not a numpy array file ({error})") from None
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth {path}: expected an (H, W) float array of metres, got {depth.dtype} "
                             f"of shape {depth.shape}")
        return depth.astype(np.float64)
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
        what = "unreadable" if depth is None else f"{depth.dtype} with {1 if depth.ndim == 2 else depth.shape[2]} channels"
        raise ValueError(f"depth {path}: {what}; expected a one-channel 16-bit PNG (or a .npy of metres)")
    return depth.astype(np.float64) / scale


def write_figure(path, rgb_r, depth_r, K_r, rgb_q, K_q, T_q_r, title):
    """The query warped into the reference at the identity and at ``T_q_r``, and the residual of each (a PNG)."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tcref.registration import warped_query

    before, residual_before = warped_query(rgb_r, depth_r, K_r, rgb_q, K_q, np.eye(4))
    after, residual_after = warped_query(rgb_r, depth_r, K_r, rgb_q, K_q, T_q_r)
    top = max(np.nanpercentile(residual_before, 99), 1e-3)
    figure, axes = plt.subplots(2, 3, figsize=(13, 6.4), constrained_layout=True)
    residual_colours = plt.get_cmap("magma").with_extremes(bad="#3a7bd5")  # invalid: blue
    panels = [(rgb_r / 255, "reference"), (before, "query warped into the reference, identity (before)"),
              (after, "query warped into the reference, answer (after)"),
              (rgb_q / 255, "query"), (residual_before, "residual |reference − warped|, before"),
              (residual_after, "residual |reference − warped|, after")]
    for axis, (image, name) in zip(axes.flat, panels):
        if image.ndim == 2:
            shown = axis.imshow(image, cmap=residual_colours, vmin=0, vmax=top)
            figure.colorbar(shown, ax=axis, shrink=0.8, label="mean |RGB difference| (0-1)")
        else:
            axis.imshow(np.where(np.isnan(image), 0.23, image))
        axis.set_title(name, fontsize=9)
        axis.axis("off")
    figure.suptitle(title + "\ninvalid pixels (no depth, or outside the query): dark grey in the images, blue in "
                    "the residuals", fontsize=10)
    figure.savefig(path, dpi=100)
    plt.close(figure)


def describe(result, size, query_size):
    """The printed answer: the stages, ``T_q_r``, translation + axis-angle, and the confidence with its meaning."""
    import numpy as np

    from tcref.se3 import so3_log

    import torch

    lines = []
    registered = result.sizes[-1]
    if tuple(registered) != tuple(size):
        lines.append(f"resized: registered at {registered[1]}x{registered[0]}, the cascade's last stage (multiples of "
                     f"16, as the network needs); the reference is {size[1]}x{size[0]}, the query "
                     f"{query_size[1]}x{query_size[0]}")
    if result.method != "sift_pnp":
        lines.append("cascade over input sizes: " + " -> ".join(f"{w}x{h}" for h, w in result.sizes))
    T = result.T_q_r
    w = so3_log(torch.from_numpy(T[:3, :3])).numpy()
    angle = np.linalg.norm(w)
    axis = w / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
    lines.append("T_q_r (maps reference-camera points into the query camera; metres):")
    lines += ["  " + " ".join(f"{x:10.5f}" for x in row) for row in T]
    lines.append(f"translation {np.array2string(T[:3, 3], precision=4)} m ({np.linalg.norm(T[:3, 3]):.4f} m), "
                 f"rotation {np.degrees(angle):.3f} deg about {np.array2string(axis, precision=3)}")
    if result.method == "sift_pnp":
        lines.append(f"SIFT + PnP: {result.inliers} RANSAC inliers" + (" (it gave up: the identity)"
                                                                       if result.inliers == 0 else ""))
    else:
        lines.append(f"kept: the run from {'the keypoints (SIFT + PnP)' if result.start == 'keypoints' else 'the identity'}"
                     + (f"; SIFT + PnP had {result.inliers} inliers" if result.method == "sift_ours" else ""))
        lines.append(f"confidence: cost per valid pixel {result.cost:.4f} (lower = the warped query matches the "
                     f"reference better), {result.valid:.1%} of the reference pixels land in the query. On the "
                     "validation town this cost told the pairs within 0.25 m from the rest better than the other "
                     "scores; compare it between answers for one scene, not across scenes.")
    return "\n".join(lines)


def main(args):
    import torch

    from tcref import registration as register

    check_counts(("--threads", args.threads, 1), ("--max-stages", args.max_stages, 1))
    torch.set_num_threads(args.threads)
    check_output(args.out, "--out")
    rgb_r, rgb_q = read_rgb(args.reference, "reference"), read_rgb(args.query, "query")
    depth_r = read_depth(args.depth, args.depth_scale)
    if depth_r.shape != rgb_r.shape[:2]:
        raise ValueError(f"depth {args.depth}: {depth_r.shape[1]}x{depth_r.shape[0]} pixels, expected the "
                         f"reference image's {rgb_r.shape[1]}x{rgb_r.shape[0]}")
    K_r = parse_intrinsics(args.K, "--K")
    K_q = K_r if args.K_query is None else parse_intrinsics(args.K_query, "--K-query")
    networks = None if args.method == "sift_pnp" or args.checkpoint is None else register.load_networks(args.checkpoint)
    result = register.register(rgb_r, depth_r, K_r, rgb_q, K_q, method=args.method, networks=networks,
                               max_stages=args.max_stages)
    print(describe(result, rgb_r.shape[:2], rgb_q.shape[:2]))
    title = f"{args.method}: {Path(args.query).name} against {Path(args.reference).name}"
    write_figure(args.out, rgb_r, depth_r, K_r, rgb_q, K_q, result.T_q_r, title)
    print(f"wrote {args.out}")
    return 0
