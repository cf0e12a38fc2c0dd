"""``lasil-pyg fit | validate | test``: LightningCLI over a LightningModule and PneumaDataModule.

Examples::

    lasil-pyg fit --config configs/demo_lasil.yaml --data.cache_dir data/town_cache
    lasil-pyg fit --config configs/lasil.yaml --trainer.max_steps 2000 --trainer.logger CSVLogger
    lasil-pyg fit --config configs/lasil.yaml --config configs/no_lqr.yaml  # ablation overlay
    lasil-pyg fit --config configs/demo_lasil.yaml --data.n_past 8 --data.n_waypoints 20
    lasil-pyg fit --config configs/demo_lasil.yaml --ckpt_path last        # resume a killed run
    lasil-pyg fit --config configs/demo_bc.yaml --trainer.strategy ddp --trainer.devices 2 \\
        --trainer.accelerator cpu
    lasil-pyg validate --config configs/demo_lasil.yaml \\
        --ckpt_path runs/demo_lasil/checkpoints/last.ckpt

Every value of the YAML is overridable on the command line (``--model.hidden 256``);
``--print_config`` prints the config as given (without the linked values below).

**Model.** ``model`` is any LightningModule (LightningCLI's subclass mode): a config names it
with ``model: {class_path: lasil_pyg.models.LASILModule, init_args: {...}}``; without a
``class_path`` it is :class:`~lasil_pyg.models.lasil_module.LASILModule` (so ``model:
{variant: bc}`` and ``--model.hidden 256`` work as they read). The RL baselines run the same
way with ``class_path: lasil_pyg.models.rl_module.RLModule``.

**Scene settings** are declared once, on the data module: ``data.n_past``, ``data.n_future``,
``data.n_waypoints``, ``data.waypoint_spacing``, ``data.radius``, ``data.max_neighbors``,
``data.self_loop``, ``data.edge_heading`` (:data:`~lasil_pyg.datamodules.pneuma.SCENE_KEYS`),
and linked (``parser.link_arguments``) to the model's init arguments **of the same names**.
A model class used here must therefore accept ``n_past, n_future, n_waypoints,
waypoint_spacing, radius, max_neighbors, self_loop, edge_heading`` as ``__init__`` arguments
(a class without them is refused); the origin noise (``model.origin_noise_std``) stays the
model's. Setting a scene key under ``model.`` (the pre-link spelling, e.g. ``--model.n_past``
or ``model: {n_past: 8}`` in a YAML) is an error naming the ``data.`` key.

**Loggers** are Lightning's own ``--trainer.logger`` (any
:class:`~lightning.pytorch.loggers.Logger`): the default is ``WandbLogger`` (project
``lasil-pyg``, offline unless ``WANDB_MODE`` says otherwise; ``wandb sync
runs/<name>/wandb/offline-run-*`` later); ``--trainer.logger CSVLogger``, ``--trainer.logger
TensorBoardLogger`` or ``--trainer.logger false`` switch it, and its options are
``--trainer.logger.<arg>`` (e.g. ``--trainer.logger.project other``). Every logger's
``save_dir`` is the run folder (linked from ``--run_root``/``--run_name``, not settable); a
logger without a ``name`` gets ``csv`` / ``tensorboard`` (folder) or the run name (wandb).

**Run folder.** ``--run_name`` (default: the stem of the last ``--config`` file, so an
ablation overlay stacked on its base, ``--config configs/lasil.yaml --config
configs/no_lqr.yaml``, runs in ``runs/no_lqr/``) and ``--run_root`` (default ``runs``):
everything of a run goes to ``<run_root>/<run_name>/``: the logger's files, ``config.yaml``
(the full resolved config), ``checkpoints/`` (``last.ckpt`` and the best one), ``figures/``.
Because the checkpoint folder does not depend on a logger version, ``--ckpt_path last`` finds
the killed run's ``last.ckpt``.

- ``fit`` refuses a run folder that already holds a run (checkpoints or ``config.yaml``):
  resume it with ``--ckpt_path last`` or start over with ``--overwrite_run true`` (which
  removes the old ``checkpoints/``, ``config.yaml`` and ``figures/``; logger folders are
  versioned and kept). Otherwise the new ``config.yaml`` would describe a ``last.ckpt`` of
  the older run.
- ``--ckpt_path``: a checkpoint of another module class, variant or network shape than the
  config builds is refused before anything runs (:func:`check_checkpoint_matches`; a class
  lists the hyper-parameters that must agree in a ``SHAPE_KEYS`` class attribute).
- Checkpoints are loaded with ``weights_only=True`` only (:mod:`lasil_pyg.checkpoints`; the
  trainer's ``weights_only`` is set to true, ``--weights_only false`` is refused): a file
  that needs code execution to load is refused, whatever ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD``
  says.

Only public LightningCLI hooks are overridden: ``add_arguments_to_parser`` (links, defaults),
``parse_arguments`` (checks that need the config as given, before Lightning merges a
checkpoint's hyper-parameters into it), ``before_instantiate_classes`` (run folder, loggers,
``weights_only``) and ``instantiate_trainer`` (checkpoint folder).
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback

DEFAULT_MODEL = "lasil_pyg.models.lasil_module.LASILModule"
"""The model class when a config names none."""

DEFAULT_LOGGER = {"class_path": "lightning.pytorch.loggers.WandbLogger",
                  "init_args": {"project": "lasil-pyg", "log_model": False}}
"""``trainer.logger`` when a config names none (offline through ``WANDB_MODE``)."""

LOGGER_NAMES = {"CSVLogger": "csv", "TensorBoardLogger": "tensorboard"}
"""Folder name (``name``) of a file logger that is given none (or Lightning's default)."""


def _scene_keys() -> tuple[str, ...]:
    from lasil_pyg.datamodules.pneuma import SCENE_KEYS

    return SCENE_KEYS


class RunConfigCallback(SaveConfigCallback):
    """Saves ``config.yaml`` to the run directory and hands the resolved config to wandb."""

    def save_config(self, trainer, pl_module, stage: str) -> None:
        from lightning.pytorch.loggers import WandbLogger

        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                cfg = self.config.as_dict() if hasattr(self.config, "as_dict") else dict(
                    self.config)
                logger.experiment.config.update({"cli": cfg}, allow_val_change=True)


def _get(cfg, key: str, default=None):
    if cfg is None:
        return default
    if hasattr(cfg, "get"):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def _model_parts(model_cfg) -> tuple[str | None, Any]:
    """``(class_path, init_args)`` of a model config: a ``{class_path, init_args}`` namespace
    (subclass mode) or the plain init arguments (``class_path`` None)."""
    class_path = _get(model_cfg, "class_path")
    if class_path is not None:
        return str(class_path), _get(model_cfg, "init_args") or {}
    return None, model_cfg


def _class_path_of(ckpt: dict) -> str | None:
    """The module class a checkpoint was written by: ``lasil_pyg.class_path`` (written by
    the module), else LightningCLI's ``_class_path`` hyper-parameter, else the legacy
    ``lasil_pyg.module`` kind."""
    meta = ckpt.get("lasil_pyg") or {}
    path = meta.get("class_path") or (ckpt.get("hyper_parameters") or {}).get("_class_path")
    if path:
        return str(path)
    return {None: DEFAULT_MODEL, "lasil": DEFAULT_MODEL,
            "rl": "lasil_pyg.models.rl_module.RLModule"}.get(meta.get("module"))


def _canonical(class_path: str) -> str:
    """``module.Class`` of the class ``class_path`` names (a re-export resolves to where the
    class is defined); ``class_path`` itself when it cannot be imported."""
    import importlib

    module, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return class_path
    return f"{cls.__module__}.{cls.__qualname__}"


def check_checkpoint_matches(ckpt_path: str | Path, model_cfg) -> None:
    """Raise ``ValueError`` when the checkpoint was written by another module class, or its
    variant or network shape differs from the model config.

    ``model_cfg``: the parsed ``model`` entry (``{class_path, init_args}``; a plain mapping of
    init arguments means :data:`DEFAULT_MODEL`). The hyper-parameters compared are the
    class's ``SHAPE_KEYS`` (scene keys are reported under ``data.``, where they are set).
    The file is read with ``weights_only=True``.
    """
    from lasil_pyg.checkpoints import safe_torch_load

    ckpt = safe_torch_load(ckpt_path, map_location="cpu")
    if "lasil_pyg" not in ckpt:
        raise ValueError(f"{ckpt_path}: not a lasil-pyg checkpoint (no 'lasil_pyg' entry)")
    class_path, init = _model_parts(model_cfg)
    want = _canonical(class_path or DEFAULT_MODEL)
    stored_path = _class_path_of(ckpt)
    # a path read from the file is imported only inside this package (importing runs code)
    if stored_path is not None and stored_path not in (want, class_path) and (
            not stored_path.startswith("lasil_pyg.") or _canonical(stored_path) != want):
        raise ValueError(f"{ckpt_path}: a checkpoint of {stored_path}, but the config builds "
                         f"{want}; use the config of that run (or start a new run without "
                         "--ckpt_path)")
    import importlib

    module, _, name = want.rpartition(".")
    try:
        keys = tuple(getattr(getattr(importlib.import_module(module), name), "SHAPE_KEYS", ()))
    except (ImportError, AttributeError, ValueError):
        keys = ()
    stored = ckpt.get("hyper_parameters", {})
    diff = {k: (stored.get(k), _get(init, k)) for k in keys
            if k in stored and _get(init, k) is not None and stored.get(k) != _get(init, k)}
    if diff:
        scene = set(_scene_keys())
        lines = ", ".join(f"{'data' if k in scene else 'model'}.{k}: checkpoint {a!r} vs "
                          f"config {b!r}" for k, (a, b) in diff.items())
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


def old_scene_keys(args: list) -> list[str]:
    """Scene keys set under ``model.`` in ``args`` (``--model.n_past``,
    ``--model.init_args.n_past``) or in the YAML files of its ``--config`` options."""
    import yaml

    keys = set(_scene_keys())
    found: list[str] = []
    configs: list[str] = []
    for i, arg in enumerate(args):
        if not isinstance(arg, str):
            continue
        flag, eq, value = arg.partition("=")
        if flag in ("--config", "-c"):
            if eq:
                configs.append(value)
            elif i + 1 < len(args) and isinstance(args[i + 1], str):
                configs.append(args[i + 1])
        m = re.fullmatch(r"--model\.(?:init_args\.)?(\w+)", flag)
        if m and m.group(1) in keys:
            found.append(f"--model.{m.group(1)}")
    for path in configs:
        try:
            data = yaml.safe_load(Path(path).read_text()) if Path(path).is_file() else None
        except (OSError, yaml.YAMLError):
            continue  # jsonargparse reports unreadable configs itself
        model = data.get("model") if isinstance(data, dict) else None
        if not isinstance(model, dict):
            continue
        given = set(model) | set(model.get("init_args") or {})
        found += [f"model.{k} (in {path})" for k in sorted(given & keys)]
    return found


def _run_dir_link(run_root: str | None, run_name: str | None) -> str:
    # parse-time value of every logger's save_dir; before_instantiate_classes replaces it
    # by the resolved run folder (the default run name needs the --config list)
    return str(Path(run_root or "runs") / (run_name or ""))


class LASILCLI(LightningCLI):
    """LightningCLI with the scene link data -> model, Lightning loggers defaulting to
    offline wandb, checkpoint checks and a fixed per-run directory (see the module
    docstring)."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--run_name", type=str | None, default=None,
                            help="run folder name (default: stem of the last --config)")
        parser.add_argument("--run_root", type=str, default="runs",
                            help="parent folder of all runs")
        parser.add_argument("--overwrite_run", type=bool, default=False,
                            help="fit: start over in a run folder that holds an earlier run "
                                 "(removes its checkpoints/, config.yaml, figures/)")
        parser.set_defaults({"model": {"class_path": DEFAULT_MODEL},
                             "trainer.logger": DEFAULT_LOGGER})
        for key in _scene_keys():
            parser.link_arguments(f"data.{key}", f"model.init_args.{key}")
        parser.link_arguments(("run_root", "run_name"), "trainer.logger.init_args.save_dir",
                              compute_fn=_run_dir_link)

    def parse_arguments(self, parser, args) -> None:
        argv = list(sys.argv[1:] if args is None else args) if not isinstance(
            args, dict) else []
        old = old_scene_keys(argv)
        if old:
            keys = sorted({re.sub(r"^--|\s.*$", "", k).split(".")[-1] for k in old})
            raise ValueError(
                f"{', '.join(old)}: the scene settings belong to the data module; set "
                f"{', '.join('data.' + k for k in keys)} instead (linked to the model)")
        super().parse_arguments(parser, args)
        # Lightning merges a --ckpt_path checkpoint's hyper-parameters into the model config
        # after this; a checkpoint of another class / variant / shape must be an error, not
        # a silent switch, so it is compared with the config as given, here.
        sub = self.config.get("subcommand")
        if sub:
            ckpt_path = self.config[sub].get("ckpt_path")
            if ckpt_path == "last":  # Lightning resolves it later: check the same file now
                cand = self._run_dir(sub)[0] / "checkpoints" / "last.ckpt"
                ckpt_path = str(cand) if cand.is_file() else None
            if ckpt_path and Path(ckpt_path).is_file():
                check_checkpoint_matches(ckpt_path, self.config[sub].model)

    def before_instantiate_classes(self) -> None:
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        class_path, init = _model_parts(cfg.model)
        missing = [k for k in _scene_keys() if k not in init]
        if missing:
            raise ValueError(f"model {class_path}: does not accept the scene arguments "
                             f"{missing} (linked from data.*); a model class run by lasil-pyg "
                             f"fit takes {', '.join(_scene_keys())}")
        if "weights_only" in cfg:
            if cfg.weights_only is False:
                raise ValueError("--weights_only false is not supported: lasil-pyg loads "
                                 "checkpoints with weights_only=True only")
            cfg.weights_only = True
        run_dir, name = self._run_dir()
        if self.subcommand == "fit":
            check_run_dir(run_dir, resuming=bool(cfg.get("ckpt_path")),
                          overwrite=bool(cfg.get("overwrite_run")))
        self._fill_loggers(cfg.trainer, run_dir, name)
        if cfg.trainer.get("default_root_dir") is None:
            cfg.trainer.default_root_dir = str(run_dir)
        super().before_instantiate_classes()

    @staticmethod
    def _fill_loggers(trainer_cfg, run_dir: Path, name: str) -> None:
        """Every configured logger writes to ``run_dir``; a nameless one gets its default."""
        loggers = trainer_cfg.get("logger")
        items = loggers if isinstance(loggers, list) else [loggers]
        for item in items:
            init = _get(item, "init_args")
            if init is None:
                continue
            if "save_dir" in init:
                init.save_dir = str(run_dir)
            kind = str(item.class_path).rpartition(".")[2]
            if "name" in init and (init.get("name") is None
                                   or (kind in LOGGER_NAMES and init.name == "lightning_logs")):
                init.name = LOGGER_NAMES.get(kind, name)
        if loggers not in (None, False):
            run_dir.mkdir(parents=True, exist_ok=True)

    def _run_dir(self, subcommand: str | None = None) -> tuple[Path, str]:
        sub = subcommand or getattr(self, "subcommand", None)
        cfg = self.config[sub] if sub else self.config
        name = cfg.get("run_name")
        if not name:
            configs = cfg.get("config") or []
            if configs:
                name = Path(str(configs[-1])).stem
            else:
                class_path, init = _model_parts(cfg.get("model"))
                name = _get(init, "variant") or (class_path or DEFAULT_MODEL).rpartition(
                    ".")[2].lower()
        return Path(cfg.get("run_root") or "runs") / name, name

    def instantiate_trainer(self, **kwargs):
        run_dir, _ = self._run_dir()
        trainer = super().instantiate_trainer(**kwargs)
        for cb in trainer.callbacks:
            if not isinstance(cb, ModelCheckpoint):
                continue
            if cb.dirpath is None:
                # independent of the logger version, so `--ckpt_path last` finds it
                cb.dirpath = os.path.realpath(run_dir / "checkpoints")
            if cb.save_last is None:
                cb.save_last = True
        return trainer


def build_cli(argv: list[str], run: bool = True) -> LASILCLI:
    """The CLI over ``argv``: any LightningModule (subclass mode, default
    :data:`DEFAULT_MODEL`) and :class:`~lasil_pyg.datamodules.pneuma.PneumaDataModule`.
    ``run=False``: no subcommand; parse and instantiate only (``cli.model``, ``cli.trainer``).
    """
    from lightning.pytorch import LightningModule

    from lasil_pyg.datamodules.pneuma import PneumaDataModule

    # `lasil-pyg fit ...` passes its own argv on; sys.argv must stay intact (the DDP launcher
    # re-executes it), so silence LightningCLI's warning about having both.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
    return LASILCLI(LightningModule, PneumaDataModule, subclass_mode_model=True,
                    save_config_callback=RunConfigCallback,
                    save_config_kwargs={"overwrite": True}, args=list(argv), run=run)


def main(argv: list[str] | None = None) -> int:
    """Run LightningCLI on ``argv`` (``[subcommand, ...]``); returns the exit status."""
    os.environ.setdefault("WANDB_MODE", "offline")  # no network here; `wandb sync` later
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        build_cli(argv)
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
