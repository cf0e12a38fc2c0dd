"""Road networks, map matching and traffic-light schedules."""

from lasil_pyg.roads.geo import GeoReference
from lasil_pyg.roads.network import RoadNetwork, TLProgram, load_evaluation_edges
from lasil_pyg.roads.schedule import LightSchedule
from lasil_pyg.roads.surface import RoadSurface

__all__ = [
    "GeoReference",
    "LightSchedule",
    "RoadNetwork",
    "RoadSurface",
    "TLProgram",
    "load_evaluation_edges",
]
