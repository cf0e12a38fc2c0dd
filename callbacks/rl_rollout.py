"""On-policy episode collection for the RL baselines (``RLModule``).

Every ``every_n_steps`` optimiser steps :class:`OnPolicyRolloutCallback` replaces
``pl_module.rollouts`` with ``n_episodes`` fresh closed-loop episodes of ``episode_steps``
steps, from random starts of random training periods, driven step by step through
:meth:`Simulator.reset` / :meth:`Simulator.step` (:func:`collect_episode`).

Per step ``t`` and acting vehicle: the scene graph the policy saw, the sampled action
(next position, agent frame) and its log-probability, the critic's value, and, after the
simulator's step, the reward (:mod:`lasil_pyg.rl.rewards`, weights of
``pl_module.rewards``). Vehicles enter and leave during an episode: the per-vehicle
``[V, T]`` grid of :func:`lasil_pyg.rl.advantages.agent_gae` masks the steps a vehicle did
not act; a removed vehicle's last transition is terminal (its terminal reward counted once);
vehicles still driving when the episode ends are observed one more step and bootstrapped
with the critic's value there.

Logged per collection: ``rollout/reward_<term>`` (mean per transition), ``rollout/return``
(mean undiscounted episode return per vehicle), ``rollout/episode_length`` (mean acting
steps per vehicle), ``rollout/offroad_share``, ``rollout/goal_share`` (removed at their
goal / vehicles), ``rollout/transitions``, ``rollout/seconds``.

DDP: every rank collects its own episodes from a seed derived from ``(seed, rank, step)``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from lasil_pyg.callbacks.rollout import pick_rollout_start, rollout_seed
from lasil_pyg.rl.advantages import agent_gae
from lasil_pyg.rl.rewards import (
    displacement_reward,
    gail_reward,
    offroad_reward,
    terminal_reward,
)

REWARD_TERMS = ("displacement", "offroad", "terminal", "gail")


class _CallerPlans:
    """Policy placeholder of a simulator whose plans always come from the caller."""

    postprocess = True  # the SimConfig switches (both off for the baselines) decide

    def plan(self, obs):  # pragma: no cover - never called: every step gets a plan
        raise RuntimeError("collect_episode passes every plan to Simulator.step")


@torch.no_grad()
def collect_episode(pl_module, period, surface, start_step: int, n_steps: int, seed: int
                    ) -> tuple[list, dict[str, float]]:
    """One on-policy episode of ``pl_module`` (an ``RLModule``) on ``period``.

    Returns:
        the scenes of every step with the transition attributes of
        :mod:`lasil_pyg.rl.buffer` (advantages included), and episode statistics.
    """
    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import frame_to_world
    from lasil_pyg.sim.simulator import Simulator

    cfg = replace(pl_module.sim_cfg, seed=int(seed), device=str(pl_module.device))
    dev = torch.device(cfg.device)
    w = pl_module.rewards
    scene_cfg = pl_module.scene_cfg
    sim = Simulator(period, surface, _CallerPlans(), cfg, scene_cfg)
    T = int(n_steps)
    state = sim.reset(int(start_step), T + 1)  # one extra step observes the bootstrap states
    veh = sim.veh_np
    V = len(veh)
    steps = np.arange(int(start_step), int(start_step) + T + 2)
    rec_idx, _ = period.point_index(veh, steps)  # clamped: the last recorded position after
    recorded = torch.as_tensor(np.asarray(period.pos)[rec_idx], dtype=torch.float32, device=dev)
    reward = torch.zeros(V, T, device=dev)
    parts = {k: torch.zeros((), device=dev) for k in REWARD_TERMS}
    value = torch.zeros(V, T + 1, device=dev)
    acted = torch.zeros(V, T, dtype=torch.bool, device=dev)
    terminated = torch.zeros(V, T, dtype=torch.bool, device=dev)
    goal_any = torch.zeros(V, dtype=torch.bool, device=dev)
    n_off = 0
    gen = torch.Generator(device=dev).manual_seed(int(seed) + 7919)
    stored: list[tuple[object, torch.Tensor, int]] = []
    was_training = pl_module.training
    pl_module.eval()
    try:
        for k in range(T + 1):
            slots = state.slots
            if state.obs is None or slots.numel() == 0:
                if k == T:
                    break
                state = sim.step(state)
                continue
            scene = state.obs.scene(scene_cfg).to(dev)
            loc, tril, mean, _ = pl_module.action_distribution(scene)
            value[slots, k] = pl_module.value(scene)
            if k == T:
                break
            eps = torch.randn(loc.shape, generator=gen, device=dev, dtype=loc.dtype)
            action = loc + (tril @ eps.unsqueeze(-1)).squeeze(-1)
            log_prob = GaussianPolicy.log_prob(loc, tril, action)
            plan = mean.clone()
            plan[:, 0] = action
            nxt = sim.step(state, frame_to_world(plan, scene.origin, scene.heading))
            pos = nxt.position[slots]
            # the simulator's own off-road test of this move (no second surface query)
            off = (nxt.offroad[slots] if nxt.offroad is not None
                   else torch.zeros_like(slots, dtype=torch.bool))
            exited = nxt.exited[slots]
            goal = exited & ((pos - state.obs.dest).norm(dim=1) <= cfg.goal_threshold)
            terms = {"displacement": displacement_reward(pos, recorded[slots, k + 1],
                                                         w.displacement),
                     "offroad": offroad_reward(off, w.offroad),
                     "terminal": terminal_reward(goal, w.terminal)}
            if w.gail > 0:
                terms["gail"] = w.gail * gail_reward(pl_module.discriminator_logit(scene,
                                                                                  action))
            r = sum(terms.values())
            for name, t in terms.items():
                parts[name] = parts[name] + t.sum()
            reward[slots, k] = r
            acted[slots, k] = True
            terminated[slots, k] = exited
            goal_any[slots] |= goal
            n_off += int(off.sum())
            data = scene.clone()
            data.action, data.log_prob, data.value = action, log_prob, value[slots, k].clone()
            stored.append((data, slots, k))
            state = nxt
    finally:
        pl_module.train(was_training)
    adv, target = agent_gae(reward, value[:, :T], value[:, 1:], acted, terminated,
                            float(pl_module.hparams.gamma), float(pl_module.hparams.gae_lambda))
    scenes = []
    for data, slots, k in stored:
        data.advantage, data.value_target = adv[slots, k], target[slots, k]
        scenes.append(data)
    n_tr = int(acted.sum())
    who = acted.any(dim=1)
    n_agents = int(who.sum())
    stats = {f"reward_{k}": float(v) / max(n_tr, 1) for k, v in parts.items()}
    stats.update({
        "return": float(reward.sum()) / max(n_agents, 1),
        "episode_length": n_tr / max(n_agents, 1),
        "offroad_share": n_off / max(n_tr, 1),
        "goal_share": float(goal_any.sum()) / max(n_agents, 1),
        "transitions": float(n_tr),
        "agents": float(n_agents),
    })
    return scenes, stats


class OnPolicyRolloutCallback(Callback):
    """Refill ``pl_module.rollouts`` with fresh on-policy episodes (see the module docstring).

    Args:
        every_n_steps: optimiser steps between collections (the PPO updates per batch of
            episodes).
        episode_steps: simulation steps per episode.
        n_episodes: episodes per collection (per rank).
        seed: base seed of the start choice, the simulator and the action sampling.
        min_start_step: earliest start step.
    """

    def __init__(self, every_n_steps: int = 20, episode_steps: int = 50, n_episodes: int = 2,
                 seed: int = 0, min_start_step: int | None = None):
        if every_n_steps < 1 or episode_steps < 1 or n_episodes < 1:
            raise ValueError("OnPolicyRolloutCallback: every_n_steps, episode_steps and "
                             "n_episodes must be >= 1")
        self.every_n_steps = int(every_n_steps)
        self.episode_steps = int(episode_steps)
        self.n_episodes = int(n_episodes)
        self.seed = int(seed)
        self.min_start_step = min_start_step
        self.n_collections = 0
        self.collect_seconds = 0.0
        self.last_step = -1

    def state_dict(self) -> dict:
        return {"n_collections": self.n_collections, "collect_seconds": self.collect_seconds,
                "last_step": self.last_step}

    def load_state_dict(self, state: dict) -> None:
        self.n_collections = int(state.get("n_collections", 0))
        self.collect_seconds = float(state.get("collect_seconds", 0.0))
        self.last_step = int(state.get("last_step", -1))

    def _due(self, trainer: pl.Trainer, pl_module) -> bool:
        step = trainer.global_step
        if step == self.last_step:
            return False  # gradient accumulation: one collection per optimiser step
        # an empty buffer (first step, or a resumed run: the buffer is not checkpointed,
        # it is on-policy) is always refilled
        return step % self.every_n_steps == 0 or len(pl_module.rollouts) == 0

    def collect(self, trainer: pl.Trainer, pl_module) -> int:
        """Replace the buffer with new episodes; returns the number of stored scenes."""
        dm = trainer.datamodule
        periods = getattr(dm, "train_periods", None)
        if not periods:
            raise RuntimeError("OnPolicyRolloutCallback: trainer.datamodule has no "
                               "train_periods (use PneumaDataModule)")
        seed = rollout_seed(self.seed, trainer.global_rank, trainer.global_step)
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        scenes, stats = [], []
        for e in range(self.n_episodes):
            period, start = pick_rollout_start(rng, periods, self.episode_steps,
                                               pl_module.scene_cfg.n_past, self.min_start_step)
            got, st = collect_episode(pl_module, period, dm.surface, start, self.episode_steps,
                                      seed + e)
            scenes.extend(got)
            stats.append(st)
        pl_module.rollouts.replace(scenes)
        dt = time.perf_counter() - t0
        self.collect_seconds += dt
        self.n_collections += 1
        self.last_step = trainer.global_step
        tr = np.array([s["transitions"] for s in stats])
        ag = np.array([s["agents"] for s in stats])
        logs = {}
        for key in stats[0]:
            vals = np.array([s[key] for s in stats])
            if key in ("transitions", "agents"):
                logs[key] = float(vals.sum())
            elif key.startswith("reward_") or key == "offroad_share":  # per transition
                logs[key] = float((vals * tr).sum() / max(tr.sum(), 1))
            else:  # per vehicle
                logs[key] = float((vals * ag).sum() / max(ag.sum(), 1))
        logs.update({"seconds": dt, "scenes": float(len(pl_module.rollouts)),
                     "total_seconds": self.collect_seconds})
        pl_module.log_dict({f"rollout/{k}": v for k, v in logs.items()}, batch_size=1)
        return len(pl_module.rollouts)

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module, batch, batch_idx: int) -> None:
        if getattr(pl_module, "rollouts", None) is None:
            return
        if self._due(trainer, pl_module):
            self.collect(trainer, pl_module)
