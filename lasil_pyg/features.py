"""Compatibility names: the constants (:mod:`lasil_pyg.constants`) and the scene feature
layout (:mod:`lasil_pyg.scene.layout`, where ``FeatureLayout``, the attribute table and the
context blocks are defined and documented).

New code imports from those modules; nothing is defined here.
"""

from __future__ import annotations

from lasil_pyg.constants import (  # noqa: F401  (re-exported)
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
from lasil_pyg.scene.layout import (  # noqa: F401  (re-exported)
    FEATURE_LAYOUT_VERSION,
    LAYOUT,
    FeatureLayout,
    normalise_ctx,
    normalise_past,
)
