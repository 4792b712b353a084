"""The command line: ``python -m tcref <command> [--help]``.

Each command has a module that provides ``configure_parser(parser)`` and ``main(args) -> int``:
the module that owns its work, or a ``*_cli`` module beside it where that one imports torch,
so that ``<command> --help`` answers without importing torch or the solver. A mistake in the user's
input (a missing file, a wrong shape, a folder that would be overwritten) ends in one
line naming what is wrong and exit status 2, not a traceback; Ctrl-C ends in one line saying what was
kept and how to go on (the module's ``interrupted(args)``, where it keeps anything) and exit status 130.
"""

import argparse
import importlib
import sys

NOTHING_KEPT = "nothing was written (its files are written when it finishes); run it again"  # on Ctrl-C
COMMANDS = {  # command -> (module, one-line help)
    "demo": ("tcref.demo", "relocalize the bundled test pairs with every method; print the table"),
    "register": ("tcref.register_cli", "register your own RGB-D pair (image files, any size): T_q_r and a figure"),
    "train": ("tcref.train_cli", "train the feature + saliency network (the paper's schedule)"),
    "evaluate": ("tcref.evaluate_cli", "the relocalization benchmark: results.json and plots"),
    "real-bench": ("tcref.real_bench_cli", "every method on a real stereo pair (Middlebury), cut and resized"),
    "bench": ("tcref.bench_cli", "speed: ms per registration, triplets/s of training (JSON)"),
    "make-data": ("tcref.synth.cli", "render the bundled dataset data_small/ from a seed"),
    "tum": ("tcref.tum_cli", "TUM RGB-D sequences to a tcref dataset (import), a tcref dataset to them (export)"),
}


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tcref", description="tcref: transform-consistency relocalization, the reference implementation.")
    sub = parser.add_subparsers(dest="command", metavar="command", required=True)
    chosen = (argv if argv is not None else sys.argv[1:])[:1]
    for name, (module, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if chosen == [name]:  # import only the module of the command being run
            importlib.import_module(module).configure_parser(command_parser)
    args = parser.parse_args(argv)
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return module.main(args)
    except (ValueError, FileNotFoundError, FileExistsError) as error:
        print(f"python -m tcref {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        kept = module.interrupted(args) if hasattr(module, "interrupted") else NOTHING_KEPT
        print(f"python -m tcref {args.command}: interrupted; {kept}", file=sys.stderr)
        return 130  # 128 + SIGINT, as a shell reports it


if __name__ == "__main__":
    sys.exit(main())
