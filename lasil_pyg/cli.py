"""``lasil-pyg`` console script: one sub-command per stage of the pipeline.

Each sub-command lives in its own module, which defines ``add_arguments(parser)`` and
``run(args) -> int``; this file only dispatches (imports are lazy so ``--help`` is fast).
``fit``, ``validate``, ``test`` go to LightningCLI (:mod:`lasil_pyg.train_cli`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("lasil_pyg.synth.cli", "generate a synthetic pNEUMA-format dataset with SUMO"),
    "prepare": ("lasil_pyg.data.prepare", "raw pNEUMA CSVs -> matched, prepared cache"),
    "simulate": ("lasil_pyg.sim.cli", "closed-loop rollout of a policy on a prepared period"),
    "evaluate": ("lasil_pyg.evaluate", "short/long-term realism metrics of a checkpoint"),
    "baseline": ("lasil_pyg.baselines.cli", "calibrate, run and evaluate the SUMO/IDM baseline"),
    "whatif": ("lasil_pyg.whatif", "road-change experiment: density/speed change maps"),
    "demo": ("lasil_pyg.demo", "synthetic town end to end: synth, prepare, train, evaluate"),
    "stats": ("lasil_pyg.stats", "realism table of raw pNEUMA folders: speeds, stops, jerk"),
}
LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")
USER_ERRORS = (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
               PermissionError, ValueError, KeyError)
"""Errors that report bad input (arguments, files, caches, checkpoints; the package raises
these with a message naming the file / field): printed as one line, exit status 2.
``--debug`` (anywhere on the command line) or ``LASIL_PYG_TRACEBACK=1`` shows the traceback."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lasil-pyg", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of input errors (anywhere on the line)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    for name in LIGHTNING_COMMANDS:
        sub.add_parser(name, help=f"LightningCLI {name} (see `lasil-pyg {name} --help`)",
                       add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("WANDB_MODE", "offline")  # no network here; `wandb sync` later
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if debug:
        argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help") or (
            argv[0] not in COMMANDS and argv[0] not in LIGHTNING_COMMANDS):
        _parser().print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    name, rest = argv[0], argv[1:]
    if name in LIGHTNING_COMMANDS:
        from lasil_pyg.train_cli import main as lightning_main

        saved = os.environ.get("LASIL_PYG_TRACEBACK")
        if debug:  # train_cli's own switch for its one-line errors
            os.environ["LASIL_PYG_TRACEBACK"] = "1"
        try:
            return lightning_main([name, *rest])
        finally:
            if debug and saved is None:
                os.environ.pop("LASIL_PYG_TRACEBACK", None)
    from lasil_pyg.validation import OneLineArgumentParser

    module = importlib.import_module(COMMANDS[name][0])
    # arguments are validated by their argparse types (lasil_pyg.validation): one line, exit 2
    parser = OneLineArgumentParser(prog=f"lasil-pyg {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except USER_ERRORS as err:
        if debug or os.environ.get("LASIL_PYG_TRACEBACK"):
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"lasil-pyg {name}: error: {msg} (--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
