"""Intelligent Driver Model (IDM) calibration per vehicle type, on recorded trajectories.

The IDM acceleration of a follower with speed ``v``, bumper-to-bumper gap ``s`` to its
leader and approach rate ``dv = v - v_leader`` is::

    a_idm = max(-9, a_max * (1 - (v / v0)**4 - (s_star / s)**2)),
    s_star = s0 + max(0, v * T + v * dv / (2 * sqrt(a_max * b)))

(the interaction term is 0 without a leader; -9 m/s² is SUMO's emergency deceleration, the
most a SUMO vehicle brakes). For each of the 6 vehicle types the five
parameters (desired speed ``v0`` m/s, maximum acceleration ``a_max`` m/s², comfortable
deceleration ``b`` m/s², minimum gap ``s0`` m, time headway ``T`` s) minimise the mean squared
error between ``a_idm`` and the recorded acceleration, with Adam in torch; each parameter
is a sigmoid between its bounds (:data:`BOUNDS`), and a parameter that ends within 1 % of the
range from a bound is flagged.

Samples come from :func:`idm_samples`: speed = recorded speed, acceleration = central
difference of the recorded speed, leader and gap from :func:`lasil_pyg.metrics.leaders`
on the recorded positions.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from lasil_pyg import metrics as M
from lasil_pyg.features import STEP_DT, VEHICLE_TYPES

PARAMS: tuple[str, ...] = ("v0", "a_max", "b", "s0", "T")
BOUNDS: dict[str, tuple[float, float]] = {
    "v0": (2.0, 30.0),     # desired speed, m/s
    "a_max": (0.2, 5.0),   # maximum acceleration, m/s^2
    "b": (0.3, 6.0),       # comfortable deceleration, m/s^2
    "s0": (0.3, 6.0),      # minimum (standstill) gap, m
    "T": (0.5, 3.0),       # time headway, s (>= the 0.4 s step: SUMO collides below it)
}
DEFAULTS: dict[str, float] = {"v0": 13.9, "a_max": 1.5, "b": 2.0, "s0": 2.0, "T": 1.2}
"""Values used for a type with too few samples to fit (SUMO-like passenger defaults)."""


@dataclass
class IDMFit:
    """Fitted IDM parameters of one vehicle type."""

    vtype: str
    params: dict[str, float]
    mse: float            # fit error, (m/s^2)^2
    mse_constant: float   # error of the best constant acceleration (for comparison)
    n_samples: int
    at_bound: list[str] = field(default_factory=list)
    fitted: bool = True


@dataclass
class IDMSamples:
    """Per agent-step calibration samples (flat arrays, SI units)."""

    vtype: np.ndarray   # [N] int
    speed: np.ndarray   # [N] m/s
    accel: np.ndarray   # [N] m/s^2
    gap: np.ndarray     # [N] m, inf without leader
    dv: np.ndarray      # [N] approach rate v - v_leader (m/s), 0 without leader

    @classmethod
    def concat(cls, parts: list[IDMSamples]) -> IDMSamples:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("vtype", "speed", "accel", "gap", "dv")))


def smooth_time(x: np.ndarray, k: int) -> np.ndarray:
    """Centred moving average of ``x [T, A]`` over ``k`` steps along time; NaN wherever the
    window is not fully observed (vectorised with cumulative sums)."""
    if k <= 1:
        return x
    T = x.shape[0]
    ok = np.isfinite(x)
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(np.where(ok, x, 0.0), 0)])
    n = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(ok, 0)])
    out = np.full_like(x, np.nan, dtype=np.float64)
    lo = k // 2
    if T < k:
        return out
    s = c[k:] - c[:-k]
    m = n[k:] - n[:-k]
    out[lo:lo + T - k + 1] = np.where(m == k, s / k, np.nan)
    return out


def idm_samples(period, max_gap: float = 80.0, max_steps: int | None = None,
                dt: float = STEP_DT, smooth_steps: int = 5, min_gap: float = 1.0) -> IDMSamples:
    """Calibration samples of one recorded period.

    Args:
        period: a :class:`~lasil_pyg.data.cache.PeriodData`.
        max_gap: leaders farther than this (m) count as free road.
        min_gap: samples with a leader closer than this (m) are dropped.
        max_steps: use only the first ``max_steps`` steps (speed).
        smooth_steps: centred moving-average window (steps) applied to the recorded speed
            before differencing (2 s by default); acceleration = central difference of the
            smoothed speed over ``smooth_steps // 2`` steps each side.
    """
    T = period.n_total_steps if max_steps is None else min(max_steps, period.n_total_steps)
    steps = np.arange(T)
    agents = np.arange(period.n_vehicles)
    pos = M.recorded_grid(period, steps, agents)
    idx, valid = period.point_index(agents, steps)
    v = np.where(valid, np.asarray(period.speed, dtype=np.float64)[idx], np.nan).T  # [T, A]
    v = smooth_time(v, smooth_steps)
    # central difference over +-h steps of the smoothed speed (drone noise would dominate
    # a one-step difference)
    h = max(1, smooth_steps // 2)
    acc = np.full_like(v, np.nan)
    acc[h:-h] = (v[2 * h:] - v[:-2 * h]) / (2 * h * dt)
    gap, lead = M.leaders(pos, period.vtype, max_gap=max_gap)
    has = lead >= 0
    v_lead = np.where(has, np.take_along_axis(v, np.maximum(lead, 0), axis=1), np.nan)
    ok = np.isfinite(v) & np.isfinite(acc) & (~has | np.isfinite(v_lead))
    # gaps under min_gap are overlapping boxes (side-by-side motorcycles, map noise), not car
    # following: (s*/s)^2 would explode on them and dominate the squared error
    ok &= ~has | (gap > min_gap)
    vt = np.broadcast_to(np.asarray(period.vtype, dtype=np.int64)[None], v.shape)
    return IDMSamples(
        vtype=vt[ok], speed=v[ok], accel=acc[ok],
        gap=np.where(has, gap, np.inf)[ok], dv=np.where(has, v - v_lead, 0.0)[ok])


EMERGENCY_DECEL = 9.0
"""SUMO's default emergency deceleration (m/s^2): no vehicle brakes harder."""


