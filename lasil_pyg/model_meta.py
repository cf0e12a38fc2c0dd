"""What a training module stores about itself in a checkpoint, and the check on load.

Every lasil-pyg training module writes ``checkpoint["lasil_pyg"]`` with at least ``module``
(which training module), ``variant``, ``model_format`` and ``feature_layout``; on load the
module refuses a checkpoint whose entries or network-shaping hyper-parameters differ from
its own config, with a message naming the differing fields.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


def check_checkpoint_meta(checkpoint: Mapping[str, Any], *, module: str, variant: str,
                          model_format: int, layout, hparams: Mapping[str, Any],
                          shape_keys: Iterable[str]) -> dict:
    """Raise ``ValueError`` unless ``checkpoint`` was written by the same training module,
    variant, model format, feature layout (``layout.check_compatible``) and network shape
    (``shape_keys`` of the stored hyper-parameters vs ``hparams``); returns the stored
    ``lasil_pyg`` entry."""
    meta = checkpoint.get("lasil_pyg")
    if not isinstance(meta, Mapping):
        raise ValueError(f"checkpoint: not a lasil-pyg {module} checkpoint (no 'lasil_pyg' "
                         "entry)")
    if meta.get("module", "lasil") != module:
        raise ValueError(f"checkpoint: written by another training module "
                         f"({meta.get('module')!r}), not by {module!r}; use the config of "
                         "that run")
    if meta.get("model_format", 1) != model_format:
        raise ValueError(f"checkpoint: written by another lasil-pyg version (model format "
                         f"{meta.get('model_format', 1)}, this version reads {model_format}); "
                         "retrain it")
    if meta.get("variant") != variant:
        raise ValueError(f"checkpoint: trained as variant {meta.get('variant')!r}, but the "
                         f"config builds variant {variant!r}; use the config of that run (or "
                         "start a new run without --ckpt_path)")
    layout.check_compatible(meta.get("feature_layout", {}), "checkpoint")
    stored = checkpoint.get("hyper_parameters", {})
    diff = {k: (stored.get(k), hparams.get(k)) for k in shape_keys
            if k in stored and stored.get(k) != hparams.get(k)}
    if diff:
        lines = ", ".join(f"{k}: checkpoint {a!r} vs config {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"checkpoint: model shape differs from the config ({lines})")
    return dict(meta)
