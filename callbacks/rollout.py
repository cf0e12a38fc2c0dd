"""Learner rollouts during training: refill the learner replay buffer every N steps.

Every ``every_n_steps`` optimiser steps :class:`LearnerRolloutCallback` empties
``pl_module.learner_buffer`` and rolls out the *current* policy in closed loop, in eval mode
and with the run's post-processing (``pl_module.sim_cfg``: projection, LQR, sampling), for
``rollout_steps`` simulation steps from a random start step of a random training period
(``trainer.datamodule.train_periods``, surface ``trainer.datamodule.surface``). The scene graph
the policy saw at every simulated step is stored as a learner scene.

DDP: every rank rolls out on its own, from a seed derived from ``(seed, global_rank,
global_step)``, so ranks explore different states; no collective operation is involved, so
no rank can wait on another (no deadlock), and the buffers are rank-local.

Diagnostics: ``rollout/cross_track_p50_m`` / ``_p90_m`` (distance of the learner's positions
from its own route) and ``rollout/reached_share`` (removed vehicles that reached their goal).

Cost: the wall time of every rollout is accumulated and compared with the total training
wall time (:attr:`LearnerRolloutCallback.share`, logged as ``rollout/share``).
"""

from __future__ import annotations

import time
from dataclasses import replace

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback


