"""``lasil-pyg fit | validate | test``: LightningCLI over LASILModule and PneumaDataModule.

Examples::

    lasil-pyg fit --config configs/demo_lasil.yaml --data.cache_dir data/town_cache
    lasil-pyg fit --config configs/lasil.yaml --trainer.max_steps 2000 --logger csv
    lasil-pyg fit --config configs/lasil.yaml --config configs/no_lqr.yaml  # ablation overlay
    lasil-pyg fit --config configs/demo_lasil.yaml --ckpt_path last        # resume a killed run
    lasil-pyg fit --config configs/demo_bc.yaml --trainer.strategy ddp --trainer.devices 2 \\
        --trainer.accelerator cpu
    lasil-pyg validate --config configs/demo_lasil.yaml \\
        --ckpt_path runs/demo_lasil/checkpoints/last.ckpt

Every value of the YAML is overridable on the command line (``--model.hidden 256``);
``--print_config`` prints the resolved config. Extra top-level options:

- ``--logger {wandb,csv,tensorboard,none}`` (default ``wandb``, offline unless ``WANDB_MODE``
  says otherwise; ``wandb sync runs/<name>/wandb/offline-run-*`` later). Ignored when
  ``--trainer.logger`` is given explicitly.
- ``--run_name`` (default: the stem of the last ``--config`` file, so an ablation overlay
  stacked on its base, ``--config configs/lasil.yaml --config configs/no_lqr.yaml``, runs in
  ``runs/no_lqr/``) and ``--run_root``
  (default ``runs``): everything of a run goes to ``<run_root>/<run_name>/``: the logger's
  files, ``config.yaml`` (the full resolved config), ``checkpoints/`` (``last.ckpt`` and the
  best one), ``figures/``. Because the checkpoint folder does not depend on a logger
  version, ``--ckpt_path last`` finds the killed run's ``last.ckpt``.
- ``fit`` refuses a run folder that already holds a run (checkpoints or ``config.yaml``):
  resume it with ``--ckpt_path last`` or start over with ``--overwrite_run true`` (which
  removes the old ``checkpoints/``, ``config.yaml`` and ``figures/``; logger folders are
  versioned and kept). Otherwise the new ``config.yaml`` would describe a ``last.ckpt`` of
  the older run.
- Checkpoints are loaded with ``weights_only=True`` only (:mod:`lasil_pyg.checkpoints`): a
  file that needs code execution to load is refused, whatever
  ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD`` says.
"""

from __future__ import annotations

import os
import shutil
import sys
import warnings
from pathlib import Path

from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback

LOGGERS = ("wandb", "csv", "tensorboard", "none")


class RunConfigCallback(SaveConfigCallback):
    """Saves ``config.yaml`` to the run directory and hands the resolved config to wandb."""

    def save_config(self, trainer, pl_module, stage: str) -> None:
        for logger in trainer.loggers:
            if type(logger).__name__ == "WandbLogger":
                cfg = self.config.as_dict() if hasattr(self.config, "as_dict") else dict(
                    self.config)
                logger.experiment.config.update({"cli": cfg}, allow_val_change=True)


def make_logger(kind: str, run_dir: Path, run_name: str, project: str = "lasil-pyg"):
    """The run's logger: ``wandb`` (offline by default), ``csv``, ``tensorboard`` or ``none``."""
    if kind not in LOGGERS:
        raise ValueError(f"--logger must be one of {LOGGERS}, got {kind!r}")
    run_dir.mkdir(parents=True, exist_ok=True)
    if kind == "none":
        return False
    if kind == "csv":
        from lightning.pytorch.loggers import CSVLogger

        return CSVLogger(save_dir=str(run_dir), name="csv")
    if kind == "tensorboard":
        from lightning.pytorch.loggers import TensorBoardLogger

        return TensorBoardLogger(save_dir=str(run_dir), name="tensorboard")
    from lightning.pytorch.loggers import WandbLogger

    offline = os.environ.get("WANDB_MODE", "offline") in ("offline", "dryrun", "disabled")
    return WandbLogger(save_dir=str(run_dir), project=project, name=run_name, offline=offline,
                       log_model=False)


