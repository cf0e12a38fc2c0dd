"""Constants shared by every layer: time step, vehicle types and sizes, light codes, scales.

Imports nothing (not even numpy or torch), so the road, data and synthesis tools can use them
without the scene layout (:mod:`lasil_pyg.scene.layout`) or torch.
"""

from __future__ import annotations

STEP_DT = 0.4
"""Simulation and cache time step in seconds (pNEUMA 0.04 s frames, every 10th)."""

VEHICLE_TYPES: tuple[str, ...] = (
    "car",
    "taxi",
    "motorcycle",
    "bus",
    "medium_vehicle",
    "heavy_vehicle",
)
"""Normalised vehicle type names; the index is the ``vtype`` code everywhere."""

PNEUMA_TYPE_NAMES: tuple[str, ...] = (
    "Car",
    "Taxi",
    "Motorcycle",
    "Bus",
    "Medium Vehicle",
    "Heavy Vehicle",
)
"""Spelling of the same types in raw pNEUMA files (same order as VEHICLE_TYPES)."""

VEHICLE_LENGTH_M: tuple[float, ...] = (4.5, 4.5, 2.2, 12.0, 7.0, 10.0)
VEHICLE_WIDTH_M: tuple[float, ...] = (1.8, 1.8, 0.8, 2.5, 2.2, 2.5)

LIGHT_NONE, LIGHT_RED, LIGHT_GREEN = 0, 1, 2
"""Light state codes (column 0 of ``LightSchedule.state``)."""
LIGHT_CODES = 3
"""Number of light state codes (the one-hot width of the context's light block)."""

# Fixed normalisation applied to the network inputs (features stay in SI units in the scene).
POS_SCALE_M = 20.0
TIME_SCALE_S = 90.0
WIDTH_SCALE_M = 10.0
