"""LASIL networks (installed as ``lasil_pyg.models``). See docs/architecture.md."""

from .egat import EGAT, NETWORK_PRESETS, EGATConv, resolve_conv
from .policy import GaussianPolicy
from .vae import ContextConditionedVAE, NaiveVAE

__all__ = [
    "EGATConv",
    "EGAT",
    "resolve_conv",
    "NETWORK_PRESETS",
    "GaussianPolicy",
    "ContextConditionedVAE",
    "NaiveVAE",
]
from lasil_pyg.models.lasil_module import LASILModule  # noqa: E402,F401  (training module)