def check_checkpoint_matches(ckpt_path: str | Path, model_cfg) -> None:
    """Raise ``ValueError`` when the checkpoint's variant or network shape differs from the
    model config (``model_cfg``: the parsed ``model`` namespace or a dict)."""
    from lasil_pyg.checkpoints import safe_torch_load
    from lasil_pyg.models.lasil_module import _SHAPE_KEYS

    ckpt = safe_torch_load(ckpt_path, map_location="cpu")
    if "lasil_pyg" not in ckpt:
        raise ValueError(f"{ckpt_path}: not a lasil-pyg LASILModule checkpoint")
    stored = ckpt.get("hyper_parameters", {})
    get = model_cfg.get if hasattr(model_cfg, "get") else lambda k: getattr(model_cfg, k, None)
    diff = {k: (stored.get(k), get(k)) for k in _SHAPE_KEYS
            if k in stored and get(k) is not None and stored.get(k) != get(k)}
    if diff:
        lines = ", ".join(f"model.{k}: checkpoint {a!r} vs config {b!r}"
                          for k, (a, b) in diff.items())
        raise ValueError(f"{ckpt_path}: checkpoint does not match the config ({lines}); "
                         "use the config of that run")


RUN_OUTPUTS = ("checkpoints", "config.yaml", "figures")
"""Entries of a run folder that belong to one run (``--overwrite_run`` removes them)."""


def check_run_dir(run_dir: Path, resuming: bool, overwrite: bool) -> None:
    """Refuse to start a fresh ``fit`` in a folder holding an earlier run.

    A folder with checkpoints or a ``config.yaml`` is accepted only when resuming
    (``--ckpt_path``) or with ``overwrite`` (then :data:`RUN_OUTPUTS` are removed first, so
    no checkpoint of the old run is left to be mistaken for the new one).

    Raises:
        FileExistsError: the folder holds an earlier run and neither flag is given.
    """
    ckdir = run_dir / "checkpoints"
    old = sorted(ckdir.glob("*.ckpt")) if ckdir.is_dir() else []
    has_run = bool(old) or (run_dir / "config.yaml").is_file()
    if not has_run or resuming:
        return
    if not overwrite:
        what = f"{len(old)} checkpoint(s) in {ckdir}" if old else f"{run_dir / 'config.yaml'}"
        raise FileExistsError(
            f"run folder {run_dir} already holds a run ({what}); resume it with "
            "--ckpt_path last, start over with --overwrite_run true, or pick another "
            "--run_name")
    for name in RUN_OUTPUTS:
        p = run_dir / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


