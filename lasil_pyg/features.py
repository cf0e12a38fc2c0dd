"""The one place where the scene feature layout is defined.

Every per-agent feature of a scene graph (:mod:`lasil_pyg.scene`) is expressed in the
agent's own frame: origin = current position (+ optional Gaussian noise), x-axis pointing
from the origin to the agent's destination. Models, the simulator and the data module all
read slices from :data:`LAYOUT`; a prepared cache and a checkpoint store
``FEATURE_LAYOUT_VERSION`` and refuse to mix versions.

Scene attributes (``N`` agents, ``E`` edges), units SI (m, s):

============== ================ ==========================================================
name           shape            meaning
============== ================ ==========================================================
past           [N, P, 2]        past positions, oldest first, last = current (P = 10)
past_mask      [N, P] bool      True where the past position was observed
ctx            [N, C]           context s_c, columns given by ``LAYOUT.ctx_slices``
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

Context ``ctx`` columns (C = 104 with the defaults):

- ``type``: one-hot over the 6 vehicle types;
- ``waypoints``: W = 30 route points ahead, each (x, y, road width), flattened
  waypoint-major: ``[x0, y0, w0, x1, y1, w1, ...]``;
- ``light``: state one-hot (none, red, green), time since the last change (s),
  cycle length (s), green duration (s); zeros for the times when there is no light;
- ``destination``: (x, y) of the destination in the agent frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported lazily: road/data tools must not pay for it
    import torch

FEATURE_LAYOUT_VERSION = 1

from lasil_pyg.constants import (  # noqa: E402, F401  (re-exported)
    LIGHT_GREEN,
    LIGHT_NONE,
    LIGHT_RED,
    PNEUMA_TYPE_NAMES,
    POS_SCALE_M,
    STEP_DT,
    TIME_SCALE_S,
    VEHICLE_LENGTH_M,
    VEHICLE_TYPES,
    VEHICLE_WIDTH_M,
    WIDTH_SCALE_M,
)


@dataclass(frozen=True)
class FeatureLayout:
    """Sizes and column slices of the scene features (see module docstring)."""

    n_past: int = 10
    n_future: int = 10
    n_waypoints: int = 30
    n_types: int = len(VEHICLE_TYPES)
    edge_heading: bool = False
    version: int = FEATURE_LAYOUT_VERSION

    @property
    def ctx_slices(self) -> dict[str, slice]:
        t = self.n_types
        w = t + 3 * self.n_waypoints
        return {
            "type": slice(0, t),
            "waypoints": slice(t, w),
            "light": slice(w, w + 6),
            "destination": slice(w + 6, w + 8),
        }

    @property
    def ctx_dim(self) -> int:
        return self.n_types + 3 * self.n_waypoints + 6 + 2

    @property
    def past_dim(self) -> int:
        """Width of the flattened, normalised past fed to networks: positions + mask."""
        return 3 * self.n_past

    @property
    def edge_dim(self) -> int:
        return 4 if self.edge_heading else 2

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
        """Raise a clear error when a stored layout (cache, checkpoint) differs from this one."""
        mine = self.to_dict()
        diff = {k: (other.get(k), v) for k, v in mine.items() if other.get(k) != v}
        if diff:
            lines = ", ".join(f"{k}: stored {a!r} vs expected {b!r}" for k, (a, b) in diff.items())
            raise ValueError(f"{where}: feature layout mismatch ({lines})")


LAYOUT = FeatureLayout()


def _signed_log(x: torch.Tensor, scale: float) -> torch.Tensor:
    import torch

    return torch.sign(x) * torch.log1p(x.abs() / scale)


def normalise_past(past: torch.Tensor, past_mask: torch.Tensor) -> torch.Tensor:
    """[N, P, 2] past (m), [N, P] mask -> [N, 3P] network input (scaled xy, zeroed, + mask)."""
    import torch

    m = past_mask.to(past.dtype)
    xy = past / POS_SCALE_M * m.unsqueeze(-1)
    return torch.cat([xy.flatten(1), m], dim=1)


def normalise_ctx(ctx: torch.Tensor, layout: FeatureLayout = LAYOUT) -> torch.Tensor:
    """[N, C] context in SI units -> [N, C] network input with fixed scales."""
    sl = layout.ctx_slices
    out = ctx.clone()
    wp = out[:, sl["waypoints"]].view(ctx.shape[0], layout.n_waypoints, 3)
    wp[..., :2] = _signed_log(wp[..., :2], POS_SCALE_M)
    wp[..., 2] = wp[..., 2] / WIDTH_SCALE_M
    light = out[:, sl["light"]]
    light[:, 3:] = light[:, 3:] / TIME_SCALE_S
    out[:, sl["destination"]] = _signed_log(out[:, sl["destination"]], POS_SCALE_M)
    return out
