"""Road networks, map matching and traffic-light schedules."""

from lasil_pyg.roads.schedule import LightSchedule
from lasil_pyg.roads.surface import RoadSurface

__all__ = ["LightSchedule", "RoadSurface"]
