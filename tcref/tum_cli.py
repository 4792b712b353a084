"""``python -m tcref tum import`` / ``tum export``: TUM RGB-D sequences to a tcref dataset and back (:mod:`tcref.tum`).

    python -m tcref tum import --train SEQ [SEQ ...] --test SEQ [SEQ ...] --K fr1 --out DIR
    python -m tcref tum export data_small --split test --out DIR
"""

import time

from tcref.tum import (DEPTH_SCALE, FRAME_ANGLE, FRAME_SPACING, PER_FRAME, PRESETS, SAMPLING, TOLERANCE,
                       export_dataset, import_sequences, parse_intrinsics)


def configure_parser(parser):
    """Add ``tum import`` and ``tum export`` to ``parser`` (an ``argparse.ArgumentParser``)."""
    sub = parser.add_subparsers(dest="tum_command", metavar="{import,export}", required=True)
    read = sub.add_parser("import", help="TUM RGB-D sequences -> a tcref dataset (--train and/or --test)",
                          description="TUM RGB-D sequences -> a tcref dataset for evaluate --data and train --data")
    read.add_argument("--train", nargs="+", default=[], metavar="SEQ", help="sequence folders of the training split")
    read.add_argument("--test", nargs="+", default=[], metavar="SEQ", help="sequence folders of the test split")
    read.add_argument("--K", required=True, help=f"fx,fy,cx,cy in pixels, or one of {', '.join(PRESETS)}")
    read.add_argument("--out", required=True, help="the dataset folder to write (must not exist or be empty)")
    read.add_argument("--seed", type=int, default=0, help="seed of the triplet sampler (default 0)")
    for option, default, text in (
            ("--depth-scale", DEPTH_SCALE, "depth PNG units per metre"), ("--tolerance", TOLERANCE,
            "s between associated timestamps"), ("--frame-spacing", FRAME_SPACING, "m moved between kept frames"),
            ("--frame-angle", FRAME_ANGLE, "deg turned between kept frames (either one keeps a frame)"),
            ("--max-distance", SAMPLING["max_distance"], "m between the cameras of r0 and q"),
            ("--max-angle", SAMPLING["max_angle"], "deg between the cameras of r0 and q"),
            ("--baseline-scale", SAMPLING["baseline_scale"], "m, lambda of q's weight exp(-baseline / lambda)"),
            ("--min-time-gap", SAMPLING["min_time_gap"], "s between r0 and a q of its own sequence")):
        read.add_argument(option, type=float, default=default, help=f"{text} (default {default:g})")
    for split in PER_FRAME:
        read.add_argument(f"--{split}-per-frame", type=int, default=PER_FRAME[split],
                          help=f"{split} triplets drawn per r0 (default {PER_FRAME[split]})")
    write = sub.add_parser("export", help="a tcref dataset -> one TUM RGB-D sequence per traversal",
                           description="a tcref dataset -> one TUM RGB-D sequence per traversal")
    write.add_argument("data", help="the tcref dataset folder (manifest.json inside), e.g. data_small")
    write.add_argument("--out", required=True, help="the folder to write (must not exist or be empty)")
    write.add_argument("--depth-scale", type=float, default=DEPTH_SCALE,
                       help="depth PNG units per metre (default 5000)")
    write.add_argument("--split", choices=("train", "test"), help="the traversals of this split only (default: all)")


def main(args):
    """Run ``tum import`` or ``tum export``; returns the exit status."""
    start = time.perf_counter()
    if args.tum_command == "export":
        done = export_dataset(args.data, args.out, args.depth_scale, args.split)
        K = ",".join(f"{v:.7g}" for v in done["K"][[0, 1, 0, 1], [0, 1, 2, 2]])
        print(f"wrote {done['frames']} frames to {args.out} in {time.perf_counter() - start:.1f} s "
              f"({100 * done['dropped_depth']:.1f}% of the depths beyond {65535 / args.depth_scale:.3f} m "
              f"stored as 0); import with --K {K} --depth-scale {args.depth_scale:g}")
        return 0
    sampling = {k: getattr(args, k) for k in ("max_distance", "max_angle", "baseline_scale", "min_time_gap")}
    manifest = import_sequences(args.train, args.test, args.out, parse_intrinsics(args.K), args.depth_scale,
                                args.tolerance, args.frame_spacing, args.frame_angle, sampling,
                                {"train": args.train_per_frame, "test": args.test_per_frame}, args.seed)
    stats = manifest["statistics"]
    print(f"wrote {stats['frames']} frames of {sum(manifest['source']['associated_frames'].values())} associated, "
          f"{stats['train_triplets']['count']} train triplets, {stats['test_triplets']['count']} test triplets and "
          f"{stats['test_pairs']['count']} test pairs to {args.out} in {time.perf_counter() - start:.1f} s")
    if any(stats[f"{split}_triplets"]["count"] == 0 for split, given in (("train", args.train), ("test", args.test))
           if given):
        print("a split has no triplets: no frame of another sequence (or of its own, --min-time-gap away) lies within "
              "--max-distance and --max-angle of any r0; give a second sequence of the place, or wider limits")
    return 0