def rollout_seed(seed: int, rank: int, step: int) -> int:
    """A 63-bit seed distinct for every (seed, rank, step)."""
    state = np.random.SeedSequence([int(seed), int(rank), int(step)]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


def learner_rollout(pl_module, period, surface, start_step: int, n_steps: int, seed: int,
                    sim_cfg=None):
    """Roll ``pl_module.policy`` out on ``period`` and return the simulator's ``Rollout``
    (with ``scenes`` recorded). The module is put in eval mode and restored afterwards."""
    return learner_rollouts(pl_module, [(period, start_step)], surface, n_steps, seed,
                            sim_cfg)[0]


def learner_rollouts(pl_module, jobs, surface, n_steps: int, seed: int, sim_cfg=None,
                     batched: bool = True) -> list:
    """The learner rollouts of ``jobs`` = ``[(period, start), ...]`` (seeds ``seed + r``),
    in eval mode; with ``batched`` stepped together as episodes of one simulator state (one
    scene graph, policy forward, projection and LQR per step:
    :meth:`~lasil_pyg.sim.simulator.Simulator.run_episodes`; same results as one at a time
    up to floating-point summation order)."""
    from lasil_pyg.sim.policies import LearnedPolicy
    from lasil_pyg.sim.simulator import Episode, Simulator

    base = replace(sim_cfg if sim_cfg is not None else pl_module.sim_cfg,
                   device=str(pl_module.device), record_scenes=True)
    was_training = pl_module.training
    pl_module.eval()
    try:
        # generator None: the policy samples from each simulator's generator (its cfg.seed)
        policy = LearnedPolicy(pl_module.policy, pl_module.scene_cfg, sample=base.sample,
                               device=pl_module.device)
        episodes = [Episode(period, int(start), int(n_steps), int(seed) + r)
                    for r, (period, start) in enumerate(jobs)]
        if batched and len(episodes) > 1:
            sim = Simulator(episodes[0].period, surface, policy, base, pl_module.scene_cfg)
            # no_grad, not inference_mode: the recorded scenes are split per episode here
            # and must stay ordinary tensors (the learner buffer trains on them)
            with torch.no_grad():
                return sim.run_episodes(episodes)
        with torch.inference_mode():
            return [Simulator(ep.period, surface, policy, replace(base, seed=ep.seed),
                              pl_module.scene_cfg).run(ep.start_step, ep.n_steps)
                    for ep in episodes]
    finally:
        pl_module.train(was_training)


def pick_rollout_start(rng: np.random.Generator, periods, rollout_steps: int, n_past: int,
                       min_start_step: int | None = None) -> tuple[object, int]:
    """A random period (among those long enough for a full rollout) and start step.

    The start leaves room for ``n_past - 1`` recorded steps before it (and at least
    ``min_start_step``); when every period is shorter than a rollout, the longest one is
    used and the rollout is truncated there.
    """
    lo = max(int(min_start_step or 0), n_past - 1)
    lengths = np.array([p.n_total_steps for p in periods])
    room = lengths - int(rollout_steps) - lo
    ok = np.flatnonzero(room > 0)
    if len(ok) == 0:
        p = int(np.argmax(lengths))
        return periods[p], min(lo, max(0, int(lengths[p]) - 2))
    p = int(ok[rng.integers(len(ok))])
    return periods[p], int(lo + rng.integers(int(room[p])))


class LearnerRolloutCallback(Callback):
    """Empty and refill the learner replay buffer with closed-loop rollouts.

    Args:
        every_n_steps: refill period in optimiser steps (50 in the paper's schedule).
        rollout_steps: simulation steps per rollout (50 in the paper's schedule).
        n_rollouts: rollouts per refill (per rank), each from its own random start.
        batched: step a refill's rollouts together as episodes of one simulator state, one
            policy forward per step for all of them (same results as one at a time up to
            floating-point summation order).
        seed: base seed of the start choice and the simulator.
        min_start_step: earliest start step (the simulator needs a recorded past).
    """

    def __init__(self, every_n_steps: int = 50, rollout_steps: int = 50, n_rollouts: int = 1,
                 seed: int = 0, min_start_step: int | None = None, batched: bool = True):
        if every_n_steps < 1 or rollout_steps < 1 or n_rollouts < 1:
            raise ValueError("LearnerRolloutCallback: every_n_steps, rollout_steps and "
                             "n_rollouts must be >= 1")
        self.every_n_steps = int(every_n_steps)
        self.rollout_steps = int(rollout_steps)
        self.n_rollouts = int(n_rollouts)
        self.batched = bool(batched)
        self.seed = int(seed)
        self.min_start_step = min_start_step
        self.rollout_seconds = 0.0
        self.n_refills = 0
        self.last_refill_step = -1
        self.last_scenes = 0
        self._train_t0: float | None = None
        self._train_seconds_before = 0.0  # training wall time of earlier (resumed) sessions
        self._session_refilled = False

    # -------------------------------------------------------------- accounting
    @property
    def train_seconds(self) -> float:
        now = 0.0 if self._train_t0 is None else time.perf_counter() - self._train_t0
        return self._train_seconds_before + now

    @property
    def share(self) -> float:
        """Rollout wall time / training wall time (0 before training starts)."""
        total = self.train_seconds
        return self.rollout_seconds / total if total > 0 else 0.0

    def state_dict(self) -> dict:
        return {"rollout_seconds": self.rollout_seconds, "n_refills": self.n_refills,
                "last_refill_step": self.last_refill_step,
                "train_seconds": self.train_seconds}

    def load_state_dict(self, state: dict) -> None:
        self.rollout_seconds = float(state.get("rollout_seconds", 0.0))
        self.n_refills = int(state.get("n_refills", 0))
        self.last_refill_step = int(state.get("last_refill_step", -1))
        self._train_seconds_before = float(state.get("train_seconds", 0.0))

    # -------------------------------------------------------------- hooks
    def on_train_start(self, trainer: pl.Trainer, pl_module) -> None:
        self._train_t0 = time.perf_counter()

    def on_train_end(self, trainer: pl.Trainer, pl_module) -> None:
        self._train_seconds_before = self.train_seconds
        self._train_t0 = None

    def _due(self, trainer: pl.Trainer, pl_module) -> bool:
        step = trainer.global_step
        if step == self.last_refill_step:
            return False  # gradient accumulation: one refill per optimiser step
        if step % self.every_n_steps == 0:
            return True
        # an empty buffer off-schedule (a resume from a checkpoint saved without its buffer,
        # `save_buffer=False`): refill once in this session, never in a loop
        return len(pl_module.learner_buffer) == 0 and not self._session_refilled

    def _pick_start(self, rng: np.random.Generator, periods, n_past: int) -> tuple[object, int]:
        return pick_rollout_start(rng, periods, self.rollout_steps, n_past, self.min_start_step)

    def refill(self, trainer: pl.Trainer, pl_module) -> int:
        """Empty the buffer and roll out; returns the number of learner scenes stored."""
        dm = trainer.datamodule
        periods = getattr(dm, "train_periods", None)
        if not periods:
            raise RuntimeError("LearnerRolloutCallback: trainer.datamodule has no "
                               "train_periods (use PneumaDataModule)")
        seed = rollout_seed(self.seed, trainer.global_rank, trainer.global_step)
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        scenes = []
        n_agents = 0
        cross, reached = [], []
        jobs = [self._pick_start(rng, periods, pl_module.scene_cfg.n_past)
                for _ in range(self.n_rollouts)]
        outs = learner_rollouts(pl_module, jobs, dm.surface, self.rollout_steps, seed,
                                batched=self.batched)
        for out in outs:
            scenes.extend(out.scenes or [])
            n_agents += int(out.counters.get("agent_steps", 0))
            cross.append(out.cross_track)
            st = out.route_stats()
            if np.isfinite(st["reached_share"]):
                reached.append(st["reached_share"])
        buf = pl_module.learner_buffer
        buf.clear()
        buf.n_fills += 1
        stored = buf.add(scenes)
        dt = time.perf_counter() - t0
        self.rollout_seconds += dt
        self.n_refills += 1
        self.last_refill_step = trainer.global_step
        self.last_scenes = stored
        self._session_refilled = True
        ct = np.concatenate(cross) if cross else np.zeros(0)
        if len(ct):
            # how far the learner strays from its own route, and whether it gets there
            pl_module.log_dict({"rollout/cross_track_p50_m": float(np.percentile(ct, 50)),
                                "rollout/cross_track_p90_m": float(np.percentile(ct, 90))},
                               batch_size=1)
        if reached:
            pl_module.log("rollout/reached_share", float(np.mean(reached)), batch_size=1)
        pl_module.log_dict({"rollout/seconds": dt, "rollout/scenes": float(stored),
                            "rollout/agents": float(n_agents),
                            "rollout/total_seconds": self.rollout_seconds,
                            "rollout/share": self.share}, batch_size=1)
        return stored

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module, batch, batch_idx: int) -> None:
        if not getattr(pl_module, "uses_learner", False):
            return
        if self._due(trainer, pl_module):
            self.refill(trainer, pl_module)
