"""The EGAT network used by every LASIL model: presets, the conv resolver, the ``EGAT`` stack and
the scene -> network input helpers. The layer itself, :class:`EGATConv`, lives in
``egat_conv.py`` and is re-exported here (``lasil_pyg.models.egat.EGATConv``)."""

from __future__ import annotations

import importlib
import inspect
from typing import Any

import torch
from torch import Tensor
from torch_geometric.nn.resolver import activation_resolver
from torch_geometric.typing import OptTensor

from .egat_conv import EGATConv

__all__ = ["EGAT", "EGATConv", "NETWORK_PRESETS", "resolve_conv", "scene_edge_inputs",
           "scene_node_inputs"]

NETWORK_PRESETS: dict[str, dict[str, Any]] = {
    # the paper's hyper-parameters
    "paper": {"hidden": 512, "num_layers": 1, "latent_dim": 8},
    # small enough to train on a laptop CPU (demo, tests)
    "cpu": {"hidden": 128, "num_layers": 1, "latent_dim": 8},
}
"""Default network sizes; ``LASILModule`` / YAML configs pick one (``hidden``, ``num_layers``)."""


# --------------------------------------------------------------------------- network
_CONV_ALIASES = {
    "egat": "EGATConv",
    "gatv2": "torch_geometric.nn.GATv2Conv",
    "gat": "torch_geometric.nn.GATConv",
    "transformer": "torch_geometric.nn.TransformerConv",
    "general": "torch_geometric.nn.GeneralConv",
    "gine": "torch_geometric.nn.GINEConv",
}


def resolve_conv(name: str | type) -> type:
    """A conv class from a short name (``egat``, ``gatv2``, ``gat``, ``transformer``,
    ``general``), a class name in :mod:`torch_geometric.nn` (``GATv2Conv``), a dotted path
    (``torch_geometric.nn.GATv2Conv``, ``mypkg.layers.MyConv``) or a class."""
    if isinstance(name, type):
        cls = name
    else:
        key = str(name).strip()
        if key.lower() in ("egat", "egatconv"):
            return EGATConv
        path = _CONV_ALIASES.get(key.lower(), key)
        if "." not in path:
            import torch_geometric.nn as pyg_nn

            cls = getattr(pyg_nn, path, None)
            if cls is None:
                raise ValueError(f"unknown conv {name!r}: use one of {sorted(_CONV_ALIASES)}, "
                                 "a torch_geometric.nn class name or a dotted class path")
        else:
            module, _, attr = path.rpartition(".")
            try:
                cls = getattr(importlib.import_module(module), attr)
            except (ImportError, AttributeError) as err:
                raise ValueError(f"unknown conv {name!r}: cannot import {path} ({err})") from err
    if not (isinstance(cls, type) and issubclass(cls, torch.nn.Module)):
        raise ValueError(f"conv {name!r} resolves to {cls!r}, which is not a torch.nn.Module")
    return cls


def _mlp(dims: list[int], act: str, dropout: float, last_act: bool) -> torch.nn.Sequential:
    layers: list[torch.nn.Module] = []
    for k, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(torch.nn.Linear(a, b))
        if k < len(dims) - 2 or last_act:
            layers.append(activation_resolver(act))
            if dropout > 0:
                layers.append(torch.nn.Dropout(dropout))
    return torch.nn.Sequential(*layers)


def _build_conv(cls: type, hidden: int, edge_dim: int, kwargs: dict) -> tuple[Any, bool]:
    """Instantiate ``cls`` mapping ``hidden -> hidden``; returns (conv, takes_edge_attr)."""
    kwargs = dict(kwargs)
    params = inspect.signature(cls.__init__).parameters
    heads = int(kwargs.get("heads", 1)) if "heads" in params else 1
    concat = bool(kwargs.get("concat", True))
    out = hidden
    if heads > 1 and concat:
        if hidden % heads:
            raise ValueError(f"EGAT: hidden ({hidden}) must be divisible by heads ({heads})")
        out = hidden // heads
    if "edge_dim" in params:
        kwargs.setdefault("edge_dim", edge_dim)
    if "out_channels" in params:
        conv = cls(hidden, out, **kwargs)
    else:  # e.g. GINEConv(nn, edge_dim=...)
        conv = cls(**kwargs)
    fwd = inspect.signature(conv.forward).parameters
    return conv, "edge_attr" in fwd