def idm_acceleration(params: dict[str, torch.Tensor], v: torch.Tensor, gap: torch.Tensor,
                     dv: torch.Tensor, delta: float = 4.0) -> torch.Tensor:
    """IDM acceleration [N] (m/s^2) for speeds, gaps (inf = free road), approach rates [N].

    Clipped below at ``-EMERGENCY_DECEL`` as SUMO applies it (a vehicle cannot brake
    harder), which also keeps a few tiny-gap samples from dominating the squared error.
    """
    free = 1 - (v / params["v0"]).clamp(min=0) ** delta
    s_star = params["s0"] + torch.relu(
        v * params["T"] + v * dv / (2 * torch.sqrt(params["a_max"] * params["b"])))
    finite = torch.isfinite(gap)
    inter = torch.where(finite, (s_star / gap.clamp(min=0.1).nan_to_num(posinf=1e9)) ** 2,
                        torch.zeros_like(v))
    return (params["a_max"] * (free - inter)).clamp(min=-EMERGENCY_DECEL)


def _bounded(raw: torch.Tensor) -> dict[str, torch.Tensor]:
    lo = torch.tensor([BOUNDS[p][0] for p in PARAMS], dtype=raw.dtype)
    hi = torch.tensor([BOUNDS[p][1] for p in PARAMS], dtype=raw.dtype)
    val = lo + (hi - lo) * torch.sigmoid(raw)
    return {p: val[k] for k, p in enumerate(PARAMS)}


