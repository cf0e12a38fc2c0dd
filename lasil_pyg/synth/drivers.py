"""The heterogeneous, imperfect driver population of the synthetic data.

Deliberately *not* the IDM form of the SUMO baseline (nor any IDM-family model: ``IDM``,
``IDMM``, ``EIDM``): every driver of the pool follows one of several SUMO car-following
models of different families (:data:`CAR_FOLLOW_MODELS`):

- ``Krauss``: safe-speed model with driver imperfection ``sigma`` (random dawdling);
- ``W99``: Wiedemann's 1999 psycho-physical model (10 parameters ``minGap`` = CC0,
  ``cc1`` .. ``cc9``): perception thresholds, following oscillation, drift;
- ``Wiedemann``: the original psycho-physical model (``security``, ``estimation``);
- ``BKerner``: Kerner's three-phase model (synchronised-flow parameters ``k``, ``phi``);
- ``PWagner2009``: Wagner's action-point model (acceleration held between random action
  points, ``apProb`` per s, acceleration noise ``sigma``, last-moment headway ``tauLast``).

The model mix depends on the vehicle class (:data:`MODEL_MIX`). Every pool member also has
its own acceleration, deceleration, time headway ``tau``, minimum gap, reaction time
(``actionStepLength``, 1-3 SUMO steps), desired-speed factor distribution (``speedFactor``,
sampled by SUMO per vehicle), gap acceptance at unsignalised minor links (``impatience``,
``jmTimegapMinor``) and lane-change style (SL2015 sublane model: ``lcStrategic``,
``lcCooperative``, ``lcSpeedGain``, ``lcKeepRight``, ``lcAssertive``, ``lcPushy``,
``lcImpatience``; no lateral imperfection ``lcSigma``, which made side collisions
on the Athens demand). A latent per-driver aggressiveness ``style`` (standard
normal) shifts these draws together (more acceleration, shorter headways and gaps, more
speed-gain lane changes and a higher desired speed), so traits are correlated as in real
populations. Motorcycles align arbitrarily in the lane with a small lateral gap and a high
lateral speed, so they filter between cars. Sizes are the pNEUMA-like sizes of ``features``.

Each class gets a pool of ``types_per_class`` sampled vTypes inside a ``vTypeDistribution``
whose id is the class's SUMO type name (``car``, ``taxi``, ``motorcycle``, ``bus``,
``MediumVehicle``, ``HeavyVehicle``, as in the Athens demand), so any route file using
those type ids gets the population; SUMO draws one member per vehicle. Models are given to
the members by quota (largest remainder of ``mix x types_per_class``, at least one member
per model of positive weight when the pool is large enough), in a seeded random order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lasil_pyg.features import VEHICLE_LENGTH_M, VEHICLE_TYPES, VEHICLE_WIDTH_M

SUMO_TYPE_IDS: tuple[str, ...] = ("car", "taxi", "motorcycle", "bus", "MediumVehicle",
                                  "HeavyVehicle")
"""SUMO type (distribution) id of each ``VEHICLE_TYPES`` entry (the Athens demand's names)."""

CAR_FOLLOW_MODELS: tuple[str, ...] = ("Krauss", "W99", "Wiedemann", "BKerner", "PWagner2009")
"""SUMO car-following models the population is drawn from (no IDM-family model)."""

IDM_FAMILY: frozenset[str] = frozenset({"IDM", "IDMM", "EIDM"})
"""Models of the SUMO baseline's family, never used by the generator."""

META_KEYS: frozenset[str] = frozenset({"class", "style"})
"""Keys of a pool member that are not SUMO ``vType`` attributes."""

_VCLASS = ("passenger", "taxi", "motorcycle", "bus", "delivery", "truck")

# Share of the pool following each model, per class.
MODEL_MIX: dict[str, dict[str, float]] = {
    "car": {"Krauss": 0.3, "W99": 0.25, "PWagner2009": 0.2, "BKerner": 0.15, "Wiedemann": 0.1},
    "taxi": {"Krauss": 0.3, "W99": 0.25, "PWagner2009": 0.2, "BKerner": 0.15,
             "Wiedemann": 0.1},
    "motorcycle": {"Krauss": 0.35, "W99": 0.25, "PWagner2009": 0.25, "BKerner": 0.15},
    "bus": {"Krauss": 0.5, "PWagner2009": 0.25, "W99": 0.25},
    "medium_vehicle": {"Krauss": 0.4, "PWagner2009": 0.3, "W99": 0.3},
    "heavy_vehicle": {"Krauss": 0.5, "PWagner2009": 0.25, "W99": 0.25},
}

# Per class: (mean, sd, lo, hi) of normal draws clipped to [lo, hi] shared by all models.
# accel/decel m/s^2, tau s, minGap m, impatience (0..1: how far a driver waiting at a minor
# link lowers the gap it accepts) and jmTimegapMinor s (the time gap accepted in front of a
# prioritised foe). Headways and standstill gaps are the short ones of dense downtown
# traffic: with longer ones (tau 1.3 s, minGap 2 m, rare gap acceptance) the real Athens
# demand does not fit through its signalised entry links (see benchmarks/bench_synth.py).
_CLASS_PARAMS: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "car": {"accel": (2.3, 0.4, 1.4, 3.2), "decel": (4.5, 0.5, 3.5, 5.5),
            "tau": (0.9, 0.15, 0.6, 1.3), "minGap": (1.2, 0.3, 0.8, 2.0),
            "impatience": (0.5, 0.15, 0.1, 0.9), "jmTimegapMinor": (0.8, 0.15, 0.5, 1.2)},
    "taxi": {"accel": (2.6, 0.4, 1.6, 3.4), "decel": (4.8, 0.5, 3.8, 5.8),
             "tau": (0.85, 0.15, 0.6, 1.2), "minGap": (1.1, 0.3, 0.8, 1.8),
             "impatience": (0.6, 0.15, 0.1, 0.9), "jmTimegapMinor": (0.7, 0.15, 0.5, 1.1)},
    "motorcycle": {"accel": (3.2, 0.5, 2.0, 4.2), "decel": (5.5, 0.5, 4.5, 6.5),
                   "tau": (0.7, 0.12, 0.5, 1.0), "minGap": (0.7, 0.2, 0.4, 1.2),
                   "impatience": (0.6, 0.15, 0.1, 0.9),
                   "jmTimegapMinor": (0.6, 0.15, 0.4, 1.0)},
    "bus": {"accel": (1.2, 0.2, 0.8, 1.6), "decel": (3.5, 0.3, 3.0, 4.0),
            "tau": (1.2, 0.15, 0.9, 1.6), "minGap": (2.5, 0.3, 2.0, 3.0),
            "impatience": (0.4, 0.15, 0.1, 0.8), "jmTimegapMinor": (1.0, 0.15, 0.7, 1.4)},
    "medium_vehicle": {"accel": (1.6, 0.3, 1.0, 2.2), "decel": (4.0, 0.4, 3.2, 4.8),
                       "tau": (1.1, 0.15, 0.8, 1.5), "minGap": (2.3, 0.3, 1.8, 3.0),
                       "impatience": (0.4, 0.15, 0.1, 0.8),
                       "jmTimegapMinor": (0.9, 0.15, 0.6, 1.3)},
    "heavy_vehicle": {"accel": (1.1, 0.2, 0.7, 1.5), "decel": (3.5, 0.3, 3.0, 4.0),
                      "tau": (1.3, 0.15, 1.0, 1.7), "minGap": (2.5, 0.3, 2.0, 3.0),
                      "impatience": (0.4, 0.15, 0.1, 0.8),
                      "jmTimegapMinor": (1.0, 0.15, 0.7, 1.4)},
}
# Krauss imperfection per class (the sigma of the earlier all-Krauss population).
_KRAUSS_SIGMA = {"car": (0.3, 0.1, 0.05, 0.6), "taxi": (0.3, 0.1, 0.05, 0.6),
                 "motorcycle": (0.25, 0.1, 0.05, 0.5), "bus": (0.3, 0.1, 0.1, 0.5),
                 "medium_vehicle": (0.35, 0.1, 0.1, 0.6), "heavy_vehicle": (0.3, 0.1, 0.1, 0.5)}
