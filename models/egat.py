"""Edge-enhanced graph attention (EGAT) layer and the EGAT network used by every LASIL model."""

from __future__ import annotations

import importlib
import inspect
import warnings
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import Parameter
from torch_geometric.nn.conv import MessagePassing
from torch_geometric.nn.dense.linear import Linear
from torch_geometric.nn.inits import glorot, zeros
from torch_geometric.nn.resolver import activation_resolver
from torch_geometric.typing import Adj, OptTensor, PairTensor
from torch_geometric.utils import add_self_loops, remove_self_loops, softmax

NETWORK_PRESETS: dict[str, dict[str, Any]] = {
    # the paper's hyper-parameters
    "paper": {"hidden": 512, "num_layers": 1, "latent_dim": 8},
    # small enough to train on a laptop CPU (demo, tests)
    "cpu": {"hidden": 128, "num_layers": 1, "latent_dim": 8},
}
"""Default network sizes; ``LASILModule`` / YAML configs pick one (``hidden``, ``num_layers``)."""


class EGATConv(MessagePassing):
    r"""Edge-enhanced graph attention layer (as used by LASIL).

    .. math::
        \mathbf{x}^{\prime}_i = \sum_{j \in \mathcal{N}(i) \cup \{ i \}}
        \alpha_{i,j} \mathbf{W} \left[ \mathbf{x}_i \, \Vert \, \mathbf{e}_{i,j}
        \, \Vert \, \mathbf{x}_j \right],

    where the attention coefficients :math:`\alpha_{i,j}` are computed as

    .. math::
        \alpha_{i,j} = \mathrm{softmax}_j \left( \mathrm{LeakyReLU} \left(
        \mathbf{a}^{\top} \left[ \mathbf{x}_i \, \Vert \, \mathbf{e}_{i,j}
        \, \Vert \, \mathbf{x}_j \right] \right) \right)
        = \frac{\exp(\mathrm{LeakyReLU}(\mathbf{a}^{\top}[\mathbf{x}_i \Vert
        \mathbf{e}_{i,j} \Vert \mathbf{x}_j]))}{\sum_{k \in \mathcal{N}(i) \cup \{ i \}}
        \exp(\mathrm{LeakyReLU}(\mathbf{a}^{\top}[\mathbf{x}_i \Vert
        \mathbf{e}_{i,k} \Vert \mathbf{x}_k]))}.

    :math:`\mathbf{W}[\cdot]` is computed as
    :math:`\mathbf{W}_t \mathbf{x}_i + \mathbf{W}_e \mathbf{e}_{i,j} + \mathbf{W}_s \mathbf{x}_j`
    (the same linear map, split by blocks) and the attention logit likewise, so the
    per-edge cost is a sum, not a matmul. With :math:`H` heads, every head has its own
    :math:`\mathbf{W}, \mathbf{a}`; outputs are concatenated or averaged. The outer
    non-linearity :math:`\sigma` of the paper is applied by :class:`EGAT` (PyG convention:
    convolutions are linear in their output).

    Fused aggregation (``fused``, default True with ``aggr='add'``): the target and edge
    terms are aggregated per node (:math:`(\sum_j \alpha_{ij}) \mathbf{W}_t \mathbf{x}_i`,
    :math:`\mathbf{W}_e \sum_j \alpha_{ij} \mathbf{e}_{ij}`), ``lin_src``, ``lin_dst`` and
    the node attention logits share one matmul, and without autograd on target-sorted
    edges :math:`\sum_j \alpha_{ij} \mathbf{W}_s \mathbf{x}_j` is one CSR sparse-dense
    product. Same function up to float rounding; set ``fused = False`` for PyG's
    ``propagate``/``message`` path (also used automatically by explainers).

    Self loops: the scene graphs already contain ``i -> i`` edges (``edge_attr`` = 0), so
    ``add_self_loops`` defaults to ``False``; set it to ``True`` for graphs without them.

    Args:
        in_channels (int or tuple): Size of each input sample, or :obj:`(F_s, F_t)`
            for bipartite graphs.
        out_channels (int): Size of each output sample (per head).
        edge_dim (int, optional): Edge feature dimensionality (:obj:`None`: no edge term).
        heads (int, optional): Number of attention heads. (default: :obj:`1`)
        concat (bool, optional): Concatenate (:obj:`True`) or average the heads.
        negative_slope (float, optional): LeakyReLU negative slope. (default: :obj:`0.2`)
        dropout (float, optional): Dropout probability of the normalised attention
            coefficients. (default: :obj:`0`)
        residual (bool, optional): Add a learnable skip connection. (default: :obj:`False`)
        bias (bool, optional): Learn an additive bias. (default: :obj:`True`)
        add_self_loops (bool, optional): Replace existing self loops by new ones
            whose edge features are given by :obj:`fill_value`. (default: :obj:`False`)
        fill_value (float or torch.Tensor or str, optional): Edge features of added self
            loops (see :class:`~torch_geometric.nn.conv.GATv2Conv`). (default: :obj:`0.0`)
        **kwargs (optional): Additional arguments of
            :class:`torch_geometric.nn.conv.MessagePassing`.

    Shapes:
        - **input:**
          node features :math:`(|\mathcal{V}|, F_{in})` or
          :math:`((|\mathcal{V_s}|, F_{s}), (|\mathcal{V_t}|, F_{t}))` if bipartite,
          edge indices :math:`(2, |\mathcal{E}|)`,
          edge features :math:`(|\mathcal{E}|, D)`
        - **output:** node features :math:`(|\mathcal{V}_t|, H * F_{out})`
          (:math:`F_{out}` without :obj:`concat`); with
          :obj:`return_attention_weights=True` additionally
          :math:`((2, |\mathcal{E}|), (|\mathcal{E}|, H))`
    """

    def __init__(
        self,
        in_channels: int | tuple[int, int],
        out_channels: int,
        edge_dim: int | None = None,
        heads: int = 1,
        concat: bool = True,
        negative_slope: float = 0.2,
        dropout: float = 0.0,
        residual: bool = False,
        bias: bool = True,
        add_self_loops: bool = False,
        fill_value: float | Tensor | str = 0.0,
        **kwargs,
    ):
        kwargs.setdefault("aggr", "add")
        super().__init__(node_dim=0, **kwargs)
        if heads < 1 or out_channels < 1:
            raise ValueError(f"EGATConv: heads ({heads}) and out_channels ({out_channels}) "
                             "must be >= 1")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.edge_dim = edge_dim
        self.heads = heads
        self.concat = concat
        self.negative_slope = negative_slope
        self.dropout = dropout
        self.residual = residual
        self.add_self_loops = add_self_loops
        self.fill_value = fill_value
        # fused 'add' aggregation (see _fused_aggregate); other aggregations use propagate
        self.fused = kwargs["aggr"] == "add"

        src_ch, dst_ch = ((in_channels, in_channels) if isinstance(in_channels, int)
                          else in_channels)
        hc = heads * out_channels
        # W = [W_t | W_e | W_s] applied to [x_i || e_ij || x_j]
        self.lin_dst = Linear(dst_ch, hc, bias=False, weight_initializer="glorot")
        self.lin_src = Linear(src_ch, hc, bias=False, weight_initializer="glorot")
        # a = [a_t | a_e | a_s], one per head, applied to the raw inputs
        self.att_dst = Parameter(torch.empty(1, heads, dst_ch))
        self.att_src = Parameter(torch.empty(1, heads, src_ch))
        if edge_dim is not None:
            self.lin_edge = Linear(edge_dim, hc, bias=False, weight_initializer="glorot")
            self.att_edge = Parameter(torch.empty(1, heads, edge_dim))
        else:
            self.lin_edge = None
            self.register_parameter("att_edge", None)

        total_out = hc if concat else out_channels
        if residual:
            self.res = Linear(dst_ch, total_out, bias=False, weight_initializer="glorot")
        else:
            self.register_parameter("res", None)
        if bias:
            self.bias = Parameter(torch.empty(total_out))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self):
        super().reset_parameters()
        self.lin_dst.reset_parameters()
        self.lin_src.reset_parameters()
        glorot(self.att_dst)
        glorot(self.att_src)
        if self.lin_edge is not None:
            self.lin_edge.reset_parameters()
            glorot(self.att_edge)
        if self.res is not None:
            self.res.reset_parameters()
        zeros(self.bias)

    def forward(
        self,
        x: Tensor | PairTensor,
        edge_index: Adj,
        edge_attr: OptTensor = None,
        return_attention_weights: bool = False,
    ) -> Tensor | tuple[Tensor, tuple[Tensor, Tensor]]:
        r"""Runs the forward pass of the module.

        Args:
            x (torch.Tensor or (torch.Tensor, torch.Tensor)): The input node features.
            edge_index (torch.Tensor): The edge indices, row 0 = source, row 1 = target.
            edge_attr (torch.Tensor, optional): The edge features :math:`(|\mathcal{E}|, D)`.
            return_attention_weights (bool, optional): If :obj:`True`, also return
                :obj:`(edge_index, attention_weights)` (after any added self loops).
        """
        H, C = self.heads, self.out_channels
        if isinstance(x, Tensor):
            x_src: Tensor = x
            x_dst: Tensor = x
        else:
            x_src, x_dst = x[0], x[1]
        assert x_src.dim() == 2 and x_dst.dim() == 2, "EGATConv: node features must be 2-D"

        if self.add_self_loops:
            assert isinstance(edge_index, Tensor)
            edge_index, edge_attr = remove_self_loops(edge_index, edge_attr)
            edge_index, edge_attr = add_self_loops(
                edge_index, edge_attr, fill_value=self.fill_value,
                num_nodes=min(x_src.size(0), x_dst.size(0)))

        if self.lin_edge is not None:
            if edge_attr is None:
                raise ValueError("EGATConv: edge_dim is set but no edge_attr was given")
            if edge_attr.dim() == 1:
                edge_attr = edge_attr.view(-1, 1)

        merged = False
        if not torch.jit.is_scripting():
            merged = x_src is x_dst and _merge_ok(self)
        if merged:
            # one matmul for W_s x, W_t x and both attention logits (same node features)
            hc = H * C
            weight = torch.cat([self.lin_src.weight, self.lin_dst.weight,
                                self.att_src.view(H, -1), self.att_dst.view(H, -1)], dim=0)
            y = F.linear(x_src, weight)
            h_src, h_dst = y[:, :hc].view(-1, H, C), y[:, hc:2 * hc].view(-1, H, C)
            a_src, a_dst = y[:, 2 * hc:2 * hc + H], y[:, 2 * hc + H:]
        else:
            # per-node attention logits  a_t . x_i  and  a_s . x_j  -> [N, H]
            a_dst = (x_dst.unsqueeze(1) * self.att_dst).sum(dim=-1)
            a_src = (x_src.unsqueeze(1) * self.att_src).sum(dim=-1)
            h_src = self.lin_src(x_src).view(-1, H, C)
            h_dst = self.lin_dst(x_dst).view(-1, H, C)

        # edge_updater_type: (alpha: PairTensor, edge_attr: OptTensor)
        alpha = self.edge_updater(edge_index, alpha=(a_src, a_dst), edge_attr=edge_attr)

        fused = self.fused
        if not torch.jit.is_scripting():  # explainers hook into message(): use propagate
            fused = fused and not self._explain
        if fused and isinstance(edge_index, Tensor) and edge_index.layout == torch.strided:
            autocast = False
            if not torch.jit.is_scripting():
                autocast = _autocast_on(h_src)
            if autocast:
                out = self._fused_aggregate_full_precision(edge_index, h_src, h_dst,
                                                           edge_attr, alpha)
            else:
                out = self._fused_aggregate(edge_index, h_src, h_dst, edge_attr, alpha)
        else:
            h_edge: OptTensor = None
            if self.lin_edge is not None and edge_attr is not None:
                h_edge = self.lin_edge(edge_attr).view(-1, H, C)

            # propagate_type: (x: PairTensor, h_edge: OptTensor, alpha: Tensor)
            out = self.propagate(edge_index, x=(h_src, h_dst), h_edge=h_edge, alpha=alpha,
                                 size=(x_src.size(0), x_dst.size(0)))

        if self.concat:
            out = out.view(-1, H * C)
        else:
            out = out.mean(dim=1)
        if self.res is not None:
            out = out + self.res(x_dst)
        if self.bias is not None:
            out = out + self.bias

        if return_attention_weights:
            assert isinstance(edge_index, Tensor)
            return out, (edge_index, alpha)
        return out

    def edge_update(self, alpha_j: Tensor, alpha_i: Tensor, edge_attr: OptTensor,
                    index: Tensor, ptr: OptTensor, dim_size: int | None) -> Tensor:
        alpha = alpha_i + alpha_j
        if edge_attr is not None and self.att_edge is not None:
            alpha = alpha + (edge_attr.unsqueeze(1) * self.att_edge).sum(dim=-1)
        alpha = F.leaky_relu(alpha, self.negative_slope)
        alpha = softmax(alpha, index, ptr, dim_size)
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)
        return alpha

    def _fused_aggregate_full_precision(self, edge_index: Tensor, h_src: Tensor,
                                        h_dst: Tensor, edge_attr: OptTensor,
                                        alpha: Tensor) -> Tensor:
        """:meth:`_fused_aggregate` under autocast (e.g. ``bf16-mixed``): the matmuls before
        it ran in low precision, the (cheap) aggregation runs in the attention weights'
        precision with autocast off, so every sum and scatter sees one dtype."""
        dt = torch.promote_types(h_src.dtype, alpha.dtype)
        with torch.autocast(h_src.device.type, enabled=False):
            return self._fused_aggregate(
                edge_index, h_src.to(dt), h_dst.to(dt),
                None if edge_attr is None else edge_attr.to(dt), alpha.to(dt))

    def _fused_aggregate(self, edge_index: Tensor, h_src: Tensor, h_dst: Tensor,
                         edge_attr: OptTensor, alpha: Tensor) -> Tensor:
        r"""The ``'add'`` aggregation with only one edge-level ``[E, H, C]`` tensor.

        :math:`\sum_j \alpha_{ij} (W_t x_i + W_e e_{ij} + W_s x_j)
        = (\sum_j \alpha_{ij}) W_t x_i + W_e (\sum_j \alpha_{ij} e_{ij})
        + \sum_j \alpha_{ij} W_s x_j`: the target and edge terms are applied per node after
        aggregating the (scalar, resp. ``edge_dim``-wide) weights, so neither ``x_i`` nor
        ``W_e e_{ij}`` is materialised per edge. Equal to :meth:`message` + ``propagate`` up
        to float rounding (attention dropout included: the dropped weights enter every sum).

        Shapes: h_src [N_s, H, C], h_dst [N_t, H, C], alpha [E, H] -> [N_t, H, C].
        """
        H, C = self.heads, self.out_channels
        src, dst = edge_index[0], edge_index[1]
        n_dst = h_dst.size(0)
        w = alpha.unsqueeze(-1)  # [E, H, 1]
        # node-level terms first: (sum_j alpha_ij) W_t x_i  [+ W_e sum_j alpha_ij e_ij]
        wsum = torch.zeros(n_dst, H, dtype=alpha.dtype, device=alpha.device)
        wsum = wsum.index_add_(0, dst, alpha)
        base = h_dst * wsum.unsqueeze(-1)  # [N_t, H, C]
        if self.lin_edge is not None and edge_attr is not None:
            D = edge_attr.size(-1)
            we = (edge_attr.unsqueeze(1) * w).view(-1, H * D)  # [E, H * D]
            agg = torch.zeros(n_dst, H * D, dtype=we.dtype, device=we.device)
            agg = agg.index_add_(0, dst, we).view(n_dst, H, D)
            weight = self.lin_edge.weight.view(H, C, D)
            if H == 1:
                base = torch.addmm(base.view(n_dst, C), agg.view(n_dst, D),
                                   weight[0].t()).view(n_dst, 1, C)
            else:
                base = base + torch.einsum("nhd,hcd->nhc", agg, weight)
        # + sum_j alpha_ij W_s x_j: the only edge-level product
        if not torch.jit.is_scripting() and _csr_ok(dst, H, h_src, alpha):
            return _csr_aggregate(src, dst, alpha, h_src, base)
        msg = (h_src.index_select(0, src) * w).view(-1, H * C)
        return base.view(n_dst, H * C).index_add(0, dst, msg).view(n_dst, H, C)

    def message(self, x_i: Tensor, x_j: Tensor, h_edge: OptTensor, alpha: Tensor) -> Tensor:
        msg = x_i + x_j
        if h_edge is not None:
            msg = msg + h_edge
        return msg * alpha.unsqueeze(-1)

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, "
                f"edge_dim={self.edge_dim}, heads={self.heads})")


