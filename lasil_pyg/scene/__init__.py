"""Scene graphs: the feature layout, the period gathers, frames, the neighbour graph and the
scene builders (see docs/architecture.md, "Scene graphs").

=========================  ==============================================================
module                     owns
=========================  ==============================================================
:mod:`.layout`             ``FeatureLayout`` (sizes, named context blocks, pack / unpack,
                           normalisation), ``SceneConfig`` (validated at construction)
:mod:`.gathers`            the torch gathers over a period: history window, waypoints,
                           light state, route-progress update (shared with the simulator
                           and ``prepare``)
:mod:`.frames`             ``world_to_frame`` / ``frame_to_world``, the frame heading
:mod:`.graph`              ``neighbour_graph`` and the edge features
:mod:`.build`              ``build_scene``, ``scene_from_period``, ``reframe``
:mod:`.transforms`         ``NormaliseScene``: the network inputs, as a PyG transform
=========================  ==============================================================

``layout`` and ``gathers`` depend only on :mod:`lasil_pyg.constants` (and torch), so the data
and road layers may use them; the names below load their module on first use, so importing
``lasil_pyg.scene.layout`` costs no torch.
"""

from __future__ import annotations

_LAYOUT = ("FEATURE_LAYOUT_VERSION", "FeatureLayout", "LAYOUT", "SceneConfig", "normalise_ctx",
           "normalise_past")
_FRAMES = ("frame_to_world", "world_to_frame")
_BUILD = ("build_scene", "reframe", "scene_from_period")

__all__ = [*_LAYOUT, *_FRAMES, "neighbour_graph", *_BUILD, "NormaliseScene"]


def __getattr__(name: str):
    if name in _LAYOUT:
        from lasil_pyg.scene import layout as module
    elif name in _FRAMES:
        from lasil_pyg.scene import frames as module
    elif name == "neighbour_graph":
        from lasil_pyg.scene import graph as module
    elif name in _BUILD:
        from lasil_pyg.scene import build as module
    elif name == "NormaliseScene":
        from lasil_pyg.scene import transforms as module
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(module, name)
