"""Closed-loop validation: short rollouts on validation periods at each validation.

At the end of every ``every_n_validations``-th validation epoch,
:class:`ClosedLoopValidationCallback` rolls the current policy out (eval mode, the run's
post-processing ``pl_module.sim_cfg``) for ``rollout_steps`` steps from fixed start steps of
the validation periods (``trainer.datamodule.val_periods``) and logs

- ``val_closed/pos_rmse`` (m) and ``val_closed/vel_rmse`` (m/s) against the recording,
- ``val_closed/offroad_rate`` (share of agent-steps off the road surface),

computed with :mod:`lasil_pyg.metrics`. Start steps are deterministic (evenly spaced), so
the numbers are comparable across validations and runs. Under DDP the rollouts are split
over ranks and the metric sums are all-reduced (every rank takes part in the reduction,
also with no rollout of its own, so none waits forever).
"""

from __future__ import annotations

import time

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from lasil_pyg import metrics
from lasil_pyg.callbacks.rollout import learner_rollout


def rollout_scores(rollout, period, surface) -> dict[str, float]:
    """Position/velocity RMSE and off-road rate of one rollout against its recording."""
    rec = rollout.recorded(period)
    sim = rollout.pos
    out = {"pos_rmse": metrics.position_rmse(sim, rec),
           "vel_rmse": metrics.velocity_rmse(sim, rec)}
    out["offroad_rate"] = (metrics.offroad_rate(sim, surface) if surface is not None
                           else float("nan"))
    return out


def validation_due(callback, trainer: pl.Trainer) -> bool:
    """Count a (non-sanity) validation epoch on ``callback.n_validations``; True on the 1st,
    (n+1)-th, (2n+1)-th ... of them (n = ``callback.every_n_validations``)."""
    if trainer.sanity_checking:
        return False
    callback.n_validations += 1
    return (callback.n_validations - 1) % callback.every_n_validations == 0


class ClosedLoopValidationCallback(Callback):
    """Closed-loop rollouts on validation periods, logging realism metrics.

    Args:
        rollout_steps: simulation steps per rollout (50 = 20 s, the paper's short term).
        starts_per_period: rollouts per validation period (evenly spaced start steps).
        max_periods: use at most this many validation periods.
        every_n_validations: run at every n-th validation epoch.
        seed: simulator seed (sampling of the policy's future).
    """

    def __init__(self, rollout_steps: int = 50, starts_per_period: int = 1,
                 max_periods: int | None = 2, every_n_validations: int = 1, seed: int = 1234):
        self.rollout_steps = int(rollout_steps)
        self.starts_per_period = int(starts_per_period)
        self.max_periods = max_periods
        self.every_n_validations = max(1, int(every_n_validations))
        self.seed = int(seed)
        self.n_validations = 0
        self.last: dict[str, float] = {}

    def jobs(self, periods, n_past: int) -> list[tuple[int, int]]:
        """(period index, start step) of every rollout, deterministic."""
        out = []
        for p, period in enumerate(periods[: self.max_periods]):
            lo = n_past - 1
            hi = max(lo, period.n_total_steps - self.rollout_steps - 1)
            for s in np.linspace(lo, hi, self.starts_per_period + 2)[1:-1]:
                out.append((p, int(s)))
        return out

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module) -> None:
        if not validation_due(self, trainer):
            return
        dm = trainer.datamodule
        periods = list(getattr(dm, "val_periods", None) or [])
        jobs = self.jobs(periods, pl_module.scene_cfg.n_past)
        mine = jobs[trainer.global_rank :: max(1, trainer.world_size)]
        names = ("pos_rmse", "vel_rmse", "offroad_rate")
        sums = torch.zeros(len(names) + 1, dtype=torch.float64)
        t0 = time.perf_counter()
        surface = dm.surface if mine else None
        for j, (p, start) in enumerate(mine):
            roll = learner_rollout(pl_module, periods[p], surface, start, self.rollout_steps,
                                   self.seed + j)
            scores = rollout_scores(roll, periods[p], surface)
            vals = [scores[n] for n in names]
            if all(np.isfinite(vals)):
                sums[:-1] += torch.tensor(vals, dtype=torch.float64)
                sums[-1] += 1
        seconds = time.perf_counter() - t0
        sums = trainer.strategy.reduce(sums.to(pl_module.device), reduce_op="sum")
        if float(sums[-1]) == 0:
            return
        self.last = {n: float(sums[i] / sums[-1]) for i, n in enumerate(names)}
        pl_module.log_dict({f"val_closed/{n}": v for n, v in self.last.items()},
                           batch_size=1, rank_zero_only=True)
        pl_module.log("val_closed/seconds", seconds, batch_size=1, rank_zero_only=True)
