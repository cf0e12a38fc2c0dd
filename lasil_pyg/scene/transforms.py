"""The network inputs of a scene, as a PyG transform: the one place normalisation is applied.

:class:`NormaliseScene` adds ``x`` ([N, 3P + C]: the normalised past and context) and
``edge_input`` ([E, D_e]: the normalised edge features) to a scene or batch, with the fixed
scales of :class:`~lasil_pyg.scene.layout.FeatureLayout` (positions / 20 m, signed log of
route and destination positions, widths / 10 m, light times / 90 s). The scene's own
attributes stay in SI units. :func:`node_inputs` / :func:`edge_inputs` are the same as
functions (a replacement past, e.g. a VAE-augmented one, can be given).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch_geometric.transforms import BaseTransform

from lasil_pyg.scene.kernel import scene_kernel
from lasil_pyg.scene.layout import POS_SCALE_M, FeatureLayout, _ctx_scales


def node_inputs(data, layout: FeatureLayout | None = None, past: Tensor | None = None,
                past_mask: Tensor | None = None) -> Tensor:
    """[N, 3P + C] normalised past (``past`` / ``past_mask`` default to the scene's) ||
    normalised context."""
    lay = FeatureLayout.of_scene(data) if layout is None else layout
    past = data.past if past is None else past
    past_mask = data.past_mask if past_mask is None else past_mask
    ctx = data.ctx
    kernel = _inputs_kernel(past, past_mask, ctx)
    if kernel is not None:
        out = _node_inputs_compiled(kernel, lay, past, past_mask, ctx)
        if out is not None:
            return out
    # one concatenation of the three blocks (not past || ctx of a past already concatenated)
    xy, mask = lay.normalise_past_blocks(past, past_mask)
    return torch.cat([xy, mask, lay.normalise_ctx(ctx)], dim=1)


def _inputs_kernel(past: Tensor, past_mask: Tensor, ctx: Tensor):
    """The compiled kernel where :func:`node_inputs` may use it (built, not switched off
    by ``LASIL_PYG_PURE_SCENE``, no gradient recorded, float32 CPU tensors of the right
    ranks; shapes are checked by the kernel), else None."""
    kernel = scene_kernel()
    if kernel is None or torch.is_grad_enabled():
        return None
    ok = (past.dtype == ctx.dtype == torch.float32 and past_mask.dtype == torch.bool
          and past.device.type == ctx.device.type == past_mask.device.type == "cpu"
          and past.dim() == 3 and ctx.dim() == 2)
    return kernel if ok else None


def _node_inputs_compiled(kernel, lay: FeatureLayout, past: Tensor, past_mask: Tensor,
                          ctx: Tensor) -> Tensor | None:
    """:func:`node_inputs` in three calls (the compiled blocks, torch's ``log1p`` on the
    signed-log columns, their signs), the same values bit for bit
    (tests/test_policy_inference_speed.py); None when a signed-log column is not finite or
    a shape is off (the torch ops then run, and name the problem)."""
    if ctx.shape[1] != lay.ctx_dim or past.shape[1:] != (lay.n_past, 2) \
            or past_mask.shape != past.shape[:2] or ctx.shape[0] != past.shape[0]:
        return None
    div, log_cols = _ctx_scales(lay, ctx.dtype, ctx.device)
    n, P = past.shape[0], lay.n_past
    out = torch.empty(n, 3 * P + lay.ctx_dim, dtype=ctx.dtype)
    logs = torch.empty(n, log_cols.shape[0], dtype=ctx.dtype)
    ctx_np = ctx.contiguous().numpy()
    if not kernel.node_inputs(past.contiguous().numpy(), past_mask.contiguous().numpy(),
                              ctx_np, div.numpy(), log_cols.numpy(), POS_SCALE_M,
                              out.numpy(), logs.numpy()):
        return None
    torch.log1p(logs, out=logs)
    kernel.signed_logs(ctx_np, log_cols.numpy(), logs.numpy(), out.numpy(), 3 * P)
    return out


def edge_inputs(data, layout: FeatureLayout | None = None) -> Tensor:
    """[E, D_e] normalised edge features."""
    lay = FeatureLayout.of_scene(data) if layout is None else layout
    return lay.normalise_edges(data.edge_attr)


class NormaliseScene(BaseTransform):
    """Adds ``x`` (:func:`node_inputs`) and ``edge_input`` (:func:`edge_inputs`) to a scene.

    Args:
        layout: the scenes' layout (default: read from each scene's shapes).
    """

    def __init__(self, layout: FeatureLayout | None = None):
        self.layout = layout

    def forward(self, data):
        data.x = node_inputs(data, self.layout)
        data.edge_input = edge_inputs(data, self.layout)
        return data

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.layout!r})"
