"""``python -m tcref make-data``: render the bundled dataset (``data_small/``) from a seed.

    python -m tcref make-data                               # data_small/ from seed 0 (refuses to overwrite)
    python -m tcref make-data --out data_small --force      # rebuild it in place (keeps models/, any other file)
    python -m tcref make-data --size tiny --out /tmp/tiny   # a few frames, for tests
    python -m tcref make-data --seed 3 --scale 2 --out val_town_x2   # 320x192 images (not bundled)
    python -m tcref make-data --seed 3 --scale 4 --only test --out val_pairs_x4   # the test pairs alone, 640x384

The same seed gives byte-identical files (on one machine and library versions), with any
number of ``--workers``.
"""

import time

from tcref.files import check_output
from tcref.synth import writer


def configure_parser(parser):
    """Add make-data's options to ``parser`` (an ``argparse.ArgumentParser``)."""
    parser.add_argument("--seed", type=int, default=0, help="seed of the dataset (default 0)")
    parser.add_argument("--out", default="data_small", help="folder to write (default data_small)")
    parser.add_argument("--force", action="store_true",
                        help="write into --out if it is not empty: replace the files and folders make-data writes, "
                             "keep every other one (models/, your own)")
    parser.add_argument("--size", choices=sorted(writer.SIZES), default="bundled",
                        help="bundled: data_small as shipped; tiny: a few frames, for tests (default bundled)")
    parser.add_argument("--scale", type=int, default=1,
                        help="images of SCALE x 160x96, the same town and drives (default 1, the bundled data; "
                             "2: 320x192, whose pyramid's coarsest level is 40x24)")
    parser.add_argument("--only", choices=("train", "test"),
                        help="render one split: test gives the test pairs (a validation town) at a third of the "
                             "frames, with the same files as the whole dataset's (default: both)")
    parser.add_argument("--workers", type=int, default=2, help="rendering processes (default 2)")


def main(args):
    """Generate the dataset; returns the exit status."""
    start = time.perf_counter()
    check_output(args.out, "--out", folder=True)
    manifest = writer.generate(args.out, seed=args.seed, size=args.size, workers=args.workers, force=args.force,
                               scale=args.scale, only=args.only)
    stats = manifest["statistics"]
    print(f"wrote {stats['frames']} frames, {stats['train_triplets']['count']} train triplets, "
          f"{stats['test_triplets']['count']} test triplets and {stats['test_pairs']['count']} test pairs "
          f"to {args.out} in {time.perf_counter() - start:.0f} s")
    return 0


def interrupted(args):
    """What Ctrl-C leaves (``python -m tcref``'s one line): nothing, the frames rendered so far are removed."""
    return (f"nothing was written to {args.out} (the frames rendered so far, in a temporary folder beside it, were "
            f"removed); run the same command again")
