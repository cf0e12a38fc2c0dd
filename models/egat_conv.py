"""``EGATConv``: the edge-enhanced graph attention layer of LASIL, as a PyG ``MessagePassing``.

Three ways to evaluate the same function (equal up to float rounding, tested):

- the default node-level rewrite (``fused=True``, ``aggr='add'``): only the attention weights
  and one ``[E, H, C]`` product are edge-level;
- with ``csr=True`` (default), one head and target-sorted edges, in eager mode, the remaining
  edge-level sum as a CSR sparse-dense product with its own backward (``_CSRAggregate``, public
  ``torch.sparse`` API only);
- PyG's literal ``propagate``/``message`` path (``fused=False``; also used by explainers).
"""

from __future__ import annotations

import copy
import warnings
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import Parameter
from torch.nn.parameter import UninitializedParameter
from torch_geometric.nn.conv import MessagePassing
from torch_geometric.nn.dense.linear import Linear
from torch_geometric.nn.inits import glorot, zeros
from torch_geometric.typing import Adj, OptTensor, PairTensor, Size
from torch_geometric.utils import add_self_loops, remove_self_loops, softmax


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
    (the same linear map, split by blocks: ``lin_dst``, ``lin_edge``, ``lin_src``) and the
    attention logit likewise (``att_dst``, ``att_edge``, ``att_src``), so the per-edge cost is
    a sum, not a matmul. With :math:`H` heads, every head has its own :math:`\mathbf{W},
    \mathbf{a}`; outputs are concatenated or averaged. The outer non-linearity :math:`\sigma`
    of the paper is applied by :class:`~lasil_pyg.models.egat.EGAT` (PyG convention:
    convolutions are linear in their output).

    Fused aggregation (``fused=True``, the default, with ``aggr='add'``): the target and edge
    terms are aggregated per node,

    .. math::
        \mathbf{x}^{\prime}_i = \Big(\sum_j \alpha_{ij}\Big) \mathbf{W}_t \mathbf{x}_i
        + \mathbf{W}_e \sum_j \alpha_{ij} \mathbf{e}_{ij}
        + \sum_j \alpha_{ij} \mathbf{W}_s \mathbf{x}_j,

    ``lin_src``, ``lin_dst`` and the node attention logits share one matmul, and with one head
    and ``csr=True`` the last sum is a CSR sparse-dense product (forward and backward without
    any ``[E, C]`` tensor; edges sorted by target, eager mode). Same function as ``fused=False``
    (PyG's literal ``propagate``/``message``, also used automatically by explainers) up to
    float rounding. ``fused`` and ``csr`` are plain attributes and may be switched at any time.
    The fused path runs none of PyG's message-passing hooks; ``fused=False`` is PyG's full
    machinery (hooks, explainers, ``SparseTensor`` / ``torch.sparse`` adjacencies).

    Self loops: the scene graphs already contain ``i -> i`` edges (``edge_attr`` = 0), so
    ``add_self_loops`` defaults to ``False``; set it to ``True`` for graphs without them.

    Lazy initialisation: ``in_channels=-1`` (or ``(-1, -1)``) and ``edge_dim=-1`` take the
    sizes from the first forward call, as PyG's lazy layers do (e.g. for
    :func:`torch_geometric.nn.to_hetero`). TorchScript (``torch.jit.script``) and
    ``torch.compile(fullgraph=True)`` are supported.

    Args:
        in_channels (int or tuple): Size of each input sample, or :obj:`(F_s, F_t)`
            for bipartite graphs; :obj:`-1` for lazy initialisation.
        out_channels (int): Size of each output sample (per head).
        edge_dim (int, optional): Edge feature dimensionality (:obj:`None`: no edge term,
            :obj:`-1`: lazy).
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
        fused (bool, optional): Node-level rewrite of the ``'add'`` aggregation (ignored for
            other aggregations). (default: :obj:`True`)
        csr (bool, optional): With ``fused`` and one head, compute the edge sum as a CSR
            sparse-dense product when the edges are sorted by target (as scene graphs are;
            float32/float64, eager mode; otherwise a scatter). (default: :obj:`True`)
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
        fused: bool = True,
        csr: bool = True,
        **kwargs: Any,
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
        # the node-level rewrite holds for sum aggregation only
        self._sum_aggr = kwargs["aggr"] in ("add", "sum")
        self.fused = bool(fused)
        self.csr = bool(csr)

        src_ch, dst_ch = ((in_channels, in_channels) if isinstance(in_channels, int)
                          else in_channels)
        hc = heads * out_channels
        # W = [W_t | W_e | W_s] applied to [x_i || e_ij || x_j]
        self.lin_dst = Linear(dst_ch, hc, bias=False, weight_initializer="glorot")
        self.lin_src = Linear(src_ch, hc, bias=False, weight_initializer="glorot")
        # a = [a_t | a_e | a_s], one per head, applied to the raw inputs
        self.att_dst = _attention_parameter(heads, dst_ch)
        self.att_src = _attention_parameter(heads, src_ch)
        if edge_dim is not None:
            self.lin_edge = Linear(edge_dim, hc, bias=False, weight_initializer="glorot")
            self.att_edge = _attention_parameter(heads, edge_dim)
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

        if self._lazy():
            self._lazy_handle = self.register_forward_pre_hook(self._initialize_lazy,
                                                               with_kwargs=True)
            self.register_load_state_dict_pre_hook(_materialize_from_state_dict)
        self.reset_parameters()

    # PyG generates a TorchScript-ready ``propagate``/``edge_updater`` per class and writes its
    # source to the temporary folder (one file per class and process, never deleted). A class
    # that defines its own methods is left as it is, so no file is written; TorchScript gets
    # the generated ones through ``__prepare_scriptable__`` (the only path that needs them).
    def propagate(self, edge_index: Adj, size: Size = None, **kwargs: Any) -> Tensor:
        """PyG's :meth:`MessagePassing.propagate` (``message`` + ``'add'`` aggregation)."""
        return MessagePassing.propagate(self, edge_index, size=size, **kwargs)

    def edge_updater(self, edge_index: Adj, size: Size = None, **kwargs: Any) -> Tensor:
        """PyG's :meth:`MessagePassing.edge_updater` (calls :meth:`edge_update`)."""
        return MessagePassing.edge_updater(self, edge_index, size=size, **kwargs)

    def __prepare_scriptable__(self) -> EGATConv:
        """The module ``torch.jit.script`` compiles: a shallow copy under a subclass that keeps
        PyG's generated ``propagate``/``edge_updater`` (their source files are written now)."""
        cls = _scriptable_class(type(self))
        clone = cls.__new__(cls)
        state = {k: copy.copy(v) if isinstance(v, dict) else v for k, v in self.__dict__.items()}
        clone.__setstate__(state)  # MessagePassing.__setstate__ generates the templates
        return clone

    def reset_parameters(self) -> None:
        r"""Resets all learnable parameters (lazy ones are drawn when materialised)."""
        super().reset_parameters()
        # the order of the random draws is part of the seeded behaviour: keep it
        self.lin_dst.reset_parameters()
        self.lin_src.reset_parameters()
        _glorot(self.att_dst)
        _glorot(self.att_src)
        if self.lin_edge is not None:
            self.lin_edge.reset_parameters()
            _glorot(self.att_edge)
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
            x (torch.Tensor or (torch.Tensor, torch.Tensor)): The input node features
                :math:`(|\mathcal{V}|, F_{in})`, or source and target features if bipartite.
            edge_index (torch.Tensor): The edge indices :math:`(2, |\mathcal{E}|)`,
                row 0 = source, row 1 = target.
            edge_attr (torch.Tensor, optional): The edge features :math:`(|\mathcal{E}|, D)`.
            return_attention_weights (bool, optional): If :obj:`True`, also return
                :obj:`(edge_index, attention_weights)` (after any added self loops),
                :math:`((2, |\mathcal{E}|), (|\mathcal{E}|, H))`.

        Returns:
            :math:`(|\mathcal{V}_t|, H F_{out})` (:math:`F_{out}` without :obj:`concat`).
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

        fused = self.fused and self._sum_aggr
        if not torch.jit.is_scripting():  # explainers hook into message(): use propagate
            fused = fused and not self._explain

        merged = False
        if not torch.jit.is_scripting():  # lazy weights are sized by now (forward pre-hook)
            merged = fused and x_src is x_dst
        if merged:
            # one matmul for W_s x, W_t x and both attention logits (same node features)
            hc = H * C
            # zero rows up to a multiple of 16 outputs: MKL's sgemm runs a [N, 1026] output
            # ~1.4x slower than a [N, 1040] one (the same values, bit for bit)
            pad = -(2 * hc + 2 * H) % 16
            weight = torch.cat([self.lin_src.weight, self.lin_dst.weight,
                                self.att_src.view(H, -1), self.att_dst.view(H, -1),
                                self.lin_src.weight.new_zeros(pad, x_src.size(1))], dim=0)
            # one split, not four slices: its backward writes one [N, 2HC + 2H] gradient
            # (a slice's backward zero-fills and adds a full-width one per slice)
            y_src, y_dst, a_src, a_dst, _ = F.linear(x_src, weight).split(
                [hc, hc, H, H, pad], dim=1)
            h_src, h_dst = y_src.view(-1, H, C), y_dst.view(-1, H, C)
        else:
            # per-node attention logits  a_t . x_i  and  a_s . x_j  -> [N, H]
            a_dst = (x_dst.unsqueeze(1) * self.att_dst).sum(dim=-1)
            a_src = (x_src.unsqueeze(1) * self.att_src).sum(dim=-1)
            h_src = self.lin_src(x_src).view(-1, H, C)
            h_dst = self.lin_dst(x_dst).view(-1, H, C)

        inference: tuple[Tensor, Tensor] | None = None
        if not torch.jit.is_scripting():
            if merged and isinstance(edge_index, Tensor) and self._inference_applies(
                    h_src, edge_attr):
                inference = self._inference_aggregate(edge_index, h_src, h_dst, a_src, a_dst,
                                                      edge_attr)
        if inference is not None:
            out, alpha = inference
        elif fused and isinstance(edge_index, Tensor) and edge_index.layout == torch.strided:
            # the fused path computes edges and messages itself (no PyG hooks run, as in
            # PyG's fused layers); alpha is what edge_updater -> edge_update would return
            alpha = self.edge_update(a_src.index_select(0, edge_index[0]),
                                     a_dst.index_select(0, edge_index[1]), edge_attr,
                                     edge_index[1], None, x_dst.size(0))
            autocast = False
            if not torch.jit.is_scripting():
                autocast = torch.is_autocast_enabled(h_src.device.type)
            if autocast:
                out = self._fused_aggregate_full_precision(edge_index, h_src, h_dst,
                                                           edge_attr, alpha)
            else:
                out = self._fused_aggregate(edge_index, h_src, h_dst, edge_attr, alpha)
        else:
            # edge_updater_type: (alpha: PairTensor, edge_attr: OptTensor)
            alpha = self.edge_updater(edge_index, alpha=(a_src, a_dst), edge_attr=edge_attr)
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
            # in place on the inference path's own fresh output (no graph to keep)
            out = out + self.bias if inference is None else out.add_(self.bias)

        if return_attention_weights:
            assert isinstance(edge_index, Tensor)
            return out, (edge_index, alpha)
        return out

    def edge_update(self, alpha_j: Tensor, alpha_i: Tensor, edge_attr: OptTensor,
                    index: Tensor, ptr: OptTensor, dim_size: int | None) -> Tensor:
        r"""Attention weights :math:`(|\mathcal{E}|, H)` from the node logits
        :math:`\mathbf{a}_s^\top \mathbf{x}_j` and :math:`\mathbf{a}_t^\top \mathbf{x}_i`
        (each :math:`(|\mathcal{E}|, H)`) and the edge features."""
        alpha = alpha_i + alpha_j
        if edge_attr is not None and self.att_edge is not None:
            alpha = alpha + (edge_attr.unsqueeze(1) * self.att_edge).sum(dim=-1)
        alpha = F.leaky_relu(alpha, self.negative_slope)
        alpha = softmax(alpha, index, ptr, dim_size)
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)
        return alpha

    def message(self, x_i: Tensor, x_j: Tensor, h_edge: OptTensor, alpha: Tensor) -> Tensor:
        r""":math:`\alpha_{ij} (\mathbf{W}_t \mathbf{x}_i + \mathbf{W}_e \mathbf{e}_{ij} +
        \mathbf{W}_s \mathbf{x}_j)`: :math:`(|\mathcal{E}|, H, C)` from ``x_i``, ``x_j``,
        ``h_edge`` :math:`(|\mathcal{E}|, H, C)` and ``alpha`` :math:`(|\mathcal{E}|, H)`."""
        msg = x_i + x_j
        if h_edge is not None:
            msg = msg + h_edge
        return msg * alpha.unsqueeze(-1)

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
        r"""The ``'add'`` aggregation with at most one edge-level ``[E, H, C]`` tensor.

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
        if not torch.jit.is_scripting() and self._weights_sum_to_one(dst, n_dst):
            base = h_dst  # sum_j alpha_ij = 1 (see _weights_sum_to_one)
        else:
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
                # a contiguous [D, C] operand: through the transposed view autograd's
                # gradients are [C, N] x [N, D] and [N, C] x [C, D] products, ~4-10x slower
                # in MKL than the [D, N] x [N, C] and [N, C] x ([D, C] viewed) it does now
                base = torch.addmm(base.view(n_dst, C), agg.view(n_dst, D),
                                   weight[0].t().contiguous()).view(n_dst, 1, C)
            else:
                base = base + torch.einsum("nhd,hcd->nhc", agg, weight)
        # + sum_j alpha_ij W_s x_j: the only edge-level product
        if not torch.jit.is_scripting() and self._csr_applies(dst, h_src, alpha):
            n_src = h_src.size(0)
            out = _CSRAggregate.apply(src, dst, alpha.reshape(-1), h_src.reshape(n_src, C),
                                      base.reshape(n_dst, C))
            return out.view(n_dst, 1, C)
        msg = (h_src.index_select(0, src) * w).view(-1, H * C)
        return base.view(n_dst, H * C).index_add(0, dst, msg).view(n_dst, H, C)

    def _inference_applies(self, h_src: Tensor, edge_attr: OptTensor) -> bool:
        """Whether :meth:`_inference_aggregate` may run (besides the graph conditions it tests
        itself): no gradient is recorded (``torch.no_grad`` / ``torch.inference_mode``), no
        attention dropout, one head, ``csr``, float32/float64 without autocast, edge
        features (if any) in the node features' dtype, eager mode."""
        if torch.is_grad_enabled() or (self.training and self.dropout > 0):
            return False
        if not (self.heads == 1 and self.csr and h_src.layout == torch.strided
                and h_src.dtype in (torch.float32, torch.float64)):
            return False
        if edge_attr is not None and edge_attr.dtype != h_src.dtype:
            return False
        if torch.is_autocast_enabled(h_src.device.type) or torch.compiler.is_compiling():
            return False
        return True

    def _inference_aggregate(self, edge_index: Tensor, h_src: Tensor, h_dst: Tensor,
                             a_src: Tensor, a_dst: Tensor,
                             edge_attr: OptTensor) -> tuple[Tensor, Tensor] | None:
        r""":meth:`edge_update` + :meth:`_fused_aggregate` (weights summing to one, CSR
        product) for one head without autograd, in 1-D ``[E]`` tensors and fewer ops:
        the edge logit's :math:`\mathbf{a}_e^\top \mathbf{e}_{ij}` as a sum of column
        products (not a broadcast product and a reduction over the short last dimension),
        the softmax's maximum as a segment reduction over the target-sorted edges (exact in
        any order), its sums as the same ``scatter_add_``, one ``bincount`` and one host
        sync for both graph tests, the CSR ``addmm`` called directly. The same float
        operations in the same order as the general path, so bit-equal to it
        (``tests/test_policy_inference_speed.py``; column sums for ``edge_dim <= 4``, the
        reduction otherwise).

        Returns ``(out [N_t, 1, C], alpha [E, 1])``, or None when the edges are not sorted
        by target or some target has no in-edge (the general path then runs).

        Shapes: h_src [N_s, 1, C], h_dst [N_t, 1, C], a_src [N_s, 1], a_dst [N_t, 1],
        edge_attr [E, D].
        """
        kernel = self._attention_kernel(edge_index, h_src, edge_attr)
        if kernel is not None:
            compiled = self._inference_aggregate_compiled(kernel, edge_index, h_src, h_dst,
                                                          a_src, a_dst, edge_attr)
            if compiled is not None:
                return compiled
        src, dst = edge_index[0], edge_index[1]
        n_dst = h_dst.size(0)
        if dst.numel() == 0 or dst.numel() < n_dst:
            return None
        counts = torch.bincount(dst, minlength=n_dst)
        # one host sync for both graph tests
        sorted_ok = (counts > 0).all() & (dst[1:] >= dst[:-1]).all()
        if counts.numel() != n_dst or not bool(sorted_ok):
            return None
        # LeakyReLU(a_t . x_i + a_s . x_j + a_e . e_ij)  [E]
        logit = a_dst[:, 0].index_select(0, dst) + a_src[:, 0].index_select(0, src)
        if edge_attr is not None and self.att_edge is not None:
            att = self.att_edge.view(-1)
            D = edge_attr.size(1)
            if D <= 4:  # the reduction over D <= 4 adds the products in column order too
                term = edge_attr[:, 0] * att[0]
                for k in range(1, D):
                    term = term + edge_attr[:, k] * att[k]
            else:
                term = (edge_attr * att).sum(dim=-1)
            logit = logit.add_(term)
        logit = F.leaky_relu(logit, self.negative_slope, inplace=True)
        # PyG's softmax: exp(l - max) / (sum + 1e-16), per target
        peak = torch.segment_reduce(logit, "max", lengths=counts)
        ex = logit.sub_(peak.index_select(0, dst)).exp_()
        denom = torch.zeros(n_dst, dtype=ex.dtype, device=ex.device).scatter_add_(0, dst, ex)
        alpha = ex.div_(denom.add_(1e-16).index_select(0, dst))
        agg = None
        if self.lin_edge is not None and edge_attr is not None:
            agg = torch.zeros(n_dst, edge_attr.size(1), dtype=alpha.dtype, device=alpha.device)
            agg = agg.index_add_(0, dst, edge_attr * alpha.unsqueeze(-1))
        return self._weighted_sum(h_src, h_dst, src, _ptr_of_counts(counts), alpha, agg)

    def _weighted_sum(self, h_src: Tensor, h_dst: Tensor, src: Tensor, ptr: Tensor,
                      alpha: Tensor, agg: OptTensor) -> tuple[Tensor, Tensor]:
        r"""The inference paths' output from the weights: :math:`W_t x_i` (weights sum to
        one) :math:`+ W_e \sum_j \alpha_{ij} e_{ij}` (``agg`` [N_t, D], None: no edge
        features) :math:`+ \sum_j \alpha_{ij} W_s x_j` (one CSR ``addmm`` with row pointers
        ``ptr``). Returns ``(out [N_t, 1, C], alpha [E, 1])``."""
        C = self.out_channels
        n_dst, n_src = h_dst.size(0), h_src.size(0)
        base = h_dst.view(n_dst, C)
        if agg is not None:
            # the same contiguous [D, C] operand as the general path (bit-equal to it)
            base = torch.addmm(base, agg, self.lin_edge.weight.t().contiguous())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = torch.addmm(base, _csr(ptr, src, alpha, (n_dst, n_src)),
                              h_src.reshape(n_src, C))
        return out.view(n_dst, 1, C), alpha.view(-1, 1)

    def _attention_kernel(self, edge_index: Tensor, h_src: Tensor, edge_attr: OptTensor):
        """The compiled module where :meth:`_inference_aggregate_compiled` may run (built and
        not switched off by ``LASIL_PYG_PURE_SCENE``, float32 CPU tensors, int64 edges, at
        most 4 edge features: the logit's column sums), else None."""
        from lasil_pyg.scene.kernel import scene_kernel

        kernel = scene_kernel()
        if kernel is None:
            return None
        if h_src.dtype != torch.float32 or h_src.device.type != "cpu" \
                or edge_index.dtype != torch.int64 or edge_index.device.type != "cpu":
            return None
        if (edge_attr is None) != (self.lin_edge is None):
            return None
        ok = edge_attr is None or (edge_attr.dim() == 2 and edge_attr.size(1) <= 4
                                   and edge_attr.device.type == "cpu")
        return kernel if ok else None

    def _inference_aggregate_compiled(self, kernel, edge_index: Tensor, h_src: Tensor,
                                      h_dst: Tensor, a_src: Tensor, a_dst: Tensor,
                                      edge_attr: OptTensor) -> tuple[Tensor, Tensor] | None:
        """:meth:`_inference_aggregate` with its edge work compiled
        (``lasil_pyg.scene._frame_kernel``: the logits, the graph tests and the softmax
        maximum in one call, torch's ``exp_``, then the weights and the weighted edge sums
        in one call) and the same two ``addmm``: ~25 small ops fewer, the same float
        operations in the same order, so bit-equal (tests/test_policy_inference_speed.py).
        None when the kernel declines (edges not sorted by target, a target without an
        edge, a logit not finite): the torch ops then run."""
        src, dst = edge_index[0].contiguous(), edge_index[1].contiguous()
        n_dst, n_edges = h_dst.size(0), dst.numel()
        logit = torch.empty(n_edges, dtype=h_src.dtype)
        ptr = torch.empty(n_dst + 1, dtype=torch.int64)
        ea = att = None
        if edge_attr is not None:
            ea = edge_attr.contiguous().numpy()
            att = self.att_edge.detach().reshape(-1).contiguous().numpy()
        if not kernel.attention_logits(a_dst[:, 0].contiguous().numpy(),
                                       a_src[:, 0].contiguous().numpy(), src.numpy(),
                                       dst.numpy(), ea, att, self.negative_slope,
                                       logit.numpy(), ptr.numpy()):
            return None
        alpha = logit.exp_()
        agg = None if ea is None else torch.empty(n_dst, ea.shape[1], dtype=alpha.dtype)
        kernel.attention_weights(alpha.numpy(), ptr.numpy(), ea,
                                 None if agg is None else agg.numpy())
        return self._weighted_sum(h_src, h_dst, src, ptr, alpha, agg)

    def _weights_sum_to_one(self, dst: Tensor, n_dst: int) -> bool:
        """Whether every target's attention weights sum to 1: each target has an in-edge
        (scene graphs have self loops) and no attention dropout runs (PyG's softmax gives
        ``S / (S + 1e-16)`` with ``S >= 1``, i.e. 1 in float32/64). Then ``(sum_j alpha_ij)
        W_t x_i`` is ``W_t x_i``, in value and in gradient (the sum does not depend on the
        logits; the product's gradient to them is zero up to rounding), and the product and
        its backward (three passes over an ``[N, H, C]`` tensor) are skipped. Eager mode only
        (the test reads the data)."""
        if (self.training and self.dropout > 0) or dst.numel() < n_dst:
            return False
        if torch.compiler.is_compiling():
            return False
        return bool((torch.bincount(dst, minlength=n_dst) > 0).all())

    def _csr_applies(self, dst: Tensor, h_src: Tensor, alpha: Tensor) -> bool:
        """Whether the CSR product (:class:`_CSRAggregate`) may run: ``csr``, one head,
        float32/float64 (torch's sparse CSR kernels), edges sorted by target, eager mode
        (the sortedness test reads the data; compiled code keeps the scatter, which the
        compiler fuses)."""
        if not (self.csr and self.heads == 1 and dst.numel() > 0
                and h_src.dtype in (torch.float32, torch.float64)
                and alpha.dtype == h_src.dtype):
            return False
        if torch.compiler.is_compiling():
            return False
        return bool((dst[1:] >= dst[:-1]).all())

    def _lazy(self) -> bool:
        """Whether some weight is still lazily sized (``-1`` channels, no forward yet)."""
        return any(isinstance(w, UninitializedParameter) for w in self._weights())

    def _weights(self) -> list[Tensor]:
        ws = [self.att_dst, self.att_src, self.lin_dst.weight, self.lin_src.weight]
        if self.lin_edge is not None and self.att_edge is not None:
            ws += [self.att_edge, self.lin_edge.weight]
        if self.res is not None:
            ws.append(self.res.weight)
        return ws

    @torch.no_grad()
    def _initialize_lazy(self, module: torch.nn.Module, args: tuple, kwargs: dict) -> None:
        """Forward pre-hook of lazy layers: size every weight from the first inputs (the
        fused path reads ``lin_*.weight`` directly, so PyG's own hooks would not run)."""
        x = kwargs["x"] if "x" in kwargs else args[0]
        x_src, x_dst = (x, x) if isinstance(x, Tensor) else (x[0], x[1])
        edge_attr = kwargs.get("edge_attr", args[2] if len(args) > 2 else None)
        inputs: dict[str, Tensor] = {"src": x_src, "dst": x_dst}
        if edge_attr is not None:
            inputs["edge"] = edge_attr.view(-1, 1) if edge_attr.dim() == 1 else edge_attr
        for key, inp in inputs.items():
            lin, att = getattr(self, f"lin_{key}"), getattr(self, f"att_{key}")
            if lin is not None and isinstance(lin.weight, UninitializedParameter):
                lin.initialize_parameters(lin, (inp,))  # PyG's lazy Linear hook
            if isinstance(att, UninitializedParameter):
                att.materialize((1, self.heads, inp.size(-1)))
                glorot(att)
        if self.res is not None and isinstance(self.res.weight, UninitializedParameter):
            self.res.initialize_parameters(self.res, (x_dst,))
        if not self._lazy():
            self._lazy_handle.remove()

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, "
                f"edge_dim={self.edge_dim}, heads={self.heads})")


