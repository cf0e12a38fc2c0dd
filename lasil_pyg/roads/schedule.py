"""Per-edge traffic-light schedules, the form the scene builder and simulator consume.

A schedule assigns every network edge (index into ``RoadNetwork.edge_ids``) either no light
or one fixed-time signal with a single green window per cycle. Times are *period time*:
seconds since the start of the recording period's raw file (``time`` column of pNEUMA),
which is also ``step * STEP_DT`` in the prepared cache.

The state at time ``t`` of an edge with ``cycle > 0``::

    phase = (t - green_start) mod cycle
    green  if phase <  green_duration   (time since change = phase)
    red    otherwise                    (time since change = phase - green_duration)

Producers: :func:`lasil_pyg.roads.lights.schedule_from_network` (SUMO ``tlLogic``, the
ground truth of synthetic data and of the per-period Athens nets) and
:func:`lasil_pyg.roads.lights.estimate_schedule` (from observed start/stop events).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class LightSchedule:
    """Fixed-time light per edge.

    Attributes (``E`` = number of edges of the network):
        cycle: [E] float32, cycle length in s; 0 means the edge has no light.
        green_start: [E] float32, a period time (s) at which a green window starts.
        green_duration: [E] float32, length of the green window in s (< cycle).
        unknown: [E] bool, the edge is signalised but its schedule could not be estimated
            (``cycle`` is 0 there). :meth:`state` still reports such an edge as
            ``LIGHT_NONE`` (the context block has no "unknown" code yet); consumers that
            must not treat it as "no light" read this mask.
    """

    cycle: np.ndarray
    green_start: np.ndarray
    green_duration: np.ndarray
    unknown: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.cycle = np.asarray(self.cycle, dtype=np.float32)
        self.green_start = np.asarray(self.green_start, dtype=np.float32)
        self.green_duration = np.asarray(self.green_duration, dtype=np.float32)
        n = len(self.cycle)
        if len(self.green_start) != n or len(self.green_duration) != n:
            raise ValueError("LightSchedule: cycle, green_start, green_duration differ in length")
        self.unknown = np.zeros(n, dtype=bool) if self.unknown is None else \
            np.asarray(self.unknown, dtype=bool)
        if len(self.unknown) != n:
            raise ValueError("LightSchedule: unknown differs in length from cycle")
        if (self.unknown & (self.cycle > 0)).any():
            raise ValueError("LightSchedule: an edge is both unknown and scheduled")
        for name in ("cycle", "green_start", "green_duration"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"LightSchedule: non-finite values in {name}")
        if (self.cycle < 0).any():
            raise ValueError("LightSchedule: negative cycle length")

    @classmethod
    def empty(cls, n_edges: int) -> LightSchedule:
        z = np.zeros(n_edges, dtype=np.float32)
        return cls(z, z.copy(), z.copy())

    @property
    def n_edges(self) -> int:
        return len(self.cycle)

    @property
    def has_light(self) -> np.ndarray:
        return self.cycle > 0

    def state(self, edge, t: float | np.ndarray):
        """Light features of edges at period time ``t``.

        Args:
            edge: [N] int edge indices (numpy or torch); outside ``[0, E)`` (``-1`` = unknown
                edge) gives "no light".
            t: scalar or [N] period time in s.

        Returns:
            [N, 4] float32 (state code LIGHT_NONE/RED/GREEN, time since last change,
            cycle length, green duration); the three times are 0 where there is no light.
            A numpy array for numpy input, a tensor on ``edge``'s device for a tensor.
            Computed by :func:`lasil_pyg.scene.gathers.light_state` (the simulator's).
        """
        import torch

        from lasil_pyg.scene.gathers import LightArrays, as_tensor

        if isinstance(edge, torch.Tensor):
            return LightArrays.of(self, edge.device).state(edge, t)
        e = as_tensor(np.ascontiguousarray(edge, dtype=np.int64))
        tt = t if np.ndim(t) == 0 else as_tensor(np.asarray(t, dtype=np.float64))
        return LightArrays.of(self).state(e, tt).numpy()

    def save(self, path: str | Path) -> None:
        extra = {"unknown": self.unknown} if self.unknown.any() else {}
        np.savez(path, cycle=self.cycle, green_start=self.green_start,
                 green_duration=self.green_duration, **extra)

    @classmethod
    def load(cls, path: str | Path) -> LightSchedule:
        try:
            with np.load(path) as f:
                return cls(f["cycle"], f["green_start"], f["green_duration"],
                           f["unknown"] if "unknown" in f.files else None)
        except (OSError, KeyError, ValueError) as err:
            raise ValueError(f"{path}: not a valid light schedule ({err})") from err
