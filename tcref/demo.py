"""``python -m tcref demo``: the main job, with no arguments.

Relocalizes the bundled test pairs (``data_small/``) with every method of
``tcref.baselines`` and the three bundled checkpoints (``data_small/models/warmstart.pt``,
``ours.pt``, ``ours_vo.pt``), prints the accuracy table, the relative pose error and the relative
saliency of cars and people, and writes ``results.json`` and the plots to
``./demo_out/``, with the ceiling (every direct method started at the true pose). It is ``python -m tcref evaluate`` on the bundled data with a
budget of pairs and triplets (``PAIRS``, ``TRIPLETS``, spread evenly over the test set)
that keeps it under a minute on 2 CPU cores; ``evaluate`` runs them all.
"""

import time
from pathlib import Path

from tcref.files import check_output, dataset_folder
from tcref.options import check_counts

PAIRS = 80  # test pairs the demo evaluates, spread evenly over the 240 (None: all of them)
TRIPLETS = 80  # test triplets for the relative pose error (the same spread: their (r0, q) are the pairs)
THREADS = 1  # torch threads: the tensors are small; on a busy 2-core machine 2 threads ran 5x slower
OUT = "demo_out"  # the folder the demo writes, relative to the working directory (git-ignored)


def configure_parser(parser):
    parser.add_argument("--out", default=OUT, help="folder for results.json and the plots (default: %(default)s)")
    parser.add_argument("--max-pairs", type=int, default=PAIRS, help="test pairs (default: %(default)s)")
    parser.add_argument("--max-triplets", type=int, default=TRIPLETS, help="test triplets (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=THREADS, help="torch CPU threads (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args):
    import torch  # here, not above: --help needs neither torch nor the solver

    from tcref import evaluate, floats, report
    from tcref.baselines import label

    start = time.perf_counter()
    report.use_file_backend()
    check_counts(("--threads", args.threads, 1), ("--max-pairs", args.max_pairs, 1),
                 ("--max-triplets", args.max_triplets, 0))
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    root = dataset_folder()  # the bundled one, from any folder
    check_output(args.out, "--out", folder=True)
    networks = evaluate.load_networks([root / "models" / name for name in ("warmstart.pt", "ours.pt", "ours_vo.pt")])
    print(f"tcref demo: {args.max_pairs or 'all'} of the bundled test pairs. Each is a query image to place against "
          f"a reference image\nof the map; every method starts from no motion (the identity).")
    print(floats.describe())
    print("  (where a failed alignment ends depends on these; the success rates move at most by a borderline pair)")
    results = evaluate.run_benchmark(root, networks, max_pairs=args.max_pairs, max_triplets=args.max_triplets,
                                     progress=not args.quiet)
    print(f"\nRelocalization of {results['pairs']} of the {results['test_pairs']} test pairs of {root} "
          f"(python -m tcref evaluate runs them all), from the identity:")
    print(report.format_table(results))
    print(report.TABLE_LEGEND)
    print(f"\nPairs with a night frame ({results['night']['identity']['n']}):")
    print(report.format_table(results, "night"))
    gave_up = report.identity_on_night(results)
    if gave_up:
        print(f"({', '.join(map(label, gave_up))}: no night pair with enough matches, so the identity's answers)")
    print("\nThe ceiling: the direct methods started at the true pose, which they have only to keep:")
    print(report.format_ceiling(results))
    failures = {m: n for m, n in results["failures"].items() if n}
    if failures:
        print(f"\nPnP gave up (too few matches) and answered the identity on: "
              + ", ".join(f"{label(m)} {n}" for m, n in failures.items()) + f" of the {results['pairs']} pairs")
    if results["triplets"]:
        rpe = results["relative_pose_error"]["methods"]
        print(f"\nRelative pose error over {results['triplets']} test triplets, no ground truth needed: a query "
              "registered against two\nreferences r0, r1 of known relative pose should close the loop r0 -> q -> r1 "
              "-> r0. The median length of\nthe loop's translation (lower is better; the identity's is the "
              "references' own distance):")
        for m, v in rpe.items():
            print(f"  {label(m):<17}{v['median_m']:.3f} m")
    saliency = results.get("relative_saliency", {})
    if any(name in saliency for name in ("car", "person")):
        print(f"\nRelative saliency weight of {label(results['relative_saliency_method'])}: a class's share of the "
              f"saliency over its share of the\npixels; 1: weighted as the average pixel, below 1: trusted less. "
              f"Levels 0 (finest) to 3:")
    for name, plural in (("car", "cars"), ("person", "people")):
        if name in saliency:
            print(f"  {plural:<8}" + ", ".join(f"{v:.2f}" for v in saliency[name]))
    paths = report.write_outputs(results, args.out)
    print(f"\nwrote {len(paths)} files to {Path(args.out)}/ in {time.perf_counter() - start:.0f} s:")
    for path in paths:
        print(f"  {path.name:<38}{report.FILES.get(path.stem, '')}")
    return 0