# Model-specific parameters (mean, sd, lo, hi), the same for every class. W99's cc1 (time
# headway) is the member's tau, its cc8 (standstill acceleration) the member's accel.
_MODEL_PARAMS: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "Krauss": {},
    "W99": {"cc2": (4.0, 1.5, 1.5, 8.0), "cc3": (-10.0, 2.0, -14.0, -6.0),
            "cc4": (-0.3, 0.1, -0.6, -0.1), "cc5": (0.3, 0.1, 0.1, 0.6),
            "cc6": (6.0, 1.5, 3.0, 9.0), "cc7": (0.25, 0.08, 0.1, 0.45),
            "cc9": (1.5, 0.3, 0.8, 2.2)},
    "Wiedemann": {"security": (0.5, 0.2, 0.1, 0.9), "estimation": (0.5, 0.2, 0.1, 0.9)},
    "BKerner": {"k": (0.5, 0.15, 0.2, 0.9), "phi": (1.0, 0.3, 0.5, 2.0)},
    "PWagner2009": {"tauLast": (0.5, 0.1, 0.4, 0.8), "apProb": (3.0, 0.5, 2.0, 4.0),
                    "sigma": (0.5, 0.2, 0.1, 1.0)},
}
# Lane-change style (SL2015), per driver; motorcycles override some (see _MOTO_LC).
_LC_PARAMS: dict[str, tuple[float, float, float, float]] = {
    "lcStrategic": (1.0, 0.3, 0.3, 2.0), "lcCooperative": (0.8, 0.15, 0.3, 1.0),
    "lcSpeedGain": (1.0, 0.4, 0.2, 2.5), "lcKeepRight": (0.8, 0.3, 0.1, 1.5),
    "lcAssertive": (1.0, 0.1, 0.8, 1.3), "lcPushy": (0.1, 0.05, 0.0, 0.25),
    "lcImpatience": (0.3, 0.15, 0.0, 0.7),
}
_MOTO_LC: dict[str, tuple[float, float, float, float]] = {
    "lcSpeedGain": (1.8, 0.4, 0.8, 3.0), "lcAssertive": (1.4, 0.15, 1.0, 1.8),
    "lcPushy": (0.35, 0.1, 0.1, 0.6), "lcSublane": (4.0, 1.0, 2.0, 6.0),
    "minGapLat": (0.3, 0.05, 0.2, 0.4), "maxSpeedLat": (1.5, 0.25, 1.0, 2.0),
}
# How a driver's aggressiveness (style z ~ N(0, 1)) shifts a draw: mean + coef * z * sd.
_STYLE_COEF: dict[str, float] = {
    "accel": 0.6, "decel": 0.3, "tau": -0.6, "minGap": -0.5, "jmTimegapMinor": -0.5,
    "impatience": 0.5, "lcSpeedGain": 0.6, "lcAssertive": 0.5, "lcPushy": 0.5,
    "lcCooperative": -0.4, "lcKeepRight": -0.3, "speedFactor": 0.5,
}
# speedFactor distribution per class: SUMO "normc(mean, dev, min, max)", sampled per vehicle;
# a member's mean is shifted by its style.
_SPEED_FACTOR = {"car": (1.0, 0.12, 0.7, 1.3), "taxi": (1.08, 0.12, 0.75, 1.4),
                 "motorcycle": (1.15, 0.15, 0.8, 1.6), "bus": (0.85, 0.08, 0.65, 1.0),
                 "medium_vehicle": (0.92, 0.1, 0.7, 1.15),
                 "heavy_vehicle": (0.85, 0.08, 0.65, 1.0)}
