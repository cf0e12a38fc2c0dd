"""The drivable-surface protocol used by the simulator and the metrics.

:class:`lasil_pyg.roads.network.RoadNetwork` implements it for SUMO networks;
:class:`lasil_pyg.data.toy.StraightRoad` implements it analytically for tests.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class RoadSurface(Protocol):
    def distance_to_road(self, points: np.ndarray) -> np.ndarray:
        """[N, 2] points (network m) -> [N] distance to the drivable surface (0 inside)."""
        ...

    def project_to_road(self, points: np.ndarray) -> np.ndarray:
        """[N, 2] points -> [N, 2] nearest on-road points (inside points unchanged)."""
        ...
