"""Loading ``.ckpt`` files without ever executing code from them.

A PyTorch checkpoint is a pickle, and unpickling can run arbitrary code. Every checkpoint
lasil-pyg reads (``simulate``, ``evaluate``, the resume path of ``fit``) therefore goes
through :func:`safe_torch_load`, which calls ``torch.load(..., weights_only=True)``
explicitly: torch's restricted unpickler then only rebuilds tensors, plain containers and
the classes of :data:`SAFE_GLOBALS`. Passing the argument explicitly matters because
``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` switches torch's *default* back to full unpickling,
but never overrides an explicit ``weights_only=True``.

What a lasil-pyg checkpoint holds (measured on ``demo_bc`` and ``demo_lasil`` runs, Lightning
2.6): ``state_dict`` (an ``OrderedDict`` of tensors), loops/optimizer/callback states (dicts,
lists, numbers, tensors), ``hyper_parameters`` and ``datamodule_hyper_parameters`` (plain
dicts of numbers, strings, ``None``), and ``lasil_pyg`` (variant, feature layout, learner
buffer: dicts and tensors). All of that loads under ``weights_only=True`` without any
allow-listing; the only extra classes allowed are the ``pathlib`` path types, which appear
when a datamodule was built in Python with a ``Path`` as ``cache_dir`` (constructing a path
runs no user code).
"""

from __future__ import annotations

import io
import pathlib
import pickle
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:  # pragma: no cover
    from lasil_pyg.models.lasil_module import LASILModule
    from lasil_pyg.models.rl_module import RLModule

SAFE_GLOBALS: tuple[type, ...] = (pathlib.PosixPath, pathlib.WindowsPath,
                                  pathlib.PurePosixPath, pathlib.PureWindowsPath)
"""Classes (beyond torch's own safe set) a lasil-pyg checkpoint may contain."""

# Global, so that Lightning's own ``torch.load(..., weights_only=True)`` on resume (inside
# ``Trainer.fit``) accepts the same checkpoints as this module does.
torch.serialization.add_safe_globals(list(SAFE_GLOBALS))


class CheckpointError(ValueError):
    """A checkpoint file is missing the lasil-pyg content or cannot be loaded safely."""


def safe_torch_load(path: str | Path, map_location: Any = "cpu") -> dict:
    """The checkpoint dict of ``path``, loaded with ``weights_only=True`` (no code runs).

    Raises:
        FileNotFoundError: ``path`` is not a file.
        CheckpointError: the file holds objects outside the allow-list (a crafted or foreign
            pickle), is not a readable torch file, or is not a dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    data = path.read_bytes()
    return _load_bytes(data, path, map_location)


def _load_bytes(data: bytes, path: Path, map_location: Any) -> dict:
    try:
        ckpt = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL (\S+)", str(err))
        if found is None:  # not even a well-formed restricted pickle
            lines = str(err).strip().splitlines()
            first = lines[0] if lines else type(err).__name__
            raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({first})"
                                  ) from None
        raise CheckpointError(
            f"{path}: refused to load: it needs {found.group(1)!r}, which is not on the "
            "allow-list of a lasil-pyg checkpoint; checkpoints are loaded with "
            "weights_only=True and never run code from the file") from None
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({err})") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a Lightning checkpoint (top level is "
                              f"{type(ckpt).__name__}, expected a dict)")
    return ckpt


def load_lasil_module(path: str | Path, map_location: Any = "cpu") -> LASILModule:
    """A :class:`~lasil_pyg.models.lasil_module.LASILModule` from a ``.ckpt``, loaded safely.

    The file is read once; its content is checked with :func:`safe_torch_load` (no code runs,
    it must be a lasil-pyg checkpoint), then handed to Lightning's ``load_from_checkpoint``
    with ``weights_only=True`` as well, so hyper-parameters, ``on_load_checkpoint`` checks
    and the strict state-dict load behave exactly as in a normal Lightning load.

    Raises:
        FileNotFoundError: ``path`` is not a file.
        CheckpointError: unsafe, unreadable or not a lasil-pyg ``LASILModule`` checkpoint.
    """
    from lasil_pyg.models.lasil_module import LASILModule

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    data = path.read_bytes()
    ckpt = _load_bytes(data, path, "cpu")
    if "lasil_pyg" not in ckpt or "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: not a lasil-pyg LASILModule checkpoint (no "
                              f"{'lasil_pyg' if 'lasil_pyg' not in ckpt else 'state_dict'} "
                              "entry)")
    del ckpt
    return LASILModule.load_from_checkpoint(io.BytesIO(data), map_location=map_location,
                                            weights_only=True)


def load_policy_module(path: str | Path, map_location: Any = "cpu") -> LASILModule | RLModule:
    """The training module of any lasil-pyg checkpoint, loaded safely: an
    :class:`~lasil_pyg.models.rl_module.RLModule` (RL baselines) or a
    :class:`~lasil_pyg.models.lasil_module.LASILModule`, chosen by the checkpoint's own
    ``lasil_pyg.module`` entry. Both expose ``policy``, ``scene_cfg`` and ``sim_cfg``, which is
    all the simulator and the evaluation use.

    Raises:
        FileNotFoundError, CheckpointError: as :func:`load_lasil_module`.
    """
    from lasil_pyg.models.rl_module import RLModule

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    data = path.read_bytes()
    ckpt = _load_bytes(data, path, "cpu")
    meta = ckpt.get("lasil_pyg")
    if not isinstance(meta, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: not a lasil-pyg checkpoint (no lasil_pyg / state_dict "
                              "entry)")
    if meta.get("module") != "rl":
        del ckpt
        return load_lasil_module(path, map_location)
    del ckpt
    return RLModule.load_from_checkpoint(io.BytesIO(data), map_location=map_location,
                                         weights_only=True)