def _autocast_on(x: Tensor) -> bool:
    return torch.is_autocast_enabled(x.device.type)


def _merge_ok(conv: EGATConv) -> bool:
    """Whether ``lin_src``, ``lin_dst`` and the attention vectors can share one matmul (fused
    mode, materialised weights: not lazily initialised)."""
    if not conv.fused:
        return False
    return not any(isinstance(w, torch.nn.parameter.UninitializedParameter)
                   for w in (conv.lin_src.weight, conv.lin_dst.weight))


def _csr_ok(dst: Tensor, heads: int, h_src: Tensor, alpha: Tensor) -> bool:
    """Whether :meth:`EGATConv._fused_aggregate` may use a CSR sparse-dense product: one
    head, edges sorted by target (as scene graphs are), float32/64 (with autograd through
    :class:`_CSRAggregate`)."""
    if heads != 1 or dst.numel() == 0 or h_src.dtype not in (torch.float32, torch.float64):
        return False
    if alpha.dtype != h_src.dtype:
        return False
    return bool((dst[1:] >= dst[:-1]).all())


def _csr(ptr: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(ptr, col, values, shape, dtype=values.dtype,
                                       device=values.device, check_invariants=False)


class _CSRAggregate(torch.autograd.Function):
    r"""``out = base + A h`` with ``A[dst_e, src_e] = alpha_e`` (target-sorted edges) as a
    CSR sparse-dense ``addmm``, and its backward without any ``[E, C]`` tensor:
    ``d alpha_e = <g_{dst_e}, h_{src_e}>`` (sampled dense-dense product on A's pattern),
    ``d h = A^T g`` (CSR of the transposed edges), ``d base = g``.

    Shapes: src, dst [E]; alpha [E]; h [N_s, C]; base [N_t, C] -> [N_t, C].
    """

    @staticmethod
    def forward(ctx, src: Tensor, dst: Tensor, alpha: Tensor, h: Tensor,
                base: Tensor) -> Tensor:
        n_dst, n_src = base.size(0), h.size(0)
        ptr = torch._convert_indices_from_coo_to_csr(dst, n_dst)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = torch.addmm(base, _csr(ptr, src, alpha, (n_dst, n_src)), h)
        ctx.save_for_backward(src, dst, alpha, h, ptr)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        src, dst, alpha, h, ptr = ctx.saved_tensors
        n_dst, n_src = grad.size(0), h.size(0)
        g_alpha = g_h = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if ctx.needs_input_grad[2]:
                pattern = _csr(ptr, src, torch.zeros_like(alpha), (n_dst, n_src))
                g_alpha = torch.sparse.sampled_addmm(pattern, grad, h.t(), beta=0.0).values()
            if ctx.needs_input_grad[3]:
                perm = torch.argsort(src, stable=True)
                t_ptr = torch._convert_indices_from_coo_to_csr(src[perm], n_src)
                g_h = _csr(t_ptr, dst[perm], alpha[perm], (n_src, n_dst)) @ grad
        g_base = grad if ctx.needs_input_grad[4] else None
        return None, None, g_alpha, g_h, g_base


def _csr_aggregate(src: Tensor, dst: Tensor, alpha: Tensor, h_src: Tensor,
                   base: Tensor) -> Tensor:
    """``base_i + sum_j alpha_ij h_j`` as one CSR sparse-dense ``addmm``: the attention
    matrix ``[N_t, N_s]`` built from target-sorted edges, no ``[E, C]`` message tensor
    (forward and backward, see :class:`_CSRAggregate`).

    Shapes: src, dst [E] (dst sorted), alpha [E, 1], h_src [N_s, 1, C], base [N_t, 1, C]
    -> [N_t, 1, C].
    """
    n_dst, n_src = base.size(0), h_src.size(0)
    out = _CSRAggregate.apply(src, dst, alpha.reshape(-1), h_src.reshape(n_src, -1),
                              base.reshape(n_dst, -1))
    return out.view(n_dst, 1, -1)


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
    """[N, 3P + C] network input: ``normalise_past(past, past_mask)`` || ``normalise_ctx(ctx)``
    (``past`` / ``past_mask`` default to ``data.past`` / ``data.past_mask``)."""
    from lasil_pyg.features import LAYOUT, normalise_ctx, normalise_past

    past = data.past if past is None else past
    past_mask = data.past_mask if past_mask is None else past_mask
    return torch.cat([normalise_past(past, past_mask),
                      normalise_ctx(data.ctx, layout or LAYOUT)], dim=1)


def scene_edge_inputs(edge_attr: Tensor) -> Tensor:
    """[E, D_e] edge input: relative position / ``POS_SCALE_M`` (+ cos, sin unchanged)."""
    from lasil_pyg.features import POS_SCALE_M

    return torch.cat([edge_attr[:, :2] / POS_SCALE_M, edge_attr[:, 2:]], dim=1)