# Reaction time: actionStepLength = k * step_length with k drawn from these weights.
_ACTION_K_WEIGHTS = (0.6, 0.3, 0.1)
# Models whose SUMO implementation is not collision-free with an action step longer than
# the simulation step (measured on the town preset: W99 2 %, PWagner2009 25 % of vehicles
# in collisions or teleported with k = 1..3, none with k = 1). Their drivers react every
# step; their own reaction mechanisms remain (W99's perception thresholds and following
# oscillation, PWagner2009's random action points).
STEP_REACTION_MODELS: frozenset[str] = frozenset({"W99", "PWagner2009"})


def population_spec(step_length: float) -> dict:
    """The distributions the pool is drawn from (written into the dataset manifest)."""
    return {
        "car_following_models": list(CAR_FOLLOW_MODELS),
        "model_mix_per_class": MODEL_MIX,
        "model_assignment": "quota per class (largest remainder), seeded random order",
        "junction": "impatience + jmTimegapMinor (gap acceptance at minor links)",
        "lane_change": "SL2015 (sublane), per-driver lc* parameters",
        "clipped_normal_mean_sd_lo_hi": _CLASS_PARAMS,
        "krauss_sigma": _KRAUSS_SIGMA,
        "model_params": _MODEL_PARAMS,
        "model_param_notes": {"W99": "cc1 = tau, cc8 = accel, minGap = cc0",
                              "PWagner2009": "sigma = acceleration noise (m/s^2)"},
        "lane_change_params": _LC_PARAMS,
        "style": "z ~ N(0, 1) per member; draw = clip(N(mean + coef * z * sd, sd * "
                 "sqrt(1 - min(coef^2, 0.8))))",
        "style_coef": _STYLE_COEF,
        "speed_factor_normc": _SPEED_FACTOR,
        "action_step_length": {"k_times_step": list(range(1, len(_ACTION_K_WEIGHTS) + 1)),
                               "weights": list(_ACTION_K_WEIGHTS),
                               "step_length": step_length},
        "tau_rule": "tau >= actionStepLength + step_length (no headway below the step); "
                    "PWagner2009 tauLast >= step_length",
        "step_reaction_models": sorted(STEP_REACTION_MODELS),
        "size_m": {t: [VEHICLE_LENGTH_M[i], VEHICLE_WIDTH_M[i]]
                   for i, t in enumerate(VEHICLE_TYPES)},
        "motorcycle_lateral": {"latAlignment": "arbitrary", **_MOTO_LC},
        "other_lateral": {"latAlignment": "center", "minGapLat": 0.6, "maxSpeedLat": 1.0,
                          "lcSublane": 1.0},
    }