class LASILCLI(LightningCLI):
    """LightningCLI with a ``--logger`` shortcut and a fixed per-run directory."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--logger", type=str, default="wandb", choices=list(LOGGERS),
                            help="logger when --trainer.logger is not set")
        parser.add_argument("--run_name", type=str | None, default=None,
                            help="run folder name (default: stem of the last --config)")
        parser.add_argument("--run_root", type=str, default="runs",
                            help="parent folder of all runs")
        parser.add_argument("--wandb_project", type=str, default="lasil-pyg")
        parser.add_argument("--overwrite_run", type=bool, default=False,
                            help="fit: start over in a run folder that holds an earlier run "
                                 "(removes its checkpoints/, config.yaml, figures/)")

    def _parse_ckpt_path(self) -> None:
        # LightningCLI replaces the model config by the checkpoint's hyper-parameters; a
        # checkpoint of another variant / shape must be an error, not a silent switch.
        # Every checkpoint is read with weights_only=True (check_checkpoint_matches).
        sub = self.config.get("subcommand")
        if sub:
            ckpt_path = self.config[sub].get("ckpt_path")
            if ckpt_path == "last":  # Lightning resolves it later: check the same file now
                cand = self._run_dir(sub)[0] / "checkpoints" / "last.ckpt"
                ckpt_path = str(cand) if cand.is_file() else None
            if ckpt_path and Path(ckpt_path).is_file():
                check_checkpoint_matches(ckpt_path, self.config[sub].model)
        super()._parse_ckpt_path()

    def before_instantiate_classes(self) -> None:
        if self.subcommand == "fit":
            cfg = self.config[self.subcommand]
            check_run_dir(self._run_dir()[0], resuming=bool(cfg.get("ckpt_path")),
                          overwrite=bool(cfg.get("overwrite_run")))
        super().before_instantiate_classes()

    def _prepare_subcommand_kwargs(self, subcommand: str) -> dict:
        # Trainer.fit/validate/test(ckpt_path=...) load with torch's default otherwise, which
        # TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 turns into full unpickling
        kwargs = super()._prepare_subcommand_kwargs(subcommand)
        if kwargs.get("weights_only") is False:
            raise ValueError("--weights_only false is not supported: lasil-pyg loads "
                             "checkpoints with weights_only=True only")
        if "ckpt_path" in kwargs or "weights_only" in kwargs:
            kwargs["weights_only"] = True
        return kwargs

    def _run_dir(self, subcommand: str | None = None) -> tuple[Path, str]:
        sub = subcommand or getattr(self, "subcommand", None)
        cfg = self.config[sub] if sub else self.config
        name = cfg.get("run_name")
        if not name:
            configs = cfg.get("config") or []
            name = Path(str(configs[-1])).stem if configs else cfg.model.variant
        return Path(cfg.get("run_root") or "runs") / name, name

    def instantiate_trainer(self, **kwargs):
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        run_dir, name = self._run_dir()
        trainer_cfg = self._get(self.config_init, "trainer", default={})
        if trainer_cfg.get("logger") in (None, True):
            kwargs["logger"] = make_logger(cfg.get("logger") or "wandb", run_dir, name,
                                           cfg.get("wandb_project") or "lasil-pyg")
        if trainer_cfg.get("default_root_dir") is None:
            kwargs["default_root_dir"] = str(run_dir)
        trainer = super().instantiate_trainer(**kwargs)
        ckpts = [cb for cb in trainer.callbacks if isinstance(cb, ModelCheckpoint)]
        for cb in ckpts:
            if cb.dirpath is None:
                # independent of the logger version, so `--ckpt_path last` finds it
                cb.dirpath = os.path.realpath(run_dir / "checkpoints")
            if cb.save_last is None:
                cb.save_last = True
        return trainer


def main(argv: list[str] | None = None) -> int:
    """Run LightningCLI on ``argv`` (``[subcommand, ...]``); returns the exit status."""
    os.environ.setdefault("WANDB_MODE", "offline")  # no network here; `wandb sync` later
    from lasil_pyg.datamodules.pneuma import PneumaDataModule
    from lasil_pyg.models.lasil_module import LASILModule

    argv = list(sys.argv[1:] if argv is None else argv)
    # `lasil-pyg fit ...` passes its own argv on; sys.argv must stay intact (the DDP launcher
    # re-executes it), so silence LightningCLI's warning about having both.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
    try:
        LASILCLI(LASILModule, PneumaDataModule, save_config_callback=RunConfigCallback,
                 save_config_kwargs={"overwrite": True}, args=argv)
    except SystemExit as err:  # jsonargparse exits on --help, --print_config, bad arguments
        code = err.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as err:
        # bad input (cache / config / checkpoint mismatch): one clear line, no traceback;
        # LASIL_PYG_TRACEBACK=1 shows it
        if os.environ.get("LASIL_PYG_TRACEBACK"):
            raise
        print(f"lasil-pyg {argv[0] if argv else ''}: error: {err}", file=sys.stderr)
        return 2
    return 0


def add_arguments(parser) -> None:  # pragma: no cover - dispatch goes to main() directly
    parser.add_argument("rest", nargs="*")


def run(args) -> int:  # pragma: no cover
    return main(list(args.rest))


if __name__ == "__main__":
    sys.exit(main())