def _glorot(att: Tensor | None) -> None:
    """:func:`~torch_geometric.nn.inits.glorot`, skipping not yet materialised (lazy) ones."""
    if att is not None and not isinstance(att, UninitializedParameter):
        glorot(att)


def _attention_parameter(heads: int, channels: int) -> Parameter:
    """``[1, heads, channels]`` attention vector, lazily sized when ``channels <= 0``."""
    if channels > 0:
        return Parameter(torch.empty(1, heads, channels))
    return UninitializedParameter()


def _materialize_from_state_dict(module: EGATConv, state_dict: dict, prefix: str,
                                 *args: Any) -> None:
    """Load-state-dict pre-hook: lazy attention vectors take the stored shapes."""
    for name in ("att_dst", "att_src", "att_edge"):
        att, stored = getattr(module, name), state_dict.get(prefix + name)
        if isinstance(att, UninitializedParameter) and isinstance(stored, Tensor) \
                and not isinstance(stored, UninitializedParameter):
            att.materialize(stored.shape)
    # the lin_* layers materialise in their own loading step; the forward pre-hook then
    # finds nothing left to size and removes itself on the first call


_SCRIPTABLE: dict[type, type] = {}


def _scriptable_class(cls: type) -> type:
    """``cls`` with PyG's own ``propagate``/``edge_updater``, which PyG replaces by generated,
    TorchScript-ready versions the first time an instance is set up (one per process)."""
    if cls not in _SCRIPTABLE:
        _SCRIPTABLE[cls] = type(f"{cls.__name__}Scriptable", (cls,), {
            "__module__": cls.__module__,
            "__doc__": f"TorchScript form of :class:`{cls.__name__}`.",
            "propagate": MessagePassing.propagate,
            "edge_updater": MessagePassing.edge_updater,
            "__prepare_scriptable__": lambda self: self,
        })
    return _SCRIPTABLE[cls]