def _draw(rng: np.random.Generator, spec: tuple[float, float, float, float], z: float,
          coef: float = 0.0) -> float:
    """One clipped-normal draw whose mean is shifted by ``coef * z`` standard deviations.

    The residual sd shrinks so the marginal spread stays close to ``sd``.
    """
    m, s, lo, hi = spec
    resid = s * float(np.sqrt(1.0 - min(coef * coef, 0.8)))
    return float(np.clip(rng.normal(m + coef * z * s, resid), lo, hi))


def assign_models(rng: np.random.Generator, mix: dict[str, float], n: int) -> list[str]:
    """``n`` model names in the proportions of ``mix`` (largest remainder), shuffled.

    Every model of positive weight gets at least one member while ``n`` allows it.
    """
    names = [m for m, w in mix.items() if w > 0]
    bad = [m for m in names if m not in CAR_FOLLOW_MODELS]
    if bad:
        raise ValueError(f"unknown or forbidden car-following model(s) {bad} "
                         f"(choose from {list(CAR_FOLLOW_MODELS)})")
    w = np.array([mix[m] for m in names], dtype=np.float64)
    w = w / w.sum()
    raw = w * n
    cnt = np.floor(raw).astype(int)
    if n >= len(names):
        cnt = np.maximum(cnt, 1)
    while cnt.sum() > n:  # the minimum of one pushed the total over: take from the largest
        cnt[int(np.argmax(cnt - raw))] -= 1
    rest = raw - cnt
    for i in np.argsort(-rest, kind="stable")[:n - int(cnt.sum())]:
        cnt[i] += 1
    out = [m for m, c in zip(names, cnt) for _ in range(int(c))]
    return [out[i] for i in rng.permutation(len(out))]


