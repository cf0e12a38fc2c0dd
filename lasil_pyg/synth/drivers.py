"""The heterogeneous, imperfect driver population of the synthetic data.

Deliberately *not* the IDM form of the SUMO baseline: drivers follow SUMO's Krauss model
with driver imperfection ``sigma``, per-driver sampled acceleration, deceleration, time
headway ``tau``, minimum gap and reaction time (``actionStepLength``), a per-vehicle
desired-speed factor (``speedFactor`` distribution, sampled by SUMO at insertion), gap
acceptance at unsignalised minor links (``impatience``, ``jmTimegapMinor``), and the
SL2015 sublane lane-change model: motorcycles align arbitrarily with a small lateral gap so
they filter between lanes. Sizes are the pNEUMA-like sizes of ``features``.

Each class gets a pool of ``types_per_class`` sampled vTypes inside a ``vTypeDistribution``
whose id is the class's SUMO type name (``car``, ``taxi``, ``motorcycle``, ``bus``,
``MediumVehicle``, ``HeavyVehicle``, as in the Athens demand), so any route file using
those type ids gets the population; SUMO draws one member per vehicle.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lasil_pyg.features import VEHICLE_LENGTH_M, VEHICLE_TYPES, VEHICLE_WIDTH_M

SUMO_TYPE_IDS: tuple[str, ...] = ("car", "taxi", "motorcycle", "bus", "MediumVehicle",
                                  "HeavyVehicle")
"""SUMO type (distribution) id of each ``VEHICLE_TYPES`` entry (the Athens demand's names)."""

_VCLASS = ("passenger", "taxi", "motorcycle", "bus", "delivery", "truck")

# Per class: (mean, sd, lo, hi) of normal draws clipped to [lo, hi].
# accel/decel m/s^2, tau s, minGap m, sigma (Krauss imperfection, 0..1), impatience (0..1:
# how far a driver waiting at a minor link lowers the gap it accepts) and jmTimegapMinor s
# (the time gap accepted in front of a prioritised foe). Headways and standstill gaps are
# the short ones of dense downtown traffic: with longer ones (tau 1.3 s, minGap 2 m, rare
# gap acceptance) the real Athens demand does not fit through its signalised entry links
# (see benchmarks/bench_synth.py).
_CLASS_PARAMS: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "car": {"accel": (2.3, 0.4, 1.4, 3.2), "decel": (4.5, 0.5, 3.5, 5.5),
            "tau": (0.9, 0.15, 0.6, 1.3), "minGap": (1.2, 0.3, 0.8, 2.0),
            "sigma": (0.3, 0.1, 0.05, 0.6), "impatience": (0.5, 0.15, 0.1, 0.9),
            "jmTimegapMinor": (0.8, 0.15, 0.5, 1.2)},
    "taxi": {"accel": (2.6, 0.4, 1.6, 3.4), "decel": (4.8, 0.5, 3.8, 5.8),
             "tau": (0.85, 0.15, 0.6, 1.2), "minGap": (1.1, 0.3, 0.8, 1.8),
             "sigma": (0.3, 0.1, 0.05, 0.6), "impatience": (0.6, 0.15, 0.1, 0.9),
             "jmTimegapMinor": (0.7, 0.15, 0.5, 1.1)},
    "motorcycle": {"accel": (3.2, 0.5, 2.0, 4.2), "decel": (5.5, 0.5, 4.5, 6.5),
                   "tau": (0.7, 0.12, 0.5, 1.0), "minGap": (0.7, 0.2, 0.4, 1.2),
                   "sigma": (0.25, 0.1, 0.05, 0.5), "impatience": (0.6, 0.15, 0.1, 0.9),
                   "jmTimegapMinor": (0.6, 0.15, 0.4, 1.0)},
    "bus": {"accel": (1.2, 0.2, 0.8, 1.6), "decel": (3.5, 0.3, 3.0, 4.0),
            "tau": (1.2, 0.15, 0.9, 1.6), "minGap": (2.5, 0.3, 2.0, 3.0),
            "sigma": (0.3, 0.1, 0.1, 0.5), "impatience": (0.4, 0.15, 0.1, 0.8),
            "jmTimegapMinor": (1.0, 0.15, 0.7, 1.4)},
    "medium_vehicle": {"accel": (1.6, 0.3, 1.0, 2.2), "decel": (4.0, 0.4, 3.2, 4.8),
                       "tau": (1.1, 0.15, 0.8, 1.5), "minGap": (2.3, 0.3, 1.8, 3.0),
                       "sigma": (0.35, 0.1, 0.1, 0.6), "impatience": (0.4, 0.15, 0.1, 0.8),
                       "jmTimegapMinor": (0.9, 0.15, 0.6, 1.3)},
    "heavy_vehicle": {"accel": (1.1, 0.2, 0.7, 1.5), "decel": (3.5, 0.3, 3.0, 4.0),
                      "tau": (1.3, 0.15, 1.0, 1.7), "minGap": (2.5, 0.3, 2.0, 3.0),
                      "sigma": (0.3, 0.1, 0.1, 0.5), "impatience": (0.4, 0.15, 0.1, 0.8),
                      "jmTimegapMinor": (1.0, 0.15, 0.7, 1.4)},
}
# speedFactor distribution per class: SUMO "normc(mean, dev, min, max)", sampled per vehicle.
_SPEED_FACTOR = {"car": (1.0, 0.12, 0.7, 1.3), "taxi": (1.08, 0.12, 0.75, 1.4),
                 "motorcycle": (1.15, 0.15, 0.8, 1.6), "bus": (0.85, 0.08, 0.65, 1.0),
                 "medium_vehicle": (0.92, 0.1, 0.7, 1.15),
                 "heavy_vehicle": (0.85, 0.08, 0.65, 1.0)}
