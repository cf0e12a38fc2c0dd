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


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lasil-pyg", description=__doc__.splitlines()[0])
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
    if not argv or argv[0] in ("-h", "--help") or (
            argv[0] not in COMMANDS and argv[0] not in LIGHTNING_COMMANDS):
        _parser().print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    name, rest = argv[0], argv[1:]
    if name in LIGHTNING_COMMANDS:
        from lasil_pyg.train_cli import main as lightning_main

        return lightning_main([name, *rest])
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"lasil-pyg {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
