"""The command line of ``python -m tcref bench`` (the measurements are ``tcref.bench``'s).

This module imports neither torch nor the solver, so ``--help`` answers at once; :func:`main`
checks every input and ``--out`` before the first measurement, then imports ``tcref.bench``.
"""

import os
from pathlib import Path

from tcref.files import check_output, dataset_folder, write_json
from tcref.options import check_counts

MEASUREMENTS = {  # name -> its function in tcref.bench, (args) -> JSON-serialisable result; run in this order
    "registration": "measure_registration",
    "registration_backward": "measure_registration_backward",
    "guard_and_starts": "measure_guard_and_starts",
    "iterations": "measure_iterations",
    "register": "measure_register",
    "training": "measure_training",
}


def configure_parser(parser):
    parser.description = ("Speed: ms per registration (compiled next to reference backend), its forward + backward, "
                          "the guard and the starts, the iterations at 320×192, and training triplets/s; printed and "
                          "written as JSON. With the defaults it takes roughly 6 minutes on 2 CPU cores (--only and --repeats "
                          "shorten it).")
    parser.add_argument("--out", type=Path, default=Path("bench.json"), help="JSON file to write (default: %(default)s)")
    parser.add_argument("--only", nargs="+", choices=list(MEASUREMENTS),
                        help="run only these measurements (default: all, in this order)")
    parser.add_argument("--data", type=Path, help="dataset root of the training measurement (default: the bundled "
                        "data_small/, found from any folder)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch.set_num_threads values, each measured (default: 1 2)")
    parser.add_argument("--repeats", type=int, default=15, help="timed runs per configuration, their median "
                        "(default: %(default)s)")
    parser.add_argument("--baseline-repeats", type=int, default=5,
                        help="timed runs of the slower configurations: the reference backend, guard_and_starts and "
                        "iterations (default: %(default)s)")


def main(args):
    check_counts(("--threads", min(args.threads), 1), ("--repeats", args.repeats, 1),
                 ("--baseline-repeats", args.baseline_repeats, 1))
    check_output(args.out, "--out")
    names = args.only or list(MEASUREMENTS)
    if "training" in names:
        args.data = dataset_folder(args.data, "--data")
    import torch  # here, not above: --help and the checks above need neither torch nor the solver

    from tcref import bench

    results = dict(torch=torch.__version__, cpu_count=os.cpu_count(), image_size=[160, 96],
                   iterations=[16, 12, 8, 4], dtype="float32")
    for name in names:
        results[name] = getattr(bench, MEASUREMENTS[name])(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, results, indent=2)
    print(f"wrote {args.out}")
    return 0