class EGAT(torch.nn.Module):
    r"""Input MLP embedding :math:`\to` ``num_layers`` graph convolutions :math:`\to` output MLP.

    Every convolution maps ``hidden -> hidden`` and is followed by the activation
    (:math:`\sigma` of the EGAT formula), dropout and, with ``norm``, a LayerNorm.

    Args:
        in_dim: node input features. hidden: width. out_dim: node outputs.
        edge_dim: edge feature width.
        num_layers: number of graph convolutions (0 = a plain MLP).
        conv: see :func:`resolve_conv` (default ``'egat'`` = :class:`EGATConv`); any PyG conv
            whose forward takes ``edge_attr`` (``edge_dim`` in its constructor) plugs in.
        conv_kwargs: extra constructor arguments (e.g. ``{'heads': 4}``).
        mlp_layers: linear layers in each of the input and output MLPs.
        dropout: dropout after hidden activations.
        norm: LayerNorm after every convolution.
        act: activation name (``torch_geometric.nn.resolver``).

    Shapes:
        x [N, in_dim], edge_index [2, E], edge_attr [E, edge_dim] -> [N, out_dim]
    """

    def __init__(self, in_dim: int, hidden: int, out_dim: int, edge_dim: int,
                 num_layers: int = 1, conv: str | type = "egat", conv_kwargs: dict | None = None,
                 mlp_layers: int = 2, dropout: float = 0.0, norm: bool = False,
                 act: str = "relu"):
        super().__init__()
        if mlp_layers < 1 or num_layers < 0 or hidden < 1:
            raise ValueError(f"EGAT: need mlp_layers >= 1 (got {mlp_layers}), num_layers >= 0 "
                             f"(got {num_layers}), hidden >= 1 (got {hidden})")
        self.in_dim, self.hidden, self.out_dim, self.edge_dim = in_dim, hidden, out_dim, edge_dim
        self.conv_cls = resolve_conv(conv)
        self.embed = _mlp([in_dim] + [hidden] * mlp_layers, act, dropout, last_act=True)
        self.convs = torch.nn.ModuleList()
        self.norms = torch.nn.ModuleList()
        self._edge_aware: list[bool] = []
        for _ in range(num_layers):
            c, takes_edge = _build_conv(self.conv_cls, hidden, edge_dim, conv_kwargs or {})
            self.convs.append(c)
            self._edge_aware.append(takes_edge)
            self.norms.append(torch.nn.LayerNorm(hidden) if norm else torch.nn.Identity())
        self.act = activation_resolver(act)
        self.dropout = torch.nn.Dropout(dropout)
        self.head = _mlp([hidden] * mlp_layers + [out_dim], act, dropout, last_act=False)

    def reset_parameters(self) -> None:
        for m in self.modules():
            if m is not self and hasattr(m, "reset_parameters"):
                m.reset_parameters()

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: OptTensor = None) -> Tensor:
        h = self.embed(x)
        for conv, norm, takes_edge in zip(self.convs, self.norms, self._edge_aware):
            h = conv(h, edge_index, edge_attr) if takes_edge else conv(h, edge_index)
            h = norm(self.dropout(self.act(h)))
        # under autocast the head returns low precision: losses get the input's dtype
        return self.head(h).to(x.dtype)

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}({self.in_dim}, {self.hidden}, {self.out_dim}, "
                f"edge_dim={self.edge_dim}, num_layers={len(self.convs)}, "
                f"conv={self.conv_cls.__name__})")


# ------------------------------------------------------------------ scene -> inputs
def scene_node_inputs(data, past: OptTensor = None, layout=None,
                      past_mask: OptTensor = None) -> Tensor:
    """[N, 3P + C] network input: normalised past || normalised context (the one
    normalisation, :func:`lasil_pyg.scene.transforms.node_inputs`; ``past`` / ``past_mask``
    default to ``data.past`` / ``data.past_mask``, ``layout`` to the scene's own)."""
    from lasil_pyg.scene.transforms import node_inputs

    return node_inputs(data, layout, past=past, past_mask=past_mask)


def scene_edge_inputs(edge_attr: Tensor) -> Tensor:
    """[E, D_e] edge input: relative position / ``POS_SCALE_M`` (+ cos, sin unchanged), as
    :func:`lasil_pyg.scene.transforms.edge_inputs`."""
    from lasil_pyg.scene.layout import LAYOUT

    return LAYOUT.normalise_edges(edge_attr)  # the same for every layout