# ----------------------------------------------------------------------- CSR aggregation
def _csr(ptr: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(ptr, col, values, shape, dtype=values.dtype,
                                       device=values.device, check_invariants=False)


def _row_ptr(row: Tensor, n_rows: int) -> Tensor:
    """CSR row pointers ``[n_rows + 1]`` of row-sorted entries with row indices ``row``."""
    return _ptr_of_counts(torch.bincount(row, minlength=n_rows))


def _ptr_of_counts(counts: Tensor) -> Tensor:
    """CSR row pointers ``[n_rows + 1]`` from the ``[n_rows]`` entries per row."""
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


class _CSRAggregate(torch.autograd.Function):
    r"""``out = base + A h`` with ``A[dst_e, src_e] = alpha_e`` for edges sorted by target, as
    one CSR sparse-dense ``addmm``, and a backward without any ``[E, C]`` tensor either:
    ``d alpha_e = <g_{dst_e}, h_{src_e}>`` (sampled dense-dense product on A's pattern),
    ``d h = A^T g`` (CSR of the transposed edges), ``d base = g``.

    Shapes: src, dst [E] (dst sorted); alpha [E]; h [N_s, C]; base [N_t, C] -> [N_t, C].
    """

    @staticmethod
    def forward(ctx: Any, src: Tensor, dst: Tensor, alpha: Tensor, h: Tensor,
                base: Tensor) -> Tensor:
        n_dst, n_src = base.size(0), h.size(0)
        ptr = _row_ptr(dst, n_dst)
        if ctx.needs_input_grad[2]:
            h = h.contiguous()  # the backward's sampled product would copy it each time
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = torch.addmm(base, _csr(ptr, src, alpha, (n_dst, n_src)), h)
        ctx.save_for_backward(src, dst, alpha, h, ptr)
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple:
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
                at = _csr(_row_ptr(src, n_src), dst[perm], alpha[perm], (n_src, n_dst))
                # beta=0 ignores the uninitialised output (`at @ grad` zero-fills, then copies)
                g_h = grad.new_empty(n_src, grad.size(1)).addmm_(at, grad, beta=0.0)
        g_base = grad if ctx.needs_input_grad[4] else None
        return None, None, g_alpha, g_h, g_base
