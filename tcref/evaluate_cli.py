"""The command line of the benchmark, ``python -m tcref evaluate``: its options, checked before any work,
then :func:`tcref.evaluate.run_benchmark`, the table printed and ``results.json`` and the plots written
(:func:`tcref.report.write_outputs`). It imports torch only in :func:`main`, so that ``--help`` answers at once."""

import sys
from pathlib import Path

from tcref.files import bundled_root, check_output, dataset_folder
from tcref.options import check_counts

METHODS = ("identity", "orb_pnp", "sift_pnp", "intensity", "handcrafted", "warmstart", "ours_vo", "ours",
           "sift_ours")  # baselines.NAMES
ITERATIONS = (16, 12, 8, 4)  # tcref.baselines.ITERATIONS, the paper's, coarsest level first
DEFAULT_CHECKPOINTS = ("warmstart.pt", "ours.pt", "ours_vo.pt")  # in the bundled dataset's models/


def configure_parser(parser):
    parser.add_argument("--data", help="dataset folder (default: the bundled data_small/, found from any folder); "
                        "also a town made with python -m tcref make-data --seed N --out DIR")
    parser.add_argument("--checkpoint", nargs="*", metavar="PATH",
                        help="trained networks (default: the bundled data_small/models/" + ", ".join(DEFAULT_CHECKPOINTS)
                             + "); give the flag alone for the classical methods only")
    parser.add_argument("--out", help="folder for results.json and the plots (default: DATA/results)")
    parser.add_argument("--methods", help="comma-separated subset of " + ",".join(METHODS) + " (default: every "
                        "one that can run: the classical ones, each network given by --checkpoint, and SIFT + Ours "
                        "with Ours)")
    parser.add_argument("--max-pairs", type=int, help="evaluate this many test pairs, evenly spread (default: all)")
    parser.add_argument("--max-triplets", type=int,
                        help="test triplets for the relative pose error (default: all; 0: none)")
    parser.add_argument("--batch-size", type=int, default=16, help="pairs per batch (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: %(default)s; the "
                        "tensors are small, and more threads ran slower on a busy 2-core machine)")
    parser.add_argument("--iterations", default=",".join(map(str, ITERATIONS)),
                        help="Gauss-Newton iterations per level of the direct methods, coarsest first (default: "
                             "%(default)s, the paper's)")
    parser.add_argument("--guard", action="store_true",
                        help="run the direct methods' pyramid with its guard (a level's result kept only where it "
                             "does not raise the next finer level's cost per valid pixel; tcref.guard)")
    parser.add_argument("--multistart", action="store_true",
                        help="start the direct methods from the 9 poses of tcref.starts.START_GRID (the identity "
                             "and offsets across and along the road) and keep the end of lowest cost per valid "
                             "pixel; with --guard, as measured")
    parser.add_argument("--cascade", action="store_true",
                        help="run the direct methods through the cascade over input sizes: the pair resized to "
                             "the size their network was trained at, then twice that, up to the data's size, each "
                             "stage from the pose of the one before (tcref.cascade); give two checkpoints of one "
                             "kind trained at different sizes to use each at the stages nearest its size")
    parser.add_argument("--cascade-iterations", metavar="COUNTS",
                        help="with --cascade: the iterations per level of its stages after the first, coarsest "
                             "first (default: --iterations)")
    parser.add_argument("--fallback", nargs="+", default=[], metavar="METHOD:SCORE:THRESHOLD",
                        help="also report METHOD answering the identity where its confidence SCORE (cost, valid, "
                             "levels; inliers for PnP) is below THRESHOLD, e.g. ours:cost:-0.05")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_iterations(text, option="--iterations"):
    """``"0,12,8,4"`` -> ``(0, 12, 8, 4)`` (``--iterations``: counts per level, coarsest first)."""
    try:
        iterations = tuple(int(x) for x in text.split(","))
    except ValueError:
        iterations = ()
    if len(iterations) != len(ITERATIONS) or min(iterations) < 0 or not any(iterations):
        raise ValueError(f"{option}: expected {len(ITERATIONS)} counts >= 0, coarsest level first, "
                         f"not all 0, e.g. 16,12,8,4; got {text!r}")
    return iterations


def parse_methods(text):
    """``"ours,sift_pnp"`` -> ``["ours", "sift_pnp"]`` (``--methods``); ``None`` (left out) -> ``None``, every method."""
    if text is None:
        return None
    unknown = [m for m in text.split(",") if m not in METHODS]
    if unknown:
        raise ValueError(f"--methods: expected a comma-separated subset of {','.join(METHODS)}; got {text!r}, "
                         f"where {unknown[0]!r} is not one of them")
    return text.split(",")


def parse_fallback(texts):
    """``["ours:cost:-0.05"]`` -> ``{"ours": ("cost", -0.05)}`` (``--fallback``)."""
    fallback = {}
    for text in texts:
        try:
            method, score, threshold = text.split(":")
            fallback[method] = (score, float(threshold))
        except ValueError:
            raise ValueError(f"--fallback: expected METHOD:SCORE:THRESHOLD, e.g. ours:cost:-0.05, got {text!r}") from None
    return fallback


def main(args):
    import torch

    from tcref import evaluate, floats, report

    report.use_file_backend()
    check_counts(("--threads", args.threads, 1), ("--max-pairs", args.max_pairs, 1),
                 ("--max-triplets", args.max_triplets, 0), ("--batch-size", args.batch_size, 1))
    torch.set_num_threads(args.threads)
    data = dataset_folder(args.data, "--data")
    out = Path(args.out or data / "results")
    check_output(out, "--out", folder=True)
    iterations, fallback = parse_iterations(args.iterations), parse_fallback(args.fallback)
    cascade_iterations = None if args.cascade_iterations is None else parse_iterations(args.cascade_iterations,
                                                                                       "--cascade-iterations")
    methods = parse_methods(args.methods)
    checkpoints = args.checkpoint
    if checkpoints is None:  # the bundled networks, from any folder
        checkpoints = [bundled_root() / "models" / name for name in DEFAULT_CHECKPOINTS]
    networks = evaluate.load_networks(checkpoints)
    if not args.cascade:
        for warning in evaluate.size_warnings(data, networks):
            print(warning, file=sys.stderr)
    print(floats.describe())
    results = evaluate.run_benchmark(data, networks, methods, args.max_pairs, args.max_triplets, args.batch_size,
                                     progress=not args.quiet, fallback=fallback, iterations=iterations,
                                     guard=args.guard, multistart=args.multistart, cascade=args.cascade,
                                     cascade_iterations=cascade_iterations)
    print(report.format_table(results))
    if results["ceiling"]:
        print(report.format_ceiling(results))
    paths = report.write_outputs(results, out)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
