"""``python -m tcref real-bench``: the real-image benchmark (``tcref.real_bench``), its table printed and
``results.json`` written. It imports torch only in :func:`main`, so that ``--help`` answers at once."""

from pathlib import Path

from tcref.files import check_output
from tcref.options import check_counts

CHECKPOINTS = ("models/ours.pt",)  # in the bundled data_small/: the 160x96 Ours, found from any folder


def configure_parser(parser):
    parser.add_argument("--middlebury", metavar="FOLDER",
                        help="a Middlebury 2014 scene folder (im0.png, im1.png, disp0.pfm, calib.txt); default: the "
                             "Motorcycle pair scikit-image ships")
    parser.add_argument("--checkpoint", nargs="+", metavar="PATH",
                        help="the networks of Ours (default: the bundled data_small/models/ours.pt); two trained at "
                             "different sizes are each used at the stages nearest their size")
    parser.add_argument("--out", default="real_results.json", help="the results file (default: %(default)s)")
    parser.add_argument("--variants", help="comma-separated subset of the photometric variants "
                        "(default: all: as shot, dim, warm light)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no line per pair")


def main(args):
    import torch

    from tcref import evaluate, floats, middlebury, real_bench
    from tcref.files import bundled_root, write_json

    check_counts(("--threads", args.threads, 1))
    torch.set_num_threads(args.threads)
    check_output(args.out, "--out")
    variants = tuple(real_bench.VARIANTS) if args.variants is None else tuple(args.variants.split(","))
    unknown = [v for v in variants if v not in real_bench.VARIANTS]
    if unknown or not variants:
        raise ValueError(f"--variants: expected a comma-separated subset of {', '.join(real_bench.VARIANTS)}, "
                         f"got {args.variants!r}")
    paths = args.checkpoint or [bundled_root() / path for path in CHECKPOINTS]
    networks = evaluate.load_networks(paths)
    if "ours" not in networks:
        raise ValueError(f"--checkpoint: expected a network trained with --loss full (Ours), got {paths}")
    stereo = middlebury.skimage_motorcycle() if args.middlebury is None else middlebury.read_middlebury(args.middlebury)
    print(floats.describe())
    results = real_bench.run_real_benchmark(stereo, {"ours": networks["ours"]}, variants=variants,
                                            progress=None if args.quiet else print)
    results["checkpoints"] = [Path(p).name for p in paths]
    print(real_bench.format_table(results))
    for variant in variants:
        print(f"\n{variant}:\n" + real_bench.format_table(results, variant))
    write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0