def fit_idm(samples: IDMSamples, vtype: int, iters: int = 600, lr: float = 0.05,
            max_samples: int = 200_000, min_samples: int = 200, seed: int = 0,
            following_only: bool = True, max_abs_accel: float = 8.0,
            max_speed: float = 40.0) -> IDMFit:
    """Fit the 5 IDM parameters of one vehicle type (see module docstring).

    ``following_only``: fit on the samples with a leader (the car-following regime) when
    there are at least ``min_samples`` of them. Without a leader, IDM can only accelerate
    towards ``v0``, so the recorded braking for red lights and turns (most of the
    free-road acceleration variance in town traffic) would drag ``a_max`` to its lower
    bound. Samples with ``|accel| > max_abs_accel`` or ``speed > max_speed`` (track jumps)
    are dropped.
    """
    name = VEHICLE_TYPES[vtype]
    sel = np.flatnonzero((samples.vtype == vtype) & (np.abs(samples.accel) <= max_abs_accel)
                         & (samples.speed <= max_speed))
    if following_only:
        follow = sel[np.isfinite(samples.gap[sel])]
        if len(follow) >= min_samples:
            sel = follow
    if len(sel) < min_samples:
        return IDMFit(name, dict(DEFAULTS), float("nan"), float("nan"), int(len(sel)),
                      fitted=False)
    rng = np.random.default_rng(seed)
    if len(sel) > max_samples:
        sel = rng.choice(sel, max_samples, replace=False)
    g = torch.Generator().manual_seed(seed)
    t = {k: torch.as_tensor(getattr(samples, k)[sel], dtype=torch.float64)
         for k in ("speed", "accel", "gap", "dv")}
    # start from the defaults (inverse sigmoid), plus a little noise to break ties
    init = torch.tensor([(DEFAULTS[p] - BOUNDS[p][0]) / (BOUNDS[p][1] - BOUNDS[p][0])
                         for p in PARAMS], dtype=torch.float64)
    raw = torch.logit(init) + 0.01 * torch.randn(len(PARAMS), generator=g, dtype=torch.float64)
    raw.requires_grad_(True)
    opt = torch.optim.Adam([raw], lr=lr)
    for _ in range(iters):
        opt.zero_grad()
        loss = torch.mean((idm_acceleration(_bounded(raw), t["speed"], t["gap"], t["dv"])
                           - t["accel"]) ** 2)
        loss.backward()
        opt.step()
    with torch.no_grad():
        p = _bounded(raw)
        mse = float(torch.mean((idm_acceleration(p, t["speed"], t["gap"], t["dv"])
                                - t["accel"]) ** 2))
    params = {k: float(v) for k, v in p.items()}
    at_bound = [k for k, v in params.items()
                if min(v - BOUNDS[k][0], BOUNDS[k][1] - v) < 0.01 * (BOUNDS[k][1] - BOUNDS[k][0])]
    return IDMFit(name, params, mse, float(t["accel"].var(unbiased=False)), int(len(sel)),
                  at_bound)


@dataclass
class IDMCalibration:
    """The fits of all vehicle types."""

    fits: list[IDMFit]

    def by_type(self) -> dict[str, IDMFit]:
        return {f.vtype: f for f in self.fits}

    def table(self) -> str:
        """Markdown table of the fitted values, fit errors and bound flags."""
        head = "| type | n | " + " | ".join(PARAMS) + " | MSE | MSE const. | at bound |"
        lines = [head, "|" + "---|" * (len(PARAMS) + 5)]
        for f in self.fits:
            vals = " | ".join(f"{f.params[p]:.2f}" for p in PARAMS)
            flag = ", ".join(f.at_bound) if f.fitted else "not fitted (too few samples)"
            lines.append(f"| {f.vtype} | {f.n_samples} | {vals} | {f.mse:.3f} | "
                         f"{f.mse_constant:.3f} | {flag} |")
        return "\n".join(lines)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps([asdict(f) for f in self.fits], indent=1))

    @classmethod
    def load(cls, path: str | Path) -> IDMCalibration:
        return cls([IDMFit(**d) for d in json.loads(Path(path).read_text())])


def calibrate(periods, iters: int = 600, max_steps: int | None = None,
              seed: int = 0) -> IDMCalibration:
    """Fit IDM for every vehicle type on the recorded training ``periods`` (PeriodData)."""
    samples = IDMSamples.concat([idm_samples(p, max_steps=max_steps) for p in periods])
    return IDMCalibration([fit_idm(samples, k, iters=iters, seed=seed)
                           for k in range(len(VEHICLE_TYPES))])