def sample_population(rng: np.random.Generator, types_per_class: int, step_length: float,
                      mix: dict[str, dict[str, float]] | None = None,
                      speed_scale: float = 1.0) -> list[dict]:
    """Draw ``types_per_class`` vTypes per class; returns their attribute dicts (strings).

    Every dict has ``id``, ``class`` (normalised type), ``style`` (the member's
    aggressiveness z) and the SUMO ``vType`` attributes, ``carFollowModel`` included.
    ``mix`` replaces :data:`MODEL_MIX` (class -> model -> weight) for experiments;
    ``speed_scale`` multiplies every desired-speed factor (mean and bounds of the ``normc``
    distribution; e.g. 0.75: drivers aiming at 75 % of the limit, as in dense downtown
    streets with parked cars, pedestrians and short blocks, which SUMO does not model).
    """
    if not speed_scale > 0:
        raise ValueError(f"speed_scale must be positive (got {speed_scale})")
    mix = MODEL_MIX if mix is None else mix
    out = []
    ks_all = np.arange(1, len(_ACTION_K_WEIGHTS) + 1)
    for c, name in enumerate(VEHICLE_TYPES):
        n = types_per_class
        models = assign_models(rng, mix[name], n)
        moto = name == "motorcycle"
        for j in range(n):
            z = float(rng.normal())
            p = {k: _draw(rng, spec, z, _STYLE_COEF.get(k, 0.0))
                 for k, spec in _CLASS_PARAMS[name].items()}
            k = int(rng.choice(ks_all, p=np.array(_ACTION_K_WEIGHTS)))
            model = models[j]
            if model in STEP_REACTION_MODELS:
                k = 1
            asl = round(k * step_length, 6)
            tau = max(p["tau"], asl + step_length)
            sf = tuple(v * speed_scale for v in _SPEED_FACTOR[name])
            sf_mean = float(np.clip(sf[0] + _STYLE_COEF["speedFactor"] * z * sf[1],
                                    sf[2], sf[3]))
            attrs = {
                "id": f"{SUMO_TYPE_IDS[c]}__{j:02d}",
                "class": name,
                "style": f"{z:.3f}",
                "vClass": _VCLASS[c],
                "length": f"{VEHICLE_LENGTH_M[c]:.2f}",
                "width": f"{VEHICLE_WIDTH_M[c]:.2f}",
                "carFollowModel": model,
                "accel": f"{p['accel']:.3f}",
                "decel": f"{p['decel']:.3f}",
                "emergencyDecel": "9.0",
                "tau": f"{tau:.3f}",
                "minGap": f"{p['minGap']:.3f}",
                "actionStepLength": f"{asl:g}",
                "speedFactor": f"normc({sf_mean:.3f},{sf[1]:.4g},{sf[2]:.4g},{sf[3]:.4g})",
            }
            if model == "Krauss":
                attrs["sigma"] = f"{_draw(rng, _KRAUSS_SIGMA[name], z):.3f}"
            for key, spec in _MODEL_PARAMS[model].items():
                attrs[key] = f"{_draw(rng, spec, z):.3f}"
            if model == "PWagner2009":  # its safe speed assumes a reaction of tauLast
                attrs["tauLast"] = f"{max(float(attrs['tauLast']), step_length):.3f}"
            if model == "W99":
                attrs["cc1"] = attrs["tau"]
                attrs["cc8"] = attrs["accel"]
            attrs["laneChangeModel"] = "SL2015"
            lc = {**_LC_PARAMS, **(_MOTO_LC if moto else {})}
            for key, spec in lc.items():
                attrs[key] = f"{_draw(rng, spec, z, _STYLE_COEF.get(key, 0.0)):.3f}"
            attrs["latAlignment"] = "arbitrary" if moto else "center"
            if not moto:
                attrs.update({"minGapLat": "0.6", "maxSpeedLat": "1.0", "lcSublane": "1.0"})
            attrs["impatience"] = f"{p['impatience']:.3f}"
            attrs["jmTimegapMinor"] = f"{p['jmTimegapMinor']:.3f}"
            out.append(attrs)
    return out


def model_counts(pool: list[dict]) -> dict[str, dict[str, int]]:
    """class -> car-following model -> number of pool members."""
    out: dict[str, dict[str, int]] = {}
    for a in pool:
        per = out.setdefault(a["class"], {})
        per[a["carFollowModel"]] = per.get(a["carFollowModel"], 0) + 1
    return out


def write_vtypes(path: Path, pool: list[dict]) -> Path:
    """Write the pool as one ``vTypeDistribution`` per class (id = SUMO type name)."""
    lines = ["<additional>"]
    for c, name in enumerate(VEHICLE_TYPES):
        lines.append(f'    <vTypeDistribution id="{SUMO_TYPE_IDS[c]}">')
        for a in pool:
            if a["class"] != name:
                continue
            attrs = " ".join(f'{k}="{v}"' for k, v in a.items() if k not in META_KEYS)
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
