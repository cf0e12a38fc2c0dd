"""The network inputs of a scene, as a PyG transform: the one place normalisation is applied.

:class:`NormaliseScene` adds ``x`` ([N, 3P + C]: the normalised past and context) and
``edge_input`` ([E, D_e]: the normalised edge features) to a scene or batch, with the fixed
scales of :class:`~lasil_pyg.scene.layout.FeatureLayout` (positions / 20 m, signed log of
route and destination positions, widths / 10 m, light times / 90 s). The scene's own
attributes stay in SI units. :func:`node_inputs` / :func:`edge_inputs` are the same as
functions (a replacement past, e.g. a VAE-augmented one, can be given).
"""

from __future__ import annotations

from torch import Tensor
from torch_geometric.transforms import BaseTransform

from lasil_pyg.scene.layout import FeatureLayout


def node_inputs(data, layout: FeatureLayout | None = None, past: Tensor | None = None,
                past_mask: Tensor | None = None) -> Tensor:
    """[N, 3P + C] normalised past (``past`` / ``past_mask`` default to the scene's) ||
    normalised context."""
    import torch

    lay = FeatureLayout.of_scene(data) if layout is None else layout
    past = data.past if past is None else past
    past_mask = data.past_mask if past_mask is None else past_mask
    # one concatenation of the three blocks (not past || ctx of a past already concatenated)
    xy, mask = lay.normalise_past_blocks(past, past_mask)
    return torch.cat([xy, mask, lay.normalise_ctx(data.ctx)], dim=1)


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
