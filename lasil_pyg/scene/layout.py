"""The one place where the scene feature layout is defined: :class:`FeatureLayout` (sizes and
named context blocks, pack / unpack) and :class:`SceneConfig` (how scenes are built).

Every per-agent feature of a scene graph (:mod:`lasil_pyg.scene`) is expressed in the
agent's own frame: origin = current position (+ optional Gaussian noise), x-axis pointing
from the origin to the agent's destination. Models, the simulator and the data module read
the context through :meth:`FeatureLayout.unpack_ctx` / ``ctx_slices`` of the layout they were
configured with; a checkpoint stores ``FeatureLayout.to_dict()`` and refuses another layout.
A prepared cache stores only ``FEATURE_LAYOUT_VERSION``: its arrays do not depend on the
sizes, so one cache serves every layout.

Torch-free at import (the normalisation functions import torch when called), depending only
on :mod:`lasil_pyg.constants`.

Scene attributes (``N`` agents, ``E`` edges), units SI (m, s):

============== ================ ==========================================================
name           shape            meaning
============== ================ ==========================================================
past           [N, P, 2]        past positions, oldest first, last = current (P = n_past)
past_mask      [N, P] bool      True where the past position was observed
ctx            [N, C]           context s_c, named blocks :data:`CTX_BLOCKS`
future         [N, F, 2]        next F positions (targets, experts only; zeros otherwise)
future_mask    [N, F] bool      True where a target exists
origin         [N, 2]           frame origin in network coordinates
heading        [N, 2]           (cos, sin) of the frame x-axis in network coordinates
agent          [N] long         vehicle index within its recording period
vtype          [N] long         index into VEHICLE_TYPES
edge_index     [2, E] long      source j -> target i (neighbours and self loops)
edge_attr      [E, D_e]         source's frame origin in the target's frame (x, y)
                                [+ cos, sin of relative heading when ``edge_heading``]
============== ================ ==========================================================

Context ``ctx`` blocks, in this order (C = 104 with the defaults):

- ``type``: one-hot over the 6 vehicle types;
- ``waypoints``: W = 30 route points ahead, each (x, y, road width), flattened
  waypoint-major: ``[x0, y0, w0, x1, y1, w1, ...]``;
- ``light``: state one-hot (none, red, green), time since the last change (s),
  cycle length (s), green duration (s); zeros for the times when there is no light;
- ``destination``: (x, y) of the destination in the agent frame.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING

from lasil_pyg.constants import (
    LIGHT_CODES,
    POS_SCALE_M,
    TIME_SCALE_S,
    VEHICLE_TYPES,
    WIDTH_SCALE_M,
)

if TYPE_CHECKING:  # torch is imported lazily: road/data tools must not pay for it
    import torch

FEATURE_LAYOUT_VERSION = 1

CTX_BLOCKS = ("type", "waypoints", "light", "destination")
"""Names of the context blocks, in column order."""
LIGHT_BLOCK = LIGHT_CODES + 3
"""Width of the light block: state one-hot + (time since change, cycle, green duration)."""
MAX_WAYPOINT_REACH_M = 1000.0
"""Largest ``n_waypoints * waypoint_spacing`` a scene config may ask for (m)."""


def _int_at_least(owner: str, name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"{owner}.{name} must be an integer >= {lo}, got {value!r}")
    return value


@dataclass(frozen=True)
class FeatureLayout:
    """Sizes and named column blocks of the scene features (see module docstring).

    Validation (``ValueError`` naming the field): ``n_past >= 2`` (the current position plus
    at least one earlier one: velocities need two), ``n_future >= 1``, ``n_waypoints >= 2``
    (the route direction needs two points), ``n_types == len(VEHICLE_TYPES)``, ``version``
    this code's ``FEATURE_LAYOUT_VERSION``.
    """

    n_past: int = 10
    n_future: int = 10
    n_waypoints: int = 30
    n_types: int = len(VEHICLE_TYPES)
    edge_heading: bool = False
    version: int = FEATURE_LAYOUT_VERSION

    def __post_init__(self) -> None:
        _int_at_least("FeatureLayout", "n_past", self.n_past, 2)
        _int_at_least("FeatureLayout", "n_future", self.n_future, 1)
        _int_at_least("FeatureLayout", "n_waypoints", self.n_waypoints, 2)
        if self.n_types != len(VEHICLE_TYPES):
            raise ValueError(f"FeatureLayout.n_types must be {len(VEHICLE_TYPES)} (the vehicle "
                             f"types {list(VEHICLE_TYPES)}), got {self.n_types!r}")
        if self.version != FEATURE_LAYOUT_VERSION:
            raise ValueError(f"FeatureLayout.version {self.version!r} is not this code's "
                             f"{FEATURE_LAYOUT_VERSION}")

    # ------------------------------------------------------------------ blocks
    @cached_property
    def ctx_widths(self) -> dict[str, int]:
        """Width of each context block, in column order."""
        return {"type": self.n_types, "waypoints": 3 * self.n_waypoints,
                "light": LIGHT_BLOCK, "destination": 2}

    @cached_property
    def ctx_slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, width in self.ctx_widths.items():
            out[name] = slice(start, start + width)
            start += width
        return out

    @cached_property
    def ctx_dim(self) -> int:
        return sum(self.ctx_widths.values())

    @property
    def past_dim(self) -> int:
        """Width of the flattened, normalised past fed to networks: positions + mask."""
        return 3 * self.n_past

    @property
    def edge_dim(self) -> int:
        return 4 if self.edge_heading else 2

    def pack_ctx(self, type: torch.Tensor, waypoints: torch.Tensor, light: torch.Tensor,
                 destination: torch.Tensor) -> torch.Tensor:
        """[N, C] context from its blocks: ``type`` [N, T], ``waypoints`` [N, W, 3] (x, y,
        width), ``light`` [N, 6], ``destination`` [N, 2] (one dtype, one device)."""
        import torch

        n = destination.shape[0]
        wp = waypoints.reshape(n, waypoints[0].numel() if n else 3 * self.n_waypoints)
        blocks = {"type": type, "waypoints": wp, "light": light, "destination": destination}
        for name, width in self.ctx_widths.items():
            if tuple(blocks[name].shape) != (n, width):
                raise ValueError(f"pack_ctx: block {name} has shape {list(blocks[name].shape)}, "
                                 f"expected [{n}, {width}] for this layout")
        return torch.cat([blocks[name] for name in self.ctx_widths], dim=1)

    def unpack_ctx(self, ctx: torch.Tensor) -> dict[str, torch.Tensor]:
        """Views of the context's blocks (``waypoints`` as [N, W, 3]); see :meth:`pack_ctx`."""
        if ctx.dim() != 2 or ctx.shape[1] != self.ctx_dim:
            raise ValueError(f"unpack_ctx: ctx has shape {list(ctx.shape)}, expected "
                             f"[N, {self.ctx_dim}] for n_waypoints={self.n_waypoints}")
        sl = self.ctx_slices
        out = {name: ctx[:, s] for name, s in sl.items()}
        out["waypoints"] = out["waypoints"].reshape(ctx.shape[0], self.n_waypoints, 3)
        return out

    @classmethod
    def of_scene(cls, data) -> FeatureLayout:
        """The layout of a scene (batch): sizes from its tensors' shapes.

        Raises:
            ValueError: when the context width is not that of any layout.
        """
        fixed = len(VEHICLE_TYPES) + LIGHT_BLOCK + 2
        extra = int(data.ctx.shape[1]) - fixed
        if extra < 6 or extra % 3:
            raise ValueError(f"scene context width {data.ctx.shape[1]} is not {fixed} + 3 * "
                             "n_waypoints for any n_waypoints >= 2")
        return cls(n_past=int(data.past.shape[1]), n_future=int(data.future.shape[1]),
                   n_waypoints=extra // 3, edge_heading=int(data.edge_attr.shape[-1]) == 4)

    # ------------------------------------------------------------------ stamps
    def to_dict(self) -> dict:
        return {
            "version": self.version,
            "n_past": self.n_past,
            "n_future": self.n_future,
            "n_waypoints": self.n_waypoints,
            "n_types": self.n_types,
            "edge_heading": self.edge_heading,
        }

    def check_compatible(self, other: dict, where: str) -> None:
        """Raise a clear error when a stored layout (checkpoint, cache) differs from this one.

        ``version`` must be stored and equal; the sizes are compared where they are stored (a
        cache stores only the version: its arrays serve every size).
        """
        mine = self.to_dict()
        keys = ["version", *(k for k in mine if k != "version" and k in other)]
        diff = {k: (other.get(k), mine[k]) for k in keys if other.get(k) != mine[k]}
        if diff:
            lines = ", ".join(f"{k}: stored {a!r} vs expected {b!r}" for k, (a, b) in diff.items())
            raise ValueError(f"{where}: feature layout mismatch ({lines})")

    # ------------------------------------------------------------ normalisation
    def normalise_past(self, past: torch.Tensor, past_mask: torch.Tensor) -> torch.Tensor:
        """[N, P, 2] past (m), [N, P] mask -> [N, 3P] network input (scaled xy, zeroed, +
        mask)."""
        import torch

        return torch.cat(self.normalise_past_blocks(past, past_mask), dim=1)

    def normalise_past_blocks(self, past: torch.Tensor,
                              past_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two blocks of :meth:`normalise_past`, not yet concatenated: [N, 2P] scaled,
        zeroed xy and [N, P] mask (a caller appending more columns concatenates once)."""
        m = past_mask.to(past.dtype)
        xy = past / POS_SCALE_M * m.unsqueeze(-1)
        return xy.flatten(1), m

    def normalise_ctx(self, ctx: torch.Tensor) -> torch.Tensor:
        """[N, C] context in SI units -> [N, C] network input with fixed scales (signed log of
        positions, widths / 10 m, light times / 90 s).

        Computed as one division of the whole context by a per-column divisor row (1 for the
        one-hot columns, exact) and the signed log of the position columns, gathered into one
        contiguous block (:func:`_ctx_scales`): the same float operations on every element as
        unpacking the blocks, scaling each and packing them again, in 7 ops instead of ~20
        (the strided block views made each elementwise op slow, too). Bit-equal to the
        blockwise form (``tests/test_policy_inference_speed.py``)."""
        if ctx.dim() != 2 or ctx.shape[1] != self.ctx_dim:
            self.unpack_ctx(ctx)  # raises the shape error
        div, log_cols = _ctx_scales(self, ctx.dtype, ctx.device)
        out = ctx / div
        logs = _signed_log(ctx.index_select(1, log_cols), POS_SCALE_M)
        # scatter_ with a broadcast index: ~2x faster than index_copy_ along dim 1 here
        return out.scatter_(1, log_cols.expand(ctx.shape[0], -1), logs)

    def normalise_edges(self, edge_attr: torch.Tensor) -> torch.Tensor:
        """[E, D_e] edge input: relative position / ``POS_SCALE_M`` (+ cos, sin unchanged)."""
        import torch

        if edge_attr.shape[-1] == 2:  # no heading columns: one op, no concatenation
            return edge_attr / POS_SCALE_M
        return torch.cat([edge_attr[:, :2] / POS_SCALE_M, edge_attr[:, 2:]], dim=1)


@lru_cache(maxsize=64)
def _ctx_scales(layout: FeatureLayout, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(div [C], log_cols [L])`` of :meth:`FeatureLayout.normalise_ctx`: the divisor of each
    context column (``POS_SCALE_M`` for the signed-log position columns, whose quotient is
    overwritten, ``WIDTH_SCALE_M`` for widths, ``TIME_SCALE_S`` for light times, 1 else) and
    the indices of the position columns (waypoint x, y and destination x, y). Built outside
    inference mode, so training may save them for backward after a simulator run cached
    them; cached per (layout, dtype, device)."""
    import torch

    sl = layout.ctx_slices
    div = [1.0] * layout.ctx_dim
    log_cols = []
    for k in range(layout.n_waypoints):
        x = sl["waypoints"].start + 3 * k
        log_cols += [x, x + 1]
        div[x + 2] = WIDTH_SCALE_M
    log_cols += list(range(sl["destination"].start, sl["destination"].stop))
    for c in range(sl["light"].start + LIGHT_CODES, sl["light"].stop):
        div[c] = TIME_SCALE_S
    for c in log_cols:
        div[c] = POS_SCALE_M
    with torch.inference_mode(False):
        return (torch.tensor(div, dtype=dtype, device=device),
                torch.tensor(log_cols, dtype=torch.long, device=device))


LAYOUT = FeatureLayout()


def _signed_log(x: torch.Tensor, scale: float) -> torch.Tensor:
    import torch

    return torch.sign(x) * torch.log1p(x.abs() / scale)


def normalise_past(past: torch.Tensor, past_mask: torch.Tensor) -> torch.Tensor:
    """[N, P, 2] past (m), [N, P] mask -> [N, 3P] network input (:meth:`FeatureLayout.
    normalise_past`)."""
    return LAYOUT.normalise_past(past, past_mask)


def normalise_ctx(ctx: torch.Tensor, layout: FeatureLayout = LAYOUT) -> torch.Tensor:
    """[N, C] context in SI units -> [N, C] network input (:meth:`FeatureLayout.
    normalise_ctx`)."""
    return layout.normalise_ctx(ctx)


@dataclass
class SceneConfig:
    """How scenes are built; its :attr:`layout` is the feature layout a model is trained with.

    Args:
        n_past: past positions P (current included), 0.4 s apart (>= 2).
        n_future: future target positions F (>= 1).
        n_waypoints: route waypoints W ahead of the current position (>= 2).
        waypoint_spacing: metres between waypoints along the route (> 0; ``n_waypoints *
            waypoint_spacing`` at most :data:`MAX_WAYPOINT_REACH_M`).
        radius: neighbour search radius (m, finite, >= 0).
        max_neighbors: at most this many other agents per receiving agent (>= 0).
        self_loop: add the edge i -> i.
        origin_noise_std: std (m) of the Gaussian noise added to the frame origin (>= 0).
        edge_heading: append (cos, sin) of the relative heading to ``edge_attr``.

    Every rule is checked here, at config time, with a message naming the field.
    """

    n_past: int = 10
    n_future: int = 10
    n_waypoints: int = 30
    waypoint_spacing: float = 3.0
    radius: float = 20.0
    max_neighbors: int = 6
    self_loop: bool = True
    origin_noise_std: float = 0.0
    edge_heading: bool = False

    def __post_init__(self) -> None:
        _int_at_least("SceneConfig", "n_past", self.n_past, 2)
        _int_at_least("SceneConfig", "n_future", self.n_future, 1)
        _int_at_least("SceneConfig", "n_waypoints", self.n_waypoints, 2)
        _int_at_least("SceneConfig", "max_neighbors", self.max_neighbors, 0)
        if not (self.waypoint_spacing > 0 and math.isfinite(self.waypoint_spacing)):
            raise ValueError(f"SceneConfig.waypoint_spacing must be finite and > 0, got "
                             f"{self.waypoint_spacing}")
        reach = self.n_waypoints * self.waypoint_spacing
        if reach > MAX_WAYPOINT_REACH_M:
            raise ValueError(f"SceneConfig: n_waypoints * waypoint_spacing = {reach:g} m exceeds "
                             f"{MAX_WAYPOINT_REACH_M:g} m of route ahead")
        if not (self.radius >= 0 and math.isfinite(self.radius)):
            raise ValueError(f"SceneConfig.radius must be finite and >= 0, got {self.radius}")
        if not (self.origin_noise_std >= 0 and math.isfinite(self.origin_noise_std)):
            raise ValueError(f"SceneConfig.origin_noise_std must be finite and >= 0, got "
                             f"{self.origin_noise_std}")

    @property
    def layout(self) -> FeatureLayout:
        return FeatureLayout(n_past=self.n_past, n_future=self.n_future,
                             n_waypoints=self.n_waypoints, edge_heading=self.edge_heading)

    def check_plan_length(self, n_plan: int, where: str = "SimConfig.n_plan") -> None:
        """Raise when a simulator's LQR plan length differs from the policy's future F."""
        if int(n_plan) != self.n_future:
            raise ValueError(f"{where} = {n_plan} but SceneConfig.n_future = {self.n_future}: "
                             "the LQR smooths the policy's whole planned future")