# Reaction time: actionStepLength = k * step_length with k drawn from these weights (k=1..2).
_ACTION_K_WEIGHTS = (0.7, 0.3)


def population_spec(step_length: float) -> dict:
    """The distributions the pool is drawn from (written into the dataset manifest)."""
    return {
        "car_following": "Krauss (sigma imperfection)",
        "junction": "impatience + jmTimegapMinor (gap acceptance at minor links)",
        "lane_change": "SL2015 (sublane)",
        "clipped_normal_mean_sd_lo_hi": _CLASS_PARAMS,
        "speed_factor_normc": _SPEED_FACTOR,
        "action_step_length": {"k_times_step": list(range(1, len(_ACTION_K_WEIGHTS) + 1)),
                               "weights": list(_ACTION_K_WEIGHTS),
                               "step_length": step_length},
        "tau_rule": "tau >= actionStepLength + step_length (no headway below the step)",
        "size_m": {t: [VEHICLE_LENGTH_M[i], VEHICLE_WIDTH_M[i]]
                   for i, t in enumerate(VEHICLE_TYPES)},
        "motorcycle_lateral": {"latAlignment": "arbitrary", "minGapLat": 0.25,
                               "maxSpeedLat": 1.5, "lcSublane": 4.0},
        "other_lateral": {"latAlignment": "center", "minGapLat": 0.6, "maxSpeedLat": 1.0},
    }


def _clipped(rng: np.random.Generator, spec: tuple[float, float, float, float], n: int):
    m, s, lo, hi = spec
    return np.clip(rng.normal(m, s, n), lo, hi)


def sample_population(rng: np.random.Generator, types_per_class: int,
                      step_length: float) -> list[dict]:
    """Draw ``types_per_class`` vTypes per class; returns their attribute dicts (strings).

    Every dict has ``id``, ``class`` (normalised type) and the SUMO ``vType`` attributes.
    """
    out = []
    for c, name in enumerate(VEHICLE_TYPES):
        p = _CLASS_PARAMS[name]
        n = types_per_class
        draws = {k: _clipped(rng, spec, n) for k, spec in p.items()}
        ks = rng.choice(np.arange(1, len(_ACTION_K_WEIGHTS) + 1), size=n,
                        p=np.array(_ACTION_K_WEIGHTS))
        sf = _SPEED_FACTOR[name]
        moto = name == "motorcycle"
        for j in range(n):
            asl = round(float(ks[j]) * step_length, 6)
            tau = max(float(draws["tau"][j]), asl + step_length)
            attrs = {
                "id": f"{SUMO_TYPE_IDS[c]}__{j:02d}",
                "class": name,
                "vClass": _VCLASS[c],
                "length": f"{VEHICLE_LENGTH_M[c]:.2f}",
                "width": f"{VEHICLE_WIDTH_M[c]:.2f}",
                "carFollowModel": "Krauss",
                "accel": f"{draws['accel'][j]:.3f}",
                "decel": f"{draws['decel'][j]:.3f}",
                "emergencyDecel": "9.0",
                "sigma": f"{draws['sigma'][j]:.3f}",
                "tau": f"{tau:.3f}",
                "minGap": f"{draws['minGap'][j]:.3f}",
                "actionStepLength": f"{asl:g}",
                "speedFactor": f"normc({sf[0]},{sf[1]},{sf[2]},{sf[3]})",
                "laneChangeModel": "SL2015",
                "latAlignment": "arbitrary" if moto else "center",
                "minGapLat": "0.25" if moto else "0.6",
                "maxSpeedLat": "1.5" if moto else "1.0",
                "lcSublane": "4.0" if moto else "1.0",
                "lcPushy": "0.4" if moto else "0.1",
                "lcAssertive": "1.5" if moto else "1.0",
                "lcImpatience": f"{rng.uniform(0.0, 0.6):.3f}",
                "impatience": f"{draws['impatience'][j]:.3f}",
                "jmTimegapMinor": f"{draws['jmTimegapMinor'][j]:.3f}",
            }
            out.append(attrs)
    return out


def write_vtypes(path: Path, pool: list[dict]) -> Path:
    """Write the pool as one ``vTypeDistribution`` per class (id = SUMO type name)."""
    lines = ["<additional>"]
    for c, name in enumerate(VEHICLE_TYPES):
        lines.append(f'    <vTypeDistribution id="{SUMO_TYPE_IDS[c]}">')
        for a in pool:
            if a["class"] != name:
                continue
            attrs = " ".join(f'{k}="{v}"' for k, v in a.items() if k != "class")
            lines.append(f"        <vType {attrs} probability=\"1\"/>")
        lines.append("    </vTypeDistribution>")
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n")
    return path


def class_of_sumo_type(type_id: str) -> int:
    """SUMO vType id (pool member ``car__03`` or class id ``car``) -> ``VEHICLE_TYPES`` code."""
    base = type_id.split("__", 1)[0]
    if base in SUMO_TYPE_IDS:
        return SUMO_TYPE_IDS.index(base)
    from lasil_pyg.data.pneuma import vehicle_type_code

    return vehicle_type_code(base)
